"""The launcher waits for a recorder that drains its backlog as long as run.mcap grows
(``testbed.engines.lockstep.wait_recorder``): a fixed 60 s killed a recorder still writing at N = 50
(a 120 s real-time run behind by 170,234 messages) and failed a run whose recording was whole."""

import subprocess

from testbed.engines.lockstep import mcap_size, wait_recorder


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class FakeRecorder:
    """Exits with ``code`` at ``exit_at`` on the fake clock; ``wait`` advances the clock."""

    def __init__(self, clock: Clock, exit_at: float, code: int = 0) -> None:
        self.clock, self.exit_at, self.code = clock, exit_at, code

    def poll(self):
        return self.code if self.clock.t >= self.exit_at else None

    def wait(self, timeout: float):
        if self.clock.t + timeout >= self.exit_at:
            self.clock.t = max(self.clock.t, self.exit_at)
            return self.code
        self.clock.t += timeout
        raise subprocess.TimeoutExpired("recorder", timeout)


def test_a_recorder_still_writing_is_waited_for_past_the_stall_limit():
    clock = Clock()
    rec = FakeRecorder(clock, exit_at=300.0)
    grows = lambda: int(clock.t)  # run.mcap grows all the time  # noqa: E731
    assert wait_recorder(rec, grows, until=1000.0, stall_s=60.0, poll_s=0.5, clock=clock) == 0
    assert clock.t == 300.0  # five times the stall limit, and it exited by itself


def test_a_recorder_that_stops_writing_is_given_up_on_after_the_stall_limit():
    clock = Clock()
    rec = FakeRecorder(clock, exit_at=300.0)
    size = lambda: min(int(clock.t), 100)  # grows until t = 100, then nothing  # noqa: E731
    assert wait_recorder(rec, size, until=1000.0, stall_s=60.0, poll_s=0.5, clock=clock) is None
    assert 160.0 <= clock.t <= 161.0  # 60 s after the last growth (t = 100, seen within a poll)


def test_the_wait_ends_at_the_recorders_own_wall_limit():
    clock = Clock()
    rec = FakeRecorder(clock, exit_at=300.0)
    assert wait_recorder(rec, lambda: int(clock.t), until=120.0, stall_s=60.0, clock=clock) is None
    assert clock.t == 120.0


def test_mcap_size_reads_run_mcap_and_is_minus_one_without_it(tmp_path):
    size = mcap_size(tmp_path)
    assert size() == -1
    (tmp_path / "run.mcap").write_bytes(b"\x89MCAP0\r\n" + b"x" * 92)
    assert size() == 100
