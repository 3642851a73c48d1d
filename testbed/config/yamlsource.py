"""YAML read with its source, so an error names the file and the line (``my.yaml:12: field: what``).

``load(text, name)`` parses once (PyYAML's safe loader) and keeps the node tree beside the data;
``Source.locate(problems)`` tells, for each ``dotted.path: what is wrong`` problem, ``name:line``,
the line being where that field is written (or, for a field that is not written, where its nearest
written parent is). Paths are the ones the scenario and sweep errors use: dotted, list items by
index (``grid[0]`` or ``links.0``) or, for mappings with an ``id``, by that id (``vehicles.cav2``).
A problem on a path a ``--set`` override wrote names the override instead of a line.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

_CHUNK = re.compile(r"[^.\[\]]+")


class LocatedError(Exception):
    """Problems of a YAML input: ``problems`` are 'field.path: what is wrong' lines, ``where`` (if
    known) the file and line of each (``file.yaml:12``, or the ``--set`` that wrote it)."""

    def __init__(self, problems: list[str], where: list[str] | None = None):
        self.problems = problems
        self.where = where
        super().__init__("\n".join(self.lines()))

    def lines(self) -> list[str]:
        """The problems as a person reads them: ``file.yaml:12: field.path: what is wrong``."""
        return located(self.problems, self.where)


class YamlSyntaxError(ValueError):
    """Text that is not YAML: ``where`` is ``name:line:column``, ``what`` PyYAML's words."""

    def __init__(self, where: str, what: str) -> None:
        super().__init__(f"{where}: {what}")
        self.where, self.what = where, what


@dataclass(frozen=True)
class Source:
    name: str  # a file's path, or e.g. "paper-platoon.yaml (built-in)"
    root: Any = None  # the yaml.Node tree of the document, None for an empty one

    def line_of(self, path: str) -> int | None:
        """1-based line of the field at dotted ``path`` (or of its nearest written parent)."""
        node, line = self.root, None
        if node is None:
            return None
        line = node.start_mark.line + 1
        for chunk in _CHUNK.findall(path):
            nxt = _child(node, chunk)
            if nxt is None:
                break
            key_node, node = nxt
            line = key_node.start_mark.line + 1
        return line

    def locate(self, problems: list[str], overrides: list[str] = ()) -> list[str]:
        """Where each of ``problems`` is written: ``NAME:LINE`` (or ``--set PATH`` for a path an
        override wrote, or ``NAME`` alone for one that names no field)."""
        set_paths = [o.split("=", 1)[0].strip() for o in overrides]
        out = []
        for problem in problems:
            path = problem.split(": ", 1)[0].strip() if ": " in problem else ""  # a field may be ":"
            by_set = next((p for p in set_paths if _covers(p, path)), None) if path else None
            line = self.line_of(path) if path and by_set is None else None
            out.append(f"--set {by_set}" if by_set is not None else f"{self.name}:{line}" if line else self.name)
        return out


def located(problems: list[str], where: list[str] | None) -> list[str]:
    """``where: problem`` lines for a person to read (``where`` from ``Source.locate``, or none)."""
    return [f"{w}: {p}" if w else p for p, w in zip(problems, where or [""] * len(problems))]


def _child(node: Any, chunk: str) -> tuple[Any, Any] | None:
    """(the node to point at, the node to walk on) for one path chunk, or None."""
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            if isinstance(k, yaml.ScalarNode) and k.value == chunk:
                return k, v
        return None
    if isinstance(node, yaml.SequenceNode):
        if chunk.isascii() and chunk.isdigit() and int(chunk) < len(node.value):  # not "²": isdigit, no int
            item = node.value[int(chunk)]
            return item, item
        for item in node.value:  # a list of mappings named by their id (vehicles)
            if isinstance(item, yaml.MappingNode) and any(
                    isinstance(k, yaml.ScalarNode) and k.value == "id" and getattr(v, "value", None) == chunk
                    for k, v in item.value):
                return item, item
    return None


def _covers(override: str, path: str) -> bool:
    """Whether the ``--set`` path ``override`` (``*`` matches one chunk) is ``path`` or a parent of it."""
    a, b = _CHUNK.findall(override), _CHUNK.findall(path)
    return len(a) <= len(b) and all(x in ("*", y) for x, y in zip(a, b))


