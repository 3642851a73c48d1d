"""The sharded channel (channel/shards.py, ``channel.shards``; testbed/procs/channel.py with ``shard``).

* the partition by receiver region: the receivers split as evenly as possible at the start (or at
  given boundaries), a position on a boundary belongs to the shard ahead, and bad counts,
  boundaries or an empty shard are clear errors;
* the scenario field: validated with the field's name and range, and a scenario with one shard
  dumps exactly as before the field existed (no ``shards`` key anywhere);
* two shards over fake buses, fed what the vehicles of an in-process run sent: each hands its own
  receivers the engine's ``rx`` bit for bit and nothing to the other's, its stats hold only its
  receivers' links, the coordinator's merge of both is the one channel's link stats, and each shard
  notes the tick each of its receivers drove out of its interval (the in-process positions say when);
* a lost vehicle is the ghost of the shard that owns it, which hands the other shard its truths:
  every vehicle's rx and the ghost's states are the one channel's, byte for byte;
* what a shard does not do yet is said: real time is refused, and so is a fault on the channel.
"""

from __future__ import annotations

import math
from functools import partial

import orjson
import pytest
from fakebus import REALTIME_T0, FakeBus, inprocess_steps, realtime_arrivals

from channel.link import link_stats_to_wire
from channel.shards import MAX_SHARDS, Partition, even_boundaries_m, partition, shard_of
from testbed.bus import keys
from testbed.bus.access import acl, shard_keys
from testbed.bus.messages import (State, Truth, decode_rx, decode_stats, encode_beacon, encode_ctl,
                                  encode_state, encode_truth)
from testbed.config.scenario import ScenarioError, channel_names, channel_partition, dump_yaml, load_scenario
from testbed.procs import run_main
from testbed.procs.channel import SENSOR_DEADLINE_STEPS, STATS, Lockstep, Realtime, shard_problem
from testbed.procs.coordinator import _merge_shards, _shard_index


# --- the partition ------------------------------------------------------------------------------
def test_the_receivers_split_as_evenly_as_possible_halfway_between_neighbours():
    ids = ["a", "b", "c", "d", "e"]
    xs = [80.0, 60.0, 40.0, 20.0, 0.0]
    p = partition(ids, xs, 2)
    assert p.bounds_m == (30.0,)  # round(5/2) = 2 behind it, 3 ahead
    assert p.owned == (("d", "e"), ("a", "b", "c"))  # in the order given
    assert p.interval_m(0) == (-math.inf, 30.0) and p.interval_m(1) == (30.0, math.inf)
    assert p.owner("e") == 0 and p.owner("a") == 1
    ten = partition([f"v{i}" for i in range(10)], [10.0 * i for i in range(10)], 3)
    assert ten.bounds_m == (25.0, 65.0)  # cuts after round(10/3) = 3 and round(20/3) = 7 receivers
    assert [len(o) for o in ten.owned] == [3, 4, 3]
    assert partition(ids, xs, 1) == Partition(1, (), (tuple(ids),))
    assert even_boundaries_m(xs, 5) == (10.0, 30.0, 50.0, 70.0)  # one receiver each


def test_a_position_on_a_boundary_is_the_shard_ahead_and_given_boundaries_are_used():
    assert [shard_of(x, (30.0, 60.0)) for x in (29.999, 30.0, 59.0, 60.0, 1e6)] == [0, 1, 1, 2, 2]
    p = partition(["a", "b", "c"], [0.0, 50.0, 100.0], 2, (10.0,))
    assert p.bounds_m == (10.0,) and p.owned == (("a",), ("b", "c"))


@pytest.mark.parametrize("n, bounds, match", [
    (0, None, r"shards must be an integer in 1\.\.3"),
    (4, None, r"in 1\.\.3 \(at most one shard per receiver"),
    (True, None, "an integer"),
    (2, (10.0, 20.0), "2 shards need 1 boundaries, got 2"),
    (3, (60.0, 20.0), "strictly increasing"),
    (2, (math.nan,), "finite"),
    (2, (200.0,), r"shard\(s\) \[1\] would own no receiver"),
])
def test_bad_counts_and_boundaries_are_clear_errors(n, bounds, match):
    with pytest.raises(ValueError, match=match):
        partition(["a", "b", "c"], [0.0, 50.0, 100.0], n, bounds)


