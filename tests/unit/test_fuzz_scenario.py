"""The scenario loader, fuzzed (issue #17, item 5).

Starting from the built-in scenarios (scenarios/*.yaml), mutated as data (keys deleted, values
retyped or out of range, unknown keys, vehicle ids that are no Zenoh key chunk: ``a/b``, ``*``,
``$x``, ``**``, ``cav 1``, ``''``, ``channel``) and as text (tabs, anchors and aliases, alias bombs and
recursive aliases, duplicate keys, truncation, invalid UTF-8, huge documents), and with random
``--set`` overrides: the only exception ``load_scenario`` / ``scenario_from_raw`` /
``apply_override`` raise is ``ScenarioError`` (the LocatedError family; a YAML problem is one
too), each problem naming its field (``path: what``) and, for a file, where it is written; never
RecursionError, TypeError, KeyError, ValueError or MemoryError; and never unbounded work (counted
in Python calls, not timed). A scenario it accepts is written out (``dump_yaml``) and read back
equal. The sweep file loader (``read_sweep``) gets the same text fuzz.

What the fuzz found in testbed/config/scenario.py (fixed; the examples are tests below): a ``--set``
value was parsed by PyYAML without the bounds of a scenario file, so a recursive alias raised
RecursionError and an alias bomb was walked in full (on a scenario read from a file); a value such
as ``2020-13-45`` raised ValueError; a path chunk such as ``²`` (a digit to ``str.isdigit``, not to
``int``) raised ValueError. A ``--set`` value is now read by yamlsource's bounded loader.

Examples per property: ``fuzz(n)`` below (derandomized); more with ``HYPOTHESIS_MAX_EXAMPLES=N``
(random, then, unless ``--hypothesis-seed`` fixes it): docs/reliability.md.
"""

from __future__ import annotations

import copy
import math
import os
import re
import shutil
import sys
import tempfile
from importlib import resources
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st
from test_fuzz_decoders import _get, _paths  # every (path, value) inside a JSON value; the value at a path

from testbed.config.scenario import (ScenarioError, apply_override, dump_yaml, load_scenario, read_raw,
                                     scenario_from_raw)
from testbed.config.yamlsource import LocatedError, builtins
from testbed.studies.sweep import SweepError, read_sweep

N = int(os.environ.get("HYPOTHESIS_MAX_EXAMPLES", "0")) or None


def fuzz(n: int):
    return settings(max_examples=N or n, deadline=None, derandomize=N is None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


NAMES = builtins()
TEXTS = {n: resources.files("scenarios").joinpath(f"{n}.yaml").read_text("utf-8") for n in NAMES}
RAWS = {n: read_raw(n)[0] for n in NAMES}
BAD_IDS = ("a/b", "*", "**", "$x", "$*", "?", "#", "cav 1", "", "channel", "coordinator", "Recorder", "router",
           "a" * 33, "1cav", "cav1/", "é", "cav.1", "cav\n1", "-x", "_x")
TMP = Path(tempfile.mkdtemp(prefix="fuzz-scenario-"))


@pytest.fixture(scope="module", autouse=True)
def _remove_the_files_written():
    yield
    shutil.rmtree(TMP, ignore_errors=True)


class TooMuchWork(Exception):
    pass


def bounded(fn, *args, calls: int = 3_000_000):
    """``fn(*args)``, stopped with ``TooMuchWork`` after ``calls`` Python calls: the work is bounded
    (an alias bomb walked in full is hundreds of millions of calls), whatever the machine's speed."""
    n = 0

    def count(frame, event, arg):
        nonlocal n
        n += 1
        if n > calls:
            raise TooMuchWork(f"more than {calls:,} Python calls")

    old = sys.gettrace()
    sys.settrace(count)
    try:
        return fn(*args)
    finally:
        sys.settrace(old)


# 'field.path: what is wrong' (a field may be named ':' or 'a b'; an id, as written, may hold a newline)
_PROBLEM = re.compile(r"^\S.*?: \S", re.DOTALL)


def check_error(exc: LocatedError, file: str | None = None) -> None:
    """Every problem names its field (``path: what``) and, for a scenario read from ``file``, where."""
    assert exc.problems, exc
    for p in exc.problems:
        assert p.startswith("--set ") or _PROBLEM.match(p), p  # a --set that is no PATH=VALUE names itself
    if file is not None:
        assert exc.where is not None and len(exc.where) == len(exc.problems), exc
        for w in exc.where:
            assert w.startswith(file) or w.startswith("--set "), (w, exc.problems)


def loads(fn, *args, file: str | None = None):
    """The scenario ``fn(*args)`` returns, or None for a ScenarioError (checked); anything else fails."""
    try:
        return bounded(fn, *args)
    except ScenarioError as exc:
        check_error(exc, file)
        return None


def write(text: str | bytes, name: str = "s.yaml") -> str:
    folder = Path(tempfile.mkdtemp(dir=TMP))
    path = folder / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
    return str(path)


def round_trips(s) -> None:
    """An accepted scenario, written out and read back, is the same scenario."""
    again = load_scenario(write(dump_yaml(s)))
    assert again == s


# ------------------------------------------------------------------ the built-ins themselves
@pytest.mark.parametrize("name", NAMES)
def test_every_builtin_loads_and_round_trips(name):
    s = load_scenario(name)
    round_trips(s)
    assert load_scenario(write(TEXTS[name])) == s


# ------------------------------------------------------------------ mutated as data
json_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(), st.text(max_size=12))
json_values = st.recursive(json_scalars, lambda kids: st.lists(kids, max_size=3)
                           | st.dictionaries(st.text(max_size=8), kids, max_size=3), max_leaves=10)
