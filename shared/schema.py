"""Message schemas of the contract and the validating msgpack codec every service uses.

`encode(key, msg)` checks a message against its key's schema and packs it; `decode(key, data)` bounds the
size, unpacks safely (ARCHITECTURE.md section 9) and checks the result. Both raise `SchemaError`, whose
text says what is wrong, so a service can log it, count it and drop the message.

The 500 Hz robot streams (`robot/ft`, `robot/pose`, `robot/gripper`) take a fast path in both: a message of
the exact form every producer of this project writes (floats where the schema takes numbers, the gripper
status an int, no other field) is checked with a few type tests and packed or returned as the full path
would (the same bytes, the same map); anything else goes the full way, which decides and explains. So the
fast path never decides on its own (tests/unit/test_schema_fast_paths.py fuzzes both against the full path).

Writing is strict and reading is tolerant: `encode` and the query arguments (`validate`) refuse a field their
schema does not know (a typo such as `form_index` must not pass unnoticed), while `decode`, which reads what
another process wrote, drops such a field, so a newer producer that extends a message with an optional field
(docs/contract-extensions.md) stays readable by today's clients. Every known field is still checked.
"""

from __future__ import annotations

import contextvars
import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack

from shared import keys
from shared.keyframes import REASONS as KEYFRAME_REASONS
from shared.skills import CONTACT, SKILLS, STATUSES, label_from_text

SCHEMA_VERSION = 1
#: payload size caps: sensor samples are tiny, whole graphs and skill data are not
SMALL = 64 * 1024
GRAPH = 8 * 1024 * 1024  # a graph of ~40 000 skills
LARGE = 64 * 1024 * 1024  # query replies with a skill's samples


#: set while `decode` reads a payload: unknown fields of every map in it are dropped instead of refused
_READING: contextvars.ContextVar[bool] = contextvars.ContextVar("schema_reading", default=False)


class SchemaError(ValueError):
    """A payload that does not fit its key's schema; the message says which field and why."""

    #: the code of the error reply when a query's arguments are refused
    code = "bad_request"


class UnknownOpError(SchemaError):
    """A query on `<prefix>/<op>` whose op is not one of the queryable's."""

    code = "unknown_op"


Check = Callable[[Any, str], Any]
_INTEGER_TEXT = re.compile(r"[+-]?[0-9]{1,20}")


def _got(v: Any) -> str:
    """A value as an error message shows it: a short scalar as it is with its type, anything else by its type."""
    if v is None or isinstance(v, bool | int | float) or (isinstance(v, str) and len(v) <= 40):
        return f"{v!r} ({type(v).__name__})"
    return type(v).__name__


def _integer_from_text(text: str) -> Any:
    """A selector parameter's text as an integer field takes it ("3" -> 3); other text stays text (refused)."""
    return int(text) if _INTEGER_TEXT.fullmatch(text.strip()) else text


def _number_from_text(text: str) -> Any:
    """A selector parameter's text as a number field takes it ("2.5" -> 2.5, "inf" -> inf: refused)."""
    try:
        return float(text)
    except ValueError:
        return text


