"""Fuzzing the query parameters of every queryable, over a real Zenoh router to the real services.

The sim, graph store, executor and segmenter run as services (each its own Zenoh session); a client sends
queries with random payloads (random msgpack maps and values, random bytes) and random selector parameters
to every key they answer (`graph/edit/<random op>`, `skills/<random index>`, `graph/answer/<random id>`,
`executor/run`, `sim/teacher`, `service/*/health`, ...). Each query must get a reply — a well-formed error
reply `{error, message}` for bad input, never "internal" and never no reply — and each service must stay up
with its query counters grown by what it was sent and no `errors.*` counter. (Malformed payloads on
subscribed keys: tests/service/test_bad_input.py.) `INTAP_FUZZ_EXAMPLES=N` runs N queries per test.
"""

from __future__ import annotations

import os
import re
import time
from collections import Counter
from typing import Any

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.executor.service import ExecutorService
from services.graph_store.service import GraphStoreService, StoreSettings
from services.segmenter.service import DEFAULT_MODEL, SegmenterService
from services.sensor_sim.scenarios import SCENARIOS
from services.sensor_sim.service import SimService
from shared import keys, schema
from shared.service import RemoteError, call
from shared.session import SessionSettings, open_session, router_settings
from tests.conftest import free_port, serving
from tests.unit.test_fuzz_schema import SKILL, values

EXAMPLES = int(os.environ.get("INTAP_FUZZ_EXAMPLES", "60"))
#: the default (CI) run is the same every time; a long run with INTAP_FUZZ_EXAMPLES explores at random
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck),
                derandomize="INTAP_FUZZ_EXAMPLES" not in os.environ)
#: a sim/teacher query that happens to be valid starts a demonstration: its reply comes at its end
TEACHER_WAIT_S = 3.0


@pytest.fixture(scope="module")
def system(tmp_path_factory: pytest.TempPathFactory):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zs = SessionSettings(mode="client", connect=[endpoint], namespace="intap/fuzz")
    db = tmp_path_factory.mktemp("fuzz-queries") / "g.db"
    with open_session(router_settings([endpoint])):
        svcs = [SimService(zs), GraphStoreService(zs, StoreSettings(db=db)), ExecutorService(zs)]
        if DEFAULT_MODEL.is_file():
            svcs.append(SegmenterService(zs))
        with serving(*svcs), open_session(zs) as client:
            time.sleep(0.5)
            yield {"services": svcs, "client": client, "sent": Counter(), "teaching": []}


words = st.sampled_from(["0", "1", "-1", "2.5", "abc", "", "99999999999999999999", "index", "label", "skill",
                         "from_index", "rev", "id", "choice", "scenario", "seed", "move", "press", "true",
                         "null", "nan", "inf", "%00", "*", "$*", "**"])
segment = st.one_of(words, st.from_regex(r"[A-Za-z0-9_\-.~]{1,12}", fullmatch=True))
args_maps = st.dictionaries(
    st.one_of(st.sampled_from(["index", "label", "skill", "from_index", "rev", "id", "choice", "scenario",
                               "seed", "teacher", "speed", "force", "tool", "v", "x"]), st.text(max_size=8)),
    st.one_of(values, st.just(SKILL), st.just({**SKILL, "index": -1}), st.sampled_from(list(SCENARIOS))),
    max_size=5,
)
params = st.lists(st.tuples(segment, segment), max_size=3)


def concrete(key_expr: str, data: st.DataObject) -> str:
    """A key matched by `key_expr`: each `*` becomes a (mostly) random chunk."""
    ops = ["relabel", "delete_from", "merge", "clear", "remove", "insert", "undo", "redo"]
    return re.sub(r"\*", lambda _: data.draw(st.one_of(st.sampled_from(ops), segment)), key_expr)


def teacher_started(sys_: dict[str, Any]) -> bool:
    sim = next(s for s in sys_["services"] if s.name == "sim")
    return sim.health()["teaching"]


def send(sys_: dict[str, Any], svc_name: str, key: str, payload: bytes, selector: str) -> None:
    z: zenoh.Session = sys_["client"]
    sys_["sent"][svc_name] += 1
    timeout = TEACHER_WAIT_S if key == keys.SIM_TEACHER else 5.0
    replies = list(z.get(key + (f"?{selector}" if selector else ""), payload=payload, timeout=timeout))
    if not replies and key == keys.SIM_TEACHER and teacher_started(sys_):
        sys_["teaching"].append(payload)  # a valid request: the simulated person is demonstrating
        return
    assert replies, f"no reply on {key} ({svc_name})"
    reply = replies[0]
    if reply.ok is not None:
        schema.unpack(reply.ok.payload.to_bytes(), schema.LARGE)
        return
    err = schema.unpack(reply.err.payload.to_bytes(), schema.LARGE)
    assert set(err) >= {"error", "message"} and err["message"], err
    assert err["error"] != "internal", (key, payload, selector, err)


@pytest.mark.slow
@FUZZ
@given(data=st.data())
def test_random_queries_get_an_error_reply(system: dict[str, Any], data: st.DataObject) -> None:
    svc = data.draw(st.sampled_from(system["services"]))
    key = concrete(data.draw(st.sampled_from(svc.queried_keys())), data)
    kind = data.draw(st.sampled_from(["map", "map", "value", "bytes", "empty"]))
    if kind == "map":
        payload = schema.pack(data.draw(args_maps))
    elif kind == "value":
        payload = msgpack.packb(data.draw(values), use_bin_type=True)
    elif kind == "bytes":
        payload = data.draw(st.binary(max_size=64))
    else:
        payload = b""
    selector = ";".join(f"{k}={v}" for k, v in data.draw(params))
    try:
        zenoh.KeyExpr(key)
    except zenoh.ZError:  # not a key the client can even send ("$*" alone, an empty chunk, ...)
        key = key.rsplit("/", 1)[0] + "/x" if "/" in key else key
    try:
        zenoh.Selector(key + (f"?{selector}" if selector else ""))
    except zenoh.ZError:
        selector = ""
    send(system, svc.name, key, payload, selector)


def test_services_survive_and_count(system: dict[str, Any]) -> None:
    """After the fuzz: every service answers its health query, its query counters cover what it was sent."""
    z = system["client"]
    for svc in system["services"]:
        h = call(z, keys.service_health(svc.name), timeout=5.0)
        answered = sum(v for k, v in h["counters"].items() if k.startswith(("queries.", "query_errors.")))
        # (a started demonstration answers at its end)
        unanswered = len(system["teaching"]) if svc.name == "sim" else 0
        assert answered >= system["sent"][svc.name] - unanswered, svc.name
        errors = {k: v for k, v in h["counters"].items() if k.startswith("errors.")}
        assert not errors, (svc.name, h["counters"])
    try:
        call(z, keys.GRAPH_CURRENT, timeout=5.0)
    except RemoteError as e:
        pytest.fail(f"the graph store no longer answers: {e}")


@pytest.mark.parametrize("scenario", [{"a": 1}, [1, 2]])
def test_regression_unhashable_scenario(system: dict[str, Any], scenario: Any) -> None:
    with pytest.raises(RemoteError) as e:
        call(system["client"], keys.SIM_TEACHER, {"scenario": scenario}, timeout=TEACHER_WAIT_S)
    assert e.value.code == "unknown_scenario", e.value
