"""Receiver-owned delivery timing (real time, the default) over the fake bus, no Zenoh.

The channel sends each step's delivered beacons to their receivers as soon as every live connected
sender's beacon of the step is in (or at the step's bundle deadline), each with its due time; the
vehicle holds each beacon until that instant on its own clock and releases it then, so its
controller at step k sees exactly the beacons due by t_k: the in-process engine's ``pop_due(t_k)``.
A beacon that arrives after its due time is released at once and counted late, per sender.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import orjson
import pytest
from fakebus import FakeBus, inprocess_steps

from channel.link import DUE_EPS_S, finished_links, link_stats_to_wire
from testbed.bus.messages import (Delivery, Truth, decode_delivery, decode_state, decode_stats, encode_beacon,
                                  encode_ctl, encode_delivery, encode_sensor, encode_start, encode_truth)
from testbed.config.scenario import load_scenario
from testbed.procs import run_main
from testbed.procs import channel as channel_proc
from testbed.procs import vehicle as vehicle_proc

T0 = 2000.0  # the coordinator's start
HOP_S = 0.002  # the vehicles' beacons reach the channel this long after their slot (their truths 1 ms after)
VID = "cav2"


@pytest.fixture(scope="module")
def lossy():
    """lossy-v2x: PDR 0.8 with bursts, lognormal latency (mean 100 ms, std 30 ms), reorder false."""
    s = load_scenario("lossy-v2x", ["duration_s=5"])
    result, views = inprocess_steps(s)
    return s, result, views


@pytest.fixture(scope="module")
def paper():
    s = load_scenario("paper-platoon", ["duration_s=2"])
    result, views = inprocess_steps(s)
    return s, result, views


def vehicle_inputs(s, views, *, late: dict | None = None, extra=()) -> FakeBus:
    """What the vehicles send in real time: step k's truths 1 ms after its slot, its beacons
    ``HOP_S`` after (``late``: {(sender, k): arrival} instead), ``extra`` (arrival, kind, payload,
    key) items; then the coordinator's stop."""
    late = late or {}
    items = [(T0 - 0.5, "start", encode_start(T0, "realtime"), "")]
    for view in views:
        for vid, st in view.states.items():
            items.append((T0 + view.t_s + 0.001, "truth",
                          encode_truth(Truth(vid, view.k, st.position_m, st.speed_mps, st.accel_mps2)), vid))
        for b in view.sent:
            items.append((late.get((b.sender, view.k), T0 + view.t_s + HOP_S), "tx", encode_beacon(b), b.sender))
    items.extend(extra)
    items.append((T0 + s.duration_s + 1.0, "ctl", encode_ctl("stop", "done"), ""))
    bus = FakeBus(now_unix_s=T0 - 1.0)
    for at, kind, payload, key in sorted(items, key=lambda x: x[0]):  # stable: the order of a step kept
        bus.feed(kind, payload, key, at)
    return bus


def run_channel(s, bus: FakeBus, delivery: str = "receiver"):
    ch = channel_proc.Realtime(s, delivery)
    assert run_main(channel_proc.NAME, partial(ch.run, bus)) == 0
    return ch


def deliveries(bus: FakeBus, ch, vid: str) -> list[tuple[float, Delivery]]:
    return [(clock, decode_delivery(p, ch.names)) for clock, topic, p in bus.sent if topic == f"rx/{vid}"]


def final_links(bus: FakeBus) -> list[dict]:
    return [decode_stats(p) for p in bus.published(channel_proc.STATS)][-1]["links"]


def by_step(got: list[tuple[float, Delivery]], step_s: float, n_steps: int) -> list[list]:
    """The beacons received, grouped by the first step time t_j >= their due time (pop_due(t_j))."""
    steps: list[list] = [[] for _ in range(n_steps + 1)]
    for _, m in got:
        for b, due in zip(m.beacons, m.due_s):
            j = next((j for j in range(n_steps + 1) if due <= j * step_s + DUE_EPS_S), None)
            if j is not None:
                steps[j].append(b)
    return steps


