"""The offline segmentation of one recording: semantic, data-driven and combined, from the same parts the
online segmenter uses (`services.segmenter.online`)."""

from __future__ import annotations

import bisect
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.segmenter import combined as cb
from services.segmenter.active import calibrated
from services.segmenter.features import sample_channels, segment_features, sliding_features
from services.segmenter.model import SegmentationModel
from services.segmenter.resample import Signals, prepare
from services.segmenter.semantic import (
    ContactRule,
    Flags,
    Segment,
    compute_flags,
    contact_from_levels,
    fill_gaps,
    semantic_segments,
)
from shared.grid import DT
from shared.recording import Recording
from shared.skills import GRIPPER_SKILLS, is_contact

MIN_SEGMENT = 20  # samples: 0.4 s (thesis 3.2)
#: a contact segment further than this from every support vector of the segment SVM (in training standard
#: deviations) is `unknown`: its features are unlike the training data, its label a guess. Chosen on the
#: first 8 demonstrations of `intap dataset generate --seed 5 --demos 16` with their wrench x10 and replaced by
#: 30 N noise; checked on the other 8: 5 % of their contact segments flagged, 91 % of x10, 100 % of the
#: noise and of the real peeling recordings (services/segmenter/README.md)
UNKNOWN_DISTANCE = 11.0
#: what each segment of the combined tiling costs, in score x samples (`combined.best_tiling`): splitting one
#: span into two skills must explain it better by this much, e.g. by 3 (about half a one-vs-one vote of each
#: SVM) over 20 samples. Chosen among 0, 20, 30, 40, 60, 80 on 40 simulated demonstrations that neither the
#: packaged model's training nor the held-out figures use (seed 3001: mean diagonal 0.975, 0.979, 0.984,
#: 0.985, 0.990, 0.987); without it a Slide's press-down often stays a Press of its own.
SEGMENT_COST = 60.0


@dataclass(frozen=True)
class SegmenterConfig:
    """Choices where this implementation improves on the thesis; `thesis()` gives the thesis's own."""

    contact: ContactRule = ContactRule()  # semantic: hysteresis and onset look-ahead of the Contact flag
    contact_ends_on_gripper: bool = True  # semantic: a contact skill ends when the gripper starts moving
    semantic_gate: str = "contact"  # combined: Move not where the semantic Contact flag holds (combined.GATES)
    min_segment: int = MIN_SEGMENT
    window_evidence: bool = True  # combined: a pool segment's score adds the window SVM's mean over it
    selection: str = "tiling"  # combined: the best-scoring tiling, not greedy best-first (combined.SELECTIONS)
    segment_cost: float = SEGMENT_COST  # combined, tiling: what each segment of the tiling costs

    @property
    def object_rule(self) -> bool:
        """Whether skills that need a held object (`combined.NEEDS_OBJECT`) are ruled out where the gripper
        holds nothing: with any gate (the thesis's rules have none)."""
        return self.semantic_gate != "none"

    @classmethod
    def thesis(cls) -> SegmenterConfig:
        return cls(contact=ContactRule.thesis(), contact_ends_on_gripper=False, semantic_gate="none",
                   window_evidence=False, selection="greedy", segment_cost=0.0)


@dataclass
class Segmentation:
    """The three results of one recording, in 50 Hz sample indices from time `t0`; `scores` (aligned with
    `combined`): each contact skill's calibrated scores of the contact skills (`contact_scores`), None for
    the other skills."""

    t0: float
    n: int
    semantic: list[Segment]
    data_driven: list[Segment]
    combined: list[Segment]
    meta: dict[str, Any] = field(default_factory=dict)
    scores: list[dict[str, float] | None] = field(default_factory=list)
    #: aligned with `combined`: a contact skill's distance to the segment SVM's nearest support vector
    distances: list[float | None] = field(default_factory=list)

    def time(self, index: int) -> float:
        return self.t0 + DT * index

    def skills(self, which: str = "combined") -> list[dict[str, Any]]:
        """[{label, start, end}] in seconds, as `intap segment --json` prints them; a combined contact skill
        also has `scores` {contact skill: score} and `score` (the top one)."""
        out = [{"label": s.label, "start": round(self.time(s.start), 4), "end": round(self.time(s.end), 4)}
               for s in getattr(self, which)]
        if which == "combined":
            for skill, sc, d in zip(out, self.scores, self.distances or [None] * len(out), strict=False):
                if sc is not None:
                    skill["scores"] = sc
                    skill["score"] = max(sc.values())
                if d is not None and d > UNKNOWN_DISTANCE:
                    # unlike what the model was trained on: said, and its score lowered with the distance
                    # (two segments no longer share the intercepts' score)
                    skill["unknown"] = True
                    skill["score"] = round(skill.get("score", 1.0) * (UNKNOWN_DISTANCE / d) ** 2, 6)
        return out


