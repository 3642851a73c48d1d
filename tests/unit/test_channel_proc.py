"""The step logic of ``testbed channel`` (testbed/procs/channel.py) over a fake bus, no Zenoh.

Given the truths and beacons the vehicles of an in-process run sent, the channel hands each vehicle
the ``rx`` of that run (delivered beacons and sensor reading), bit for bit, and ends with the same
link stats; inputs that do not decode, name the wrong vehicle, or are stale or duplicates are
dropped and counted by reason; a vehicle whose token goes is stepped as a ghost from the tick after
its last state; in real time (timed delivery), deliveries and sensor readings go out at their due
wall times (receiver timing: tests/unit/test_receiver_timing.py).
"""

from __future__ import annotations

from functools import partial

import orjson
import pytest
from fakebus import FakeBus, inprocess_steps

from channel.link import link_stats_to_wire
from testbed.bus.messages import (State, Truth, decode_delivery, decode_rx, decode_sensor, decode_state,
                                  decode_stats, encode_beacon, encode_ctl, encode_sensor, encode_start, encode_state,
                                  encode_truth)
from testbed.config.scenario import load_scenario
from testbed.procs import run_main
from testbed.procs.channel import NAME, STATS, Lockstep, Realtime
from testbed.procs.ghost import GONE_GRACE_S

T0 = 2000.0  # the coordinator's start (real time)


@pytest.fixture(scope="module")
def lossy():
    s = load_scenario("lossy-v2x", ["duration_s=5"])
    result, views = inprocess_steps(s)
    return s, result, views


def truth(view, vid: str) -> bytes:
    st = view.states[vid]
    return encode_truth(Truth(vid, view.k, st.position_m, st.speed_mps, st.accel_mps2))


def feed_step(bus: FakeBus, view, skip: str | None = None, at_unix_s: float | None = None) -> None:
    """What the vehicles send for step ``view.k``: every truth, then every beacon."""
    for vid in view.states:
        if vid != skip:
            bus.feed("truth", truth(view, vid), vid, at_unix_s)
    for b in view.sent:
        if b.sender != skip:
            bus.feed("tx", encode_beacon(b), b.sender, at_unix_s)


def rx_got(bus: FakeBus, vid: str, names):
    return [decode_rx(p, names) for p in bus.published(f"rx/{vid}")]


def final_stats(bus: FakeBus) -> dict:
    stats = [decode_stats(p) for p in bus.published(STATS)]
    assert [m["final"] for m in stats] == [False] * (len(stats) - 1) + [True]
    return stats[-1]


def wire(result) -> list[dict]:
    """The engine's final link stats as the channel puts them on the bus."""
    return orjson.loads(orjson.dumps([{"sender": a, "receiver": b, "stats": link_stats_to_wire(link.stats())}
                                      for (a, b), link in result.links.items()]))


def test_lockstep_hands_each_vehicle_the_engines_rx_and_ends_with_its_link_stats(lossy):
    s, result, views = lossy
    bus = FakeBus()
    bus.feed("start", encode_start(T0, "lockstep"))  # not needed in lockstep; not counted
    for view in views:
        feed_step(bus, view)
    bus.feed("ctl", encode_ctl("stop", "done"), at_unix_s=bus.clock + 1.0)
    ch = Lockstep(s)
    assert run_main(NAME, partial(ch.run, bus)) == 0
    for vid in ch.ids:
        got = rx_got(bus, vid, ch.names)
        assert [(m.receiver, m.k) for m in got] == [(vid, k) for k in range(s.n_steps + 1)]
        assert [m.beacons for m in got] == [tuple(view.delivered[vid]) for view in views], vid
        assert [m.reading for m in got] == [view.readings[vid] for view in views], vid
    final = final_stats(bus)
    assert final["links"] == wire(result) and final["dropped"] == {} and final["ghosts"] == {}
    assert sum(item["stats"]["lost_loss"] for item in final["links"]) > 0  # a lossy run: not a trivial one
    assert (final["k"], len(bus.published(STATS))) == (s.n_steps, 2)  # the periodic one of tick 0
    assert ch.dropped == {}