def order(beacons) -> list:
    return sorted(beacons, key=lambda b: (b.sender, b.seq))


# --- the channel --------------------------------------------------------------------------------
def test_the_channel_sends_each_step_at_once_with_the_engines_fates_and_due_times(lossy):
    s, result, views = lossy
    bus = vehicle_inputs(s, views)
    ch = run_channel(s, bus)
    assert ch.dropped == {}
    held_back = 0
    for vid in ch.ids:
        got = deliveries(bus, ch, vid)
        # one bundle per step, sent when the step's last beacon came in, with that step's beacons
        assert all(m.timing == "receiver" and len({b.seq for b in m.beacons}) == 1 for _, m in got)
        assert [clock for clock, _ in got] == [T0 + time_k + HOP_S for time_k in
                                               (m.beacons[0].gen_time_s for _, m in got)]
        assert len({m.beacons[0].seq for _, m in got}) == len(got)
        # the engine's fates: what a receiver holds by t_j is what the engine delivered by step j
        for j, (mine, view) in enumerate(zip(by_step(got, s.step_s, s.n_steps), views)):
            assert order(mine) == order(view.delivered[vid]), (vid, j)
        held_back += sum(due > b.gen_time_s + lat + 1e-12 for _, m in got
                         for b, lat, due in zip(m.beacons, m.drawn_latency_s, m.due_s))
    assert held_back > 0  # reorder false with a spread latency: the hold-back is in the due times
    # the links' counters are the engine's (age of information: sampled at the due times, not the steps)
    engine = orjson.loads(orjson.dumps([link_stats_to_wire(link.stats()) for link in result.links.values()]))
    for mine, theirs in zip(final_links(bus), engine):
        assert {k: v for k, v in mine["stats"].items() if k != "aoi_s"} == {
            k: v for k, v in theirs.items() if k != "aoi_s"}


def test_receiver_and_timed_delivery_decide_the_same_and_end_with_the_same_link_stats(lossy):
    s, _, views = lossy
    runs = {}
    for delivery in ("receiver", "timed"):
        bus = vehicle_inputs(s, views)
        ch = run_channel(s, bus, delivery)
        got = {vid: sorted((b.sender, b.seq, lat, due) for _, m in deliveries(bus, ch, vid)
                           for b, lat, due in zip(m.beacons, m.drawn_latency_s, m.due_s)) for vid in ch.ids}
        runs[delivery] = (got, final_links(bus))
    # the timed path publishes only what is due before the run's end; receiver timing sends it all
    end = s.duration_s + s.step_s
    for vid, got in runs["receiver"][0].items():
        timed = set(runs["timed"][0][vid])
        assert {g for g in got if g[3] <= end} <= timed <= set(got) and len(timed) == len(runs["timed"][0][vid])

    def no_aoi(links):  # the timed path takes the last packets off a few ms past the end (PREPARE_S)
        return [{**item, "stats": {k: v for k, v in item["stats"].items() if k != "aoi_s"}} for item in links]

    assert no_aoi(runs["receiver"][1]) == no_aoi(runs["timed"][1])


def test_receiver_timing_takes_packets_off_the_links_as_the_timed_path_does(paper):
    """The ideal link: the same age of information (the packets leave the links at their due times)."""
    s, _, views = paper
    finals = {}
    for delivery in ("receiver", "timed"):
        bus = vehicle_inputs(s, views)
        run_channel(s, bus, delivery)
        finals[delivery] = final_links(bus)
    assert finals["receiver"] == finals["timed"]
    assert [item["stats"]["aoi_s"]["max"] for item in finals["receiver"]] == pytest.approx(
        [0.1] * len(finals["receiver"]), abs=2e-9)  # (pop_due at the due time + DUE_EPS_S)


