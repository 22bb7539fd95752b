"""The executor over real Zenoh with the simulated cell and the graph store in threads: a short taught graph
executes end to end, from the middle, stops on request, refuses bad requests, stops when the cell stops."""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Iterator
from typing import Any

import pytest

from services.executor.safety import Limits
from services.executor.service import ExecutorService
from services.graph_store.service import GraphStoreService, StoreSettings
from services.sensor_sim.service import SimService
from shared import keys, schema
from shared.service import RemoteError, Service, call
from shared.session import SessionSettings, open_session, router_settings
from tests.conftest import serving

# sim time per wall time (four services share this process on a loaded machine; the cell slows down after a
# stall instead of computing ahead blind, which once made a Move read 21-27 N: 8 of 8 runs from 0 and from 2
# pass with two CPU burners at 2x and at 4x)
SPEED = 2.0
#: four services share one process (and the GIL) on a busy 2-core machine: a stall of 100 ms (the default
#: watchdog) happens here without anything being wrong, so the tests watch for 0.5 s of silence
WATCHDOG_S = 0.5
#: the taught graph is cut to its first skills: Move, Pick, Move, Press (into the ink pad)
KEEP = 4


@contextlib.contextmanager
def running(svc: Service) -> Iterator[Service]:
    with serving(svc):
        yield svc


class StatusLog:
    def __init__(self, session: Any) -> None:
        self.got: list[dict[str, Any]] = []
        self.sub = session.declare_subscriber(keys.EXECUTOR_STATUS, lambda s: self.got.append(
            schema.decode(keys.EXECUTOR_STATUS, s.payload.to_bytes())))

    def wait(self, cond, timeout: float) -> dict[str, Any] | None:
        end = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < end:
            for m in self.got[seen:]:
                if cond(m):
                    return m
            seen = len(self.got)
            time.sleep(0.02)
        return None

    def clear(self) -> None:
        self.got.clear()