def test_lockstep_drops_what_is_malformed_stale_or_a_duplicate_by_reason(lossy):
    s, result, views = lossy
    v0 = views[0]
    bus = FakeBus()
    bus.feed("truth", b"\xff", "cav1")
    bus.feed("truth", truth(v0, "cav1"), "cav2")  # the key names another vehicle
    bus.feed("truth", encode_truth(Truth("intruder", 0, 1.0, 1.0, 0.0)), "intruder")
    bus.feed("tx", encode_beacon(v0.sent[0]), "cav4")  # the key names another sender
    bus.feed("tx", orjson.dumps({**orjson.loads(encode_beacon(v0.sent[0])), "speed_mps": "fast"}), v0.sent[0].sender)
    bus.feed("sensor", b"{}", "cav1")  # nothing the channel takes in
    bus.feed("ctl", b"[1]")
    bus.feed("start", b'{"v": 1, "type": "start", "t0_unix_s": "soon"}')  # lockstep needs none, but counts a bad one
    bus.feed("start", encode_start(1.0, "lockstep"))  # a good one: nothing to count
    for vid in v0.states:
        bus.feed("truth", truth(v0, vid), vid)
    bus.feed("truth", truth(v0, "cav3"), "cav3")  # a duplicate: tick 0 is still open (its beacons to come)
    bus.feed("tx", encode_beacon(v0.sent[0]), v0.sent[0].sender)
    bus.feed("tx", encode_beacon(v0.sent[0]), v0.sent[0].sender)  # a duplicate
    for b in v0.sent[1:]:
        bus.feed("tx", encode_beacon(b), b.sender)
    bus.feed("truth", truth(v0, "cav3"), "cav3")  # stale: taken while waiting for tick 1
    bus.feed("tx", encode_beacon(v0.sent[1]), v0.sent[1].sender)
    for view in views[1:]:
        feed_step(bus, view)
    bus.feed("ctl", encode_ctl("stop", "done"), at_unix_s=bus.clock + 1.0)
    ch = Lockstep(s)
    assert run_main(NAME, partial(ch.run, bus)) == 0
    expected = {"truth_malformed": 3, "tx_malformed": 2, "sensor_unexpected": 1, "ctl_malformed": 1,
                "start_malformed": 1, "truth_stale_or_duplicate": 2, "tx_stale_or_duplicate": 2}
    assert ch.dropped == expected and final_stats(bus)["dropped"] == dict(sorted(expected.items()))
    for vid in ch.ids:  # and nothing of it reached a vehicle
        assert [m.beacons for m in rx_got(bus, vid, ch.names)] == [tuple(view.delivered[vid]) for view in views]
    assert final_stats(bus)["links"] == wire(result)


def test_an_abort_from_the_coordinator_ends_the_channel_with_1(lossy):
    s, _, views = lossy
    bus = FakeBus()
    feed_step(bus, views[0])
    bus.feed("ctl", encode_ctl("abort", "a vehicle failed"))
    ch = Lockstep(s)
    assert run_main(NAME, partial(ch.run, bus)) == 1
    assert all(len(bus.published(f"rx/{vid}")) == 1 for vid in ch.ids)  # tick 0 went out, then the abort


