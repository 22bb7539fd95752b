"""Commands `intap train`, `intap segment` and `intap eval` (ARCHITECTURE.md section 6). (`intap active-curve`,
the label efficiency of questions with the graph store's question rule, is `lab.active_cli`.)"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from shared.cli import CliError
from shared.ros_mapping import add_topic_args, topics_from_args

log = logging.getLogger(__name__)

DEFAULT_MODEL = Path(__file__).with_name("default_model.npz")


def add_commands(sub: argparse._SubParsersAction, read_answers: Callable[[Path], list[Any]] | None = None) -> None:
    """The segmenter's commands; `read_answers(db)` reads the answered questions of a graph store's database
    for `intap train --answers` (the graph store's `answers.load_examples`, given where the parts meet)."""
    p = sub.add_parser("train", help="train the segmentation model on labelled recordings")
    p.add_argument("--data", required=True, type=Path, help="folder of .mcap/.csv recordings with ground truth")
    add_topic_args(p)
    p.add_argument("--out", required=True, type=Path, help="the model file to write (.npz)")
    _variant_args(p)
    p.add_argument("--jobs", type=int, default=2, help="parallel grid-search jobs (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the example sampling (default 0)")
    p.add_argument("--answers", nargs="+", type=Path, metavar="DB", default=[],
                   help="graph-store databases whose answered questions are training examples too")
    p.set_defaults(func=_train, read_answers=read_answers)

    p = sub.add_parser("segment", help="segment one recording into skills")
    p.add_argument("file", type=Path, help="the .mcap or .csv recording, or a ROS 2 bag (rosbag2 folder, .db3)")
    add_topic_args(p)
    _model_arg(p)
    p.add_argument("--json", action="store_true", help='print {"skills": [{"label", "start", "end"}, ...]}')
    p.add_argument("--online", action="store_true",
                   help="feed the recording message by message through the online segmenter")
    p.add_argument("--thesis", action="store_true", help="the thesis's own semantic/combination rules")
    p.add_argument("--keyframes", action="store_true",
                   help="also the time-line view the thesis compared with: keyframes where the path turns, the "
                        "tool rotates or the gripper settles (shared/keyframes.py), their count beside the skills'")
    p.add_argument("--position-tol", type=float, default=0.01, metavar="M",
                   help="keyframes: Douglas-Peucker tolerance of the path (default %(default)g m)")
    p.add_argument("--rotation-tol", type=float, default=0.2, metavar="RAD",
                   help="keyframes: a rotation since the last keyframe that makes one (default %(default)g rad)")
    p.add_argument("--explain", action="store_true",
                   help="also say which features lie outside the model's training ranges (z-scores against "
                        "its training features), and how far: a recording unlike the training data")
    p.set_defaults(func=_segment)

    p = sub.add_parser("eval", help="evaluate the segmentation (thesis section 3.2 metrics)")
    p.add_argument("--data", required=True, type=Path, help="folder of labelled .mcap/.csv recordings")
    add_topic_args(p)
    p.add_argument("--model", type=Path,
                   help="evaluate this model on the data (default: 5-fold cross-validation, trained per fold)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write figures 3.6, 3.7 and 3.9 as PNG into DIR")
    p.add_argument("--folds", type=int, default=5, help="cross-validation folds (default 5)")
    _variant_args(p)
    p.add_argument("--jobs", type=int, default=2,
                   help="processes reading and segmenting (with --model), or of the grid search (default 2)")
    p.set_defaults(func=_eval)


def _model_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", type=Path, default=None,
                   help=f"the model file (default: the packaged {DEFAULT_MODEL.name})")


def _variant_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--features", choices=("directional", "thesis", "invariant"), default="directional",
                   help="feature set: the thesis's, with the direction-aware features (default), or those "
                        "without the tool's orientation in the base frame (invariant: for robots whose frames "
                        "differ from the sim's)")
    p.add_argument("--thesis", action="store_true",
                   help="the thesis's own variant throughout: its features and its semantic/combination rules")


