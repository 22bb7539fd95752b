"""A User Interaction is a hand-over (issue 21): the robot goes to where the skill began, holds softly (low
`stiffness`, no feed-forward wrench) and waits, saying so, until the person says done (the teach pedal, the
page's CONTINUE) or the timeout; the run then goes on from wherever the person left the robot.

The pure `Execution` against an ideal robot (the tool is where it is commanded, unless the test moves it);
then the live services over real Zenoh with the simulated cell, whose simulated person takes the hand
(`--takes-hand`): pushes the tool some centimetres and presses the teach pedal.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from services.executor.execution import HANDOVER_DRAG_M, Execution, Observation
from services.executor.learning import learn_parts, min_jerk, skill_kind
from services.executor.plan import HANDOVER_STIFFNESS, plan_graph, plan_handover, plan_reference
from services.executor.safety import Limits
from shared import keys, schema
from shared import skills as sk
from shared.recording import Recording

DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # tool pointing down
LIMITS = Limits()


def _pose(x: float, y: float, z: float) -> np.ndarray:
    return np.r_[x, y, z, DOWN]


def _move(index: int, a: np.ndarray, b: np.ndarray, duration: float = 1.0) -> tuple[int, str, Any]:
    t = np.linspace(0.0, duration, 51)
    pose = a + min_jerk(np.linspace(0.0, 1.0, len(t)))[:, None] * (b - a)
    return index, "move", plan_reference(index, "move", "motion", t, pose, None, LIMITS)


def _graph(start: np.ndarray) -> list[Any]:
    """Move 1 to the hand-over's start, the hand-over (skill 2, User Interaction), Move 3 away from there."""
    a, b, c = _pose(0.40, 0.0, 0.20), _pose(0.45, 0.05, 0.20), _pose(0.50, 0.0, 0.25)
    return plan_graph([_move(0, a, b), (1, "user", plan_handover(1, "user", b, LIMITS, 8.0)), _move(2, b, c)],
                      start, LIMITS)


class IdealRobot:
    """The tool is where the last command put it, or where the person holds it; robot time in 10 ms steps."""

    def __init__(self, pose: np.ndarray) -> None:
        self.t = 0.0
        self.pose = pose.copy()
        self.hand: np.ndarray | None = None  # (3,) where the person holds the tool
        self.force = np.zeros(3)

    def obs(self) -> Observation:
        p = self.pose.copy()
        if self.hand is not None:
            p[:3] = self.hand
        return Observation(self.t, p, self.force.copy(), -1, 1.0)

    def follow(self, cmd: dict[str, Any] | None) -> None:
        if cmd is not None:
            self.pose = np.r_[cmd["p"], cmd["q"]]
        self.t += 0.01


def _run_until(ex: Execution, robot: IdealRobot, cond, limit_s: float = 120.0) -> list[dict[str, Any]]:
    cmds = []
    end = robot.t + limit_s
    while not cond() and robot.t < end and not ex.finished:
        cmd = ex.update(robot.obs())
        cmds.append(cmd)
        robot.follow(cmd)
    return cmds


def test_a_user_interaction_is_a_handover_not_a_replayed_push():
    assert skill_kind(sk.USER) == "handover"
    assert all(skill_kind(s) == "contact" for s in sk.CONTACT_SKILLS if s != sk.USER)
    assert "holds softly" in sk.EXECUTION[sk.USER] and "pushes" not in sk.EXECUTION[sk.USER]
    # a User Interaction merged from two demonstrations is handed over once, where its first part began
    n = 40
    t = np.r_[np.linspace(0, 1.0, n), np.linspace(5.0, 6.0, n)]
    pose = np.tile(_pose(0.4, 0.0, 0.2), (2 * n, 1))
    pose[n:, 0] = 0.5
    rec = Recording(t, np.zeros((2 * n, 6)), t, pose, np.empty(0), np.empty((0, 2)))
    (part,) = learn_parts(sk.USER, rec)
    assert part.kind == "handover"
    from services.executor.plan import plan_skill
    plan = plan_skill(3, part, LIMITS)
    assert plan.kind == "handover" and plan.wrench is None and plan.gripper is None
    assert np.allclose(plan.pose[:, :3], [0.4, 0.0, 0.2], atol=2e-3), "held where the first part began"
    assert np.allclose(plan.stiffness, HANDOVER_STIFFNESS)


