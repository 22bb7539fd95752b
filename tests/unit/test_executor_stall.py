"""Executor: a stall of the command loop (no update for a while, as on a loaded machine) must not make the
impedance target jump ahead along the plan; on the real MuJoCo cell the jump caused an inertial force spike
of ~28 N on the FT sensor (a 6 cm target step after a 0.22 s stall), which the 20 N stop sometimes caught.
Nor may it count as the robot's silence (`RobotPresence`, the watchdog): a stalled executor is not a robot
gone, while a robot whose stream stops or whose token goes still stops the run."""

from __future__ import annotations

import numpy as np
import pytest

from lab.offline import CONTROL_STEPS
from services.executor.execution import MAX_PLAN_STEP_S, MAX_TARGET_STEP_M, Execution, Observation, RobotState
from services.executor.learning import contact_force
from services.executor.plan import plan_graph, plan_reference
from services.executor.safety import Limits, RobotPresence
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


TICK = 0.01


def _presence(limit: float = 0.5) -> RobotPresence:
    p = RobotPresence(limit, 2 * TICK, keys.ROBOT_FT, "service/sim", token_alive=True)
    return p


def _stream(p: RobotPresence, t0: float, wall0: float, seconds: float) -> tuple[float, float]:
    """The robot streams (500 Hz, handled as they come) while the loop ticks every TICK; the times reached."""
    t, wall = t0, wall0
    for _ in range(round(seconds / TICK)):
        wall += TICK
        for _ in range(5):  # drained at the tick
            t += 0.002
            p.sample(t, wall)
        p.tick(wall)
        assert p.problem(wall) is None
    return t, wall


def test_a_stalled_executor_is_not_a_silent_robot():
    """This process descheduled for 1 s while the robot streams on: its samples wait in the queue (or are not
    even handed over yet on the first tick after the stall); the silence counted stays one capped tick."""
    p = _presence()
    t, wall = _stream(p, 0.0, 100.0, 0.5)
    wall += 1.0  # no tick, no sample handled for 1 s of wall time
    p.tick(wall)  # the first tick after the stall sees no sample yet (Zenoh's thread has not delivered them)
    assert p.problem(wall) is None and p.silence_s <= 2 * TICK
    for _ in range(500):  # then the burst of queued samples, with the robot's own times
        t += 0.002
        p.sample(t, wall)
    _stream(p, t, wall, 0.5)
    assert p.longest_silence_s <= 2 * TICK + 1e-9, "(the time since the latest sample was handled: 1 s)"


def test_a_robot_whose_stream_stops_is_gone_after_the_limit():
    p = _presence(limit=0.5)
    t, wall = _stream(p, 10.0, 0.0, 0.3)
    ticks = 0
    while p.problem(wall) is None:
        wall += TICK
        p.tick(wall)
        ticks += 1
    assert ticks == pytest.approx(0.5 / TICK, abs=1.5), "stopped after the limit, counted tick by tick"
    msg = p.problem(wall)
    assert msg.startswith("no new robot/ft for 0.5") and "executor's running time" in msg, msg
    assert f"the last robot/ft at robot time {t:.3f} s" in msg and "received 0.5" in msg, msg
    assert "the robot's liveliness token service/sim is present" in msg, msg


def test_a_loaded_executor_still_sees_a_stopped_stream():
    """Ticks every 50 ms (a loaded executor) while the stream is stopped: each counts at most two periods, so
    the silence still grows to the limit (in more wall time)."""
    p = _presence(limit=0.5)
    _, wall = _stream(p, 0.0, 0.0, 0.1)
    start = wall
    while p.problem(wall) is None:
        wall += 0.05
        p.tick(wall)
    assert 1.2 <= wall - start <= 1.4


def test_the_robot_token_going_is_at_once_and_a_repeated_sample_is_no_sign_of_life():
    p = _presence()
    t, wall = _stream(p, 5.0, 0.0, 0.1)
    p.token_alive = False
    msg = p.problem(wall)
    assert msg is not None and msg.startswith("the robot's liveliness token service/sim is absent"), msg
    p.token_alive = True
    for _ in range(60):  # the same sample again and again (a replay of an old one): its robot time stands still
        wall += TICK
        p.sample(t, wall)
        p.tick(wall)
    assert p.problem(wall) is not None and "no new robot/ft" in p.problem(wall)
    p.sample(t + 0.002, wall)
    assert p.problem(wall) is None
    fresh = _presence()
    assert fresh.problem(0.0) == "no robot/ft from the robot yet (the robot's liveliness token service/sim is present)"
