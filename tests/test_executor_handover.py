"""A User Interaction is a hand-over (issue 21): the robot goes to where the skill began, holds softly (low
`stiffness`, no feed-forward wrench) and waits, saying so, until the person says done (the teach pedal, the
page's CONTINUE) or the timeout; the run then goes on from wherever the person left the robot.

The pure `Execution` against an ideal robot (the tool is where it is commanded, unless the test moves it);
then the live services over real Zenoh with the simulated cell, whose simulated person takes the hand
(`--takes-hand`): pushes the tool some centimetres and presses the teach pedal.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from services.executor.execution import Execution, Observation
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
    """The tool is where the last command put it, plus what the person pushed it by; robot time in 10 ms steps."""

    def __init__(self, pose: np.ndarray) -> None:
        self.t = 0.0
        self.pose = pose.copy()
        self.offset = np.zeros(3)  # where the person holds the tool, from the commanded target
        self.force = np.zeros(3)

    def obs(self) -> Observation:
        p = self.pose.copy()
        p[:3] += self.offset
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
    # the person pushes the tool 3 cm sideways and holds it there; the robot keeps its soft hold meanwhile
    robot.force = np.array([-6.0, 0.0, 0.0])
    cmds = []
    for _ in range(300):
        robot.offset = np.array([0.03, 0.0, 0.0]) * min(1.0, len(cmds) / 100)
        cmd = ex.update(robot.obs())
        cmds.append(cmd)
        robot.follow(cmd)
    assert ex.waiting, "it waits however long the person needs (within the timeout)"
    for cmd in cmds:
        schema.validate(keys.ROBOT_CMD, cmd)
        assert cmd["stiffness"] == list(HANDOVER_STIFFNESS) and "wrench" not in cmd
        assert np.allclose(cmd["p"], held[:3], atol=1e-6), "the soft hold stays where the skill began"
    assert ex.hand_back("the teach pedal") and not ex.hand_back("CONTINUE"), "done is said once"
    here = robot.obs().pose
    robot.pose, robot.offset, robot.force = here.copy(), np.zeros(3), np.zeros(3)  # let go: it stays there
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
    robot.offset = np.array([0.0, 0.02, 0.0])  # the person moved it, then said nothing
    cmds = _run_until(ex, robot, lambda: False, limit_s=20.0)
    assert ex.state == "stopped" and ex.finished
    assert 5.0 <= robot.t - began <= 5.05, "stopped at the timeout, on the robot's clock"
    assert "nobody said the hand-over was done within 5 s" in ex.message
    assert "run from skill 3" in ex.message and "`intap run --from 3`" in ex.message
    last = cmds[-1]
    assert "stiffness" not in last and "wrench" not in last
    assert np.allclose(last["p"], [0.45, 0.07, 0.20], atol=1e-9), "holds where the person left it, not pulled back"
    assert ex.events[-1]["state"] == "stopped" and not ex.hand_back("the teach pedal")


def test_stop_and_force_checks_stay_on_while_waiting():
    start = _pose(0.40, 0.0, 0.20)
    ex = Execution(_graph(start), LIMITS, handover_timeout_s=30.0)
    robot = IdealRobot(start)
    _run_until(ex, robot, lambda: ex.waiting)
    robot.offset = np.array([0.0, 0.0, 0.02])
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
