"""Executor: what it sends looks like a clean demonstration of the taught skills. References start and end where
the demonstrations did, a contact's push never steps (through transitions, at the ends of contact spans), the
targets lead the tool by its impedance lag, a force spike between two ticks stops the robot, and a stop holds
the last target instead of pulling the tool back to an older measured pose."""

from __future__ import annotations

import numpy as np
import pytest

from services.executor.execution import Execution, Observation, RobotState
from services.executor.learning import Demo, learn_skill, min_jerk
from services.executor.plan import EASE_S, RATE_HZ, TRACK_OMEGA, lead_targets, plan_graph, plan_reference
from services.executor.safety import Limits
from services.sensor_sim.runner import CellRunner
from shared import keys

DOWN = np.array([0.0, 1.0, 0.0, 0.0])


def _demo(t: np.ndarray, xyz: np.ndarray, force: np.ndarray | None = None) -> Demo:
    n = len(t)
    pose = np.column_stack([xyz, np.tile(DOWN, (n, 1))])
    return Demo(t, pose, np.zeros((n, 3)) if force is None else force, np.full(n, -1))


def _line(p0: np.ndarray, p1: np.ndarray, duration: float, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0.0, duration, n)
    return t, p0 + min_jerk(t / duration)[:, None] * (p1 - p0)


def test_the_reference_starts_and_ends_where_the_demonstrations_did():
    """A Move that starts with a quick lift off a surface (as after a Press): the regression alone smooths the
    lift and starts below the surface; the anchored reference starts and ends on the demonstrated poses."""
    t = np.linspace(0.0, 4.0, 201)
    s = t / t[-1]
    lift = 0.045 + 0.08 * min_jerk(s / 0.08)  # off the surface within 0.3 s, then a long travel
    xyz = np.column_stack([0.44 + 0.2 * min_jerk(s), 0.1 * min_jerk(s), lift])
    skill = learn_skill("move", [_demo(t, xyz)])
    raw = skill.models["pos"].predict(np.array([0.0, 1.0]))
    pose, _ = skill.reference(np.array([0.0, 0.5, 1.0]))
    assert abs(pose[0, 2] - xyz[0, 2]) < 2e-4 and np.abs(pose[2, :3] - xyz[-1]).max() < 2e-4
    mid = np.interp(0.5, s, xyz[:, 0])
    assert abs(pose[1, 0] - mid) < 3e-3, "the middle still follows the regression"
    # (the regression without the anchor is what the anchor corrects; it must have needed correcting)
    assert np.abs(raw[0] - xyz[0]).max() > 5e-4


def _contact(index: int, label: str, xyz0: np.ndarray, xyz1: np.ndarray, push: float, lim: Limits,
             end_push: float | None = None):
    t, xyz = _line(xyz0, xyz1, 1.0, 101)
    f = np.zeros((len(t), 3))
    f[:, 2] = np.linspace(push, push if end_push is None else end_push, len(t))
    pose = np.column_stack([xyz, np.tile(DOWN, (len(t), 1))])
    return index, label, plan_reference(index, label, "contact", t, pose, f, lim, float(f[:, 2].max()))


def _motion(index: int, xyz0: np.ndarray, xyz1: np.ndarray, lim: Limits):
    t, xyz = _line(xyz0, xyz1, 1.0, 101)
    pose = np.column_stack([xyz, np.tile(DOWN, (len(t), 1))])
    return index, "move", plan_reference(index, "move", "motion", t, pose, None, lim)


def _stream(plans) -> np.ndarray:
    """The feed-forward force along z of every target in the order they are sent (0 where none)."""
    return np.concatenate([np.zeros(len(p.t)) if p.wrench is None else p.wrench[:, 2] for p in plans])


def test_the_push_goes_on_through_a_transition_between_two_contact_skills():
    """Press then Slide without breaking contact, their ends 2 mm apart: the transition pushes too."""
    lim = Limits()
    a = np.array([0.45, 0.0, 0.05])
    press = _contact(0, "press", a, a, 12.0, lim)
    slide = _contact(1, "slide", a + [0.002, 0, 0], a + [0.04, 0, 0], 10.0, lim)
    plans = plan_graph([press, slide], np.r_[a, DOWN], lim)
    kinds = [p.kind for p in plans]
    assert kinds == ["contact", "transition", "contact"]
    through = -np.concatenate([plans[0].wrench[-1:, 2], plans[1].wrench[:, 2], plans[2].wrench[:1, 2]])
    assert through.min() > 9.5, "the push never drops between the two skills"
    assert through[0] == pytest.approx(12.0) and through[-1] == pytest.approx(10.0)
    push = -_stream(plans)
    assert push[0] == pytest.approx(0.0) and push[-1] == pytest.approx(0.0), "eased in and out at the far ends"
    assert plans[1].allowed_force >= min(plans[0].allowed_force, plans[2].allowed_force)


