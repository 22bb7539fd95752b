"""Online segmentation (thesis 3.1.4): the same core, fed one message at a time.

`OnlineSegmenter.push(key, msg)` takes the contract messages (`robot/ft`, `robot/pose`, `robot/gripper`,
`robot/tool`) in arrival order and returns an `OnlineUpdate` whenever the skill list changes:

- the semantic result at once: each 50 Hz sample is computed as soon as every stream has a later raw
  sample, and stepped through the state machine;
- while the semantic segmentation is in a contact skill, the segment SVM's guess of which contact skill
  it is (status `predicting`);
- when a gripper skill ends, the combined segmentation of the interval before it (status `final`): the
  gripper skills are fixed lines, so that interval is solved exactly as the offline run solves it;
- `finish()` solves the rest and returns the same `Segmentation` as `core.segment_recording` for the
  recording the messages make up.

The sensor bias is estimated from the first still moment (see `resample.estimate_bias`); until it is
known (at most `BIAS_SEARCH_S` seconds) no semantic result is produced.
"""

from __future__ import annotations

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
)
from services.segmenter.features import HALF, sample_channels, segment_features
from services.segmenter.model import SegmentationModel
from services.segmenter.resample import (
    DT,
    Grid,
    Raw,
    estimate_bias,
    grid_samples,
    signals,
)
from services.segmenter.semantic import (
    Segment,
    SemanticStateMachine,
    compute_flags,
    contact_from_levels,
    fill_gaps,
)
from shared import keys
from shared.recording import NO_GRIPPER_STATUS, NO_GRIPPER_WIDTH, Recording
from shared.skills import CONTACT, GRIPPER_SKILLS, is_contact

#: the contact guess looks at most this far back (samples)
GUESS_SPAN = 150
#: the guess is renewed every this many samples (10 Hz is enough for a label on the page)
GUESS_EVERY = 5
BIAS_CHECK_EVERY = 10


class _Rows:
    """A growing 2-D float array (amortised doubling)."""

    def __init__(self, width: int) -> None:
        self._a = np.empty((256, width))
        self.n = 0

    def append(self, row: list[float]) -> None:
        if self.n == len(self._a):
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._a[self.n] = row
        self.n += 1

    def extend(self, rows: np.ndarray) -> None:
        while self.n + len(rows) > len(self._a):
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._a[self.n:self.n + len(rows)] = rows
        self.n += len(rows)

    @property
    def view(self) -> np.ndarray:
        return self._a[:self.n]


@dataclass
class OnlineUpdate:
    """The skill list now: [{label, t_start, t_end, status}], status predicting / preliminary / final."""

    rev: int
    skills: list[dict[str, Any]]


