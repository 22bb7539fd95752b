"""Combined segmentation (thesis 3.1.3): keyframes, the segment pool of algorithm 2, greedy selection by
segment-SVM score, gripper skills written over, short segments merged.

The gripper skills of the semantic result are fixed lines (thesis 3.1.4), so the Move/contact part is
solved separately in each interval between them (`combine_interval`); the online segmenter solves an
interval as soon as the gripper skill after it ends, with this same function, and its final result is the
offline one.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Sequence

import numpy as np

from services.segmenter.semantic import Segment
from shared.skills import CONTACT, GRIPPER_SKILLS, MOVE, PEG_IN_HOLE, is_contact

GATES = ("none", "contact", "both")
#: the gate's Move may cover at most this share of samples in semantic contact (a wrench above the thresholds
#: is never free motion)
MOVE_MAX_CONTACT = 0.2
#: the gate's contact skills hold no stretch of semantic free motion longer than this (samples; 1.5 s at
#: 50 Hz): measured inside the true contact skills of 80 simulated demonstrations, held-out and outside the
#: training ranges, the longest is 0.86 s (a Peg-in-hole's insertion), p95 0.16 s; on a real recording the
#: SVMs called everything User Interaction and one contact skill swallowed 13 strokes and the motion between
CONTACT_MAX_FREE = 75
#: skills that act on an object the gripper holds (thesis table 3.1: "the robot inserts an object into a
#: hole"): the gate forbids them in an interval where the gripper holds nothing (a recording without gripper
#: data is taken as holding, `resample.prepare`)
NEEDS_OBJECT = frozenset({PEG_IN_HOLE})
SELECTIONS = ("greedy", "tiling")
#: scores (n_segments, n_classes) of [start, end) index pairs
Scorer = Callable[[list[tuple[int, int]]], np.ndarray]


def runs(labels: Sequence[str], offset: int = 0) -> list[Segment]:
    """Run-length segments of a per-sample label sequence (indices from `offset`); the label changes are found
    with one numpy comparison (an hour at 50 Hz is 180 000 labels)."""
    if len(labels) == 0:
        return []
    arr = np.asarray(labels)
    bounds = [0, *(np.flatnonzero(arr[1:] != arr[:-1]) + 1).tolist(), len(arr)]
    return [Segment(offset + a, offset + b, labels[a]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def keyframes(segments: Sequence[Segment]) -> list[tuple[int, str]]:
    """(index, label of the skill that starts there) where the label changes."""
    out: list[tuple[int, str]] = []
    for s in segments:
        if not out or out[-1][1] != s.label:
            out.append((s.start, s.label))
    return out


def clip(segments: Sequence[Segment], a: int, b: int) -> list[Segment]:
    """The parts of `segments` inside [a, b)."""
    return [Segment(max(s.start, a), min(s.end, b), s.label) for s in segments if s.end > a and s.start < b]


def skill_class(label: str) -> str:
    return CONTACT if is_contact(label) else MOVE


def segment_pool(k_s: Sequence[tuple[int, str]], k_d: Sequence[tuple[int, str]], end: int) -> list[Segment]:
    """Algorithm 2: segments from each keyframe of one result to the next one and to every keyframe of the
    other result in between (label of the starting keyframe), then the union of every two adjacent pool
    segments of the same skill class. `end` closes the last keyframe's segment. Sorted, no duplicates."""
    pool: dict[tuple[int, int], str] = {}
    for mine, other in ((k_s, k_d), (k_d, k_s)):
        stops = [k for k, _ in mine[1:]] + [end]
        at = [e for e, _ in other]
        ordered = all(x <= y for x, y in zip(at, at[1:], strict=False))
        for (k, label), nxt in zip(mine, stops, strict=True):
            # the other result's keyframes strictly inside (k, nxt), in their order (bisected: keyframes are in
            # time order, and an hour-long interval has thousands)
            inside = (at[bisect.bisect_right(at, k):bisect.bisect_left(at, nxt)] if ordered
                      else [e for e in at if k < e < nxt])
            for e in inside:
                pool.setdefault((k, e), label)
            pool.setdefault((k, nxt), label)
    by_start: dict[int, list[tuple[int, str]]] = {}
    for (s, e), label in pool.items():
        by_start.setdefault(s, []).append((e, label))
    unions: dict[tuple[int, int], str] = {}
    cls = {label: skill_class(label) for label in set(pool.values())}
    for (s, e), label in pool.items():
        for e2, label2 in by_start.get(e, ()):
            if cls[label] == cls[label2]:
                unions.setdefault((s, e2), label)
    for key, label in unions.items():
        pool.setdefault(key, label)
    return [Segment(s, e, label) for (s, e), label in sorted(pool.items())]


