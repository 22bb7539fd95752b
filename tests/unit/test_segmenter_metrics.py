"""Boundary F1 (thesis eq. 3.1 and strict) and the per-sample confusion matrix (eq. 3.2), hand-checked."""

from __future__ import annotations

import numpy as np
import pytest

from services.segmenter.metrics import (
    COLUMNS,
    boundaries,
    boundary_counts_strict,
    boundary_counts_thesis,
    confusion_counts,
    diagonal,
    label_array,
    normalise_rows,
)
from services.segmenter.semantic import Segment
from shared.skills import CONTACT, MOVE, PICK, PRESS, SKILLS, SLIDE


def test_boundaries_are_label_changes() -> None:
    segs = [Segment(0, 5, MOVE), Segment(5, 9, MOVE), Segment(9, 12, PRESS), Segment(12, 20, MOVE)]
    assert boundaries(segs) == [9, 12]


def test_thesis_f1_lets_several_lines_share_one_true_line() -> None:
    truth = [1.0, 3.0, 5.0]
    found = [0.9, 1.1, 3.25, 5.0, 7.0]
    # thesis: 0.9, 1.1 and 5.0 are within 0.2 s of a true line (TP 3), 3.25 and 7.0 are not (FP 2);
    # true line 3.0 has none (FN 1): F1 = 6 / (6 + 1 + 2)
    c = boundary_counts_thesis(truth, found)
    assert (c.tp, c.fp, c.fn) == (3, 2, 1)
    assert c.f1 == pytest.approx(6 / 9)
    # strict: 1.0 matches one of 0.9/1.1 only (TP 2 with 5.0), FP 3, FN 1: F1 = 4 / (4 + 1 + 3)
    s = boundary_counts_strict(truth, found)
    assert (s.tp, s.fp, s.fn) == (2, 3, 1)
    assert s.f1 == pytest.approx(0.5)


def test_strict_matching_is_maximal() -> None:
    """A greedy nearest match would pair 1.15 with 1.0 and leave 1.3 unmatched; the sweep finds both."""
    s = boundary_counts_strict([1.0, 1.3], [1.15, 1.45])
    assert (s.tp, s.fp, s.fn) == (2, 0, 0)
    assert boundary_counts_strict([], []).f1 == 1.0
    assert boundary_counts_thesis([1.0], []).as_dict() == {"f1": 0.0, "tp": 0, "fp": 0, "fn": 1}


def test_counts_add_up() -> None:
    a = boundary_counts_strict([1.0], [1.1]) + boundary_counts_strict([2.0], [3.0])
    assert (a.tp, a.fp, a.fn) == (1, 1, 1)


def test_confusion_rows_normalised() -> None:
    truth = label_array([Segment(0, 4, MOVE), Segment(4, 8, SLIDE), Segment(8, 10, PICK)], 10)
    found = label_array([Segment(0, 3, MOVE), Segment(3, 6, PRESS), Segment(6, 8, SLIDE),
                         Segment(8, 10, CONTACT)], 10)
    counts = confusion_counts(truth, found)
    assert counts.shape == (len(SKILLS), len(COLUMNS))
    norm = normalise_rows(counts)
    r = {s: i for i, s in enumerate(SKILLS)}
    c = {s: i for i, s in enumerate(COLUMNS)}
    assert norm[r[MOVE], c[MOVE]] == 0.75 and norm[r[MOVE], c[PRESS]] == 0.25
    assert norm[r[SLIDE], c[PRESS]] == 0.5 and norm[r[SLIDE], c[SLIDE]] == 0.5
    assert norm[r[PICK], c[CONTACT]] == 1.0
    assert np.isnan(norm[r[PRESS]]).all()  # no Press in the truth
    d = diagonal(norm)
    assert d[MOVE] == 0.75 and d[PICK] == 0.0 and d[PRESS] is None
