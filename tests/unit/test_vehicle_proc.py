"""The step logic of ``testbed vehicle`` (testbed/procs/vehicle.py) over a fake bus, no Zenoh.

Given the ``rx`` (lockstep) or delivery and sensor messages (real time) the channel would send, a
vehicle publishes the truths, beacons and states of the in-process engine's run, bit for bit;
inputs that do not decode, name another vehicle, or are stale or duplicates are dropped and
counted; the coordinator's stop ends it with 0, an abort with 1.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import pytest
from fakebus import FakeBus, inprocess_steps

from testbed.bus.messages import (Delivery, Rx, decode_beacon, decode_state, decode_truth, encode_ctl,
                                  encode_delivery, encode_rx, encode_sensor, encode_start, split_step)
from testbed.config.scenario import load_scenario, plan_of
from testbed.procs import ProcessExit, run_main
from testbed.procs.vehicle import SENSOR_WAIT_STEPS, Lockstep, Realtime
from vehicles.perception import NO_READING

VID = "cav2"  # a CAV with a sensor, fed by V2X from lead, cav1, cav3 and cav4
T0 = 2000.0  # the coordinator's start (real time)


@pytest.fixture(scope="module")
def paper():
    s = load_scenario("paper-platoon", ["duration_s=3"])
    result, views = inprocess_steps(s)
    return s, result, views


def rx_of(views, k: int, vid: str = VID) -> bytes:
    v = views[k]
    return encode_rx(Rx(vid, k, tuple(v.delivered[vid]), v.readings[vid]))


def states(bus: FakeBus):
    return [decode_state(p, {VID}) for p in bus.published("state")]


def same(a: float, b: float) -> bool:
    """Equal, or both NaN (an internal not defined at this step)."""
    return a == b or (math.isnan(a) and math.isnan(b))


def assert_trajectory(got, trace, ks):
    """The states ``got`` of steps ``ks`` are the engine's record of those steps, bit for bit."""
    assert [m.k for m in got] == list(ks)
    for m in got:
        k = m.k
        assert (m.position_m, m.speed_mps, m.accel_mps2, m.source, m.bound) == (
            trace.position_m[k], trace.speed_mps[k], trace.accel_mps2[k], trace.source[k], trace.bound[k]), k
        assert all(same(m.internals[key], trace.internals[key][k]) for key in trace.internals), k


def test_lockstep_publishes_the_engines_trajectory_and_stops_with_0(paper):
    s, result, views = paper
    bus = FakeBus()
    bus.feed("start", encode_start(T0, "lockstep"))
    for k in range(s.n_steps + 1):
        bus.feed("rx", rx_of(views, k), VID)
    bus.feed("ctl", encode_ctl("stop", "done"))
    v = Lockstep.for_scenario(s, VID)
    assert run_main(VID, partial(v.run, bus)) == 0
    trace = result.traces[VID]
    got = states(bus)
    assert_trajectory(got, trace, range(s.n_steps + 1))
    assert [m.final for m in got] == [False] * s.n_steps + [True]
    assert [m.speed_next_mps for m in got[:-1]] == trace.speed_mps[1:]
    assert len({m.source for m in got}) > 1  # the run has both sensor and V2X steps: not a trivial one
    truths = [decode_truth(p, {VID}) for p in bus.published("truth")]
    assert [(m.k, m.position_m, m.speed_mps) for m in truths] == [
        (v.k, v.states[VID].position_m, v.states[VID].speed_mps) for v in views]
    sent = [b for v in views for b in v.sent if b.sender == VID]
    assert [decode_beacon(p, {VID}) for p in bus.published("tx")] == sent
    assert v.dropped == 0
    # one step message a tick, in the engine's order: truth and beacon of k, then the state of k
    # with the truth and beacon of k + 1 (none after the last tick)
    assert [t for _, t, _ in bus.sent] == ["step"] * (s.n_steps + 2)
    kinds = [[kind for kind, _ in split_step(p, VID)] for _, _, p in bus.sent]
    assert kinds == [["truth", "tx"]] + [["state", "truth", "tx"]] * s.n_steps + [["state"]]


