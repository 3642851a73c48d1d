"""The channel's timed delivery over real Zenoh (127.0.0.1, scouting off), for receivers that do not
hold (docs/channel.md): the real ``testbed channel --mode realtime --delivery timed`` process, a
router and a plain Zenoh subscriber on ``rx/cav1`` in this process, the start and the beacons of
``lead`` put from here.

Ten groups of four beacons, each group's generation times 0.1 ms apart, over the ideal link (every
beacon, 100 ms): with the default window (0.5 ms) each group comes as one message, with
``--timed-window-s 0`` as four, every beacon exactly once and in order, its drawn latency 0.1 s and
its due time its generation time + 0.1 s. The beacons are put before they are generated (before t0),
so the channel's hop estimate is 0 and no message may arrive before the midpoint of its due times (load
can make one late, never early); lateness is not asserted (a benchmark's figure:
``python -m bench relay``).
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")

from testbed.bus import keys  # noqa: E402
from testbed.bus.messages import (Truth, decode_delivery, decode_stats, encode_beacon, encode_ctl,  # noqa: E402
                                  encode_start, encode_truth)
from testbed.bus.zenoh_conf import client_config, endpoint, free_port, router_config  # noqa: E402
from testbed.config.scenario import dump_yaml, scenario_from_raw  # noqa: E402
from vehicles.perception import Beacon  # noqa: E402

GROUPS, PER_GROUP, SPREAD_S = 10, 4, 1e-4
LEAD_S = 1.0  # t0 this long after the start is put; the beacons are put before it, so before they are generated


def _scenario():
    return scenario_from_raw({
        "name": "timed-delivery", "step_s": 0.1, "duration_s": 2.5,
        "vehicles": [
            {"id": "lead", "role": "scripted", "connected": True, "initial_position_m": 100.0,
             "initial_speed_mps": 15.0, "controller": {"model": "scripted"}},
            {"id": "cav1", "role": "cav", "connected": True, "initial_position_m": 0.0,
             "initial_speed_mps": 15.0, "controller": {"model": "idm"}},
        ],
    })


def _gen_s(group: int, i: int) -> float:
    return 0.2 + 0.15 * group + i * SPREAD_S


def _relay(tmp_path: Path, window: list[str]) -> tuple[list[tuple[float, object]], float, dict, str]:
    """Run the channel with ``window`` (its extra flags): the deliveries on rx/cav1 as (arrival,
    Delivery), t0, the final link stats of lead -> cav1, the channel's stderr."""
    s = _scenario()
    run_dir = tmp_path / "run"
    (run_dir / "procs").mkdir(parents=True)
    (run_dir / "scenario.yaml").write_text(dump_yaml(s))
    run_id = f"timed-{free_port()}"
    ep = endpoint(free_port())
    got: list[tuple[float, object]] = []
    stats: list[dict] = []
    lock = threading.Lock()
    up = threading.Event()
    final = threading.Event()
    sensed = threading.Event()

    def on_rx(sample) -> None:
        now = time.time()
        m = decode_delivery(sample.payload.to_bytes(), {"lead", "cav1"})
        with lock:
            got.append((now, m))

    def on_sensor(sample) -> None:
        sensed.set()

    def on_stats(sample) -> None:
        m = decode_stats(sample.payload.to_bytes())
        if m is not None and m["final"]:
            stats.append(m)
            final.set()

    with zenoh.open(router_config(ep)) as router, zenoh.open(client_config(ep)) as z, \
            z.declare_subscriber(keys.rx(run_id, "cav1"), on_rx), \
            z.declare_subscriber(keys.stats(run_id), on_stats), \
            z.declare_subscriber(keys.sensor(run_id, "cav1"), on_sensor), \
            z.liveliness().declare_subscriber(keys.alive(run_id, "channel"),
                                              lambda s: up.set() if s.kind == zenoh.SampleKind.PUT else None,
                                              history=True):
        channel = subprocess.Popen(
            [sys.executable, "-m", "testbed", "channel", "--run-dir", str(run_dir), "--run-id", run_id,
             "--connect", ep, "--mode", "realtime", "--delivery", "timed", "--max-wall-s", "60",
             "--step-timeout-s", "30", *window],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
        try:
            assert up.wait(30), "the channel's liveliness token never came"
            with z.declare_publisher(keys.start(run_id)) as p_start, \
                    z.declare_publisher(keys.tx(run_id, "lead")) as p_tx, \
                    z.declare_publisher(keys.ctl(run_id)) as p_ctl, \
                    z.declare_publisher(keys.truth(run_id, "lead")) as p_truth_lead, \
                    z.declare_publisher(keys.truth(run_id, "cav1")) as p_truth_cav1:
                for pub in (p_start, p_tx, p_truth_lead, p_truth_cav1):  # readiness: routed to the channel
                    matched = threading.Event()
                    with pub.declare_matching_listener(lambda st, ev=matched: ev.set() if st.matching else None):
                        assert pub.matching_status.matching or matched.wait(30), f"nobody takes {pub.key_expr}"
                t0 = time.time() + LEAD_S
                p_start.put(encode_start(t0, "realtime"))
                # readiness: the channel has its t0 once it senses step 0, which it does as soon
                # as both truths of step 0 are in (the start may otherwise come after the beacons:
                # another subscriber of the channel's, another thread)
                p_truth_lead.put(encode_truth(Truth("lead", 0, 100.0, 15.0, 0.0)))
                p_truth_cav1.put(encode_truth(Truth("cav1", 0, 90.0, 15.0, 0.0)))
                assert sensed.wait(30), "the channel never sensed step 0: it has no start"
                for g in range(GROUPS):
                    for i in range(PER_GROUP):
                        gen = _gen_s(g, i)
                        p_tx.put(encode_beacon(Beacon("lead", g * PER_GROUP + i, gen, 100.0 + 15.0 * gen,
                                                      15.0, 0.0, 5.0)))
                assert final.wait(30), "no final stats from the channel"
                p_ctl.put(encode_ctl("stop", "test done"))
                _, err = channel.communicate(timeout=30)
        finally:
            if channel.poll() is None:
                channel.kill()
                channel.communicate()
        del router
    assert channel.returncode == 0, err
    link = next(x["stats"] for x in stats[-1]["links"] if (x["sender"], x["receiver"]) == ("lead", "cav1"))
    return got, t0, link, err


@pytest.mark.parametrize("window, per_message", [([], PER_GROUP), (["--timed-window-s", "0"], 1)])
def test_timed_delivery_groups_close_due_times_and_never_sends_early(tmp_path, window, per_message):
    got, t0, link, err = _relay(tmp_path, window)
    assert all(m is not None for _, m in got), "a delivery that does not decode"
    beacons = [b for _, m in got for b in m.beacons]
    assert [b.seq for b in beacons] == list(range(GROUPS * PER_GROUP))  # each once, in order
    assert [len(m.beacons) for _, m in got] == [per_message] * (GROUPS * PER_GROUP // per_message)
    assert "hop latency 0 us" in err and "tx_" not in err, err  # (no truths: sensor steps counted late)
    for arrived, m in got:
        assert m.timing == "timed"
        assert m.drawn_latency_s == pytest.approx((0.1,) * len(m.beacons), abs=1e-12)
        assert m.due_s == pytest.approx(tuple(b.gen_time_s + 0.1 for b in m.beacons), abs=1e-12)
        midpoint = t0 + (min(m.due_s) + max(m.due_s)) / 2
        assert arrived >= midpoint - 1e-4, f"{(midpoint - arrived) * 1e3:.3f} ms early"
    assert (link["sent"], link["delivered"]) == (GROUPS * PER_GROUP, GROUPS * PER_GROUP)
