"""The ``testbed`` command line (docs/interface.md). Exit status: 0 ok, 1 failed, 2 bad input."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from testbed.scenario import ScenarioError, load_scenario

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
MODES = ("inprocess", "lockstep", "realtime")
NOT_BUILT = {
    "sweep": "issue #7 (sweeps)",
    "report": "issue #5 (recording)",
    "replay": "issue #5 (recording)",
    "recorder": "issue #5 (recording)",
}


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a scenario file or a built-in name (e.g. paper-platoon)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                   help="override a scenario field by dotted path (vehicles by id), repeatable")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="testbed", description="V2X platoon testbed (IADM / IDM)")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run one scenario and write its run directory")
    _scenario_args(run)
    run.add_argument("--mode", choices=MODES, default="inprocess")
    run.add_argument("--out", type=Path, help="run directory (default runs/<scenario>-<timestamp>)")
    run.add_argument("--seed", type=int, help="override the scenario seed")
    run.add_argument("--duration-s", type=float, help="override the scenario duration")
    run.add_argument("--connect", metavar="EP",
                     help="lockstep/realtime: join this existing Zenoh router instead of hosting one")
    run.add_argument("--external", action="append", default=[], metavar="VEHICLE_ID",
                     help="lockstep/realtime: do not start this vehicle's process; another program or "
                          "host plays it (repeatable)")
    run.add_argument("--rerun", nargs="+", default=["save"], metavar="none|save|spawn|connect URL|serve")
    val = sub.add_parser("validate", help="check a scenario without running it")
    _scenario_args(val)
    paper = sub.add_parser("paper", help="reproduce the paper's case study and check its claims")
    paper.add_argument("--out", type=Path, default=Path("runs/paper"))
    _process_parsers(sub)
    from testbed.compose import add_parser as add_compose_parser

    add_compose_parser(sub)
    for name, where in NOT_BUILT.items():
        sp = sub.add_parser(name, help=f"not built yet: {where}")
        sp.add_argument("rest", nargs=argparse.REMAINDER)
    return parser


def _process_parsers(sub) -> None:
    """The single processes of a multi-process run, all with the same entry shape (docs/multiprocess.md)."""
    helps = {
        "vehicle": "one vehicle process of a multi-process run",
        "channel": "the channel (radio + sensor emulation) process of a multi-process run",
        "coordinator": "start/stop, lockstep ticks, liveliness watch and the run directory of a multi-process run",
    }
    for name, help_ in helps.items():
        sp = sub.add_parser(name, help=help_)
        _process_args(sp)
        if name == "vehicle":
            sp.add_argument("--id", dest="vehicle_id", required=True, help="the vehicle's id in the scenario")
        if name == "coordinator":
            sp.add_argument("--expect", action="append", default=[], metavar="NAME",
                            help="also wait for this process's liveliness token before starting (repeatable)")
    rt = sub.add_parser("router", help="a standalone Zenoh router (for compose and multi-host runs)")
    rt.add_argument("--listen", action="append", default=[], metavar="EP",
                    help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    rt.add_argument("--connect", action="append", default=[], metavar="EP",
                    help="another router to route with (a router per site; repeatable)")
    rt.add_argument("--auth-file", help="usrpwd dictionary file (user:password lines)")
    rt.add_argument("--acl", dest="acl_file", help="a JSON5 file with Zenoh's access_control object")
    rt.add_argument("--max-wall-s", type=float, help="stop after this many seconds")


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
    from testbed.zenoh_conf import check_endpoint

    for ep in [*args.connect, *args.listen]:
        check_endpoint(ep)
    if args.overrides and not args.scenario:
        raise ValueError("--set needs --scenario")
    return ProcOptions(run_dir=args.run_dir, run_id=args.run_id, connect=tuple(args.connect),
                       listen=tuple(args.listen), scenario=args.scenario, overrides=tuple(args.overrides),
                       user=args.user, password=args.password, mode=args.mode, max_wall_s=args.max_wall_s,
                       step_timeout_s=args.step_timeout_s)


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

        return channel_main(opts)
    from testbed.procs.coordinator import main as coordinator_main

    return coordinator_main(opts, tuple(args.expect))


def _cmd_compose(args) -> int:
    from testbed.compose import cmd_compose

    return cmd_compose(args)


def cmd_router(args) -> int:
    from testbed.procs.router import main as router_main
    from testbed.zenoh_conf import DEFAULT_PORT, endpoint

    return router_main(listen=args.listen or [endpoint(DEFAULT_PORT)], connect=args.connect, auth_file=args.auth_file,
                       acl_file=args.acl_file, max_wall_s=args.max_wall_s)


def _load(args) -> object:
    overrides = list(args.overrides)
    if getattr(args, "seed", None) is not None:
        overrides.append(f"seed={args.seed}")
    if getattr(args, "duration_s", None) is not None:
        overrides.append(f"duration_s={args.duration_s!r}")
    notes: list[str] = []
    scenario = load_scenario(args.scenario, overrides, notes)
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    return scenario


def cmd_validate(args) -> int:
    s = _load(args)
    print(f"ok: {s.name}: {len(s.vehicles)} vehicles, {s.n_steps} steps of {s.step_s} s")
    return EXIT_OK


def cmd_run(args) -> int:
    from testbed.engine import run_inprocess
    from testbed.metrics import compute_metrics
    from testbed.rundir import default_out, write_run

    if args.rerun[0] not in ("none", "save", "spawn", "connect", "serve"):
        print(f"testbed run: --rerun {args.rerun[0]!r}: allowed none, save, spawn, connect URL, serve",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.rerun[0] != "none":
        print(f"note: --rerun {args.rerun[0]} is not built yet (issue #5); running without Rerun",
              file=sys.stderr)
    s = _load(args)
    out = args.out or default_out(s.name)
    if args.mode in ("lockstep", "realtime"):
        from testbed.lockstep import LockstepError, run_multiprocess

        try:
            metrics = run_multiprocess(s, out, mode=args.mode, connect=args.connect,
                                       external=tuple(args.external))
        except LockstepError as exc:
            print(f"testbed run: {args.mode} run failed: {exc}", file=sys.stderr)
            return EXIT_FAILED
        except KeyboardInterrupt:
            print(f"testbed run: {args.mode} run interrupted; every process was stopped", file=sys.stderr)
            return EXIT_FAILED
        wall_s = metrics["timing"]["wall_s"]
    else:
        result = run_inprocess(s)
        metrics = compute_metrics(result)
        out = write_run(result, metrics, out)
        wall_s = result.wall_s
    p = metrics["platoon"]
    print(f"{s.name} ({args.mode}): {s.n_steps} steps in {wall_s:.2f} s; "
          f"speed error l1 {p['speed_error_l1']:.1f} l2 {p['speed_error_l2']:.2f}; "
          f"min gap {p['min_gap_m'] if p['min_gap_m'] is None else round(p['min_gap_m'], 3)} m; "
          f"collisions {p['collisions']}")
    print(f"run directory: {out}")
    return EXIT_OK


def cmd_paper(args) -> int:
    from testbed.paper import run_paper

    return run_paper(args.out)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in NOT_BUILT:
        print(f"testbed {args.command}: not built yet ({NOT_BUILT[args.command]})", file=sys.stderr)
        return EXIT_BAD_INPUT
    handler = {"run": cmd_run, "validate": cmd_validate, "paper": cmd_paper, "vehicle": cmd_process,
               "channel": cmd_process, "coordinator": cmd_process, "router": cmd_router,
               "compose": _cmd_compose}[args.command]
    try:
        return handler(args)
    except ScenarioError as exc:
        print("scenario error:", file=sys.stderr)
        for problem in exc.problems:
            print(f"  {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
