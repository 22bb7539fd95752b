"""The segment pool of algorithm 2 (the example of thesis fig. 3.5), greedy selection and merging."""

from __future__ import annotations

import numpy as np

from services.segmenter.combined import (
    greedy_select,
    keyframes,
    merge_short,
    runs,
    segment_pool,
)
from services.segmenter.semantic import Segment
from shared.skills import CONTACT, MOVE, PRESS, SLIDE


def test_pool_of_fig_3_5() -> None:
    """Fig. 3.5: semantic Move | Contact | Move, data-driven Move | Press | Slide | Move, with the
    data-driven lines slightly shifted against the semantic ones."""
    sem = [Segment(0, 10, MOVE), Segment(10, 30, CONTACT), Segment(30, 40, MOVE)]
    dd = [Segment(0, 12, MOVE), Segment(12, 20, PRESS), Segment(20, 31, SLIDE), Segment(31, 40, MOVE)]
    k_s, k_d = keyframes(sem), keyframes(dd)
    assert k_s == [(0, MOVE), (10, CONTACT), (30, MOVE)]
    assert k_d == [(0, MOVE), (12, PRESS), (20, SLIDE), (31, MOVE)]
    pool = {(s.start, s.end): s.label for s in segment_pool(k_s, k_d, 40)}
    step3 = {
        # from each semantic keyframe: to the next one and to every data-driven keyframe in between
        (0, 10): MOVE, (10, 12): CONTACT, (10, 20): CONTACT, (10, 30): CONTACT,
        (30, 31): MOVE, (30, 40): MOVE,
        # from each data-driven keyframe: likewise ((0, 10) is already there)
        (0, 12): MOVE, (12, 20): PRESS, (20, 30): SLIDE, (20, 31): SLIDE, (31, 40): MOVE,
    }
    # step 4: unions of adjacent segments of the same class ((10,12)+(12,20), (30,31)+(31,40) exist already);
    # never across classes, e.g. Move (0, 10) with Contact (10, 30)
    step4 = {(10, 31): CONTACT, (12, 30): PRESS, (12, 31): PRESS}
    assert pool == {**step3, **step4}


def test_greedy_takes_best_non_overlapping() -> None:
    pool = [Segment(0, 10, MOVE), Segment(0, 20, MOVE), Segment(10, 20, CONTACT), Segment(20, 30, MOVE)]
    scores = np.array([[2.0, 0.0], [1.0, 1.5], [0.0, 3.0], [-1.0, 0.5]])
    taken = greedy_select(pool, scores, (MOVE, PRESS))
    assert taken == [Segment(0, 10, MOVE), Segment(10, 20, PRESS), Segment(20, 30, PRESS)]


def test_merge_short() -> None:
    segs = [Segment(0, 30, MOVE), Segment(30, 35, PRESS), Segment(35, 60, MOVE), Segment(60, 64, SLIDE),
            Segment(64, 90, PRESS)]
    out = merge_short(segs, 20)
    # the short Press between two Moves joins them; the short Slide is split between Move and Press
    assert out == [Segment(0, 62, MOVE), Segment(62, 90, PRESS)]
    assert merge_short([Segment(0, 5, MOVE)], 20) == [Segment(0, 5, MOVE)]
    assert merge_short([Segment(0, 5, PRESS), Segment(5, 40, MOVE)], 20) == [Segment(0, 40, MOVE)]


def test_runs() -> None:
    expected = [Segment(5, 7, "a"), Segment(7, 8, "b"), Segment(8, 9, "a")]
    assert runs(["a", "a", "b", "a"], offset=5) == expected
