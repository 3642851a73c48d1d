"""``testbed recorder``: records a whole multi-process run into ``run.mcap`` and Rerun.

It subscribes to ``v2x/<run>/**`` with a callback that only enqueues the key and the payload
bytes (the publishers never wait on it), and writes MCAP and Rerun from its main thread at a lower
scheduling priority (``NICE``), so it never takes CPU from the vehicles when the cores are busy.
Its liveliness token ``alive/recorder`` is declared only after its subscriber, and the coordinator
(``--expect recorder``) waits for it before tick 0, so nothing of the run is missed.

It finishes on the coordinator's ``ctl`` or when the coordinator's liveliness token goes (after
draining what is still in flight: at most ``DRAIN_S``), on SIGINT/SIGTERM, or at ``--max-wall-s``: on every path it closes the MCAP file
(summary section) and the Rerun sinks, writes ``procs/recorder.json`` (messages per topic, dropped
payloads, backlog) and exits 0 (1 only for a wall-clock limit or a lost launcher). With
``--rerun serve`` it keeps the web viewer up after the run until SIGINT/SIGTERM.

A full disk: the MCAP writer keeps a space reserve beside run.mcap (testbed/record/mcap_io.py); when
the disk is full the recorder closes run.mcap at once from that reserve (a complete file with its
summary, which any MCAP reader opens), goes on taking the run's messages only to count the steps it
could not record, and at the end exits 1 saying how many steps of the run run.mcap holds
(``disk_full`` in recorder.json).
"""

from __future__ import annotations

import os
import queue
import time
from pathlib import Path

import zenoh

from testbed.bus import keys
from testbed.bus.keys import COORDINATOR
from testbed.bus.messages import decode_ctl
from testbed.common.rundir import disk_full, write_json_atomic
from testbed.procs import Inbox, ProcessExit, ProcOptions, log, run_main

NAME = keys.RECORDER
NICE = 10
DRAIN_S = 2.0  # after ctl: keep taking what is still in flight until quiet for QUIET_S, at most this long
DRAIN_MAX_S = 60.0  # ... and the backlog already queued, at most this long in all
QUIET_S = 0.2
POLL_S = 0.25
BATCH = 100  # lockstep: the writing thread is woken once this many messages came (or after POLL_S)


def main(opts: ProcOptions, rerun: str) -> int:
    from testbed.record.viewer import parse_rerun

    try:
        target = parse_rerun(rerun)
    except ValueError as exc:
        log(NAME, str(exc))
        return 2
    return run_main(NAME, lambda: record(opts, target), Path(opts.run_dir))


