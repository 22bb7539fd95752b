"""Offline generation: one simulated demonstration as a `Recording`, from the same loop the live service runs.

`simulate(scenario, seed, knobs)` lets the simulated person demonstrate `scenario` and keeps what the
runner produced between the two presses of the teach pedal, so a generated recording is exactly what a
live recording of the simulator would be. `demo_messages` gives that span as contract messages (the live
path); `simulate` takes the robot streams as arrays from the same runner (`streams_as_arrays`), which
skips building one message per sample but not a single physics step. Deterministic per seed.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from services.sensor_sim.cell import CellConfig
from services.sensor_sim.runner import CellRunner, DemoInfo, Message
from services.sensor_sim.scenarios import SCENARIOS
from services.sensor_sim.scenarios import scenario as get_scenario
from services.sensor_sim.teacher import TeacherKnobs
from shared import keys
from shared.recording import Recording

__all__ = ["SCENARIOS", "simulate", "demo_messages"]


def cell_config(noise: float = 1.0) -> CellConfig:
    """The cell's configuration with the sensor noise and bias scaled by `noise` (0..5; 1: a good sensor)."""
    if not 0.0 <= noise <= 5.0:
        raise ValueError(f"noise must be in [0, 5], got {noise!r}")
    c = CellConfig()
    return dataclasses.replace(c, force_noise=c.force_noise * noise, torque_noise=c.torque_noise * noise,
                               force_bias=c.force_bias * noise, torque_bias=c.torque_bias * noise)


def _run(scenario: str, seed: int, knobs: TeacherKnobs | None, teacher: str | None,
         streams_as_arrays: bool, tool: str | None = None,
         noise: float = 1.0) -> tuple[CellRunner, list[Message], dict[str, Any]]:
    get_scenario(scenario)  # a clear error for an unknown name before any work
    runner = CellRunner(config=cell_config(noise), seed=seed, streams_as_arrays=streams_as_arrays)
    info = runner.start_demo(scenario, seed, knobs, teacher, tool)
    messages = runner.run_demo()
    pedals = [m["t"] for k, m in messages if k == keys.TEACH_PEDAL and m["pedal"] == "teach"]
    if len(pedals) < 2:
        raise RuntimeError(f"demonstration {info.demo_id} has no complete recording")
    t0, t1 = pedals[0], pedals[1]
    kept = [(key, m) for key, m in messages
            if key == keys.SIM_TRUTH or m.get("t") is None or t0 <= m["t"] <= t1]
    return runner, kept, {**_meta(info, t0, t1), "noise": noise}


def _meta(info: DemoInfo, t0: float, t1: float) -> dict[str, Any]:
    return {"scenario": info.scenario, "seed": info.seed, "demo_id": info.demo_id, "teacher": info.teacher,
            "knobs": info.knobs, "tool": info.tool, "layout": info.layout, "t_start": t0, "t_end": t1,
            "source": "sensor_sim"}


def demo_messages(scenario: str, seed: int = 0, knobs: TeacherKnobs | None = None, teacher: str | None = None,
                  tool: str | None = None, noise: float = 1.0) -> tuple[list[Message], dict[str, Any]]:
    """The messages of one demonstration's recorded span (teach pedal to teach pedal) and its meta."""
    _, messages, meta = _run(scenario, seed, knobs, teacher, False, tool, noise)
    return messages, meta


def simulate(scenario: str, seed: int = 0, knobs: TeacherKnobs | None = None, teacher: str | None = None,
             tool: str | None = None, noise: float = 1.0) -> Recording:
    """One simulated demonstration of `scenario` (see `SCENARIOS`) as a Recording with truth and meta.

    `tool` names the tool (default: drawn from the seed among `model.TOOLS`); `noise` scales the sensor's
    noise and bias (see `cell_config`).
    """
    runner, messages, meta = _run(scenario, seed, knobs, teacher, True, tool, noise)
    rec = Recording.from_messages(messages, meta=meta)
    for name, values in runner.streams.arrays(meta["t_start"], meta["t_end"]).items():
        setattr(rec, name, values)
    return rec
