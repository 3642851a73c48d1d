"""What users install: the wheel, built from this tree and installed (not editable) into a fresh venv
in a temporary folder outside the source tree, run from a working directory that holds folders of
the user's own named like our packages (``scenarios/``, ``channel/``, ``vehicles/``).

An editable install (what the rest of the suite uses) reads the source tree, so a package or data
file the wheel leaves out is never missed there; this module is where it would be.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ("testbed", "vehicles", "channel", "scenarios")  # pyproject: packages.find include
ROLES = ("router", "coordinator", "channel", "recorder", "vehicle", "viewer")  # compose's roles
IGNORE = shutil.ignore_patterns(".git", ".venv", "runs", "build", "dist", "*.egg-info", "__pycache__",
                                ".pytest_cache", "tests", "bench")


def _source_packages() -> set[str]:
    return {".".join(d.relative_to(ROOT).parts) for top in SHIPPED for d in (ROOT / top).rglob("*")
            if d.is_dir() and (d / "__init__.py").is_file() and "__pycache__" not in d.parts}


def _builtin_files() -> set[str]:
    return {str(p.relative_to(ROOT)) for p in (ROOT / "scenarios").rglob("*") if p.suffix in (".yaml", ".csv")}


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict:
    """Build the wheel from a copy of this tree, install it into a fresh venv, and make a hostile cwd."""
    base = tmp_path_factory.mktemp("installed")
    src, dist, venv = base / "src", base / "dist", base / "venv"
    shutil.copytree(ROOT, src, ignore=IGNORE)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    # the fresh venv is made while the wheel builds (neither needs the other)
    making = subprocess.Popen([sys.executable, "-m", "venv", str(venv)])
    try:
        build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(dist), str(src)],
                               capture_output=True, text=True, env=env, timeout=600)
    finally:
        assert making.wait(timeout=120) == 0
    assert build.returncode == 0, build.stderr
    (wheel,) = dist.glob("v2x_testbed-*.whl")
    pip = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", str(wheel)],
                         capture_output=True, text=True, env=env, timeout=900)
    assert pip.returncode == 0, pip.stderr
    cwd = base / "work"
    # the user's own folders, named like our top-level packages: none of them may shadow ours
    for name in ("scenarios", "channel", "vehicles"):
        (cwd / name).mkdir(parents=True)
        (cwd / name / "__init__.py").write_text("raise ImportError('the user\\'s own package was imported')\n")
    (cwd / "scenarios" / "paper-platoon.yaml").write_text("name: [not the built-in\n")
    return {"wheel": wheel, "venv": venv, "cwd": cwd, "env": env}


def _run(installed: dict, *argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
    cmd = [str(installed["venv"] / "bin" / argv[0]), *argv[1:]]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=installed["cwd"], env=installed["env"],
                          timeout=timeout)


def _run_each(installed: dict, argvs: list[tuple[str, ...]]) -> list[subprocess.CompletedProcess]:
    """``_run`` of each argv, a few at a time (independent commands, each in a process of its own),
    the results in the order of ``argvs``."""
    with ThreadPoolExecutor(max_workers=3) as pool:
        return list(pool.map(lambda argv: _run(installed, *argv), argvs))


def test_the_wheel_holds_every_package_and_data_file(installed):
    with zipfile.ZipFile(installed["wheel"]) as z:
        names = set(z.namelist())
        meta = next(z.read(n).decode() for n in names if n.endswith(".dist-info/METADATA"))
    packages = {n.rsplit("/", 1)[0].replace("/", ".") for n in names if n.endswith("/__init__.py")}
    assert _source_packages() <= packages, f"left out of the wheel: {sorted(_source_packages() - packages)}"
    assert {"testbed.procs", "testbed.record"} <= packages
    assert _builtin_files() <= names, f"data left out: {sorted(_builtin_files() - names)}"
    assert {f"{p}/py.typed" for p in ("testbed", "vehicles", "channel")} <= names
    assert "License-Expression: Apache-2.0" in meta
    assert not any(n.startswith(("tests/", "bench/")) for n in names)


def test_version_and_every_builtin_scenario_validates(installed):
    from importlib.metadata import version

    p = _run(installed, "testbed", "--version")
    assert p.returncode == 0 and p.stdout.strip() == f"testbed {version('v2x-testbed')}", p.stderr
    names = sorted(f.stem for f in (ROOT / "scenarios").glob("*.yaml"))
    assert "paper-platoon" in names
    cases = [(name, how) for name in names for how in (("testbed",), ("python", "-m", "testbed"))]
    for (name, how), p in zip(cases, _run_each(installed, [(*how, "validate", name) for name, how in cases])):
        assert p.returncode == 0, f"{' '.join(how)} validate {name}: {p.stderr}"
        assert p.stdout.startswith(f"ok: {name}: "), p.stdout


def test_every_compose_role_imports(installed):
    *roles, p = _run_each(installed, [*(("testbed", role, "--help") for role in ROLES),
                                      ("rerun", "--help")])  # the last: what the viewer starts
    for role, q in zip(ROLES, roles):
        assert q.returncode == 0 and "usage: testbed" in q.stdout, f"{role}: {q.stderr}"
    assert p.returncode == 0 and "--serve-web" in p.stdout, p.stderr


def test_a_lockstep_run_its_report_and_replay(installed):
    out = installed["cwd"] / "run"
    p = _run(installed, "testbed", "run", "paper-platoon", "--mode", "lockstep", "--duration-s", "5",
             "--rerun", "none", "--out", str(out))
    assert p.returncode == 0, p.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["mode"] == "lockstep" and metrics["duration_s"] == 5.0
    assert metrics["platoon"]["collisions"] == 0
    with (out / "run.mcap").open("rb") as fh:
        topics = {ch.topic for ch in make_reader(fh).get_summary().channels.values()}
    ids = ("lead", "cav1", "cav2", "cav3", "cav4")
    assert {f"/{kind}/{v}" for kind in ("truth", "tx") for v in ids} <= topics, sorted(topics)
    p = _run(installed, "testbed", "report", str(out), "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["platoon"] == metrics["platoon"]
    rrd = installed["cwd"] / "replay.rrd"
    p = _run(installed, "testbed", "replay", str(out / "run.mcap"), "--save", str(rrd))
    assert p.returncode == 0, p.stderr
    assert rrd.stat().st_size > 10_000