def test_a_bundle_waits_for_a_missing_sender_until_its_deadline_and_a_straggler_goes_at_once(paper):
    s, _, views = paper
    k, dt = 5, s.step_s
    slot = T0 + k * dt
    straggler = slot + 0.05  # after the bundle deadline (a quarter step)
    dup = next(b for b in views[3].sent if b.sender == "lead")
    bus = vehicle_inputs(s, views, late={("cav1", k): straggler},
                         extra=[(slot + 0.06, "tx", encode_beacon(dup), "lead")])  # a duplicate, stale
    ch = run_channel(s, bus)
    assert ch.dropped == {"tx_stale_or_duplicate": 1}
    got = deliveries(bus, ch, VID)  # cav2 hears lead, cav1, cav3 and cav4
    of_k = [(clock, m) for clock, m in got if m.beacons[0].seq == k]
    assert [clock for clock, _ in of_k] == [  # the straggler: once nothing else waits in the inbox
        pytest.approx(slot + channel_proc.BUNDLE_DEADLINE_STEPS * dt, abs=1e-9), pytest.approx(straggler, abs=1e-3)]
    assert sorted(b.sender for b in of_k[0][1].beacons) == ["cav3", "cav4", "lead"]
    assert [b.sender for b in of_k[1][1].beacons] == ["cav1"]
    assert sum(b.sender == "lead" and b.seq == 3 for _, m in got for b in m.beacons) == 1


class SlowBus(FakeBus):
    """A fake bus on which taking an item costs ``cost_s`` of wall time: a channel running behind."""

    cost_s = 0.003

    def _take(self):
        item = super()._take()
        self.clock += self.cost_s
        return item


def test_a_channel_running_behind_still_sends_one_bundle_per_step(paper):
    """Taking a step's ten items costs 30 ms, so its last beacons are taken after the bundle
    deadline; they arrived before it, so the step still goes out in one bundle per receiver."""
    s, _, views = paper
    fast = vehicle_inputs(s, views)
    bus = SlowBus(now_unix_s=T0 - 1.0)
    bus.items = fast.items
    ch = run_channel(s, bus)
    for vid in ch.ids:
        got = deliveries(bus, ch, vid)
        assert sorted(m.beacons[0].seq for _, m in got) == list(range(s.n_steps + 1)), vid  # one per step
    assert ch.bundle_lag_max_s > channel_proc.BUNDLE_DEADLINE_STEPS * s.step_s  # it did run behind


def test_stragglers_of_a_step_go_out_together(paper):
    """Two senders' beacons of step 5 come 50 ms late, back to back: after the step's bundle went
    at its deadline they follow in one more bundle, not one each."""
    s, _, views = paper
    k = 5
    late_at = T0 + k * s.step_s + 0.05
    bus = SlowBus(now_unix_s=T0 - 1.0)
    bus.items = vehicle_inputs(s, views, late={("cav1", k): late_at, ("cav3", k): late_at}).items
    ch = run_channel(s, bus)
    of_k = [m for _, m in deliveries(bus, ch, VID) if m.beacons[0].seq == k]
    assert [sorted(b.sender for b in m.beacons) for m in of_k] == [["cav4", "lead"], ["cav1", "cav3"]]


class SlowerBus(SlowBus):
    """Taking an item costs 6 ms: a step's ten items take 60 ms, so the last truths are taken after
    the sensor deadline (a quarter step after the slot) though they arrived 1 ms after the slot."""

    cost_s = 0.006


def test_a_channel_running_behind_senses_each_step_with_the_truths_that_arrived_in_time(paper):
    """The sensor deadline is judged on the input's arrival, not on the clock of a channel that
    is behind: every step's readings are made from all five truths, as in the engine."""
    s, _, views = paper
    bus = SlowerBus(now_unix_s=T0 - 1.0)
    bus.items = vehicle_inputs(s, views).items
    ch = run_channel(s, bus)
    assert "sensor_step_with_late_truths" not in ch.dropped
    for vid in ch.ids:
        got = [p for p in bus.published(f"sensor/{vid}")]
        assert got == [encode_sensor(vid, view.k, view.readings[vid]) for view in views], vid
    assert ch.bundle_lag_max_s > channel_proc.BUNDLE_DEADLINE_STEPS * s.step_s  # it did run behind


