"""The launcher of a multi-process run (``testbed run SCENARIO --mode lockstep|realtime``).

``run_multiprocess(scenario, out, mode=...)``:

1. writes the resolved ``scenario.yaml`` into ``out`` (every process rebuilds the run from it) and
   the vehicles' plan, ``out/procs/plan.json`` (testbed/config/plan.py: plain data, so a vehicle
   process reads it without YAML or pydantic);
2. writes fresh per-run credentials into ``out/secrets`` (0700; files 0600: one Zenoh user and
   password per process, the router's dictionary and ACL, testbed/bus/credentials.py) and starts
   the run's Zenoh router, ``python -m testbed router`` with ``usrpwd`` authentication and that
   ACL, on ``tcp/127.0.0.1:<free port>`` (multicast and gossip scouting off; its log
   ``out/procs/router.log``), or, with ``connect=EP``, joins an existing router as a client instead.
   ``insecure=True``: a router with neither (the bus is open; it says so on stderr). ``procs/bus.json``
   tells tools where the bus is (endpoint, run id, secure or not; never a password). With signed
   beacons (``security.signing``, the default; also on an insecure bus) it makes the run's signing
   CA and ``out/secrets/signing-<process>.json`` for every vehicle and the channel (testbed/bus/pki.py);
3. starts ``testbed coordinator --expect recorder``, ``testbed channel`` (or, with ``channel.shards``
   N > 1, ``testbed channel --shard I`` for I < N, each its own Zenoh user allowed
   only its receivers' keys), ``testbed recorder --rerun
   MODE`` (run.mcap always, Rerun per MODE: docs/recording.md) and one ``testbed vehicle --id <id>
   --plan out/procs/plan.json`` per vehicle with ``subprocess.Popen`` (never ``fork`` after
   ``zenoh.open``), logs in ``out/procs/<name>.log``; each gets the path of its own credentials
   file in ``TESTBED_ZENOH_CREDENTIALS`` (never the password on its command line), and a vehicle or the
   channel its signing file in ``TESTBED_SIGNING_KEYS``;
4. waits for the coordinator to finish: it drives the run and writes the run directory. With
   ``on_ready`` (tests), the coordinator also waits for the launcher's own liveliness token, which
   the launcher declares once every process is up and ``on_ready(run_id, endpoint)`` returned;
5. waits for every other child to exit (the recorder, which may still be draining its backlog, as
   long as run.mcap grows: ``wait_recorder``), writes ``procs/launcher.json`` (run id, exit codes) and, on
   every path, terminates, waits for and if need be kills every child it started, the router last.
   ``metrics.json`` gains ``processes.router.security``: what the router refused (messages its ACL
   dropped, sessions without valid credentials; testbed/bus/denials.py ``count_denials``), and
   ``processes.<vehicle|channel>.signing``: the beacon checks' counts by reason (docs/security.md).

The exit status tells the truth (``process_outcomes``): the run fails (``LockstepError``, naming
each process and why) when any process exits non-zero, is killed, does not exit, or stops before
the end (the coordinator saw it lost), unless a fault the scenario declares (``faults:``, fired
here by ``_Faults`` at their run time) hit it. A vehicle killed that way goes on as a ghost and the
run exits 0. ``metrics.json`` gains ``processes`` (every exit code and fault) and ``faults``.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import zenoh

from testbed.bus import keys
from testbed.bus.credentials import ENV_VAR, SECRETS_DIR, RunSecrets, read_credentials, write_run_secrets
from testbed.bus.pki import ENV_VAR as SIGNING_VAR
from testbed.bus.keys import CHANNEL, COORDINATOR, RECORDER
from testbed.bus.zenoh_conf import client_config, endpoint, free_port
from testbed.common.rundir import write_json_atomic, write_text_atomic
from testbed.config.names import LAUNCHER, ROUTER
from testbed.config.plan import write_plan
from testbed.config.scenario import Scenario, channel_names, channel_partition, dump_yaml, plan_of, vehicle_specs

READY_TIMEOUT_S = 60.0
STEP_TIMEOUT_S = 20.0
EXIT_TIMEOUT_S = 10.0
RECORDER_EXIT_TIMEOUT_S = 60.0  # the recorder is waited for while run.mcap grows, until it stops growing this long
RECORDER_POLL_S = 0.5
CHILD_WALL_EXTRA_S = 30.0  # a child's --max-wall-s: the run's limit and this
POLL_S = 0.1
ROUTER_READY_TIMEOUT_S = 30.0
# a router that left by itself (exit 0, every session of the run closed): the coordinator's time to
# exit too. Its session closes last thing, but closing Zenoh and the interpreter on two loaded cores
# can take seconds; a hung coordinator is bounded by its own --max-wall-s anyway
ROUTER_GRACE_S = 10.0
INSECURE_NOTE = ("testbed run: --insecure: the run's Zenoh bus is OPEN: no authentication, no access control; "
                 "any process that reaches {ep} can publish as any vehicle, the channel or the coordinator "
                 "(docs/security.md)")


class LockstepError(RuntimeError):
    """The multi-process run failed (a process died, timed out or reported an error)."""


def default_max_wall_s(s: Scenario, mode: str = "lockstep") -> float:
    return 120.0 + (s.duration_s * 1.2 if mode == "realtime" else 0.1 * s.n_steps)


def new_run_id(s: Scenario) -> str:
    safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in s.name)[:40] or "run"
    return f"{safe}-{uuid.uuid4().hex[:10]}"


def _tail(path: Path, n: int = 15) -> str:
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return "(no log)"
    return "\n".join("    " + line for line in lines[-n:]) or "    (empty log)"


def run_lockstep(s: Scenario, out: Path, **kw) -> dict:
    return run_multiprocess(s, out, mode="lockstep", **kw)


def unrunnable_attack(s: Scenario) -> str | None:
    """Why the multi-process runners cannot run an attack of ``s`` (None: they can run them all).

    A sybil attack with signing off: the channel relays the fake identities' beacons, but a vehicle
    process decodes only beacons of the scenario's vehicles (testbed/procs/vehicle.py), so it would
    drop whole bundles. With signing on the channel drops them first (no certificate: unknown signer)."""
    for i, a in enumerate(s.attackers):
        if a.kind == "sybil" and not s.security.signing:
            return (f"attackers.{i} (sybil): with security.signing off the vehicle processes would have to "
                    "take the fake identities' beacons, which they do not yet: run it with signing on (the "
                    "channel drops them as unknown signers) or in process")
    return None


def run_multiprocess(s: Scenario, out: Path, *, mode: str = "lockstep", run_id: str | None = None,
                     connect: str | None = None, max_wall_s: float | None = None,
                     step_timeout_s: float = STEP_TIMEOUT_S, on_ready=None, external: tuple[str, ...] = (),
                     rerun: str = "none", quiet: bool = True, insecure: bool = False) -> dict:
    """Run ``s`` across processes; returns the run's ``metrics.json`` (the coordinator wrote it).

    ``rerun``: the recorder's ``--rerun`` value (``none``: run.mcap only; ``save``: also run.rrd;
    a viewer's URL: also stream to that viewer).

    ``external``: vehicles of the scenario not to start here (another program, a real vehicle or a
    ``testbed vehicle`` on another host plays them); the coordinator waits for them like any other.

    ``quiet=False``: a progress line on a terminal (``testbed.progress.RunProgress``) from one
    vehicle's truth and the channel's periodic stats.

    ``insecure``: host the router without authentication and access control (docs/security.md).
    """
    why = unrunnable_attack(s)
    if why is not None:
        raise LockstepError(why)
    out = Path(out)
    procs_dir = out / "procs"
    procs_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "scenario.yaml", dump_yaml(s))
    plan_path = write_plan(plan_of(s), procs_dir / "plan.json")
    run_id = run_id or new_run_id(s)
    max_wall_s = max_wall_s or default_max_wall_s(s, mode)
    deadline = time.monotonic() + max_wall_s
    vids = [v.id for v in vehicle_specs(s)]
    unknown = sorted(set(external) - set(vids))
    if unknown:
        raise LockstepError(f"--external {', '.join(unknown)}: not a vehicle of {s.name} (have: {', '.join(vids)})")
    channels = channel_names(s.channel.shards)  # ``channel``, or its shards ``channel-<i>``
    shard_receivers = {name: owned for name, owned in zip(channels, channel_partition(s).owned)} \
        if len(channels) > 1 else {}
    names = [COORDINATOR, *channels, RECORDER, *vids]
    events: queue.Queue = queue.Queue()

    def on_alive(sample: zenoh.Sample) -> None:
        events.put(("alive" if sample.kind == zenoh.SampleKind.PUT else "gone", keys.last(sample.key_expr)))

    children: dict[str, subprocess.Popen] = {}
    logs = []
    info: dict = {"run_id": run_id, "mode": mode}
    router: subprocess.Popen | None = None
    run_secrets = None if connect is not None or insecure else \
        write_run_secrets(out, run_id, vids, extra_users=(LAUNCHER,), shards=shard_receivers)
    signing_files = write_signing_secrets(out, run_id, vids, valid_s=max_wall_s + 3600.0, channels=channels) \
        if s.security.signing else {}
    old_term = None
    bus_lost = False
    if threading.current_thread() is threading.main_thread():
        def _term(signum, _frame):
            raise KeyboardInterrupt(f"signal {signum}")
        old_term = signal.signal(signal.SIGTERM, _term)
    try:
        if connect is None:
            router, ep = _start_router(procs_dir, run_secrets, run_id)
            if run_secrets is None:
                print(INSECURE_NOTE.format(ep=ep), file=sys.stderr, flush=True)
        else:
            ep = connect
        write_json_atomic(procs_dir / "bus.json", {"run_id": run_id, "endpoint": ep, "secure": run_secrets is not None,
                                                   **({"secrets": str(run_secrets.folder)} if run_secrets else {})})
        user, password = (None, None) if run_secrets is None else read_credentials(run_secrets.credentials(LAUNCHER))
        z = zenoh.open(client_config(ep, user=user, password=password, connect_timeout_ms=10_000))
        with z, z.liveliness().declare_subscriber(keys.alive(run_id), on_alive, history=True):
            child_wall = f"{max_wall_s + CHILD_WALL_EXTRA_S:.1f}"
            common = ["--run-dir", str(out), "--run-id", run_id, "--connect", ep, "--mode", mode,
                      "--max-wall-s", child_wall, "--step-timeout-s", f"{step_timeout_s:g}"]
            argvs = {COORDINATOR: [sys.executable, "-P", "-m", "testbed", "coordinator", *common, "--expect", RECORDER,
                                   *(["--expect", LAUNCHER] if on_ready is not None else [])]}
            for i, name in enumerate(channels):  # one channel, or one process per shard
                argvs[name] = [sys.executable, "-P", "-m", "testbed", "channel", *common,
                               *(["--shard", str(i)] if len(channels) > 1 else [])]
            argvs[RECORDER] = [sys.executable, "-P", "-m", "testbed", "recorder", *common, "--rerun", rerun]
            for vid in (v for v in vids if v not in external):
                argvs[vid] = [sys.executable, "-P", "-m", "testbed", "vehicle", *common, "--id", vid,
                              "--plan", str(plan_path)]
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            if connect is None:  # a credentials file of the caller's is for another router
                env.pop(ENV_VAR, None)
            env.pop(SIGNING_VAR, None)  # signing keys are this run's only
            for name, argv in argvs.items():
                fh = (procs_dir / f"{name}.log").open("w", encoding="utf-8")
                logs.append(fh)
                own = {} if run_secrets is None else {ENV_VAR: str(run_secrets.credentials(name))}
                if name in signing_files:  # a vehicle: its own key and the certificates; the channel: these
                    own[SIGNING_VAR] = str(signing_files[name])
                children[name] = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=fh,
                                                  stderr=subprocess.STDOUT, env={**env, **own})
            coord = children[COORDINATOR]
            progress = _Progress(z, run_id, s, [v for v in vids if v not in external], mode, quiet)
            faults = _Faults(z, run_id, s, children)
            if on_ready is not None:
                alive: set[str] = set()
                ready_by = time.monotonic() + READY_TIMEOUT_S
                while not alive >= set(names):
                    if time.monotonic() > min(ready_by, deadline):
                        raise LockstepError(f"processes not up after {READY_TIMEOUT_S:.0f} s: "
                                            f"{sorted(set(names) - alive)}")
                    _check_early_exit(children, procs_dir, channels=channels)
                    _check_router(router, coord, procs_dir)
                    try:
                        kind, who = events.get(timeout=POLL_S)
                    except queue.Empty:
                        continue
                    if kind == "alive":
                        alive.add(who)
                on_ready(run_id, ep)
                token = z.liveliness().declare_token(keys.alive(run_id, LAUNCHER))
            else:
                token = None
            try:
                while coord.poll() is None:
                    if time.monotonic() > deadline:
                        raise LockstepError(f"run wall-clock limit {max_wall_s:.0f} s reached")
                    if _check_early_exit(children, procs_dir, fatal_only=True, channels=channels):
                        break
                    _check_router(router, coord, procs_dir)
                    progress.show()
                    try:
                        events.get(timeout=POLL_S)
                    except queue.Empty:
                        pass
            finally:
                progress.close()
                faults.close()
                if token is not None:
                    token.undeclare()
            rc = coord.wait(timeout=EXIT_TIMEOUT_S)
            if rc != 0:  # at once: the others would wait for a coordinator that is gone (reaped below)
                raise LockstepError(f"the coordinator exited with status {rc}"
                                    f"{f' (killed by signal {-rc}, {_signal_name(-rc)})' if rc < 0 else ''}; its log "
                                    f"({procs_dir / 'coordinator.log'}):\n{_tail(procs_dir / 'coordinator.log')}")
            exit_deadline = time.monotonic() + EXIT_TIMEOUT_S
            codes = {}
            for name, p in children.items():
                if name == RECORDER:  # draining its backlog: as long as it writes, up to its own wall limit
                    codes[name] = wait_recorder(p, mcap_size(out), until=deadline + CHILD_WALL_EXTRA_S)
                    continue
                try:
                    codes[name] = p.wait(timeout=max(0.1, exit_deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    codes[name] = None
            security = None
            if router is not None:  # every process of the run is gone: what the router refused is final
                codes[ROUTER] = _stop_router(router)
                security = _security(procs_dir, run_secrets)
            info["exit_codes"] = codes
            info["faults"] = faults.fired
            processes = process_outcomes(codes, _lost(procs_dir), faults.fired, external)
            _add_signing(processes, procs_dir, s)
            if security is not None:
                processes[ROUTER]["security"] = security
                _warn_denials(security, procs_dir)
            info["processes"] = processes
            _add_to_metrics(out, processes, faults.fired)
            failed = {name: o["why"] for name, o in processes.items() if not o["ok"]}
            if failed:
                raise LockstepError("the run did not go as declared (faults the scenario declares are part of "
                                    "the experiment; these are not):\n" + "\n".join(
                                        f"  {name}: {why}; its log: {procs_dir / (name + '.log')}"
                                        for name, why in failed.items()))
    except LockstepError as exc:  # when it was seen, before the reaping (the recorder may drain for seconds)
        info["failure"] = {"wall_unix_s": time.time(), "why": str(exc)[:1000]}
        bus_lost = isinstance(exc, _RouterLost)
        raise
    finally:
        reaped = _reap(children, mcap_size(out), deadline + CHILD_WALL_EXTRA_S)
        if router is not None:  # stopped now, or its exit (a killed router's) recorded
            reaped[ROUTER] = _stop_router(router)
        if bus_lost:  # the coordinator may have finished the run alone, every vehicle a ghost: not the run
            _mark_bus_lost(out, reaped, info["failure"])
        info.setdefault("exit_codes", reaped)
        for fh in logs:
            fh.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        write_json_atomic(procs_dir / "launcher.json", info)
    return json.loads((out / "metrics.json").read_text(encoding="utf-8"))


def truth_of(sample: zenoh.Sample):
    """The ``Truth`` a sample carries (None: none, or malformed): a ``truth/<id>`` message, or the
    truth part of a lockstep ``step/<id>`` (``messages.split_step``)."""
    from testbed.bus.messages import decode_truth, split_step

    who, raw = keys.last(sample.key_expr), sample.payload.to_bytes()
    if keys.kind_and_name(sample.key_expr)[0] != "step":
        return decode_truth(raw, (who,))
    truth = next((obj for kind, obj in split_step(raw, who) or () if kind == "truth"), None)
    return None if truth is None else decode_truth(truth, (who,))


class _Progress:
    """The launcher's progress line: the latest step of one vehicle's truth and the channel's periodic
    counters, kept by Zenoh callbacks (plain assignments), shown from the launcher's wait loop."""

    def __init__(self, z: zenoh.Session, run_id: str, s: Scenario, vids: list[str], mode: str, quiet: bool) -> None:
        from testbed.progress import RunProgress

        self.bar = RunProgress(f"{s.name} ({mode})", s.duration_s, quiet=quiet or not vids)
        self.dt, self.k, self.sent, self.delivered = s.step_s, 0, 0, 0
        self.by_shard: dict = {}
        self.subs = []
        if self.bar.enabled:
            self.subs = [z.declare_subscriber(keys.truth(run_id, vids[0]), self._on_truth),
                         z.declare_subscriber(keys.step(run_id, vids[0]), self._on_truth),
                         z.declare_subscriber(keys.stats(run_id), self._on_stats)]

    def _on_truth(self, sample: zenoh.Sample) -> None:
        m = truth_of(sample)
        if m is not None:
            self.k = max(self.k, m.k)

    def _on_stats(self, sample: zenoh.Sample) -> None:
        from testbed.bus.messages import decode_stats

        obj = decode_stats(sample.payload.to_bytes())
        if obj is not None:
            links = [link.get("stats") or {} for link in obj["links"]]
            shard = obj.get("shard")  # a sharded channel: each shard's own links, summed over the shards
            i = shard.get("index") if isinstance(shard, dict) else None
            self.by_shard[i if isinstance(i, int) else None] = (sum(int(x.get("sent") or 0) for x in links),
                                                                sum(int(x.get("delivered") or 0) for x in links))
            self.sent = sum(x[0] for x in self.by_shard.values())
            self.delivered = sum(x[1] for x in self.by_shard.values())

    def show(self) -> None:
        self.bar.update(self.k * self.dt, sent=self.sent, delivered=self.delivered)

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.bar.close()


