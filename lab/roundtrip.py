"""The executor's round trip in simulation: teach, segment, replay, learn, execute, segment the execution.

`roundtrip(scenario, seed, model)`: the simulated person demonstrates; the demonstration is segmented (with a
segmentation model, else the simulator's ground truth is the graph) and the person answers the graph
store's questions about it truthfully, as in `intap demo` (`answer_questions`; `--no-answers`: not); the
robot replays each skill's demonstration, learns from demonstration and replay, the objects are put back and
the learned graph is executed; that execution is segmented again. Reports whether the two skill sequences
are equal, whether the task succeeded (`success.TaskJudge`; the same judge watches the demonstration, so a
task the person did not achieve is told apart from one the robot did not reproduce) and the executed vs
demonstrated mean contact force of each Press and Slide (where above `CONTACT_FORCE_N`, on the
demonstration's and the execution's samples of the skill alike).

    python -m lab.roundtrip --model M --seeds 10 [--scenario stamping --scenario assembly]
        [--save DIR] [--no-answers]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from lab.offline import TaughtSkill, execute_plans, learn_skills, learned_plans, replay
from lab.success import TaskJudge
from services.executor.learning import CONTACT_FORCE_N, demos_from_samples
from services.executor.safety import Limits
from services.graph_store.samples import slice_samples
from services.sensor_sim.runner import STEPS_PER_TICK, CellRunner, Message
from shared import skills as sk
from shared.recording import Recording

log = logging.getLogger(__name__)

#: the scenarios `success.TaskJudge` judges
JUDGED = ("stamping", "assembly")


def _segments(rec: Recording, model: Any) -> list[dict[str, Any]]:
    if model is None:
        return [{"label": t["label"], "start": t["t_start"], "end": t["t_end"]} for t in rec.truth]
    from services.segmenter.core import segment_recording
    return segment_recording(rec, model).skills()


def _truth_of(rec: Recording, start: float, end: float) -> str:
    """The ground-truth label that covers most of [start, end]."""
    overlap = {t["label"]: 0.0 for t in rec.truth}
    for t in rec.truth:
        overlap[t["label"]] += max(0.0, min(end, t["t_end"]) - max(start, t["t_start"]))
    return max(overlap, key=overlap.get) if overlap else ""


def answer_questions(rec: Recording, graph: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], int]:
    """The graph after the person answered the graph store's questions about it truthfully
    (`active.truthful_choice`, as `intap active-curve`'s teacher does): a label question relabels the skill
    when the truth is among its options, a merge question absorbs the short Press into its neighbour unless
    it really is a Press. The graph and the number of questions asked."""
    from services.graph_store.questions import ask
    from services.segmenter.active import truthful_choice
    skills = [{"id": str(i), "label": s["label"], "t_start": s["start"], "t_end": s["end"],
               **({"scores": s["scores"]} if "scores" in s else {})} for i, s in enumerate(graph)]
    questions = ask(skills, str(rec.meta.get("demo_id", "demo")))
    out = {str(i): dict(s) for i, s in enumerate(graph)}
    for q in questions:
        s = out.get(q.skill_id)
        if s is None:
            continue
        choice = truthful_choice(q.kind, q.options, _truth_of(rec, s["start"], s["end"]))
        if q.kind == "label" and choice is not None:
            s["label"] = choice
        elif choice == "merge" and q.into in out:
            other = out[q.into]
            other["start"], other["end"] = min(s["start"], other["start"]), max(s["end"], other["end"])
            del out[q.skill_id]
    return sorted(out.values(), key=lambda s: s["start"]), len(questions)


def _executed_force(rec: Recording, t0: float, t1: float) -> float:
    f = np.linalg.norm(demos_from_samples(slice_samples(rec, t0, t1))[0].force, axis=1)
    f = f[f > CONTACT_FORCE_N]
    return float(f.mean()) if len(f) else 0.0


def _demonstrate(runner: CellRunner, scenario: str, seed: int) -> tuple[list[Message], TaskJudge | None]:
    """The simulated person demonstrates; the messages, and the task judge that watched them do it."""
    runner.start_demo(scenario, seed)
    judge = TaskJudge(scenario, runner.cell) if scenario in JUDGED else None
    out: list[Message] = []
    limit = runner.t + 600.0
    while not runner.demo_done:
        if runner.t > limit:
            raise RuntimeError(f"the {scenario} demonstration (seed {seed}) did not finish within 600 s")
        out += runner.step(STEPS_PER_TICK)
        if judge is not None:
            judge.observe()
    return out, judge


def roundtrip(scenario: str, seed: int, model: Any = None, limits: Limits | None = None,
              save: Path | None = None, answers: bool = True) -> dict[str, Any]:
    """One round trip. With a model and `answers`, the taught graph is the segmentation after the person
    answered the graph store's questions (`answer_questions`), as in `intap demo`; `segmented` is the one
    before. With `save`, the demonstration and the execution are written there as MCAP files
    (`<scenario>-<seed>-demo.mcap`, `<scenario>-<seed>-execution.mcap`) to look at in the viewer or segment."""
    limits = limits or Limits()
    runner = CellRunner(seed=seed)
    messages, demo_judge = _demonstrate(runner, scenario, seed)
    demo = Recording.from_messages(messages)
    segmented = _segments(demo, model)
    graph, asked = answer_questions(demo, segmented) if model is not None and answers else (segmented, 0)
    skills = [TaughtSkill(i, s["label"], [slice_samples(demo, s["start"], s["end"])]) for i, s in enumerate(graph)]
    runner.reset_objects()
    replays, rep = replay(runner, skills, limits)
    learned = learn_skills(skills, replays if rep.state == "done" else None)
    runner.reset_objects()
    judge = TaskJudge(scenario, runner.cell) if scenario in JUDGED else None
    ex, out = execute_plans(runner, learned_plans(learned, limits), limits,
                            on_tick=(lambda _r: judge.observe()) if judge else None)
    executed = Recording.from_messages(out)
    if save is not None:
        from shared.recording_files import write_mcap
        save.mkdir(parents=True, exist_ok=True)
        write_mcap(demo, save / f"{scenario}-{seed}-demo.mcap")
        write_mcap(executed, save / f"{scenario}-{seed}-execution.mcap")
    again = _segments(executed, model)
    forces = []
    for span in ex.spans:
        if span.kind == "contact" and span.label in (sk.PRESS, sk.SLIDE):
            taught = graph[span.skill_index]
            forces.append({"index": span.skill_index, "label": span.label,
                           "demonstrated": round(_executed_force(demo, taught["start"], taught["end"]), 2),
                           "executed": round(_executed_force(executed, span.t_start, span.t_end), 2)})
    ok, why = judge.verdict() if judge else (None, [])
    demo_ok, demo_why = demo_judge.verdict() if demo_judge else (None, [])
    return {"scenario": scenario, "seed": seed, "graph": [s["label"] for s in graph],
            "segmented": [s["label"] for s in segmented], "questions": asked,
            "executed": [s["label"] for s in again], "same_sequence": [s["label"] for s in graph] == [
                s["label"] for s in again], "replay": rep.state, "execution": ex.state, "message": ex.message,
            "success": ok, "why": why, "demo_success": demo_ok, "demo_why": demo_why, "forces": forces}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", type=Path, help="segmentation model (default: the ground truth is the graph)")
    p.add_argument("--scenario", action="append", help="repeatable (default stamping and assembly)")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="write every result here")
    p.add_argument("--save", type=Path, help="write each demonstration and execution here as MCAP")
    p.add_argument("--no-answers", action="store_true",
                   help="execute the segmentation as it is (default: after the person's answers to its questions)")
    args = p.parse_args(argv)
    model = None
    if args.model:
        from services.segmenter.model import load_model
        model = load_model(args.model)
    results = []
    for scenario in args.scenario or ["stamping", "assembly"]:
        for seed in tqdm(range(args.first_seed, args.first_seed + args.seeds), desc=scenario):
            results.append(roundtrip(scenario, seed, model, save=args.save, answers=not args.no_answers))
    for scenario in sorted({r["scenario"] for r in results}):
        rs = [r for r in results if r["scenario"] == scenario]
        forces = [f for r in rs for f in r["forces"]]
        within = [abs(f["executed"] - f["demonstrated"]) <= 0.2 * f["demonstrated"] for f in forces]
        errors = [abs(f["executed"] - f["demonstrated"]) / f["demonstrated"] for f in forces if f["demonstrated"]]
        changed = sum(r["graph"] != r["segmented"] for r in rs)
        print(f"{scenario}: same skill sequence {sum(r['same_sequence'] for r in rs)}/{len(rs)}, "
              f"questions {sum(r['questions'] for r in rs)} (answers changed {changed} graphs), "
              f"task success {sum(bool(r['success']) for r in rs)}/{len(rs)} "
              f"(the demonstrations: {sum(bool(r['demo_success']) for r in rs)}/{len(rs)}), "
              f"executions done {sum(r['execution'] == 'done' for r in rs)}/{len(rs)}, "
              f"Press/Slide force within 20 %: {sum(within)}/{len(within)}"
              + (f" (error median {np.median(errors):.1%}, max {max(errors):.1%})" if errors else ""))
        for r in rs:
            if not r["same_sequence"] or not r["success"]:
                print(f"  seed {r['seed']}: graph {r['graph']} executed {r['executed']} {r['why']} {r['message']}"
                      + (f" (demonstration: {r['demo_why']})" if r["demo_why"] else ""))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main())
