"""The live estimator run over a recording (the same code the service runs, fed in time order), and the
simulated calibration motion as a recording: for the evaluation and the tests."""

from __future__ import annotations

from typing import Any

import numpy as np

from services.sensor_sim.runner import CellRunner
from services.sensor_sim.scenarios import CALIBRATE, SCENARIOS
from services.tool_estimator.core import LiveToolEstimator
from shared import keys
from shared.recording import Recording

#: robot time between two `update()` calls of a replay (the service ticks at 10 Hz)
REPLAY_STEP_S = 0.1


def replay(estimator: LiveToolEstimator, rec: Recording, calibrate_at: float | None = None,
           step_s: float = REPLAY_STEP_S) -> list[dict[str, Any]]:
    """Feed a recording's robot streams to `estimator` in time order, calling `update()` every `step_s`
    of robot time (and starting a calibration at `calibrate_at`), with the recording's `teach/state`s; the
    `robot/tool` messages it produced."""
    out: list[dict[str, Any]] = []
    ft_t, pose_t, grip_t = (np.asarray(a, float) for a in (rec.ft_t, rec.pose_t, rec.grip_t))
    states = sorted((float(t), bool(m["recording"])) for t, m in rec.states)
    i = j = k = n = 0
    t_end = max(ft_t[-1], pose_t[-1])
    for t in np.arange(min(ft_t[0], pose_t[0]) + step_s, t_end + 2 * step_s, step_s):
        if calibrate_at is not None and t >= calibrate_at and estimator.calibration is None:
            estimator.start_calibration()
        while n < len(states) and states[n][0] <= t:
            estimator.set_recording(states[n][1], states[n][0])
            n += 1
        while i < len(ft_t) and ft_t[i] <= t:
            estimator.push_ft(float(ft_t[i]), rec.ft[i, :3].tolist(), rec.ft[i, 3:].tolist())
            i += 1
        while j < len(pose_t) and pose_t[j] <= t:
            estimator.push_pose(float(pose_t[j]), rec.pose[j, :3].tolist(), rec.pose[j, 3:].tolist())
            j += 1
        while k < len(grip_t) and grip_t[k] <= t:
            estimator.push_gripper(float(grip_t[k]), float(rec.grip[k, 0]), int(rec.grip[k, 1]))
            k += 1
        out += estimator.update()
    return out


def simulate_calibration(seed: int = 0, tool: str | None = None) -> Recording:
    """The simulated person's calibration motion (`scenarios.CALIBRATE`, as `sim/teacher` runs it) with
    `tool` (default: drawn from the seed): the robot streams and the cell's announced tool."""
    runner = CellRunner(seed=seed, streams_as_arrays=True)
    rng = np.random.default_rng([seed, len(SCENARIOS)])
    layout, plan = CALIBRATE.build(rng)
    info = runner.start_plan(plan, layout, seed, None, None, CALIBRATE.name, rng, tool)
    t0 = runner.t
    messages = runner.run_demo()
    arrays = runner.streams.arrays(t0, runner.t)
    tools = [(float(m["t"]), m) for k, m in messages if k == keys.ROBOT_TOOL]
    rec = Recording(arrays["ft_t"], arrays["ft"], arrays["pose_t"], arrays["pose"], arrays["grip_t"],
                    arrays["grip"], tools=tools or [(t0, dict(runner.cell.tool))],
                    meta={"scenario": CALIBRATE.name, "seed": seed, "tool": info.tool, "demo_id": info.demo_id})
    return rec
