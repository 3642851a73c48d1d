"""``python -m testbed``: the same as the ``testbed`` command.

``python -m`` puts the working directory first on ``sys.path``, so a folder of the user's there named
like one of our top-level packages (``scenarios/``, ``channel/``, ``vehicles/``) would shadow it and
break the built-ins. Unless this package itself was found there (a source tree), the working directory
is taken off the path again, as ``python -P`` does; the processes of a run are started with ``-P``.
"""

import os
import sys

_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_cwd = os.getcwd()
if _root != _cwd:
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _cwd]

from testbed._entry import main  # noqa: E402  (after the path fix on purpose)

sys.exit(main())