def greedy_select(pool: Sequence[Segment], scores: np.ndarray, classes: Sequence[str]) -> list[Segment]:
    """Repeatedly take the best (segment, class) score, drop what overlaps it; sorted by start."""
    if len(pool) == 0:
        return []
    best = np.argmax(scores, axis=1)
    value = scores[np.arange(len(pool)), best]
    taken: list[Segment] = []
    alive = np.isfinite(value)
    starts = np.array([s.start for s in pool])
    ends = np.array([s.end for s in pool])
    while alive.any():
        k = int(np.flatnonzero(alive)[np.argmax(value[alive])])
        taken.append(Segment(int(starts[k]), int(ends[k]), classes[int(best[k])]))
        alive &= (ends <= starts[k]) | (starts >= ends[k])
    return sorted(taken)


def best_tiling(pool: Sequence[Segment], scores: np.ndarray, classes: Sequence[str], a: int,
                b: int, segment_cost: float = 0.0) -> list[Segment]:
    """The tiling of [a, b) by pool segments whose summed per-sample score is the highest: each segment
    counts its best class's score once per sample it covers (dynamic programming over the segments' ends).

    The greedy selection takes the single best-scoring segment first, whatever its length, so a short part
    that looks like a textbook skill (the press-down before a Slide or a Peg-in-hole: a Press) wins over the
    whole skill it belongs to, which scores a little lower. Here the whole skill wins when, sample for
    sample, it explains the interval better than its parts do; a Press that really precedes a Slide in the
    same contact stays, because the union of both scores worse as either. Each segment of the tiling costs
    `segment_cost` (score x samples), so a split must gain more than that: the segment SVM's scores of
    the candidates are close (they saturate at the votes), and a fragment that scores a little higher than
    the whole skill would otherwise still split it. Raises ValueError when the pool does not tile [a, b)
    (every keyframe's segment to the next keyframe is in an algorithm-2 pool)."""
    best = np.argmax(scores, axis=1) if len(pool) else np.zeros(0, int)
    value = scores[np.arange(len(pool)), best] if len(pool) else np.zeros(0)
    total: dict[int, float] = {a: 0.0}
    back: dict[int, int] = {}
    for k in sorted(range(len(pool)), key=lambda i: (pool[i].end, pool[i].start)):
        s = pool[k]
        if s.start not in total or not np.isfinite(value[k]) or s.end > b:
            continue
        v = total[s.start] + (s.end - s.start) * float(value[k]) - segment_cost
        if v > total.get(s.end, -np.inf):
            total[s.end], back[s.end] = v, k
    if b not in back:
        raise ValueError(f"the pool does not tile [{a}, {b})")
    out: list[Segment] = []
    pos = b
    while pos > a:
        k = back[pos]
        out.append(Segment(pool[k].start, pool[k].end, classes[int(best[k])]))
        pos = pool[k].start
    return out[::-1]


def merge_equal(segments: Sequence[Segment]) -> list[Segment]:
    """Join neighbours with the same label (and no gap between them)."""
    out: list[Segment] = []
    for s in segments:
        if out and out[-1].label == s.label and out[-1].end == s.start:
            out[-1] = Segment(out[-1].start, s.end, s.label)
        else:
            out.append(s)
    return out