# Bounds on what a scenario or sweep file may be (a YAML "alias bomb" of 351 bytes expanded to
# 1.3 GB when its aliases were written out, and a recursive alias never ended).
MAX_BYTES = 10 * 2**20
MAX_VALUES = 1_000_000  # values (scalars, lists, mappings) once every alias is expanded
MAX_DEPTH = 64  # nesting, once every alias is expanded


def load(text: str, name: str) -> tuple[Any, Source]:
    """The data of YAML ``text`` and its ``Source``; ``YamlSyntaxError`` naming ``name``, line and column.

    Refused, as a ``YamlSyntaxError`` naming the bound, before anything is built: more than
    ``MAX_BYTES``, and documents that expand (aliases written out) to more than ``MAX_VALUES`` values,
    nest deeper than ``MAX_DEPTH`` or refer to themselves. A key written twice in one mapping and a
    scalar its tag cannot read (``2020-13-45``, ``!!int abc``) are ``YamlSyntaxError`` too: this
    function raises nothing else."""
    if len(text) > MAX_BYTES:
        raise YamlSyntaxError(name, f"too large: {len(text):,} characters, at most {MAX_BYTES:,}")
    try:
        loader = _Loader(text)  # the reader checks every character here (a NUL, a control character)
    except yaml.reader.ReaderError as exc:
        at = exc.position
        line, column = text.count("\n", 0, at) + 1, at - (text.rfind("\n", 0, at) + 1) + 1
        char = f"U+{exc.character:04X}" if isinstance(exc.character, int) else repr(exc.character)
        raise YamlSyntaxError(f"{name}:{line}:{column}",
                              f"not valid YAML: character {char} is not allowed (a control character)") from None
    except yaml.YAMLError as exc:
        raise YamlSyntaxError(*_syntax_message(exc, name)) from None
    try:
        node = loader.get_single_node()
        if node is not None:
            _check_expansion(node, name)
        data = loader.construct_document(node) if node is not None else None
    except yaml.YAMLError as exc:
        raise YamlSyntaxError(*_syntax_message(exc, name)) from None
    except RecursionError:
        raise YamlSyntaxError(name, f"nested too deeply (at most {MAX_DEPTH} levels)") from None
    finally:
        loader.dispose()
    return data, Source(name, node)


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader that refuses a flow collection nested deeper than ``MAX_DEPTH`` as it
    scans it, and whose scalar constructors' own exceptions (``2020-13-45``: ValueError;
    ``!!bool maybe``: KeyError; ``!!timestamp x``: AttributeError; an integer of more than 4300
    digits: ValueError) are constructor errors at the scalar's line and column, as every other
    YAML problem is."""

    def fetch_flow_collection_start(self, TokenClass):
        # each open '[' / '{' keeps a possible simple key that every later token looks through: 10**5
        # of them took minutes (quadratic), before the composer's depth could refuse them
        if self.flow_level >= MAX_DEPTH:
            raise yaml.scanner.ScannerError(None, None, f"nested deeper than {MAX_DEPTH} levels", self.get_mark())
        super().fetch_flow_collection_start(TokenClass)

    def construct_object(self, node, deep=False):
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, KeyError, AttributeError, TypeError, OverflowError) as exc:
            tag = str(node.tag).rsplit(":", 1)[-1]
            value = node.value if isinstance(node, yaml.ScalarNode) else f"a {node.id}"
            what = f"{str(value)[:40]!r}{'...' if len(str(value)) > 40 else ''} is not a valid {tag}"
            detail = str(exc)[:120] if isinstance(exc, (ValueError, OverflowError)) else ""
            raise yaml.constructor.ConstructorError(None, None, f"{what} ({detail})" if detail else what,
                                                    node.start_mark) from None


def _check_expansion(root: Any, name: str) -> None:
    """Count the values and the depth of ``root`` with its aliases expanded, on the node graph (each
    shared node once, so a bomb is measured without being built); ``YamlSyntaxError`` past a bound."""
    memo: dict[int, tuple[int, int]] = {}  # id(node) -> (values, height) of its expansion
    open_: set[int] = set()

    def where(node) -> str:
        return f"{name}:{node.start_mark.line + 1}:{node.start_mark.column + 1}"

    def walk(node, depth: int) -> tuple[int, int]:
        key = id(node)
        if key in open_:
            raise YamlSyntaxError(where(node), "an alias refers to a value that contains it (recursive alias)")
        if key not in memo:
            if depth > MAX_DEPTH:
                raise YamlSyntaxError(where(node), f"nested deeper than {MAX_DEPTH} levels")
            open_.add(key)
            if isinstance(node, yaml.MappingNode):
                _check_duplicates(node, where)
            kids = [x for pair in node.value for x in pair] if isinstance(node, yaml.MappingNode) else \
                node.value if isinstance(node, yaml.SequenceNode) else []
            values, height = 1, 0
            for kid in kids:
                n, h = walk(kid, depth + 1)
                values, height = values + n, max(height, h + 1)
                if values > MAX_VALUES:
                    raise YamlSyntaxError(where(node), f"expands to more than {MAX_VALUES:,} values once its "
                                                       "aliases are written out (an alias bomb?)")
            open_.discard(key)
            memo[key] = (values, height)
        values, height = memo[key]
        if depth + height > MAX_DEPTH:
            raise YamlSyntaxError(where(node), f"nested deeper than {MAX_DEPTH} levels once its aliases are expanded")
        return values, height

    walk(root, 0)


_MERGE = "tag:yaml.org,2002:merge"


def _check_duplicates(node: Any, where) -> None:
    """A key written twice in one mapping (PyYAML keeps the last silently: a typo would lose the
    first value): ``YamlSyntaxError`` at the second. Merge keys (``<<``) are not keys of their own."""
    first: dict[tuple[str, str], Any] = {}
    for k, _v in node.value:
        if not isinstance(k, yaml.ScalarNode) or k.tag == _MERGE:
            continue
        seen = first.setdefault((k.tag, k.value), k)
        if seen is not k:
            raise YamlSyntaxError(where(k), f"duplicate key {k.value!r} (first on line "
                                            f"{seen.start_mark.line + 1}): a later one would silently replace it")


def builtins(subdir: str | None = None) -> list[str]:
    """The names of the built-in YAML files of the ``scenarios`` package (or of its ``subdir``)."""
    root = resources.files("scenarios")
    if subdir is not None:
        root = root.joinpath(subdir)
    try:
        return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))
    except (FileNotFoundError, NotADirectoryError):
        return []


def read_mapping(source: str, kind: str, error: type[LocatedError],
                 subdir: str | None = None) -> tuple[dict, Path | None, Source]:
    """The top-level mapping of a YAML file, or of a built-in named ``source`` (``builtins(subdir)``),
    its folder (None for a built-in) and its ``Source``.

    Problems raise ``error`` naming ``kind`` (e.g. ``"scenario"``, ``"sweep"``): neither a file nor
    a built-in, not YAML (with the file, line and column), a top level that is not a mapping.
    """
    path = Path(source)
    try:
        is_file = path.is_file()
    except OSError:  # e.g. a name too long for the file system: no file of that name
        is_file = False
    if is_file:
        name = str(path)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise error([f"{kind}: cannot read {name}: {exc.strerror or exc}"], [name]) from None
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            line = data.count(b"\n", 0, exc.start) + 1
            column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
            raise error([f"{kind}: not UTF-8 text: byte {data[exc.start:exc.start + 1]!r} at offset {exc.start}"],
                        [f"{name}:{line}:{column}"]) from None
        folder = path.resolve().parent
    elif source in (names := builtins(subdir)):
        rel = f"{source}.yaml" if subdir is None else f"{subdir}/{source}.yaml"
        text = resources.files("scenarios").joinpath(rel).read_text("utf-8")
        folder, name = None, f"{rel} (built-in)"
    else:
        raise error([f"{kind}: {source!r} is neither a file nor a built-in {kind} "
                     f"(built-ins: {', '.join(names) or 'none'})"])
    try:
        raw, src = load(text, name)
    except YamlSyntaxError as exc:
        raise error([f"{kind}: {exc.what}"], [exc.where]) from None
    if not isinstance(raw, dict):
        raise error([f"{kind}: the top level must be a mapping of fields"], [name])
    return raw, folder, src


def _syntax_message(exc: yaml.YAMLError, name: str) -> tuple[str, str]:
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    where = f"{name}:{mark.line + 1}:{mark.column + 1}" if mark is not None else name
    what = " ".join(x for x in (getattr(exc, "context", None), getattr(exc, "problem", None)) if x) or str(exc)
    return where, f"not valid YAML: {what}"