def test_no_more_shards_than_the_limit_and_receivers_at_one_position_cannot_be_split():
    many = [f"v{i}" for i in range(MAX_SHARDS + 1)]
    with pytest.raises(ValueError, match=f"in 1..{MAX_SHARDS}"):
        partition(many, [float(i) for i in range(len(many))], MAX_SHARDS + 1)
    with pytest.raises(ValueError, match="same position"):
        even_boundaries_m([0.0, 5.0, 5.0, 9.0], 2)


# --- the scenario field ----------------------------------------------------------------------------
def test_one_shard_dumps_as_before_and_two_are_kept():
    s = load_scenario("paper-platoon")
    assert s.channel.shards == 1 and "shard" not in dump_yaml(s) and "shards" not in s.model_dump()["channel"]
    s2 = load_scenario("paper-platoon", ["channel.shards=2"])
    assert s2.model_dump()["channel"]["shards"] == 2 and "shards: 2" in dump_yaml(s2)
    assert load_scenario("paper-platoon", ["channel.shards=1"]).model_dump() == s.model_dump()
    assert channel_partition(s2).owned == (("cav3", "cav4"), ("lead", "cav1", "cav2"))
    given = load_scenario("paper-platoon", ["channel.shards=2", "channel.shard_boundaries_m=[50]"])
    assert channel_partition(given).owned == (("cav2", "cav3", "cav4"), ("lead", "cav1"))  # cav1 at 60 m
    assert channel_names(1) == ("channel",) and channel_names(3) == ("channel-0", "channel-1", "channel-2")


@pytest.mark.parametrize("sets, problem", [
    (["channel.shards=0"], "channel.shards: Input should be greater than or equal to 1"),
    (["channel.shards=65"], "channel.shards: Input should be less than or equal to 64"),
    (["channel.shards=6"], "channel.shards: at most one shard per vehicle: 1..5, got 6"),
    (["channel.shards=2", "channel.shard_boundaries_m=[10, 20]"],
     "channel.shard_boundaries_m: 2 shards need 1 boundaries, got 2"),
    (["channel.shards=2", "channel.shard_boundaries_m=[500]"], "channel.shard_boundaries_m: shard(s) [1] would own"),
    (["channel.shard_boundaries_m=[10]"], "channel.shard_boundaries_m: only with channel.shards > 1"),
    (["channel.shards=2", "faults=[{process: channel, action: pause, at_s: 5, pause_s: 1}]"],
     "faults.0.process: with channel.shards > 1 there is no process 'channel'"),
])
def test_the_scenario_field_is_validated_naming_the_field(sets, problem):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-platoon", sets)
    assert any(problem in p for p in exc.value.problems), exc.value.problems


def test_a_shard_process_is_started_as_one_of_the_scenarios_shards():
    s2 = load_scenario("paper-platoon", ["channel.shards=2"])
    assert shard_problem(s2, 1) is None and shard_problem(s2, 0) is None
    assert "--shard 0..1" in shard_problem(s2, None) and "--shard 0..1" in shard_problem(s2, 2)
    assert "one shard" in shard_problem(load_scenario("paper-platoon"), 0)
    assert shard_problem(load_scenario("paper-platoon"), None) is None


def test_a_shard_may_publish_only_its_own_receivers_keys():
    mine = shard_keys("r1", ("cav3", "cav4"))
    assert mine == [keys.stats("r1")] + [key for vid in ("cav3", "cav4") for key in (
        keys.rx("r1", vid), keys.sensor("r1", vid), keys.state("r1", vid), keys.truth("r1", vid))]
    doc = acl("r1", ["lead", "cav3", "cav4"], extra_users=("channel-0",), shards={"channel-0": ("cav3", "cav4")})
    rule = next(r for r in doc["rules"] if r["id"] == "publish-channel-0")
    assert rule["key_exprs"] == mine
    plain = acl("r1", ["lead", "cav3", "cav4"], extra_users=("launcher",))
    assert not any(r["id"] == "publish-launcher" for r in plain["rules"])


# --- two shards over fake buses -------------------------------------------------------------------
@pytest.fixture(scope="module")
def lossy2():
    s = load_scenario("lossy-v2x", ["duration_s=5", "channel.shards=2"])
    result, views = inprocess_steps(s)
    return s, result, views


def feed_run(bus: FakeBus, views) -> None:
    for view in views:
        for vid, st in view.states.items():
            bus.feed("truth", encode_truth(Truth(vid, view.k, st.position_m, st.speed_mps, st.accel_mps2)), vid)
        for b in view.sent:
            bus.feed("tx", encode_beacon(b), b.sender)
    bus.feed("ctl", encode_ctl("stop", "done"), at_unix_s=bus.clock + 1.0)


