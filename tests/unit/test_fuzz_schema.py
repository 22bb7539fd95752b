"""Property-based fuzzing of the message decoder (`shared.schema.decode`) on every key of `SCHEMAS`.

Whatever bytes arrive on a key, `decode` either returns a map that its key's schema accepts (so decoding what
it returned, re-packed, gives the same map) or raises `SchemaError`; never another exception. Inputs: random
msgpack structures (every msgpack type, NaN/inf, huge integers, deep nesting, ext types), valid payloads with
one field replaced by a random value, valid payloads with random bytes flipped or cut, and random bytes.
Default example counts keep CI quick; `INTAP_FUZZ_EXAMPLES=N` runs N examples per test.
"""

from __future__ import annotations

import math
import os
from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared import keys, schema
from shared.recording_files import SAMPLED_KEYS, decode_sample

EXAMPLES = int(os.environ.get("INTAP_FUZZ_EXAMPLES", "150"))
#: the default (CI) run is the same every time; a long run with INTAP_FUZZ_EXAMPLES explores at random
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck),
                derandomize="INTAP_FUZZ_EXAMPLES" not in os.environ)

SKILL = {"index": 0, "id": "a", "label": "move", "t_start": 0.0, "t_end": 1.0, "status": "final", "demo_id": "d"}
#: one valid payload per key of SCHEMAS (the mutated variants start from it)
VALID: dict[str, dict[str, Any]] = {
    keys.ROBOT_FT: {"t": 1.0, "f": [0.0, 0.0, 1.0], "tau": [0.0, 0.0, 0.0]},
    keys.ROBOT_GRIPPER: {"t": 1.0, "width": 1.0, "status": -1},
    keys.ROBOT_POSE: {"t": 1.0, "p": [0.4, 0.0, 0.3], "q": [1.0, 0.0, 0.0, 0.0]},
    keys.ROBOT_TOOL: {"name": "gripper", "mass": 0.8, "com": [0.0, 0.0, 0.05], "mass_std": 0.01},
    keys.ROBOT_CMD: {"t": 1.0, "p": [0.4, 0.0, 0.3], "q": [1.0, 0.0, 0.0, 0.0], "gripper": "open",
                     "wrench": [0.0] * 6},
    keys.TEACH_PEDAL: {"t": 1.0, "pedal": "teach"},
    keys.TEACH_STATE: {"t": 1.0, "recording": True, "demo_id": "d"},
    keys.GRAPH_PRELIMINARY: {"demo_id": "d", "rev": 1, "skills": [SKILL], "t_data": 1.0},
    keys.GRAPH_FINAL: {"demo_id": "d", "skills": [SKILL, {**SKILL, "index": 1, "score": 0.5}]},
    keys.GRAPH_CURRENT: {"rev": 1, "skills": [SKILL]},
    keys.EXECUTOR_STATUS: {"t": 1.0, "state": "running", "skill_index": 0, "label": "move"},
    keys.GRAPH_QUESTIONS: {"id": "q1", "kind": "label", "skill_index": 2, "skill_id": "s2", "demo_id": "d",
                           "options": ["press", "slide"], "scores": {"press": 0.55, "slide": 0.45},
                           "state": "open", "text": "Press or Slide?", "t_start": 1.0, "t_end": 2.0},
    keys.GRAPH_ANSWER: {"choice": "press", "id": "k1"},
    keys.GRAPH_LABELLED: {"question_id": "q1", "demo_id": "d", "skill_id": "s2", "label": "press",
                          "t_start": 1.0, "t_end": 2.0, "kind": "label"},
    keys.SIM_TRUTH: {"label": "move", "t_start": 0.0, "t_end": 1.0},
    keys.SIM_TEACHER: {"scenario": "stamping", "seed": 3, "speed": 1.2},
}
KEYS = sorted(schema.SCHEMAS)

