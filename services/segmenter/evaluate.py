"""Evaluation as in thesis 3.2: boundary F1 (thesis and strict), per-sample confusion, 5-fold
cross-validation grouped by demonstration, the ablation semantic / data-driven / combined, and plots."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.model_selection import GroupKFold

from services.segmenter import metrics as mx
from services.segmenter.core import Segmentation, SegmenterConfig, segment_recording, truth_segments
from services.segmenter.model import SegmentationModel
from services.segmenter.training import train_model
from shared.recording import Recording
from shared.skills import CONTACT_SKILLS, CONTOUR, SKILLS, SLIDE

log = logging.getLogger(__name__)

METHODS = ("semantic", "data_driven", "combined")
#: the issue's goals, judged on the strict F1 and the combined segmentation
GOAL_F1 = 0.95
GOAL_DIAGONAL = 0.90
GOAL_SLIDE_CONTOUR = 0.85


@dataclass
class MethodTotals:
    thesis: mx.BoundaryCounts = field(default_factory=mx.BoundaryCounts)
    strict: mx.BoundaryCounts = field(default_factory=mx.BoundaryCounts)
    confusion: np.ndarray = field(default_factory=lambda: np.zeros((len(SKILLS), len(mx.COLUMNS)), np.int64))

    def add(self, truth_lines: list[float], found_lines: list[float], truth: np.ndarray | None,
            found: np.ndarray) -> None:
        """Add one recording; `truth` None: its labels are not skills, so boundaries only."""
        self.thesis += mx.boundary_counts_thesis(truth_lines, found_lines)
        self.strict += mx.boundary_counts_strict(truth_lines, found_lines)
        if truth is not None:
            self.confusion += mx.confusion_counts(truth, found)

    def report(self) -> dict[str, Any]:
        norm = mx.normalise_rows(self.confusion)
        diag = mx.diagonal(norm)
        present = [v for v in diag.values() if v is not None]
        return {
            "f1_strict": self.strict.f1, "f1_thesis": self.thesis.f1,
            "boundaries": {"strict": self.strict.as_dict(), "thesis": self.thesis.as_dict()},
            "diagonal": diag, "mean_diagonal": float(np.mean(present)) if present else None,
            "confusion": {"rows": list(SKILLS), "columns": list(mx.COLUMNS),
                          "matrix": [[None if np.isnan(v) else round(float(v), 4) for v in row]
                                     for row in norm],
                          "counts": self.confusion.tolist()},
        }


@dataclass
class Evaluation:
    totals: dict[str, MethodTotals] = field(default_factory=lambda: {m: MethodTotals() for m in METHODS})
    segmentations: list[tuple[Recording, Segmentation]] = field(default_factory=list)
    seconds_segmenting: float = 0.0
    seconds_recorded: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def add(self, rec: Recording, seg: Segmentation) -> None:
        truth = truth_segments(rec, seg.t0, seg.n)
        truth_lines = [seg.time(i) for i in mx.boundaries(truth)]
        foreign = sorted({s.label for s in truth} - set(SKILLS))
        truth_labels = None if foreign else mx.label_array(truth, seg.n)
        if foreign:  # e.g. real data labelled with its own phase names: compare boundaries, not names
            self.extra.setdefault("boundaries_only", []).append(
                {"recording": str(rec.meta.get("file", rec.meta.get("demo_id", len(self.segmentations)))),
                 "labels": foreign})
        for m in METHODS:
            found = getattr(seg, m)
            self.totals[m].add(truth_lines, [seg.time(i) for i in mx.boundaries(found)], truth_labels,
                               mx.label_array(found, seg.n))
        self.segmentations.append((rec, seg))

    def report(self) -> dict[str, Any]:
        methods = {m: t.report() for m, t in self.totals.items()}
        c = methods["combined"]
        diag = {k: v for k, v in c["diagonal"].items() if v is not None}
        labelled = any(s in diag for s in CONTACT_SKILLS)  # else the per-sample goals say nothing
        others = [methods[m] for m in ("semantic", "data_driven")]
        slide_contour = [diag[s] for s in (SLIDE, CONTOUR) if s in diag]
        goals: dict[str, bool | None] = {
            "f1_strict>=0.95": c["f1_strict"] >= GOAL_F1,
            "every_diagonal>=0.90": min(diag.values()) >= GOAL_DIAGONAL if labelled else None,
            "slide_contour>=0.85": min(slide_contour) >= GOAL_SLIDE_CONTOUR if slide_contour else None,
            "combined_beats_both_f1": all(c["f1_strict"] > o["f1_strict"] for o in others),
            "combined_beats_both_mean_diagonal": all(
                (c["mean_diagonal"] or 0) > (o["mean_diagonal"] or 0) for o in others) if labelled else None,
        }
        speed = self.seconds_recorded / self.seconds_segmenting if self.seconds_segmenting else None
        return {"n_recordings": len(self.segmentations), "tolerance_s": mx.TOLERANCE_S, "methods": methods,
                "goals": goals, "timing": {"recorded_s": round(self.seconds_recorded, 2),
                                           "segmenting_s": round(self.seconds_segmenting, 4),
                                           "times_real_time": None if speed is None else round(speed, 1)},
                **self.extra}


def labelled(recordings: Sequence[Recording]) -> None:
    """ValueError if a recording has no ground truth."""
    for i, rec in enumerate(recordings):
        if not rec.truth:
            name = rec.meta.get("file", rec.meta.get("demo_id", f"recording {i}"))
            raise ValueError(f"{name} has no ground-truth labels (sim/truth channel or .labels.csv)")


#: recordings holding less than this (s of data) are segmented in this process
PARALLEL_FROM_S = 1800.0


def _segment_timed(rec: Recording, model: SegmentationModel, config: SegmenterConfig | None) -> tuple[Any, float]:
    t = time.perf_counter()
    seg = segment_recording(rec, model, config)
    return seg, time.perf_counter() - t


def evaluate_model(recordings: Sequence[Recording], model: SegmentationModel,
                   config: SegmenterConfig | None = None, evaluation: Evaluation | None = None,
                   progress: Callable[[int], None] | None = None, n_jobs: int = 1,
                   parallel_from_s: float = PARALLEL_FROM_S) -> Evaluation:
    """Segment each recording with `model` (in `n_jobs` processes from `parallel_from_s` of data: the
    recordings are independent) and add it to the totals, in the recordings' order. `seconds_segmenting`
    sums each recording's own time, so the speed it gives is one core's."""
    from joblib import Parallel, delayed

    labelled(recordings)
    ev = evaluation or Evaluation()
    # starting the processes costs about a second: worth it from half an hour of data (16 demonstrations,
    # 17 min: 5.3 s in one process, 6.3 s in two; 96 demonstrations, 100 min: 21.6 s and 15.0 s)
    recorded = sum(r.duration for r in recordings if len(r.ft_t) or len(r.pose_t))
    jobs = min(n_jobs, len(recordings)) if recorded >= parallel_from_s else 1
    results = Parallel(n_jobs=jobs, return_as="generator")(
        delayed(_segment_timed)(rec, model, config) for rec in recordings)
    for rec, (seg, took) in zip(recordings, results, strict=True):
        ev.seconds_segmenting += took
        ev.seconds_recorded += seg.n / 50.0
        ev.add(rec, seg)
        if progress:
            progress(1)
    return ev


def cross_validate(recordings: Sequence[Recording], variant: str = "directional",
                   config: SegmenterConfig | None = None, folds: int = 5, n_jobs: int = 2,
                   progress: Callable[[int], None] | None = None) -> Evaluation:
    """k-fold cross-validation over demonstrations (each recording is one, never split): train on the
    others, evaluate on the held-out ones, totals over all folds."""
    labelled(recordings)
    if len(recordings) < max(folds, 3):
        raise ValueError(f"cross-validation with {folds} folds needs at least {max(folds, 3)} recordings")
    ev = Evaluation()
    groups = np.arange(len(recordings))
    train_s = []
    for k, (tr, te) in enumerate(GroupKFold(n_splits=folds).split(groups, groups=groups)):
        t = time.perf_counter()
        model = train_model([recordings[i] for i in tr], variant, seed=k, n_jobs=n_jobs)
        train_s.append(time.perf_counter() - t)
        log.info("fold %d: trained on %d demonstrations in %.1f s", k + 1, len(tr), train_s[-1])
        evaluate_model([recordings[i] for i in te], model, config, ev)
        if progress:
            progress(1)
    ev.extra.update({"cross_validation": {"folds": folds, "grouped_by": "demonstration",
                                          "train_s_per_fold": [round(s, 1) for s in train_s]},
                     "variant": variant})
    return ev


# ------------------------------------------------------------------------------------------- plots
def _rgb(label: str) -> tuple[float, float, float]:
    from shared.skills import COLOURS
    r, g, b = COLOURS.get(label, (128, 128, 128))
    return r / 255, g / 255, b / 255


def _legend(ax: Any, labels: Sequence[str]) -> None:
    from matplotlib.patches import Patch

    from shared.skills import DISPLAY_NAMES
    ax.legend(handles=[Patch(color=_rgb(s), label=DISPLAY_NAMES.get(s, s)) for s in labels],
              loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=7, frameon=False)


def plot_signals(rec: Recording, seg: Segmentation, path: Path) -> None:
    """Thesis fig. 3.6: force, torque, position and gripper with the combined segmentation as bands."""
    import matplotlib.pyplot as plt

    from services.segmenter.resample import prepare
    sig = prepare(rec)
    fig, axes = plt.subplots(2, 2, figsize=(13, 6), sharex=True)
    panels = [("force [N]", sig.wrench[:, :3], "xyz"), ("torque [Nm]", sig.wrench[:, 3:], "xyz"),
              ("position [m]", sig.pos, "xyz"), ("gripper", np.stack([sig.width, sig.status], 1),
                                                 ("width", "status"))]
    for ax, (name, data, names) in zip(axes.flat, panels, strict=True):
        for s in seg.combined:
            ax.axvspan(seg.time(s.start), seg.time(s.end), color=_rgb(s.label), alpha=0.35, lw=0)
        for i, n in enumerate(names):
            ax.plot(sig.t, data[:, i], lw=0.8, label=n)
        ax.set_ylabel(name)
        ax.legend(fontsize=7, loc="upper right")
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    _legend(axes[0, 1], sorted({s.label for s in seg.combined}, key=SKILLS.index))
    fig.suptitle("combined segmentation")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_lanes(rec: Recording, seg: Segmentation, path: Path) -> None:
    """Thesis fig. 3.7: semantic / data-driven / combined lanes (and the ground truth for reference)."""
    import matplotlib.pyplot as plt
    truth = truth_segments(rec, seg.t0, seg.n)
    lanes = [("ground truth", truth), ("semantic", seg.semantic), ("data-driven", seg.data_driven),
             ("combined", seg.combined)]
    fig, ax = plt.subplots(figsize=(13, 2.8))
    for row, (_, segs) in enumerate(reversed(lanes)):
        ax.broken_barh([(seg.time(s.start), seg.time(s.end) - seg.time(s.start)) for s in segs], (row, 0.8),
                       facecolors=[_rgb(s.label) for s in segs])
    ax.set_yticks([r + 0.4 for r in range(len(lanes))], [n for n, _ in reversed(lanes)])
    ax.set_xlabel("time [s]")
    labels = {s.label for _, segs in lanes for s in segs}
    _legend(ax, sorted(labels, key=lambda s: SKILLS.index(s) if s in SKILLS else len(SKILLS)))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_confusion(method_report: dict[str, Any], path: Path, title: str) -> None:
    """Thesis fig. 3.9: the row-normalised confusion matrix with its values."""
    import matplotlib.pyplot as plt

    from shared.skills import DISPLAY_NAMES
    m = np.array([[np.nan if v is None else v for v in row] for row in method_report["confusion"]["matrix"]])
    cols = method_report["confusion"]["columns"]
    keep = [j for j, c in enumerate(cols) if c in SKILLS or np.nansum(m[:, j]) > 0]
    m = m[:, keep]
    fig, ax = plt.subplots(figsize=(9, 7))
    ax.imshow(np.nan_to_num(m), cmap="Blues", vmin=0, vmax=1)
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            if not np.isnan(m[i, j]):
                ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if m[i, j] > 0.6 else "black")
    ax.set_xticks(range(len(keep)), [DISPLAY_NAMES.get(cols[j], cols[j]) for j in keep], rotation=45,
                  ha="right")
    ax.set_yticks(range(len(SKILLS)), [DISPLAY_NAMES[s] for s in SKILLS])
    ax.set_xlabel("algorithmic label")
    ax.set_ylabel("ground truth")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_plots(ev: Evaluation, report: dict[str, Any], out: Path, examples: int = 3) -> list[Path]:
    """Figures 3.6 and 3.7 for the first `examples` recordings, 3.9 for each method."""
    import matplotlib
    matplotlib.use("Agg")
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, (rec, seg) in enumerate(ev.segmentations[:examples]):
        name = str(rec.meta.get("demo_id", k))
        for fn, kind in ((plot_signals, "signals"), (plot_lanes, "lanes")):
            p = out / f"{kind}_{k:02d}_{name}.png"
            fn(rec, seg, p)
            paths.append(p)
    for m in METHODS:
        p = out / f"confusion_{m}.png"
        plot_confusion(report["methods"][m], p, f"confusion matrix ({m.replace('_', '-')})")
        paths.append(p)
    return paths
