"""The executor over real Zenoh with the simulated cell and the graph store in threads: a short taught graph
executes end to end, from the middle, stops on request, refuses bad requests, stops when the cell stops; a run
needs a live operator and holds when its operator goes (`intap run` killed), a stop never starts anything, and
what the run changes from what was taught is said (status warnings, printed by `intap run`)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from cli.system import SERVICE_CMD
from services.executor.service import ExecutorService
from services.graph_store.service import GraphStoreService, StoreSettings
from services.sensor_sim.service import SimService
from shared import keys, schema
from shared.service import RemoteError, Service, call, hold_operator_token, subscribe_valid
from shared.session import SessionSettings, open_session, router_settings
from tests.conftest import serving

pytestmark = pytest.mark.slow

# sim time per wall time (four services share this process on a loaded machine; the cell slows down after a
# stall instead of computing ahead blind, which once made a Move read 21-27 N: 8 of 8 runs from 0 and from 2
# pass with two CPU burners at 2x and at 4x)
SPEED = 2.0
#: the taught graph is cut to its first skills: Move, Pick, Move, Press (into the ink pad)
KEEP = 4
NAMESPACE = "intap/test-executor"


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
    zs = SessionSettings(mode="client", connect=[endpoint], namespace=NAMESPACE)
    db = tmp_path_factory.mktemp("executor") / "graph.db"
    try:
        with running(SimService(zs, speed=SPEED, seed=0)) as sim, \
                running(GraphStoreService(zs, StoreSettings(db=db, final_grace_s=0.3))) as store, \
                running(ExecutorService(zs)) as executor, open_session(zs) as client, \
                hold_operator_token(client, "test") as operator:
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
                   "status": StatusLog(client), "graph": graph, "operator": operator, "endpoint": endpoint}
    finally:
        hub.close()


def _run(cell: dict[str, Any], from_index: int = 0, operator: str | None = None) -> dict[str, Any]:
    cell["status"].clear()
    return call(cell["client"], keys.EXECUTOR_RUN, {"from_index": from_index, "operator": operator or cell["operator"]},
                timeout=10)


@pytest.mark.slow
def test_the_stored_graph_is_learned_ahead_so_a_run_learns_nothing(cell):
    """Issue 21: the live executor learned only when PLAY came (9 skills, 5 s of the demonstration's 46 s). Each
    stored graph is learned in the background while no run is active; the run then finds every skill learned."""
    health = lambda: call(cell["client"], keys.service_health("executor"))  # noqa: E731
    end = time.monotonic() + 120
    while health()["learned_skills"] < KEEP:
        assert time.monotonic() < end, f"not learned ahead: {health()}"
        time.sleep(0.2)
    before = health()["counters"]
    assert before.get("learned.ahead", 0) >= KEEP and before.get("learned.run", 0) == 0, before
    reply = _run(cell)
    assert reply["ok"] and reply["skills"] == KEEP
    log: StatusLog = cell["status"]
    assert log.wait(lambda m: m["state"] == "running", timeout=20) is not None, log.got[-3:]
    call(cell["client"], keys.EXECUTOR_STOP)
    assert log.wait(lambda m: m["state"] in ("idle", "error", "done"), timeout=10) is not None
    after = health()["counters"]
    assert after.get("learned.run", 0) == 0, f"the run learned again what was learned ahead: {after}"


@pytest.mark.slow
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


@pytest.mark.slow
def test_start_from_the_middle(cell):
    reply = _run(cell, from_index=2)
    assert reply["skills"] == KEEP - 2
    log: StatusLog = cell["status"]
    done = log.wait(lambda m: m["state"] in ("done", "error"), timeout=30)
    assert done is not None and done["state"] == "done", [m.get("message") for m in log.got[-3:]]
    assert [m["skill_index"] for m in log.got if m["state"] == "running"] == [2, 3]


@pytest.mark.slow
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
    client, op = cell["client"], cell["operator"]
    with pytest.raises(RemoteError) as e:
        call(client, keys.EXECUTOR_RUN, {"from_index": KEEP, "operator": op})
    assert e.value.code == "bad_index" and "0..3" in e.value.message
    for bad in ("two", float("inf"), float("nan"), -1, 1.5, True):
        with pytest.raises(RemoteError) as e:
            call(client, keys.EXECUTOR_RUN, {"from_index": bad, "operator": op})
        assert e.value.code == "bad_request" and "executor/run.from_index" in e.value.message, bad
    with pytest.raises(RemoteError) as e:
        call(client, keys.EXECUTOR_RUN, {"form_index": 2, "operator": op})
    assert e.value.code == "bad_request" and "unknown field(s) form_index" in e.value.message
    assert "accepted: from_index, operator" in e.value.message
    call(client, keys.edit("clear"))
    try:
        with pytest.raises(RemoteError) as e:
            call(client, keys.EXECUTOR_RUN, {"from_index": 0, "operator": op})
        assert e.value.code == "empty_graph"
    finally:
        call(client, keys.edit("undo"))
    assert len(call(client, keys.GRAPH_CURRENT)["skills"]) == KEEP


def test_graph_edited_while_running_stops_cleanly(cell):
    _run(cell)
    log: StatusLog = cell["status"]
    assert log.wait(lambda m: m["state"] == "running", timeout=30), log.got[-3:]
    call(cell["client"], keys.edit("relabel"), {"index": 3, "label": "slide"})
    try:
        err = log.wait(lambda m: m["state"] == "error", timeout=3)
        assert err is not None and "graph changed" in err["message"]
    finally:
        call(cell["client"], keys.edit("undo"))


class Traffic:
    """robot/cmd and executor/status as they arrive, stamped with this process's clock."""

    def __init__(self, session: Any) -> None:
        self.cmds: list[tuple[float, dict[str, Any]]] = []
        self.status: list[tuple[float, dict[str, Any]]] = []
        self._subs = [subscribe_valid(session, keys.ROBOT_CMD, lambda m: self.cmds.append((time.monotonic(), m))),
                      subscribe_valid(session, keys.EXECUTOR_STATUS,
                                      lambda m: self.status.append((time.monotonic(), m)))]

    def first(self, cond, after: float, timeout: float, what: str) -> tuple[float, dict[str, Any]]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            got = next(((t, m) for t, m in list(self.status) if t > after and cond(m)), None)
            if got is not None:
                return got
            time.sleep(0.01)
        raise AssertionError(f"timed out waiting for {what}: {[m for _, m in self.status[-3:]]}")

    def last_moving_cmd(self) -> float:
        """When the last robot/cmd came whose target moved from the one before."""
        moved = [t for (t, m), (_, prev) in zip(self.cmds[1:], self.cmds, strict=False)
                 if np.linalg.norm(np.subtract(m["p"], prev["p"])) > 1e-5]
        return max(moved)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def _intap(cell: dict[str, Any], *args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "INTAP_CONNECT": cell["endpoint"], "INTAP_MODE": "client", "INTAP_NAMESPACE": NAMESPACE}
    return subprocess.Popen([*SERVICE_CMD, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _idle(cell: dict[str, Any]) -> None:
    end = time.monotonic() + 10
    while cell["executor"].state in ("learning", "running") and time.monotonic() < end:
        time.sleep(0.05)
    assert cell["executor"].state not in ("learning", "running")


@pytest.mark.slow
def test_a_run_needs_a_live_operator(cell):
    client = cell["client"]
    with pytest.raises(RemoteError) as e:
        call(client, keys.EXECUTOR_RUN, {"from_index": 0})
    assert e.value.code == "no_operator" and "operator/<id>" in e.value.message and "intap run" in e.value.message
    with pytest.raises(RemoteError) as e:
        call(client, keys.EXECUTOR_RUN, {"from_index": 0, "operator": "nobody-holds-this"})
    assert e.value.code == "no_operator" and "operator/nobody-holds-this" in e.value.message
    assert "page" in e.value.message
    for bad in ("a/b", "*", "", 5):
        with pytest.raises(RemoteError) as e:
            call(client, keys.EXECUTOR_RUN, {"from_index": 0, "operator": bad})
        assert e.value.code == "bad_request" and "executor/run.operator" in e.value.message, bad
    assert cell["executor"].counters[f"query_errors.{keys.EXECUTOR_RUN}"] >= 6
    # a client that declares its token just before its query is accepted (the executor may not have seen it yet)
    log = Traffic(client)
    try:
        with open_session(cell["settings"]) as s, hold_operator_token(s, "fresh") as operator:
            t0 = time.monotonic()
            assert call(s, keys.EXECUTOR_RUN, {"from_index": 3, "operator": operator}, timeout=10)["ok"]
            log.first(lambda m: m["state"] == "running", t0, 20, "the run to start")
            call(s, keys.EXECUTOR_STOP)
    finally:
        log.close()


@pytest.mark.slow
def test_the_operator_going_holds_the_robot(cell):
    """The client that commands the run drops its token mid-run (its session stays): the robot holds at once."""
    _idle(cell)
    log = Traffic(cell["client"])
    try:
        with hold_operator_token(cell["client"], "short-lived") as operator:
            t0 = time.monotonic()
            _run(cell, 0, operator)
            log.first(lambda m: m["state"] == "running", t0, 20, "the run to start")
            time.sleep(0.5)
            t_gone = time.monotonic()
        t_err, err = log.first(lambda m: m["state"] == "error", t_gone, 5, "the hold")
        assert err["message"].startswith(f"the operator's client went away (its token operator/{operator} is gone"), \
            err["message"]
        assert "the robot holds where it is" in err["message"] and "intap run --from 1" in err["message"]
        time.sleep(0.5)
        assert not [t for t, _ in log.cmds if t > t_err + 0.05], "nothing moves the robot after the hold"
        # the hold (a new target: where the robot is) and the error status are published together, on two keys
        # whose arrival order Zenoh does not keep: seen here 2 ms apart either way on a loaded machine
        assert log.last_moving_cmd() < t_err + 0.05
        # while learning too. The skills are learned ahead, so a run's learning may end within a millisecond,
        # before the token's deletion arrives: the test holds the learning (the cache's lock, which the run's
        # learning takes first) until the operator is gone, so "it never ran" is decided, not raced
        ex = cell["executor"]
        with ex._learned_lock:
            with hold_operator_token(cell["client"], "while-learning") as operator:
                t0 = time.monotonic()
                _run(cell, 3, operator)
                log.first(lambda m: m["state"] == "learning", t0, 10, "the learning to start")
            _, err = log.first(lambda m: m["state"] in ("error", "running", "done"), t0, 10, "the learning's end")
        assert err["state"] == "error" and "the operator's client went away" in err["message"], err
        assert "intap run --from 4" in err["message"], err["message"]
        time.sleep(0.5)
        assert not [m for t, m in log.status if t > t0 and m["state"] == "running"], "it never ran"
        assert ex.state == "error"
    finally:
        log.close()


@pytest.mark.slow
def test_intap_run_killed_holds_the_robot(cell, record_property):
    """`intap run` SIGKILLed mid-run, three times: its operator token goes with its process, the robot holds.
    Reported: the time from the kill to the executor's error status and to the last robot/cmd that moved the
    target (measured, not asserted beyond a bound that only a missing dead-man exceeds)."""
    delays: list[tuple[float, float]] = []
    for _attempt in range(3):
        _idle(cell)
        log = Traffic(cell["client"])
        t0 = time.monotonic()
        proc = _intap(cell, "run", "--from", "1")
        try:
            log.first(lambda m: m["state"] == "running" and m["skill_index"] == 0, t0, 60, "intap run to start")
            time.sleep(1.0)
            t_kill = time.monotonic()
            proc.kill()
            out = proc.communicate(timeout=10)[0]
            t_err, err = log.first(lambda m: m["state"] == "error", t_kill, 10, "the executor to hold")
            assert "the operator's client went away" in err["message"], (err, out)
            time.sleep(0.5)
            assert not [t for t, _ in log.cmds if t > t_err + 0.05], "nothing moves the robot after the hold"
            delays.append((t_err - t_kill, log.last_moving_cmd() - t_kill))
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            log.close()
    status_ms = [round(a * 1000, 1) for a, _ in delays]
    moving_ms = [round(b * 1000, 1) for _, b in delays]
    record_property("dead_man_status_ms", status_ms)
    record_property("dead_man_last_moving_cmd_ms", moving_ms)
    print(f"\nintap run SIGKILLed: kill -> executor error status {status_ms} ms; kill -> last moving robot/cmd "
          f"{moving_ms} ms")
    assert max(status_ms) < 3000, "the dead-man holds within the link's lease at worst (it was never: 16 s on)"


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_intap_run_interrupted_stops_the_run(cell, sig):
    _idle(cell)
    log = Traffic(cell["client"])
    t0 = time.monotonic()
    proc = _intap(cell, "run", "--from", "1")
    try:
        log.first(lambda m: m["state"] == "running", t0, 60, "intap run to start")
        time.sleep(0.3)
        t_sig = time.monotonic()
        proc.send_signal(sig)
        out = proc.communicate(timeout=20)[0]
        assert proc.returncode == 130 and "intap: stopped" in out, out
        _, idle = log.first(lambda m: m["state"] in ("idle", "error"), t_sig, 5, "the stop")
        assert idle["state"] == "idle" and idle["message"] == "stopped on request", idle
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()


@pytest.mark.slow
def test_stop_never_starts_anything(cell):
    """executor/stop in every state: it stops a run that learns or moves, and otherwise changes nothing; it
    never sends the robot anywhere nor starts a run."""
    client = cell["client"]
    _idle(cell)
    log = Traffic(client)
    try:
        before = cell["executor"].state
        t0 = time.monotonic()
        for _ in range(3):
            reply = call(client, keys.EXECUTOR_STOP)
            assert reply["ok"] and reply["was"] == before and reply["state"] == before
        time.sleep(0.5)
        assert not log.cmds and not [m for t, m in log.status if t > t0], "a stop when nothing runs does nothing"
        # stopped while learning: idle, and the learning result is dropped (nothing runs after)
        _run(cell, 2)
        reply = call(client, keys.EXECUTOR_STOP)
        assert reply["was"] in ("learning", "running") and reply["state"] == "idle", reply
        t_stop = time.monotonic()
        time.sleep(0.5)
        assert cell["executor"].state == "idle"
        assert not [m for t, m in log.status if t > t_stop and m["state"] in ("learning", "running")]
        # after an error the state stays error: the stop only says what it was
        with hold_operator_token(client, "to-error") as operator:
            t1 = time.monotonic()
            _run(cell, 0, operator)
            log.first(lambda m: m["state"] == "running", t1, 20, "the run to start")
        log.first(lambda m: m["state"] == "error", t1, 5, "the error")
        n_cmds = len(log.cmds)
        time.sleep(0.2)
        reply = call(client, keys.EXECUTOR_STOP)
        assert reply == {"ok": True, "was": "error", "state": "error"}
        time.sleep(0.5)
        assert len(log.cmds) == n_cmds, "no robot/cmd from a stop after an error"
        assert cell["executor"].state == "error"
        with pytest.raises(RemoteError) as e:
            call(client, keys.EXECUTOR_STOP, {"from_index": 0})
        assert e.value.code == "bad_request" and "no fields" in e.value.message
    finally:
        log.close()


@pytest.mark.slow
def test_what_the_run_changes_is_said_on_the_status_and_by_intap_run(cell):
    """Under a rotation limit of 0.15 rad/s the taught Move (which turns the tool at ~0.2 rad/s) is slowed:
    each such change is a warning on executor/status, in the executor's log and printed by `intap run` (a
    clamp was silent before)."""
    _idle(cell)
    ex: ExecutorService = cell["executor"]
    normal = ex.limits
    ex.limits = replace(normal, max_angular_speed=0.15)
    log = Traffic(cell["client"])
    try:
        proc = _intap(cell, "run", "--from", "3")
        out = proc.communicate(timeout=180)[0]
        assert proc.returncode == 0, out
        printed = [line.strip() for line in out.splitlines() if line.strip().startswith("warning:")]
        assert printed and printed[0].startswith("warning: skill 3 (Move): runs "), out
        assert "slower than taught" in printed[0] and "of the rotation limit 0.15 rad/s" in printed[0], printed
        assert len(printed) == len(set(printed)), "each warning is printed once"
        done = [m for _, m in log.status if m["state"] == "done"][-1]
        assert [f"warning: {w}" for w in done["warnings"]] == printed
        assert call(cell["client"], keys.service_health("executor"))["warnings"] == len(printed)
    finally:
        ex.limits = normal
        log.close()
    t0 = time.monotonic()
    log = Traffic(cell["client"])
    try:
        _run(cell, 3)
        _, done = log.first(lambda m: m["state"] in ("done", "error"), t0, 60, "the Press alone")
        assert "warnings" not in done, "a new run starts without the last one's warnings"
    finally:
        log.close()


@pytest.mark.slow
def test_inserted_skills_run_from_their_parameters(cell):
    """Issue 21: an inserted skill has no samples; with parameters it runs from them. After the taught graph: a
    Move 5 cm up (target), a wait (a Move with only a duration), a Press of 10 N down (in the air: the robot
    pushes, nothing pushes back); executed from the first inserted one, then undone."""
    _idle(cell)
    client = cell["client"]
    here = cell["sim"].runner.cell.tcp_pose()[:3]
    up = [float(here[0]), float(here[1]), float(here[2]) + 0.05]
    inserted = [{"label": "move", "params": {"target": up}}, {"label": "move", "params": {"duration": 1.5}},
                {"label": "press", "params": {"force": 10.0}}]
    for k, skill in enumerate(inserted):
        call(client, keys.edit("insert"), {"index": KEEP + k, "skill": skill})
    log = Traffic(client)
    try:
        t0 = time.monotonic()
        _run(cell, KEEP)
        _, done = log.first(lambda m: m["state"] in ("done", "error"), t0, 60, "the inserted skills")
        assert done["state"] == "done", done
        cmds = [m for _, m in log.cmds]
        assert np.linalg.norm(np.subtract(cmds[-1]["p"][:3], up)) < 0.02, "the Move went to its target"
        pushes = [m["wrench"][2] for m in cmds if m.get("wrench") and abs(m["wrench"][2]) > 1.0]
        assert pushes and min(pushes) == pytest.approx(-10.0, abs=0.5), "the Press pushed 10 N down"
        seen = {m["skill_index"] for _, m in log.status if m["state"] == "running"}
        assert seen == {KEEP, KEEP + 1, KEEP + 2}, seen
    finally:
        log.close()
        for _ in inserted:
            call(client, keys.edit("undo"))
    assert len(call(client, keys.GRAPH_CURRENT)["skills"]) == KEEP


def test_cell_stopping_stops_the_executor(cell):
    """Last: the simulator is stopped while the executor runs: its liveliness token goes, the robot holds at
    once (the stream's silence would stop it later)."""
    _run(cell)
    log: StatusLog = cell["status"]
    assert log.wait(lambda m: m["state"] == "running", timeout=10)
    cell["sim"].stop()
    err = log.wait(lambda m: m["state"] == "error", timeout=3)
    assert err is not None, log.got[-3:]
    assert err["message"].startswith("the robot stopped answering: the robot's liveliness token service/sim is "
                                     "absent (its service stopped or lost its link; the last robot/ft at robot "
                                     "time "), err["message"]
    assert "`intap status`" in err["message"] and "intap run --from 1" in err["message"]
    with pytest.raises(RemoteError) as e:
        _run(cell)
    assert e.value.code in ("no_robot", "service_missing")
    assert "service/sim is absent" in e.value.message or "sim missing" in e.value.message, e.value.message
