"""Training the segmentation model from labelled recordings (their `truth`) and from answered questions
(`LabelledExample`s of the graph store: one labelled span of a stored demonstration each)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from services.segmenter.core import truth_segments
from services.segmenter.features import feature_names, sample_channels, segment_features, sliding_features
from services.segmenter.model import SegmentationModel, SvmArrays, fit_svm
from services.segmenter.resample import Signals, prepare
from services.segmenter.semantic import Segment
from shared.grid import DT
from shared.recording import Recording
from shared.skills import DATA_DRIVEN_CLASSES

log = logging.getLogger(__name__)

#: at most this many window examples per class (the SVM's cost grows with the square of the examples)
WINDOWS_PER_CLASS = 700
#: whole-skill examples also enter the segment SVM with their ends shifted by up to this many samples
JITTER = 4
JITTER_COPIES = 2


@dataclass
class Examples:
    x: np.ndarray
    y: np.ndarray
    groups: np.ndarray


class LabelledSpan(Protocol):
    """What `services.graph_store.answers.LabelledExample` holds: a labelled span of one demonstration."""

    @property
    def demo_id(self) -> str: ...
    @property
    def label(self) -> str: ...
    @property
    def t_start(self) -> float: ...
    @property
    def t_end(self) -> float: ...
    @property
    def recording(self) -> Recording: ...


def span_indices(sig: Signals, t_start: float, t_end: float) -> tuple[int, int]:
    """[start, end) 50 Hz sample indices of a time span (as `truth_segments` rounds them); ValueError if the
    span holds no sample of the signals."""
    n = len(sig)
    a = int(np.clip(round((float(t_start) - float(sig.t[0])) / DT), 0, n))
    b = int(np.clip(round((float(t_end) - float(sig.t[0])) / DT), 0, n))
    if b <= a:
        raise ValueError(f"the span {t_start:.3f}..{t_end:.3f} s holds no sample of the recording "
                         f"({float(sig.t[0]):.3f}..{float(sig.t[-1]):.3f} s)")
    return a, b


def _answer_groups(answers: Sequence[LabelledSpan]) -> list[tuple[Recording, list[LabelledSpan]]]:
    """The answers of the data-driven classes, grouped by demonstration (one feature pass each)."""
    groups: dict[str, tuple[Recording, list[LabelledSpan]]] = {}
    for ex in answers:
        if ex.label not in DATA_DRIVEN_CLASSES:
            log.info("answer %r on %s is no Move or contact skill: not a segment example", ex.label, ex.demo_id)
            continue
        groups.setdefault(ex.demo_id, (ex.recording, []))[1].append(ex)
    return list(groups.values())


def _stack(rows: list[np.ndarray], labels: list[str], groups: list[int], n_features: int) -> Examples:
    x = np.concatenate(rows) if rows else np.zeros((0, n_features))
    return Examples(x, np.asarray(labels), np.asarray(groups))


def collect_examples(recordings: Sequence[Recording], variant: str, seed: int = 0,
                     progress: Callable[[int], None] | None = None,
                     answers: Sequence[LabelledSpan] = ()) -> tuple[Examples, Examples]:
    """(window examples, whole-skill examples) of the Move and contact skills of every recording, and of
    every answered span (`answers`, each demonstration of them one more cross-validation group).

    Window examples: the windows centred on the samples of each skill (parts of it as large as the
    window, or all of it when shorter); whole-skill examples: each skill as one window, plus copies with
    slightly shifted ends. The window SVM learns from both, the segment SVM from the whole skills only.
    """
    rng = np.random.default_rng(seed)
    n_feat = len(feature_names(variant))
    win_rows: dict[str, list[tuple[int, np.ndarray]]] = {c: [] for c in DATA_DRIVEN_CLASSES}
    seg_rows: list[np.ndarray] = []
    seg_y: list[str] = []
    seg_g: list[int] = []
    seg_whole: list[bool] = []  # an original skill, not a shifted copy
    sources: list[tuple[Recording, list[LabelledSpan] | None]] = [(rec, None) for rec in recordings]
    sources += _answer_groups(answers)
    for g, (rec, answered) in enumerate(sources):
        sig = prepare(rec)
        channels = sample_channels(sig)
        windows = sliding_features(channels, variant)
        spans, labels = [], []
        if answered is None:
            labelled = truth_segments(rec, float(sig.t[0]), len(sig))
        else:
            labelled = [Segment(*span_indices(sig, ex.t_start, ex.t_end), ex.label) for ex in answered]
        for s in labelled:
            if s.label not in DATA_DRIVEN_CLASSES:
                continue
            win_rows[s.label].append((g, windows[s.start:s.end]))
            spans.append((s.start, s.end))
            labels.append(s.label)
            seg_whole.append(True)
            for _ in range(JITTER_COPIES):
                a = int(np.clip(s.start + rng.integers(-JITTER, JITTER + 1), 0, len(sig) - 1))
                b = int(np.clip(s.end + rng.integers(-JITTER, JITTER + 1), a + 1, len(sig)))
                spans.append((a, b))
                labels.append(s.label)
                seg_whole.append(False)
        if spans:
            seg_rows.append(segment_features(channels, spans, variant))
            seg_y += labels
            seg_g += [g] * len(labels)
        if progress and answered is None:
            progress(1)
    rows, ys, gs = [], [], []
    for label, parts in win_rows.items():
        if not parts:
            continue
        x = np.concatenate([p for _, p in parts])
        grp = np.concatenate([np.full(len(p), g) for g, p in parts])
        keep = np.sort(rng.choice(len(x), size=min(len(x), WINDOWS_PER_CLASS), replace=False))
        rows.append(x[keep])
        ys += [label] * len(keep)
        gs += grp[keep].tolist()
    segments = _stack(seg_rows, seg_y, seg_g, n_feat)
    windows_ex = _stack(rows, ys, gs, n_feat)
    # the window SVM also sees the whole skills (thesis 3.1.2), not their shifted copies (fewer support
    # vectors: the window SVM runs on every sample)
    whole = np.asarray(seg_whole, bool)
    windows_ex = Examples(*(np.concatenate([getattr(windows_ex, k), getattr(segments, k)[whole]])
                            for k in ("x", "y", "groups")))
    return windows_ex, segments


def train_model(recordings: Sequence[Recording], variant: str = "directional", seed: int = 0,
                n_jobs: int = 2, progress: Callable[[int], None] | None = None,
                answers: Sequence[LabelledSpan] = (),
                param_grid: dict[str, list[float]] | None = None) -> SegmentationModel:
    """Collect examples (of the recordings' truth and of the answered spans) and fit both SVMs with a grid
    search grouped by demonstration (over `param_grid`, default `model.PARAM_GRID`)."""
    n_answer_demos = len(_answer_groups(answers))
    if len(recordings) + n_answer_demos < 2:
        raise ValueError("training needs at least two labelled recordings")
    windows, segments = collect_examples(recordings, variant, seed, progress, answers)
    missing = [c for c in DATA_DRIVEN_CLASSES if c not in set(segments.y)]
    if len(missing) == len(DATA_DRIVEN_CLASSES):
        raise ValueError("the recordings have no ground-truth Move or contact skills to learn from")
    if missing:
        log.warning("no training examples of %s", ", ".join(missing))
    info = {}
    fitted = []
    for name, ex in (("window", windows), ("segment", segments)):
        pipe, fit_info = fit_svm(ex.x, ex.y, ex.groups, n_jobs=n_jobs, param_grid=param_grid)
        fitted.append(SvmArrays.from_pipeline(pipe))
        info[name] = fit_info
        log.info("%s SVM: %s", name, fit_info)
    info["n_recordings"] = len(recordings)
    if answers:
        info["n_answers"] = sum(len(exs) for _, exs in _answer_groups(answers))
        info["n_answer_demos"] = n_answer_demos
    return SegmentationModel(fitted[0], fitted[1], variant, feature_names(variant), info)
