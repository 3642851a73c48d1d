"""The one reader of a YAML file or built-in (scenarios and sweeps): its data, folder and errors."""

from __future__ import annotations

import pytest

from testbed.config.yamlsource import LocatedError, builtins, read_mapping


class _Error(LocatedError):
    pass


def test_reads_a_file_with_its_folder_and_lines(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text("seed: 3\nduration_s: 12.5\n", encoding="utf-8")
    raw, folder, src = read_mapping(str(f), "thing", _Error)
    assert raw == {"seed": 3, "duration_s": 12.5}
    assert folder == tmp_path.resolve()
    assert src.line_of("duration_s") == 2


def test_reads_a_builtin_of_the_package_or_of_a_subfolder():
    assert "paper-platoon" in builtins() and "comm-reliability" in builtins("sweeps")
    raw, folder, src = read_mapping("comm-reliability", "sweep", _Error, subdir="sweeps")
    assert folder is None and src.name == "sweeps/comm-reliability.yaml (built-in)"
    assert isinstance(raw, dict)
    assert builtins("no-such-folder") == []


@pytest.mark.parametrize("text, problem, where", [
    ("- 1\n- 2\n", "thing: the top level must be a mapping of fields", "{f}"),
    ("a: [1, 2\nb: 3\n", "thing: ", "{f}:2:2"),  # PyYAML: the unclosed list meets b
])
def test_problems_name_the_kind_and_where(tmp_path, text, problem, where):
    f = tmp_path / "bad.yaml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(_Error) as e:
        read_mapping(str(f), "thing", _Error)
    assert e.value.problems[0].startswith(problem)
    assert e.value.where[0].startswith(where.format(f=f))


def test_neither_file_nor_builtin_lists_the_builtins():
    with pytest.raises(_Error) as e:
        read_mapping("nope", "sweep", _Error, subdir="sweeps")
    assert e.value.problems == ["sweep: 'nope' is neither a file nor a built-in sweep "
                                "(built-ins: comm-reliability)"]
