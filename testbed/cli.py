"""The ``testbed`` command line (docs/interface.md). Exit status: 0 ok, 1 failed, 2 bad input,
3 a realtime run whose timing fidelity was degraded, under ``testbed run --strict-timing``."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
EXIT_TIMING_DEGRADED = 3  # testbed run --strict-timing: a realtime run marked timing_degraded
MODES = ("inprocess", "lockstep", "realtime")
NOT_BUILT: dict[str, str] = {}  # commands announced but not built yet (none at present)
RERUN_HELP = "none|save|spawn|serve|URL"


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a scenario file or a built-in name (e.g. paper-platoon)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                   help="override a scenario field by dotted path (vehicles by id), repeatable")


# the single processes' subcommands (``_process_parsers``): their parser is built without the others',
# which import the sweep and compose modules (pydantic models), so a vehicle process stays lean
PROCESS_COMMANDS = frozenset({"vehicle", "channel", "coordinator", "recorder", "viewer", "router"})


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; for a ``command`` of ``PROCESS_COMMANDS``, only the processes' subcommands."""
    from testbed import version

    parser = argparse.ArgumentParser(prog="testbed", description="V2X platoon testbed (IADM / IDM)")
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    if command in PROCESS_COMMANDS:
        _process_parsers(sub)
        return parser
    run = sub.add_parser("run", help="run one scenario and write its run directory")
    _scenario_args(run)
    run.add_argument("--mode", choices=MODES, default="inprocess")
    run.add_argument("--out", type=Path, help="run directory (default runs/<scenario>-<timestamp>); must be new "
                                                "or empty")
    run.add_argument("--force", action="store_true",
                     help="with --out: replace the older run in that directory (its files are removed first); "
                          "and accept a run of more than max_steps steps")
    run.add_argument("--seed", type=int, help="override the scenario seed")
    run.add_argument("--duration-s", type=float, help="override the scenario duration")
    run.add_argument("--connect", metavar="EP",
                     help="lockstep/realtime: join this existing Zenoh router instead of hosting one")
    run.add_argument("--external", action="append", default=[], metavar="VEHICLE_ID",
                     help="lockstep/realtime: do not start this vehicle's process; another program or "
                          "host plays it (repeatable)")
    run.add_argument("--quiet", action="store_true",
                     help="lockstep/realtime: no progress line (none is shown when stderr is not a terminal)")
    run.add_argument("--strict-timing", action="store_true",
                     help=f"realtime: exit {EXIT_TIMING_DEGRADED} (not 0) when the run is marked timing_degraded "
                          "(a figure over the scenario's timing: limits; docs/multiprocess.md, \"Timing "
                          "fidelity\"); without it such a run warns and exits 0. No effect in virtual-time modes")
    run.add_argument("--insecure", action="store_true",
                     help="lockstep/realtime: start the run's router with no authentication and no access "
                          "control (the bus is open to every local process; docs/security.md)")
    run.add_argument("--rerun", default="save", metavar=RERUN_HELP,
                     help="Rerun: save run.rrd (default), spawn a viewer, serve the web viewer on 127.0.0.1, "
                          "connect to a viewer's URL (rerun+http://HOST:PORT/proxy), or none (run.mcap is "
                          "written in every case; docs/recording.md)")
    val = sub.add_parser("validate", help="check a scenario without running it")
    _scenario_args(val)
    val.add_argument("--force", action="store_true", help="accept a run of more than max_steps steps")
    paper = sub.add_parser("paper", help="reproduce the paper's case study and check its claims")
    paper.add_argument("--out", type=Path, default=Path("runs/paper"))
    paper.add_argument("--quiet", action="store_true",
                       help="no progress line (none is shown when stderr is not a terminal)")
    paper.add_argument("--readings", action="store_true",
                       help="also search the readings of the paper's ambiguities nearest to its Tables 3-4")
    paper.add_argument("--readings-grid", choices=("full", "small"), default="full",
                       help="the switch and profile grid of --readings (small: a few seconds, for tests)")
    _process_parsers(sub)
    rep = sub.add_parser("report", help="metrics of a finished run (a run directory or an .mcap)")
    rep.add_argument("run", type=Path, help="a run directory or a run.mcap")
    rep.add_argument("--json", action="store_true", help="print the metrics.json")
    rec = sub.add_parser("recover", help="make a cut-short run readable: run.mcap rewritten with its summary, "
                                         "trajectories and metrics (complete: false) from the recording")
    rec.add_argument("run", type=Path, help="a run directory")
    rpl = sub.add_parser("replay", help="replay a recording (.mcap) into the Rerun viewer")
    rpl.add_argument("mcap", type=Path, help="a run.mcap")
    how = rpl.add_mutually_exclusive_group()
    how.add_argument("--save", type=Path, metavar="OUT.rrd", help="write a Rerun recording (default: RUN-replay.rrd)")
    how.add_argument("--spawn", action="store_true", help="open a native viewer (needs a display)")
    how.add_argument("--serve", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL")
    from testbed.deploy.compose import add_parser as add_compose_parser
    from testbed.studies.sweep import add_parser as add_sweep_parser

    add_compose_parser(sub)
    add_sweep_parser(sub)
    for name, where in NOT_BUILT.items():
        sp = sub.add_parser(name, help=f"not built yet: {where}")
        sp.add_argument("rest", nargs=argparse.REMAINDER)
    return parser


def _timed_window(text: str) -> float:
    """``--timed-window-s``: a number of seconds the channel takes (``timed_window_problem``)."""
    from testbed.procs.channel import timed_window_problem

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if (why := timed_window_problem(value)) is not None:
        raise argparse.ArgumentTypeError(why)
    return value


def _process_parsers(sub) -> None:
    """The single processes of a multi-process run, all with the same entry shape (docs/multiprocess.md)."""
    helps = {
        "vehicle": "one vehicle process of a multi-process run",
        "channel": "the channel (radio + sensor emulation) process of a multi-process run",
        "coordinator": "start/stop, lockstep ticks, liveliness watch and the run directory of a multi-process run",
        "recorder": "records a multi-process run into run.mcap and Rerun (docs/recording.md)",
    }
    for name, help_ in helps.items():
        sp = sub.add_parser(name, help=help_)
        _process_args(sp)
        if name == "vehicle":
            sp.add_argument("--id", dest="vehicle_id", required=True, help="the vehicle's id in the scenario")
            sp.add_argument("--plan", type=Path, help="the run's plan (testbed run writes RUN_DIR/procs/plan.json): "
                                                      "the vehicle reads it instead of the scenario")
        if name == "channel":
            sp.add_argument("--delivery", choices=("receiver", "timed"), default="receiver",
                            help="real time: receiver (default: each vehicle holds a beacon until its due time "
                                 "on its own clock) or timed (the channel publishes at the due time, for "
                                 "receivers that do not hold, e.g. on other hosts)")
            sp.add_argument("--timed-window-s", type=_timed_window, default=None, metavar="S",
                            help="timed delivery: packets due within S of the earliest go out in one message "
                                 "per receiver, midway between their due times (each at most S/2 early or "
                                 "late; default 0.0005, 0 for one message per due time; at most 0.001; "
                                 "only with --mode realtime --delivery timed)")
            sp.add_argument("--shard", type=int, metavar="I",
                            help="lockstep, a scenario with channel.shards N > 1: this process is shard I "
                                 "(0..N-1), deciding only its receivers' links (docs/multiprocess.md)")
        if name == "coordinator":
            sp.add_argument("--expect", action="append", default=[], metavar="NAME",
                            help="also wait for this process's liveliness token before starting (repeatable)")
        if name == "recorder":
            sp.add_argument("--rerun", default="save", metavar=RERUN_HELP,
                            help="Rerun target besides run.mcap (default save: RUN_DIR/run.rrd)")
    vw = sub.add_parser("viewer", help="serve a run's recording in the Rerun web viewer once it is finished "
                                       "(compose's viewer; read-only)")
    vw.add_argument("run", type=Path, help="a run directory (or a .rrd)")
    vw.add_argument("--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1; a container "
                                                        "binds inside its own network and publishes on 127.0.0.1)")
    vw.add_argument("--web-port", type=int, help="the web viewer's HTTP port (default: a free one)")
    vw.add_argument("--grpc-port", type=int, help="the gRPC port it reads the recording from (default: a free one)")
    vw.add_argument("--url-host", default="127.0.0.1", help="the host the printed URL names (default 127.0.0.1)")
    vw.add_argument("--wait-s", type=float, default=3600.0,
                    help="wait at most this long for the run's recording to finish (default 3600)")
    rt = sub.add_parser("router", help="a standalone Zenoh router (for compose and multi-host runs)")
    rt.add_argument("--listen", action="append", default=[], metavar="EP",
                    help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    rt.add_argument("--connect", action="append", default=[], metavar="EP",
                    help="another router to route with (a router per site; repeatable)")
    rt.add_argument("--auth-file", help="usrpwd dictionary file (user:password lines)")
    rt.add_argument("--acl", dest="acl_file", help="a JSON5 file with Zenoh's access_control object")
    rt.add_argument("--tls", dest="tls_file", metavar="FILE",
                    help="the router's TLS certificate, key and run CA (zenoh-tls-router.json from "
                         "`testbed compose --tls HOST`) for tls/ endpoints; clients need the run CA's certificates")
    rt.add_argument("--max-wall-s", type=float, help="stop after this many seconds")
    rt.add_argument("--log-denials", action="store_true",
                    help="log every message the ACL drops and every refused session (docs/security.md)")
    rt.add_argument("--run-id", help="also stop once this run is over (every process of the run that came has "
                                     "left): compose's router, so that `docker compose up` returns")


def _process_args(sp: argparse.ArgumentParser) -> None:
    sp.add_argument("--run-dir", type=Path, required=True, help="run directory (holds or gets scenario.yaml)")
    sp.add_argument("--run-id", required=True, help="the run's id (the <run> of every key expression)")
    sp.add_argument("--scenario", help="resolve this scenario (path or built-in name) instead of reading "
                                       "RUN_DIR/scenario.yaml")
    sp.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                    help="with --scenario: override a scenario field (repeatable)")
    sp.add_argument("--connect", action="append", required=True, metavar="EP",
                    help="the run's Zenoh router, e.g. tcp/127.0.0.1:7447 (repeatable)")
    sp.add_argument("--listen", action="append", default=[], metavar="EP",
                    help="also listen on this endpoint (default: nowhere)")
    sp.add_argument("--user", default=os.environ.get("TESTBED_ZENOH_USER") or None,
                    help="Zenoh usrpwd user (default $TESTBED_ZENOH_USER)")
    sp.add_argument("--password", default=os.environ.get("TESTBED_ZENOH_PASSWORD") or None,
                    help="Zenoh usrpwd password (default $TESTBED_ZENOH_PASSWORD)")
    sp.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    sp.add_argument("--max-wall-s", type=float, default=600.0, help="give up after this many seconds")
    sp.add_argument("--step-timeout-s", type=float, default=30.0,
                    help="give up when nothing awaited comes for this long")


def _proc_options(args):
    from testbed.procs import ProcOptions
    from testbed.bus.zenoh_conf import check_endpoint

    for ep in [*args.connect, *args.listen]:
        check_endpoint(ep)
    if args.overrides and not args.scenario:
        raise ValueError("--set needs --scenario")
    if getattr(args, "plan", None) is not None and args.scenario:
        raise ValueError("--plan and --scenario: give one (the plan is the resolved scenario's)")
    return ProcOptions(run_dir=args.run_dir, run_id=args.run_id, connect=tuple(args.connect),
                       listen=tuple(args.listen), scenario=args.scenario, overrides=tuple(args.overrides),
                       user=args.user, password=args.password, mode=args.mode, max_wall_s=args.max_wall_s,
                       step_timeout_s=args.step_timeout_s, plan=getattr(args, "plan", None))


def cmd_process(args) -> int:
    try:
        opts = _proc_options(args)
    except ValueError as exc:
        print(f"testbed {args.command}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.command == "vehicle":
        from testbed.procs.vehicle import main as vehicle_main

        return vehicle_main(opts, args.vehicle_id)
    if args.command == "channel":
        from testbed.procs.channel import main as channel_main

        timed = opts.mode == "realtime" and args.delivery == "timed"
        if args.timed_window_s is not None and not timed:
            print("testbed channel: --timed-window-s is a setting of the timed delivery: it needs "
                  "--mode realtime --delivery timed", file=sys.stderr)
            return EXIT_BAD_INPUT
        if args.delivery == "timed" and opts.mode != "realtime":
            print("testbed channel: --delivery timed is a real-time setting: it needs --mode realtime "
                  "(lockstep hands each vehicle its beacons with its tick)", file=sys.stderr)
            return EXIT_BAD_INPUT
        kw = {} if args.timed_window_s is None else {"timed_window_s": args.timed_window_s}
        return channel_main(opts, delivery=args.delivery, shard=args.shard, **kw)
    if args.command == "recorder":
        from testbed.procs.recorder import main as recorder_main

        return recorder_main(opts, args.rerun)
    from testbed.procs.coordinator import main as coordinator_main

    return coordinator_main(opts, tuple(args.expect))


def _cmd_sweep(args) -> int:
    from testbed.studies.sweep import cmd_sweep

    return cmd_sweep(args)


def _cmd_compose(args) -> int:
    from testbed.deploy.compose import cmd_compose

    return cmd_compose(args)


def cmd_viewer(args) -> int:
    from testbed.record.serve import serve_run

    try:
        return serve_run(args.run, bind=args.bind, http_port=args.web_port, grpc_port=args.grpc_port,
                         url_host=args.url_host, wait_s=args.wait_s)
    except RuntimeError as exc:
        print(f"testbed viewer: {exc}", file=sys.stderr)
        return EXIT_FAILED


def cmd_router(args) -> int:
    from testbed.procs.router import main as router_main
    from testbed.bus.zenoh_conf import DEFAULT_PORT, endpoint

    return router_main(listen=args.listen or [endpoint(DEFAULT_PORT)], connect=args.connect, auth_file=args.auth_file,
                       acl_file=args.acl_file, max_wall_s=args.max_wall_s, run_id=args.run_id,
                       log_denials=args.log_denials, tls_file=args.tls_file)


def _load(args) -> object:
    """The scenario of ``testbed run`` / ``validate`` (``testbed.api.scenario_of``, notes on stderr)."""
    from testbed.api import scenario_of

    overrides = list(args.overrides)
    if getattr(args, "seed", None) is not None:
        overrides.append(f"seed={args.seed}")
    if getattr(args, "duration_s", None) is not None:
        overrides.append(f"duration_s={args.duration_s!r}")
    return scenario_of(args.scenario, overrides, force=getattr(args, "force", False))


def cmd_validate(args) -> int:
    s = _load(args)
    print(f"ok: {s.name}: {len(s.vehicles)} vehicles, {s.n_steps} steps of {s.step_s} s "
          f"({len(s.vehicles) * (s.n_steps + 1):,} vehicle-steps)")
    return EXIT_OK


def cmd_run(args) -> int:
    """``testbed run``: the steps of ``testbed.api.run`` (scenario, run directory, execute), plus
    ``--rerun serve``'s web viewer and the summary lines."""
    from testbed.api import OutDirError, RunError, prepare_run_dir, rerun_target
    from testbed.record.viewer import RerunTarget, WebViewer, parse_rerun, wait_for_interrupt

    try:
        parse_rerun(args.rerun)
    except ValueError as exc:
        print(f"testbed run: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    s = _load(args)
    target = rerun_target(args.rerun)
    try:
        out = prepare_run_dir(args.out, s.name, force=args.force)
    except OutDirError as exc:
        print(f"testbed run: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    viewer = None
    if target.mode == "serve":
        viewer = WebViewer()
        print(f"Rerun web viewer (127.0.0.1 only): {viewer.url}", flush=True)
        target = RerunTarget("connect", viewer.grpc_url)
    try:
        try:
            code = _run(args, s, out, target)
        except RunError as exc:
            print(f"testbed run: {exc}", file=sys.stderr)
            return EXIT_FAILED
        if viewer is not None and code == EXIT_OK:
            wait_for_interrupt(f"the run is over; the web viewer stays at {viewer.url}")
        return code
    finally:
        if viewer is not None:
            viewer.close()


def _run(args, s, out: Path, target) -> int:
    from testbed.api import execute

    try:
        metrics, wall_s = execute(s, out, mode=args.mode, target=target, connect=args.connect,
                                  external=args.external, quiet=args.quiet, insecure=args.insecure)
    except KeyboardInterrupt:  # SIGINT / SIGTERM: a clean stop (every child stopped and reaped)
        if args.mode == "inprocess":
            raise
        print(f"testbed run: {args.mode} run stopped by a signal; every process was stopped "
              f"(exit codes in {out / 'procs' / 'launcher.json'})", file=sys.stderr)
        return EXIT_OK
    p = metrics["platoon"]
    print(f"{s.name} ({args.mode}): {s.n_steps} steps in {wall_s:.2f} s; "
          f"speed error l1 {p['speed_error_l1']:.1f} l2 {p['speed_error_l2']:.2f}; "
          f"min gap {p['min_gap_m'] if p['min_gap_m'] is None else round(p['min_gap_m'], 3)} m; "
          f"collisions {p['collisions']}")
    print(f"run directory: {out}")
    return _timing_verdict(args, metrics)


def _timing_verdict(args, metrics: dict) -> int:
    """A realtime run's fidelity line (stdout) and a WARNING per exceeded limit (stderr); the exit
    status: ``EXIT_TIMING_DEGRADED`` for a degraded run under ``--strict-timing``, else 0."""
    from testbed.record.report import fidelity_line, timing_warnings

    line = fidelity_line(metrics)
    if line is None:
        if args.strict_timing:
            print(f"note: --strict-timing: a {args.mode} run runs in virtual time and has no timing verdict",
                  file=sys.stderr)
        return EXIT_OK
    print(line, flush=True)
    for warning in timing_warnings(metrics):
        print(warning, file=sys.stderr)
    if metrics.get("timing_degraded"):
        if args.strict_timing:
            print(f"testbed run: timing degraded under --strict-timing: exit {EXIT_TIMING_DEGRADED}", file=sys.stderr)
            return EXIT_TIMING_DEGRADED
        print("testbed run: timing degraded: the emulation's own timing errors exceed the scenario's timing: "
              "limits, so this run's results carry noise the channel did not draw (metrics.json "
              f"timing_violations; --strict-timing exits {EXIT_TIMING_DEGRADED})", file=sys.stderr)
    return EXIT_OK


def cmd_recover(args) -> int:
    from testbed.record.recover import recover_run
    from testbed.record.report import ReportError

    try:
        rec = recover_run(args.run)
    except (ReportError, OSError) as exc:
        print(f"testbed recover: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for note in rec.notes:
        print(note)
    return EXIT_OK


def cmd_report(args) -> int:
    import json

    from testbed.record.report import ReportError, report, summary_lines

    try:
        rep = report(args.run)
    except ReportError as exc:
        print(f"testbed report: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for note in rep.notes:
        print(f"note: {note}", file=sys.stderr)
    if args.json:
        print(json.dumps(rep.metrics, indent=2, allow_nan=False))
    else:
        print("\n".join(summary_lines(rep.metrics)))
    return EXIT_FAILED if rep.equal_to_summary is False else EXIT_OK


def cmd_replay(args) -> int:
    from testbed.record.replay import replay
    from testbed.record.report import ReportError

    if not args.mcap.is_file():
        print(f"testbed replay: {args.mcap}: no such file", file=sys.stderr)
        return EXIT_BAD_INPUT
    notes: list[str] = []
    try:
        out = replay(args.mcap, save=args.save, spawn=args.spawn, serve=args.serve, notes=notes)
    except (ReportError, RuntimeError) as exc:
        for note in notes:
            print(f"note: {note}", file=sys.stderr)
        print(f"testbed replay: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT if isinstance(exc, ReportError) else EXIT_FAILED
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    if not args.serve:
        print(f"replayed {args.mcap} -> {out}")
    return EXIT_OK


def cmd_paper(args) -> int:
    from testbed.studies.paper import run_paper

    return run_paper(args.out, readings=args.readings_grid if args.readings else None, quiet=args.quiet)


def deprecated_rerun_connect(argv: list[str]) -> tuple[list[str], list[str]]:
    """``--rerun connect URL`` (two words, the first form of the flag) -> ``--rerun URL``, with a note."""
    if "connect" not in argv:
        return argv, []
    from testbed.record.viewer import URL_SCHEMES  # urllib and http: not for every process

    out, notes, i = [], [], 0
    while i < len(argv):
        if argv[i] == "--rerun" and argv[i + 1:i + 2] == ["connect"] and argv[i + 2:i + 3] \
                and argv[i + 2].startswith(URL_SCHEMES):
            out += ["--rerun", argv[i + 2]]
            notes.append(f"--rerun connect URL is deprecated: write --rerun {argv[i + 2]}")
            i += 3
            continue
        out.append(argv[i])
        i += 1
    return out, notes


def main(argv: list[str] | None = None) -> int:
    argv, notes = deprecated_rerun_connect(list(sys.argv[1:] if argv is None else argv))
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    parser = build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    if args.command in NOT_BUILT:
        print(f"testbed {args.command}: not built yet ({NOT_BUILT[args.command]})", file=sys.stderr)
        return EXIT_BAD_INPUT
    handler = {"run": cmd_run, "validate": cmd_validate, "paper": cmd_paper, "vehicle": cmd_process,
               "channel": cmd_process, "coordinator": cmd_process, "recorder": cmd_process, "router": cmd_router,
               "viewer": cmd_viewer,
               "compose": _cmd_compose, "sweep": _cmd_sweep, "report": cmd_report, "recover": cmd_recover, "replay": cmd_replay}[args.command]
    try:
        return handler(args)
    except OSError as exc:
        from testbed.common.rundir import disk_full

        message = disk_full(exc, getattr(args, "out", None))
        if message is None:
            raise
        print(f"testbed {args.command}: {message}", file=sys.stderr)
        return EXIT_FAILED
    except Exception as exc:
        scenario = sys.modules.get("testbed.config.scenario")  # a ScenarioError needs it imported
        if scenario is None or not isinstance(exc, scenario.ScenarioError):
            raise
        print("scenario error:", file=sys.stderr)
        for problem in exc.lines():
            print(f"  {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