def test_the_robot_holds_softly_waits_and_goes_on_from_where_the_person_left_it():
    start = _pose(0.40, 0.0, 0.20)
    ex = Execution(_graph(start), LIMITS, handover_timeout_s=30.0)
    robot = IdealRobot(start)
    assert not ex.hand_back("the teach pedal"), "nothing waits yet: a pedal before the hand-over is no 'done'"
    _run_until(ex, robot, lambda: ex.waiting)
    assert ex.waiting and ex.state == "running"
    waiting = [e for e in ex.events if e["state"] == "waiting"]
    assert len(waiting) == 1 and waiting[0]["skill_index"] == 1 and waiting[0]["label"] == "user"
    assert waiting[0]["message"].startswith("skill 2 (User Interaction): the robot holds softly")
    assert "teach pedal or CONTINUE" in waiting[0]["message"]
    schema.validate(keys.EXECUTOR_STATUS, {"t": robot.t, **waiting[0]})
    held = _pose(0.45, 0.05, 0.20)
    # the person guides the tool 3 cm sideways and holds it there; the soft hold follows beyond HANDOVER_DRAG_M
    robot.force = np.array([-3.0, 0.0, 0.0])
    cmds, hands = [], []
    for i in range(300):
        robot.hand = held[:3] + np.array([0.03, 0.0, 0.0]) * min(1.0, i / 100)
        hands.append(robot.hand)
        cmd = ex.update(robot.obs())
        cmds.append(cmd)
        robot.follow(cmd)
    assert ex.waiting, "it waits however long the person needs (within the timeout)"
    for cmd, hand in zip(cmds, hands, strict=True):
        schema.validate(keys.ROBOT_CMD, cmd)
        assert cmd["stiffness"] == list(HANDOVER_STIFFNESS) and "wrench" not in cmd
        assert np.linalg.norm(np.array(cmd["p"]) - hand) <= HANDOVER_DRAG_M + 1e-9, "a soft pull at most"
    assert np.allclose(cmds[30]["p"], held[:3], atol=1e-9), "within HANDOVER_DRAG_M the hold stays where it began"
    assert np.allclose(cmds[-1]["p"], held[:3] + [0.02, 0.0, 0.0], atol=1e-6), "beyond it, it follows the hand"
    assert ex.hand_back("the teach pedal") and not ex.hand_back("CONTINUE"), "done is said once"
    here = robot.obs().pose
    robot.pose, robot.hand, robot.force = here.copy(), None, np.zeros(3)  # let go: it stays there
    after = _run_until(ex, robot, lambda: False)
    assert ex.state == "done", ex.message
    first = after[0]
    assert "stiffness" not in first, "the robot's own stiffness again once the person is done"
    assert np.linalg.norm(np.array(first["p"]) - here[:3]) < 0.011, "the next skill starts where the person left it"
    assert np.linalg.norm(np.array(first["p"]) - held[:3]) > 0.015, "not from where the hand-over held it"
    states = [(e["state"], e["skill_index"]) for e in ex.events]
    assert states[-3:] == [("waiting", 1), ("running", 2), ("done", 2)], states
    assert [s.kind for s in ex.spans if s.skill_index == 1][-1] == "handover"
    assert np.allclose(after[-1]["p"], [0.50, 0.0, 0.25], atol=2e-3), "and ends where the last skill ends"