def test_a_lost_vehicle_goes_on_as_a_ghost_from_the_tick_after_its_last_state(lossy):
    s, result, views = lossy
    victim, j = "cav2", 20  # its process dies after its state of tick 19
    tr = result.traces[victim]
    bus = FakeBus()
    for view in views[:j]:
        feed_step(bus, view)
        k = view.k
        bus.feed("state", encode_state(State(victim, k, view.t_s, tr.position_m[k], tr.speed_mps[k], tr.accel_mps2[k],
                                             tr.source[k], tr.bound[k], {}, speed_next_mps=tr.speed_mps[k + 1])),
                 victim)
    bus.feed("gone", b"", victim)
    bus.feed("gone", b"", "not-a-vehicle")  # ignored
    for view in views[j:]:
        feed_step(bus, view, skip=victim)
    bus.feed("ctl", encode_ctl("stop", "done"), at_unix_s=bus.clock + 1.0)
    ch = Lockstep(s)
    assert run_main(NAME, partial(ch.run, bus)) == 0
    ghost = [decode_state(p, ch.names) for p in bus.published(f"state/{victim}")]
    assert [(m.k, m.by) for m in ghost] == [(k, "ghost") for k in range(j, s.n_steps + 1)]
    # it takes over where the vehicle's last decision put it, then drives on its sensor alone
    assert (ghost[0].position_m, ghost[0].speed_mps) == (views[j].states[victim].position_m,
                                                         views[j].states[victim].speed_mps)
    assert {m.source for m in ghost} <= {"sensor", "free"} and ghost[-1].final
    assert [m.k for m in rx_got(bus, victim, ch.names)] == list(range(j))
    for vid in ch.ids:  # none of its beacons after it died, its last ones in flight still delivered
        if vid != victim:
            got = rx_got(bus, vid, ch.names)
            assert [m.beacons for m in got[:j]] == [tuple(view.delivered[vid]) for view in views[:j]]
            assert all(b.seq < j for m in got for b in m.beacons if b.sender == victim)
    assert final_stats(bus)["ghosts"] == {victim: j}
    assert ch.dropped == {}
    # the grace: the ghost's first state went out once GONE_GRACE_S had passed on the (fake) wall clock
    first = next(clock for clock, topic, _ in bus.sent if topic == f"state/{victim}")
    assert first == 1000.0 + GONE_GRACE_S


def _timed_run(s, views, window_s: float, spread_s: float, hop_s: float = 0.002):
    """The timed channel over ``views``' truths and beacons, the beacons of the last of the n
    vehicles generated at the slot, of the one before ``spread_s`` after it, ..., of the first
    ``(n - 1) * spread_s`` after it: due order is the reverse of the links' order, so a message
    in due order differs from one in link order; the bus and the channel."""
    import dataclasses

    n = len(views[0].states)
    offset = {vid: (n - 1 - i) * spread_s for i, vid in enumerate(views[0].states)}
    bus = FakeBus(now_unix_s=T0 - 1.0, poll_s=1e-7)  # (a poll of a passed deadline: 0.1 us, not 100)
    bus.feed("start", encode_start(T0, "realtime"))
    for view in views:
        for vid in view.states:
            bus.feed("truth", truth(view, vid), vid, T0 + view.t_s + 0.001)
        for b in sorted(view.sent, key=lambda b: offset[b.sender]):
            b = dataclasses.replace(b, gen_time_s=b.gen_time_s + offset[b.sender])
            bus.feed("tx", encode_beacon(b), b.sender, T0 + b.gen_time_s + hop_s)
    bus.feed("ctl", encode_ctl("stop", "done"), at_unix_s=T0 + s.duration_s + 1.0)
    ch = Realtime(s, "timed", timed_window_s=window_s)
    assert run_main(NAME, partial(ch.run, bus)) == 0
    return bus, ch


def test_realtime_timed_window_sends_close_due_times_together_midway_and_keeps_the_stats():
    # paper-platoon's ideal link (every beacon, 100 ms); the five senders' beacons of a step
    # 0.1 ms apart: a 0.5 ms window puts a receiver's beacons of a step in one message, sent
    # midway between the step's first and last due times (0.2 ms from each); no window: one
    # message per sender, each at its own due time. Either way the same beacons in the same
    # order, and the same link stats (each due time's packets taken off at that due time)
    s = load_scenario("paper-platoon", ["duration_s=2"])
    _, views = inprocess_steps(s)
    hop_s = 0.002
    runs = {w: _timed_run(s, views, w, spread_s=1e-4, hop_s=hop_s) for w in (0.0005, 0.0)}
    got = {}
    for w, (bus, ch) in runs.items():
        assert ch.dropped == {}
        assert ch.hop_s == pytest.approx(hop_s, abs=1e-9)
        for vid in ch.ids:
            msgs = [(clock, decode_delivery(p, ch.names)) for clock, topic, p in bus.sent if topic == f"rx/{vid}"]
            got[w, vid] = msgs
    errors = []  # the windowed messages' release - due time, over every receiver
    for vid in runs[0.0][1].ids:
        windowed, single = got[0.0005, vid], got[0.0, vid]
        assert [b for _, m in windowed for b in m.beacons] == [b for _, m in single for b in m.beacons]
        n_senders = len({b.sender for _, m in single for b in m.beacons})
        assert n_senders >= 1
        assert len(windowed) * n_senders == len(single)  # one message a step instead of one per sender
        for clock, m in windowed:  # the step's five due times: the first + 0.2 ms
            assert len(set(m.due_s)) == n_senders and max(m.due_s) - min(m.due_s) <= 0.0005 + 1e-9
            first = T0 + view_slot(m.due_s[0] - 0.1, s.step_s) + 0.1
            assert clock == pytest.approx(first + 2e-4 - hop_s, abs=1e-9)
            errors += [clock + hop_s - (T0 + d) for d in m.due_s]
        for clock, m in single:  # each at its own due time
            assert len(set(m.due_s)) == 1
            assert clock == pytest.approx(T0 + m.due_s[0] - hop_s, abs=1e-6)
    assert max(abs(e) for e in errors) == pytest.approx(2e-4, abs=1e-7)  # half the spread of five
    assert final_stats(runs[0.0005][0])["links"] == final_stats(runs[0.0][0])["links"]


