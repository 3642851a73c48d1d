"""Bounded input (issue #19, item 5 in part): a scenario file that is too large, an alias bomb, a
recursive alias or a too-deep nesting is refused with exit 2 naming the file, before anything is
built; a step count past MAX_STEPS and a vehicle id that is a process name are refused naming the
field."""

from __future__ import annotations

import subprocess
import sys

import pytest

from testbed.config.names import PROCESS_NAMES
from testbed.config.scenario import MAX_STEPS, ScenarioError, load_scenario
from testbed.config.yamlsource import MAX_DEPTH, MAX_VALUES, YamlSyntaxError, load


def bomb(levels: int = 9, fan: int = 9) -> str:
    """``levels`` lists of ``fan`` aliases to the one before: fan**levels values once written out."""
    lines = ["name: bomb", f"l0: &l0 [{', '.join(['x'] * fan)}]"]
    lines += [f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * fan)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def test_an_alias_bomb_is_measured_not_built():
    text = bomb()
    assert len(text) < 500 and 9**9 > MAX_VALUES
    with pytest.raises(YamlSyntaxError) as exc:
        load(text, "b.yaml")
    assert exc.value.where.startswith("b.yaml:") and "alias bomb" in exc.value.what
    data, _ = load(bomb(3, 9), "small.yaml")  # 9**3 values: fine
    assert len(data["l2"]) == 9 and len(data["l2"][0]) == 9


@pytest.mark.parametrize("text, words", [
    ("a: &a [1, *a]\n", "recursive alias"),
    ("a: " + "[" * (MAX_DEPTH + 2) + "]" * (MAX_DEPTH + 2) + "\n", f"nested deeper than {MAX_DEPTH}"),
    ("a: " + "[" * 3000 + "]" * 3000 + "\n", "nested"),
])
def test_recursion_and_depth_are_refused(text, words):
    with pytest.raises(YamlSyntaxError) as exc:
        load(text, "x.yaml")
    assert words in exc.value.what and exc.value.where.startswith("x.yaml")


def test_the_cli_refuses_a_bomb_with_exit_2_naming_the_file(tmp_path):
    (tmp_path / "bomb.yaml").write_text(bomb(), encoding="utf-8")
    p = subprocess.run([sys.executable, "-m", "testbed", "validate", "bomb.yaml"], capture_output=True, text=True,
                       cwd=tmp_path, timeout=60)  # before the bound: 1.3 GB and minutes, until killed
    assert p.returncode == 2 and "bomb.yaml:" in p.stderr and "alias bomb" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr


def test_too_many_steps_are_refused_naming_the_field():
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-platoon", ["step_s=1e-9"])
    (line,) = [x for x in exc.value.lines() if "duration_s" in x]
    assert f"more than {MAX_STEPS:,}" in line and "2e+11 steps" in line
    load_scenario("paper-platoon", ["step_s=0.001"])  # 200,000 steps: fine


def test_force_accepts_an_absurd_size_and_the_limit_travels_with_the_scenario(tmp_path):
    import subprocess
    import sys

    from testbed.config.scenario import dump_yaml

    cmd = [sys.executable, "-m", "testbed", "validate", "paper-platoon", "--set", "step_s=1e-6"]
    refused = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "2e+08 steps, more than 10,000,000 (max_steps)" in refused.stderr
    assert "--force (validate, run) if you mean it" in refused.stderr
    forced = subprocess.run([*cmd, "--force"], capture_output=True, text=True, timeout=60)
    assert forced.returncode == 0, forced.stderr
    assert "200000000 steps" in forced.stdout and "1,000,000,005 vehicle-steps" in forced.stdout, forced.stdout
    s = load_scenario("paper-platoon", ["step_s=1e-6", f"max_steps={2**63 - 1}"])
    (tmp_path / "scenario.yaml").write_text(dump_yaml(s))  # what every process of the run re-reads
    assert load_scenario(str(tmp_path / "scenario.yaml")).max_steps == 2**63 - 1


@pytest.mark.parametrize("name", PROCESS_NAMES)
def test_a_vehicle_may_not_take_a_process_name(name):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("free-road", [f"vehicles.cav1.id={name}"])
    assert any(p.startswith(f"vehicles.{name}.id: '{name}' is the name of a process") for p in exc.value.problems)
