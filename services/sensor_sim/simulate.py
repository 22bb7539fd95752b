"""Offline generation: one simulated demonstration as a `Recording`, from the same loop the live service runs.

`simulate(scenario, seed, knobs)` lets the simulated person demonstrate `scenario` and collects the
runner's messages between the two presses of the teach pedal into `Recording.from_messages`, so a
generated recording is exactly what a live recording of the simulator would be. Deterministic per seed.
"""

from __future__ import annotations

from services.sensor_sim.runner import CellRunner, Message
from services.sensor_sim.scenarios import SCENARIOS
from services.sensor_sim.scenarios import scenario as get_scenario
from services.sensor_sim.teacher import TeacherKnobs
from shared import keys
from shared.recording import Recording

__all__ = ["SCENARIOS", "simulate", "demo_messages"]


def demo_messages(scenario: str, seed: int = 0, knobs: TeacherKnobs | None = None,
                  teacher: str | None = None) -> tuple[list[Message], dict]:
    """The messages of one demonstration's recorded span (teach pedal to teach pedal) and its meta."""
    get_scenario(scenario)  # a clear error for an unknown name before any work
    runner = CellRunner(seed=seed)
    info = runner.start_demo(scenario, seed, knobs, teacher)
    messages = runner.run_demo()
    pedals = [m["t"] for k, m in messages if k == keys.TEACH_PEDAL and m["pedal"] == "teach"]
    if len(pedals) < 2:
        raise RuntimeError(f"demonstration {info.demo_id} has no complete recording")
    t0, t1 = pedals[0], pedals[1]
    kept: list[Message] = []
    for key, m in messages:
        t = m.get("t")
        if key == keys.SIM_TRUTH or t is None or t0 <= t <= t1:
            kept.append((key, m))
    meta = {"scenario": info.scenario, "seed": info.seed, "demo_id": info.demo_id, "teacher": info.teacher,
            "knobs": info.knobs, "tool": info.tool, "layout": info.layout, "t_start": t0, "t_end": t1,
            "source": "sensor_sim"}
    return kept, meta


def simulate(scenario: str, seed: int = 0, knobs: TeacherKnobs | None = None,
             teacher: str | None = None) -> Recording:
    """One simulated demonstration of `scenario` (see `SCENARIOS`) as a Recording with truth and meta."""
    messages, meta = demo_messages(scenario, seed, knobs, teacher)
    return Recording.from_messages(messages, meta=meta)