@pytest.fixture(scope="module")
def cell(tmp_path_factory) -> Iterator[dict[str, Any]]:
    """Router, sim, graph store and executor; a stamping demonstration taught and cut to KEEP skills."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    hub = open_session(router_settings([endpoint]))
    zs = SessionSettings(mode="client", connect=[endpoint], namespace="intap/test-executor")
    db = tmp_path_factory.mktemp("executor") / "graph.db"
    try:
        with running(SimService(zs, speed=SPEED, seed=0)) as sim, \
                running(GraphStoreService(zs, StoreSettings(db=db, final_grace_s=0.3))) as store, \
                running(ExecutorService(zs, Limits(watchdog_s=WATCHDOG_S))) as executor, open_session(zs) as client:
            time.sleep(0.3)
            reply = call(client, keys.SIM_TEACHER, {"scenario": "stamping", "seed": 3}, timeout=120)
            truth = reply["truth"]
            skills = [{"index": i, "id": f"t{i}", "label": t["label"], "t_start": t["t_start"],
                       "t_end": t["t_end"], "status": "final", "demo_id": reply["demo_id"]}
                      for i, t in enumerate(truth)]
            client.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, {"demo_id": reply["demo_id"],
                                                                          "skills": skills}))
            end = time.monotonic() + 10
            while not call(client, keys.GRAPH_CURRENT)["skills"] and time.monotonic() < end:
                time.sleep(0.1)
            call(client, keys.edit("delete_from"), {"index": KEEP})
            graph = call(client, keys.GRAPH_CURRENT)
            assert [s["label"] for s in graph["skills"]] == ["move", "pick", "move", "press"]
            yield {"sim": sim, "store": store, "executor": executor, "client": client, "settings": zs,
                   "status": StatusLog(client), "graph": graph}
    finally:
        hub.close()


def _run(cell: dict[str, Any], from_index: int = 0) -> dict[str, Any]:
    cell["status"].clear()
    return call(cell["client"], keys.EXECUTOR_RUN, {"from_index": from_index}, timeout=10)


def test_taught_graph_executes_end_to_end(cell):
    reply = _run(cell)
    assert reply["ok"] and reply["skills"] == KEEP and reply["from_index"] == 0
    log: StatusLog = cell["status"]
    done = log.wait(lambda m: m["state"] in ("done", "error"), timeout=40)
    assert done is not None and done["state"] == "done", log.got[-3:]
    running = [m["skill_index"] for m in log.got if m["state"] == "running"]
    assert running == list(range(KEEP)), "each skill is announced once, in order"
    assert cell["sim"].runner.cell.held == "stamp", "the Pick took the stamp"
    ink = cell["sim"].runner.cell.layout.fixtures["ink_pad"]
    p = cell["sim"].runner.cell.tcp_pose()
    assert abs(p[0] - ink[0]) < 0.05 and abs(p[1] - ink[1]) < 0.05, "it ended at the ink pad's Press"
    health = call(cell["client"], keys.service_health("executor"))
    assert health["state"] == "done" and health["learned_skills"] == KEEP


def test_start_from_the_middle(cell):
    reply = _run(cell, from_index=2)
    assert reply["skills"] == KEEP - 2
    log: StatusLog = cell["status"]
    done = log.wait(lambda m: m["state"] in ("done", "error"), timeout=30)
    assert done is not None and done["state"] == "done", [m.get("message") for m in log.got[-3:]]
    assert [m["skill_index"] for m in log.got if m["state"] == "running"] == [2, 3]


def test_stop_mid_skill(cell):
    _run(cell)
    log: StatusLog = cell["status"]
    assert log.wait(lambda m: m["state"] == "running" and m["skill_index"] == 0, timeout=10)
    time.sleep(0.3)
    reply = call(cell["client"], keys.EXECUTOR_STOP)
    assert reply["ok"] and reply["was"] == "running"
    idle = log.wait(lambda m: m["state"] == "idle", timeout=3)
    assert idle is not None and "stopped" in idle["message"]
    at_stop = cell["sim"].runner.cell.tcp_pose()[:3]
    time.sleep(0.3)  # the hold reaches the cell on its next tick; the impedance settles (payload sag included)
    v0 = cell["sim"].runner.cell.tcp_pose()[:3]
    assert abs(v0 - at_stop).max() < 0.04, "it stopped near where it was"
    time.sleep(0.5)
    assert abs(cell["sim"].runner.cell.tcp_pose()[:3] - v0).max() < 0.005, "the robot holds where it stopped"


def test_bad_requests_get_clear_errors(cell):
    client = cell["client"]
    with pytest.raises(RemoteError) as e:
        call(client, keys.EXECUTOR_RUN, {"from_index": KEEP})
    assert e.value.code == "bad_index" and "0..3" in e.value.message
    with pytest.raises(RemoteError) as e:
        call(client, keys.EXECUTOR_RUN, {"from_index": "two"})
    assert e.value.code == "bad_request"
    call(client, keys.edit("clear"))
    try:
        with pytest.raises(RemoteError) as e:
            call(client, keys.EXECUTOR_RUN, {"from_index": 0})
        assert e.value.code == "empty_graph"
    finally:
        call(client, keys.edit("undo"))
    assert len(call(client, keys.GRAPH_CURRENT)["skills"]) == KEEP


def test_graph_edited_while_running_stops_cleanly(cell):
    _run(cell)
    log: StatusLog = cell["status"]
    assert log.wait(lambda m: m["state"] == "running", timeout=10)
    call(cell["client"], keys.edit("relabel"), {"index": 3, "label": "slide"})
    try:
        err = log.wait(lambda m: m["state"] == "error", timeout=3)
        assert err is not None and "graph changed" in err["message"]
    finally:
        call(cell["client"], keys.edit("undo"))


def test_cell_stopping_stops_the_executor(cell):
    """Last: the simulator is stopped while the executor runs."""
    _run(cell)
    log: StatusLog = cell["status"]
    assert log.wait(lambda m: m["state"] == "running", timeout=10)
    cell["sim"].stop()
    err = log.wait(lambda m: m["state"] == "error", timeout=3)
    assert err is not None and err["message"] == "the robot stopped answering"
    with pytest.raises(RemoteError) as e:
        call(cell["client"], keys.EXECUTOR_RUN, {"from_index": 0})
    assert e.value.code in ("no_robot", "service_missing")
