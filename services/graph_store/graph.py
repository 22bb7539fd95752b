"""The stored task graph as a pure model: skills in order, and the edits as functions with exact inverses.

A graph is a tuple of `Skill`s. Every edit is a function `op(graph, ...) -> (new_graph, inverse)` where the
inverse is a `Splice` (replace `removed` at `start` by `inserted`) that turns the new graph back into the
old one; the forward change is `inverse.inverted()`. An edit that changes nothing returns an empty splice.
`apply_edit(graph, op, args)` checks the wire arguments of `graph/edit/<op>` (ARCHITECTURE.md section 3)
and dispatches. No SQL, no network: the store persists splices, the tests run these functions directly.
"""

from __future__ import annotations

import json
import re
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

from shared import schema
from shared.skills import PARAMETERS, check_parameter, label_from_text, skill_number, skill_ref

#: `demo_id` of skills a person inserted by hand
MANUAL_DEMO = "manual"
#: ops whose arguments `apply_edit` checks (undo and redo are the store's: they walk its history)
EDIT_OPS: tuple[str, ...] = ("relabel", "delete_from", "merge", "clear", "remove", "insert", "set")
#: every op `graph/edit/<op>` accepts
ALL_OPS: tuple[str, ...] = (*EDIT_OPS, "undo", "redo")
#: longest idempotency key accepted
MAX_KEY_LEN = 128
_DIGITS = re.compile(r"[0-9]{1,9}")


class EditError(ValueError):
    """An edit refused: `code` is the error reply's code, the message says what is wrong."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(frozen=True)
class Skill:
    """One stored skill; `data` names the stored sample blocks that, concatenated, are its samples."""

    id: str
    label: str
    t_start: float
    t_end: float
    demo_id: str
    data: tuple[str, ...] = ()
    #: parameters set by hand (shared.skills.PARAMETERS), sorted by name: they replace what is learned
    params: tuple[tuple[str, Any], ...] = ()

    def to_msg(self, index: int) -> dict[str, Any]:
        """The contract's `Skill` map (stored skills are `final`); `params` only when some are set."""
        msg = {"index": index, "id": self.id, "label": self.label, "t_start": self.t_start,
               "t_end": self.t_end, "status": "final", "demo_id": self.demo_id}
        if self.params:
            msg["params"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.params}
        return msg

    def to_row(self) -> dict[str, Any]:
        row = {"id": self.id, "label": self.label, "t_start": self.t_start, "t_end": self.t_end,
               "demo_id": self.demo_id, "data": list(self.data)}
        if self.params:
            row["params"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.params}
        return row

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> Skill:
        params = tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in row.get("params", {}).items()))
        return cls(row["id"], row["label"], float(row["t_start"]), float(row["t_end"]), row["demo_id"],
                   tuple(row["data"]), params)


Graph = tuple[Skill, ...]


@dataclass(frozen=True)
class Splice:
    """Replace `removed` (which must be there) at position `start` by `inserted`."""

    start: int
    removed: Graph = ()
    inserted: Graph = ()

    def __bool__(self) -> bool:
        return bool(self.removed or self.inserted)

    def inverted(self) -> Splice:
        return Splice(self.start, self.inserted, self.removed)

    def apply(self, graph: Graph) -> Graph:
        end = self.start + len(self.removed)
        if not 0 <= self.start <= len(graph) or graph[self.start:end] != self.removed:
            raise EditError("conflict", f"the graph does not hold the expected skills at {self.start}")
        return graph[:self.start] + self.inserted + graph[end:]

    def to_row(self) -> dict[str, Any]:
        return {"start": self.start, "removed": [s.to_row() for s in self.removed],
                "inserted": [s.to_row() for s in self.inserted]}

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> Splice:
        return cls(int(row["start"]), tuple(map(Skill.from_row, row["removed"])),
                   tuple(map(Skill.from_row, row["inserted"])))


Edit = tuple[Graph, Splice]


def new_id() -> str:
    return uuid.uuid4().hex


def _change(graph: Graph, forward: Splice) -> Edit:
    return forward.apply(graph), forward.inverted()


def _check_index(graph: Graph, index: int, *, allow_end: bool = False) -> None:
    hi = len(graph) if allow_end else len(graph) - 1
    if not 0 <= index <= hi:
        where = "the graph is empty" if hi < 0 else f"skills 1..{hi + 1}, index 0..{hi}"
        raise EditError("bad_index", f"there is no skill {skill_number(index)} (index {index}; {where})")


def relabel(graph: Graph, index: int, label: str) -> Edit:
    """Give skill `index` a new label (same id, same data; the parameters the new label has too)."""
    _check_index(graph, index)
    old = graph[index]
    if old.label == label:
        return graph, Splice(index)
    kept = tuple((k, v) for k, v in old.params if k in PARAMETERS.get(label, {}))
    return _change(graph, Splice(index, (old,), (replace(old, label=label, params=kept),)))


