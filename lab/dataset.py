"""`intap dataset generate`: a training set of simulated demonstrations (`demo_XXXX.mcap` plus
`dataset.json`) with `generate_dataset`, reproducible from its seed whatever the number of worker processes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import multiprocessing
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from shared.cli import CliError
from shared.recording_files import write_mcap
from shared.skills import DISPLAY_NAMES, SKILLS

log = logging.getLogger(__name__)


def add_commands(sub: argparse._SubParsersAction) -> None:
    _add_dataset_command(sub)


# ------------------------------------------------------------------------------------------- dataset

#: the default mix: mostly random sequences (they cover every skill), plus each task scenario
RANDOM_SHARE = 0.75
#: demonstrations of the default data set: about 100 examples of the rarest skills (Contour, Open Gripper)
DEFAULT_DEMOS = 130
#: the teacher knobs (fields of `TeacherKnobs`, which enforces the ranges) and their help; listed here so
#: that building the `intap` parser does not import the simulator
KNOB_HELP: dict[str, str] = {
    "speed": "scale of free-motion speed, 0.4..2.0",
    "force": "scale of contact forces, 0.5..2.0 (1.0: Press 10..20 N, Slide 6..14 N)",
    "tremor": "scale of the 1-3 Hz hand tremor, 0..3",
    "hesitation": "probability that a move pauses midway, 0..1",
    "approach_angle": "std of the tool tilt in degrees, 0..20",
    "forceful_setdown": "probability that a set-down is pushed into the table (a surplus Press), 0..1",
    "energetic_start": "probability that a contact skill starts fast, with an overshoot, 0..1",
    "duration": "scale of how long contact skills last, 0.5..2.0",
    "pause": "scale of the pauses between skills, 0..3",
}


def _add_dataset_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="training data sets of simulated demonstrations")
    dsub = p.add_subparsers(dest="dataset_command", metavar="ACTION", parser_class=type(p))
    g = dsub.add_parser("generate", help="simulate N demonstrations into DIR (MCAP files + dataset.json)",
                        description="Simulate demonstrations, reproducibly from --seed. Without --scenario: "
                        f"{RANDOM_SHARE:.0%} random sequences, the rest shared by the task scenarios; each "
                        "demonstration by one of several simulated teachers. Teacher knobs given here "
                        "override the teachers' own values.")
    g.add_argument("--out", required=True, type=Path, help="output folder (created if needed)")
    g.add_argument("--demos", type=int, default=DEFAULT_DEMOS,
                   help="number of demonstrations (default %(default)s: ~100 examples of every skill)")
    g.add_argument("--seed", type=int, default=0, help="base seed (default %(default)s)")
    g.add_argument("--scenario", action="append", metavar="NAME",
                   help="only this scenario, repeatable for an even mix (default: the mix above)")
    g.add_argument("--teacher", help="one simulated teacher for all (default: the teachers in turn)")
    knobs = g.add_argument_group("teacher knobs (default: each teacher's own)")
    for name, text in KNOB_HELP.items():
        knobs.add_argument(f"--{name.replace('_', '-')}", dest=f"knob_{name}", type=float, metavar="X",
                           help=text)
    g.add_argument("--tool", help="one tool for all demonstrations (default: drawn per demonstration among "
                   "the training tools); also the unseen 'gripper+tool-changer'")
    g.add_argument("--noise", type=float, default=1.0,
                   help="scale of the sensor's noise and bias, 0..5 (default %(default)s: a good 6-axis sensor)")
    g.add_argument("--workers", type=int, default=2, help="worker processes (default %(default)s)")
    g.add_argument("--overwrite", action="store_true", help="replace an existing data set in --out")
    g.set_defaults(func=_dataset_generate)
    p.set_defaults(func=lambda args: _missing_action(p))


def _missing_action(parser: argparse.ArgumentParser) -> int:
    raise CliError(f"{parser.prog}: give an action (generate)")


@dataclasses.dataclass(frozen=True)
class DemoJob:
    """One demonstration to simulate and where to write it."""

    index: int
    scenario: str
    seed: int
    teacher: str
    knobs: dict[str, float] | None  # None: the teacher's own
    path: str
    tool: str | None = None  # None: drawn per demonstration
    noise: float = 1.0  # sensor noise and bias scale


def scenario_mix(demos: int, scenarios: list[str] | None) -> dict[str, int]:
    """How many demonstrations of each scenario (largest remainder on the shares)."""
    from services.sensor_sim.simulate import SCENARIOS

    if scenarios:
        for name in scenarios:
            if name not in SCENARIOS:
                raise ValueError(f"unknown scenario {name!r}; expected one of: {', '.join(SCENARIOS)}")
        shares = {name: 1.0 / len(set(scenarios)) for name in dict.fromkeys(scenarios)}
    else:
        tasks = [n for n in SCENARIOS if n != "random"]
        shares = {"random": RANDOM_SHARE, **{n: (1 - RANDOM_SHARE) / len(tasks) for n in tasks}}
    exact = {n: demos * w for n, w in shares.items()}
    counts = {n: int(v) for n, v in exact.items()}
    for n in sorted(exact, key=lambda n: counts[n] - exact[n])[: demos - sum(counts.values())]:
        counts[n] += 1
    return counts


def plan_dataset(out: Path, demos: int, seed: int, scenarios: list[str] | None = None,
                 teacher: str | None = None, knob_overrides: dict[str, float] | None = None,
                 tool: str | None = None, noise: float = 1.0) -> list[DemoJob]:
    """The jobs of a data set: scenario order, teachers and per-demo seeds, all from `seed`."""
    from services.sensor_sim.teacher import PROFILES, TeacherKnobs, profile

    if demos < 1:
        raise ValueError(f"--demos must be at least 1, got {demos}")
    if not 0 <= seed < 2**32:
        raise ValueError(f"--seed must be in [0, 2**32), got {seed}")
    from services.sensor_sim.model import tool_spec
    from services.sensor_sim.simulate import cell_config

    if tool is not None:
        tool_spec(tool)  # a clear error for an unknown name
    cell_config(noise)
    teachers = [profile(teacher)] if teacher else list(PROFILES)
    overrides = dict(knob_overrides or {})
    knobs = {p.name: TeacherKnobs(**{**p.knobs.as_dict(), **overrides}).as_dict() for p in teachers}
    mix = scenario_mix(demos, scenarios)
    plan_seq, *demo_seqs = np.random.SeedSequence(seed).spawn(demos + 1)
    order = [name for name, n in mix.items() for _ in range(n)]
    np.random.default_rng(plan_seq).shuffle(order)
    jobs = []
    for i, (name, seq) in enumerate(zip(order, demo_seqs, strict=True)):
        who = teachers[i % len(teachers)].name
        jobs.append(DemoJob(i, name, int(seq.generate_state(1)[0]), who, knobs[who] if overrides else None,
                            str(out / f"demo_{i:04d}.mcap"), tool, noise))
    return jobs


def simulate_demo(job: DemoJob) -> dict[str, Any]:
    """Simulate one job, write its MCAP file, return its summary for `dataset.json` (worker entry point)."""
    from services.sensor_sim.simulate import simulate
    from services.sensor_sim.teacher import TeacherKnobs

    knobs = TeacherKnobs(**job.knobs) if job.knobs is not None else None
    rec = simulate(job.scenario, job.seed, knobs, job.teacher, job.tool, job.noise)
    rec.meta["dataset_index"] = job.index
    write_mcap(rec, job.path)
    return {
        "file": Path(job.path).name, "scenario": job.scenario, "seed": job.seed,
        "teacher": rec.meta.get("teacher", job.teacher), "tool": rec.meta.get("tool"),
        "knobs": rec.meta.get("knobs"), "duration_s": round(rec.duration, 3),
        "skills": dict(Counter(s["label"] for s in rec.truth)),
    }


def generate_dataset(jobs: list[DemoJob], workers: int = 2, progress: bool = True) -> list[dict[str, Any]]:
    """Run the jobs (in `workers` processes when > 1) and return their summaries in job order."""
    results: dict[int, dict[str, Any]] = {}
    bar = tqdm(total=len(jobs), unit="demo", desc="simulating", disable=not progress)
    try:
        if workers <= 1 or len(jobs) == 1:
            for job in jobs:
                try:
                    results[job.index] = simulate_demo(job)
                except (ValueError, RuntimeError) as e:
                    raise _job_error(job, e) from None
                bar.update()
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
                futures = {pool.submit(simulate_demo, job): job for job in jobs}
                try:
                    for future in as_completed(futures):
                        job = futures[future]
                        try:
                            results[job.index] = future.result()
                        except (ValueError, RuntimeError) as e:
                            raise _job_error(job, e) from None
                        bar.update()
                except BaseException:
                    for f in futures:
                        f.cancel()
                    raise
    finally:
        bar.close()
    return [results[job.index] for job in jobs]


def _job_error(job: DemoJob, e: Exception) -> CliError:
    return CliError(f"dataset: demonstration {job.index} ({job.scenario}, seed {job.seed}) failed: {e}")


def _dataset_generate(args: argparse.Namespace) -> int:
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise CliError(f"dataset: --out {out} is a file, not a folder")
    existing = sorted(out.glob("demo_*.mcap")) + sorted(out.glob("dataset.json")) if out.is_dir() else []
    if existing and not args.overwrite:
        raise CliError(f"dataset: {out} already holds a data set ({existing[0].name}...); use --overwrite")
    if args.workers < 1:
        raise CliError(f"dataset: --workers must be at least 1, got {args.workers}")
    overrides = {name: getattr(args, f"knob_{name}") for name in KNOB_HELP
                 if getattr(args, f"knob_{name}") is not None}
    jobs = plan_dataset(out, args.demos, args.seed, args.scenario, args.teacher, overrides, args.tool, args.noise)
    out.mkdir(parents=True, exist_ok=True)
    for old in existing:
        old.unlink()
    started = time.monotonic()
    demos = generate_dataset(jobs, args.workers)
    totals = Counter[str]()
    for d in demos:
        totals.update(d["skills"])
    manifest = {
        "generator": "intap dataset generate",
        "seed": args.seed,
        "demos": len(demos),
        "scenario_mix": dict(Counter(j.scenario for j in jobs)),
        "teacher": args.teacher,
        "knob_overrides": overrides,
        "tool": args.tool,
        "noise": args.noise,
        "skill_counts": {label: totals[label] for label in SKILLS},
        "duration_s": round(sum(d["duration_s"] for d in demos), 3),
        "files": demos,
    }
    (out / "dataset.json").write_text(json.dumps(manifest, indent=2) + "\n")
    took = time.monotonic() - started
    rarest = min(SKILLS, key=lambda label: totals[label])
    print(f"intap: wrote {len(demos)} demonstrations ({manifest['duration_s'] / 60:.1f} min) to {out} in "
          f"{took:.0f} s; fewest examples: {DISPLAY_NAMES[rarest]} ({totals[rarest]})")
    return 0
