"""The thesis's metrics (section 3.2): boundary F1 with a temporal tolerance (eq. 3.1), in the thesis's
definition and with strict one-to-one matching, and the per-sample confusion matrix (eq. 3.2)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.segmenter.semantic import Segment
from shared.skills import CONTACT, SKILLS

TOLERANCE_S = 0.2
#: confusion-matrix columns: the ten skills plus the semantic segmentation's general contact class
COLUMNS: tuple[str, ...] = (*SKILLS, CONTACT)


def boundaries(segments: Sequence[Segment]) -> list[int]:
    """Indices where the label changes (the segmentation lines inside the recording)."""
    return [b.start for a, b in zip(segments, segments[1:], strict=False) if a.label != b.label]


@dataclass
class BoundaryCounts:
    tp: int = 0
    fp: int = 0
    fn: int = 0

    def __add__(self, other: BoundaryCounts) -> BoundaryCounts:
        return BoundaryCounts(self.tp + other.tp, self.fp + other.fp, self.fn + other.fn)

    @property
    def f1(self) -> float:
        d = 2 * self.tp + self.fn + self.fp
        return 2 * self.tp / d if d else 1.0

    def as_dict(self) -> dict[str, float]:
        return {"f1": self.f1, "tp": self.tp, "fp": self.fp, "fn": self.fn}


def boundary_counts_thesis(truth: Sequence[float], found: Sequence[float],
                           tol: float = TOLERANCE_S) -> BoundaryCounts:
    """Eq. 3.1 as the thesis defines it: a found line within ±tol of any true line is a TP (several may
    share one true line), else a FP; a true line with no found line within ±tol is a FN."""
    g, f = np.asarray(truth, float), np.asarray(found, float)
    if len(g) == 0 or len(f) == 0:
        return BoundaryCounts(0, len(f), len(g))
    close = np.abs(f[:, None] - g[None, :]) <= tol + 1e-9
    tp = int(close.any(axis=1).sum())
    return BoundaryCounts(tp, len(f) - tp, int((~close.any(axis=0)).sum()))


def boundary_counts_strict(truth: Sequence[float], found: Sequence[float],
                           tol: float = TOLERANCE_S) -> BoundaryCounts:
    """One-to-one matching: each true line matches at most one found line within ±tol (a maximum
    matching, by a sweep over both sorted lists); the unmatched found lines are FP, true lines FN."""
    g, f = sorted(truth), sorted(found)
    i = j = tp = 0
    while i < len(g) and j < len(f):
        if abs(f[j] - g[i]) <= tol + 1e-9:
            tp += 1
            i += 1
            j += 1
        elif f[j] < g[i]:
            j += 1
        else:
            i += 1
    return BoundaryCounts(tp, len(f) - tp, len(g) - tp)


def label_array(segments: Sequence[Segment], n: int, fill: str = "") -> np.ndarray:
    """Per-sample labels of [0, n) (`fill` where no segment is)."""
    out = np.full(n, fill, dtype=object)
    for s in segments:
        out[max(s.start, 0):min(s.end, n)] = s.label
    return out


def confusion_counts(truth: np.ndarray, found: np.ndarray) -> np.ndarray:
    """(10, 11) counts: rows true skills (SKILLS order), columns found labels (COLUMNS)."""
    row = {s: i for i, s in enumerate(SKILLS)}
    col = {s: i for i, s in enumerate(COLUMNS)}
    out = np.zeros((len(SKILLS), len(COLUMNS)), dtype=np.int64)
    for g, a in zip(truth, found, strict=True):
        if g in row and a in col:
            out[row[g], col[a]] += 1
    return out


def normalise_rows(counts: np.ndarray) -> np.ndarray:
    """Eq. 3.2: each row divided by its total (rows without samples stay NaN)."""
    total = counts.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, counts / np.maximum(total, 1), np.nan)


def diagonal(normalised: np.ndarray) -> dict[str, float | None]:
    """Skill -> its diagonal entry (None where the data have no samples of it)."""
    d = np.diag(normalised[:, :len(SKILLS)])
    return {s: (None if np.isnan(v) else float(v)) for s, v in zip(SKILLS, d, strict=True)}