# every value msgpack can carry, nested; floats include NaN and the infinities, integers the 64-bit extremes
leaves = st.one_of(
    st.none(), st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.floats(width=32),
    st.text(max_size=40), st.binary(max_size=40),
    st.sampled_from(["move", "final", "open", "teach", "idle", "", "v"]),
    st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=8)),
)
values = st.recursive(
    leaves,
    lambda inner: st.one_of(st.lists(inner, max_size=6),
                            st.dictionaries(st.text(max_size=10) | st.sampled_from(["t", "v", "skills", "index"]),
                                            inner, max_size=6)),
    max_leaves=30,
)


def packed(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def check_decode(key: str, data: bytes) -> dict[str, Any] | None:
    """The property: a valid map (stable under re-encoding) or SchemaError; nothing else."""
    try:
        out = schema.decode(key, data)
    except schema.SchemaError as e:
        assert str(e), "a SchemaError must say what is wrong"
        return None
    assert isinstance(out, dict)
    assert len(data) <= schema.SCHEMAS[key].max_bytes
    again = schema.decode(key, schema.pack(out))
    assert again == out or _nan_equal(again, out)
    return out


def _nan_equal(a: Any, b: Any) -> bool:
    """Equality where NaN equals NaN (free-form fields such as a skill's `scores` may carry one)."""
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_nan_equal(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(map(_nan_equal, a, b))
    return a == b


def test_every_key_has_a_valid_example() -> None:
    assert set(VALID) == set(schema.SCHEMAS), "add a valid example of each new schema to VALID"
    for key, msg in VALID.items():
        assert check_decode(key, schema.encode(key, msg)) is not None, key


@pytest.mark.slow
@FUZZ
@given(key=st.sampled_from(KEYS), obj=values)
def test_random_structures(key: str, obj: Any) -> None:
    check_decode(key, packed(obj))


@FUZZ
@given(key=st.sampled_from(KEYS), data=st.binary(max_size=300))
def test_random_bytes(key: str, data: bytes) -> None:
    check_decode(key, data)


def _paths(v: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Paths to every node of a nested map/list (the root excluded)."""
    out = []
    items = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
    for k, x in items:
        out.append((*prefix, k))
        out.extend(_paths(x, (*prefix, k)))
    return out


def _replace(v: Any, path: tuple[Any, ...], new: Any) -> Any:
    if not path:
        return new
    if isinstance(v, dict):
        return {**v, path[0]: _replace(v[path[0]], path[1:], new)}
    out = list(v)
    out[path[0]] = _replace(v[path[0]], path[1:], new)
    return out


@FUZZ
@given(st.data())
def test_valid_payloads_with_one_field_replaced(data: st.DataObject) -> None:
    """Wrong types, NaN/inf, out-of-range and oversized values in one field of an otherwise valid payload."""
    key = data.draw(st.sampled_from(KEYS))
    msg = VALID[key]
    path = data.draw(st.sampled_from(_paths(msg)))
    new = data.draw(st.one_of(values, st.just(math.nan), st.just(math.inf), st.just(-math.inf),
                              st.just("x" * 300), st.just(list(range(7)))))
    out = check_decode(key, packed(_replace(msg, path, new)))
    if out is not None and isinstance(new, float) and not math.isfinite(new):
        # a non-finite number is only ever accepted in a free-form field: a skill's scores/truth, or an extra
        # field of a schema that passes extras on to the service (sim/teacher's knobs)
        sch = schema.SCHEMAS[key]
        free = (sch.extra and path[0] not in sch.required and path[0] not in sch.optional) or (
            path[0] == "skills" and len(path) > 2 and path[2] in ("scores", "truth"))
        assert free, (key, path, new)


@pytest.mark.slow
@FUZZ
@given(st.data())
def test_valid_payloads_with_extra_and_missing_fields(data: st.DataObject) -> None:
    key = data.draw(st.sampled_from(KEYS))
    msg = dict(VALID[key])
    for name in data.draw(st.lists(st.sampled_from(sorted(msg)), max_size=3, unique=True)):
        del msg[name]
    msg.update(data.draw(st.dictionaries(st.text(max_size=8), values, max_size=3)))
    out = check_decode(key, packed(msg))
    if out is not None:
        sch = schema.SCHEMAS[key]
        assert set(sch.required) <= set(out)
        assert sch.extra or set(out) <= set(sch.required) | set(sch.optional)


@FUZZ
@given(key=st.sampled_from(KEYS), flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)),
                                                  min_size=1, max_size=4), cut=st.integers(0, 10_000))
def test_valid_payloads_bit_flipped_or_cut(key: str, flips: list[tuple[int, int]], cut: int) -> None:
    data = bytearray(schema.encode(key, VALID[key]))
    for pos, mask in flips:
        data[pos % len(data)] ^= mask
    check_decode(key, bytes(data))
    check_decode(key, bytes(data[: cut % (len(data) + 1)]))


@pytest.mark.parametrize("key", KEYS)
def test_size_and_nesting_bounds(key: str) -> None:
    """Oversized payloads are refused before unpacking; deep nesting and huge declared lengths are refused."""
    limit = schema.SCHEMAS[key].max_bytes
    with pytest.raises(schema.SchemaError, match="exceeds the limit"):
        schema.decode(key, b"\x90" * (limit + 1))
    # a map header that claims 2**32-1 entries, and an array that claims 2**32-1 items: no allocation of that
    for header in (b"\xdf\xff\xff\xff\xff", b"\xdd\xff\xff\xff\xff", b"\xdb\xff\xff\xff\xff"):
        with pytest.raises(schema.SchemaError):
            schema.decode(key, header + b"\x00" * 16)
    deep = b"\x91" * 100_000 + b"\xc0"  # 100 000 nested one-item arrays
    with pytest.raises(schema.SchemaError):
        schema.decode(key, deep[:limit])
    nested: Any = 0.0
    for _ in range(500):
        nested = {"a": [nested]}
    if schema.SCHEMAS[key].extra:
        with pytest.raises(schema.SchemaError):
            schema.decode(key, packed({"deep": nested}))
    else:  # an unknown field is dropped by the reader, however deep
        assert "deep" not in schema.decode(key, packed({**VALID[key], "deep": nested}))


@pytest.mark.slow
@FUZZ
@given(key=st.sampled_from(sorted(SAMPLED_KEYS)), obj=values, data=st.data())
def test_recording_fast_path_agrees_with_the_schema(key: str, obj: Any, data: st.DataObject) -> None:
    """`recording_files.decode_sample` (the fast path for high-rate streams) decides exactly as `decode`."""
    msg = VALID[key]
    candidates = [packed(obj), packed(_replace(msg, data.draw(st.sampled_from(_paths(msg))), obj)),
                  schema.encode(key, msg)]
    for payload in candidates:
        try:
            want: Any = schema.decode(key, payload)
        except schema.SchemaError:
            want = schema.SchemaError
        try:
            got: Any = decode_sample(key, payload)
        except schema.SchemaError:
            got = schema.SchemaError
        assert got == want, (key, payload)


def test_a_newer_producers_field_is_read_past_and_never_written() -> None:
    """docs/contract-extensions.md: a message extended with an optional field stays readable by today's clients.
    The reader drops the field (at the top and inside each skill of a graph) and checks the rest; the writer
    and the query arguments still refuse a field nobody declared."""
    graph = VALID[keys.GRAPH_CURRENT]
    newer = {**graph, "branches": [{"at": 1}], "skills": [{**s, "condition": "holds"} for s in graph["skills"]]}
    assert newer["skills"], "the example graph needs a skill"
    assert schema.decode(keys.GRAPH_CURRENT, packed(newer)) == schema.decode(keys.GRAPH_CURRENT, packed(graph))
    with pytest.raises(schema.SchemaError, match="unknown field"):
        schema.encode(keys.GRAPH_CURRENT, newer)
    with pytest.raises(schema.SchemaError, match="unknown field"):
        schema.validate(keys.GRAPH_CURRENT, newer)
    bad = {**newer, "skills": [{**newer["skills"][0], "label": 5}]}
    with pytest.raises(schema.SchemaError, match="label"):
        schema.decode(keys.GRAPH_CURRENT, packed(bad))  # known fields are still checked