def merge_short(segments: Sequence[Segment], min_len: int) -> list[Segment]:
    """Merge segments shorter than `min_len` samples (shortest first) into their neighbours: into both
    when they share a label, else split at the middle between them, else into the only neighbour.
    `segments` must tile an interval."""
    segs = merge_equal(segments)
    while len(segs) > 1:
        lengths = [s.end - s.start for s in segs]
        k = int(np.argmin(lengths))
        if lengths[k] >= min_len:
            break
        s = segs[k]
        prev = segs[k - 1] if k > 0 else None
        nxt = segs[k + 1] if k + 1 < len(segs) else None
        if prev is not None and nxt is not None and prev.label != nxt.label:
            mid = (s.start + s.end) // 2
            segs[k - 1:k + 2] = [Segment(prev.start, mid, prev.label), Segment(mid, nxt.end, nxt.label)]
        elif prev is not None:
            segs[k - 1:k + 1] = [Segment(prev.start, s.end, prev.label)]
        else:
            assert nxt is not None
            segs[k:k + 2] = [Segment(s.start, nxt.end, nxt.label)]
        segs = merge_equal(segs)
    return segs


def fill_uncovered(taken: Sequence[Segment], a: int, b: int, score: Scorer,
                   classes: Sequence[str], allowed: Callable[[int, int], np.ndarray] | None) -> list[Segment]:
    """Tile [a, b): each part no selected segment covers is scored as a segment of its own."""
    gaps: list[tuple[int, int]] = []
    pos = a
    for s in taken:
        if s.start > pos:
            gaps.append((pos, s.start))
        pos = s.end
    if pos < b:
        gaps.append((pos, b))
    if not gaps:
        return list(taken)
    sc = score(gaps)
    if allowed is not None:
        sc = np.where(np.stack([allowed(s, e) for s, e in gaps]), sc, -np.inf)
    filled = [Segment(s, e, classes[int(np.argmax(row))]) for (s, e), row in zip(gaps, sc, strict=True)]
    return sorted([*taken, *filled])


def combine_interval(sem: Sequence[Segment], dd: Sequence[Segment], a: int, b: int, score: Scorer,
                     classes: Sequence[str], min_len: int, contact: np.ndarray | None = None,
                     gate: str = "none", selection: str = "greedy", segment_cost: float = 0.0,
                     holding: bool = True) -> list[Segment]:
    """Move/contact skills of the interval [a, b) between gripper skills, from the semantic and the
    data-driven segments that cover it.

    `gate` uses the per-sample semantic Contact flag `contact` (whole recording): "none" (the thesis) lets
    any label win; "contact" forbids Move for a segment more than `MOVE_MAX_CONTACT` in contact (a wrench
    above the thresholds is never free motion, while the SVMs may see a light contact the flag misses; at
    "mostly", half, a Move spanning a whole real recording swallowed a third of it in contact) and contact
    skills for a segment holding more than `CONTACT_MAX_FREE` samples of free motion in a row; "both" also
    forbids contact labels for a segment that is mostly not in contact. Any gate forbids the `NEEDS_OBJECT`
    skills where the gripper holds nothing (`holding` False: the interval's HoldingObject flag).

    `selection`: "greedy" (the thesis) takes the best-scoring segments one by one without overlap and scores
    the parts left uncovered as segments of their own; "tiling" takes the tiling of the interval with the
    best summed per-sample score (`best_tiling`).
    """
    pool = segment_pool(keyframes(clip(sem, a, b)), keyframes(clip(dd, a, b)), b)
    spans = [(s.start, s.end) for s in pool]
    scores = score(spans)
    allowed = None
    if gate not in GATES:
        raise ValueError(f"unknown gate {gate!r}; expected one of {', '.join(GATES)}")
    if selection not in SELECTIONS:
        raise ValueError(f"unknown selection {selection!r}; expected one of {', '.join(SELECTIONS)}")
    if gate != "none" and contact is not None:
        contact_cls = np.array([is_contact(c) for c in classes])
        object_ok = np.array([holding or c not in NEEDS_OBJECT for c in classes])
        # the Contact flags' cumulative sum and the runs of free motion of [a, b) alone, in indices from a (an
        # interval's cost does not grow with the recording's length; the counts are the same integers)
        csum = np.concatenate([[0], np.cumsum(contact[a:b])])
        edges = np.diff(np.concatenate([[0], (~np.asarray(contact[a:b], bool)).astype(np.int8), [0]]))
        free_a, free_b = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # runs of free motion

        def allowed(s: int, e: int) -> np.ndarray:
            return _allowed_span(s - a, e - a, csum, free_a, free_b, contact_cls, object_ok, gate)

        mask = _allowed_spans(np.array(spans, dtype=np.int64).reshape(-1, 2) - a, csum, free_a, free_b,
                              contact_cls, object_ok, gate)
        scores = np.where(mask, scores, -np.inf)
    if selection == "tiling":
        return merge_short(best_tiling(pool, scores, classes, a, b, segment_cost), min_len)
    taken = greedy_select(pool, scores, classes)
    return merge_short(fill_uncovered(taken, a, b, score, classes, allowed), min_len)