def process_outcomes(codes: dict[str, int | None], lost: dict[str, float], fired: list[dict],
                     external: tuple[str, ...] = ()) -> dict[str, dict]:
    """Per process started here: its exit code, the faults it was hit by, ``ok`` and, if not, ``why``.

    A process is ok when it exited 0 and was never lost during the run, or when a fault the scenario
    declares hit it (whatever became of it is the experiment). Lost, for a process that exited 0: it
    stopped before the end (a SIGTERM from outside, a forged ``stop``), which the coordinator saw.
    """
    hit: dict[str, list[dict]] = {}
    for f in fired:
        hit.setdefault(f["process"], []).append(f)
    out = {}
    for name, code in codes.items():
        why = None if name in hit else _why_failed(code, name in lost)
        out[name] = {"exit_code": code, "faults": hit.get(name, []), "ok": why is None,
                     **({} if why is None else {"why": why})}
    for name in external:
        if name in lost and name not in hit:
            out[name] = {"exit_code": None, "faults": [], "ok": False, "external": True,
                         "why": "lost during the run (an external vehicle)"}
    return out


def _why_failed(code: int | None, lost: bool) -> str | None:
    """Why a process not hit by a declared fault did not go as it should (None: it did)."""
    if code is None:
        return "did not exit after the run (killed by the launcher)"
    if code < 0:
        return f"killed by signal {-code} ({_signal_name(-code)})"
    if code != 0:
        return f"exited with status {code}"
    if lost:
        return "stopped before the end of the run (lost; it exited 0)"
    return None


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return "unknown"


