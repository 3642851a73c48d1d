"""A ``Bus`` (testbed/procs/busio.py) with no Zenoh, for the unit tests of the processes' step logic.

The test feeds the inbox items (kind, key, payload, wall-clock arrival), in arrival order; the bus
keeps a simulated wall clock: taking an item moves it to the item's arrival, waiting until a time
with nothing arrived by then moves it to that time (or, if that time is past, by ``poll_s``, so a
loop that polls a passed deadline still sees time go on), and sleeping moves it forward.
Everything put is recorded with the clock at the time.
"""

from __future__ import annotations

from collections import deque

from testbed.procs import ProcessExit
from testbed.procs.busio import Item


class FakeBus:
    def __init__(self, now_unix_s: float = 1000.0, poll_s: float = 1e-4) -> None:
        self.clock = now_unix_s
        self.poll_s = poll_s
        self.items: deque[Item] = deque()
        self.sent: list[tuple[float, str, bytes]] = []  # (clock, topic, payload)

    def feed(self, kind: str, payload: bytes, key: str = "", at_unix_s: float | None = None) -> None:
        """Queue an item arriving at ``at_unix_s`` (default: the clock now, or the last item's arrival)."""
        last = self.items[-1].arrived_unix_s if self.items else self.clock
        at = max(last, self.clock) if at_unix_s is None else at_unix_s
        assert at >= last, "items are fed in arrival order"
        self.items.append(Item(kind, key, payload, at))

    def published(self, topic: str) -> list[bytes]:
        """What was put on ``topic`` in order; for ``state``, ``truth`` and ``tx`` also the parts of
        each ``step`` put (``messages.split_step``) of that kind, as their own payloads."""
        return [payload for _, t, payload in self.parts() if t == topic]

    def parts(self) -> list[tuple[float, str, bytes]]:
        """``sent`` with each ``step`` put split into its parts (``messages.split_step``), each
        ``(clock, its kind, its payload)`` as if put on its own at the step's clock."""
        import orjson

        from testbed.bus.messages import split_step

        out = []
        for clock, t, payload in self.sent:
            if t == "step":
                parts = split_step(payload, orjson.loads(payload)["vehicle"])
                assert parts is not None, payload
                out += [(clock, kind, orjson.dumps(obj)) for kind, obj in parts]
            else:
                out.append((clock, t, payload))
        return out

    # --- the Bus --------------------------------------------------------------------------------
    def put(self, topic: str, payload: bytes) -> None:
        self.sent.append((self.clock, topic, payload))

    def _take(self) -> Item:
        item = self.items.popleft()
        self.clock = max(self.clock, item.arrived_unix_s)
        return item

    def get(self, what: str) -> Item:
        if not self.items:  # what a process does when nothing comes for its step timeout
            raise ProcessExit(1, f"nothing left while waiting for {what}")
        return self._take()

    def get_until(self, wall_unix_s: float, what: str) -> Item | None:
        if self.items and self.items[0].arrived_unix_s <= wall_unix_s:
            return self._take()
        self.clock = wall_unix_s if wall_unix_s > self.clock else self.clock + self.poll_s
        return None

    def check(self, what: str) -> None:
        pass

    def now(self) -> float:
        return self.clock

    def sleep_until(self, wall_unix_s: float, spin: bool = True) -> None:
        self.clock = max(self.clock, wall_unix_s)


def inprocess_steps(s):
    """The in-process run of ``s`` and, per step, what a process would have seen of it: a copy of
    its ``StepView`` (true states, beacons sent, beacons delivered per receiver, sensor readings)."""
    from testbed.engines.inprocess import StepView, run_inprocess

    views: list[StepView] = []

    def keep(v: StepView) -> None:
        views.append(StepView(v.k, v.t_s, dict(v.states), list(v.sent), {r: list(b) for r, b in v.delivered.items()},
                              dict(v.readings), dict(v.decisions), {}, {}))

    return run_inprocess(s, observer=keep), views


REALTIME_T0 = 2000.0  # the run's start on the fake wall clock


def realtime_arrivals(s, views, t0: float = REALTIME_T0) -> FakeBus:
    """A fake bus holding the vehicles' messages of ``views`` (``inprocess_steps``) as they arrive
    at a real-time channel: the start 0.5 s before ``t0``, each step's truths 1 ms after its slot,
    its beacons 2 ms after, spread over 1 ms, then the coordinator's stop 1 s after the end."""
    from testbed.bus.messages import Truth, encode_beacon, encode_ctl, encode_start, encode_truth

    items = [(t0 - 0.5, "start", encode_start(t0, "realtime"), "")]
    for view in views:
        for vid, st in view.states.items():
            items.append((t0 + view.t_s + 0.001, "truth",
                          encode_truth(Truth(vid, view.k, st.position_m, st.speed_mps, st.accel_mps2)), vid))
        for i, b in enumerate(view.sent):
            items.append((t0 + view.t_s + 0.002 + 0.001 * i / len(view.sent), "tx", encode_beacon(b), b.sender))
    items.append((t0 + s.duration_s + 1.0, "ctl", encode_ctl("stop", "done"), ""))
    bus = FakeBus(now_unix_s=t0 - 1.0)
    for at, kind, payload, key in sorted(items, key=lambda x: x[0]):
        bus.feed(kind, payload, key, at)
    return bus
