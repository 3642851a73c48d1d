"""Layer 2, what every engine, process and study shares about a run: its vocabulary
(``result.py``: ``RunResult``, ``VehicleTrace``, ``INTERNAL_KEYS``, the true leaders of a snapshot),
its metrics (``metrics.py``), its run directory and status files (``rundir.py``) and the stop
signal every waiting loop polls (``signals.py``). It may import the pure core and testbed/config.
"""