def record(opts: ProcOptions, target) -> int:
    from testbed.record.recording import Recording, RecordingExists
    from testbed.record.topics import bus_kind
    from testbed.record.viewer import RerunTarget, WebViewer, resolve, wait_for_interrupt

    started = time.perf_counter()
    s = opts.load_scenario()
    run_dir = Path(opts.run_dir)
    (run_dir / "procs").mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    target = resolve(target, notes)
    for note in notes:
        log(NAME, f"note: {note}")
    # lockstep: the run's messages wake the writing thread in batches (testbed.procs.Fifo); real time
    # (a live viewer) and the end of the run (ctl, the coordinator's token) at once
    batch = BATCH if opts.mode == "lockstep" else 1
    inbox = Inbox(max_wall_s=opts.max_wall_s, step_timeout_s=opts.step_timeout_s, counted=("bus",))
    inbox.install_signals()
    q = inbox.q
    run_id = opts.run_id

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        q.put(("ctl" if key.endswith("/ctl") else "bus", (key, sample.payload.to_bytes())))

    def on_coordinator(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            q.put(("coordinator_gone", None))

    viewer = None
    if target.mode == "serve":
        viewer = WebViewer(log=run_dir / "procs" / "rerun-viewer.log")
        print(f"[{NAME}] Rerun web viewer: {viewer.url}", flush=True)
        target = RerunTarget("connect", viewer.grpc_url)
    info: dict = {"run_id": run_id, "mode": opts.mode, "rerun": target.mode}
    backlog_max = 0
    cut = 0  # the run's messages still queued when the writing was cut short (``unrecorded``)
    try:
        rec = Recording(s, run_dir, run_id, opts.mode, target, go_on_when_full=True)
    except RecordingExists as exc:
        log(NAME, str(exc))
        if viewer is not None:
            viewer.close()
        return 2
    if rec.mcap.reserve_error:
        info["reserve_error"] = rec.mcap.reserve_error
        log(NAME, f"WARNING: no space reserve for run.mcap ({rec.mcap.reserve_error}): a full disk will leave it "
                  "without its summary, for `testbed recover`")
    try:
        with opts.open_session() as session, session.declare_subscriber(keys.everything(run_id), on_sample), \
                session.liveliness().declare_subscriber(keys.alive(run_id, COORDINATOR), on_coordinator), \
                session.liveliness().declare_token(keys.alive(run_id, NAME)):
            # Lower the priority of this (the writing) thread only, after the session is open: Zenoh's
            # I/O threads, which only enqueue bytes, keep the normal priority and drain the sockets
            # at once, so a busy recorder never back-pressures the publishers (congestion control
            # BLOCK) through the router. Linux nice values are per thread.
            try:
                os.nice(NICE)
            except OSError:
                pass
            ctl_at = None
            last_item = time.monotonic()
            while True:
                now = time.monotonic()
                if ctl_at is not None and drained(q, now, ctl_at, last_item):
                    if now - ctl_at > DRAIN_MAX_S:  # cut: what is still queued is not recorded
                        cut = unrecorded(q)  # (not what comes after a clean drain: after the run)
                    break
                inbox.check("waiting for the run's messages")
                try:
                    item = q.take(QUIET_S / 2 if ctl_at is not None else POLL_S, 1 if ctl_at is not None else batch)
                except queue.Empty:
                    continue
                last_item = time.monotonic()
                if item[0] == "coordinator_gone":
                    if ctl_at is None:
                        log(NAME, "the coordinator is gone: closing the recording")
                        ctl_at = last_item
                        info["finished"] = "coordinator gone"
                    continue
                backlog_max = max(backlog_max, q.qsize())
                key, payload = item[1]
                kind, who = bus_kind(key, run_id)
                rec.bus(kind, who, payload)
                if rec.mcap.disk_full and "disk_full" not in info:
                    info["disk_full"] = close_on_full_disk(rec, run_dir)
                # only a decoded, valid command ends the recording (any payload on the key did)
                if kind == "ctl" and info.get("finished") != "ctl":
                    if decode_ctl(payload) is None:
                        info["ctl_ignored"] = info.get("ctl_ignored", 0) + 1  # malformed: counted, dropped
                    else:  # (also after the coordinator's token went: the two take different paths)
                        ctl_at = ctl_at or time.monotonic()
                        info["finished"] = "ctl"
    except ProcessExit as exc:
        info["finished"] = exc.reason
        cut = unrecorded(q)  # a signal or a limit while it was still writing
        if exc.code != 0:
            raise
    finally:
        rec.close()
        info.update({"messages": dict(sorted(rec.mcap.counts.items())), "dropped": dict(rec.dropped),
                     "backlog_max": backlog_max, "unrecorded": cut, "wall_s": time.perf_counter() - started})
        if "disk_full" in info:
            recorded, seen = rec.steps()
            info["disk_full"].update({"steps_recorded": recorded, "steps_seen": seen, "n_steps": s.n_steps + 1,
                                      "messages_lost": rec.mcap.lost})
        try:
            write_json_atomic(run_dir / "procs" / "recorder.json", info)
        except OSError as exc:
            if disk_full(exc, run_dir) is None or "disk_full" not in info:
                raise
            log(NAME, f"procs/recorder.json not written: {exc.strerror}")
        log(NAME, f"done: {sum(rec.mcap.counts.values())} messages on {len(rec.mcap.counts)} topics, "
                  f"dropped {dict(rec.dropped) or 'none'}, backlog max {backlog_max}"
                  f"{f', {cut} not recorded (still queued when it stopped)' if cut else ''}")
        if viewer is not None:
            try:
                if info.get("finished") in ("ctl", "coordinator gone"):
                    wait_for_interrupt(f"[{NAME}] the run is over; the web viewer stays at {viewer.url}",
                                       inbox.stop)
            finally:
                viewer.close()
    if "disk_full" in info:
        d = info["disk_full"]
        raise ProcessExit(1, f"{d['message']}; it holds steps 0..{d['steps_recorded'] - 1} of the "
                             f"{d['steps_seen']} steps seen ({d['n_steps']} in the scenario): "
                             f"{d['steps_seen'] - d['steps_recorded']} step(s) and {d['messages_lost']} "
                             "message(s) not recorded")
    if info["unrecorded"] and info.get("finished") in ("ctl", "coordinator gone"):
        raise ProcessExit(1, f"{info['unrecorded']} message(s) of the run were still queued after {DRAIN_MAX_S:.0f} s "
                             f"of writing what was queued at the end (the recorder was behind by up to "
                             f"{backlog_max} messages): run.mcap lacks them (docs/performance.md, \"scale\")")
    return 0


def drained(q, now: float, ctl_at: float, last_item: float) -> bool:
    """After the end (ctl) or the coordinator's loss at ``ctl_at``: done once what is queued is
    written (a busy recorder is seconds behind) and no straggler came for ``QUIET_S`` (or
    ``DRAIN_S`` passed), and in any case ``DRAIN_MAX_S`` after it: what is queued then is not
    recorded (``unrecorded``; the recorder exits 1)."""
    if now - ctl_at > DRAIN_MAX_S:
        return True
    return q.empty() and (now - last_item > QUIET_S or now - ctl_at > DRAIN_S)


def unrecorded(q) -> int:
    """The run's bus messages still in the queue (not the liveliness notices)."""
    with q.mutex:
        return sum(1 for item in q.queue if item[0] in ("bus", "ctl"))


def close_on_full_disk(rec, run_dir: Path) -> dict:
    """The disk is full: finish run.mcap now, from its reserve (before anything else takes the space)."""
    import shutil

    rec.mcap.close()
    recorded, seen = rec.steps()
    try:
        usage = shutil.disk_usage(run_dir)
        space = f"{usage.free / 2**20:.1f} MiB free of {usage.total / 2**20:.1f} MiB after closing it"
    except OSError:
        space = "free space unknown"
    message = (f"no space left on the device writing {rec.mcap.path}: closed it from its space reserve "
               f"({space}), a complete MCAP file any reader opens")
    log(NAME, f"{message}; steps 0..{recorded - 1} recorded; the run goes on unrecorded")
    return {"message": message, "at_step": recorded}