def view_slot(t_s: float, step_s: float) -> float:
    """The slot (a multiple of ``step_s``) within half a step of ``t_s``."""
    return round(t_s / step_s) * step_s


def test_realtime_timed_window_out_of_range_is_refused():
    s = load_scenario("paper-platoon", ["duration_s=2"])
    for bad in (-1e-4, 0.0011, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="window"):
            Realtime(s, "timed", timed_window_s=bad)


def test_realtime_timed_delivers_at_the_due_time_and_senses_once_the_truths_are_in():
    s = load_scenario("paper-platoon", ["duration_s=2"])  # the ideal link: every beacon, 100 ms
    _, views = inprocess_steps(s)
    hop_s = 0.002
    bus = FakeBus(now_unix_s=T0 - 1.0)
    bus.feed("tx", encode_beacon(views[0].sent[0]), views[0].sent[0].sender)  # before the start: no t0
    bus.feed("start", encode_start(T0, "realtime"))
    bus.feed("start", encode_sensor("cav1", 0, views[0].readings["cav1"]))  # malformed start
    for view in views:
        for vid in view.states:
            bus.feed("truth", truth(view, vid), vid, T0 + view.t_s + 0.001)
        for b in view.sent:
            bus.feed("tx", encode_beacon(b), b.sender, T0 + view.t_s + hop_s)
    bus.feed("ctl", encode_ctl("stop", "done"), at_unix_s=T0 + s.duration_s + 1.0)
    ch = Realtime(s, "timed")
    assert run_main(NAME, partial(ch.run, bus)) == 0
    assert ch.dropped == {"tx_malformed": 1, "start_malformed": 1}
    assert ch.hop_s == pytest.approx(hop_s, abs=1e-9)
    for vid in ch.ids:
        readings = [(clock, decode_sensor(p)) for clock, topic, p in bus.sent if topic == f"sensor/{vid}"]
        assert [m for _, m in readings] == [(vid, view.k, view.readings[vid]) for view in views], vid
        assert [clock for clock, _ in readings] == [T0 + view.t_s + 0.001 for view in views]  # its last truth
        got = [(clock, decode_delivery(p, ch.names)) for clock, topic, p in bus.sent if topic == f"rx/{vid}"]
        n = s.n_steps
        assert len(got) in (n, n + 1)  # the beacons of step n are due at the run's end
        assert [m.beacons for _, m in got[:n]] == [tuple(view.delivered[vid]) for view in views[1:]], vid
        for clock, m in got:  # each at its due time, early by the hop
            due = m.beacons[0].gen_time_s + m.drawn_latency_s[0]
            assert clock == pytest.approx(T0 + due - hop_s, abs=1e-9)
            assert m.drawn_latency_s == pytest.approx((0.1,) * len(m.beacons), abs=1e-12)
            assert m.timing == "timed" and m.due_s == (due,) * len(m.beacons)
    final = final_stats(bus)
    assert final["dropped"] == {"start_malformed": 1, "tx_malformed": 1}
