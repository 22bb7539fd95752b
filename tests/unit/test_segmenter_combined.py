"""The segment pool of algorithm 2 (the example of thesis fig. 3.5), greedy and best-tiling selection, merging."""

from __future__ import annotations

import numpy as np
import pytest

from services.segmenter.combined import (
    Scorer,
    best_tiling,
    combine_interval,
    greedy_select,
    keyframes,
    merge_short,
    runs,
    segment_pool,
)
from services.segmenter.semantic import Segment
from shared.skills import CONTACT, MOVE, PEG_IN_HOLE, PRESS, SLIDE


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


CLASSES = (MOVE, PRESS, SLIDE, PEG_IN_HOLE)


def _scorer(table: dict[tuple[int, int], list[float]]) -> Scorer:
    return lambda spans: np.array([table[s] for s in spans])


def test_tiling_keeps_a_whole_skill_over_its_textbook_first_part() -> None:
    """A Slide's press-down (0.4 s, looks like a Press: it scores higher as a Press than the whole Slide
    scores as a Slide) before its sliding part: greedy best-first takes the Press fragment, the best
    tiling the whole Slide, which explains its 100 samples better than the two parts do."""
    sem = [Segment(0, 100, CONTACT)]
    dd = [Segment(0, 20, PRESS), Segment(20, 100, SLIDE)]
    table = {(0, 20): [0.0, 5.3, 4.0, 1.0], (20, 100): [0.0, 3.0, 5.2, 1.0], (0, 100): [0.0, 4.0, 5.25, 1.0]}
    greedy = combine_interval(sem, dd, 0, 100, _scorer(table), CLASSES, 20, selection="greedy")
    assert greedy == [Segment(0, 20, PRESS), Segment(20, 100, SLIDE)]
    assert combine_interval(sem, dd, 0, 100, _scorer(table), CLASSES, 20, selection="tiling") == [
        Segment(0, 100, SLIDE)]


def test_tiling_keeps_a_real_press_before_a_slide() -> None:
    """A Press held for 1.5 s, then a Slide in the same contact: their union is neither (it scores low as
    both), so the tiling keeps the two skills."""
    sem = [Segment(0, 200, CONTACT)]
    dd = [Segment(0, 75, PRESS), Segment(75, 200, SLIDE)]
    table = {(0, 75): [0.0, 5.3, 4.0, 1.0], (75, 200): [0.0, 3.0, 5.2, 1.0], (0, 200): [0.0, 4.2, 4.6, 1.0]}
    assert combine_interval(sem, dd, 0, 200, _scorer(table), CLASSES, 20, selection="tiling") == [
        Segment(0, 75, PRESS), Segment(75, 200, SLIDE)]


def test_best_tiling_maximises_the_summed_per_sample_score() -> None:
    pool = [Segment(0, 10, MOVE), Segment(0, 30, MOVE), Segment(10, 30, PRESS), Segment(10, 20, PRESS),
            Segment(20, 30, SLIDE)]
    scores = np.array([[1.0, 0, 0, 0], [0.9, 0, 0, 0], [0, 2.0, 0, 0], [0, 3.0, 0, 0], [0, 0, 0.5, 0]])
    # 10*1 + 20*2 = 50 beats 30*0.9 = 27 and 10*1 + 10*3 + 10*0.5 = 45
    assert best_tiling(pool, scores, CLASSES, 0, 30) == [Segment(0, 10, MOVE), Segment(10, 30, PRESS)]
    scores[1, 0] = 2.0  # now the one long Move: 60
    assert best_tiling(pool, scores, CLASSES, 0, 30) == [Segment(0, 30, MOVE)]
    scores[1, 0] = 1.6  # 48 < 50: the split, unless each segment costs more than 1 (50 - 2 c < 48 - c)
    assert best_tiling(pool, scores, CLASSES, 0, 30) == [Segment(0, 10, MOVE), Segment(10, 30, PRESS)]
    assert best_tiling(pool, scores, CLASSES, 0, 30, segment_cost=2.5) == [Segment(0, 30, MOVE)]
    scores[1, 0] = -np.inf  # forbidden (the semantic gate): never taken
    assert Segment(0, 30, MOVE) not in best_tiling(pool, scores, CLASSES, 0, 30)
    with pytest.raises(ValueError, match="does not tile"):
        best_tiling(pool[:2], scores[:2], CLASSES, 0, 40)
    with pytest.raises(ValueError, match="unknown selection"):
        combine_interval([Segment(0, 30, MOVE)], [Segment(0, 30, MOVE)], 0, 30, lambda s: np.zeros((len(s), 4)),
                         CLASSES, 20, selection="best")


def test_the_contact_gate_keeps_move_off_a_wrench_above_the_thresholds() -> None:
    """Free motion, a contact of 30 % of the interval, free motion; the SVM scores the whole interval best as
    one Move (a real recording it has never seen). The gate forbids Move over more than 20 % in contact,
    so the contact keeps its own segment (at "mostly", half, the one Move swallowed it)."""
    sem = [Segment(0, 35, MOVE), Segment(35, 65, CONTACT), Segment(65, 100, MOVE)]
    dd = [Segment(0, 100, MOVE)]
    contact = np.zeros(100, bool)
    contact[35:65] = True
    table = {(0, 35): [0.5, 0.1, 0.1, 0.1], (35, 65): [0.1, 0.4, 0.2, 0.2], (65, 100): [0.5, 0.1, 0.1, 0.1],
             (0, 100): [0.9, 0.1, 0.1, 0.1], (0, 65): [0.6, 0.2, 0.1, 0.1], (35, 100): [0.6, 0.2, 0.1, 0.1]}
    gated = combine_interval(sem, dd, 0, 100, _scorer(table), CLASSES, 20, contact, gate="contact",
                             selection="tiling", segment_cost=5.0)
    assert gated == [Segment(0, 35, MOVE), Segment(35, 65, PRESS), Segment(65, 100, MOVE)]
    free = combine_interval(sem, dd, 0, 100, _scorer(table), CLASSES, 20, contact, gate="none",
                            selection="tiling", segment_cost=5.0)
    assert free == [Segment(0, 100, MOVE)]