def data_driven(model: SegmentationModel, channels: np.ndarray, lo: int = 0, hi: int | None = None,
                first: bool = True, last: bool = True) -> tuple[list[str], np.ndarray]:
    """The window SVM's label and scores (n, classes) of each sample [lo, hi) (see `sliding_features` for
    the margins)."""
    scores = model.window.decision(sliding_features(channels, model.variant, lo, hi, first, last))
    return [model.window.classes[i] for i in np.argmax(scores, axis=1)], scores


def segment_scorer(model: SegmentationModel, channels: np.ndarray, window_scores: np.ndarray | None = None,
                   offset: int = 0) -> cb.Scorer:
    """Scores of [start, end) spans from the segment SVM; with `window_scores` (the window SVM's scores
    of the samples from `offset` on) their mean over the span is added."""
    cols = [model.window.classes.index(c) for c in model.segment.classes]
    csum = None if window_scores is None else np.concatenate(
        [np.zeros((1, len(cols))), np.cumsum(window_scores[:, cols], axis=0)])

    def score(spans: list[tuple[int, int]]) -> np.ndarray:
        out = model.segment.decision(segment_features(channels, spans, model.variant))
        if csum is not None:
            s, e = (np.array([x[k] for x in spans]) - offset for k in (0, 1))
            out = out + (csum[e] - csum[s]) / (e - s)[:, None]
        return out
    return score


def support_distances(model: SegmentationModel, channels: np.ndarray, segments: list[Segment]) -> list[float | None]:
    """Per segment: for a contact skill, the distance of its features to the segment SVM's nearest support
    vector (`SvmArrays.support_distance`); None for other skills."""
    idx = [k for k, s in enumerate(segments) if is_contact(s.label)]
    out: list[float | None] = [None] * len(segments)
    if idx:
        d = model.segment.support_distance(segment_features(
            channels, [(segments[k].start, segments[k].end) for k in idx], model.variant))
        for k, v in zip(idx, d.tolist(), strict=True):
            out[k] = v
    return out


def contact_scores(model: SegmentationModel, channels: np.ndarray, segments: list[Segment],
                   holding: np.ndarray | None = None) -> list[dict[str, float] | None]:
    """Per segment: for a contact skill, the segment SVM's one-vs-one decisions on it turned into scores of
    the contact skills (`active.calibrated`: in [0, 1], summing to 1); None for other skills. With the
    HoldingObject flags `holding`, a segment where the gripper holds nothing scores the skills that need an
    object (`combined.NEEDS_OBJECT`) 0, the others renormalised."""
    idx = [k for k, s in enumerate(segments) if is_contact(s.label)]
    out: list[dict[str, float] | None] = [None] * len(segments)
    if not idx:
        return out
    dec = model.segment.ovo(segment_features(channels, [(segments[k].start, segments[k].end) for k in idx],
                                             model.variant))
    names, prob = calibrated(dec, model.segment.classes)
    needs = np.array([c in cb.NEEDS_OBJECT for c in names])
    for k, row in zip(idx, prob, strict=True):
        if holding is not None and needs.any() and not holds_object(holding, segments[k].start, segments[k].end):
            row = np.where(needs, 0.0, row)
            row = row / max(float(row.sum()), 1e-12)
        out[k] = {c: float(v) for c, v in zip(names, row, strict=True)}
    return out


