"""A process's liveliness token is its readiness: the coordinator starts a run once it sees every
token, and the first messages of the run (a lockstep vehicle's ``step`` of tick 0) must then find
every subscription of the process that takes them in place. So each process declares its token
only after all of its subscribers (a subscription declared later races those first messages
through the router: seen as a lockstep run across network namespaces over TLS that never started)."""

from __future__ import annotations

import signal

import pytest

from testbed.procs import ProcessExit, ProcOptions


class _Declared:
    def __init__(self, log: list, what: str, key: str) -> None:
        self.log, self.what, self.key = log, what, key
        log.append((what, str(key)))

    def undeclare(self) -> None:
        pass

    def put(self, payload) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


class _Liveliness:
    def __init__(self, log: list) -> None:
        self.log = log

    def declare_subscriber(self, key, callback, **kw):
        return _Declared(self.log, "subscriber", key)

    def declare_token(self, key):
        self.log.append(("token", str(key)))
        raise ProcessExit(0, "the token is declared: what this test looks at is done")


class FakeSession:
    """Records what a process declares, in order; declaring its token ends the process."""

    def __init__(self) -> None:
        self.log: list[tuple[str, str]] = []

    def declare_subscriber(self, key, callback, **kw):
        return _Declared(self.log, "subscriber", key)

    def declare_publisher(self, key, **kw):
        return _Declared(self.log, "publisher", key)

    def liveliness(self):
        return _Liveliness(self.log)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


@pytest.fixture
def declared(monkeypatch):
    session = FakeSession()
    monkeypatch.setattr(ProcOptions, "open_session", lambda self: session)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield session.log
    for s, h in handlers.items():
        signal.signal(s, h)


def _opts(tmp_path, mode: str) -> ProcOptions:
    return ProcOptions(run_dir=tmp_path, run_id="r1", connect=("tcp/127.0.0.1:7447",), scenario="paper-platoon",
                       mode=mode, max_wall_s=30.0)


def _assert_token_after_every_subscriber(log: list, name: str) -> None:
    kinds = [what for what, _ in log]
    assert kinds.count("token") == 1 and log[-1] == ("token", f"v2x/r1/alive/{name}"), log
    assert kinds.index("token") > max(i for i, k in enumerate(kinds) if k == "subscriber"), log


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_channel_declares_its_token_after_every_subscriber(tmp_path, declared, mode):
    from testbed.procs import channel

    assert channel.main(_opts(tmp_path, mode)) == 0
    _assert_token_after_every_subscriber(declared, "channel")
    subs = {key for what, key in declared if what == "subscriber"}
    assert {"v2x/r1/step/*", "v2x/r1/truth/*", "v2x/r1/tx/*"} <= subs  # (the vehicles send step messages)
    assert ("v2x/r1/state/*" in subs) == (mode == "lockstep")  # a lost vehicle's ghost: from its states


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_vehicle_declares_its_token_after_every_subscriber(tmp_path, declared, mode):
    from testbed.procs import vehicle

    assert vehicle.main(_opts(tmp_path, mode), "cav2") == 0
    _assert_token_after_every_subscriber([d for d in declared if d[0] != "publisher"], "cav2")
    assert {"v2x/r1/rx/cav2", "v2x/r1/start", "v2x/r1/ctl"} <= {key for what, key in declared if what == "subscriber"}
