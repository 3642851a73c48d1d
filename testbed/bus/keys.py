"""Every Zenoh key expression of a run, built in this one module.

``v2x/<run>/...``:

* ``tx/<sender>``: the V2X beacons a vehicle broadcasts (only the channel subscribes);
* ``rx/<receiver>``: per tick, what the channel hands one vehicle: its delivered beacons and its
  sensor reading (only the channel publishes here);
* ``sensor/<vehicle>``: reserved for a separate sensor stream (only the channel may publish here;
  lockstep bundles the reading into the ``rx`` message so a vehicle gets one message per tick);
* ``truth/<vehicle>``: a vehicle's true state (only the channel subscribes); with a sharded channel
  the shard stepping a lost vehicle's ghost publishes the ghost's, for the other shards;
* ``alive/<process>``: liveliness tokens;
* ``state/<vehicle>``: what a vehicle did at tick k (true state + decision + internals); in
  lockstep it is also the acknowledgement of tick k; the channel publishes it for a ghost (a
  vehicle whose process was lost);
* ``step/<vehicle>``: lockstep: a vehicle's ``state`` of tick k, ``truth`` and beacons of k + 1 in
  one publication (``messages.encode_step``); its subscribers split it into those messages, so
  what is said above of each holds for its part;
* ``channel/stats``: the channel's per-link statistics (periodically and a final one); with a
  sharded channel (``channel.shards`` > 1) every shard ``channel-<i>`` publishes its own links'
  stats here, the message naming the shard (``shard``: index, count, receivers), and a vehicle's
  ``rx`` comes from the shard that owns it;
* ``start``: the coordinator's start message (real time: the wall-clock origin of step 0);
* ``events``: run events (process lost, collisions, takeovers);
* ``summary``: the coordinator's final metrics (``metrics.json``), once, before its stop;
* ``ctl``: run control (abort, stop).
"""

from __future__ import annotations

import re

# The services of a run, by the name they take in ``alive/<process>`` and as Zenoh users
# (testbed/bus/access.py), so the launcher names them without importing the processes; a vehicle
# id may not be one of them (testbed/config/names.py).
from testbed.config.names import CHANNEL, COORDINATOR, RECORDER  # noqa: F401
from testbed.config.plan import channel_names  # noqa: F401  (the channel's processes: one, or its shards)

PREFIX = "v2x"
_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


def _name(x: str) -> str:
    if not _NAME.match(x):
        raise ValueError(f"{x!r} cannot be part of a key expression (allowed: letters, digits, _ . -)")
    return x


def _chunk(x: str) -> str:
    """One key chunk: a checked name, or the wildcard '*' that subscribers use."""
    return x if x == "*" else _name(x)


def run_prefix(run: str) -> str:
    return f"{PREFIX}/{_name(run)}"


def tx(run: str, sender: str = "*") -> str:
    return f"{run_prefix(run)}/tx/{_chunk(sender)}"


def rx(run: str, receiver: str = "*") -> str:
    return f"{run_prefix(run)}/rx/{_chunk(receiver)}"


def truth(run: str, vehicle: str = "*") -> str:
    return f"{run_prefix(run)}/truth/{_chunk(vehicle)}"


def sensor(run: str, vehicle: str = "*") -> str:
    return f"{run_prefix(run)}/sensor/{_chunk(vehicle)}"


def alive(run: str, process: str = "*") -> str:
    return f"{run_prefix(run)}/alive/{_chunk(process)}"


def ctl(run: str) -> str:
    return f"{run_prefix(run)}/ctl"


def state(run: str, vehicle: str = "*") -> str:
    return f"{run_prefix(run)}/state/{_chunk(vehicle)}"


def step(run: str, vehicle: str = "*") -> str:
    return f"{run_prefix(run)}/step/{_chunk(vehicle)}"


def stats(run: str) -> str:
    return f"{run_prefix(run)}/channel/stats"


def start(run: str) -> str:
    return f"{run_prefix(run)}/start"


def events(run: str) -> str:
    return f"{run_prefix(run)}/events"


def summary(run: str) -> str:
    return f"{run_prefix(run)}/summary"


def everything(run: str) -> str:
    """Every key of a run (the recorder's subscription)."""
    return f"{run_prefix(run)}/**"


def kind_and_name(key: str) -> tuple[str, str]:
    """``v2x/<run>/<kind>[/<who>]`` -> (kind, who) (``""`` for what is missing)."""
    rest = str(key).split("/", 2)[2] if str(key).count("/") >= 2 else ""
    kind, _, who = rest.partition("/")
    return kind, who


def last(key: str) -> str:
    """The last chunk of a key expression (the sender / process name)."""
    return str(key).rsplit("/", 1)[-1]