def test_a_contact_span_cut_while_pushing_eases_its_push_in_and_out():
    """A Press whose span starts and ends at 8 N (the segmenter cut it while the person pushed), between two
    Moves: the push rises from and falls to nothing over EASE_S at the end poses, never in one step."""
    lim = Limits()
    above, on = np.array([0.45, 0.0, 0.08]), np.array([0.45, 0.0, 0.05])
    plans = plan_graph([_motion(0, above, on, lim), _contact(1, "press", on, on, 8.0, lim),
                        _motion(2, on, above, lim)], np.r_[above, DOWN], lim)
    press = next(p for p in plans if p.kind == "contact")
    assert press.wrench[0, 2] == pytest.approx(0.0) and press.wrench[-1, 2] == pytest.approx(0.0)
    assert press.duration == pytest.approx(1.0 + 2 * EASE_S, abs=0.02)
    steps = np.abs(np.diff(_stream(plans)))
    assert steps.max() < 8.0 * 1.875 / (EASE_S * RATE_HZ) + 0.2, "the largest change per target is a smooth ramp's"
    still = press.pose[: int(EASE_S * RATE_HZ)]
    assert np.abs(still - press.pose[0]).max() < 1e-9, "the push eases in where the skill starts"


def test_targets_lead_a_moving_tool_by_its_impedance_lag_on_the_cell():
    """A 10 cm move on the real cell: without the lead the tool trails the reference by ~2/w of its speed;
    with it the tool follows the reference within about a millimetre (16 mm without)."""
    lim = Limits()

    def worst_lag(lead: bool) -> float:
        runner = CellRunner(seed=1)  # the default gripper
        start = runner.cell.tcp_pose()
        t, xyz = _line(start[:3], start[:3] + [0.1, 0.0, 0.0], 1.0, 101)
        pose = np.column_stack([xyz, np.tile(start[3:], (len(t), 1))])
        plan = plan_reference(0, "move", "motion", t, pose, None, lim)
        sent = lead_targets(plan) if lead else plan
        worst = 0.0
        for i in range(len(plan.t)):
            runner.apply_cmd({"t": runner.t, "p": sent.pose[i, :3].tolist(), "q": sent.pose[i, 3:].tolist()})
            runner.step(5)
            if i + 1 < len(plan.t):
                worst = max(worst, float(np.linalg.norm(runner.cell.tcp_pose()[:3] - plan.pose[i + 1, :3])))
        return worst

    peak_speed = 0.1 * 1.875
    assert worst_lag(False) > 0.6 * 2 / TRACK_OMEGA * peak_speed
    assert worst_lag(True) < 1.5e-3


def test_a_force_spike_between_two_ticks_stops_the_robot():
    state = RobotState()
    state.offer(keys.ROBOT_TOOL, {"mass": 0.0, "com": [0.0, 0.0, 0.0], "t": 0.0})
    state.offer(keys.ROBOT_POSE, {"t": 0.0, "p": [0.4, 0.0, 0.2], "q": DOWN.tolist()})
    for i, fz in enumerate([0.1, 0.2, 25.0, 0.3, 0.1]):  # five 500 Hz readings in one 100 Hz tick
        state.offer(keys.ROBOT_FT, {"t": 0.002 * i, "f": [0.0, 0.0, fz], "tau": [0.0, 0.0, 0.0]})
    obs = state.observation()
    assert np.linalg.norm(obs.force) < 1.0 and obs.peak == pytest.approx(25.0, abs=0.01)
    lim = Limits()
    _, _, plan = _motion(0, np.array([0.4, 0.0, 0.2]), np.array([0.45, 0.0, 0.2]), lim)
    ex = Execution([plan], lim)
    cmd = ex.update(obs)
    assert ex.state == "error" and "25.0 N" in ex.message
    assert cmd["p"] == pytest.approx([0.4, 0.0, 0.2]), "a force stop holds where the robot is measured"
    assert state.observation().peak < 1.0, "each reading is checked once"


def test_a_stop_holds_the_last_target_not_an_older_measured_pose():
    lim = Limits()
    _, _, plan = _motion(0, np.array([0.3, 0.0, 0.2]), np.array([0.5, 0.0, 0.2]), lim)
    ex = Execution([plan], lim)
    stale = np.r_[0.3, 0.0, 0.2, DOWN]  # the robot as last measured, behind its target
    last = None
    for k in range(50):
        last = ex.update(Observation(0.01 * k, stale, np.zeros(3), -1, 1.0))
    cmd = ex.stop(Observation(0.5, stale, np.zeros(3), -1, 1.0))
    assert ex.state == "stopped" and "wrench" not in cmd
    assert cmd["p"] == pytest.approx(last["p"]) and cmd["p"][0] > 0.35
