"""Skills run from their parameters (issue 21, services/executor/parametric.py): pure plans, checked against
what each parameter means. The live run of inserted skills on the MuJoCo cell is in test_executor_service."""

from __future__ import annotations

import numpy as np
import pytest

from services.executor.learning import LearningError
from services.executor.parametric import ParametricSkill, with_parameters
from services.executor.plan import plan_graph
from services.executor.safety import Limits, SafetyError

HERE = np.array([0.4, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0])


def test_a_move_goes_to_its_target_and_a_bare_duration_waits():
    limits = Limits()
    move = ParametricSkill(0, "move", {"target": (0.45, 0.1, 0.25)}).plan(HERE, limits)
    assert np.allclose(move.pose[0], HERE) and np.allclose(move.pose[-1, :3], [0.45, 0.1, 0.25])
    assert move.wrench is None and move.kind == "motion"
    wait = ParametricSkill(1, "move", {"duration": 2.0}).plan(HERE, limits)
    assert wait.duration == pytest.approx(2.0) and np.ptp(wait.pose, axis=0).max() == 0.0
    place = ParametricSkill(2, "place", {"target": (0.4, 0.0, 0.2)}).plan(HERE, limits)
    assert place.gripper == "open", "a gripper skill commands its gripper"


def test_a_press_pushes_its_force_along_its_direction_rising_and_falling():
    press = ParametricSkill(0, "press", {"force": 12.0, "direction": (1.0, 0.0, 0.0), "duration": 2.0}).plan(
        HERE, Limits())
    push = press.wrench[:, :3]
    peak = np.linalg.norm(push, axis=1).max()
    assert peak == pytest.approx(12.0, rel=0.02) and np.allclose(push[np.argmax(push[:, 0])], [12.0, 0, 0], atol=0.3)
    assert np.linalg.norm(push[0]) < 0.5 and np.linalg.norm(push[-1]) < 0.5, "the push rises and falls"


def test_a_user_interaction_hands_over_with_its_timeout_and_a_slide_needs_a_demonstration():
    user = ParametricSkill(0, "user", {"timeout": 20.0}).plan(HERE, Limits())
    assert user.kind == "handover" and user.wait_s == 20.0 and np.allclose(user.pose[0], HERE)
    with pytest.raises(LearningError, match="needs the path a person showed"):
        ParametricSkill(1, "slide", {"force": 5.0}).plan(HERE, Limits())


def test_inserted_skills_chain_from_where_the_robot_will_be_and_limits_refuse_unsafe_targets():
    limits = Limits()
    first = ParametricSkill(0, "move", {"target": (0.45, 0.05, 0.3)})
    second = ParametricSkill(1, "press", {"force": 8.0})  # where the first one ends
    plans = plan_graph([(0, "move", lambda h: first.plan(h, limits)), (1, "press", lambda h: second.plan(h, limits))],
                       HERE, limits)
    press = [p for p in plans if p.label == "press" and p.kind == "contact"][0]
    assert np.allclose(press.pose[0, :3], [0.45, 0.05, 0.3], atol=1e-6)
    far = ParametricSkill(0, "move", {"target": (1.9, 0.0, 0.3)})
    with pytest.raises(SafetyError, match="skill 1 \\(Move\\)"):
        plan_graph([(0, "move", lambda h: far.plan(h, limits))], HERE, limits)


def test_parameters_reshape_a_learned_plan():
    limits = Limits()
    learned = ParametricSkill(0, "press", {"force": 10.0, "duration": 2.0}).plan(HERE, limits)
    stronger = with_parameters(learned, {"force": 20.0, "target": (0.4, 0.0, 0.28)}, time_scale=1.5)
    f0, f1 = (np.linalg.norm(p.wrench[:, :3], axis=1) for p in (learned, stronger))
    assert f1[f0 > 1].mean() == pytest.approx(20.0, rel=1e-6) and f1.max() > f0.max()
    assert np.allclose(stronger.pose[-1, :3], [0.4, 0.0, 0.28]) and np.allclose(stronger.pose[0], learned.pose[0])
    assert stronger.duration == pytest.approx(1.5 * learned.duration)