def _load(path: Path | None) -> Any:
    from services.segmenter.model import load_model
    if path is None:
        if not DEFAULT_MODEL.is_file():
            raise CliError(f"no packaged model at {DEFAULT_MODEL}; train one with "
                           "`intap train --data DIR --out MODEL` and pass --model MODEL")
        path = DEFAULT_MODEL
    return load_model(path)


def _config(args: argparse.Namespace) -> Any:
    from services.segmenter.core import SegmenterConfig
    return SegmenterConfig.thesis() if args.thesis else SegmenterConfig()


def _read_one(path: Path, topics: Any = None) -> Any:
    from shared.recording_files import read_recording
    rec = read_recording(path, topics)
    rec.meta.setdefault("file", path.name)
    return rec


def _read_dir(folder: Path, jobs: int = 2, topics: Any = None) -> list[Any]:
    """Every recording of `folder` (files, and ROS 2 bags: rosbag2 folders, .db3), in name order, read by `jobs`
    processes (decoding MCAP is ~0.3 s a file)."""
    from joblib import Parallel, delayed
    from tqdm import tqdm

    from shared.rosbag import is_rosbag

    if not folder.is_dir():
        raise CliError(f"{folder} is not a folder")
    if jobs < 1:
        raise CliError(f"--jobs must be at least 1, got {jobs}")
    files = sorted(p for p in folder.iterdir()
                   if (p.suffix.lower() in (".mcap", ".csv", ".db3") and not p.name.endswith(".labels.csv"))
                   or (p.is_dir() and is_rosbag(p)))
    if not files:
        raise CliError(f"{folder} holds no .mcap or .csv recordings (nor ROS 2 bags)")
    n = min(jobs, len(files)) if len(files) >= 8 else 1  # a few files: not worth starting processes
    reads = Parallel(n_jobs=n, return_as="generator")(delayed(_read_one)(p, topics) for p in files)
    return list(tqdm(reads, total=len(files), desc="reading", unit="file", leave=False))


def _train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.segmenter.model import save_model
    from services.segmenter.training import train_model
    recs = _read_dir(args.data, args.jobs, topics_from_args(args))
    from services.segmenter.evaluate import labelled
    labelled(recs)
    answers = _answers(args.answers, args.read_answers)
    variant = "thesis" if args.thesis else args.features
    t = time.perf_counter()
    with tqdm(total=len(recs), desc="features", unit="demo", leave=False) as bar:
        model = train_model(recs, variant, seed=args.seed, n_jobs=args.jobs, progress=bar.update, answers=answers)
    path = save_model(model, args.out)
    info = model.info
    used = f" and {info['n_answers']} answers" if info.get("n_answers") else ""
    print(f"trained on {len(recs)} demonstrations{used} in {time.perf_counter() - t:.1f} s ({variant} features): "
          f"window SVM {info['window']['best_params']} cv balanced accuracy "
          f"{info['window']['cv_balanced_accuracy']:.3f}, segment SVM {info['segment']['best_params']} "
          f"{info['segment']['cv_balanced_accuracy']:.3f}; wrote {path}")
    return 0


def _answers(dbs: list[Path], read: Callable[[Path], list[Any]] | None) -> list[Any]:
    """The answered questions of graph-store databases, read by `read` (`add_commands`)."""
    if not dbs:
        return []
    missing = [str(p) for p in dbs if not p.is_file()]
    if missing:
        raise CliError(f"no graph-store database at {', '.join(missing)}")
    if read is None:
        raise CliError("--answers: this command line has no reader of graph-store answers; run `intap train`")
    out = [ex for db in dbs for ex in read(db)]
    log.info("%d answered questions in %d database(s)", len(out), len(dbs))
    return out