def set_parameter(graph: Graph, index: int, name: str, value: Any) -> Edit:
    """Set parameter `name` of skill `index` to `value` (checked: shared.skills.check_parameter), or take it
    away (`value` None: the skill runs as learned again)."""
    _check_index(graph, index)
    old = graph[index]
    params = dict(old.params)
    if value is None:
        if name not in params:
            return graph, Splice(index)
        del params[name]
    else:
        try:
            params[name] = check_parameter(old.label, name, value)
        except ValueError as e:
            raise EditError("bad_value", f"{skill_ref(index, old.label)}: {e}") from None
    new = replace(old, params=tuple(sorted(params.items())))
    if new == old:
        return graph, Splice(index)
    return _change(graph, Splice(index, (old,), (new,)))


def parse_value(value: Any) -> Any:
    """A parameter's value as given: a number or list, or (from a selector) its JSON text ("20", "[0.4,0,0.3]",
    "null"; bare "0.4,0,0.3" too)."""
    if not isinstance(value, str):
        return value
    text = value.strip()
    try:
        return json.loads(text if not ("," in text and not text.startswith("[")) else f"[{text}]")
    except ValueError:
        raise EditError("bad_value", f"'value' must be a number, [x, y, z] or null, got {value!r}") from None


def delete_from(graph: Graph, index: int) -> Edit:
    """Delete skill `index` and everything after it (thesis section 4.3)."""
    _check_index(graph, index)
    return _change(graph, Splice(index, graph[index:]))


def remove(graph: Graph, index: int) -> Edit:
    """Delete skill `index` only."""
    _check_index(graph, index)
    return _change(graph, Splice(index, (graph[index],)))


def insert(graph: Graph, index: int, skill: Skill) -> Edit:
    """Insert `skill` at position `index` (0..len: len appends)."""
    _check_index(graph, index, allow_end=True)
    return _change(graph, Splice(index, (), (skill,)))


def append(graph: Graph, skills: Graph) -> Edit:
    """Append skills at the end (a new demonstration continues the task, thesis section 4.2)."""
    return _change(graph, Splice(len(graph), (), skills))


def clear(graph: Graph) -> Edit:
    """Delete the whole graph (thesis section 4.5)."""
    return _change(graph, Splice(0, graph))


def merge_run(run: Graph) -> Skill:
    """One skill from consecutive skills of the same label: the first's id, the union of the time spans,
    the data blocks concatenated in order."""
    first = run[0]
    return replace(first, t_start=min(s.t_start for s in run), t_end=max(s.t_end for s in run),
                   data=tuple(block for s in run for block in s.data))


def merge(graph: Graph) -> Edit:
    """Merge every run of consecutive skills with the same label into one (RELOAD, thesis section 4.4)."""
    runs: list[Graph] = []
    for s in graph:
        if runs and runs[-1][0].label == s.label:
            runs[-1] += (s,)
        else:
            runs.append((s,))
    merged = [r[0] if len(r) == 1 else merge_run(r) for r in runs]
    if len(merged) == len(graph):
        return graph, Splice(0)
    first = next(i for i, (a, b) in enumerate(zip(graph, merged, strict=False)) if a is not b)
    tail = len(graph) - len(merged)  # the unchanged suffix is the same in both
    last_new = len(merged)
    while last_new > first and merged[last_new - 1] is graph[last_new - 1 + tail]:
        last_new -= 1
    return _change(graph, Splice(first, graph[first:last_new + tail], tuple(merged[first:last_new])))


def merge_into(graph: Graph, index: int, into: int) -> Edit:
    """Absorb skill `index` into its neighbour `into` (index +- 1): relabel it as the neighbour and merge the
    run of consecutive skills that then share that label, as one change (the surplus-Press correction of
    thesis section 4.4: relabel, then RELOAD, here only around this skill). The merged skill keeps the
    neighbour's id (the press is absorbed into it), spans the run and holds its data blocks in order."""
    _check_index(graph, index)
    _check_index(graph, into)
    if abs(index - into) != 1:
        raise EditError("bad_index", f"skill {skill_number(into)} is not next to skill {skill_number(index)}")
    label = graph[into].label
    relabelled = graph[:index] + (replace(graph[index], label=label),) + graph[index + 1:]
    lo, hi = min(index, into), max(index, into) + 1
    while lo > 0 and relabelled[lo - 1].label == label:
        lo -= 1
    while hi < len(relabelled) and relabelled[hi].label == label:
        hi += 1
    merged = replace(merge_run(relabelled[lo:hi]), id=graph[into].id, label=label)
    return _change(graph, Splice(lo, graph[lo:hi], (merged,)))


# ---- wire arguments (a msgpack map merged with selector parameters, whose values are strings) ---------
def parse_index(value: Any, name: str = "index") -> int:
    """A non-negative integer, or its decimal text from a selector ("3"); refuses "abc", -1, 2.5, True."""
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        return value
    if isinstance(value, str) and _DIGITS.fullmatch(value.strip()):
        return int(value)
    raise EditError("bad_request", f"'{name}' must be a non-negative integer, got {value!r}")