def test_nobody_taking_the_handover_stops_the_run_at_the_timeout_holding_where_the_robot_is():
    start = _pose(0.40, 0.0, 0.20)
    ex = Execution(_graph(start), LIMITS, handover_timeout_s=5.0)
    robot = IdealRobot(start)
    _run_until(ex, robot, lambda: ex.waiting)
    began = robot.t
    robot.hand = np.array([0.45, 0.07, 0.20])  # the person moved it, then said nothing
    cmds = _run_until(ex, robot, lambda: False, limit_s=20.0)
    assert ex.state == "stopped" and ex.finished
    assert 5.0 <= robot.t - began <= 5.05, "stopped at the timeout, on the robot's clock"
    assert "nobody said the hand-over was done within 5 s" in ex.message
    assert "run from skill 3" in ex.message and "`intap run --from 3`" in ex.message
    last = cmds[-1]
    assert "stiffness" not in last and "wrench" not in last
    assert np.allclose(last["p"], robot.hand, atol=1e-9), "holds where the person left it, not pulled back"
    assert ex.events[-1]["state"] == "stopped" and not ex.hand_back("the teach pedal")


def test_stop_and_force_checks_stay_on_while_waiting():
    start = _pose(0.40, 0.0, 0.20)
    ex = Execution(_graph(start), LIMITS, handover_timeout_s=30.0)
    robot = IdealRobot(start)
    _run_until(ex, robot, lambda: ex.waiting)
    robot.hand = np.array([0.45, 0.05, 0.22])
    cmd = ex.stop(robot.obs())
    assert ex.state == "stopped"
    assert np.allclose(cmd["p"], robot.obs().pose[:3]), "a stop holds where the person left it"

    ex = Execution(_graph(start), LIMITS, handover_timeout_s=30.0)
    robot = IdealRobot(start)
    _run_until(ex, robot, lambda: ex.waiting)
    allowed = ex.current.allowed_force
    assert allowed == LIMITS.allowed_force(True, 8.0), "the person's push is allowed as a contact skill's"
    robot.force = np.array([0.0, 0.0, allowed + 1.0])
    ex.update(robot.obs())
    assert ex.state == "error" and "User Interaction" in ex.message and "exceeds the limit" in ex.message


# ---- the live services: executor, graph store and the simulated cell over real Zenoh ------------------------
SPEED = 2.0  # sim time per wall time (as tests/service/test_executor_service.py)
NAMESPACE = "intap/test-handover"


class Heard:
    """What a session hears on some keys, decoded, with the wall time it came."""

    def __init__(self, session: Any, *keys_: str) -> None:
        self.got: list[tuple[str, dict[str, Any]]] = []
        self.subs = [session.declare_subscriber(k, self._on(k)) for k in keys_]

    def _on(self, key: str) -> Any:
        return lambda s: self.got.append((key, schema.decode(key, s.payload.to_bytes())))

    def of(self, key: str) -> list[dict[str, Any]]:
        return [m for k, m in list(self.got) if k == key]

    def wait(self, key: str, cond, timeout: float) -> dict[str, Any] | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self.of(key):
                if cond(m):
                    return m
            time.sleep(0.02)
        return None


