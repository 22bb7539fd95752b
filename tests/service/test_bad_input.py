"""Malformed payloads on every key the services subscribe to: each is rejected, counted, and changes nothing.

The sim, segmenter, graph store, executor and GUI run over a real Zenoh router; a separate session sends, on
each key any of them subscribes to, undecodable bytes, a non-map, a map missing fields, NaN, a wrong type and
an oversized payload. Every service must still answer its health query with one rejection counted per bad
payload on each of its keys, and the stored graph must be untouched.
"""

from __future__ import annotations

import math
import time
from typing import Any

import pytest
import zenoh

from services.executor.service import ExecutorService
from services.graph_store.service import GraphStoreService, StoreSettings
from services.gui.service import GuiService
from services.gui.web import WebSettings
from services.segmenter.service import DEFAULT_MODEL, SegmenterService
from services.sensor_sim.service import SimService
from shared import keys, schema
from shared.service import call
from shared.session import open_session
from tests.conftest import serving

pytestmark = pytest.mark.slow

SKILL = {"index": 0, "id": "a", "label": "move", "t_start": 0.0, "t_end": 1.0, "status": "final", "demo_id": "d"}
#: one valid payload per key: the bad variants are made from it
VALID: dict[str, dict[str, Any]] = {
    keys.ROBOT_FT: {"t": 1.0, "f": [0.0, 0.0, 1.0], "tau": [0.0, 0.0, 0.0]},
    keys.ROBOT_POSE: {"t": 1.0, "p": [0.4, 0.0, 0.3], "q": [1.0, 0.0, 0.0, 0.0]},
    keys.ROBOT_GRIPPER: {"t": 1.0, "width": 1.0, "status": -1},
    keys.ROBOT_TOOL: {"name": "gripper", "mass": 0.8, "com": [0.0, 0.0, 0.05]},
    keys.ROBOT_CMD: {"t": 1.0, "p": [0.4, 0.0, 0.3], "q": [1.0, 0.0, 0.0, 0.0]},
    keys.TEACH_PEDAL: {"t": 1.0, "pedal": "teach"},
    keys.TEACH_STATE: {"t": 1.0, "recording": True, "demo_id": "bad"},
    keys.GRAPH_FINAL: {"demo_id": "bad", "skills": [SKILL]},
    keys.GRAPH_CURRENT: {"rev": 1, "skills": [SKILL]},
    keys.GRAPH_PRELIMINARY: {"demo_id": "bad", "rev": 1, "skills": [SKILL]},
    keys.EXECUTOR_STATUS: {"t": 1.0, "state": "idle"},
    keys.GRAPH_LABELLED: {"question_id": "q", "demo_id": "bad", "skill_id": "s", "label": "press", "t_start": 0.0,
                          "t_end": 1.0},
    keys.GRAPH_QUESTIONS: {"id": "q", "kind": "label", "skill_index": 0, "skill_id": "s", "demo_id": "bad",
                           "options": ["press", "slide"], "scores": {"press": 0.6, "slide": 0.4}, "state": "open",
                           "text": "Press or Slide?"},
}


def _with_first(msg: dict[str, Any], value: Any, numeric: bool) -> dict[str, Any]:
    """`msg` with its first (numeric) leaf replaced by `value`."""
    def walk(v: Any) -> tuple[Any, bool]:
        if isinstance(v, dict):
            out, done = {}, False
            for k, x in v.items():
                out[k], hit = (x, False) if done else walk(x)
                done = done or hit
            return out, done
        if isinstance(v, list):
            out, done = [], False
            for x in v:
                y, hit = (x, False) if done else walk(x)
                out.append(y)
                done = done or hit
            return out, done
        if not numeric or (isinstance(v, int | float) and not isinstance(v, bool)):
            return value, True
        return v, False
    return walk(msg)[0]


def bad_payloads(key: str) -> list[bytes]:
    valid = VALID[key]
    limit = schema.SCHEMAS[key].max_bytes
    # the size cap is one check for every key; megabyte payloads are left out to keep the router quick
    oversized = [b"\x00" * (limit + 1)] if limit <= schema.SMALL else []
    return [
        b"\xc1\xff not msgpack",
        schema.pack({"x": 1})[:1] + b"\x00" * 3,  # truncated
        schema.pack({}),  # missing fields
        schema.pack(_with_first(valid, math.nan, numeric=True)),
        schema.pack(_with_first(valid, [[]], numeric=False)),
        *oversized,
    ]


@pytest.fixture
def services(zsettings, tmp_path):
    svcs = [SimService(zsettings), GraphStoreService(zsettings, StoreSettings(db=tmp_path / "g.db")),
            ExecutorService(zsettings), GuiService(zsettings, WebSettings(port=0))]
    if DEFAULT_MODEL.is_file():
        svcs.append(SegmenterService(zsettings))
    with serving(*svcs):
        yield svcs


def test_bad_payloads_on_every_subscribed_key_are_counted_and_harmless(services, zsettings):
    subscribed = {k for s in services for k in s.subscribed_keys()}
    assert subscribed <= set(VALID), f"add a valid example for {subscribed - set(VALID)}"
    with open_session(zsettings) as z:
        time.sleep(0.5)
        before = {s.name: call(z, keys.service_health(s.name)) for s in services}
        rev0 = call(z, keys.GRAPH_CURRENT)["rev"]
        for key in sorted(subscribed):
            for payload in bad_payloads(key):
                z.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)  # no drop by the sender

        def rejected(s: Any) -> tuple[dict[str, int], dict[str, int]]:
            h = call(z, keys.service_health(s.name))
            got = {key: h["counters"].get(f"rejected.{key}", 0) - before[s.name]["counters"].get(f"rejected.{key}", 0)
                   for key in s.subscribed_keys()}
            return got, h["counters"]

        want = {s.name: {key: len(bad_payloads(key)) for key in s.subscribed_keys()} for s in services}
        end = time.monotonic() + 15  # the oversized ones take a while through the router
        while time.monotonic() < end and any(rejected(s)[0] != want[s.name] for s in services):
            time.sleep(0.5)
        for s in services:
            got, counters = rejected(s)
            assert got == want[s.name], s.name
            assert not any(k.startswith("errors.") for k in counters), (s.name, counters)
        assert call(z, keys.GRAPH_CURRENT)["rev"] == rev0 and call(z, keys.GRAPH_CURRENT)["skills"] == []
