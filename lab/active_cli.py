"""`intap active-curve`: the label efficiency of questions (issue 8): margin-based questions against random
ones, with the graph store's own question rule. It runs the segmenter's active learning
(`services.segmenter.active.active_curve`) with the graph store's questions (`services.graph_store.questions`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from services.segmenter.cli import _load, _model_arg, _read_dir
from shared.cli import CliError


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("active-curve", help="label efficiency: margin-based questions against random ones")
    p.add_argument("--train", required=True, type=Path, metavar="DIR",
                   help="labelled recordings: the pool of segments to query (their truth answers)")
    p.add_argument("--test", required=True, type=Path, metavar="DIR", help="held-out labelled recordings")
    _model_arg(p)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write active-learning.png into DIR")
    p.add_argument("--seed", type=int, default=0, help="seed of the seed sets and random queries (default 0)")
    p.add_argument("--repetitions", type=int, default=10, help="random repetitions (default 10)")
    p.add_argument("--budget", type=int, default=40, help="queries per run (default 40)")
    p.add_argument("--answer-demos", type=int, default=20,
                   help="pool demonstrations whose questions are answered for the before/after count (default 20)")
    p.add_argument("--orders", type=int, default=3,
                   help="orders in which those demonstrations are taught, the first as given (default 3)")
    p.set_defaults(func=_active_curve)


def _active_curve(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.segmenter.active import active_curve, plot_active
    from services.segmenter.evaluate import labelled
    for name in ("repetitions", "budget", "answer_demos", "orders"):
        if getattr(args, name) < 1:
            raise CliError(f"--{name.replace('_', '-')} must be at least 1")
    pool, test = _read_dir(args.train), _read_dir(args.test)
    labelled(pool)
    labelled(test)
    model = _load(args.model)
    with tqdm(desc="active learning", unit="step", leave=False) as bar:
        report = active_curve(pool, test, model, seed=args.seed, repetitions=args.repetitions, budget=args.budget,
                              answer_demos=args.answer_demos, orders=args.orders, rule=_store_rule(),
                              progress=lambda what: (bar.set_postfix_str(what), bar.update()))
    if args.plots:
        report["plot"] = str(plot_active(report, args.plots / "active-learning.png"))
    if args.json:
        print(json.dumps(report))
        return 0
    print(_active_summary(report))
    return 0


def _active_summary(r: dict[str, Any]) -> str:
    n = r["labelled"]
    lines = [f"pool {r['pool']['demos']} demonstrations ({r['pool']['contact_segments']} contact segments), "
             f"held out {r['test']['demos']} ({r['test']['contact_segments']}); segment SVM C {r['svm']['C']} "
             f"gamma {r['svm']['gamma']}; {r['repetitions']} repetitions, seed set {r['seed_set']}",
             "labelled   margin          random"]
    for k in sorted({0, *range(0, len(n), 5), len(n) - 1}):
        m, rd = r["curves"]["margin"], r["curves"]["random"]
        lines.append(f"{n[k]:8d}   {m['mean'][k]:.3f} ± {m['std'][k]:.3f}   {rd['mean'][k]:.3f} ± {rd['std'][k]:.3f}")
    lines.append(f"all pool segments labelled: {r['all_pool_labelled_accuracy']:.3f}")
    g = r["incremental_vs_full_refit"]
    lines.append(f"incremental vs full refit (half the pool, then the other half): labels differ on "
                 f"{g['label_disagreement']:.3f} of the held-out segments, one-vs-one decisions by "
                 f"{g['mean_decision_difference']:.3f} on average, {g['max_decision_difference']:.3f} at most")
    c = r["calibration"]
    lines.append(f"calibration on the {c['contact_skills']} contact skills the model found in the held-out "
                 f"demonstrations: temperature fitted {c['temperature_fitted']} (used {c['temperature_used']}); "
                 f"ask margin {c['ask_margin']}")
    for row in c["margins"]:
        lines.append(f"  margin < {row['margin']:.2f}: asked {row['asked']:.3f}, wrong among asked "
                     f"{row['wrong_among_asked']:.3f}, wrong caught {row['wrong_caught']:.3f}")
    sq = r["seed_questions"]
    lines.append(f"from the seed set, on true contact segments: questions per held-out demonstration "
                 f"{sq['questions_per_demo_before']['mean']} ± {sq['questions_per_demo_before']['std']} before, "
                 f"{sq['questions_per_demo_after']['mean']} ± {sq['questions_per_demo_after']['std']} after "
                 f"teaching the pool ({sq['answers']['mean']} answers); accuracy "
                 f"{sq['accuracy_before']['mean']:.3f} -> {sq['accuracy_after']['mean']:.3f}")
    q = r["questions"]
    lines.append(f"full segmenter with the model given, {q['rule']} rule, teaching {q['answer_demos']} pool "
                 f"demonstrations one by one in {q['orders']} orders (on average {q['answers']} answers, "
                 f"{q['model_updates']} updates, {q['examples_learnt']} examples); questions while teaching, "
                 f"first order: {q['asked_while_teaching'][0]}")
    for k in ("before", "after"):
        v, sd = q[k], q.get(f"{k}_std", {})

        def pm(name: str, v: dict[str, Any] = v, sd: dict[str, Any] = sd) -> str:
            return f"{v[name]}" + (f" ± {sd[name]}" if name in sd else "")
        lines.append(f"  {k:6s}: per held-out demonstration {pm('questions_per_demo')} questions "
                     f"({pm('label_questions_per_demo')} label), {pm('margin_questions_per_demo')} by the margin "
                     f"alone; contact label accuracy {pm('contact_accuracy')} of {v['contact_skills']}")
    lines.append(f"{r['seconds']} s")
    if "plot" in r:
        lines.append(f"plot: {r['plot']}")
    return "\n".join(lines)


def _store_rule() -> Any:
    """The graph store's own question rule (label and merge questions, a few per demonstration at most, with
    `shared.skills.ASK_MARGIN`) as an `active.AskRule`."""
    from services.graph_store.questions import ask
    from services.segmenter.active import Asked
    from shared.skills import ASK_MARGIN

    def rule(rec: Any, seg: Any) -> list[Asked]:
        demo = str(rec.meta.get("demo_id", "demo"))
        skills = [{"id": f"{demo}/{i}", "label": s["label"], "t_start": s["start"], "t_end": s["end"],
                   **({"scores": s["scores"]} if "scores" in s else {})} for i, s in enumerate(seg.skills())]
        ids = {sk["id"]: i for i, sk in enumerate(skills)}
        return [Asked(q.kind, ids[q.skill_id], tuple(q.options), ids[q.into] if q.into in ids else -1)
                for q in ask(skills, demo, margin=ASK_MARGIN)]
    return rule
