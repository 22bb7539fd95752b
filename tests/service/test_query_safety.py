"""Queries that act (issue 16), over a real Zenoh router with the real sim, graph store and tool estimator in
threads, the real executor in its own process, and a taught stamping graph: a wildcard query (`executor/*`,
`**`) starts nothing and moves nothing; unknown fields and bad values are refused with what is wrong; a 60 MB
query during a run does not stall the executor's command loop (which shares the worker thread with answering
queries)."""

from __future__ import annotations

import contextlib
import json
import os
import struct
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.graph_store.service import GraphStoreService, StoreSettings
from services.sensor_sim.service import SimService
from services.tool_estimator.service import ToolEstimatorService
from shared import keys, schema
from shared.service import RemoteError, Service, alive_services, call
from shared.session import SessionSettings, open_session, router_settings
from tests.conftest import REPO, free_port, serving, wait_for

pytestmark = pytest.mark.slow

#: sim time per wall time (five services share this process; see tests/service/test_executor_service.py)
SPEED = 2.0
#: the tests here are about queries, not the robot's presence: four services share this process (and its GIL) on
#: a machine that may be loaded, so the executor waits for 2 s of silence from the robot before it stops
WATCHDOG_S = 2.0
NAMESPACE = "intap/test-query-safety"
#: the acting queryables of this cell: a query on `**` reaches each of them
ACTING = ("executor/run", "executor/stop", "executor/continue", "tool/calibrate", "tool/name", "sim/teacher",
          "graph/edit/*", "graph/answer/*")
#: a 60 MB query payload that is slow to decode (1-3 s): a msgpack map of 20 M entries, all `"a": nil`
HUGE = b"\xdf" + struct.pack(">I", 20 * 1024 * 1024) + b"\xa1a\xc0" * (20 * 1024 * 1024)


class Commands:
    """The robot/cmd seen by a session, with the monotonic time each arrived."""

    def __init__(self, session: zenoh.Session) -> None:
        self.at: list[float] = []
        self.sub = session.declare_subscriber(keys.ROBOT_CMD, lambda s: self.at.append(time.monotonic()))




def replies(session: zenoh.Session, selector: str, payload: Any = None, timeout: float = 5.0) -> list[dict[str, Any]]:
    """Every reply to a raw query: `{ok: map, key}` or `{error, message}`."""
    out = []
    for r in session.get(selector, payload=payload, timeout=timeout):
        if r.ok is not None:
            out.append({"ok": schema.unpack(r.ok.payload.to_bytes(), schema.LARGE), "key": str(r.ok.key_expr)})
        else:
            raw = r.err.payload.to_bytes()
            try:
                out.append(schema.unpack(raw, schema.LARGE))
            except schema.SchemaError:  # Zenoh's own ("Timeout": a deferred queryable did not answer in time)
                out.append({"error": "zenoh", "message": raw.decode("utf-8", "replace")})
    return out


#: the executor in a process of its own, as deployed: a stall of its worker (or of the GIL) is its own, not the
#: simulator's, which runs in this process
EXECUTOR = """
import sys
from services.executor.safety import Limits
from services.executor.service import ExecutorService
from shared.session import SessionSettings
settings = SessionSettings(mode="client", connect=[sys.argv[1]], namespace=sys.argv[2])
ExecutorService(settings, Limits(watchdog_s=float(sys.argv[3]))).run()
"""


#: the attacker and the observer, each in a process of its own (the attacker's 60 MB send holds its GIL, which
#: would delay the observer's callbacks): `attack N` sends N 60 MB health queries to the executor and prints when
#: (monotonic, the same clock in every process) and their error codes; `observe` prints the arrival times of
#: the robot/cmd until a line comes on its input
PEER = """
import json, struct, sys, time
from shared import keys, schema
from shared.session import SessionSettings, open_session
with open_session(SessionSettings(mode="client", connect=[sys.argv[1]], namespace=sys.argv[2])) as s:
    if sys.argv[3] == "observe":
        at = []
        sub = s.declare_subscriber(keys.ROBOT_CMD, lambda x: at.append(time.monotonic()))
        print("ready", flush=True)
        sys.stdin.readline()
        sub.undeclare()
        print(json.dumps(at))
    else:
        huge = b"\\xdf" + struct.pack(">I", 20 * 1024 * 1024) + b"\\xa1a\\xc0" * (20 * 1024 * 1024)
        time.sleep(0.5)
        t0, errors = time.monotonic(), []
        for _ in range(int(sys.argv[4])):
            for r in s.get(keys.service_health("executor"), payload=huge, timeout=15.0):
                errors.append(schema.unpack(r.err.payload.to_bytes())["error"] if r.err is not None else None)
        print(json.dumps({"t0": t0, "t1": time.monotonic(), "errors": errors}))
"""


