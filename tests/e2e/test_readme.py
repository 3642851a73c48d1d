"""The README's example commands are run, so they cannot drift from the code."""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[2] / "README.md"


def readme_commands() -> list[str]:
    text = README.read_text(encoding="utf-8")
    blocks = re.findall(r"```bash\n(.*?)```", text, flags=re.S)
    cmds = []
    for block in blocks:
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            # `testbed paper` has its own end-to-end test (tests/e2e/test_cli.py); the built-in sweep
            # (4,200 runs, minutes) too: tests/e2e/test_sweep.py runs `testbed sweep` on a reduced grid
            # of its five controllers and expands the built-in
            if line.startswith(".venv/bin/testbed ") and not line.startswith((".venv/bin/testbed paper",
                                                                               ".venv/bin/testbed sweep")):
                cmds.append(line)
    return cmds


def test_readme_has_examples():
    assert len(readme_commands()) >= 4


@pytest.mark.parametrize("command", readme_commands())
def test_readme_example_runs(command, tmp_path):
    args = shlex.split(command)[1:]
    if args[0] == "run":
        args += ["--out", str(tmp_path / "run")]
    proc = subprocess.run([sys.executable, "-m", "testbed", *args], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    if args[0] == "run":
        assert (tmp_path / "run" / "metrics.json").is_file()


def test_readme_setup_commands_are_the_ci_command():
    ci = (README.parent / ".ci" / "run").read_text(encoding="utf-8")
    text = README.read_text(encoding="utf-8")
    setup = re.search(r"## Set up and run.*?```bash\n(.*?)```", text, flags=re.S).group(1)
    commands = [line for line in setup.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert commands[1:] == ["bash .ci/run"], commands  # the second set-up command is what CI runs
    assert commands[0].endswith(".venv/bin/testbed run paper-platoon --mode lockstep --rerun none")
    assert "pip install -q -e '.[test,bench]'" in ci  # bench: SUMO for tests/e2e/test_sumo_reference.py
    # the default suite as it is (its slowest tests listed), then the marked ones
    assert re.search(r"^\.venv/bin/python -m pytest -q( --durations=\d+)? +#", ci, flags=re.M), ci
    assert ".venv/bin/python -m pytest -q -m container" in ci


def readme_python_api() -> str:
    """The code block of the README's "Python API" section."""
    text = README.read_text(encoding="utf-8")
    return re.search(r"## Python API\n.*?```python\n(.*?)```", text, flags=re.S).group(1)


def test_readme_python_api_example_runs(tmp_path):
    """The three lines as a user runs them: in a fresh interpreter, from a folder of their own."""
    code = readme_python_api()
    assert len(code.strip().splitlines()) == 3
    script = code + "assert len(r.metrics) > 0 and len(r.trajectories) == 5 * 201, r\nprint(r.run_dir)\n"
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path,
                          timeout=120, env={**os.environ, "PYTHONPATH": str(README.parent)})
    assert proc.returncode == 0, proc.stderr
    run_dir = tmp_path / proc.stdout.strip().splitlines()[-1]
    assert run_dir.parent == tmp_path / "runs" and (run_dir / "metrics.parquet").is_file()