def wire(result) -> list[dict]:
    return orjson.loads(orjson.dumps([{"sender": a, "receiver": b, "stats": link_stats_to_wire(link.stats())}
                                      for (a, b), link in result.links.items()]))


def test_two_shards_decide_their_own_receivers_links_and_merge_into_the_one_channels(lossy2):
    s, result, views = lossy2
    p = channel_partition(s)
    assert p.owned == (("cav3", "cav4"), ("lead", "cav1", "cav2"))
    finals = {}
    for i in range(2):
        bus = FakeBus()
        feed_run(bus, views)
        ch = Lockstep(s, shard=i)
        assert run_main(ch.name, partial(ch.run, bus)) == 0
        for vid in ch.ids:
            got = [decode_rx(x, ch.names) for x in bus.published(f"rx/{vid}")]
            if vid in p.owned[i]:  # the engine's rx, bit for bit
                assert [m.k for m in got] == list(range(s.n_steps + 1))
                assert [m.beacons for m in got] == [tuple(view.delivered[vid]) for view in views], vid
                assert [m.reading for m in got] == [view.readings[vid] for view in views], vid
            else:
                assert got == [], (i, vid)  # another shard's receiver
        stats = [decode_stats(x) for x in bus.published(STATS)]
        final = stats[-1]
        assert final["final"] and _shard_index(final, channel_names(2)) == i
        assert {item["receiver"] for item in final["links"]} == set(p.owned[i])
        # every connected sender's link to each receiver it owns: 4 senders each (5 vehicles, all connected)
        assert len(final["links"]) == 4 * len(p.owned[i])
        # the first tick a receiver is at or past its interval's end, from the in-process positions
        lo, hi = p.interval_m(i)
        want = {}
        for view in views:
            for vid in p.owned[i]:
                if vid not in want and not lo <= view.states[vid].position_m < hi:
                    want[vid] = view.k
        assert final["shard"]["crossed"] == want
        finals[i] = final
    assert finals[0]["shard"]["crossed"] and not finals[1]["shard"]["crossed"]  # a platoon drives forward
    index = {vid: i for i, vid in enumerate(v.id for v in s.vehicles)}
    merged = _merge_shards(finals, channel_names(2), index, s.n_steps)
    assert merged["links"] == wire(result)  # the one channel's links, in its order, the same numbers
    assert sum(item["stats"]["lost_loss"] for item in merged["links"]) > 0  # a lossy run
    assert merged["shards"]["channel-0"]["links"] == 8 and merged["shards"]["channel-1"]["links"] == 12
    clash = {0: finals[0], 1: {**finals[1], "shard": {**finals[1]["shard"], "receivers": ["cav3", "lead", "cav1",
                                                                                          "cav2"]}}}
    assert _merge_shards(clash, channel_names(2), index, s.n_steps) is None  # two shards claim cav3
    foreign = {**finals[1], "shard": {**finals[1]["shard"], "receivers": ["lead"]}}
    assert _shard_index(foreign, channel_names(2)) is None  # links of receivers it does not own


def feed_with_victim(bus: FakeBus, result, views, victim: str, j: int, ghost_truths: dict | None = None) -> None:
    """The run's messages with ``victim``'s process dead after its state of tick j-1 (its token
    goes); ``ghost_truths`` (a non-owning shard): the owning shard's truths of the ghost, by tick."""
    tr = result.traces[victim]
    for view in views:
        k = view.k
        if k == j:
            bus.feed("gone", b"", victim)
        for vid, st in view.states.items():
            if vid != victim or k < j:
                bus.feed("truth", encode_truth(Truth(vid, k, st.position_m, st.speed_mps, st.accel_mps2)), vid)
            elif ghost_truths is not None:
                bus.feed("truth", ghost_truths[k], vid)
        for b in view.sent:
            if b.sender != victim or k < j:
                bus.feed("tx", encode_beacon(b), b.sender)
        if k < j:
            bus.feed("state", encode_state(State(victim, k, view.t_s, tr.position_m[k], tr.speed_mps[k],
                                                 tr.accel_mps2[k], tr.source[k], tr.bound[k], {},
                                                 speed_next_mps=tr.speed_mps[k + 1])), victim)
    bus.feed("ctl", encode_ctl("stop", "done"), at_unix_s=bus.clock + 1.0)