@pytest.fixture(scope="module")
def live(tmp_path_factory) -> Any:
    """Router, sim (its person takes the hand), graph store and executor; a stamping demonstration taught,
    cut to Move, Pick, Move, Press, and its second Move relabelled User Interaction (skill 3)."""
    import socket

    from services.executor.service import ExecutorService
    from services.graph_store.service import GraphStoreService, StoreSettings
    from services.sensor_sim.service import SimService
    from shared.service import call, hold_operator_token
    from shared.session import SessionSettings, open_session, router_settings
    from tests.conftest import serving

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    hub = open_session(router_settings([endpoint]))
    zs = SessionSettings(mode="client", connect=[endpoint], namespace=NAMESPACE)
    db = tmp_path_factory.mktemp("handover") / "graph.db"
    sim, store = SimService(zs, speed=SPEED, seed=0, takes_hand=True), GraphStoreService(zs, StoreSettings(db=db))
    executor = ExecutorService(zs)
    try:
        with serving(sim, store, executor), open_session(zs) as client, \
                hold_operator_token(client, "test-handover") as operator:
            time.sleep(0.3)
            reply = call(client, keys.SIM_TEACHER, {"scenario": "stamping", "seed": 3}, timeout=120)
            skills = [{"index": i, "id": f"t{i}", "label": t["label"], "t_start": t["t_start"], "t_end": t["t_end"],
                       "status": "final", "demo_id": reply["demo_id"]} for i, t in enumerate(reply["truth"])]
            client.put(keys.GRAPH_FINAL, schema.encode(keys.GRAPH_FINAL, {"demo_id": reply["demo_id"],
                                                                          "skills": skills}))
            end = time.monotonic() + 10
            while not call(client, keys.GRAPH_CURRENT)["skills"] and time.monotonic() < end:
                time.sleep(0.1)
            call(client, keys.edit("delete_from"), {"index": 4})
            call(client, keys.edit("relabel"), {"index": 2, "label": "user"})
            labels = [s["label"] for s in call(client, keys.GRAPH_CURRENT)["skills"]]
            assert labels == ["move", "pick", "user", "press"], labels
            heard = Heard(client, keys.EXECUTOR_STATUS, keys.ROBOT_CMD, keys.ROBOT_POSE, keys.ROBOT_FT,
                          keys.TEACH_PEDAL, keys.TEACH_STATE)
            yield {"sim": sim, "executor": executor, "client": client, "operator": operator, "heard": heard,
                   "call": call}
    finally:
        hub.close()


def _states(heard: Heard) -> list[tuple[str, int]]:
    out: list[tuple[str, int]] = []
    for m in heard.of(keys.EXECUTOR_STATUS):
        if not out or out[-1] != (m["state"], m["skill_index"]):
            out.append((m["state"], m["skill_index"]))
    return out


@pytest.mark.slow
def test_the_simulated_person_takes_the_hand_over_and_the_run_goes_on_to_the_end(live, record_property):
    heard, call = live["heard"], live["call"]
    heard.got.clear()
    reply = call(live["client"], keys.EXECUTOR_RUN, {"from_index": 0, "operator": live["operator"]}, timeout=10)
    assert reply["ok"] and reply["skills"] == 4
    waiting = heard.wait(keys.EXECUTOR_STATUS, lambda m: m["state"] == "waiting", timeout=60)
    assert waiting is not None, _states(heard)
    assert waiting["skill_index"] == 2 and waiting["label"] == "user"
    assert "skill 3 (User Interaction): the robot holds softly" in waiting["message"]
    pedal = heard.wait(keys.TEACH_PEDAL, lambda m: True, timeout=15)
    assert pedal is not None and pedal["pedal"] == "teach", "the simulated person pressed the teach pedal"
    done = heard.wait(keys.EXECUTOR_STATUS, lambda m: m["state"] in ("done", "error", "idle"), timeout=60)
    assert done is not None and done["state"] == "done", (done, _states(heard))
    assert _states(heard)[-4:] == [("running", 2), ("waiting", 2), ("running", 3), ("done", 3)], _states(heard)

    # the soft hold: every command between the waiting status and the pedal is soft, without push; it held where
    # the skill began until the person guided it away, and followed them beyond HANDOVER_DRAG_M
    got = list(heard.got)
    at_wait = next(i for i, (k, m) in enumerate(got) if k == keys.EXECUTOR_STATUS and m["state"] == "waiting")
    at_pedal = next(i for i, (k, _) in enumerate(got) if k == keys.TEACH_PEDAL)
    hold = [m for k, m in got[at_wait:at_pedal] if k == keys.ROBOT_CMD]
    assert len(hold) > 50, f"{len(hold)} commands while waiting (100 Hz for ~2 s of sim time)"
    assert all(m.get("stiffness") == list(HANDOVER_STIFFNESS) and "wrench" not in m for m in hold)
    began = np.array(hold[0]["p"])
    poses = [np.array(m["p"]) for k, m in got[at_wait:at_pedal] if k == keys.ROBOT_POSE]
    moved = float(np.linalg.norm(poses[-1] - began))
    record_property("handover_moved_cm", round(moved * 100, 1))
    assert 0.02 < moved < 0.15, f"the person moved the tool {moved * 100:.1f} cm"
    assert np.linalg.norm(np.array(hold[-1]["p"]) - poses[-1]) < HANDOVER_DRAG_M + 0.005, "the hold followed"
    # and the run went on from there: the first command after the pedal is where the tool was
    after = next(m for k, m in got[at_pedal:] if k == keys.ROBOT_CMD and "stiffness" not in m)
    assert np.linalg.norm(np.array(after["p"]) - poses[-1]) < 0.015, "the next skill starts where the person left it"
    assert np.linalg.norm(np.array(after["p"]) - began) > 0.015
    peak = max(float(np.linalg.norm(m["f"])) for m in heard.of(keys.ROBOT_FT) if m["t"] > pedal["t"])
    record_property("after_handover_peak_raw_n", round(peak, 1))
    # the pedal was the person's "done", not a new demonstration
    assert not any(m["recording"] for m in heard.of(keys.TEACH_STATE)) and not live["sim"].runner.recording
    assert live["sim"].counters["handover.pedal"] == 1 and live["sim"].counters["handover.taken"] == 1
    health = call(live["client"], keys.service_health("executor"))
    assert health["counters"].get("handover.pedal") == 1 and health["state"] == "done"
    p = live["sim"].runner.cell.tcp_pose()
    ink = live["sim"].runner.cell.layout.fixtures["ink_pad"]
    assert abs(p[0] - ink[0]) < 0.05 and abs(p[1] - ink[1]) < 0.05, "it ended at the ink pad's Press"