class BehindBus(SlowBus):
    """Taking an item costs 12 ms: the channel falls steps behind the clock as the run goes on."""

    cost_s = 0.012


def test_stragglers_of_a_channel_steps_behind_go_out_together(paper):
    """Three senders' beacons of step 15 come 50 ms after its slot, after its deadline, while the
    channel runs several steps behind the clock: the step is remembered until its input is past,
    so they go out together once the step is complete, not each as a step of its own."""
    s, _, views = paper
    k = 15
    late_at = T0 + k * s.step_s + 0.05
    bus = BehindBus(now_unix_s=T0 - 1.0)
    late = {("cav1", k): late_at, ("cav3", k): late_at + 0.001, ("cav4", k): late_at + 0.002}
    bus.items = vehicle_inputs(s, views, late=late).items
    ch = run_channel(s, bus)
    assert ch.bundle_lag_max_s > 3 * s.step_s  # it did run steps behind
    of_k = [m for _, m in deliveries(bus, ch, VID) if m.beacons[0].seq == k]
    assert [sorted(b.sender for b in m.beacons) for m in of_k] == [["lead"], ["cav1", "cav3", "cav4"]]


def test_a_short_latency_sends_the_bundle_ahead_of_its_due_time(paper):
    s = load_scenario("paper-platoon", ["duration_s=2", "channel.default.latency={kind: constant, value_s: 0.01}"])
    _, views = inprocess_steps(s)
    k = 5
    bus = vehicle_inputs(s, views, late={("cav1", k): T0 + k * s.step_s + 0.05})
    ch = run_channel(s, bus)
    of_k = [(clock, m) for clock, m in deliveries(bus, ch, VID) if m.beacons[0].seq == k]
    # without cav1's beacon the bundle goes BUNDLE_LEAD_S before its beacons are due (10 ms after the slot)
    assert of_k[0][0] == pytest.approx(T0 + k * s.step_s + 0.01 - channel_proc.BUNDLE_LEAD_S, abs=1e-9)


def test_a_bad_delivery_setting_is_refused(paper):
    with pytest.raises(ValueError, match="delivery"):
        channel_proc.Realtime(paper[0], "sometimes")


# --- the vehicle --------------------------------------------------------------------------------
def vehicle_run(s, bus: FakeBus, vid: str = VID):
    v = vehicle_proc.Realtime.for_scenario(s, vid)
    assert run_main(vid, partial(v.run, bus)) == 0
    return v, [decode_state(p, {vid}) for p in bus.published("state")]


def channel_to_vehicle(s, views, ch_bus: FakeBus, ch, vid: str = VID, *, shift_s: float = 0.0,
                       extra=()) -> FakeBus:
    """The vehicle's inbox: the channel's deliveries to ``vid`` as it sent them (``shift_s`` later),
    its sensor readings 1 ms after each slot, ``extra`` items, the coordinator's start and stop."""
    items = [(T0 - 0.5, "start", encode_start(T0, "realtime"), "")]
    items += [(clock + shift_s, "rx", p, vid) for clock, topic, p in ch_bus.sent if topic == f"rx/{vid}"]
    items += [(T0 + view.t_s + 0.001, "sensor", encode_sensor(vid, view.k, view.readings[vid]), vid) for view in views]
    items.extend(extra)
    items.append((T0 + s.duration_s + 1.0, "ctl", encode_ctl("stop", "done"), ""))
    bus = FakeBus(now_unix_s=T0 - 1.0)
    for at, kind, payload, key in sorted(items, key=lambda x: x[0]):
        bus.feed(kind, payload, key, at)
    return bus


def assert_engine_trajectory(got, trace, n_steps: int) -> None:
    assert [m.k for m in got] == list(range(n_steps + 1))
    for m in got:
        k = m.k
        assert (m.position_m, m.speed_mps, m.accel_mps2, m.source) == (
            trace.position_m[k], trace.speed_mps[k], trace.accel_mps2[k], trace.source[k]), k