def _lost(procs_dir: Path) -> dict[str, float]:
    try:
        return dict(json.loads((procs_dir / "coordinator.json").read_text(encoding="utf-8")).get("lost") or {})
    except (OSError, ValueError):
        return {}


def write_signing_secrets(out: Path, run_id: str, vids: list[str], *, valid_s: float,
                          channels: tuple[str, ...] = (CHANNEL,)) -> dict[str, Path]:
    """Signed beacons (docs/security.md): a run signing CA, a key pair and certificate per vehicle,
    into ``out/secrets/signing-<process>.json`` (0600) for every vehicle (its own key and every
    certificate) and the channel, or each of its shards (the certificates): {process: path}."""
    from testbed.bus.pki import run_pki, write_signing_files

    return write_signing_files(Path(out) / SECRETS_DIR, run_pki(run_id, vids, valid_s=valid_s), [*vids, *channels])


def _add_signing(processes: dict, procs_dir: Path, s: Scenario) -> None:
    """Each vehicle's and the channel's beacon checks (the coordinator's ``coordinator.json``, from
    their final state and stats) into ``processes.<name>.signing``."""
    if not s.security.signing:
        return
    try:
        found = json.loads((procs_dir / "coordinator.json").read_text(encoding="utf-8")).get("signing") or {}
    except (OSError, ValueError):
        return
    for name, counts in found.items():
        if name in processes and isinstance(counts, dict) and all(
                isinstance(v, int) and not isinstance(v, bool) for v in counts.values()):
            processes[name]["signing"] = dict(counts)


