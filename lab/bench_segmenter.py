"""Benchmarks of the segmenter for `intap bench` (ARCHITECTURE.md section 8), on simulated demonstrations.

- `segmenter_offline`: the combined segmentation of a recording, scaled to a 60 s demonstration;
- `segmenter_online_p99_per_sample`: the online segmenter's cost per 50 Hz sample (all raw messages of 20 ms),
  p99;
- `segmenter_train`: training with grid search on a generated set of demonstrations, 2 jobs;
- `offline_end_to_end`: `intap segment FILE --json` run from outside (its own process, the packaged model) on
  10 minutes of a simulated stamping demonstration tiled end to end, from MCAP and from CSV; start-up (the
  same command on a 2-second file) reported apart and taken off;
- `offline_scaling` (optional, `intap bench --only offline_scaling`: writing the hour's files takes minutes):
  reading (MCAP, CSV) and the segmentation compute (`segment_recording`, packaged model) of 60 s, 10 min
  and 1 h of the same tiled demonstration, each as times real time, and how linear the compute is.

Each detail gives the load average while it ran: the machine is shared (2 cores), and wall-clock figures
under load are slower than the same code on an idle machine.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import cache
from pathlib import Path

import numpy as np

from services.segmenter.core import segment_recording
from services.segmenter.model import SegmentationModel
from services.segmenter.online import OnlineSegmenter
from services.segmenter.training import train_model
from shared.bench import Result
from shared.grid import DT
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


#: ARCHITECTURE.md section 8: the offline combined segmentation's compute, and file to skills from outside
COMPUTE_TARGET_X = 2000.0
END_TO_END_TARGET_X = 1000.0
SCALING_SECONDS = (60.0, 600.0, 3600.0)


@cache
def _stamping() -> Recording:
    from services.sensor_sim.simulate import simulate
    return simulate("stamping", 11)


def tiled(rec: Recording, seconds: float) -> Recording:
    """`rec`'s robot streams repeated end to end (times shifted to start at 0) for `seconds`: a long
    demonstration of the same task, for measuring how the offline path scales (its tools from the start)."""
    span = rec.t1 - rec.t0 + 0.002
    k = max(1, int(np.ceil(seconds / span)))

    def tile(t: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ts = np.concatenate([np.round(t - rec.t0 + i * span, 6) for i in range(k)])
        keep = ts < seconds
        return ts[keep], np.concatenate([a] * k)[keep]

    (ft_t, ft), (pose_t, pose), (grip_t, grip) = (tile(rec.ft_t, rec.ft), tile(rec.pose_t, rec.pose),
                                                  tile(rec.grip_t, rec.grip))
    return Recording(ft_t=ft_t, ft=ft, pose_t=pose_t, pose=pose, grip_t=grip_t, grip=grip,
                     tools=[(0.0, tool) for _, tool in rec.tools[:1]], meta={"source": "bench", "tiled": seconds})


def _load() -> str:
    return "load average " + "/".join(f"{x:.1f}" for x in os.getloadavg())


def _intap_cmd() -> list[str]:
    """The `intap` command of this environment, run as a user would (its entry point in a process of its own)."""
    script = Path(sys.executable).with_name("intap")
    if script.is_file():
        return [str(script)]
    from cli.system import SERVICE_CMD
    return list(SERVICE_CMD)


def _segment_from_outside(path: Path, runs: int = 3) -> tuple[float, int]:
    """Best wall time of `intap segment FILE --json` in its own process over `runs`, and its skill count."""
    best, skills = float("inf"), 0
    for _ in range(runs):
        start = time.perf_counter()
        out = subprocess.run([*_intap_cmd(), "segment", str(path), "--json"], capture_output=True, text=True,
                             check=True, timeout=600)
        best = min(best, time.perf_counter() - start)
        skills = len(json.loads(out.stdout)["skills"])
    return best, skills


def bench_end_to_end(seconds: float = 600.0) -> Result:
    """File to skills from outside: `intap segment FILE --json` on `seconds` of the tiled demonstration, MCAP
    and CSV, less the start-up (the same on a 2-second file); the value is the slower format's."""
    from shared.recording_files import write_recording

    rec, short = tiled(_stamping(), seconds), tiled(_stamping(), 2.0)
    figures: dict[str, tuple[float, float, int]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for suffix in ("mcap", "csv"):
            long_path, short_path = Path(tmp) / f"long.{suffix}", Path(tmp) / f"short.{suffix}"
            write_recording(rec, long_path)
            write_recording(short, short_path)
            startup, _ = _segment_from_outside(short_path)
            took, skills = _segment_from_outside(long_path)
            figures[suffix] = (took, startup, skills)
    rates = {k: seconds / max(took - startup, 1e-9) for k, (took, startup, _) in figures.items()}
    x = min(rates.values())
    detail = "; ".join(f"{k.upper()} {rates[k]:.0f}x ({took:.2f} s, start-up {startup:.2f} s, {skills} skills)"
                       for k, (took, startup, skills) in figures.items())
    return Result("offline_end_to_end", x, "x real", f">= {END_TO_END_TARGET_X:g}x", x >= END_TO_END_TARGET_X,
                  f"intap segment FILE --json, {seconds / 60:g} min tiled stamping demonstration: {detail}; "
                  f"{_load()}")


def bench_scaling() -> Result:
    """Read (MCAP, CSV) and segmentation compute at 60 s, 10 min and 1 h; the value is the compute's slowest
    times real time; linear when the hour's cost per second is within 1.5x of the minute's."""
    from services.segmenter.cli import DEFAULT_MODEL
    from services.segmenter.model import load_model
    from shared.recording_files import read_recording, write_recording

    model = load_model(DEFAULT_MODEL)
    rows: list[str] = []
    compute: dict[float, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for seconds in SCALING_SECONDS:
            rec = tiled(_stamping(), seconds)
            read: dict[str, float] = {}
            for suffix in ("mcap", "csv"):
                path = Path(tmp) / f"r.{suffix}"
                write_recording(rec, path)
                read[suffix] = _best(lambda p=path: read_recording(p), 2)
                path.unlink()
            took = _best(lambda r=rec: segment_recording(r, model), 2)
            compute[seconds] = took
            rows.append(f"{seconds / 60:g} min: read MCAP {seconds / read['mcap']:.0f}x, CSV "
                        f"{seconds / read['csv']:.0f}x, segment {seconds / took:.0f}x ({took:.2f} s)")
    x = min(s / t for s, t in compute.items())
    per_s = [compute[s] / s for s in SCALING_SECONDS]
    linear = per_s[-1] <= 1.5 * per_s[0]
    return Result("offline_scaling", x, "x real", f">= {COMPUTE_TARGET_X:g}x, linear",
                  x >= COMPUTE_TARGET_X and linear,
                  "; ".join(rows) + f"; cost per second 1 h / 60 s = {per_s[-1] / per_s[0]:.2f}; {_load()}")


def _best(fn: Callable[[], object], runs: int) -> float:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


BENCHES = {"segmenter_train": bench_train, "segmenter_offline_per_60s": bench_offline,
           "segmenter_online_p99_per_sample": bench_online, "offline_end_to_end": bench_end_to_end}
#: heavy benchmarks run only when named with `intap bench --only`
OPTIONAL_BENCHES = {"offline_scaling": bench_scaling}
