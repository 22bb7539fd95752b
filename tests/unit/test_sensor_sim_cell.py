"""The simulated cell's physics, on real MuJoCo: sensor weight at rest, a 15 N press, gripper status, bad commands."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sensor_sim import model as mdl
from services.sensor_sim.cell import Cell, quat_to_mat, tool_wrench
from services.sensor_sim.runner import CellRunner
from services.sensor_sim.teacher import Step, TeacherKnobs
from shared import keys
from shared import skills as sk
from shared.robot import CommandError, parse_cmd

G = 9.81


def _rest_reading(cell: Cell, seconds: float = 0.5) -> np.ndarray:
    return cell.step(round(seconds / mdl.TIMESTEP)).ft.mean(axis=0)


@pytest.mark.parametrize("tool", mdl.TOOLS, ids=lambda t: t.name)
def test_at_rest_the_sensor_reads_the_tool_weight_within_one_percent(tool: mdl.ToolSpec) -> None:
    cell = Cell(mdl.Layout(), tool, seed=3)
    cell.connect()
    ft = _rest_reading(cell)
    mass = cell.tool["mass"]
    assert mass > 0.5
    assert abs(np.linalg.norm(ft[:3]) - mass * G) < 0.01 * mass * G
    # the weight pulls down: along +z of the sensor frame, whose z points down the tool
    assert ft[2] > 0.99 * mass * G
    expected = tool_wrench(cell.tcp_pose()[3:], mass, np.array(cell.tool["com"]))
    assert np.allclose(ft, expected, atol=0.01 * mass * G)


def test_a_held_object_is_weighed_and_announced_as_part_of_the_tool() -> None:
    empty = Cell(mdl.Layout(objects={"stamp": (0.3, 0.2, 0.0)}), mdl.TOOLS[0], seed=1)
    empty.connect()
    holding = Cell(mdl.Layout(objects={"stamp": (0.3, 0.2, 0.0)}, held="stamp"), mdl.TOOLS[0], seed=1)
    holding.connect()
    extra = holding.tool["mass"] - empty.tool["mass"]
    assert extra == pytest.approx(mdl.OBJECTS["stamp"].mass, rel=1e-6)
    assert holding.tool["name"].endswith("+stamp")
    f = _rest_reading(holding)
    assert abs(np.linalg.norm(f[:3]) - holding.tool["mass"] * G) < 0.01 * holding.tool["mass"] * G


@pytest.mark.slow
def test_a_press_with_the_teacher_pushing_15_n_reads_15_n_along_the_normal() -> None:
    runner = CellRunner(seed=0)
    knobs = TeacherKnobs(tremor=0.0, energetic_start=0.0, hesitation=0.0, approach_angle=0.0, pause=0.3)
    runner.start_plan([Step(sk.PRESS, at=(0.42, 0.0), extra={"force": 15.0})], mdl.Layout(), seed=5, knobs=knobs,
                      teacher="dana")
    msgs = runner.run_demo()
    truth = [m for k, m in msgs if k == keys.SIM_TRUTH]
    assert [s["label"] for s in truth] == [sk.MOVE, sk.PRESS, sk.MOVE]
    press = truth[1]
    ft = np.array([[*m["f"], *m["tau"]] for k, m in msgs if k == keys.ROBOT_FT])
    t = np.array([m["t"] for k, m in msgs if k == keys.ROBOT_FT])
    pose_t = np.array([m["t"] for k, m in msgs if k == keys.ROBOT_POSE])
    q = np.array([m["q"] for k, m in msgs if k == keys.ROBOT_POSE])
    tool = [m for k, m in msgs if k == keys.ROBOT_TOOL][-1]
    # the steady middle of the press (after the ramp up, before the ramp down)
    mid = (t > press["t_start"] + 0.6) & (t < press["t_end"] - 0.5)
    assert mid.sum() > 100
    normal_force = []
    for i in np.flatnonzero(mid)[::10]:
        qi = q[min(np.searchsorted(pose_t, t[i]), len(q) - 1)]
        contact = ft[i] - tool_wrench(qi, tool["mass"], np.array(tool["com"]))
        r = quat_to_mat(qi / np.linalg.norm(qi))
        normal_force.append((r @ contact[:3])[2])  # base z = the table's normal
    assert np.mean(normal_force) == pytest.approx(15.0, rel=0.10)


def _until_settled(cell: Cell, limit: float = 2.0) -> list[int]:
    seen = []
    for _ in range(round(limit / 0.02)):
        cell.step(10)
        seen.append(cell.status)
        if cell.status != 0 and len(seen) > 3:
            break
    return seen


def test_gripper_status_is_decided_from_the_fingers() -> None:
    cell = Cell(mdl.Layout(objects={"block": (0.40, 0.0, 0.0)}), mdl.TOOLS[0], seed=0)
    cell.connect()
    down = np.array(mdl.DOWN_Q)
    assert (cell.status, cell.width) == (-1, 1.0)
    # closing in the air: moving, then empty and closed
    cell.set_gripper("close")
    seen = _until_settled(cell)
    assert 0 in seen and cell.status == -1 and cell.width < 0.02 and cell.held is None
    cell.set_gripper("open")
    seen = _until_settled(cell)
    assert 0 in seen and cell.status == -1 and cell.width > 0.98
    # around the block: moving, then holding, at the block's width
    for z in np.linspace(mdl.HOME_P[2], mdl.OBJECTS["block"].grasp_height, 100):
        cell.set_target(np.array([0.40, 0.0, z]), down)
        cell.step(10)
    cell.step(100)
    cell.set_gripper("close")
    seen = _until_settled(cell)
    assert 0 in seen and cell.status == 1 and cell.held == "block"
    assert cell.width == pytest.approx(2 * 0.015 / (2 * mdl.FINGER_TRAVEL), abs=0.03)
    for z in np.linspace(mdl.OBJECTS["block"].grasp_height, 0.15, 60):
        cell.set_target(np.array([0.40, 0.0, z]), down)
        cell.step(10)
    assert cell.object_pose("block")[2] > 0.1  # it came along
    cell.set_gripper("open")
    seen = _until_settled(cell)
    assert 0 in seen and cell.status == -1 and cell.held is None
    cell.step(500)
    assert cell.object_pose("block")[2] < 0.002  # dropped onto the table


@pytest.mark.parametrize("bad, why", [
    ({"t": 0.0, "p": [0.4, 0.0, math.nan], "q": [0, 1, 0, 0]}, "finite"),
    ({"t": 0.0, "p": [2.0, 0.0, 0.2], "q": [0, 1, 0, 0]}, "workspace"),
    ({"t": 0.0, "p": [0.4, 0.0, 0.2], "q": [0, 1, 0, 0], "gripper": "wiggle"}, "gripper"),
    ({"t": 0.0, "p": [0.4, 0.0, 0.2]}, "missing"),
    ({"t": 0.0, "p": [0.4, 0.0, 0.2], "q": [0, 0, 0, 0]}, "unit quaternion"),
    ({"t": 0.0, "p": [0.4, 0.0, 0.2], "q": [0, 1, 0, 0], "wrench": [0, 0, -900, 0, 0, 0]}, "feed-forward"),
    ({"t": 0.0, "p": [0.4, 0.0, 0.2], "q": [0, 1, 0, 0], "stiffness": [1, 1, 1, 1, 1, -1]}, "stiffness"),
    ("not a map", "map"),
])
def test_a_bad_robot_cmd_is_rejected_and_the_simulation_keeps_running(bad: object, why: str) -> None:
    runner = CellRunner(seed=0)
    before = runner.cell.read().pose.copy()
    with pytest.raises(CommandError, match=why):
        runner.apply_cmd(bad)  # type: ignore[arg-type]
    msgs = runner.step(50)
    assert any(k == keys.ROBOT_FT for k, _ in msgs)
    assert np.allclose(runner.cell.read().pose[:3], before[:3], atol=1e-3)


def test_a_good_robot_cmd_moves_the_tool_and_the_gripper() -> None:
    runner = CellRunner(seed=0)
    runner.apply_cmd({"t": runner.t, "p": [0.43, 0.02, 0.22], "q": [0.0, 1.0, 0.0, 0.0], "gripper": "close",
                      "stiffness": [1500, 1500, 1500, 40, 40, 40]})
    runner.step(1000)
    assert np.allclose(runner.cell.read().pose[:3], [0.43, 0.02, 0.22], atol=2e-3)
    assert runner.cell.status == -1 and runner.cell.width < 0.02
    assert parse_cmd({"t": 0.0, "p": [0.4, 0, 0.2], "q": [0, 1.05, 0, 0]}).q.tolist() == [0, 1, 0, 0]