def _add_to_metrics(out: Path, processes: dict, fired: list[dict]) -> None:
    """``metrics.json`` gains ``processes`` (every process's exit and faults) and ``faults`` (fired)."""
    path = out / "metrics.json"
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return
    metrics["processes"] = processes
    metrics["faults"] = fired
    write_json_atomic(path, metrics)


class _Faults:
    """The scenario's ``faults``, fired by this launcher once the run reaches each one's ``at_s``
    (seen from the vehicles' truth of step k: t_k >= at_s), from the Zenoh callback (``os.kill`` only;
    a pause's SIGCONT from a timer). ``fired``: what was done, when (run time and wall clock)."""

    def __init__(self, z: zenoh.Session, run_id: str, s: Scenario, children: dict[str, subprocess.Popen]) -> None:
        self.dt = s.step_s
        self.children = children
        self.pending = sorted(enumerate(s.faults), key=lambda x: x[1].at_s)
        absent = [f.process for _, f in self.pending if f.process not in children]
        if absent:
            raise LockstepError(f"faults on {', '.join(sorted(set(absent)))}: not a process this launcher "
                                "started (an external vehicle?)")
        self.fired: list[dict] = []
        self.timers: list[threading.Timer] = []
        self.lock = threading.Lock()
        self.subs = [z.declare_subscriber(key(run_id), self._on_truth) for key in (keys.truth, keys.step)] \
            if self.pending else []

    def _on_truth(self, sample: zenoh.Sample) -> None:
        m = truth_of(sample)
        if m is None:
            return
        t = m.k * self.dt
        with self.lock:
            while self.pending and self.pending[0][1].at_s <= t + 1e-9:
                i, f = self.pending.pop(0)
                self._fire(i, f, t)

    def _fire(self, i: int, f, t: float) -> None:
        p = self.children[f.process]
        record = {"index": i, "process": f.process, "action": f.action, "at_s": f.at_s, "fired_at_s": t,
                  "wall_unix_s": time.time(), "pid": p.pid}
        if f.pause_s is not None:
            record["pause_s"] = f.pause_s
        if p.poll() is not None:
            record["skipped"] = f"the process had already exited ({p.returncode})"
        else:
            sig = {"kill": signal.SIGKILL, "stop": signal.SIGTERM, "pause": signal.SIGSTOP}[f.action]
            os.kill(p.pid, sig)
            if f.action == "pause":
                timer = threading.Timer(f.pause_s, self._resume, (p,))
                timer.daemon = True
                timer.start()
                self.timers.append(timer)
        self.fired.append(record)

    @staticmethod
    def _resume(p: subprocess.Popen) -> None:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGCONT)

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.subs = []
        for timer in self.timers:  # a process still paused at the end is resumed, so it can stop
            if timer.is_alive():
                timer.cancel()
                timer.function(*timer.args)