def largest_gap(at: list[float], t0: float, t1: float) -> float:
    """The longest time in [t0, t1] without a robot/cmd (a loop stalled across an edge counts to it)."""
    ts = [t0, *(t for t in at if t0 < t < t1), t1]
    return max(b - a for a, b in zip(ts, ts[1:], strict=False))


def child_env() -> dict[str, str]:
    """This checkout first on the import path of a child process."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


@contextlib.contextmanager
def executor_process(endpoint: str, log: Path) -> Iterator[subprocess.Popen[bytes]]:
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-c", EXECUTOR, endpoint, NAMESPACE, str(WATCHDOG_S)],
                                env=child_env(), stdout=out, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """Router, sim, graph store and tool estimator in threads, the executor in its own process; a stamping
    demonstration taught."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zs = SessionSettings(mode="client", connect=[endpoint], namespace=NAMESPACE)
    tmp = tmp_path_factory.mktemp("query-safety")
    with open_session(router_settings([endpoint])):
        svcs = (SimService(zs, speed=SPEED, seed=0),
                GraphStoreService(zs, StoreSettings(db=tmp / "g.db", final_grace_s=0.3)),
                ToolEstimatorService(zs, tmp / "tools.json"))
        with serving(*svcs), executor_process(endpoint, tmp / "executor.log"), open_session(zs) as client:
            wait_for(lambda: "executor" in alive_services(client), 30,
                     lambda: f"the executor's token; its log:\n{(tmp / 'executor.log').read_text()}")
            reply = call(client, keys.SIM_TEACHER, {"scenario": "stamping", "seed": 3}, timeout=120)
            skills = [{"index": i, "id": f"t{i}", "label": t["label"], "t_start": t["t_start"], "t_end": t["t_end"],
                       "status": "final", "demo_id": reply["demo_id"]} for i, t in enumerate(reply["truth"])]
            client.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, {"demo_id": reply["demo_id"],
                                                                          "skills": skills}))
            wait_for(lambda: call(client, keys.GRAPH_CURRENT)["skills"], 10)
            operator = uuid.uuid4().hex[:12]
            token = client.liveliness().declare_token(keys.operator_token(operator))
            names = {"sim": "sim", "store": "graph-store", "executor": "executor", "tool": "tool-estimator"}
            yield {"names": names, "client": client, "settings": zs, "operator": operator, "endpoint": endpoint,
                   "commands": Commands(client), "log": tmp / "executor.log"}
            token.undeclare()


def executor_idle(cell: dict[str, Any]) -> None:
    """Stop whatever runs and wait until the executor says so."""
    client = cell["client"]
    def state() -> str:
        return call(client, keys.service_health("executor"), timeout=15.0)["state"]
    if state() in ("learning", "running"):
        call(client, keys.EXECUTOR_STOP, timeout=15.0)
    wait_for(lambda: state() not in ("learning", "running"), 10)


