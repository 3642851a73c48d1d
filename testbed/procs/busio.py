"""The bus a process's step logic talks to, and its Zenoh adapter.

The step logic of ``testbed vehicle`` and ``testbed channel`` sees only a ``Bus``: ``put(topic,
payload)`` on one of its publishers and the next inbox ``Item`` (with a deadline), plus the wall
clock it runs on. ``ZenohBus`` is that bus over a Zenoh session (publishers declared by the
process, an ``Inbox`` fed by its subscribers); a unit test gives the same logic a fake one.

A topic is the part of a publisher's key after ``v2x/<run>/`` (``truth/<id>``, ``rx/<id>``,
``channel/stats``); the process maps each to its key with ``testbed.bus.keys``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import zenoh

from testbed.bus import keys
from testbed.bus.keys import COORDINATOR
from testbed.bus.messages import decode_ctl, split_step
from testbed.procs import Inbox, ProcessExit, sleep_until

STOP_WAIT_S = 10.0  # after its last step a process waits this long for the coordinator's stop


@dataclass(frozen=True, slots=True)
class Item:
    """One message taken in: its subscription's ``kind`` (``rx``, ``ctl``, ``gone``, ...), the last
    chunk of its key (the sender / vehicle / process), its payload and its wall-clock arrival."""

    kind: str
    key: str
    payload: bytes | dict  # dict: a part of a lockstep ``step`` message, parsed (``step_feeder``)
    arrived_unix_s: float


class Bus(Protocol):
    """What a process's step logic needs of the bus: publish, take in, the wall clock."""

    def put(self, topic: str, payload: bytes) -> None:
        """Publish ``payload`` on ``topic`` (reliable, blocking)."""

    def get(self, what: str) -> Item:
        """The next item; raises ProcessExit on a signal, a dead parent or a timeout."""

    def get_until(self, wall_unix_s: float, what: str) -> Item | None:
        """The next item, or None once the wall clock reaches ``wall_unix_s``."""

    def check(self, what: str) -> None:
        """Raise ProcessExit on a signal, the wall-clock limit or a dead parent."""

    # optional: ``expect(n)``, a hint that the next ``get`` need not wake before ``n`` more items of
    # the inbox's counted kinds came (``ZenohBus``: ``Inbox.expect``); callers use ``expect_of(bus)``

    def now(self) -> float:
        """The wall clock (Unix seconds)."""

    def sleep_until(self, wall_unix_s: float, spin: bool = True) -> None:
        """Return once the wall clock reads ``wall_unix_s`` (``spin``: the last stretch spun, sub-ms
        precise when this process has a core to itself; else one plain sleep)."""


class ZenohBus:
    """The ``Bus`` of a process: its publishers by topic and an ``Inbox`` its subscribers feed
    (through ``feeder``/``gone_feeder``)."""

    def __init__(self, inbox: Inbox, publishers: dict[str, zenoh.Publisher]) -> None:
        self.inbox = inbox
        self.publishers = publishers

    def put(self, topic: str, payload: bytes) -> None:
        self.publishers[topic].put(payload)

    def get(self, what: str) -> Item:
        return self.inbox.get(what)

    def get_until(self, wall_unix_s: float, what: str) -> Item | None:
        return self.inbox.get_until(wall_unix_s, what)

    def check(self, what: str) -> None:
        self.inbox.check(what)

    def expect(self, n: int) -> None:
        self.inbox.expect(n)

    def now(self) -> float:
        return time.time()

    def sleep_until(self, wall_unix_s: float, spin: bool = True) -> None:
        if spin:
            sleep_until(wall_unix_s)
        else:
            sleep_until(wall_unix_s, spin_s=0.0)


def expect_of(bus: Bus):
    """``bus.expect`` where the bus has one, else a no-op (a test's fake bus)."""
    return getattr(bus, "expect", None) or (lambda n: None)


def feeder(inbox: Inbox, kind: str):
    """A Zenoh subscriber callback putting each sample on ``inbox`` as an ``Item`` of ``kind``."""
    q = inbox.q

    def callback(sample: zenoh.Sample) -> None:
        q.put(Item(kind, keys.last(sample.key_expr), sample.payload.to_bytes(), time.time()))

    return callback


STEP_KINDS = ("state", "truth", "tx")


def step_feeder(inbox: Inbox, kinds: tuple[str, ...] = STEP_KINDS):
    """A subscriber callback for ``step/<id>`` (``messages.split_step``): each of its
    parts of one of ``kinds`` goes on ``inbox`` as the ``Item`` it would have been on its own key
    (kind ``state``, ``truth`` or ``tx``; its payload the part's parsed object, which the decoders
    take as they take bytes), all at once (``Fifo.put_many``); a payload that does not split is
    one item of kind ``step`` with its bytes, for the consumer to count as dropped."""
    q = inbox.q

    def callback(sample: zenoh.Sample) -> None:
        who, raw, now = keys.last(sample.key_expr), sample.payload.to_bytes(), time.time()
        parts = split_step(raw, who)
        if parts is None:
            q.put(Item("step", who, raw, now))
        else:
            q.put_many([Item(kind, who, obj, now) for kind, obj in parts if kind in kinds])

    return callback


def gone_feeder(inbox: Inbox):
    """A liveliness subscriber callback: a token that goes is a ``gone`` item naming its process."""
    q = inbox.q

    def callback(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            q.put(Item("gone", keys.last(sample.key_expr), b"", time.time()))

    return callback


COORDINATOR_GRACE_S = 0.2  # after its token went: how long a ``ctl`` it sent before may still come


def check_coordinator(bus: Bus, item: Item) -> None:
    """A ``gone`` item of the coordinator during the run: nobody drives the run any more, so leave
    at once instead of waiting for the step timeout. A token's loss and the data sent before it take
    different paths, so its last ``ctl`` (a stop on a signal: exit 0) may come just after: it gets
    ``COORDINATOR_GRACE_S``; without one, ProcessExit(1)."""
    if item.kind != "gone" or item.key != COORDINATOR:
        return
    end = bus.now() + COORDINATOR_GRACE_S
    while (late := bus.get_until(end, "the coordinator's last control message")) is not None:
        if late.kind == "ctl":
            on_ctl(late.payload)  # raises on a valid one
    raise ProcessExit(1, "the coordinator is gone: the run cannot go on")


def on_ctl(payload: bytes) -> bool:
    """A ``ctl`` message during the run: raises ProcessExit (0 on ``stop``, 1 on anything else, an
    abort); False if it does not decode (the caller counts it as dropped)."""
    msg = decode_ctl(payload)
    if msg is None:
        return False
    if msg[0] == "stop":
        raise ProcessExit(0, f"stopped by the coordinator: {msg[1]}")
    raise ProcessExit(1, f"run aborted by the coordinator: {msg[1]}")


def wait_stop(bus: Bus, timeout_s: float = STOP_WAIT_S) -> None:
    """After the last step: keep the session (and the liveliness token) until the coordinator's
    ``ctl`` stop, so the coordinator has every message before it sees the token go. Raises
    ProcessExit(0) on stop or a signal (1 on an abort); returns after ``timeout_s`` without one."""
    end = bus.now() + timeout_s
    while True:
        item = bus.get_until(end, "the coordinator's stop")
        if item is None:
            return
        if item.kind == "gone" and item.key == COORDINATOR:
            raise ProcessExit(0, "the coordinator is gone after the last step")
        if item.kind == "ctl":
            msg = decode_ctl(item.payload)
            if msg is not None:
                raise ProcessExit(0 if msg[0] == "stop" else 1, f"{msg[0]} from the coordinator: {msg[1]}")