def test_lockstep_drops_what_is_malformed_stale_duplicate_or_not_its_own(paper):
    s, result, views = paper
    intruder = dataclasses.replace(views[1].sent[0], sender="intruder")
    bus = FakeBus()
    bus.feed("ctl", b"\xff not json")  # dropped, not a stop
    bus.feed("start", b'{"v": 1, "type": "start"}')  # missing fields
    bus.feed("start", encode_start(T0, "lockstep"))
    bus.feed("rx", b'{"v": 1, "type": "rx", "receiver": "cav2", "k": 0}')  # no beacons, no sensor
    bus.feed("rx", encode_rx(Rx(VID, 0, (intruder,), NO_READING)))  # a beacon of an unknown sender
    bus.feed("rx", rx_of(views, 0, vid="cav3"))  # another receiver's
    bus.feed("sensor", encode_sensor(VID, 0, NO_READING))  # a real-time message
    bus.feed("rx", rx_of(views, 2))  # early: kept for step 2
    bus.feed("rx", rx_of(views, 0))
    bus.feed("rx", rx_of(views, 0))  # a duplicate
    bus.feed("ctl", b'{"v": 1, "type": "ctl", "cmd": 3}')  # cmd not a string
    bus.feed("rx", rx_of(views, 1))
    v = Lockstep.for_scenario(s, VID)
    v.wait_for(bus, "start", 0)
    assert v.dropped == 2
    v.step(bus, 0)
    assert v.dropped == 2 + 4
    v.step(bus, 1)
    assert v.dropped == 6 + 2
    v.step(bus, 2)  # from the early rx of 2
    assert v.dropped == 8 and not bus.items
    bus.feed("ctl", b"")
    bus.feed("rx", rx_of(views, 1))  # stale
    bus.feed("rx", rx_of(views, 3))
    v.step(bus, 3)
    assert v.dropped == 8 + 2
    assert_trajectory(states(bus), result.traces[VID], range(4))


def test_an_abort_or_a_stop_from_the_coordinator_ends_the_run(paper):
    s, _, views = paper
    for cmd, code in (("abort", 1), ("stop", 0), ("anything-else", 1)):
        bus = FakeBus()
        bus.feed("start", encode_start(T0, "lockstep"))
        bus.feed("rx", rx_of(views, 0))
        bus.feed("ctl", encode_ctl(cmd, "test"))  # mid-run, while waiting for rx 1
        v = Lockstep.for_scenario(s, VID)
        assert run_main(VID, partial(v.run, bus)) == code, cmd
        assert [decode_state(p, {VID}).k for p in bus.published("state")] == [0]
    with pytest.raises(ProcessExit) as exc:  # an abort after the last step, as the stop would come
        bus = FakeBus()
        bus.feed("start", encode_start(T0, "lockstep"))
        for k in range(s.n_steps + 1):
            bus.feed("rx", rx_of(views, k))
        bus.feed("ctl", b"{}")  # malformed: ignored while waiting for the stop
        bus.feed("ctl", encode_ctl("abort", "late"))
        Lockstep.for_scenario(s, VID).run(bus)
    assert (exc.value.code, exc.value.reason) == (1, "abort from the coordinator: late")


def test_lockstep_without_input_times_out_with_1(paper):
    s, _, _ = paper
    bus = FakeBus()
    bus.feed("start", encode_start(T0, "lockstep"))
    assert run_main(VID, lambda: Lockstep.for_scenario(s, VID).run(bus)) == 1
    assert len(bus.published("truth")) == 1 and bus.published("state") == []


def phase_of(s, vid: str = VID) -> float:
    """The vehicle's phase in each step (``Plan.phase_s``): cav2 is the third of five vehicles."""
    return plan_of(s).phase_s(vid)