@pytest.mark.slow
def test_continue_says_done_for_a_page_and_is_refused_when_nothing_waits(live):
    from shared.service import RemoteError

    heard, call, client, op = live["heard"], live["call"], live["client"], live["operator"]
    with pytest.raises(RemoteError) as e:
        call(client, keys.EXECUTOR_CONTINUE, {"operator": op})
    assert e.value.code == "not_waiting" and "no hand-over waits" in e.value.message
    with pytest.raises(RemoteError) as e:
        call(client, keys.EXECUTOR_CONTINUE, {"operator": op, "now": True})
    assert e.value.code == "bad_request", "only exact fields, as executor/run"
    live["sim"].runner.takes_hand = False  # nobody at the robot: the page says done
    try:
        heard.got.clear()
        call(client, keys.EXECUTOR_RUN, {"from_index": 2, "operator": op}, timeout=10)
        assert heard.wait(keys.EXECUTOR_STATUS, lambda m: m["state"] == "waiting", timeout=60), _states(heard)
        time.sleep(0.5)
        assert _states(heard)[-1] == ("waiting", 2), "it waits for the person"
        with pytest.raises(RemoteError) as e:
            call(client, keys.EXECUTOR_CONTINUE, {"operator": "nobody-here"})
        assert e.value.code == "no_operator"
        assert call(client, keys.EXECUTOR_CONTINUE, {"operator": op})["ok"]
        done = heard.wait(keys.EXECUTOR_STATUS, lambda m: m["state"] in ("done", "error", "idle"), timeout=60)
        assert done is not None and done["state"] == "done", _states(heard)
        # nobody at all: the run stops at the timeout, saying so
        live["executor"].handover_timeout_s = 2.0
        heard.got.clear()
        call(client, keys.EXECUTOR_RUN, {"from_index": 2, "operator": op}, timeout=10)
        stopped = heard.wait(keys.EXECUTOR_STATUS, lambda m: m["state"] in ("done", "error", "idle"), timeout=60)
        assert stopped is not None and stopped["state"] == "idle", _states(heard)
        assert "nobody said the hand-over was done within 2 s" in stopped["message"]
        assert "run from skill 4" in stopped["message"]
    finally:
        live["sim"].runner.takes_hand = True
        live["executor"].handover_timeout_s = 60.0
