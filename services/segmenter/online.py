"""Online segmentation (thesis 3.1.4): the same core, fed one message at a time.

`OnlineSegmenter.push(key, msg)` takes the contract messages (`robot/ft`, `robot/pose`, `robot/gripper`,
`robot/tool`) in arrival order and returns an `OnlineUpdate` whenever the skill list changes:

- the semantic result at once: each 50 Hz sample is computed as soon as every stream has a later raw
  sample, and stepped through the state machine;
- while the semantic segmentation is in a contact skill, the segment SVM's guess of which contact skill
  it is (status `predicting`), renewed every `GUESS_EVERY` samples; its work is spread over the next few
  samples (the feature inputs of the new samples, then each block of features), so no sample carries all of it;
- when a gripper skill ends, the combined segmentation of the interval before it (status `final`): the
  gripper skills are fixed lines, so that interval is solved exactly as the offline run solves it;
- `finish()` solves the rest and returns the same `Segmentation` as `core.segment_recording` for the
  recording the messages make up.

Every piece is computed once, as its inputs arrive: the new grid samples from the raw samples around them,
the feature inputs (`features.sample_channels`) of new grid samples when a guess or an interval needs them.
Both are the offline numbers exactly (each value depends only on its neighbours, with the same arithmetic),
which `tests/unit/test_segmenter_online_incremental.py` checks.

Samples lost on the way (a gap of more than `shared.grid.MAX_GAP_S` in `robot/ft` or `robot/pose`) are bridged:
the grid samples in the gap are interpolated linearly between the samples around it, as for any spacing, and
the gap is listed in `gaps` (the offline `check_recording` refuses such a recording unless `max_gap=None`,
which bridges it the same way).

The sensor bias is estimated from the first still moment (see `resample.estimate_bias`); until it is
known (at most `BIAS_SEARCH_S` seconds) no semantic result is produced.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.segmenter import combined as cb
from services.segmenter.core import (
    Segmentation,
    SegmenterConfig,
    assemble,
    combine_range,
    contact_scores,
    data_driven,
    holds_object,
    support_distances,
)
from services.segmenter.features import HALF, N_CHANNELS, sample_channels, window_feature_blocks
from services.segmenter.model import SegmentationModel, SvmArrays
from services.segmenter.resample import estimate_bias, signals
from services.segmenter.semantic import (
    Segment,
    SemanticStateMachine,
    compute_flags,
    contact_from_levels,
    fill_gaps,
)
from shared import keys
from shared.grid import DT, MAX_GAP_S, Grid, Raw, grid_samples
from shared.recording import NO_GRIPPER_STATUS, NO_GRIPPER_WIDTH, Recording
from shared.skills import CONTACT, GRIPPER_SKILLS, is_contact
from shared.streams import Rows, Stream, sample_row

#: the contact guess looks at most this far back (samples)
GUESS_SPAN = 150
#: the guess is renewed every this many samples (10 Hz is enough for a label on the page)
GUESS_EVERY = 5
BIAS_CHECK_EVERY = 10


@dataclass
class OnlineUpdate:
    """The skill list now: [{label, t_start, t_end, status}], status predicting / preliminary / final."""

    rev: int
    skills: list[dict[str, Any]]


class _OvrScores:
    """`SvmArrays.decision` for a few rows with the one-vs-one votes and margins summed by two matrix
    products (the pair loop of `model._votes_and_margins` costs more than the SVM for one row)."""

    def __init__(self, svm: SvmArrays) -> None:
        self.svm = svm
        self.contact = [i for i, c in enumerate(svm.classes) if is_contact(c)]  # the contact skills' columns
        n = len(svm.classes)
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
        self._first, self._second = np.zeros((len(pairs), n)), np.zeros((len(pairs), n))
        for k, (i, j) in enumerate(pairs):
            self._first[k, i] = self._second[k, j] = 1.0
        self._sign = self._first - self._second

    def __call__(self, x: np.ndarray) -> np.ndarray:
        dec = self.svm.ovo(x)
        if len(self.svm.classes) == 2:
            return np.stack([-dec[:, 0], dec[:, 0]], axis=1)
        win = dec >= 0
        votes = win @ self._first + ~win @ self._second
        conf = dec @ self._sign
        return votes + conf / (3 * (np.abs(conf) + 1))


class OnlineSegmenter:
    """Incremental segmentation of one demonstration (see the module text)."""

    def __init__(self, model: SegmentationModel, config: SegmenterConfig | None = None,
                 has_gripper: bool = True) -> None:
        self.model = model
        self.config = config or SegmenterConfig()
        self.has_gripper = has_gripper
        self._ft, self._pose = Stream.of(keys.ROBOT_FT, MAX_GAP_S), Stream.of(keys.ROBOT_POSE, MAX_GAP_S)
        self._grip = Stream.of(keys.ROBOT_GRIPPER)
        self._streams = {keys.ROBOT_FT: self._ft, keys.ROBOT_POSE: self._pose, keys.ROBOT_GRIPPER: self._grip}
        #: (key, time before, length in s) of each gap bridged in robot/ft or robot/pose, in arrival order
        self.gaps: list[tuple[str, float, float]] = []
        self._tools: list[tuple[float, float, np.ndarray]] = []
        self._tool_arrays = (np.array([-np.inf]), np.zeros(1), np.zeros((1, 3)))  # time order, as `_raw` needs
        self._last_t = -np.inf
        self._grid = Rows(1 + 6 + 3 + 4 + 2)
        self._t0: float | None = None
        self._bias: np.ndarray | None = None
        self._machine = SemanticStateMachine(self.config.contact_ends_on_gripper)
        self._flagged = 0  # grid samples stepped through the state machine
        self._prev_holding = False
        self._levels = Rows(2)  # per grid sample: above the contact thresholds, above the release levels
        self._run_from = 0  # the run of samples above the release levels that sample `_flagged` is in starts here
        self._contact: list[bool] = []
        self._holding: list[bool] = []
        self._channels = Rows(N_CHANNELS)  # the feature inputs of the grid samples, filled when needed
        self._sem: list[Segment] = []
        self._guesses: dict[int, tuple[int, str]] = {}  # contact start -> (sample of the guess, label)
        self._guessing: Iterator[None] | None = None  # the guess under way (see `_guess`)
        self._ovr: _OvrScores | None = None  # the segment SVM's scores for the guess
        self._final: list[list[Segment]] = []
        self._solved_to = 0  # end of the last gripper skill: the next interval starts there
        self._final_to = 0  # the combined result is final up to here
        self._pending: list[tuple[int, int, int]] = []  # (interval start, end, end of its gripper skill)
        self._dirty = False
        self._skills: list[dict[str, Any]] = []
        self._done: tuple[tuple[int, int], list[dict[str, Any]]] = ((0, 0), [])  # the final skills, cached
        self.rev = 0

    # ----------------------------------------------------------------------------------------- input
    def push(self, key: str, msg: dict[str, Any], t: float | None = None) -> OnlineUpdate | None:
        """One validated contract message; `t` is its time where the payload has none (`robot/tool`)."""
        mt = float(msg["t"]) if "t" in msg else (self._last_t if t is None else float(t))
        stream = self._streams.get(key)
        if stream is not None:
            self._append(stream, sample_row(key, msg), key)
        elif key == keys.ROBOT_TOOL:
            self._tools.append((mt, float(msg["mass"]), np.asarray(msg["com"], float)))
            order = np.argsort([x[0] for x in self._tools], kind="stable")
            self._tool_arrays = (np.array([self._tools[i][0] for i in order]),
                                 np.array([self._tools[i][1] for i in order]),
                                 np.array([self._tools[i][2] for i in order]).reshape(-1, 3))
        else:
            return None
        self._last_t = max(self._last_t, mt)
        self._advance(final=False)
        return self._update() if self._dirty else None

    def _append(self, stream: Stream, values: list[float], key: str) -> None:
        if not all(map(math.isfinite, values)):
            raise ValueError(f"{key}: NaN or infinite value at t={values[0]}")
        n_gaps = len(stream.gaps)
        if not stream.append(values):
            raise ValueError(f"{key}: time does not increase at t={values[0]:.4f} s")
        if len(stream.gaps) > n_gaps:
            self.gaps.append((key, *stream.gaps[-1]))

    def _raw(self, t_from: float) -> Raw:
        """The raw samples from just before `t_from` on (all the grid samples from there need)."""
        def tail(rows: Stream) -> np.ndarray:
            v = rows.view
            return v[max(int(np.searchsorted(v[:, 0], t_from, side="right")) - 2, 0):]
        ft, pose = tail(self._ft), tail(self._pose)
        if self.has_gripper and self._grip.n:
            grip = tail(self._grip)
        else:
            grip = np.array([[t_from, NO_GRIPPER_WIDTH, NO_GRIPPER_STATUS]])
        return Raw(ft[:, 0], ft[:, 1:], pose[:, 0], pose[:, 1:], grip[:, 0], grip[:, 1:], *self._tool_arrays)

    # ------------------------------------------------------------------------------------ processing
    def _grid_view(self) -> Grid:
        g = self._grid.view
        return Grid(g[:, 0], g[:, 1:7], g[:, 7:10], g[:, 10:14], g[:, 14], g[:, 15])

    def _advance(self, final: bool) -> None:
        """Compute the grid samples the raw data allow, then the semantic steps and the ready intervals."""
        if not (self._ft.n and self._pose.n):
            return
        if self._t0 is None:
            self._t0 = max(self._ft.view[0, 0], self._pose.view[0, 0])
        limit = min(self._ft.last, self._pose.last)
        if self.has_gripper and not final:
            limit = min(limit, self._grip.last)
        k0 = self._grid.n
        if limit < self._t0 or not final and self._t0 + DT * k0 >= limit:
            return  # no new grid sample: nothing else can have changed
        # a sample is computed once every stream has a later one (finally: up to the common end)
        if final:
            k1 = math.floor((limit - self._t0) / DT + 1e-9) + 1  # as `shared.grid.grid_times`
        else:
            k1 = max(math.ceil((limit - self._t0) / DT), 0)
            while k1 > 0 and self._t0 + DT * (k1 - 1) >= limit:
                k1 -= 1
            while self._t0 + DT * k1 < limit:
                k1 += 1
        if k1 > k0:
            t = self._t0 + DT * np.arange(k0, k1)
            g = grid_samples(self._raw(float(t[0])), t)
            self._grid.extend(np.column_stack([g.t, g.wrench, g.pos, g.quat, g.width, g.status]))
        # the bias search is exact whenever it is asked (see `estimate_bias`), so ask every 10 samples
        if self._bias is None and (final or (k1 > k0 and k1 // BIAS_CHECK_EVERY > k0 // BIAS_CHECK_EVERY)):
            bias, _, decided = estimate_bias(self._grid_view())
            if decided or final:
                self._bias = bias
        if self._bias is not None:
            self._step_semantic(final)
            self._solve_ready(final)

    def _step_semantic(self, final: bool) -> None:
        rule = self.config.contact
        n = self._grid.n
        if n > self._levels.n:
            high, low = rule.levels(self._grid.view[self._levels.n:n, 1:7] - self._bias)
            self._levels.extend(np.column_stack([high, low]))
        a, b = self._flagged, n if final else n - rule.delay()
        if b <= a:
            return
        s = self._run_from  # the contact rule looks back to the start of the run sample `a` is in
        high, low = (self._levels.view[s:n, 0] > 0.5), (self._levels.view[s:n, 1] > 0.5)
        mine = low[a - s:b - s]
        # no contact without a wrench above the release levels (most of the time: no look-back needed)
        contact = contact_from_levels(high, low, rule.lookahead)[a - s:b - s] if mine.any() else mine
        below = np.flatnonzero(~mine)
        if len(below):
            self._run_from = a + int(below[-1]) + 1
        g = self._grid.view[a:b]
        flags = compute_flags(g[:, 14], g[:, 15], contact, self._prev_holding)
        self._prev_holding = bool(flags.holding[-1])
        self._contact.extend(flags.contact.tolist())
        self._holding.extend(flags.holding.tolist())
        for i, row in enumerate(zip(*flags, strict=True)):
            seg = self._machine.step(a + i, tuple(bool(x) for x in row))
            if seg is None:
                continue
            self._sem.append(seg)
            if seg.label in GRIPPER_SKILLS:
                self._pending.append((self._solved_to, seg.start, seg.end))
                self._solved_to = seg.end
        self._flagged = b
        self._dirty = True

    def _signals_to(self, b: int) -> tuple[np.ndarray, Any]:
        sig = signals(self._grid_view().slice(0, b), self._bias)
        return sample_channels(sig), sig

    def _channels_to(self, end: int) -> np.ndarray:
        """The feature inputs of grid samples [0, end), end < n: each computed once, from its neighbours as
        in the whole recording."""
        m = self._channels.n
        if end > m:
            lo = max(m - 1, 0)
            sig = signals(self._grid_view().slice(lo, end + 1), self._bias)
            self._channels.extend(sample_channels(sig)[m - lo:end - lo])
        return self._channels.view[:end]

    def _solve_ready(self, final: bool) -> None:
        """Solve the intervals before finished gripper skills whose windows have all their samples."""
        n = self._grid.n
        while self._pending:
            a, b, grip_end = self._pending[0]
            if not final and b + HALF + 1 > n:
                return
            self._pending.pop(0)
            if b > a:
                self._final.append(self._solve(a, b, n if final else b + HALF + 1, final))
            self._final_to = grip_end

    def _solve(self, a: int, b: int, upto: int, final: bool) -> list[Segment]:
        # before the end, sample upto - 1 is only a margin: the windows of [a, b) end before it
        channels = self._signals_to(upto)[0] if final else self._channels_to(upto - 1)
        lo = max(a - HALF, 0)
        labels, scores = data_driven(self.model, channels[lo:], a - lo, b - lo, first=lo == 0,
                                     last=final and upto >= self._grid.n)
        sem = fill_gaps(self._sem, b)
        contact = np.asarray(self._contact[:upto], bool)
        return combine_range(self.model, self.config, channels, sem, cb.runs(labels, offset=a), scores, contact,
                             a, b, np.asarray(self._holding[:upto], bool))

    # -------------------------------------------------------------------------------------- output
    def _guess(self, start: int) -> Iterator[None]:
        """The segment SVM's best contact skill for the contact from `start` to the latest interior sample,
        stored in `_guesses` for the sample it was due at; in steps of similar cost (about 0.1 ms) on
        consecutive samples, fewer than `GUESS_EVERY`: the derived signals of the samples since the last
        guess; their feature inputs and tsfresh's features; table 3.3's; the directional ones and the SVM."""
        due, end = self._flagged, self._grid.n - 1
        first = max(start, end - GUESS_SPAN)
        if self._ovr is None or self._ovr.svm is not self.model.segment:
            self._ovr = _OvrScores(self.model.segment)
        label = CONTACT
        if end - first >= 2 and self._ovr.contact:
            m = self._channels.n
            lo = max(m - 1, 0)
            sig = signals(self._grid_view().slice(lo, end + 1), self._bias) if end > m else None
            yield
            if sig is not None and self._channels.n == m:  # (an interval solve may have filled them meanwhile)
                self._channels.extend(sample_channels(sig)[m - lo:end - lo])
            win = self._channels_to(end)[first:end].T[None]
            *blocks, last = window_feature_blocks(self.model.variant)
            parts = []
            for block in blocks:
                parts.append(block(win))
                yield
            scores = self._ovr(np.concatenate([*parts, last(win)], axis=1))[0]
            classes = self.model.segment.classes
            held = np.asarray(self._holding[first:end], bool)
            empty = self.config.object_rule and not holds_object(held, 0, len(held))
            cands = [i for i in self._ovr.contact if not (empty and classes[i] in cb.NEEDS_OBJECT)]
            label = classes[max(cands or self._ovr.contact, key=lambda i: scores[i])]
        self._guesses[start] = (due, label)

    def _step_guess(self) -> None:
        if self._guessing is not None and next(self._guessing, StopIteration) is StopIteration:
            self._guessing = None

    def _skill(self, seg: Segment, status: str) -> dict[str, Any]:
        assert self._t0 is not None
        return {"label": seg.label, "t_start": round(self._t0 + DT * seg.start, 4),
                "t_end": round(self._t0 + DT * seg.end, 4), "status": status}

    def skills(self) -> list[dict[str, Any]]:
        """The current skill list (what `graph/preliminary` shows)."""
        if self._t0 is None or self._bias is None:
            return []
        self._step_guess()
        if self._done[0] != (len(self._final), self._final_to):
            done = assemble([s for s in self._sem if s.end <= self._final_to], self._final)
            self._done = ((len(self._final), self._final_to), [self._skill(s, "final") for s in done])
        out = [dict(s) for s in self._done[1]]
        for s in self._sem:
            if s.start >= self._final_to:
                label = self._guesses.get(s.start, (0, s.label))[1] if s.label == CONTACT else s.label
                out.append(self._skill(Segment(s.start, s.end, label), "preliminary"))
        active = self._machine.finish(self._flagged)
        if active is not None:
            label = active.label
            if label == CONTACT:
                at, label = self._guesses.get(active.start, (-GUESS_EVERY, CONTACT))
                if self._flagged - at >= GUESS_EVERY and self._guessing is None:
                    self._guessing = self._guess(active.start)
                    self._guesses[active.start] = (self._flagged, label)  # due: the next one is GUESS_EVERY on
                    self._step_guess()
                    label = self._guesses[active.start][1]
            out.append(self._skill(active, "predicting"))
            out[-1]["label"] = label
        return out

    def _update(self) -> OnlineUpdate | None:
        self._dirty = False
        skills = self.skills()
        if skills == self._skills:
            return None
        self._skills = skills
        self.rev += 1
        return OnlineUpdate(self.rev, skills)

    def recording(self, t_end: float | None = None) -> Recording:
        """The raw samples taken in so far (up to `t_end`), as the Recording the offline segmenter reads."""
        end = np.inf if t_end is None else t_end

        ft, pose = self._ft.upto(end), self._pose.upto(end)
        grip = self._grip.upto(end) if self.has_gripper else np.empty((0, 3))
        tools = [(t, {"mass": m, "com": c.tolist()}) for t, m, c in self._tools if t <= end]
        return Recording(ft[:, 0], ft[:, 1:], pose[:, 0], pose[:, 1:], grip[:, 0], grip[:, 1:], tools=tools)

    def finish(self) -> Segmentation:
        """The end of the demonstration: the whole combined result, equal to the offline one."""
        if not (self._ft.n and self._pose.n):
            raise ValueError("no robot/ft and robot/pose samples were received")
        self._advance(final=True)
        n = self._grid.n
        if n < 2:
            raise ValueError("robot/ft and robot/pose do not overlap in time for at least two 50 Hz samples")
        last = self._machine.finish(n)
        if last is not None:
            self._sem.append(last)
        self._pending.append((self._solved_to, n, n))
        self._solved_to = n
        self._solve_ready(final=True)
        sem = fill_gaps(self._sem, n)
        channels, sig = self._signals_to(n)
        dd = cb.runs(data_driven(self.model, channels)[0])
        assert self._t0 is not None
        return Segmentation(float(self._t0), n, sem, dd, assemble(sem, self._final), {"bias": sig.bias.tolist()},
                            contact_scores(self.model, channels, assemble(sem, self._final),
                                           np.asarray(self._holding, bool) if self.config.object_rule else None),
                            support_distances(self.model, channels, assemble(sem, self._final)))