def test_the_vehicle_releases_each_beacon_at_its_due_time_and_decides_as_the_engine(lossy):
    """Channel and vehicle together over the lossy link: the vehicle's trajectory is the engine's,
    bit for bit, and every beacon was released exactly at its due time."""
    s, result, views = lossy
    ch_bus = vehicle_inputs(s, views)
    ch = run_channel(s, ch_bus)
    for vid in ("cav1", VID, "cav4"):
        v, got = vehicle_run(s, channel_to_vehicle(s, views, ch_bus, ch, vid), vid)
        assert_engine_trajectory(got, result.traces[vid], s.n_steps)
        assert {m.source for m in got} >= {"v2x", "sensor"}  # the bursts push it onto its sensor: not trivial
        errors, late = got[-1].latency_errors, got[-1].late_deliveries
        assert errors and max(abs(x) for xs in errors.values() for x in xs) < 1e-9, (vid, errors)
        assert set(late) == set(errors) and set(late.values()) == {0}
        assert v.dropped == 0


def test_the_controller_at_step_k_sees_exactly_the_beacons_due_by_t_k(paper):
    """A beacon due 0.5 ms after t_k is released while the vehicle waits for its sensor reading of k
    (1 ms after the slot), but only step k + 1 decides on it."""
    s, _, views = paper
    k = 10
    b = next(b for b in views[k].sent if b.sender == "cav1")
    early = dataclasses.replace(b, seq=1000, gen_time_s=k * s.step_s - 0.0995)
    due = early.gen_time_s + 0.1  # t_k + 0.5 ms
    bus = FakeBus(now_unix_s=T0 - 1.0)
    bus.feed("start", encode_start(T0, "realtime"))
    bus.feed("rx", encode_delivery(Delivery(VID, (early,), (0.1,), (due,))), VID, T0 + (k - 1) * s.step_s)
    v = vehicle_proc.Realtime.for_scenario(s, VID)
    v.take(bus, bus.get("start"))
    bus.feed("sensor", encode_sensor(VID, k, views[k].readings[VID]), VID, T0 + k * s.step_s + 0.001)
    v.step(bus, k)
    assert "cav1" not in v.store  # released at t_k + 0.5 ms, not seen at t_k
    assert v.errors["cav1"] == [pytest.approx(0.0, abs=1e-9)]  # released on its due instant
    bus.feed("sensor", encode_sensor(VID, k + 1, views[k + 1].readings[VID]), VID, T0 + (k + 1) * s.step_s + 0.001)
    v.step(bus, k + 1)
    assert v.store["cav1"] == early


def test_a_late_bundle_is_released_at_once_and_counted_per_sender(lossy):
    """Every bundle 99 ms late (the latency is about 100 ms, so most are past due, never past the
    sensor reading of the step they are due at): released on arrival, counted late per sender; one
    due still ahead is held as usual."""
    s, result, views = lossy
    ch_bus = vehicle_inputs(s, views)
    ch = run_channel(s, ch_bus)
    shift = 0.099
    v, got = vehicle_run(s, channel_to_vehicle(s, views, ch_bus, ch, shift_s=shift))
    sent = deliveries(ch_bus, ch, VID)
    expected_late: dict[str, int] = {}
    last_decision = T0 + s.n_steps * s.step_s + 0.001  # what comes after it is never taken in
    for clock, m in [(clock, m) for clock, m in sent if clock + shift <= last_decision]:
        for b, due in zip(m.beacons, m.due_s):
            expected_late[b.sender] = expected_late.get(b.sender, 0) + (clock + shift > T0 + due)
    late = got[-1].late_deliveries
    assert late == expected_late and sum(late.values()) > 0 and sum(late.values()) < sum(len(m.beacons) for _, m in sent)
    for sender, xs in got[-1].latency_errors.items():  # a late one: its lateness; an on-time one: 0
        assert all(-1e-9 < x < shift for x in xs) and sum(x > 1e-9 for x in xs) == late[sender], sender


