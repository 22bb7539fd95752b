"""The stored task graph as a pure model: skills in order, and the edits as functions with exact inverses.

A graph is a tuple of `Skill`s. Every edit is a function `op(graph, ...) -> (new_graph, inverse)` where the
inverse is a `Splice` (replace `removed` at `start` by `inserted`) that turns the new graph back into the
old one; the forward change is `inverse.inverted()`. An edit that changes nothing returns an empty splice.
`apply_edit(graph, op, args)` checks the wire arguments of `graph/edit/<op>` (ARCHITECTURE.md section 3)
with `shared.schema.EDIT_ARGS`, the schema the page checks its edits with too, and dispatches. No SQL, no
network: the store persists splices, the tests run these functions directly.
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

from shared import schema
from shared.skills import PARAMETERS, check_parameter, skill_number, skill_ref

#: `demo_id` of skills a person inserted by hand
MANUAL_DEMO = "manual"
#: ops whose arguments `apply_edit` checks (undo and redo are the store's: they walk its history)
EDIT_OPS: tuple[str, ...] = ("relabel", "delete_from", "merge", "clear", "remove", "insert", "set")
#: every op `graph/edit/<op>` accepts
ALL_OPS: tuple[str, ...] = (*EDIT_OPS, "undo", "redo")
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


# ---- wire arguments: checked by shared.schema.EDIT_ARGS, the page's vocabulary too ---------------------
def check_args(op: str, args: Mapping[str, Any]) -> dict[str, Any]:
    """The arguments of `graph/edit/<op>` as `shared.schema.edit_args` checks them; EditError with its code."""
    try:
        return schema.edit_args(op, args)
    except schema.SchemaError as e:
        raise EditError(e.code, str(e)) from None


def parse_index(value: Any, name: str = "index") -> int:
    """A non-negative integer, or its decimal text (a key chunk such as the 3 of `skills/3`)."""
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        return value
    if isinstance(value, str) and _DIGITS.fullmatch(value.strip()):
        return int(value)
    raise EditError("bad_request", f"'{name}' must be a non-negative integer, got {value!r}")


def parse_label(value: Any) -> str:
    """A label as a person gives it: the skill's id or its display name (`Pick`, `Open Gripper`)."""
    try:
        return schema.skill_label(value, "label")
    except schema.SchemaError as e:
        raise EditError(e.code, str(e)) from None


def parse_key(value: Any) -> str | None:
    """The optional idempotency key `id` of an edit or answer."""
    if value is None:
        return None
    try:
        return schema.EDIT_FIELDS["id"](value, "id")
    except schema.SchemaError as e:
        raise EditError(e.code, f"'id' (idempotency key): {e}") from None


def check_rev(args: Mapping[str, Any], rev: int) -> None:
    """Refuse an edit made on another revision of the graph than `rev`, the stored one (`stale_rev`): its
    index may name a different skill now (another tablet changed the graph meanwhile)."""
    given = args.get("rev")
    if given is not None and given != rev:
        raise EditError("stale_rev", f"the graph changed meanwhile (rev {given}, now {rev}): reload and try again")


def new_skill(graph: Graph, index: int, value: Mapping[str, Any], make_id: Callable[[], str] = new_id) -> Skill:
    """The skill of `insert` (its map checked by the schema): times default to where the previous skill ends,
    the parameters are checked against the label's."""
    label = value["label"]
    default = graph[index - 1].t_end if 0 < index <= len(graph) else (graph[0].t_start if graph else 0.0)
    t_start, t_end = value.get("t_start"), value.get("t_end")
    if t_start is None:
        t_start = default if t_end is None else min(default, t_end)
    t_end = t_end if t_end is not None else t_start
    params = {}
    for name, v in (value.get("params") or {}).items():
        try:
            params[name] = check_parameter(label, name, v)
        except ValueError as e:
            raise EditError("bad_value", f"insert: {e}") from None
    return Skill(make_id(), label, t_start, t_end, value.get("demo_id", MANUAL_DEMO), (),
                 tuple(sorted(params.items())))


def apply_edit(graph: Graph, op: str, args: Mapping[str, Any], make_id: Callable[[], str] = new_id) -> Edit:
    """Check the arguments of `graph/edit/<op>` (not undo/redo, which walk the store's history) and apply it;
    raises EditError. `rev` is the store's to check (`check_rev`)."""
    if op not in EDIT_OPS:
        raise EditError("unknown_op", f"unknown edit '{str(op)[:40]}'; expected one of: {', '.join(ALL_OPS)}")
    a = check_args(op, args)
    if op == "relabel":
        return relabel(graph, a["index"], a["label"])
    if op in ("delete_from", "remove"):
        return (delete_from if op == "delete_from" else remove)(graph, a["index"])
    if op in ("merge", "clear"):
        return (merge if op == "merge" else clear)(graph)
    if op == "set":
        return set_parameter(graph, a["index"], a["name"], a["value"])
    _check_index(graph, a["index"], allow_end=True)  # insert
    return insert(graph, a["index"], new_skill(graph, a["index"], a["skill"], make_id))


def graph_msg(graph: Graph, rev: int) -> dict[str, Any]:
    """The `graph/current` payload."""
    return {"rev": rev, "skills": [s.to_msg(i) for i, s in enumerate(graph)]}
