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
* what a shard does not do yet is said: a lost vehicle stops it (exit 1), real time is refused.
"""

from __future__ import annotations

import math
from functools import partial

import orjson
import pytest
from fakebus import FakeBus, inprocess_steps

from channel.link import link_stats_to_wire
from channel.shards import MAX_SHARDS, Partition, even_boundaries_m, partition, shard_of
from testbed.bus import keys
from testbed.bus.access import acl, shard_keys
from testbed.bus.messages import decode_rx, decode_stats, encode_beacon, encode_ctl, encode_truth, Truth
from testbed.config.scenario import ScenarioError, channel_names, channel_partition, dump_yaml, load_scenario
from testbed.procs import run_main
from testbed.procs.channel import STATS, Lockstep, shard_problem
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
    (["channel.shards=2", "faults=[{process: cav2, action: kill, at_s: 5}]"],
     "faults.0.process: with channel.shards > 1 a lost vehicle is not handled yet"),
    (["channel.shards=2", "faults=[{process: channel, action: pause, at_s: 5, pause_s: 1}]"],
     "faults.0.process: with channel.shards > 1 there is no process 'channel'"),
])
def test_the_scenario_field_is_validated_naming_the_field(sets, problem):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-platoon", sets)
    assert any(problem in p for p in exc.value.problems), exc.value.problems


def test_a_shard_process_is_started_as_one_and_only_in_lockstep():
    s2 = load_scenario("paper-platoon", ["channel.shards=2"])
    assert shard_problem(s2, "lockstep", 1) is None
    assert "real time with shards is not built" in shard_problem(s2, "realtime", 0)
    assert "--shard 0..1" in shard_problem(s2, "lockstep", None) and "--shard 0..1" in shard_problem(s2, "lockstep", 2)
    assert "one shard" in shard_problem(load_scenario("paper-platoon"), "lockstep", 0)
    assert shard_problem(load_scenario("paper-platoon"), "realtime", None) is None


def test_a_shard_may_publish_only_its_own_receivers_keys():
    mine = shard_keys("r1", ("cav3", "cav4"))
    assert mine == [keys.stats("r1"), keys.rx("r1", "cav3"), keys.sensor("r1", "cav3"), keys.state("r1", "cav3"),
                    keys.rx("r1", "cav4"), keys.sensor("r1", "cav4"), keys.state("r1", "cav4")]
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


def test_a_shard_stops_the_run_when_a_vehicle_is_lost(lossy2, capsys):
    s, _, views = lossy2
    bus = FakeBus()
    feed_run(bus, views[:3])
    bus.items.pop()  # the stop
    bus.feed("gone", b"", "cav1")
    ch = Lockstep(s, shard=1)
    assert run_main(ch.name, partial(ch.run, bus)) == 1
    assert "vehicle cav1 lost: a sharded channel does not step a lost vehicle as a ghost yet" in capsys.readouterr().err