@pytest.mark.slow
def test_wildcard_queries_start_nothing_and_move_nothing(cell):
    client, commands = cell["client"], cell["commands"]
    executor_idle(cell)
    before = {n: dict(call(client, keys.service_health(name))["counters"]) for n, name in cell["names"].items()}
    n_cmd = len(commands.at)
    # those that reach executor/stop first: where a wildcard acts, the last ones (run only) start a run; a wildcard
    # in the namespace's part too, which Zenoh's namespace strips (a namespaced session sees executor/run)
    with open_session(replace(cell["settings"], namespace="")) as raw:
        got = {sel: replies(raw if sel.startswith(("intap/", "*/*/")) else client, sel, timeout=3.0)
               for sel in ("executor/*", "**", "tool/**", "*/*/executor/stop", "executor/ru$*", "*/run",
                           "intap/*/executor/run")}
    # the health queries after the wildcards are answered after them (one worker per service): a run or a
    # calibration started by a wildcard would show here
    ex = call(client, keys.service_health("executor"))
    tool = call(client, keys.service_health("tool-estimator"))
    sim = call(client, keys.service_health("sim"))
    assert ex["state"] not in ("learning", "running"), ex
    assert "calibration" not in tool, tool
    assert not sim["teaching"], sim
    time.sleep(1.0)  # what a started run would command within a second of learning
    assert len(commands.at) == n_cmd, "a wildcard query moved the robot"

    wild = [r["message"] for r in got["**"] if r.get("error") == "wildcard"]
    acting = sorted(k for k in ACTING for m in wild if m.startswith(f"{k} acts"))
    assert acting == sorted(ACTING), wild
    assert f"executor/run acts, so it answers only a query on its exact key, not the wildcard '{NAMESPACE}/**': " \
           f"query '{NAMESPACE}/executor/run'" in wild, wild
    assert any(m.startswith("skills/* answers one key at a time") for m in wild), wild
    # the read-only queryables still answer a wildcard, each on its own concrete key
    ok_keys = sorted(r["key"] for r in got["**"] if "ok" in r)  # (relative: the client's namespace strips it)
    assert {keys.service_health("executor"), keys.GRAPH_CURRENT, keys.TOOL_CURRENT} <= set(ok_keys), ok_keys
    assert all("*" not in k for k in ok_keys), ok_keys
    for sel, n in (("executor/*", 3), ("executor/ru$*", 1), ("*/run", 2), ("intap/*/executor/run", 1),
                   ("*/*/executor/stop", 1)):
        assert [r.get("error") for r in got[sel]] == ["wildcard"] * n, (sel, got[sel])
    assert sorted(r.get("error", "ok") for r in got["tool/**"]) == ["ok", "wildcard", "wildcard"], got["tool/**"]

    after = {n: call(client, keys.service_health(name))["counters"] for n, name in cell["names"].items()}
    refused = {n: after[n].get("refused.wildcard", 0) - before[n].get("refused.wildcard", 0) for n in after}
    # executor: run, stop and continue on executor/* and **, run on ru$*, */run, intap/*/executor/run, stop on
    # */*/...;
    # store: edit, answer and skills/* (which answers one key at a time) on **, skills/* on */run; tool:
    # calibrate and name on ** and tool/**
    assert refused == {"sim": 1, "store": 4, "executor": 10, "tool": 4}, refused
    print(f"\nacting queryables refusing {NAMESPACE}/**: {len(acting)}; robot/cmd: {len(commands.at) - n_cmd}")


def test_tool_calibrate_refuses_an_unknown_field(cell):
    client = cell["client"]
    with pytest.raises(RemoteError) as e:
        call(client, keys.TOOL_CALIBRATE, {"blob": b"x" * 1000}, timeout=3.0)
    assert e.value.code == "bad_request"
    assert e.value.message == "tool/calibrate: unknown field(s) blob; accepted: timeout_s", e.value.message
    with pytest.raises(RemoteError) as e:
        call(client, keys.TOOL_CALIBRATE, {"timeout_s": float("nan")}, timeout=3.0)
    assert e.value.code == "bad_request" and "finite" in e.value.message, e.value.message
    assert "calibration" not in call(client, keys.service_health("tool-estimator"))


def test_executor_run_refuses_unknown_fields_and_bad_values(cell):
    client, commands = cell["client"], cell["commands"]
    executor_idle(cell)
    n_cmd = len(commands.at)
    op = cell["operator"]
    tried = {
        "form_index": {"form_index": 5, "operator": op},
        "inf": {"from_index": float("inf"), "operator": op},
        "nan": {"from_index": float("nan"), "operator": op},
        "negative": {"from_index": -1, "operator": op},
        "float": {"from_index": 1.5, "operator": op},
        "text": {"from_index": "two", "operator": op},
    }
    messages = {}
    for name, args in tried.items():
        with pytest.raises(RemoteError) as e:
            call(client, keys.EXECUTOR_RUN, args, timeout=3.0)
        assert e.value.code == "bad_request", (name, e.value)
        messages[name] = e.value.message
    assert messages["form_index"] == "executor/run: unknown field(s) form_index; accepted: from_index, operator"
    assert messages["inf"] == "executor/run.from_index: expected an integer, got inf (float)"
    assert "outside [0," in messages["negative"] and "expected an integer" in messages["float"]
    with pytest.raises(RemoteError) as e:
        call(client, f"{keys.EXECUTOR_RUN}?from_index=inf", {"operator": op}, timeout=3.0)
    assert e.value.code == "bad_request" and "from_index" in e.value.message
    with pytest.raises(RemoteError) as e:
        call(client, keys.EXECUTOR_STOP, {"now": True}, timeout=3.0)
    assert e.value.message == "executor/stop: unknown field(s) now; it takes no fields", e.value.message
    assert call(client, keys.service_health("executor"))["state"] not in ("learning", "running")
    assert len(commands.at) == n_cmd
    # a selector's number is text: it still works (and so does the payload's)
    graph = call(client, keys.GRAPH_CURRENT)
    last = len(graph["skills"]) - 1
    reply = call(client, f"{keys.EXECUTOR_RUN}?from_index={last}", {"operator": op}, timeout=10.0)
    assert reply["ok"] and reply["from_index"] == last
    executor_idle(cell)