def combine_range(model: SegmentationModel, config: SegmenterConfig, channels: np.ndarray,
                  sem: list[Segment], dd: list[Segment], window_scores: np.ndarray, contact: np.ndarray,
                  a: int, b: int, holding: np.ndarray) -> list[Segment]:
    """The combined segmentation of [a, b), an interval between semantic gripper skills
    (`window_scores`: the window SVM's scores of its samples; `contact`, `holding`: the semantic flags of
    the recording's samples from 0)."""
    scorer = segment_scorer(model, channels, window_scores if config.window_evidence else None, a)
    return cb.combine_interval(sem, dd, a, b, scorer, model.segment.classes, config.min_segment, contact,
                               config.semantic_gate, config.selection, config.segment_cost,
                               holds_object(holding, a, b))


def holds_object(holding: np.ndarray, a: int, b: int) -> bool:
    """Whether the gripper holds an object over most of the samples [a, b) (HoldingObject flags)."""
    return bool(np.mean(holding[a:b]) > 0.5) if b > a else True


def assemble(sem: list[Segment], parts: list[list[Segment]]) -> list[Segment]:
    """The final segments: the interval results and the semantic gripper skills, in time order."""
    grip = [s for s in sem if s.label in GRIPPER_SKILLS]
    return sorted([*grip, *(s for p in parts for s in p)])


def _near(segments: list[Segment]) -> Callable[[int, int], list[Segment]]:
    """A function of (a, b): the segments that overlap [a, b), in their order (the ones `combined.clip` keeps),
    found by bisection where `segments` are in order and do not overlap (every interval of an hour's
    recording scanning the whole recording's segments made the offline path quadratic); else all of them."""
    starts, ends = [s.start for s in segments], [s.end for s in segments]
    ordered = all(a <= b for a, b in zip(starts, ends, strict=True)) and all(
        e <= s for e, s in zip(ends, starts[1:], strict=False))
    if not ordered:
        return lambda a, b: segments
    return lambda a, b: segments[bisect.bisect_right(ends, a):bisect.bisect_left(starts, b)]


def segment_signals(sig: Signals, model: SegmentationModel,
                    config: SegmenterConfig | None = None) -> Segmentation:
    """Segment prepared 50 Hz signals."""
    config = config or SegmenterConfig()
    n = len(sig)
    high, low = config.contact.levels(sig.wrench)
    contact = contact_from_levels(high, low, config.contact.lookahead)
    flags: Flags = compute_flags(sig.width, sig.status, contact)
    sem = fill_gaps(semantic_segments(flags, config.contact_ends_on_gripper), n)
    channels = sample_channels(sig)
    labels, window_scores = data_driven(model, channels)
    dd = cb.runs(labels)
    sem_near, dd_near = _near(sem), _near(dd)
    parts = [combine_range(model, config, channels, sem_near(a, b), dd_near(a, b), window_scores[a:b],
                           flags.contact, a, b, flags.holding)
             for a, b in cb.gripper_intervals(sem, n)]
    final = assemble(sem, parts)
    return Segmentation(float(sig.t[0]), n, sem, dd, final, {"bias": sig.bias.tolist()},
                        contact_scores(model, channels, final, flags.holding if config.object_rule else None),
                        support_distances(model, channels, final))


def segment_recording(rec: Recording, model: SegmentationModel,
                      config: SegmenterConfig | None = None) -> Segmentation:
    """Check, resample and segment one recording."""
    return segment_signals(prepare(rec), model, config)


def truth_segments(rec: Recording, t0: float, n: int) -> list[Segment]:
    """The ground truth {label, t_start, t_end} on the 50 Hz grid from `t0` (n samples), gaps as Move."""
    out: list[Segment] = []
    for s in rec.truth:
        a = int(np.clip(round((float(s["t_start"]) - t0) / DT), 0, n))
        b = int(np.clip(round((float(s["t_end"]) - t0) / DT), 0, n))
        if b > a:
            out.append(Segment(a, b, str(s["label"])))
    return fill_gaps(sorted(out), n)