def _allowed_span(s: int, e: int, csum: np.ndarray, free_a: np.ndarray, free_b: np.ndarray,
                  contact_cls: np.ndarray, object_ok: np.ndarray, gate: str) -> np.ndarray:
    """(n_classes,) the classes the gate of `combine_interval` allows for the span [s, e): `csum` the cumulative
    semantic Contact flags, [free_a, free_b) the runs of free motion."""
    share = (csum[e] - csum[s]) / max(1, e - s)
    ok = object_ok.copy()
    if share > MOVE_MAX_CONTACT:
        ok &= contact_cls
    longest_free = int(np.max(np.minimum(free_b, e) - np.maximum(free_a, s), initial=0))
    if longest_free > CONTACT_MAX_FREE:
        ok &= ~contact_cls
    if gate == "both" and share <= 0.5:
        ok &= ~contact_cls
    return ok


def _allowed_spans(spans: np.ndarray, csum: np.ndarray, free_a: np.ndarray, free_b: np.ndarray,
                   contact_cls: np.ndarray, object_ok: np.ndarray, gate: str, block: int = 1024) -> np.ndarray:
    """(len(spans), n_classes) `_allowed_span` of every span [s, e) at once (the same arithmetic; a pool's
    thousands of spans took a quarter of an offline segmentation one by one), spans in blocks so that spans x
    runs of free motion stay small."""
    s, e = spans[:, 0], spans[:, 1]
    share = (csum[e] - csum[s]) / np.maximum(1, e - s)
    longest_free = np.zeros(len(spans), dtype=np.int64)
    if len(free_a):
        for lo in range(0, len(spans), block):
            sb, eb = s[lo:lo + block, None], e[lo:lo + block, None]
            longest_free[lo:lo + block] = np.max(np.minimum(free_b, eb) - np.maximum(free_a, sb), axis=1, initial=0)
    ok = np.broadcast_to(object_ok, (len(spans), len(object_ok))).copy()
    ok[share > MOVE_MAX_CONTACT] &= contact_cls
    ok[longest_free > CONTACT_MAX_FREE] &= ~contact_cls
    if gate == "both":
        ok[share <= 0.5] &= ~contact_cls
    return ok


def gripper_intervals(sem: Sequence[Segment], n: int) -> list[tuple[int, int]]:
    """The intervals of [0, n) between the semantic gripper skills."""
    out: list[tuple[int, int]] = []
    pos = 0
    for s in sem:
        if s.label in GRIPPER_SKILLS:
            if s.start > pos:
                out.append((pos, s.start))
            pos = s.end
    if pos < n:
        out.append((pos, n))
    return out