def _check_early_exit(children: dict[str, subprocess.Popen], procs_dir: Path, fatal_only: bool = False,
                      channels: tuple[str, ...] = (CHANNEL,)) -> bool:
    """Raise if the coordinator or the channel failed, or the recorder refused its arguments;
    True once the coordinator exited."""
    for name in (COORDINATOR, *channels, RECORDER):
        p = children.get(name)
        rc = None if p is None else p.poll()
        if rc is None or (rc == 0):
            continue
        if name in channels and fatal_only and len(channels) == 1:
            continue  # a lost channel is the coordinator's to handle
        if name == RECORDER and rc != 2:
            continue  # a killed recorder leaves a truncated run.mcap; the run goes on
        raise LockstepError(f"process {name} exited with status {rc}; its log "
                            f"({procs_dir / (name + '.log')}):\n{_tail(procs_dir / (name + '.log'))}")
    return children[COORDINATOR].poll() is not None


class _RouterLost(LockstepError):
    """The run's own router is gone: every session of the run lost the bus."""


def _mark_bus_lost(out: Path, codes: dict[str, int | None], failure: dict) -> None:
    """A metrics.json the coordinator wrote after the router's loss gains ``complete: false``, why
    (``incomplete``) and ``processes``: past the loss it stepped every vehicle as a ghost (it saw
    each one's liveliness token go), so its numbers are not the run's."""
    path = out / "metrics.json"
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return
    metrics.update({"complete": False, "incomplete": failure["why"].split("; its log", 1)[0],
                    "processes": process_outcomes(codes, {}, [])})
    write_json_atomic(path, metrics)


