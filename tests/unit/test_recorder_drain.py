"""The recorder's end: what it still had queued when it stopped draining is counted, never lost silently.

After the run's ``ctl`` the recorder writes what it has queued (a busy recorder is seconds behind),
for at most ``DRAIN_MAX_S``. A backlog larger than that (a recorder slower than the run: one record
per delivered beacon, docs/performance.md "scale") used to be dropped with exit status 0; it is now
``unrecorded`` in procs/recorder.json and the recorder exits 1, which fails the run as a full disk
does. The recorder runs here in-process on a stand-in for its Zenoh session that hands it the run's
messages: the ``ctl`` first, then a backlog.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import signal

import pytest

from testbed.bus import keys
from testbed.bus.messages import Truth, encode_ctl, encode_truth
from testbed.procs import Fifo, ProcessExit, ProcOptions
from testbed.procs import recorder as recorder_proc
from testbed.record.viewer import RerunTarget

RUN = "drain-test"


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self.payload = key, self
        self._bytes = payload

    def to_bytes(self) -> bytes:
        return self._bytes


class _Liveliness:
    def declare_subscriber(self, key, callback):
        return contextlib.nullcontext()

    def declare_token(self, key):
        return contextlib.nullcontext()


class _Session:
    """Hands the subscriber the messages given, in order, as soon as it is declared."""

    def __init__(self, messages: list[tuple[str, bytes]]) -> None:
        self.messages = messages

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def declare_subscriber(self, key, callback):
        for k, payload in self.messages:
            callback(_Sample(k, payload))
        return contextlib.nullcontext()

    def liveliness(self):
        return _Liveliness()


@dataclasses.dataclass(frozen=True)
class _Options(ProcOptions):
    messages: tuple = ()

    def open_session(self):
        return _Session(list(self.messages))


def _truths(n: int) -> list[tuple[str, bytes]]:
    return [(f"{keys.truth(RUN, 'cav1')}", encode_truth(Truth("cav1", k, 2.0 * k, 20.0, 0.0)))
            for k in range(n)]


def _record(tmp_path, messages, monkeypatch, drain_max_s: float):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    monkeypatch.setattr(recorder_proc, "DRAIN_MAX_S", drain_max_s)
    monkeypatch.setattr(recorder_proc.os, "nice", lambda inc: 0)  # (its writing thread is this test's)
    opts = _Options(run_dir=run_dir, run_id=RUN, connect=(), scenario="paper-platoon", mode="realtime",
                    max_wall_s=60.0, messages=tuple(messages))
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            code = recorder_proc.record(opts, RerunTarget("none"))
        except ProcessExit as exc:
            code = exc.code, exc.reason
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    return code, json.loads((run_dir / "procs" / "recorder.json").read_text(encoding="utf-8"))


def test_a_backlog_cut_by_the_drain_limit_is_counted_and_fails_the_recorder(tmp_path, monkeypatch):
    backlog = _truths(300)
    code, info = _record(tmp_path, [(keys.ctl(RUN), encode_ctl("stop")), *backlog], monkeypatch, drain_max_s=0.0)
    assert code[0] == 1 and "still queued" in code[1] and "run.mcap lacks them" in code[1], code
    assert info["finished"] == "ctl"
    written = info["messages"].get("/truth/cav1", 0)
    assert info["unrecorded"] > 0 and written + info["unrecorded"] == 300, info
    assert code[1].startswith(f"{info['unrecorded']} message(s)")


def test_a_backlog_written_within_the_drain_limit_is_all_recorded(tmp_path, monkeypatch):
    code, info = _record(tmp_path, [(keys.ctl(RUN), encode_ctl("stop")), *_truths(300)], monkeypatch,
                         drain_max_s=60.0)
    assert code == 0 and info["unrecorded"] == 0 and info["messages"]["/truth/cav1"] == 300, info


def test_drained_waits_for_the_queue_then_for_quiet_but_never_past_the_limit():
    q = Fifo()
    q.put(("bus", ("k", b"x")))
    d = recorder_proc
    assert not d.drained(q, now=10.0, ctl_at=9.0, last_item=9.0)  # queued: written first
    assert d.drained(q, now=9.0 + d.DRAIN_MAX_S + 0.01, ctl_at=9.0, last_item=9.0)  # ... but not forever
    assert d.unrecorded(q) == 1
    q.take(0.0)
    assert not d.drained(q, now=10.0, ctl_at=9.9, last_item=10.0 - d.QUIET_S / 2)  # a straggler just came
    assert d.drained(q, now=10.0, ctl_at=9.9, last_item=10.0 - 2 * d.QUIET_S)  # quiet
    q.put(("coordinator_gone", None))
    assert d.unrecorded(q) == 0  # a liveliness notice is no message of the run


@pytest.mark.parametrize("n", [0, 5])
def test_unrecorded_counts_the_runs_messages_only(n):
    q = Fifo()
    for i in range(n):
        q.put(("bus", (f"k{i}", b"x")))
    q.put(("ctl", ("ctl", b"x")))
    assert recorder_proc.unrecorded(q) == n + 1