def _segment(args: argparse.Namespace) -> int:
    from services.segmenter.core import segment_recording
    from services.segmenter.online import OnlineSegmenter
    from shared.recording_files import read_recording
    from shared.skills import DISPLAY_NAMES
    model = _load(args.model)
    rec = read_recording(args.file, topics_from_args(args))
    config = _config(args)
    extra: dict[str, Any] = {}
    if args.online:
        from shared.grid import check_recording
        check_recording(rec)  # the same one-line refusals as offline, before any message is fed
        online = OnlineSegmenter(model, config, has_gripper=rec.has_gripper)
        updates = 0
        for key, t, msg in rec.messages():
            updates += online.push(key, msg, t) is not None
        seg = online.finish()
        extra = {"online": {"updates": updates}}
    else:
        seg = segment_recording(rec, model, config)
    skills = seg.skills()
    if args.keyframes:
        from dataclasses import asdict

        from shared.keyframes import keyframes
        try:
            frames = keyframes(rec, args.position_tol, args.rotation_tol)
        except ValueError as e:
            raise CliError(str(e)) from None
        extra["keyframes"] = [asdict(k) for k in frames]
    if args.explain:
        from services.segmenter.explain import explain
        extra["explain"] = explain(rec, model)
    if args.json:
        print(json.dumps({"skills": skills, **extra}))
        return 0
    for s in skills:
        print(f"{s['start']:9.2f} {s['end']:9.2f}  {DISPLAY_NAMES.get(s['label'], s['label'])}")
    if "online" in extra:
        print(f"online: {extra['online']['updates']} graph updates while feeding the recording")
    if "keyframes" in extra:
        frames = extra["keyframes"]
        print(f"{len(skills)} skills; the time-line view of the same demonstration has {len(frames)} keyframes "
              f"(path within {args.position_tol:g} m, rotation {args.rotation_tol:g} rad, gripper):")
        for k in frames:
            x, y, z = k["pose"][:3]
            print(f"{k['t']:9.2f}  ({x:.3f}, {y:.3f}, {z:.3f})  {k['why']}")
    if "explain" in extra:
        from services.segmenter.explain import explain_text
        print(explain_text(extra["explain"]))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.segmenter.evaluate import cross_validate, evaluate_model, write_plots
    recs = _read_dir(args.data, args.jobs, topics_from_args(args))
    config = _config(args)
    if args.model is not None:
        model = _load(args.model)
        with tqdm(total=len(recs), desc="segmenting", unit="demo", leave=False) as bar:
            ev = evaluate_model(recs, model, config, progress=bar.update, n_jobs=args.jobs)
        ev.extra.update({"model": str(args.model), "variant": model.variant})
    else:
        variant = "thesis" if args.thesis else args.features
        with tqdm(total=args.folds, desc="cross-validation", unit="fold", leave=False) as bar:
            ev = cross_validate(recs, variant, config, args.folds, args.jobs, progress=bar.update)
    report = ev.report()
    report["config"] = "thesis" if args.thesis else "default"
    if args.plots:
        report["plots"] = [str(p) for p in write_plots(ev, report, args.plots)]
    if args.json:
        print(json.dumps(report))
        return 0
    print(_summary(report))
    return 0


def _summary(report: dict[str, Any]) -> str:
    from shared.skills import DISPLAY_NAMES, SKILLS
    lines = [f"{report['n_recordings']} recordings, boundary tolerance ±{report['tolerance_s']} s"]
    head = f"{'':12s} {'F1 strict':>9s} {'F1 thesis':>9s} {'mean diag':>9s}  " + " ".join(
        f"{DISPLAY_NAMES[s][:7]:>7s}" for s in SKILLS)
    lines.append(head)
    for m, r in report["methods"].items():
        diag = " ".join("      -" if r["diagonal"][s] is None else f"{r['diagonal'][s]:7.2f}" for s in SKILLS)
        md = "-" if r["mean_diagonal"] is None else f"{r['mean_diagonal']:.3f}"
        lines.append(f"{m:12s} {r['f1_strict']:9.3f} {r['f1_thesis']:9.3f} {md:>9s}  {diag}")
    timing = report["timing"]
    lines.append(f"segmentation speed: {timing['times_real_time']}x real time")
    lines.append("goals: " + ", ".join(f"{k} {'n/a' if v is None else 'yes' if v else 'NO'}"
                                       for k, v in report["goals"].items()))
    if report.get("boundaries_only"):
        lines.append(f"{len(report['boundaries_only'])} recording(s) labelled with other names than skills: "
                     "boundaries only, no confusion matrix")
    for p in report.get("plots", []):
        lines.append(f"plot: {p}")
    return "\n".join(lines)