_HOSTILE = st.one_of(
    json_values, st.sampled_from(BAD_IDS),
    st.sampled_from([-1, 0, 1, -1e308, 1e308, math.nan, math.inf, -math.inf, 2**63, 2**64, 1e-300, -0.0, True,
                     False, None, "", "1.5", "nan", [], {}, [[]], [1, 2, 3], {"kind": "constant"},
                     {"model": "iadm"}, {"model": "scripted"}, "x" * 1000])).map(copy.deepcopy)


@st.composite
def mutated_raw(draw):
    name = draw(st.sampled_from(NAMES))
    raw = copy.deepcopy(RAWS[name])
    for _ in range(draw(st.integers(1, 3))):
        path, value = draw(st.sampled_from(list(_paths(raw))))
        op = draw(st.sampled_from(["delete", "retype", "scale", "unknown", "bad_id", "bigger"]))
        if not path:  # the top level stays a mapping (read_mapping refuses anything else before)
            continue
        parent, key = _get(raw, path[:-1]), path[-1]
        if op == "delete":
            del parent[key]
        elif op == "retype":
            parent[key] = draw(_HOSTILE)
        elif op == "scale" and isinstance(value, (int, float)) and not isinstance(value, bool):
            parent[key] = value * draw(st.sampled_from([-1, 0, 2, 10, 1e6, 1e300, 0.5, 1e-9]))
        elif op == "unknown" and isinstance(value, dict):
            value[draw(st.sampled_from(["x", "Id", "seed ", "kind", "model", "id", "vehicles"]))] = draw(_HOSTILE)
        elif op == "bad_id" and isinstance(raw, dict) and isinstance(raw.get("vehicles"), list) and raw["vehicles"]:
            v = draw(st.sampled_from(raw["vehicles"]))
            if isinstance(v, dict):
                v["id"] = draw(st.sampled_from(BAD_IDS))
        elif op == "bigger" and isinstance(value, list) and value:
            parent[key] = value * draw(st.integers(2, 20))
    return raw


@fuzz(250)
@given(mutated_raw())
def test_mutated_scenarios_are_a_scenario_error_or_round_trip(raw):
    s = loads(scenario_from_raw, raw)
    if s is not None:
        round_trips(s)


@pytest.mark.parametrize("bad", BAD_IDS)
def test_an_id_that_is_no_key_chunk_or_a_process_name_is_refused_naming_the_id(bad):
    raw = copy.deepcopy(RAWS["paper-platoon"])
    raw["vehicles"][1]["id"] = bad
    with pytest.raises(ScenarioError) as e:
        scenario_from_raw(raw)
    check_error(e.value)
    assert any(p.startswith(f"vehicles.{bad}.id: ") or p.startswith("vehicles.1.id: ") for p in e.value.problems), \
        e.value.problems
    with pytest.raises(ScenarioError) as e:  # the same by --set, on a file: the error names the --set
        load_scenario(write(TEXTS["paper-platoon"]), [f"vehicles.cav1.id={yaml.safe_dump(bad).strip()}"])
    check_error(e.value)


