"""The one reader of a YAML file or built-in (scenarios and sweeps): its data, folder and errors."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from testbed.config.yamlsource import LocatedError, YamlSyntaxError, builtins, load, read_mapping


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
                                "(built-ins: attack-detection, comm-reliability, comm-reliability-large)"]


# What the fuzz of the scenario loader found (tests/unit/test_fuzz_scenario.py): PyYAML's scalar
# constructors and its reader raised their own exceptions past load(), a key written twice lost the
# first value silently, and a file that is not UTF-8 or cannot be read raised past read_mapping.
@pytest.mark.parametrize("text, where, what", [
    ("a: 2020-13-45\n", "t.yaml:1:4", "'2020-13-45' is not a valid timestamp (month must be in 1..12)"),
    ("a: 2001-02-30\n", "t.yaml:1:4", "'2001-02-30' is not a valid timestamp (day is out of range for month)"),
    ("b: 1\na: !!int abc\n", "t.yaml:2:4", "'abc' is not a valid int"),
    ("a: !!int 1e3\n", "t.yaml:1:4", "'1e3' is not a valid int"),
    ("a: !!float abc\n", "t.yaml:1:4", "'abc' is not a valid float"),
    ("a: !!bool maybe\n", "t.yaml:1:4", "'maybe' is not a valid bool"),
    ("a: !!timestamp x\n", "t.yaml:1:4", "'x' is not a valid timestamp"),
    ("a: " + "9" * 5000 + "\n", "t.yaml:1:4", "is not a valid int (Exceeds the limit (4300 digits)"),
    ("a: 1\nb: \x00\n", "t.yaml:2:4", "character U+0000 is not allowed"),
    ("a: \x07\n", "t.yaml:1:4", "character U+0007 is not allowed"),
])
def test_every_scalar_and_character_problem_is_a_yaml_syntax_error_at_its_line(text, where, what):
    with pytest.raises(YamlSyntaxError) as e:
        load(text, "t.yaml")
    assert e.value.where == where and what in e.value.what, (e.value.where, e.value.what)


def test_a_key_written_twice_is_refused_at_the_second():
    with pytest.raises(YamlSyntaxError) as e:
        load("seed: 1\nname: x\nseed: 2\n", "t.yaml")
    assert e.value.where == "t.yaml:3:1"
    assert e.value.what == "duplicate key 'seed' (first on line 1): a later one would silently replace it"
    with pytest.raises(YamlSyntaxError, match="duplicate key 'id'"):
        load("vehicles:\n  - {id: a, id: b}\n", "t.yaml")
    # not duplicates: 1 and '1' are two keys; a merge key's fields may be replaced (that is what it is for)
    assert load("1: a\n'1': b\n", "t.yaml")[0] == {1: "a", "1": "b"}
    data, _ = load("base: &b {x: 1, y: 2}\nv:\n  <<: *b\n  y: 3\n", "t.yaml")
    assert data["v"] == {"x": 1, "y": 3}


def test_a_file_that_is_not_utf8_or_cannot_be_read_is_the_callers_error(tmp_path, monkeypatch):
    f = tmp_path / "latin1.yaml"
    f.write_bytes("seed: 1\nname: caf\xe9\n".encode("latin-1"))
    with pytest.raises(_Error) as e:
        read_mapping(str(f), "thing", _Error)
    assert e.value.problems == ["thing: not UTF-8 text: byte b'\\xe9' at offset 17"]
    assert e.value.where == [f"{f}:2:10"]
    with pytest.raises(_Error, match="is neither a file nor a built-in"):
        read_mapping("x" * 5000, "thing", _Error)  # a name too long for the file system
    secret = tmp_path / "secret.yaml"
    secret.write_text("seed: 1\n")

    def denied(self):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "read_bytes", denied)  # (as root a chmod 0 file is still readable)
    with pytest.raises(_Error) as e:
        read_mapping(str(secret), "thing", _Error)
    assert e.value.problems == [f"thing: cannot read {secret}: Permission denied"]


@pytest.mark.parametrize("text", ["[" * 2**20, "{a: " * 2**18, "a: " + "[" * 65 + "]" * 65])
def test_a_flow_collection_nested_too_deeply_is_refused_as_it_is_scanned(text):
    # PyYAML's scanner keeps one possible simple key per open '[' and looks through all of them at
    # every token: 10**5 of them took minutes (counted here in calls, not timed)
    calls = 0

    def count(frame, event, arg):
        nonlocal calls
        calls += 1

    old = sys.gettrace()
    sys.settrace(count)
    try:
        with pytest.raises(YamlSyntaxError) as e:
            load(text, "t.yaml")
    finally:
        sys.settrace(old)
    assert e.value.what == "not valid YAML: nested deeper than 64 levels", e.value.what
    assert calls < 100_000, calls


def test_a_problem_on_a_field_named_with_a_colon_is_located_at_its_set():
    # found by the fuzz: '--set :=1' gave ':: unknown field', located at the file, not the --set
    src = load("seed: 1\n", "t.yaml")[1]
    assert src.locate([":: unknown field (not allowed here)"], [":=1"]) == ["--set :"]
    assert src.locate(["seed: must be an integer"], []) == ["t.yaml:1"]