def _check_router(router: subprocess.Popen | None, coord: subprocess.Popen, procs_dir: Path) -> None:
    """Raise once the run's own router is gone before the coordinator: every session of the run
    lost the bus, so the run cannot go on (the children are stopped and reaped by the caller).
    A router that exits 0 has seen every process of the run leave (``RunWatch``): only if the
    coordinator has not exited ``ROUTER_GRACE_S`` later is that a failure too."""
    rc = None if router is None else router.poll()
    if rc is None:
        return
    if rc == 0:
        try:
            coord.wait(timeout=ROUTER_GRACE_S)
            return
        except subprocess.TimeoutExpired:
            pass
    why = _why_failed(rc, False) or "exited (status 0) before the end of the run"
    log = procs_dir / "router.log"
    raise _RouterLost(f"router: {why}: every process of the run lost the bus, so the run cannot go on; "
                        f"its log ({log}):\n{_tail(log)}")


def _start_router(procs_dir: Path, run_secrets: RunSecrets | None, run_id: str) -> tuple[subprocess.Popen, str]:
    """The run's router as a child process (its Zenoh log, which counts denials, in
    ``procs/router.log``), once it printed ``router ready``; (process, endpoint). With ``--run-id``
    it also leaves by itself once every process of the run has left (should this launcher die)."""
    log_path = procs_dir / "router.log"
    auth = [] if run_secrets is None else ["--auth-file", str(run_secrets.users_file), "--acl",
                                           str(run_secrets.acl_file), "--log-denials"]
    env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}  # the denial count needs our log filter
    last = "(no log)"
    for _ in range(5):  # the free port may be taken between the probe and the bind
        ep = endpoint(free_port())
        with log_path.open("w", encoding="utf-8") as fh:
            p = subprocess.Popen([sys.executable, "-P", "-m", "testbed", "router", "--listen", ep,
                                  "--run-id", run_id, *auth],
                                 stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                 env=dict(env, PYTHONUNBUFFERED="1"))
        ready_by = time.monotonic() + ROUTER_READY_TIMEOUT_S
        while time.monotonic() < ready_by:
            if "router ready on" in log_path.read_text(encoding="utf-8", errors="replace"):
                return p, ep
            if p.poll() is not None:
                break
            time.sleep(0.02)
        last = _tail(log_path)
        if p.poll() is None:
            _stop_router(p)
            break
    raise LockstepError(f"cannot start the run's Zenoh router on 127.0.0.1; its log ({log_path}):\n{last}")