class OnlineSegmenter:
    """Incremental segmentation of one demonstration (see the module text)."""

    def __init__(self, model: SegmentationModel, config: SegmenterConfig | None = None,
                 has_gripper: bool = True) -> None:
        self.model = model
        self.config = config or SegmenterConfig()
        self.has_gripper = has_gripper
        self._ft, self._pose, self._grip = _Rows(7), _Rows(8), _Rows(3)
        self._tools: list[tuple[float, float, np.ndarray]] = []
        self._last_t = -np.inf
        self._grid = _Rows(1 + 6 + 3 + 4 + 2)
        self._t0: float | None = None
        self._bias: np.ndarray | None = None
        self._machine = SemanticStateMachine(self.config.contact_ends_on_gripper)
        self._flagged = 0  # grid samples stepped through the state machine
        self._prev_holding = False
        self._levels = _Rows(2)  # per grid sample: above the contact thresholds, above the release levels
        self._contact: list[bool] = []
        self._sem: list[Segment] = []
        self._guesses: dict[int, tuple[int, str]] = {}  # contact start -> (sample of the guess, label)
        self._final: list[list[Segment]] = []
        self._solved_to = 0  # end of the last gripper skill: the next interval starts there
        self._final_to = 0  # the combined result is final up to here
        self._pending: list[tuple[int, int, int]] = []  # (interval start, end, end of its gripper skill)
        self._dirty = False
        self._skills: list[dict[str, Any]] = []
        self.rev = 0

    # ----------------------------------------------------------------------------------------- input
    def push(self, key: str, msg: dict[str, Any], t: float | None = None) -> OnlineUpdate | None:
        """One validated contract message; `t` is its time where the payload has none (`robot/tool`)."""
        mt = float(msg["t"]) if "t" in msg else (self._last_t if t is None else float(t))
        if key == keys.ROBOT_FT:
            self._append(self._ft, [mt, *msg["f"], *msg["tau"]], key)
        elif key == keys.ROBOT_POSE:
            self._append(self._pose, [mt, *msg["p"], *msg["q"]], key)
        elif key == keys.ROBOT_GRIPPER:
            self._append(self._grip, [mt, float(msg["width"]), float(msg["status"])], key)
        elif key == keys.ROBOT_TOOL:
            self._tools.append((mt, float(msg["mass"]), np.asarray(msg["com"], float)))
        else:
            return None
        self._last_t = max(self._last_t, mt)
        self._advance(final=False)
        return self._update() if self._dirty else None

    def _append(self, rows: _Rows, row: list[float], key: str) -> None:
        if not np.all(np.isfinite(row)):
            raise ValueError(f"{key}: NaN or infinite value at t={row[0]}")
        if rows.n and row[0] <= rows.view[-1, 0]:
            raise ValueError(f"{key}: time does not increase at t={row[0]:.4f} s")
        rows.append(row)

    def _raw(self, t_from: float) -> Raw:
        """The raw samples from just before `t_from` on (all the grid samples from there need)."""
        def tail(rows: _Rows) -> np.ndarray:
            v = rows.view
            return v[max(int(np.searchsorted(v[:, 0], t_from, side="right")) - 2, 0):]
        ft, pose = tail(self._ft), tail(self._pose)
        if self.has_gripper and self._grip.n:
            grip = tail(self._grip)
        else:
            grip = np.array([[t_from, NO_GRIPPER_WIDTH, NO_GRIPPER_STATUS]])
        tools = self._tools or [(-np.inf, 0.0, np.zeros(3))]
        order = np.argsort([x[0] for x in tools], kind="stable")
        return Raw(ft[:, 0], ft[:, 1:], pose[:, 0], pose[:, 1:], grip[:, 0], grip[:, 1:],
                   np.array([tools[i][0] for i in order]), np.array([tools[i][1] for i in order]),
                   np.array([tools[i][2] for i in order]).reshape(-1, 3))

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
        ends = [self._ft.view[-1, 0], self._pose.view[-1, 0]]
        if self.has_gripper and not final:
            ends.append(self._grip.view[-1, 0] if self._grip.n else -np.inf)
        limit = min(ends)
        if limit < self._t0:
            return
        k0 = self._grid.n
        # a sample is computed once every stream has a later one (finally: up to the common end)
        if final:
            k1 = int(np.floor((limit - self._t0) / DT + 1e-9)) + 1  # as `resample.grid_times`
        else:
            k1 = max(int(np.ceil((limit - self._t0) / DT)), 0)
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
        high, low = (self._levels.view[:, 0] > 0.5), (self._levels.view[:, 1] > 0.5)
        before = np.flatnonzero(~low[:a])
        s = int(before[-1]) + 1 if len(before) else 0  # the contact rule looks back to this run's start
        contact = contact_from_levels(high[s:n], low[s:n], rule.lookahead)[a - s:b - s]
        g = self._grid.view[a:b]
        flags = compute_flags(g[:, 14], g[:, 15], contact, self._prev_holding)
        self._prev_holding = bool(flags.holding[-1])
        self._contact.extend(flags.contact.tolist())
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
        channels, _ = self._signals_to(upto)
        lo = max(a - HALF, 0)
        labels, scores = data_driven(self.model, channels[lo:], a - lo, b - lo, first=lo == 0,
                                     last=final and upto >= self._grid.n)
        sem = fill_gaps(self._sem, b)
        contact = np.asarray(self._contact[:upto], bool)
        return combine_range(self.model, self.config, channels, sem, cb.runs(labels, offset=a), scores, contact,
                             a, b)

    # -------------------------------------------------------------------------------------- output
    def _guess(self, start: int) -> str:
        """The segment SVM's best contact skill for the contact from `start` to the latest interior sample."""
        end = self._grid.n - 1
        start = max(start, end - GUESS_SPAN)
        if end - start < 2:
            return CONTACT
        sig = signals(self._grid_view().slice(max(start - 1, 0), end + 1), self._bias)
        ch = sample_channels(sig)[1 if start > 0 else 0:-1]
        scores = self.model.segment.decision(segment_features(ch, [(0, len(ch))], self.model.variant))[0]
        allowed = [i for i, c in enumerate(self.model.segment.classes) if is_contact(c)]
        return self.model.segment.classes[max(allowed, key=lambda i: scores[i])] if allowed else CONTACT

    def _skill(self, seg: Segment, status: str) -> dict[str, Any]:
        assert self._t0 is not None
        return {"label": seg.label, "t_start": round(self._t0 + DT * seg.start, 4),
                "t_end": round(self._t0 + DT * seg.end, 4), "status": status}

    def skills(self) -> list[dict[str, Any]]:
        """The current skill list (what `graph/preliminary` shows)."""
        if self._t0 is None or self._bias is None:
            return []
        done = assemble([s for s in self._sem if s.end <= self._final_to], self._final)
        out = [self._skill(s, "final") for s in done]
        for s in self._sem:
            if s.start >= self._final_to:
                label = self._guesses.get(s.start, (0, s.label))[1] if s.label == CONTACT else s.label
                out.append(self._skill(Segment(s.start, s.end, label), "preliminary"))
        active = self._machine.finish(self._flagged)
        if active is not None:
            label = active.label
            if label == CONTACT:
                at, label = self._guesses.get(active.start, (-GUESS_EVERY, CONTACT))
                if self._flagged - at >= GUESS_EVERY:
                    label = self._guess(active.start)
                    self._guesses[active.start] = (self._flagged, label)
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

        def upto(rows: _Rows) -> np.ndarray:
            v = rows.view
            return v[v[:, 0] <= end] if len(v) else v

        ft, pose = upto(self._ft), upto(self._pose)
        grip = upto(self._grip) if self.has_gripper else np.empty((0, 3))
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
                            contact_scores(self.model, channels, assemble(sem, self._final)))