def realtime_inputs(bus: FakeBus, s, views, drawn_s: float, *, skip_sensor: int | None = None,
                    phase_s: float | None = None):
    """What the channel sends in real time with the timed delivery: step k's deliveries 10 ms before
    its instant T0 + t_k, its sensor reading 1 ms after the vehicle's slot (``phase_s`` after the
    instant; the plan's phase unless given); returns the expected latency errors (applied - due)."""
    phase_s = phase_of(s) if phase_s is None else phase_s
    errors: dict[str, list[float]] = {}
    for k, v in enumerate(views):
        slot = T0 + v.t_s + phase_s
        got = v.delivered[VID]
        if got:
            arrived = T0 + v.t_s - 0.01
            due = tuple(b.gen_time_s + drawn_s for b in got)
            bus.feed("rx", encode_delivery(Delivery(VID, tuple(got), (drawn_s,) * len(got), due, "timed")),
                     VID, arrived)
            for b in got:
                errors.setdefault(b.sender, []).append(arrived - (T0 + b.gen_time_s) - drawn_s)
        if k != skip_sensor:
            bus.feed("sensor", encode_sensor(VID, k, v.readings[VID]), VID, slot + 0.001)
    return errors


@pytest.mark.parametrize("phase_s", [None, 0.0, 0.085], ids=["plan", "at-the-instant", "late-in-the-step"])
def test_realtime_publishes_the_engines_trajectory_on_its_slots(paper, phase_s):
    """Whatever its phase in the step, the vehicle decides on the inputs of t_k: the engine's
    trajectory bit for bit; its slots are T0 + t_k + phase_s."""
    s, result, views = paper
    bus = FakeBus(now_unix_s=T0 - 1.0)
    bus.feed("start", encode_start(T0, "realtime"))
    phase = phase_of(s) if phase_s is None else phase_s
    assert phase_of(s) == pytest.approx(0.1 * (0.1 + 0.5 * 2 / 5))  # the default: 30 ms into each step
    errors = realtime_inputs(bus, s, views, drawn_s=0.1, phase_s=phase)
    bus.feed("ctl", encode_ctl("stop", "done"), at_unix_s=T0 + s.duration_s + 1.0)
    v = Realtime.for_scenario(s, VID) if phase_s is None else Realtime.for_scenario(s, VID, phase_s=phase_s)
    assert v.phase_s == phase
    assert run_main(VID, partial(v.run, bus)) == 0
    got = states(bus)
    assert_trajectory(got, result.traces[VID], range(s.n_steps + 1))
    assert all(m.lateness_s == 0.0 for m in got)  # on its slot; busy while it waited for its sensor reading
    assert [m.busy_s for m in got] == [(T0 + view.t_s + phase + 0.001) - (T0 + view.t_s + phase) for view in views]
    assert all(m.latency_errors is None for m in got[:-1])
    assert {sender: pytest.approx(xs, abs=1e-12) for sender, xs in errors.items()} == got[-1].latency_errors
    assert got[-1].late_deliveries == {sender: 0 for sender in errors}  # all early: the timed path takes them as they come
    assert got[-1].sensor_missed == 0 and all(m.sensor_missed is None for m in got[:-1])  # every reading in time
    assert errors["lead"][0] == pytest.approx(-0.01, abs=1e-9)  # due 100 ms after, here 90 ms after
    # its state of step k once its sensor reading is in, and the truth of k + 1 right after it:
    # before the step's instant, so before every vehicle's slot; step 0's a step before its slot
    at = {(topic, decode_truth(p, {VID}).k if topic == "truth" else decode_state(p, {VID}).k): clock
          for clock, topic, p in bus.parts() if topic in ("truth", "state")}
    assert at[("truth", 0)] == T0 - s.step_s + phase
    for k, view in enumerate(views):
        assert at[("state", k)] == T0 + view.t_s + phase + 0.001
        if k > 0:
            assert at[("truth", k)] == at[("state", k - 1)] < T0 + view.t_s
    assert (v.dropped, v.missed_sensor) == (0, 0)