def parse_label(value: Any) -> str:
    """A label of an edit, as a person gives it: the skill's id or its display name (`Pick`, `Open Gripper`)."""
    try:
        return label_from_text(value)
    except ValueError as e:
        raise EditError("unknown_label", str(e)) from None


def parse_time(value: Any, name: str) -> float:
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise EditError("bad_request", f"'{name}' must be a number of seconds, got {value!r}") from None
    try:
        return schema.TIME(value, name)
    except schema.SchemaError as e:
        raise EditError("bad_request", str(e)) from None


def parse_key(value: Any) -> str | None:
    """The optional idempotency key `id` of an edit."""
    if value is None:
        return None
    if not isinstance(value, str) or not 0 < len(value) <= MAX_KEY_LEN:
        raise EditError("bad_request", f"'id' (idempotency key) must be a string of 1..{MAX_KEY_LEN} chars")
    return value


def _fields(op: str, args: Mapping[str, Any], required: tuple[str, ...]) -> None:
    missing = [f for f in required if f not in args]
    if missing:
        raise EditError("bad_request", f"{op}: missing field(s) {', '.join(missing)}")
    unknown = sorted(set(args) - set(required) - {"id"})
    if unknown:
        raise EditError("bad_request", f"{op}: unknown field(s) {', '.join(map(str, unknown))}")


#: fields of `insert`'s skill map; index, id and status of a full Skill are accepted and ignored
_INSERT_FIELDS = {"label", "t_start", "t_end", "demo_id", "index", "id", "status", "score", "scores", "truth",
                  "params"}


def parse_skill(graph: Graph, index: int, value: Any, make_id: Callable[[], str] = new_id) -> Skill:
    """The skill of `insert`: a label, optional times (default: where the previous skill ends) and demo id."""
    if not isinstance(value, Mapping):
        raise EditError("bad_request", f"insert: 'skill' must be a map, got {type(value).__name__}")
    unknown = sorted(set(value) - _INSERT_FIELDS)
    if unknown:
        raise EditError("bad_request", f"insert: unknown skill field(s) {', '.join(map(str, unknown))}")
    if "label" not in value:
        raise EditError("bad_request", "insert: the skill has no 'label'")
    label = parse_label(value["label"])
    default = graph[index - 1].t_end if 0 < index <= len(graph) else (graph[0].t_start if graph else 0.0)
    t_start = parse_time(value["t_start"], "skill.t_start") if value.get("t_start") is not None else None
    t_end = parse_time(value["t_end"], "skill.t_end") if value.get("t_end") is not None else None
    if t_start is None:
        t_start = default if t_end is None else min(default, t_end)
    t_end = t_end if t_end is not None else t_start
    if t_end < t_start:
        raise EditError("bad_request", f"insert: t_end {t_end:g} is before t_start {t_start:g}")
    demo = value.get("demo_id", MANUAL_DEMO)
    if not isinstance(demo, str) or not 0 < len(demo) <= 256:
        raise EditError("bad_request", "insert: 'demo_id' must be a non-empty string")
    given = value.get("params") or {}
    if not isinstance(given, Mapping):
        raise EditError("bad_request", f"insert: 'params' must be a map of names to values, got {given!r}")
    params = {}
    for name, v in given.items():
        try:
            params[name] = check_parameter(label, name, parse_value(v))
        except ValueError as e:
            raise EditError("bad_value", f"insert: {e}") from None
    return Skill(make_id(), label, t_start, t_end, demo, (), tuple(sorted(params.items())))


def apply_edit(graph: Graph, op: str, args: Mapping[str, Any], make_id: Callable[[], str] = new_id) -> Edit:
    """Check the arguments of `graph/edit/<op>` (not undo/redo) and apply it; raises EditError."""
    if op == "relabel":
        _fields(op, args, ("index", "label"))
        return relabel(graph, parse_index(args["index"]), parse_label(args["label"]))
    if op in ("delete_from", "remove"):
        _fields(op, args, ("index",))
        return (delete_from if op == "delete_from" else remove)(graph, parse_index(args["index"]))
    if op in ("merge", "clear"):
        _fields(op, args, ())
        return (merge if op == "merge" else clear)(graph)
    if op == "set":
        _fields(op, args, ("index", "name", "value"))
        if not isinstance(args["name"], str):
            raise EditError("bad_request", f"set: 'name' must be a parameter's name, got {args['name']!r}")
        return set_parameter(graph, parse_index(args["index"]), args["name"], parse_value(args["value"]))
    if op == "insert":
        _fields(op, args, ("index", "skill"))
        index = parse_index(args["index"])
        _check_index(graph, index, allow_end=True)
        return insert(graph, index, parse_skill(graph, index, args["skill"], make_id))
    raise EditError("unknown_op", f"unknown edit '{op}'; expected one of: {', '.join(ALL_OPS)}")


def graph_msg(graph: Graph, rev: int) -> dict[str, Any]:
    """The `graph/current` payload."""
    return {"rev": rev, "skills": [s.to_msg(i) for i, s in enumerate(graph)]}