def _finite(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise SchemaError(f"{where}: expected a number, got {_got(v)}")
    f = float(v)
    if not math.isfinite(f):
        raise SchemaError(f"{where}: must be finite, got {v!r}")
    return f


def number(lo: float = -math.inf, hi: float = math.inf) -> Check:
    def check(v: Any, where: str) -> float:
        f = _finite(v, where)
        if not lo <= f <= hi:
            raise SchemaError(f"{where}: {f:g} is outside [{lo:g}, {hi:g}]")
        return f
    check.from_text = _number_from_text
    check.json_schema = _bounded({"type": "number"}, lo, hi)
    return check


def _bounded(out: dict[str, Any], lo: float, hi: float) -> dict[str, Any]:
    """A JSON Schema of a number with the bounds that are finite."""
    if math.isfinite(lo):
        out["minimum"] = lo
    if math.isfinite(hi):
        out["maximum"] = hi
    return out


def integer(lo: int = -(2**62), hi: int = 2**62) -> Check:
    def check(v: Any, where: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise SchemaError(f"{where}: expected an integer, got {_got(v)}")
        if not lo <= v <= hi:
            raise SchemaError(f"{where}: {v} is outside [{lo}, {hi}]")
        return v
    check.from_text = _integer_from_text
    check.json_schema = _bounded({"type": "integer"}, lo, hi)
    return check


def vector(n: int) -> Check:
    def check(v: Any, where: str) -> list[float]:
        if not isinstance(v, list | tuple) or len(v) != n:
            raise SchemaError(f"{where}: expected a list of {n} numbers")
        return [_finite(x, f"{where}[{i}]") for i, x in enumerate(v)]
    check.json_schema = {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}
    return check


def one_of(*values: Any) -> Check:
    def check(v: Any, where: str) -> Any:
        if v not in values or isinstance(v, bool) != isinstance(values[0], bool):
            raise SchemaError(f"{where}: {v!r} is not one of {', '.join(map(repr, values))}")
        return v
    check.json_schema = {"enum": list(values)}
    return check


def text(max_len: int = 256, min_len: int = 0) -> Check:
    def check(v: Any, where: str) -> str:
        if not isinstance(v, str) or not min_len <= len(v) <= max_len:
            raise SchemaError(f"{where}: expected a string of {f'{min_len}..' if min_len else 'at most '}"
                              f"{max_len} characters, got {_got(v)}")
        return v
    check.json_schema = {"type": "string", "maxLength": max_len, **({"minLength": min_len} if min_len else {})}
    return check


_KEY_CHUNK = re.compile(r"[A-Za-z0-9_.~-]{1,128}")


def key_chunk(v: Any, where: str) -> str:
    """One chunk of a key expression (an id that names a key such as operator/<id>): no wildcard, no '/'."""
    if not isinstance(v, str) or not _KEY_CHUNK.fullmatch(v):
        raise SchemaError(f"{where}: expected 1-128 letters, digits or '_.~-' (one chunk of a key), got {_got(v)}")
    return v


def boolean(v: Any, where: str) -> bool:
    if not isinstance(v, bool):
        raise SchemaError(f"{where}: expected true or false, got {type(v).__name__}")
    return v


def any_value(v: Any, where: str) -> Any:
    return v


def list_of(item: Check, max_len: int = 1_000_000) -> Check:
    def check(v: Any, where: str) -> list[Any]:
        if not isinstance(v, list | tuple) or len(v) > max_len:
            raise SchemaError(f"{where}: expected a list of at most {max_len} items")
        return [item(x, f"{where}[{i}]") for i, x in enumerate(v)]
    check.json_schema = {"type": "array", "items": json_schema_of(item), "maxItems": max_len}
    return check


@dataclass(frozen=True)
class Schema:
    """Required and optional fields of one map; unknown fields are refused unless `extra` is set (or dropped,
    while `decode` reads a payload)."""

    required: Mapping[str, Check]
    optional: Mapping[str, Check] = field(default_factory=dict)
    extra: bool = False
    max_bytes: int = SMALL
    #: a check across fields (a span whose end is before its start), run on the checked map
    across: Callable[[dict[str, Any], str], None] | None = None

    def __call__(self, v: Any, where: str = "payload") -> dict[str, Any]:
        if not isinstance(v, Mapping):
            raise SchemaError(f"{where}: expected a map, got {type(v).__name__}")
        out: dict[str, Any] = {}
        for name, check in self.required.items():
            if name not in v:
                raise SchemaError(f"{where}: missing field '{name}'")
            out[name] = check(v[name], f"{where}.{name}")
        for name, check in self.optional.items():
            if name in v and v[name] is not None:
                out[name] = check(v[name], f"{where}.{name}")
        unknown = set(v) - set(self.required) - set(self.optional) - {"v"}
        if unknown and not self.extra:
            if _READING.get():
                return out
            accepted = [*self.required, *self.optional]
            raise SchemaError(f"{where}: unknown field(s) {_names(unknown)}; "
                              + (f"accepted: {', '.join(accepted)}" if accepted else "it takes no fields"))
        for name in unknown if self.extra else ():
            out[name] = v[name]
        if self.across is not None:
            self.across(out, where)
        return out

    def json_schema(self) -> dict[str, Any]:
        """This schema as a JSON Schema (draft 2020-12) of the map, its version field `v` included: what the MCAP
        recordings declare for their JSON channels (`shared.recording_files`), so other tools know the fields."""
        props = {name: json_schema_of(check) for name, check in {**self.required, **self.optional}.items()}
        props["v"] = {"const": SCHEMA_VERSION}
        return {"type": "object", "properties": props, "required": list(self.required),
                "additionalProperties": self.extra}

    def from_text(self, name: str, text: str) -> Any:
        """A selector parameter (text) as field `name` takes it: numbers parsed for number and integer fields."""
        check = self.required.get(name) or self.optional.get(name)
        parse = getattr(check, "from_text", None)
        return text if parse is None else parse(text)


def json_schema_of(check: Check | Schema) -> dict[str, Any]:
    """The JSON Schema of one field's check (`{}`, any value, for a check that declares none)."""
    if isinstance(check, Schema):
        return check.json_schema()
    return dict(getattr(check, "json_schema", {}))


boolean.json_schema = {"type": "boolean"}  # type: ignore[attr-defined]
key_chunk.json_schema = {"type": "string", "pattern": f"^{_KEY_CHUNK.pattern}$"}  # type: ignore[attr-defined]


def _names(names: set[Any], most: int = 8) -> str:
    """Field names for a message: sorted, each cut to 40 characters, at most `most` of them."""
    shown = sorted(str(n)[:40] for n in names)
    more = f" and {len(shown) - most} more" if len(shown) > most else ""
    return ", ".join(shown[:most]) + more


def scores_map(max_len: int = 32) -> Check:
    """A map of names (skill ids, answer options) to scores in [0, 1]."""
    unit = number(0.0, 1.0)

    def check(v: Any, where: str) -> dict[str, float]:
        if not isinstance(v, Mapping) or len(v) > max_len:
            raise SchemaError(f"{where}: expected a map of at most {max_len} names to scores")
        return {text(64)(k, f"{where} key"): unit(x, f"{where}.{k}") for k, x in v.items()}
    check.json_schema = {"type": "object", "maxProperties": max_len, "propertyNames": {"maxLength": 64},
                         "additionalProperties": unit.json_schema}
    return check


def params_map(max_len: int = 16) -> Check:
    """A skill's parameters (shared.skills.PARAMETERS): names to a number or three numbers (the store checks
    names and ranges per label)."""
    value = {"oneOf": [{"type": "number"}, {"type": "array", "items": {"type": "number"}, "minItems": 3,
                                              "maxItems": 3}]}

    def check(v: Any, where: str) -> dict[str, Any]:
        if not isinstance(v, Mapping) or len(v) > max_len:
            raise SchemaError(f"{where}: expected a map of at most {max_len} parameter names to values")
        out: dict[str, Any] = {}
        for k, x in v.items():
            name = text(32)(k, f"{where} key")
            if isinstance(x, list | tuple) and len(x) == 3:
                out[name] = [_finite(e, f"{where}.{k}") for e in x]
            else:
                out[name] = _finite(x, f"{where}.{k}")
        return out
    check.json_schema = {"type": "object", "maxProperties": max_len, "propertyNames": {"maxLength": 32},
                         "additionalProperties": value}
    return check


TIME = number(0.0, 1e10)
SKILL = Schema(
    {
        "index": integer(0, 100_000),
        "id": text(),
        # "contact": a contact skill whose kind is not guessed yet (only while `predicting`)
        "label": one_of(*SKILLS, CONTACT),
        "t_start": TIME,
        "t_end": TIME,
        "status": one_of(*STATUSES),
        "demo_id": text(),
    },
    # unknown: the segmenter's features of it lie far from its training data (its label is a guess)
    # params: set by hand (issue 21), only on stored skills (graph/current)
    optional={"score": number(0.0, 1.0), "scores": scores_map(), "truth": any_value, "unknown": boolean,
              "params": params_map()},
)
SKILL_LIST = list_of(SKILL, 100_000)


#: one active-learning question (`graph/questions`); `skill_index` is -1 once its skill left the graph
QUESTION = Schema(
    {
        "id": text(128),
        "kind": one_of("label", "merge"),
        "skill_index": integer(-1, 100_000),
        "skill_id": text(),
        "demo_id": text(),
        "options": list_of(text(64), 32),
        "scores": scores_map(),
        "state": one_of("open", "answered", "withdrawn"),
        "text": text(512),
    },
    optional={"label": one_of(*SKILLS), "t_start": TIME, "t_end": TIME, "benefit": number(0.0, 1.0),
              "choice": text(64)},
)

#: the executor's states (`executor/status`); the run is under way while learning, running or waiting
EXECUTOR_STATES: tuple[str, ...] = ("idle", "learning", "running", "waiting", "done", "error")

#: key -> schema of its payload (keys relative to the cell namespace)
SCHEMAS: dict[str, Schema] = {
    keys.ROBOT_FT: Schema({"t": TIME, "f": vector(3), "tau": vector(3)}),
    keys.ROBOT_GRIPPER: Schema({"t": TIME, "width": number(0.0, 1.0), "status": one_of(-1, 0, 1)}),
    keys.ROBOT_POSE: Schema({"t": TIME, "p": vector(3), "q": vector(4)}),
    keys.ROBOT_TOOL: Schema(
        {"name": text(), "mass": number(0.0, 100.0), "com": vector(3)},
        optional={"mass_std": number(0.0), "com_std": vector(3), "source": text(), "t": TIME},
    ),
    keys.ROBOT_CMD: Schema(
        {"t": TIME, "p": vector(3), "q": vector(4)},
        optional={
            "wrench": vector(6),
            "gripper": one_of("open", "close"),
            "stiffness": vector(6),
            "id": text(),
        },
    ),
    keys.TEACH_PEDAL: Schema({"t": TIME, "pedal": one_of("teach", "gripper")}),
    # t_start: the robot time the demonstration began (a service that hears of it late knows what it missed)
    keys.TEACH_STATE: Schema({"t": TIME, "recording": boolean, "demo_id": text()}, optional={"t_start": TIME}),
    # t_data: the robot time of the newest sample the segmenter had taken in (for latency measurements)
    keys.GRAPH_PRELIMINARY: Schema({"demo_id": text(), "rev": integer(0), "skills": SKILL_LIST},
                                   optional={"t_data": TIME}, max_bytes=GRAPH),
    # warnings: what the segmenter had to work around in this demonstration (a bridged gap, a stream that stopped)
    keys.GRAPH_FINAL: Schema({"demo_id": text(), "skills": SKILL_LIST}, optional={"warnings": list_of(text(300), 32)},
                             max_bytes=GRAPH),
    keys.GRAPH_CURRENT: Schema({"rev": integer(0), "skills": SKILL_LIST}, max_bytes=GRAPH),
    keys.EXECUTOR_STATUS: Schema(
        # waiting: a User Interaction hands the robot over (it holds softly) until the person says done
        {"t": TIME, "state": one_of(*EXECUTOR_STATES)},
        # warnings: what the run changed from what was taught (a force clamped to a limit), in words
        optional={"skill_index": integer(-1), "label": text(), "message": text(1024),
                  "warnings": list_of(text(300), 32)},
    ),
    keys.GRAPH_QUESTIONS: QUESTION,
    # the arguments of the queryable graph/answer/<id> (`id`: the optional idempotency key)
    keys.GRAPH_ANSWER: Schema({"choice": text(64)}, optional={"id": text(128)}),
    # one confirmed label from an answer: the span [t_start, t_end] of skill `skill_id` is `label`
    keys.GRAPH_LABELLED: Schema(
        {"question_id": text(128), "demo_id": text(), "skill_id": text(), "label": one_of(*SKILLS),
         "t_start": TIME, "t_end": TIME},
        optional={"kind": one_of("label", "merge"), "choice": text(64)},
    ),
    keys.SIM_TRUTH: Schema({"label": one_of(*SKILLS), "t_start": TIME, "t_end": TIME}),
    keys.SIM_TEACHER: Schema({"scenario": text()}, optional={"seed": integer(0, 2**32 - 1)}, extra=True),
}


#: the tolerances a keyframes query takes (metres, radians): a tenth of a millimetre keeps nearly every sample,
#: half a metre or half a turn keeps the ends and the gripper changes only
KEYFRAME_POSITION_TOL = number(1e-4, 0.5)
KEYFRAME_ROTATION_TOL = number(1e-3, math.pi)
#: one keyframe of the time-line view: robot time, tool-centre pose, why it is one (shared.keyframes)
KEYFRAME = Schema({"t": TIME, "p": vector(3), "q": vector(4),
                   "why": one_of(*KEYFRAME_REASONS)})
#: one skill of the demonstration beside its keyframes: its 0-based position in graph/current, label and span
KEYFRAME_SKILL = Schema({"index": integer(0, 100_000), "label": one_of(*SKILLS), "t_start": TIME, "t_end": TIME})
#: the reply of the queryable `graph/keyframes` (not published: a reply only): the keyframes of one stored
#: demonstration beside the skills the graph holds of it, in time order; `demos`: the graph's demonstrations
KEYFRAMES_REPLY = Schema(
    {"demo_id": text(128), "rev": integer(0), "position_tol": number(0.0), "rotation_tol": number(0.0),
     "t_start": TIME, "t_end": TIME, "keyframes": list_of(KEYFRAME, 100_000),
     "skills": list_of(KEYFRAME_SKILL, 100_000), "demos": list_of(text(128), 10_000)},
    max_bytes=GRAPH)


# ---- query arguments -----------------------------------------------------------------------------------------
#: query payload caps (bytes): the service checks a query's payload length against its key's cap before a byte
#: of it is copied or decoded, so a huge query costs the worker (which also runs the command loops) nothing
NO_PAYLOAD = 0  # a health query: it takes no argument at all
QUERY_ARGS_BYTES = 4 * 1024  # every other query: a few small fields (the largest, sim/teacher with knobs, ~200 B)
#: the longest selector parameters text (`?from_index=1;...`) taken, checked before it is parsed. Unlike a payload's
#: length, the text's is not known without a copy of it (zenoh-python copies it whenever it is read): a huge
#: selector still costs the worker that copy
SELECTOR_BYTES = 4 * 1024


class UnknownLabelError(SchemaError):
    """A label that names no skill (by id or display name)."""

    code = "unknown_label"


class BadValueError(SchemaError):
    """A skill parameter's value that is not a number, [x, y, z] or null."""

    code = "bad_value"


def skill_label(v: Any, where: str) -> str:
    """A skill's label as a person gives it: its id or display name (`Pick`, `Open Gripper`), as the id."""
    try:
        return label_from_text(v)
    except ValueError as e:
        raise UnknownLabelError(f"{where}: {e}") from None


skill_label.json_schema = {"type": "string"}  # type: ignore[attr-defined]


def param_value(v: Any, where: str) -> Any:
    """A parameter's value (shared.skills.PARAMETERS): a number, three numbers or null (taken away), or its
    JSON text ("20", "[0.4,0,0.3]", "null"; bare "0.4,0,0.3" too) as a selector or `intap graph set` gives
    it; the store checks name and range per label."""
    if isinstance(v, str):
        t = v.strip()
        try:
            v = json.loads(t if not ("," in t and not t.startswith("[")) else f"[{t}]")
        except (ValueError, RecursionError):
            raise BadValueError(f"{where}: must be a number, [x, y, z] or null, got {_got(v)}") from None
    if v is None:
        return None
    if isinstance(v, list | tuple) and len(v) == 3:
        return [_checked_value(x, where) for x in v]
    return _checked_value(v, where)


def _checked_value(x: Any, where: str) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
        raise BadValueError(f"{where}: must be a number, [x, y, z] or null, got {_got(x)}")
    return float(x)


param_value.json_schema = {"oneOf": [{"type": "number"}, {"type": "null"}, {"type": "string"},  # type: ignore
                                     {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}]}


def _params_of(v: Any, where: str) -> dict[str, Any]:
    if not isinstance(v, Mapping) or len(v) > 16:
        raise SchemaError(f"{where}: expected a map of at most 16 parameter names to values, got {_got(v)}")
    return {_PARAM_NAME(k, f"{where} key"): param_value(x, f"{where}.{k}") for k, x in v.items()}


_params_of.json_schema = {"type": "object", "maxProperties": 16}  # type: ignore[attr-defined]


def _span(m: dict[str, Any], where: str) -> None:
    if "t_start" in m and "t_end" in m and m["t_end"] < m["t_start"]:
        raise SchemaError(f"{where}: t_end {m['t_end']:g} is before t_start {m['t_start']:g}")


#: longest idempotency key of an edit or answer
MAX_KEY_LEN = 128
_PARAM_NAME = text(32, 1)
#: the fields of the graph edits (`graph/edit/<op>`), one vocabulary for the store that applies an edit and the
#: page that sends one: `index` a 0-based position, `label` a skill id or display name, `rev` the revision of
#: the graph the edit was made on (the store refuses it with `stale_rev` once the graph moved on), `id` the
#: idempotency key
EDIT_FIELDS: dict[str, Check] = {
    "index": integer(0, 100_000), "label": skill_label, "name": _PARAM_NAME, "value": param_value,
    "rev": integer(0), "id": text(MAX_KEY_LEN, 1)}
_EDIT_OPTIONAL = {"id": EDIT_FIELDS["id"], "rev": EDIT_FIELDS["rev"]}
#: the one skill of graph/edit/insert: a label, optional times (default: where the previous skill ends), demo
#: and parameters; the other fields of a full Skill map (as graph/current gives it) are accepted and ignored
INSERTED_SKILL = Schema({"label": skill_label}, optional={
    "t_start": TIME, "t_end": TIME, "demo_id": text(256, 1), "params": _params_of, "index": any_value,
    "id": any_value, "status": any_value, "score": any_value, "scores": any_value, "truth": any_value},
    across=_span)
_INDEX = integer(0)


def _edit(*required: str, **more: Check) -> Schema:
    return Schema({**{f: EDIT_FIELDS[f] for f in required}, **more}, dict(_EDIT_OPTIONAL),
                  max_bytes=QUERY_ARGS_BYTES)


#: op -> the arguments of `graph/edit/<op>`; every op takes the optional `id` and `rev`
EDIT_ARGS: dict[str, Schema] = {
    "relabel": _edit("index", "label"),
    "delete_from": _edit("index"),
    "remove": _edit("index"),
    "insert": _edit("index", skill=INSERTED_SKILL),
    # a parameter of a skill (shared.skills.PARAMETERS); value null takes it away
    "set": _edit("index", "name", "value"),
    "merge": _edit(),
    "clear": _edit(),
    "undo": _edit(),
    "redo": _edit(),
}
#: the reply of every `graph/edit/<op>`: the graph's revision after it, and whether it changed anything
EDIT_REPLY = Schema({"ok": boolean, "rev": integer(0), "changed": boolean})


def edit_args(op: str, args: Mapping[str, Any]) -> dict[str, Any]:
    """The arguments of `graph/edit/<op>` checked and normalised (labels as ids, numbers as float); raises
    SchemaError (UnknownOpError for an op there is none of) with `code` the error reply's."""
    found = EDIT_ARGS.get(op)
    if found is None:
        raise UnknownOpError(f"unknown edit {str(op)[:40]!r}; expected one of: {', '.join(EDIT_ARGS)}")
    return found(args, op)


def _query(required: Mapping[str, Check] | None = None, optional: Mapping[str, Check] | None = None, *,
           extra: bool = False, max_bytes: int = QUERY_ARGS_BYTES) -> Schema:
    return Schema(dict(required or {}), dict(optional or {}), extra=extra, max_bytes=max_bytes)


#: the arguments of each queryable (keys relative to the cell namespace, "*" one chunk): the query's payload map
#: merged with its selector parameters, checked (unknown fields refused, payload capped at `max_bytes`) by the
#: service base before the handler runs. A map of schemas is per op: the last chunk of `graph/edit/<op>`.
QUERY_ARGS: dict[str, Schema | Mapping[str, Schema]] = {
    keys.service_health("*"): _query(max_bytes=NO_PAYLOAD),
    # from_index: the skill to start from; operator: the id of the operator/<id> liveliness token of the client
    # that commands the run (the executor requires it)
    keys.EXECUTOR_RUN: _query(optional={"from_index": _INDEX, "operator": key_chunk}),
    keys.EXECUTOR_STOP: _query(),
    # operator: a live operator/<id> token's id (the page's, `intap run`'s): who says the hand-over is done
    keys.EXECUTOR_CONTINUE: _query({"operator": key_chunk}),
    keys.GRAPH_CURRENT: _query(),
    keys.teach_samples("*"): _query({"demo_id": text(128)}),
    keys.GRAPH_QUESTIONS: _query(),
    # demo_id: a stored demonstration (default: the last one in the graph); the tolerances of shared.keyframes
    keys.GRAPH_KEYFRAMES: _query(optional={"demo_id": text(128), "position_tol": KEYFRAME_POSITION_TOL,
                                           "rotation_tol": KEYFRAME_ROTATION_TOL}),
    keys.skill("*"): _query(optional={"rev": integer(0)}),
    keys.edit("*"): EDIT_ARGS,
    keys.answer("*"): _query({"choice": text(64)}, {"id": text(128)}),
    # scenario: checked by the sim (which names its scenarios); the simulated person's knobs are further fields
    # (the sim names the ones it knows)
    keys.SIM_TEACHER: _query(optional={"scenario": any_value, "seed": integer(0, 2**32 - 1), "teacher": text(),
                                       "tool": text()}, extra=True),
    keys.TOOL_CURRENT: _query(),
    keys.TOOL_CALIBRATE: _query(optional={"timeout_s": number(0.1, 600.0)}),
    keys.TOOL_NAME: _query({"name": text(64)}),
}


def query_args(registered: str) -> Schema | Mapping[str, Schema]:
    """The argument schema(s) of the queryable declared on `registered` (its key expression, relative)."""
    found = QUERY_ARGS.get(registered)
    if found is None:
        chunks = registered.split("/")
        found = next((args for pattern, args in QUERY_ARGS.items()
                      if _same_chunks(pattern.split("/"), chunks)), None)
    if found is None:
        raise SchemaError(f"no argument schema for the queryable '{registered}': add it to schema.QUERY_ARGS")
    return found


def _same_chunks(pattern: list[str], chunks: list[str]) -> bool:
    return len(pattern) == len(chunks) and all(p in ("*", c) for p, c in zip(pattern, chunks, strict=True))


def args_schema(args: Schema | Mapping[str, Schema], key: str) -> Schema:
    """The schema of a query on the concrete `key` (relative): `args` itself, or its op's schema."""
    if isinstance(args, Schema):
        return args
    prefix, _, op = key.rpartition("/")
    found = args.get(op)
    if found is None:
        raise UnknownOpError(f"{key}: unknown op {op[:40]!r} of {prefix}/<op>; expected one of: {', '.join(args)}")
    return found


def query_map(data: bytes, max_bytes: int) -> dict[str, Any]:
    """A query's payload as a map (empty for no payload); the version field dropped."""
    args = unpack(data, max_bytes) if data else {}
    args.pop("v", None)
    return args


def _schema(key: str) -> Schema:
    try:
        return SCHEMAS[key]
    except KeyError:
        raise SchemaError(f"no schema for key '{key}'") from None


def validate(key: str, msg: Any) -> dict[str, Any]:
    """Check `msg` against the schema of `key` and return it normalised (numbers as float)."""
    return _schema(key)(msg)


def pack(msg: Mapping[str, Any]) -> bytes:
    """Pack any map with the project's msgpack settings (schema version added)."""
    return msgpack.packb({**msg, "v": SCHEMA_VERSION}, use_bin_type=True)


def unpack(data: bytes | bytearray | memoryview, max_bytes: int = SMALL) -> dict[str, Any]:
    """Unpack a msgpack map safely: size cap first, string keys only, schema version checked."""
    if len(data) > max_bytes:
        raise SchemaError(f"payload of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        obj = msgpack.unpackb(
            bytes(data), raw=False, strict_map_key=True,
            max_str_len=max_bytes, max_bin_len=max_bytes, max_array_len=max_bytes, max_map_len=max_bytes,
        )
    except Exception as e:  # msgpack raises a zoo of exception types for bad bytes
        raise SchemaError(f"undecodable msgpack payload: {type(e).__name__}: {e}") from None
    if not isinstance(obj, dict):
        raise SchemaError(f"payload: expected a map, got {type(obj).__name__}")
    version = obj.get("v", SCHEMA_VERSION)
    if version != SCHEMA_VERSION:
        raise SchemaError(f"payload has schema version {version!r}; this build speaks {SCHEMA_VERSION}")
    return obj


def encode(key: str, msg: Mapping[str, Any]) -> bytes:
    """Validate `msg` for `key` and pack it."""
    fast = _FAST.get(key)
    if fast is not None and type(msg) is dict:
        out = fast(msg)
        if out is not None:
            out["v"] = SCHEMA_VERSION
            return msgpack.packb(out, use_bin_type=True)
    return pack(validate(key, msg))


def decode(key: str, data: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Unpack and validate a payload received on `key`; fields its schema does not know are dropped."""
    fast = _FAST.get(key)
    if fast is not None and type(data) is bytes and len(data) <= SMALL:
        try:
            obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
        except Exception:  # left to the full path, which says what is wrong
            obj = None
        if type(obj) is dict and obj.pop("v", SCHEMA_VERSION) == SCHEMA_VERSION:
            out = fast(obj)
            if out is not None:
                return out
    return read(key, unpack(data, _schema(key).max_bytes))


def read(key: str, msg: Any) -> dict[str, Any]:
    """`validate(key, msg)` for a map another process wrote: fields the schema does not know are dropped (at any
    depth), every known field is checked."""
    reading = _READING.set(True)
    try:
        return _schema(key)(msg)
    finally:
        _READING.reset(reading)


def checked(key: str, msg: Mapping[str, Any]) -> dict[str, Any]:
    """`validate(key, msg)`, through the fast path of the high-rate streams where `msg` has its exact form."""
    fast = _FAST.get(key)
    if fast is not None and type(msg) is dict:
        out = fast(msg)
        if out is not None:
            return out
    return validate(key, msg)


def to_json(msg: Mapping[str, Any]) -> bytes:
    """Any map as compact JSON text (UTF-8, schema version added): the text form of a payload for tools that
    print `payload.to_string()` (query replies with `format=json`, the `json/<key>` mirror, MCAP recordings).
    Non-finite numbers are refused (JSON has none); a bytes value becomes its hex text."""
    try:
        return json.dumps({**msg, "v": SCHEMA_VERSION}, separators=(",", ":"), allow_nan=False,
                          ensure_ascii=False, default=_json_default).encode()
    except ValueError as e:
        raise SchemaError(f"payload cannot be JSON: {e}") from None


def _json_default(v: Any) -> Any:
    if isinstance(v, bytes | bytearray | memoryview):
        return bytes(v).hex()
    if isinstance(v, tuple | set | frozenset):
        return list(v)
    item = getattr(v, "tolist", None)  # numpy scalars and arrays
    if item is not None:
        return item()
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


def encode_json(key: str, msg: Mapping[str, Any]) -> bytes:
    """Validate `msg` for `key` and write it as JSON text (the version field included)."""
    return to_json(checked(key, msg))


def decode_json(key: str, data: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Read a JSON payload written by `encode_json` (or any JSON map): size cap, map, version, schema."""
    schema = _schema(key)
    if len(data) > schema.max_bytes:
        raise SchemaError(f"payload of {len(data)} bytes exceeds the limit of {schema.max_bytes}")
    try:
        obj = json.loads(bytes(data))
    except (ValueError, RecursionError) as e:  # UnicodeDecodeError is a ValueError
        raise SchemaError(f"undecodable JSON payload: {type(e).__name__}: {str(e)[:120]}") from None
    if not isinstance(obj, dict):
        raise SchemaError(f"payload: expected a map, got {type(obj).__name__}")
    version = obj.get("v", SCHEMA_VERSION)
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise SchemaError(f"payload has schema version {version!r}; this build speaks {SCHEMA_VERSION}")
    return schema(obj)


def _time_ok(t: Any) -> bool:
    return type(t) is float and 0.0 <= t <= 1e10


def _floats_ok(v: Any, n: int) -> bool:
    return type(v) is list and len(v) == n and all(type(x) is float and -math.inf < x < math.inf for x in v)


def _fast_ft(m: dict[str, Any]) -> dict[str, Any] | None:
    """`m` (without "v") as the full path returns it, if it has the exact form of this project's writers."""
    if len(m) == 3 and _time_ok(m.get("t")) and _floats_ok(m.get("f"), 3) and _floats_ok(m.get("tau"), 3):
        return {"t": m["t"], "f": list(m["f"]), "tau": list(m["tau"])}
    return None


def _fast_pose(m: dict[str, Any]) -> dict[str, Any] | None:
    if len(m) == 3 and _time_ok(m.get("t")) and _floats_ok(m.get("p"), 3) and _floats_ok(m.get("q"), 4):
        return {"t": m["t"], "p": list(m["p"]), "q": list(m["q"])}
    return None


def _fast_gripper(m: dict[str, Any]) -> dict[str, Any] | None:
    w, s = m.get("width"), m.get("status")
    if len(m) == 3 and _time_ok(m.get("t")) and type(w) is float and 0.0 <= w <= 1.0 and type(s) is int \
            and s in (-1, 0, 1):
        return {"t": m["t"], "width": w, "status": s}
    return None


#: the fast paths of the high-rate streams (see the module docstring)
_FAST: dict[str, Callable[[dict[str, Any]], dict[str, Any] | None]] = {
    keys.ROBOT_FT: _fast_ft, keys.ROBOT_POSE: _fast_pose, keys.ROBOT_GRIPPER: _fast_gripper}
