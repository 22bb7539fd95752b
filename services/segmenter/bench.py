"""Benchmarks of the segmenter for `intap bench` (ARCHITECTURE.md section 8), on simulated demonstrations.

- `segmenter_offline`: the combined segmentation of a recording, scaled to a 60 s demonstration;
- `segmenter_online_p99_per_sample`: the online segmenter's cost per 50 Hz sample (all raw messages of 20 ms),
  p99;
- `segmenter_train`: training with grid search on a generated set of demonstrations, 2 jobs.
"""

from __future__ import annotations

import logging
import time
from functools import cache

import numpy as np

from services.segmenter.core import segment_recording
from services.segmenter.model import SegmentationModel
from services.segmenter.online import OnlineSegmenter
from services.segmenter.resample import DT
from services.segmenter.training import train_model
from shared.bench import Result
from shared.recording import Recording

log = logging.getLogger(__name__)

#: the training set of the benchmark: (scenario, demonstrations) with seeds from 0
TRAIN_SET = (("random", 10), ("thesis-sequence", 6), ("assembly", 4), ("stamping", 4))


@cache
def _demos() -> tuple[Recording, ...]:
    from services.sensor_sim.simulate import simulate
    out = []
    for scenario, n in TRAIN_SET:
        for seed in range(n):
            try:
                out.append(simulate(scenario, seed))
            except RuntimeError as e:  # a simulated demonstration that did not finish
                log.warning("skipping %s seed %d: %s", scenario, seed, e)
    return tuple(out)


@cache
def _trained() -> tuple[SegmentationModel, float]:
    demos = _demos()
    t = time.perf_counter()
    model = train_model(list(demos[:-1]), n_jobs=2)
    return model, time.perf_counter() - t


def bench_train() -> Result:
    _, seconds = _trained()
    n = len(_demos()) - 1
    return Result("segmenter_train", seconds, "s", "<= 120 s", seconds <= 120.0,
                  f"{n} demonstrations, grid search 3x3, 2 jobs")


def bench_offline() -> Result:
    model, _ = _trained()
    rec = _demos()[-1]
    times = []
    for _ in range(7):
        t = time.perf_counter()
        segment_recording(rec, model)
        times.append(time.perf_counter() - t)
    per_60s = min(times) / rec.duration * 60.0 * 1000.0
    return Result("segmenter_offline_per_60s", per_60s, "ms", "<= 60 ms", per_60s <= 60.0,
                  f"{rec.duration:.0f} s recording, {rec.duration / min(times):.0f}x real time (best of 7)")


def bench_online() -> Result:
    """Wall-clock time of all `push` calls of each 50 Hz sample's 20 ms of messages; the detail adds the
    same in the thread's CPU time, which time slices given to other processes on a loaded machine do not
    inflate (the value stays the wall-clock p99)."""
    model, _ = _trained()
    rec = _demos()[-1]
    online = OnlineSegmenter(model)
    wall: dict[int, float] = {}
    cpu: dict[int, float] = {}
    t0 = rec.t0
    for key, t, msg in rec.messages():
        start, start_cpu = time.perf_counter(), time.thread_time()
        online.push(key, msg, t)
        k = int((t - t0) / DT)
        wall[k] = wall.get(k, 0.0) + time.perf_counter() - start
        cpu[k] = cpu.get(k, 0.0) + time.thread_time() - start_cpu
    costs, cpu_costs = (np.array(list(x.values())) * 1000.0 for x in (wall, cpu))
    p99 = float(np.percentile(costs, 99))
    return Result("segmenter_online_p99_per_sample", p99, "ms", "<= 1 ms", p99 <= 1.0,
                  f"median {np.median(costs):.3f} ms, max {costs.max():.1f} ms over {len(costs)} samples; "
                  f"CPU time p99 {np.percentile(cpu_costs, 99):.3f} ms, max {cpu_costs.max():.1f} ms")


BENCHES = {"segmenter_train": bench_train, "segmenter_offline_per_60s": bench_offline,
           "segmenter_online_p99_per_sample": bench_online}
