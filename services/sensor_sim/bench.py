"""Benchmarks of the simulated cell for `intap bench`: headless simulation speed (target >= 20x real time)."""

from __future__ import annotations

import time

from services.sensor_sim.simulate import simulate
from shared.bench import Result

SCENARIOS = ("stamping", "assembly", "thesis-sequence", "random")


def sim_realtime_factor() -> Result:
    """Simulated seconds per wall second over one demonstration of each scenario (the dataset path)."""
    sim_s = wall_s = 0.0
    slowest = float("inf")
    for i, name in enumerate(SCENARIOS):
        t = time.perf_counter()
        rec = simulate(name, 100 + i)
        dt = time.perf_counter() - t
        sim_s += rec.duration
        wall_s += dt
        slowest = min(slowest, rec.duration / dt)
    factor = sim_s / wall_s
    return Result("sim headless speed", factor, "x real", ">= 20x", factor >= 20,
                  f"{sim_s:.0f} s simulated in {wall_s:.1f} s; slowest scenario {slowest:.0f}x")


BENCHES = {"sim_realtime_factor": sim_realtime_factor}