# ------------------------------------------------------------------ mutated as text
def _bomb(levels: int, width: int = 9) -> str:
    lines = [f"a0: &a0 [{', '.join(['x'] * width)}]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * width)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


TEXT_SNIPPETS = [
    "\t", "  ", "\n", ":", "- ", "&a ", "*a", "&a [*a]", "{", "[", "]", "}", "!!python/object:os.system x",
    "!!binary aGk=", "2020-13-45", "!!int abc", "? [1]\n: x", "<<: *nope", "\x00", "\x07", "\ufeff", "\ud800",
    "%YAML 1.1\n---\n", "---\n", "...\n", "'", '"', "#", "|", ">", "!!set {1, 2}", "~", ".nan", ".inf",
    "1e400", "9" * 5000,
]


@st.composite
def mutated_text(draw):
    """A built-in's text (or a mutated scenario dumped as YAML), changed 0..3 times as text."""
    base = draw(st.sampled_from(NAMES))
    text = TEXTS[base] if draw(st.booleans()) else yaml.safe_dump(draw(mutated_raw()), allow_unicode=True)
    data = text.encode("utf-8", "surrogatepass")
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["insert", "delete_line", "duplicate_line", "truncate", "tab", "anchor",
                                   "bomb", "recursive", "utf8", "huge", "indent"]))
        lines = data.split(b"\n")
        i = draw(st.integers(0, max(0, len(lines) - 1)))
        if op == "insert":
            at = draw(st.integers(0, len(data)))
            data = data[:at] + draw(st.sampled_from(TEXT_SNIPPETS)).encode("utf-8", "surrogatepass") + data[at:]
        elif op == "delete_line":
            data = b"\n".join(lines[:i] + lines[i + 1:])
        elif op == "duplicate_line":  # a duplicate key, most often
            data = b"\n".join(lines[:i + 1] + [lines[i]] + lines[i + 1:])
        elif op == "truncate":
            data = data[:draw(st.integers(0, len(data)))]
        elif op == "tab":
            data = b"\n".join(lines[:i] + [lines[i].replace(b"  ", b"\t", 1)] + lines[i + 1:])
        elif op == "anchor":  # an anchor on one value, aliased on another line
            m = re.match(rb"^(\s*(?:- )?[A-Za-z_]+: )(.*)$", lines[i])
            j = draw(st.integers(0, max(0, len(lines) - 1)))
            n = re.match(rb"^(\s*(?:- )?[A-Za-z_]+: )(.*)$", lines[j])
            if m and n and j > i:
                lines[i] = m.group(1) + b"&anc " + m.group(2)
                lines[j] = n.group(1) + b"*anc"
                data = b"\n".join(lines)
        elif op == "bomb":
            data = _bomb(draw(st.integers(2, 10))).encode() + data
        elif op == "recursive":
            data = data + b"\nextra: &r [1, *r]\n" if draw(st.booleans()) else data + b"\nextra: &r {a: *r}\n"
        elif op == "utf8":
            at = draw(st.integers(0, len(data)))
            data = data[:at] + draw(st.sampled_from([b"\xff", b"\xc3", b"\xed\xa0\x80", b"\xe9"])) + data[at:]
        elif op == "huge":
            data = data + b"\ndescription: " + b"x" * draw(st.sampled_from([10**4, 11 * 2**20]))
        elif op == "indent":
            data = b"\n".join(lines[:i] + [b"  " + lines[i]] + lines[i + 1:])
    return data


@fuzz(120)
@given(mutated_text())
@example(_bomb(10).encode() + TEXTS["paper-platoon"].encode())
@example(TEXTS["paper-platoon"].encode() + b"\nextra: &r [1, *r]\n")
@example(TEXTS["paper-platoon"].encode() + b"\nseed: 4\n")
@example(TEXTS["paper-platoon"].replace("seed:", "seed: 2020-13-45 #").encode())
@example(TEXTS["paper-platoon"].encode("utf-8") + "\ndescription: caf\xe9\n".encode("latin-1"))
@example(b"[" * 100_000)
@example(b"a: " + b"{a: " * 10_000)
def test_mutated_yaml_text_is_a_scenario_error_naming_the_file_or_round_trips(data):
    path = write(data)
    s = loads(load_scenario, path, file=path)
    if s is not None:
        round_trips(s)


