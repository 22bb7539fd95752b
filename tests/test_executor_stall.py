"""Executor: a stall of the command loop (no update for a while, as on a loaded machine) must not make the
impedance target jump ahead along the plan; on the real MuJoCo cell the jump caused an inertial force spike
of ~28 N on the FT sensor (a 6 cm target step after a 0.22 s stall), which the 20 N stop sometimes caught."""

from __future__ import annotations

import numpy as np
import pytest

from services.executor.execution import MAX_PLAN_STEP_S, MAX_TARGET_STEP_M, Execution, Observation, RobotState
from services.executor.learning import contact_force
from services.executor.offline import CONTROL_STEPS
from services.executor.plan import plan_graph, plan_reference
from services.executor.safety import Limits
from services.sensor_sim.runner import CellRunner
from shared import keys

STALL_S = 0.22  # robot time without a command, as measured in a failing `intap demo` run


def _descent(start: np.ndarray, depth: float, duration: float, limits: Limits):
    """A straight downward move at a steady ~depth/duration m/s (like the stamping demo's first Move)."""
    t = np.linspace(0.0, duration, 200)
    s = t / duration
    ramp = np.clip(s / 0.1, 0, 1) * np.clip((1 - s) / 0.1, 0, 1)  # short ramps at both ends
    v = ramp / ramp.sum()
    z = start[2] - depth * np.cumsum(v)
    pose = np.tile(start, (len(t), 1))
    pose[:, 2] = z
    return plan_reference(0, "move", "motion", t, pose, None, limits)


def _run(stall_at: float | None) -> tuple[Execution, np.ndarray, float]:
    """Execute the descent on the cell, the executor skipping `STALL_S` of robot time from plan time
    `stall_at`; the execution, the contact force norm of every FT sample, the largest target step (m)."""
    runner = CellRunner(seed=0)
    limits = Limits()
    start = runner.cell.tcp_pose()
    ex = Execution(plan_graph([(0, "move", _descent(start, 0.12, 0.5, limits))], start, limits), limits)
    state = RobotState()
    state.offer(keys.ROBOT_TOOL, {**runner.cell.tool, "t": runner.t})
    forces: list[float] = []

    def step(n: int) -> None:
        for key, msg in runner.step(n):
            state.offer(key, msg)
            if key == keys.ROBOT_FT and state.ready:
                q = state.pose[3:] / np.linalg.norm(state.pose[3:])
                forces.append(float(np.linalg.norm(contact_force(state.ft[None], q[None], state.tool)[0])))

    step(CONTROL_STEPS)
    t0, stalled, last, jump = runner.t, False, None, 0.0
    while not ex.finished:
        cmd = ex.update(state.observation())
        if cmd is not None:
            runner.apply_cmd(cmd)
            p = np.array(cmd["p"])
            jump = max(jump, 0.0 if last is None else float(np.linalg.norm(p - last)))
            last = p
        if stall_at is not None and not stalled and runner.t - t0 > stall_at:
            stalled = True
            step(round(STALL_S / 0.002))  # the robot goes on; no command is computed meanwhile
        step(CONTROL_STEPS)
    return ex, np.array(forces), jump


def test_plan_clock_advances_at_most_one_capped_step_per_update():
    limits = Limits()
    start = np.array([0.4, 0.0, 0.25, 0.0, 1.0, 0.0, 0.0])
    plan = _descent(start, 0.12, 1.0, limits)  # ~0.15 m/s: a capped step stays under MAX_TARGET_STEP_M
    ex = Execution([plan], limits)
    z = [ex.update(Observation(t, start, np.zeros(3), -1, 1.0))["p"][2] for t in (0.0, 0.01, 0.02, 0.02 + STALL_S)]
    assert z[2] == pytest.approx(plan.at(0.02)[0][2])
    # after the stall the plan goes on from where it was by one capped step, not by the stall's length
    assert z[3] == pytest.approx(plan.at(0.02 + MAX_PLAN_STEP_S)[0][2])
    assert z[3] > plan.at(0.02 + STALL_S)[0][2] + 0.02
    assert ex.stalls == 1 and ex.state == "running"
    # then it follows the robot's clock again
    z4 = ex.update(Observation(0.03 + STALL_S, start, np.zeros(3), -1, 1.0))["p"][2]
    assert z4 == pytest.approx(plan.at(0.03 + MAX_PLAN_STEP_S)[0][2])


def test_seldom_updates_slow_the_plan_instead_of_stepping_the_target_far():
    """Updates 40 ms of robot time apart (a simulation at 4x the wall clock) on a fast descent (~0.3 m/s peak):
    no command is further than MAX_TARGET_STEP_M from the previous one, and the plan still ends."""
    limits = Limits()
    start = np.array([0.4, 0.0, 0.25, 0.0, 1.0, 0.0, 0.0])
    plan = _descent(start, 0.12, 0.5, limits)
    ex = Execution([plan], limits)
    ps, t = [], 0.0
    while not ex.finished and t < 5.0:
        cmd = ex.update(Observation(t, start, np.zeros(3), -1, 1.0))
        ps.append(cmd["p"])
        t += 0.04
    steps = np.linalg.norm(np.diff(np.array(ps), axis=0), axis=1)
    assert ex.state == "done" and steps.max() <= MAX_TARGET_STEP_M * 1.02  # a straight-line estimate per step
    assert steps.max() > 0.9 * MAX_TARGET_STEP_M, "the cap was needed (0.3 m/s x 40 ms = 12 mm)"
    assert ps[-1][2] == pytest.approx(plan.pose[-1, 2])


def test_a_stalled_command_loop_does_not_jerk_the_robot_on_the_cell():
    ex, forces, jump = _run(stall_at=0.2)
    assert ex.state == "done", ex.message
    ref, ref_forces, ref_jump = _run(stall_at=None)
    assert ref.state == "done", ref.message
    # the target never moves further in one command than the plan covers in a capped step
    speed = 0.12 / 0.5 * 1.25  # peak speed of the descent with its ramps
    assert jump < speed * MAX_PLAN_STEP_S + 1e-3, f"target jumped {jump * 1000:.1f} mm after the stall"
    # the measured contact force stays far below the 20 N stop, as without the stall
    assert forces.max() < 8.0, f"contact force peaked at {forces.max():.1f} N after the stall"
    assert forces.max() < ref_forces.max() + 4.0