def test_duplicates_and_forged_bundles_are_dropped_and_counted(paper):
    s, result, views = paper
    ch_bus = vehicle_inputs(s, views)
    ch = run_channel(s, ch_bus)
    first = next(m for _, m in deliveries(ch_bus, ch, VID))
    b, due = first.beacons[0], first.due_s[0]
    own = dataclasses.replace(b, sender=VID)
    bad_due = orjson.loads(encode_delivery(first))
    bad_due["due_s"][0] = b.gen_time_s - 0.01  # due before it was sent
    no_timing = {k: x for k, x in orjson.loads(encode_delivery(first)).items() if k != "timing"}
    at = T0 + 0.05
    extra = [(at, "rx", encode_delivery(Delivery(VID, (b,), (0.1,), (due,))), VID),  # a duplicate beacon
             (at, "rx", encode_delivery(Delivery(VID, (own,), (0.1,), (due,))), VID),  # its own beacon
             (at, "rx", encode_delivery(Delivery("cav3", (b,), (0.1,), (due,))), VID),  # another receiver's
             (at, "rx", orjson.dumps(bad_due), VID),
             (at, "rx", orjson.dumps(no_timing), VID),
             (at, "rx", encode_delivery(Delivery(VID, (b,), (0.1,), (due,), "whenever"))[:-1] + b"}", VID)]
    v, got = vehicle_run(s, channel_to_vehicle(s, views, ch_bus, ch, extra=extra))
    assert v.dropped == 6
    assert_engine_trajectory(got, result.traces[VID], s.n_steps)  # none of it reached the controller
    assert len(got[-1].latency_errors[b.sender]) == s.n_steps  # one per beacon: the duplicate not measured


def test_the_timed_path_is_measured_the_same_way_without_holding(lossy):
    """A ``timed`` delivery is released when it comes (the channel did the timing): an early one
    shows as a negative error, a late one is counted late."""
    s, _, views = lossy
    b = views[3].sent[0]
    due = b.gen_time_s + 0.1
    bus = FakeBus(now_unix_s=T0 - 1.0)
    bus.feed("start", encode_start(T0, "realtime"))
    bus.feed("rx", encode_delivery(Delivery(VID, (b,), (0.1,), (due,), "timed")), VID, T0 + due - 0.0003)
    other = next(x for x in views[4].sent if x.sender != b.sender and x.sender != VID)
    bus.feed("rx", encode_delivery(Delivery(VID, (other,), (0.1,), (other.gen_time_s + 0.1,), "timed")), VID,
             T0 + other.gen_time_s + 0.1 + 0.0004)
    v = vehicle_proc.Realtime.for_scenario(s, VID)
    v.take(bus, bus.get("start"))
    v.pass_until(bus, T0 + 1.0, "test")
    assert v.errors[b.sender] == [pytest.approx(-0.0003, abs=1e-9)]
    assert v.errors[other.sender] == [pytest.approx(0.0004, abs=1e-9)]
    assert v.late == {b.sender: 0, other.sender: 1} and not v.pending


def test_finished_links_put_the_late_deliveries_on_the_link_stats(lossy):
    s, result, _ = lossy
    items = [{"sender": a, "receiver": r, "stats": link_stats_to_wire(link.stats())}
             for (a, r), link in result.links.items()]
    key = next(iter(result.links))
    links = finished_links(items, {key: [0.001, -0.002]}, {key: 3})
    st = links[key].stats()
    assert (st.late_deliveries, st.latency_error_p99_s) == (3, pytest.approx(0.002 - 0.01 * 0.001))
    assert st.to_json()["late_deliveries"] == 3
    other = next(k for k in links if k != key)
    assert links[other].stats().late_deliveries is None
    assert finished_links(items, {key: [0.001]})[key].stats().late_deliveries is None  # the old call