def test_a_huge_document_is_refused_before_it_is_parsed_and_a_big_one_is_read_with_linear_work():
    path = write(TEXTS["paper-platoon"] + "\ndescription: " + "x" * (11 * 2**20) + "\n")
    with pytest.raises(ScenarioError) as e:
        bounded(load_scenario, path, calls=10_000)
    assert e.value.where == [path] and "too large" in e.value.problems[0]
    # 1 MB (under the bound): parsed, about one Python call per character (PyYAML's scanner), refused
    # for its unknown field at its line
    path = write(TEXTS["paper-platoon"] + "extra: " + "x" * 2**20 + "\n")
    with pytest.raises(ScenarioError) as e:
        bounded(load_scenario, path, calls=3 * 2**20)
    assert e.value.problems == ["extra: unknown field (not allowed here)"]
    assert e.value.where == [f"{path}:{TEXTS['paper-platoon'].count(chr(10)) + 1}"]


def test_an_alias_bomb_or_a_recursive_alias_in_the_file_is_refused_at_its_line():
    path = write(_bomb(9) + TEXTS["paper-platoon"])
    with pytest.raises(ScenarioError) as e:
        bounded(load_scenario, path, calls=500_000)
    assert "alias bomb" in e.value.problems[0] and e.value.where[0].startswith(f"{path}:")
    path = write(TEXTS["paper-platoon"] + "extra: &r [1, *r]\n")
    with pytest.raises(ScenarioError, match="recursive alias"):
        bounded(load_scenario, path, calls=500_000)


# ------------------------------------------------------------------ --set overrides
def _set_paths(raw) -> list[str]:
    """Dotted paths of a scenario as --set writes them, vehicles by id, by index and by '*'."""
    out = []
    for path, _ in _paths(raw):
        if not path:
            continue
        chunks = [str(p) for p in path]
        out.append(".".join(chunks))
        if len(path) >= 2 and path[0] == "vehicles" and isinstance(path[1], int):
            v = raw["vehicles"][path[1]]
            if isinstance(v, dict) and isinstance(v.get("id"), str):
                out.append(".".join(["vehicles", v["id"], *chunks[2:]]))
            out.append(".".join(["vehicles", "*", *chunks[2:]]))
    return out


SET_PATHS = sorted({p for raw in RAWS.values() for p in _set_paths(raw)})
set_values = st.one_of(
    st.sampled_from(["1", "0", "-1", "1e9", "1e-9", "1e400", ".nan", "-.inf", "true", "null", "~", "", "[]", "{}",
                     "[1, 2]", "{a: 1}", "{kind: constant, value_s: 0.1}", "iadm", "scripted", "human", "x y",
                     "'quoted'", "\"a/b\"", "*", "**", "$x", "a/b", "cav 1", "channel", "[", "{a: [1", ": :", "- - -",
                     "!!binary aGk=", "!!set {1}", "2020-01-01", "9" * 40, "{a: 1, b: 2}", "[[[[[[]]]]]]",
                     "!!python/name:os.system", "=", "==", "a=b"]),
    st.sampled_from(BAD_IDS).map(lambda s: yaml.safe_dump(s).strip().removesuffix("\n...")),
    st.text(max_size=15))
set_paths = st.one_of(
    st.sampled_from(SET_PATHS),
    st.lists(st.one_of(st.sampled_from(["vehicles", "*", "0", "-1", "99", "cav1", "controller", "model", "channel",
                                        "default", "links", "metrics", "x", "", " ", "seed", "pdr", "kind"]),
                       st.text(max_size=5)), min_size=1, max_size=5).map(".".join))


@fuzz(250)
@given(st.sampled_from(NAMES), st.lists(st.tuples(set_paths, set_values), min_size=1, max_size=3),
       st.booleans())
def test_set_overrides_are_a_scenario_error_naming_the_field_or_round_trip(name, sets, from_file):
    assignments = [f"{p}={v}" for p, v in sets]
    source = write(TEXTS[name]) if from_file else name
    s = loads(load_scenario, source, assignments, file=source if from_file else None)
    if s is not None:
        round_trips(s)