def _stop_router(p: subprocess.Popen) -> int | None:
    if p.poll() is None:
        p.terminate()
    try:
        return p.wait(timeout=EXIT_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.wait(timeout=5)


def _security(procs_dir: Path, run_secrets: RunSecrets | None) -> dict:
    """``processes.router.security`` of metrics.json: how the bus was guarded and what it refused."""
    if run_secrets is None:
        return {"bus": "open", "authentication": None, "access_control": None}
    from testbed.bus.denials import count_denials

    try:
        text = (procs_dir / "router.log").read_text(encoding="utf-8", errors="replace")
    except OSError:
        text = ""
    return {"bus": "authenticated", "authentication": "usrpwd", "access_control": "acl",
            "counted_from": "the router's Zenoh log (procs/router.log)", **count_denials(text)}


def _warn_denials(security: dict, procs_dir: Path) -> None:
    n, m = security.get("denied_messages") or 0, security.get("refused_sessions") or 0
    if n or m:
        print(f"testbed run: WARNING: the router refused {n} message(s) its access-control list does not allow "
              f"and {m} session(s) without valid credentials (metrics.json processes.router.security; "
              f"{procs_dir / 'router.log'})", file=sys.stderr, flush=True)


def mcap_size(out: Path):
    """``run.mcap``'s size in ``out`` now, as a function (-1 while there is none): the recorder's progress."""
    path = Path(out) / "run.mcap"

    def size() -> int:
        try:
            return path.stat().st_size
        except OSError:
            return -1
    return size


def wait_recorder(p, progress, until: float, stall_s: float = RECORDER_EXIT_TIMEOUT_S,
                  poll_s: float = RECORDER_POLL_S, clock=time.monotonic) -> int | None:
    """The recorder's exit code once it exits, waiting while it writes the backlog it has queued (a
    recorder behind by minutes at N = 50: docs/performance.md "scale"): as long as ``progress()``
    (``mcap_size``) changed in the last ``stall_s``, and at most until ``until`` (on ``clock``: its
    own wall limit, when it stops by itself); None if it still runs then. A fixed wait (60 s) killed
    a recorder that was still writing, and so failed a run whose recording was whole."""
    last, changed = progress(), clock()
    while True:
        left = min(until, changed + stall_s) - clock()
        if left <= 0:
            return p.poll()
        try:
            return p.wait(timeout=min(poll_s, left))
        except subprocess.TimeoutExpired:
            pass
        now = progress()
        if now != last:
            last, changed = now, clock()


def _reap(children: dict[str, subprocess.Popen], progress, until: float) -> dict[str, int | None]:
    """Terminate (SIGTERM: each stops cleanly) what still runs, kill what will not stop; exit codes.
    Once the coordinator is gone the recorder closes the recording by itself, after writing what it
    has queued (seconds to minutes behind when busy): it is waited for while it writes first
    (``wait_recorder``: ``progress``, at most until ``until``)."""
    coord, rec = children.get(COORDINATOR), children.get(RECORDER)
    for name, p in children.items():
        if p.poll() is None and name != RECORDER:
            p.terminate()
    if rec is not None and rec.poll() is None and coord is not None and coord.poll() is not None:
        wait_recorder(rec, progress, until)
    if rec is not None and rec.poll() is None:
        rec.terminate()
    end = time.monotonic() + EXIT_TIMEOUT_S
    for p in children.values():
        try:
            p.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)
    return {name: p.returncode for name, p in children.items()}
