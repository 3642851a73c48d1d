"""The real-time channel's vectorised pass (``Realtime(..., vectorised=True)``, the default) against
its per-link path (``vectorised=False``: one ``Link.send`` per link as each beacon comes), over the
fake bus: for the same inputs every packet gets the same fate, drawn latency and due time, every
receiver the same bundles, and the run ends with the same link stats (age of information included),
for each drop model, range and outage losses, reorder true and false, a late sender and a lost one.
"""

from __future__ import annotations

from functools import partial

import pytest
from fakebus import FakeBus, inprocess_steps

from testbed.bus.messages import (Delivery, Truth, decode_delivery, decode_stats, encode_beacon, encode_ctl,
                                  encode_delivery, encode_start, encode_truth)
from testbed.config.scenario import load_scenario
from testbed.procs import run_main
from testbed.procs import channel as channel_proc

T0 = 2000.0

CASES = {
    "gilbert_elliott-lognormal-hold": [],  # lossy-v2x as it is: PDR 0.8, GE bursts, lognormal, reorder false
    "bernoulli-reorder": ["channel.default.drops={kind: bernoulli}", "channel.default.reorder=true",
                          "channel.default.latency={kind: uniform, low_s: 0.02, high_s: 0.15}"],
    "empirical-constant": ["channel.default.drops={kind: empirical, burst_len: [1, 2, 5], prob: [0.5, 0.3, 0.2]}",
                           "channel.default.latency={kind: constant, value_s: 0.05}"],
    "range-outage": ["channel.default.range_m=25", "channel.default.outages_s=[[1.0, 1.6], [3.2, 3.3]]"],
}


def inputs(s, views, late: dict, gone: tuple[str, float] | None) -> FakeBus:
    """Truths 1 ms after each slot, beacons 2 ms after (``late``: {(sender, k): arrival}); a
    vehicle whose token goes (``gone``: (id, when)) sends nothing after."""
    items = [(T0 - 0.5, "start", encode_start(T0, "realtime"), "")]
    for view in views:
        for vid, st in view.states.items():
            if gone and vid == gone[0] and T0 + view.t_s >= gone[1]:
                continue
            items.append((T0 + view.t_s + 0.001, "truth",
                          encode_truth(Truth(vid, view.k, st.position_m, st.speed_mps, st.accel_mps2)), vid))
        for b in view.sent:
            if gone and b.sender == gone[0] and T0 + view.t_s >= gone[1]:
                continue
            items.append((late.get((b.sender, view.k), T0 + view.t_s + 0.002), "tx", encode_beacon(b), b.sender))
    if gone:
        items.append((gone[1], "gone", b"", gone[0]))
    items.append((T0 + s.duration_s + 1.0, "ctl", encode_ctl("stop", "done"), ""))
    bus = FakeBus(now_unix_s=T0 - 1.0)
    for at, kind, payload, key in sorted(items, key=lambda x: x[0]):
        bus.feed(kind, payload, key, at)
    return bus


def run(s, views, vectorised: bool, late=None, gone=None):
    bus = inputs(s, views, late or {}, gone)
    ch = channel_proc.Realtime(s, vectorised=vectorised)
    assert run_main(channel_proc.NAME, partial(ch.run, bus)) == 0
    got = {vid: [(clock, decode_delivery(p, ch.names)) for clock, topic, p in bus.sent if topic == f"rx/{vid}"]
           for vid in ch.ids}
    stats = [decode_stats(p) for p in bus.published(channel_proc.STATS)]
    return ch, got, stats


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_vectorised_pass_decides_as_the_links_do(case):
    s = load_scenario("lossy-v2x", ["duration_s=5", *CASES[case]])
    _, views = inprocess_steps(s)
    late = {("cav1", 7): T0 + 0.7 + 0.05, ("cav3", 12): T0 + 1.2 + 0.3, ("lead", 20): T0 + 2.0 + 0.04}
    gone = ("cav3", T0 + 4.05)
    per_link = run(s, views, False, late, gone)
    vec = run(s, views, True, late, gone)
    assert vec[0].vectorised and not per_link[0].vectorised and set(vec[0].ghosts) == {"cav3"}
    assert vec[0].dropped == per_link[0].dropped
    for vid in per_link[0].ids:  # the same bundles at the same times, the same beacons, drawn and due times
        assert [(c, m.beacons, m.drawn_latency_s, m.due_s) for c, m in vec[1][vid]] == [
            (c, m.beacons, m.drawn_latency_s, m.due_s) for c, m in per_link[1][vid]], vid
    assert vec[2] == per_link[2]  # every stats message: the periodic counters and the final stats
    final = vec[2][-1]["links"]
    lost = {k: sum(item["stats"]["lost_" + k] for item in final) for k in ("range", "outage", "loss")}
    assert lost["range"] + lost["outage"] + lost["loss"] > 0  # something is lost: not a trivial case
    if case == "range-outage":
        assert lost["range"] > 0 and lost["outage"] > 0


def test_a_bundle_encoded_from_shared_beacons_is_encode_delivery():
    s = load_scenario("lossy-v2x", ["duration_s=1"])
    _, views = inprocess_steps(s)
    bs = views[3].sent[:3]
    drawn, due = [0.1, 0.0931, 0.12345678901234], [0.4, 0.3931, 0.42345678901234]
    assert channel_proc.delivery_bytes("cav2", [channel_proc.beacon_bytes(b) for b in bs], drawn, due,
                                       "receiver") == encode_delivery(Delivery("cav2", tuple(bs), tuple(drawn),
                                                                               tuple(due)))
    with pytest.raises(ValueError):
        channel_proc.delivery_bytes("cav2", [], [float("nan")], [1.0], "receiver")