@pytest.mark.parametrize("selection", ["tiling", "greedy"])
def test_no_peg_in_hole_without_an_object_in_the_gripper(selection: str) -> None:
    """A contact the SVM scores as Peg-in-hole (narrowly ahead of Press): with an object held it stays one;
    in an interval where the gripper holds nothing the gate takes the best skill that needs no object
    (a Press on the part just placed, the assembly round trip's misread), and the thesis's rules keep it."""
    sem = [Segment(0, 30, MOVE), Segment(30, 70, CONTACT), Segment(70, 100, MOVE)]
    dd = [Segment(0, 30, MOVE), Segment(30, 70, PEG_IN_HOLE), Segment(70, 100, MOVE)]
    contact = np.zeros(100, bool)
    contact[30:70] = True
    table = {(0, 30): [0.9, 0.1, 0.1, 0.1], (30, 70): [0.1, 0.6, 0.2, 0.65], (70, 100): [0.9, 0.1, 0.1, 0.1]}
    expect = [Segment(0, 30, MOVE), Segment(30, 70, PRESS), Segment(70, 100, MOVE)]

    def solve(gate: str, holding: bool) -> list[Segment]:
        return combine_interval(sem, dd, 0, 100, _scorer(table), CLASSES, 20, contact, gate=gate,
                                selection=selection, holding=holding)

    assert solve("contact", holding=False) == expect
    assert solve("contact", holding=True)[1] == Segment(30, 70, PEG_IN_HOLE)
    assert solve("none", holding=False)[1] == Segment(30, 70, PEG_IN_HOLE)


def test_runs_agree_with_a_label_by_label_scan() -> None:
    rng = np.random.default_rng(1)
    for n in (1, 2, 7, 500):
        labels = [str(x) for x in rng.choice(["move", "press", "slide"], n, p=[0.8, 0.1, 0.1])]
        expected, start = [], 0
        for i in range(1, n + 1):
            if i == n or labels[i] != labels[start]:
                expected.append(Segment(3 + start, 3 + i, labels[start]))
                start = i
        assert runs(labels, offset=3) == expected
    assert runs([]) == []


@pytest.mark.parametrize("gate", ["contact", "both"])
def test_the_gate_of_every_span_at_once_is_the_gate_of_each(gate: str) -> None:
    """`_allowed_spans` (all pool spans in one go) against `_allowed_span` span by span, on random contact
    flags with long and short runs of free motion, and spans of every length (blocks of 7 spans)."""
    from services.segmenter.combined import _allowed_span, _allowed_spans

    rng = np.random.default_rng(2)
    classes = ["contour", "move", "peg_in_hole", "press", "slide", "user"]
    contact_cls = np.array([c != "move" for c in classes])
    for holding in (True, False):
        object_ok = np.array([holding or c != PEG_IN_HOLE for c in classes])
        contact = np.repeat(rng.random(40) < 0.5, rng.integers(1, 120, 40))
        n = len(contact)
        csum = np.concatenate([[0], np.cumsum(contact)])
        edges = np.diff(np.concatenate([[0], (~contact).astype(np.int8), [0]]))
        free_a, free_b = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        starts = rng.integers(0, n - 1, 300)
        spans = np.stack([starts, starts + 1 + (rng.integers(0, n, 300) % (n - starts))], axis=1)
        got = _allowed_spans(spans, csum, free_a, free_b, contact_cls, object_ok, gate, block=7)
        want = np.stack([_allowed_span(int(s), int(e), csum, free_a, free_b, contact_cls, object_ok, gate)
                         for s, e in spans])
        np.testing.assert_array_equal(got, want)
        assert got.any() and not got.all()


def _pool_by_scanning(k_s: list[tuple[int, str]], k_d: list[tuple[int, str]], end: int) -> list[Segment]:
    """Algorithm 2 as written: every keyframe of the other result scanned for each keyframe (the oracle of
    `segment_pool`, which bisects)."""
    pool: dict[tuple[int, int], str] = {}
    for mine, other in ((k_s, k_d), (k_d, k_s)):
        stops = [k for k, _ in mine[1:]] + [end]
        for (k, label), nxt in zip(mine, stops, strict=True):
            for e, _ in other:
                if k < e < nxt:
                    pool.setdefault((k, e), label)
            pool.setdefault((k, nxt), label)
    by_start: dict[int, list[tuple[int, str]]] = {}
    for (s, e), label in pool.items():
        by_start.setdefault(s, []).append((e, label))
    unions: dict[tuple[int, int], str] = {}
    for (s, e), label in pool.items():
        for e2, label2 in by_start.get(e, ()):
            if (label == MOVE) == (label2 == MOVE):
                unions.setdefault((s, e2), label)
    for key, label in unions.items():
        pool.setdefault(key, label)
    return [Segment(s, e, label) for (s, e), label in sorted(pool.items())]


def test_the_segment_pool_is_algorithm_2_as_written() -> None:
    rng = np.random.default_rng(4)
    for n in (1, 2, 5, 40):
        for _ in range(20):
            ks, kd = ([(int(k), str(rng.choice([MOVE, PRESS, SLIDE]))) for k in
                       np.unique(np.concatenate([[0], rng.integers(1, 500, n)]))] for _ in range(2))
            assert segment_pool(ks, kd, 500) == _pool_by_scanning(ks, kd, 500)