def test_realtime_sends_each_steps_truth_and_beacon_at_the_end_of_the_step_before(paper):
    """The lockstep order on the wall clock: step k's truth and beacon are built (encoded; signed,
    with signing on) once and go out at the end of step k - 1, right after its state (step 0's at
    the vehicle's phase of the step before the start), so the channel and the receivers have them
    most of a step ahead and a slot, when other vehicles wake too, has nothing to send."""
    s, result, views = paper
    bus = FakeBus(now_unix_s=T0 - 1.0)
    bus.feed("start", encode_start(T0, "realtime"))
    realtime_inputs(bus, s, views, drawn_s=0.1)
    bus.feed("ctl", encode_ctl("stop", "done"), at_unix_s=T0 + s.duration_s + 1.0)
    v = Realtime.for_scenario(s, VID)
    built = []  # (k, the bus clock when it was built, its messages)
    plain = v.outgoing

    def outgoing(k):
        t, out = plain(k)
        built.append((k, bus.now(), out))
        return t, out

    v.outgoing = outgoing
    assert run_main(VID, partial(v.run, bus)) == 0
    assert [k for k, _, _ in built] == list(range(s.n_steps + 1))
    state_at = {decode_state(p, {VID}).k: clock for clock, topic, p in bus.parts() if topic == "state"}
    assert built[0][1] == T0 - s.step_s + phase_of(s)
    for k, clock, _ in built[1:]:
        assert clock == state_at[k - 1] < T0 + views[k].t_s, (k, clock - T0)
    sent = [(topic, p) for _, topic, p in bus.parts() if topic in ("truth", "tx")]
    assert sent == [m for _, _, out in built for m in out]
    # one publication a step: step 0's truth and beacon, then the state of k with k + 1's, the last state alone
    assert [t for _, t, _ in bus.sent] == ["step"] * (s.n_steps + 2)
    kinds = [[kind for kind, _ in split_step(p, VID)] for _, _, p in bus.sent]
    assert kinds == [["truth", "tx"]] + [["state", "truth", "tx"]] * s.n_steps + [["state"]]
    assert_trajectory(states(bus), result.traces[VID], range(s.n_steps + 1))


def test_realtime_final_state_counts_the_steps_decided_without_a_sensor_reading(paper):
    """The fidelity guard's sensor figure (timing.sensor_missed): a reading that does not come
    within the vehicle's wait is counted, and the count reaches the final state on the wire."""
    s, _, views = paper
    bus = FakeBus(now_unix_s=T0 - 1.0)
    bus.feed("start", encode_start(T0, "realtime"))
    realtime_inputs(bus, s, views, drawn_s=0.1, skip_sensor=7)
    bus.feed("ctl", encode_ctl("stop", "done"), at_unix_s=T0 + s.duration_s + 1.0)
    v = Realtime.for_scenario(s, VID)
    assert run_main(VID, partial(v.run, bus)) == 0
    got = states(bus)
    assert got[-1].final and got[-1].sensor_missed == 1 == v.missed_sensor
    assert all(m.sensor_missed is None for m in got[:-1])


def test_realtime_goes_on_without_a_missing_sensor_reading_and_drops_what_is_not_its_own(paper):
    s, _, views = paper
    bus = FakeBus(now_unix_s=T0 - 1.0)
    bus.feed("start", b"[]")
    bus.feed("start", encode_start(T0, "realtime"))
    bus.feed("start", encode_start(T0 + 5.0, "realtime"))  # a second start changes nothing
    bus.feed("sensor", encode_sensor("cav3", 0, NO_READING))  # another vehicle's
    bus.feed("rx", encode_delivery(Delivery("cav3", (views[1].sent[0],), (0.1,), (0.1,))))  # another receiver's
    bus.feed("rx", b"{")
    bus.feed("truth", b"")  # nothing a vehicle subscribes to
    realtime_inputs(bus, s, views[:5], drawn_s=0.1, skip_sensor=3)
    v = Realtime.for_scenario(s, VID)
    while v.t0 is None:
        v.take(bus, bus.get("start"))
    assert v.t0 == T0 and v.dropped == 1
    for k in range(5):
        v.step(bus, k)
    assert (v.dropped, v.missed_sensor) == (5, 1)
    got = states(bus)
    assert [m.k for m in got] == list(range(5))
    # step 3 waited half a step for its reading, then decided on none; the others on theirs
    state_at = [clock for clock, topic, _ in bus.parts() if topic == "state"]
    assert state_at[3] == T0 + views[3].t_s + phase_of(s) + SENSOR_WAIT_STEPS * s.step_s
    assert state_at[4] == T0 + views[4].t_s + phase_of(s) + 0.001