def test_health_takes_no_payload(cell):
    client = cell["client"]
    (r,) = replies(client, keys.service_health("executor"), payload=schema.pack({}))
    assert r["error"] == "too_large", r
    assert r["message"] == "service/executor/health takes no payload; got 4 bytes", r["message"]
    assert call(client, keys.service_health("executor"))["name"] == "executor"


@pytest.mark.slow
def test_a_huge_query_does_not_stall_the_command_loop(cell):
    """60 MB on service/executor/health (any identity may query it) while a run commands the robot at 100 Hz."""
    client = cell["client"]
    executor_idle(cell)
    statuses: list[tuple[float, dict[str, Any]]] = []
    sub = client.declare_subscriber(keys.EXECUTOR_STATUS, lambda s: statuses.append(
        (time.monotonic(), schema.decode(keys.EXECUTOR_STATUS, s.payload.to_bytes()))))
    call(client, keys.EXECUTOR_RUN, {"from_index": 0, "operator": cell["operator"]}, timeout=10.0)
    wait_for(lambda: any(m["state"] == "running" for _, m in statuses), 90,
             lambda: f"the executor running (the last statuses: {statuses[-3:]})")
    peer = [sys.executable, "-c", PEER, cell["endpoint"], NAMESPACE]
    observer = subprocess.Popen([*peer, "observe"], env=child_env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                text=True)
    assert observer.stdout.readline().strip() == "ready"
    time.sleep(1.0)  # the normal command rhythm first
    attack = subprocess.run([*peer, "attack", "2"], env=child_env(), capture_output=True, text=True, timeout=60)
    time.sleep(0.2)
    at = json.loads(observer.communicate("stop\n", timeout=30)[0])
    sub.undeclare()
    executor_idle(cell)
    assert attack.returncode == 0 and observer.returncode == 0, attack.stderr
    got = json.loads(attack.stdout)
    t0, t1 = got["t0"], got["t1"]
    normal, during = largest_gap(at, t0 - 1.0, t0), largest_gap(at, t0, t1)
    print(f"\nlargest robot/cmd gap: {normal * 1000:.0f} ms in the second before the 60 MB queries, "
          f"{during * 1000:.0f} ms in the {t1 - t0:.1f} s they took")
    began = next(t for t, m in statuses if m["state"] == "running")
    ended = [(t, m) for t, m in statuses if m["state"] != "running" and t > began]
    assert all(t > t1 for t, _ in ended), f"the run ended before the queries were answered: {ended[:1]}"
    assert t1 < at[-1], "the observer stopped before the queries were answered"
    assert got["errors"] == ["too_large"] * 2, got["errors"]
    # a safety property, not a benchmark: decoding such a query stalled the loop for seconds (5.5-5.9 s on a
    # loaded 2-core machine); refused by its length, the loop keeps its 100 Hz but for a loaded machine's jitter
    assert during < 0.6, f"the command loop stalled for {during * 1000:.0f} ms"


@pytest.mark.slow
def test_refusing_a_huge_payload_costs_the_worker_nothing():
    """What the worker spends on a 60 MB query is its length check: nothing is copied or decoded (its own CPU
    time, so that a client in this process, whose send of 60 MB holds the GIL, does not count)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zs = SessionSettings(mode="client", connect=[endpoint], namespace=NAMESPACE)
    took: list[float] = []
    with open_session(router_settings([endpoint])):
        svc = _TimedService(zs, took)
        with serving(svc), open_session(zs) as client:
            time.sleep(0.2)
            for _ in range(3):
                (r,) = replies(client, keys.service_health(svc.name), payload=HUGE, timeout=10.0)
                assert r["error"] == "too_large"
            (r,) = replies(client, f"{keys.service_health(svc.name)}?a={'b' * 100_000}", timeout=10.0)
            assert r["error"] == "too_large" and "selector parameters of 100002 characters" in r["message"], r
    assert len(took) == 4 and max(took[:3]) < 0.005, [f"{t * 1000:.2f} ms" for t in took]


class _TimedService(Service):
    name = "timed"

    def __init__(self, settings: SessionSettings, took: list[float]) -> None:
        super().__init__(settings)
        self.took = took

    def _answer_query(self, key: str, query: zenoh.Query) -> None:
        t = time.thread_time()
        super()._answer_query(key, query)
        self.took.append(time.thread_time() - t)
