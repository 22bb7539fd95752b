"""The fast paths of `schema.encode` / `schema.decode` for the 500 Hz robot streams decide exactly as the full path.

The full path is the schema check plus the project's msgpack settings (`validate` + `pack`, `unpack` + the
schema): for every input both give the same bytes / the same map, or both raise `SchemaError` with the same
text. Inputs: random msgpack values, valid payloads with a field replaced or added, ints for floats, tuples,
numpy floats, another schema version, bytes keys, other key orders, bit flips.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared import keys, schema
from tests.unit.test_fuzz_schema import FUZZ, VALID, _paths, _replace, packed, values

HOT = [keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER]


def full_decode(key: str, data: bytes) -> dict[str, Any]:
    return schema.read(key, schema.unpack(data, schema.SCHEMAS[key].max_bytes))


def full_encode(key: str, msg: Any) -> bytes:
    return schema.pack(schema.validate(key, msg))


def outcome(fn: Any, *args: Any) -> Any:
    try:
        return fn(*args)
    except schema.SchemaError as e:
        return ("SchemaError", str(e))


def same_decision(key: str, data: bytes) -> None:
    # repr: the same types too (1 == 1.0, but the full path returns floats)
    assert repr(outcome(schema.decode, key, data)) == repr(outcome(full_decode, key, data)), (key, data)


def same_encoding(key: str, msg: Any) -> None:
    assert outcome(schema.encode, key, msg) == outcome(full_encode, key, msg), (key, msg)


#: values near the edges of what the hot schemas accept
EDGES = [0, 1, -1, 2, 1.0, 0.0, -0.0, -1.0, 0.5, 1.5, 1e10, 1e10 + 1.0, 2**64 - 1, -(2**63), -1e-300, True, False,
         float("nan"), float("inf"), float("-inf"), None, "x", b"x", [], [0.0] * 3, [0.0] * 4, [1, 2, 3],
         [0.0, float("inf"), 0.0], [0.0, float("nan"), 0.0], [0.0, True, 0.0], (0.0, 0.0, 0.0), {"t": 1.0}]
edges = st.one_of(
    values, st.sampled_from(EDGES),
    st.lists(st.floats(allow_nan=True), min_size=2, max_size=5),
    st.lists(st.one_of(st.floats(), st.integers(-3, 3), st.booleans()), min_size=3, max_size=4).map(tuple),
)


def variants(key: str, data: st.DataObject) -> list[Any]:
    msg = VALID[key]
    field = data.draw(st.sampled_from(_paths(msg)))
    new = data.draw(edges)
    extra = data.draw(st.sampled_from(["v", "x", "t2", b"t"]))
    order = list(reversed(msg.items()))
    return [msg, _replace(msg, field, new), {**msg, extra: new}, dict(order), {k: v for k, v in order[1:]},
            {k: (np.float64(v) if isinstance(v, float) else v) for k, v in msg.items()},
            {k: (tuple(v) if isinstance(v, list) else v) for k, v in msg.items()},
            {k: (int(v) if isinstance(v, float) and v.is_integer() else v) for k, v in msg.items()}]


@pytest.mark.slow
@FUZZ
@given(key=st.sampled_from(HOT), obj=values, data=st.data())
def test_decode_fast_path_agrees_with_the_full_path(key: str, obj: Any, data: st.DataObject) -> None:
    same_decision(key, packed(obj))
    for msg in variants(key, data):
        try:
            payload = packed(msg)
        except (TypeError, ValueError):  # numpy floats: not msgpack-able as they are
            continue
        same_decision(key, payload)
        same_decision(key, packed({**msg, "v": data.draw(st.sampled_from([1, 1.0, True, 2, 0, "1", None]))}))
        flip = bytearray(payload)
        pos, mask = data.draw(st.integers(0, len(flip) - 1)), data.draw(st.integers(1, 255))
        flip[pos] ^= mask
        same_decision(key, bytes(flip))
        same_decision(key, payload[:data.draw(st.integers(0, len(payload)))])


@pytest.mark.slow
@FUZZ
@given(key=st.sampled_from(HOT), obj=values, data=st.data())
def test_encode_fast_path_agrees_with_the_full_path(key: str, obj: Any, data: st.DataObject) -> None:
    same_encoding(key, obj)
    for msg in variants(key, data):
        same_encoding(key, msg)


@pytest.mark.parametrize("key", HOT)
def test_every_field_at_every_edge(key: str) -> None:
    """Each field of a valid message replaced by each edge value (and the message without it): same decision."""
    msg = VALID[key]
    for path in _paths(msg):
        for new in EDGES:
            changed = _replace(msg, path, new)
            same_encoding(key, changed)
            same_decision(key, packed(changed))
        without = {k: v for k, v in msg.items() if k != path[0]}
        same_encoding(key, without)
        same_decision(key, packed(without))


def test_the_fast_paths_are_taken_for_the_writers_form() -> None:
    """The common form really is the fast one (else the tests above compare the full path with itself)."""
    for key in HOT:
        data = schema.encode(key, VALID[key] if key != keys.ROBOT_GRIPPER else {**VALID[key], "width": 0.5})
        m = msgpack.unpackb(data)
        assert m.pop("v") == schema.SCHEMA_VERSION
        assert schema._FAST[key](m) == schema.decode(key, data) == full_decode(key, data)


def test_the_sim_output_decodes_as_before() -> None:
    """Every robot message of a simulated second: same bytes and maps as the full path."""
    from services.sensor_sim.runner import CellRunner
    r = CellRunner(seed=1)
    r.start_demo("stamping", 2)
    msgs = [(k, m) for k, m in r.step(500) if k in HOT]
    assert len(msgs) == 850
    for key, msg in msgs:
        data = schema.encode(key, msg)
        assert data == full_encode(key, msg)
        assert schema.decode(key, data) == full_decode(key, data)