@pytest.mark.parametrize("victim", ["cav2", "cav3"])  # owned by the front shard, by the rear one
def test_a_lost_vehicle_is_the_ghost_of_its_shard_and_every_shard_gives_the_one_channels_numbers(lossy2, victim,
                                                                                                  capsys):
    s, result, views = lossy2
    j = 20  # its process dies after its state of tick 19
    p = channel_partition(s)
    owner = p.owner(victim)
    single_bus = FakeBus()
    feed_with_victim(single_bus, result, views, victim, j)
    single = Lockstep(s)  # shard None: the one channel
    assert run_main(single.name, partial(single.run, single_bus)) == 0
    buses, chans = {}, {}
    for i in (owner, 1 - owner):  # the owner first: the other shard takes its ghost's truths
        bus = FakeBus()
        ghost_truths = None
        if i != owner:
            ghost_truths = {orjson.loads(x)["k"]: x for x in buses[owner].published(f"truth/{victim}")}
        feed_with_victim(bus, result, views, victim, j, ghost_truths)
        ch = Lockstep(s, shard=i)
        assert run_main(ch.name, partial(ch.run, bus)) == 0
        buses[i], chans[i] = bus, ch
    # the owner steps the ghost exactly as the one channel does, and hands its truths to the other shard
    assert buses[owner].published(f"state/{victim}") == single_bus.published(f"state/{victim}")
    assert len(single_bus.published(f"state/{victim}")) == s.n_steps + 1 - j
    assert sorted(orjson.loads(x)["k"] for x in buses[owner].published(f"truth/{victim}")) == list(
        range(j, s.n_steps + 1))
    assert buses[1 - owner].published(f"state/{victim}") == [] and chans[1 - owner].remote_lost == {victim}
    for vid in single.ids:  # every vehicle's rx, from its shard, byte for byte the one channel's
        assert buses[p.owner(vid)].published(f"rx/{vid}") == single_bus.published(f"rx/{vid}"), vid
    finals = {i: decode_stats(buses[i].published(STATS)[-1]) for i in (0, 1)}
    index = {vid: n for n, vid in enumerate(single.ids)}
    merged = _merge_shards(finals, channel_names(2), index, s.n_steps)
    assert merged["links"] == decode_stats(single_bus.published(STATS)[-1])["links"]
    assert merged["ghosts"] == {victim: j} and chans[0].dropped == chans[1].dropped == {}
    assert f"vehicle {victim} lost; its shard steps it as a ghost" in capsys.readouterr().err


# --- real time: the same arrivals, the same bundles --------------------------------------------------


@pytest.mark.parametrize("delivery", ["receiver", "timed"])
def test_in_real_time_each_shard_sends_its_receivers_what_the_one_channel_sends(lossy2, delivery):
    s, _, views = lossy2
    p = channel_partition(s)
    single_bus = realtime_arrivals(s, views)
    single = Realtime(s, delivery)
    assert run_main(single.name, partial(single.run, single_bus)) == 0
    finals = {}
    for i in range(2):
        bus = realtime_arrivals(s, views)
        ch = Realtime(s, delivery, shard=i)
        assert run_main(ch.name, partial(ch.run, bus)) == 0
        for vid in single.ids:  # the same bundles (fates, drawn latencies, due times) and readings, or none
            for topic in (f"rx/{vid}", f"sensor/{vid}"):
                mine = [(at, x) for at, tp, x in bus.sent if tp == topic]
                want = [(at, x) for at, tp, x in single_bus.sent if tp == topic] if vid in p.owned[i] else []
                assert [x for _, x in mine] == [x for _, x in want], (i, topic)
                # sent when the one channel sends them; timed: a delivery to within the fake clock's
                # polling (1 ms), a reading of step k by its deadline (the one channel sleeps until the
                # due times of every receiver's deliveries, a shard only of its own: it senses at
                # other moments, the same readings)
                if delivery == "receiver":
                    assert [at for at, _ in mine] == [at for at, _ in want], (i, topic)
                elif topic.startswith("rx"):
                    assert all(abs(a - b) <= 1e-3 for (a, _), (b, _) in zip(mine, want)), (i, topic)
                else:
                    assert all(at <= REALTIME_T0 + (k + SENSOR_DEADLINE_STEPS) * s.step_s + 1e-3
                               for k, (at, _) in enumerate(mine)), (i, topic)
        finals[i] = decode_stats(bus.published(STATS)[-1])
        assert {item["receiver"] for item in finals[i]["links"]} == set(p.owned[i])
    assert sum(len(single_bus.published(f"rx/{vid}")) for vid in single.ids) > 0
    index = {vid: n for n, vid in enumerate(single.ids)}
    merged = _merge_shards(finals, channel_names(2), index, s.n_steps)
    assert merged["links"] == decode_stats(single_bus.published(STATS)[-1])["links"]