@fuzz(200)
@given(st.text(max_size=30))
def test_any_set_text_is_a_scenario_error_or_applies(assignment):
    try:
        out = bounded(apply_override, RAWS["paper-platoon"], assignment)
    except ScenarioError as exc:
        check_error(exc)
    else:
        assert isinstance(out, dict)


# What the fuzz found in testbed/config/scenario.py (fixed).


@pytest.mark.parametrize("value", ["&a [*a]", "[{sender: lead, receiver: cav1, latency: &a [*a]}]"])
def test_a_recursive_alias_in_a_set_value_is_a_scenario_error(value):
    path = write(TEXTS["paper-platoon"])
    key = "channel.links" if value.startswith("[{") else "channel.default.x"
    with pytest.raises(ScenarioError):
        bounded(load_scenario, path, [f"{key}={value}"])


def test_an_alias_bomb_in_a_set_value_is_refused_with_bounded_work():
    bomb = "[" + ", ".join(["&a0 [x, x, x, x, x, x, x, x, x]"] + [
        f"&a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 9)]) + "]"  # 9**8 values expanded
    path = write(TEXTS["paper-platoon"])
    with pytest.raises(ScenarioError):
        bounded(load_scenario, path, [f"channel.default.x={bomb}"], calls=500_000)


@pytest.mark.parametrize("assignment", ["seed=2020-13-45", "description=!!int abc", "seed=!!bool maybe",
                                        "vehicles.cav1.length_m=!!float x"])
def test_a_set_value_pyyaml_cannot_construct_is_a_scenario_error_or_its_text(assignment):
    s = loads(load_scenario, "paper-platoon", [assignment])  # ScenarioError, or the text as a string
    assert s is None or s.description == "!!int abc", s


def test_a_path_chunk_that_is_a_digit_but_no_number_is_a_scenario_error():
    with pytest.raises(ScenarioError):
        load_scenario("paper-platoon", ["vehicles.².length_m=4"])


# ------------------------------------------------------------------ the sweep file
SWEEPS = {n: resources.files("scenarios").joinpath(f"sweeps/{n}.yaml").read_text("utf-8") for n in builtins("sweeps")}


@fuzz(150)
@given(st.sampled_from(sorted(SWEEPS)), st.integers(0, 4), st.data())
def test_mutated_sweep_files_are_a_sweep_error_naming_the_file(name, n, data):
    text = SWEEPS[name].encode()
    for _ in range(n):
        lines = text.split(b"\n")
        i = data.draw(st.integers(0, len(lines) - 1))
        op = data.draw(st.sampled_from(["insert", "delete_line", "duplicate_line", "truncate", "bomb", "utf8",
                                        "retype"]))
        if op == "insert":
            at = data.draw(st.integers(0, len(text)))
            text = text[:at] + data.draw(st.sampled_from(TEXT_SNIPPETS)).encode("utf-8", "surrogatepass") + text[at:]
        elif op == "delete_line":
            text = b"\n".join(lines[:i] + lines[i + 1:])
        elif op == "duplicate_line":
            text = b"\n".join(lines[:i + 1] + [lines[i]] + lines[i + 1:])
        elif op == "truncate":
            text = text[:data.draw(st.integers(0, len(text)))]
        elif op == "bomb":
            text = _bomb(data.draw(st.integers(2, 10))).encode() + text
        elif op == "utf8":
            at = data.draw(st.integers(0, len(text)))
            text = text[:at] + b"\xff" + text[at:]
        elif op == "retype":
            m = re.match(rb"^(\s*(?:- )?[A-Za-z_]+: )(.*)$", lines[i])
            if m:
                lines[i] = m.group(1) + data.draw(st.sampled_from(
                    [b"-1", b"0", b"1e400", b".nan", b"[]", b"{}", b"a/b", b"'*'", b"[1, 1]", b"true", b"~",
                     b"2020-01-01", b"[2020-01-01]", b"{x: 1}", b"9999999999999999999999"]))
                text = b"\n".join(lines)
    path = write(text, "sweep.yaml")
    try:
        spec, folder = bounded(read_sweep, path)
    except SweepError as exc:
        check_error(exc, path)
    else:
        assert folder == Path(path).parent and spec.name
