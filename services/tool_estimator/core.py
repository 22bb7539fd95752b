"""The live tool estimator: the static gravity least squares of `services.tool_estimator.estimation` fed
sample by sample, with payload changes, recognition, naming and the calibration motion. No Zenoh here.

Samples are buffered per stream; `update()` takes the stretch every stream has passed, finds its still
windows with the offline code (`raw_grid`, `gripper_spans`, `still_windows`), and files them into spans
of constant payload. A span ends at a gripper event (a Pick or a Place: the fingers moved; the trembles
of fingers settling on an object make no span of their own), at the start of a demonstration (the tool may
have been swapped before it), or, outside demonstrations (a tool is swapped between them, not during one:
within one only a Pick or a Place changes the payload), when two consecutive still windows agree with each
other and not with its payload (a negative apparent mass is a press, never a payload). The first
`start_grace_s` of a demonstration count as outside it. A new payload holds from where the fingers closed
on it, or, lighter, from where they started to open (`robot/tool`'s `t`).

A span's payload is fitted with the sensor bias prior (a tared sensor, or the bias of the last
calibration) and published once its mass is known well enough; a span with the same payload as the one
before it (a Close Gripper on nothing) is merged back into it, one with the payload of an earlier span (the
tool again after a Place) is fitted with that span's windows too. The estimate is recognised among the
registry's tools; an unknown one can be named (`name_current`) and is added to the registry.

The calibration motion (`start_calibration`): the still windows of the current span from then on are
fitted without any prior until they determine mass, centre of mass and the sensor bias on their own
(orientations diverse enough, uncertainties below `CalibrationGoal`); the bias becomes the prior of
every later fit.
"""

from __future__ import annotations

import bisect
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.tool_estimator.estimation import (
    CONSENSUS_KG,
    MIN_WINDOWS,
    SAME_MASS_MAX,
    SAME_MASS_MIN,
    SAME_MASS_SIGMA,
    STILL_WINDOW,
    TARED,
    WIDTH_RATE_MAX,
    BiasPrior,
    LoadEstimate,
    NotIdentifiable,
    StaticFit,
    StillWindows,
    fit_static,
    gripper_spans,
    raw_grid,
    still_windows,
)
from services.tool_estimator.registry import (
    UNKNOWN,
    Recognition,
    RegisteredTool,
    add_tool,
    distance,
    recognise,
    save_registry,
    tool_message,
)
from shared import keys
from shared.grid import DT
from shared.recording import Recording
from shared.streams import Stream

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of the live estimator."""

    update_every_s: float = 0.25  # robot time between two looks at the new samples
    overlap_s: float = 0.5  # how far back a still window may start that reaches into the new stretch
    max_mass_std: float = 0.02  # kg: a span's payload is published once its mass is known this well
    republish_mass: float = 0.003  # kg: a refined estimate is published again when its mass moved by more
    republish_com: float = 0.002  # m: ... or its centre of mass
    change_windows: int = 2  # disagreeing still windows (agreeing with each other) that make a tool change
    start_grace_s: float = 1.5  # s: the start of a demonstration counts as outside it (a tool just swapped)
    max_span_windows: int = 300  # still windows kept per span (the first and the latest)
    gripper: bool = True  # the robot publishes robot/gripper (else: no gripper events)


@dataclass(frozen=True)
class CalibrationGoal:
    """When the calibration motion has done its job (relative mass std, com std per axis, windows)."""

    mass_rel_std: float = 0.002
    com_std: float = 0.0005  # m
    min_windows: int = 2 * MIN_WINDOWS


#: the bias prior after a calibration is never tighter than this (N, Nm): the sensor drifts a little
CALIBRATED_FLOOR = np.array([0.01] * 3 + [0.0008] * 3)


@dataclass
class Span:
    """A stretch of constant payload: its still windows and its current estimate."""

    t_start: float
    reason: str  # "start", "gripper", "demonstration", "change", "calibration"
    t_open: float | None = None  # the start of the gripper motion that began the span (a release drops there)
    t_hold: float | None = None  # when the fingers held an object during that motion (a grasp weighs from there)
    t: list[float] = field(default_factory=list)
    gravity: list[np.ndarray] = field(default_factory=list)
    wrench: list[np.ndarray] = field(default_factory=list)
    load: LoadEstimate | None = None
    recognition: Recognition | None = None
    name: str | None = None  # given by the person (overrides the recognition)
    published: dict[str, Any] | None = None
    pooled: bool = False  # took in the windows of an earlier span with the same payload

    def add(self, t: float, g: np.ndarray, w: np.ndarray, keep: int) -> None:
        self.t.append(t)
        self.gravity.append(g)
        self.wrench.append(w)
        if len(self.t) > keep:  # keep the first (the consensus reference) and the latest
            for lst in (self.t, self.gravity, self.wrench):
                del lst[1]

    def windows(self, since: float = -np.inf) -> StillWindows:
        k = np.asarray(self.t) >= since
        return StillWindows(np.asarray(self.t)[k], np.asarray(self.gravity).reshape(-1, 3)[k],
                            np.asarray(self.wrench).reshape(-1, 6)[k], np.zeros(int(k.sum()), int))

    @property
    def tool_name(self) -> str:
        if self.name is not None:
            return self.name
        return self.recognition.name if self.recognition is not None else UNKNOWN


@dataclass
class Calibration:
    """A calibration motion under way (or finished: `fit` set)."""

    t_start: float
    goal: CalibrationGoal
    fit: StaticFit | None = None
    last_error: str = "no still moment yet"
    n_windows: int = 0


def apparent_mass(gravity: np.ndarray, wrench: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """The mass a still window's force says hangs on the sensor (signed, kg)."""
    g = np.atleast_2d(gravity)
    f = np.atleast_2d(wrench)[:, :3] - bias[:3]
    return np.sum(f * g, axis=1) / np.sum(g**2, axis=1)


def same_payload(a: LoadEstimate, b: LoadEstimate) -> bool:
    """Masses that do not differ significantly (as the offline merge of spans decides)."""
    sigma = float(np.hypot(a.mass_std, b.mass_std))
    return abs(a.mass - b.mass) < min(SAME_MASS_MIN + SAME_MASS_SIGMA * sigma, SAME_MASS_MAX)


class LiveToolEstimator:
    """Incremental tool estimation over the robot streams (see the module text)."""

    def __init__(self, registry: list[RegisteredTool], registry_path: Path | None = None,
                 config: EstimatorConfig | None = None, bias_prior: BiasPrior = TARED) -> None:
        self.registry = list(registry)
        self.registry_path = registry_path
        self.config = config or EstimatorConfig()
        self.bias_prior = bias_prior
        self._ft, self._pose = Stream.of(keys.ROBOT_FT), Stream.of(keys.ROBOT_POSE)
        self._grip = Stream.of(keys.ROBOT_GRIPPER)
        self._moving = False
        self._motion_start = -np.inf
        self._holding_since = np.inf
        #: payload boundaries not yet turned into spans, by time: (t, "gripper", motion start, holding since) at
        #: the end of a gripper motion, (t, "demonstration", t, t) at the start of a recording
        self._boundaries: list[tuple[float, str, float, float]] = []
        self._processed = -np.inf  # still windows are found up to here
        self._window_end = -np.inf  # the end of the last still window filed
        self.spans: list[Span] = []
        self.recording = False
        self._recording_since = -np.inf
        #: consecutive still windows (t, gravity, wrench) of the current span disagreeing with its payload
        self._run: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.calibration: Calibration | None = None
        self.counters: dict[str, int] = {"windows": 0, "spans": 0, "changes": 0, "merged": 0, "skipped_chunks": 0}

    # ---- input ------------------------------------------------------------------------------------------
    def push_ft(self, t: float, f: list[float], tau: list[float]) -> None:
        self._ft.append([t, *f, *tau])

    def push_pose(self, t: float, p: list[float], q: list[float]) -> None:
        self._pose.append([t, *p, *q])

    def push_gripper(self, t: float, width: float, status: int) -> None:
        prev_t, prev = (self._grip.last, self._grip.values[-1].tolist()) if self._grip.n else (None, None)
        if not self._grip.append([t, width, float(status)]):
            return
        rate = abs(width - prev[0]) / (t - prev_t) if prev is not None else 0.0
        moving = status == 0 or rate > WIDTH_RATE_MAX
        if status == 1 and (prev is None or prev[1] != 1):
            self._holding_since = t
        elif status != 1:
            self._holding_since = np.inf
        if moving and not self._moving:
            self._motion_start = prev_t if prev_t is not None else t
        if self._moving and not moving:
            bisect.insort(self._boundaries,
                          (t, "gripper", self._motion_start, min(max(self._holding_since, self._motion_start), t)))
        self._moving = moving

    def set_recording(self, recording: bool, t: float) -> None:
        """`teach/state`: a demonstration is recorded (from robot time t on) or not."""
        if recording and not self.recording:
            self._recording_since = t
            bisect.insort(self._boundaries, (t, "demonstration", t, t))
        self.recording = recording

    def _in_demonstration(self, t: float) -> bool:
        return self.recording and t >= self._recording_since + self.config.start_grace_s

    # ---- state ------------------------------------------------------------------------------------------
    @property
    def current(self) -> Span | None:
        return self.spans[-1] if self.spans else None

    def estimate(self) -> Span | None:
        """The newest span with an estimate good enough to publish."""
        for s in reversed(self.spans):
            if s.load is not None and s.load.mass_std <= self.config.max_mass_std:
                return s
        return None

    def message(self, span: Span) -> dict[str, Any]:
        """The `robot/tool` payload of a span's estimate, from the time the payload holds."""
        assert span.load is not None
        return tool_message(span.load, span.tool_name, self._holds_from(span))

    def _holds_from(self, span: Span) -> float:
        i = next((k for k, s in enumerate(self.spans) if s is span), 0)
        before = next((s.load for s in reversed(self.spans[:i]) if s.load is not None), None)
        if span.t_open is None or before is None or span.load is None:
            return span.t_start
        if span.load.mass < before.mass:
            return span.t_open
        return span.t_hold if span.t_hold is not None else span.t_start

    # ---- processing -------------------------------------------------------------------------------------
    def update(self) -> list[dict[str, Any]]:
        """Look at the samples every stream has passed; the `robot/tool` messages to publish now."""
        streams = [self._ft.last, self._pose.last] + ([self._grip.last] if self.config.gripper else [])
        limit = min(streams) - 2 * DT
        if not np.isfinite(limit) or limit - self._processed < self.config.update_every_s:
            return []
        start = max(self._processed - self.config.overlap_s, self._window_end)
        for w in self._windows(start - DT, limit):
            if w[0] >= start - DT - 1e-9:  # the stretch's grid may start a sample early: one may overlap
                self._file(*w)
                self._window_end = w[0] + STILL_WINDOW * DT
        while self._boundaries and self._boundaries[0][0] <= limit:
            self._boundary(*self._boundaries.pop(0))
        self._processed = limit
        for s in (self._ft, self._pose, self._grip):
            s.forget_before(limit - self.config.overlap_s - 1.0)
        self._refit()
        return self._to_publish()

    def _windows(self, t0: float, t1: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
        def window(s: Stream) -> np.ndarray:
            rows = s.since(t0)
            return rows[rows[:, 0] <= t1]  # (a copy: the stream is trimmed in place later)

        ft, pose = window(self._ft), window(self._pose)
        grip = window(self._grip) if self.config.gripper else np.empty((0, 3))
        try:
            rec = Recording(ft[:, 0], ft[:, 1:], pose[:, 0], pose[:, 1:], grip[:, 0], grip[:, 1:],
                            tools=[(t0, {"mass": 0.0, "com": [0.0, 0.0, 0.0]})])  # raw: no weight removed
            grid = raw_grid(rec)
        except ValueError as e:  # a gap in the streams (dropped samples), too short a stretch
            self.counters["skipped_chunks"] += 1
            log.debug("stretch %.2f..%.2f s skipped: %s", t0, t1, e)
            return []
        win = still_windows(grid, gripper_spans(grid), STILL_WINDOW)
        end = win.t + STILL_WINDOW * DT
        return [(float(t), g, w) for t, g, w, e in zip(win.t, win.gravity, win.wrench, end, strict=True) if e <= t1]

    def _boundary(self, t: float, kind: str, t_open: float, t_hold: float) -> None:
        """A gripper motion ended, or a demonstration started (the tool may have been swapped before it): a
        new span (merged back if it shows the payload before it), unless the current one has no still moment
        yet (fingers settling on an object, trembling: the same payload change). Still windows after a
        demonstration's start filed before it was heard of (Zenoh keeps no order across keys) move along."""
        cur = self.current
        if cur is not None and cur.reason in ("gripper", "demonstration") and not cur.t:
            return
        span = self._new_span(t, kind)
        if kind == "gripper":
            span.t_open, span.t_hold = t_open, t_hold
        elif cur is not None:
            late = [i for i, tw in enumerate(cur.t) if tw >= t]
            for i in late:
                span.add(cur.t[i], cur.gravity[i], cur.wrench[i], self.config.max_span_windows)
            for i in reversed(late):
                for lst in (cur.t, cur.gravity, cur.wrench):
                    del lst[i]

    def _new_span(self, t: float, reason: str) -> Span:
        span = Span(t, reason)
        self.spans.append(span)
        self._run = []
        self.counters["spans"] += 1
        if len(self.spans) > 50:
            del self.spans[0]
        return span

    def _file(self, t: float, g: np.ndarray, w: np.ndarray) -> None:
        """One new still window into the span it belongs to."""
        self.counters["windows"] += 1
        while self._boundaries and self._boundaries[0][0] <= t:
            self._boundary(*self._boundaries.pop(0))
        span = self.current or self._new_span(t, "start")
        span.add(t, g, w, self.config.max_span_windows)
        if span.load is None:
            return
        a = float(apparent_mass(g, w, self.bias_prior.mean)[0])
        if abs(a - span.load.mass) <= CONSENSUS_KG or a < -CONSENSUS_KG or self._in_demonstration(t):
            self._run = []
            return
        self._run.append((t, g, w))
        masses = apparent_mass(np.asarray([r[1] for r in self._run]), np.asarray([r[2] for r in self._run]),
                               self.bias_prior.mean)
        if masses.max() - masses.min() > CONSENSUS_KG:
            self._run = self._run[-1:]
            return
        if len(self._run) >= self.config.change_windows:
            self._split(span)

    def _split(self, span: Span) -> None:
        """A payload change without a gripper event: the disagreeing windows start a span of their own."""
        new = Span(self._run[0][0], "change")
        for t, g, w in self._run:
            new.add(t, g, w, self.config.max_span_windows)
        moved = {t for t, _, _ in self._run}
        for i in reversed([i for i, t in enumerate(span.t) if t in moved]):
            for lst in (span.t, span.gravity, span.wrench):
                del lst[i]
        self.spans.append(new)
        self._run = []
        self.counters["changes"] += 1
        self.counters["spans"] += 1
        log.info("payload changed without a gripper event at t=%.2f (%.3f kg -> about %.3f kg)", new.t_start,
                 span.load.mass if span.load else float("nan"),
                 float(np.median(apparent_mass(np.asarray(new.gravity), np.asarray(new.wrench),
                                               self.bias_prior.mean))))

    def _fit(self, span: Span, since: float = -np.inf, prior: BiasPrior | None | bool = True) -> StaticFit:
        return fit_static(span.windows(since), self.bias_prior if prior is True else prior or None)

    def _refit(self) -> None:
        span = self.current
        if span is None or not span.t:
            return
        try:
            span.load = self._fit(span).loads[0]
        except NotIdentifiable as e:
            log.debug("span at %.2f s: %s", span.t_start, e)
            return
        span.recognition = recognise(span.load, self.registry)
        prev = self.spans[-2] if len(self.spans) > 1 else None
        if (prev is not None and prev.load is not None and span.reason in ("gripper", "demonstration")
                and span.name is None and same_payload(prev.load, span.load)):
            # the same payload as before the gripper event (nothing grasped or nothing released): one span
            for t, g, w in zip(span.t, span.gravity, span.wrench, strict=True):
                prev.add(t, g, w, self.config.max_span_windows)
            self.spans.pop()
            self.counters["merged"] += 1
            try:
                prev.load = self._fit(prev).loads[0]
                prev.recognition = recognise(prev.load, self.registry)
            except NotIdentifiable:
                pass
        elif span.reason in ("gripper", "demonstration") and not span.pooled:
            self._pool(span)
        self._calibrate_step()

    def _pool(self, span: Span) -> None:
        """A payload seen before (the tool again after a Place): fit with that span's windows too."""
        assert span.load is not None
        for prev in reversed(self.spans[:-2]):
            if prev.load is not None and prev.t and same_payload(prev.load, span.load):
                span.t[:0], span.gravity[:0], span.wrench[:0] = prev.t, prev.gravity, prev.wrench
                span.pooled = True
                try:
                    span.load = self._fit(span).loads[0]
                    span.recognition = recognise(span.load, self.registry)
                except NotIdentifiable:
                    pass
                return

    def _to_publish(self) -> list[dict[str, Any]]:
        span = self.estimate()
        if span is None:
            return []
        msg = self.message(span)
        old = span.published
        if old is not None and old["name"] == msg["name"] and abs(old["mass"] - msg["mass"]) <= \
                self.config.republish_mass and np.linalg.norm(np.subtract(old["com"], msg["com"])) <= \
                self.config.republish_com:
            return []
        span.published = msg
        return [msg]

    # ---- the calibration motion -------------------------------------------------------------------------
    def start_calibration(self, goal: CalibrationGoal | None = None) -> None:
        """From the newest sample on, fit the still windows without a prior until they determine everything."""
        self.calibration = Calibration(max(self._ft.last, self._processed), goal or CalibrationGoal())

    def _calibrate_step(self) -> None:
        cal, span = self.calibration, self.current
        if cal is None or cal.fit is not None or span is None:
            return
        since = max(cal.t_start, span.t_start)  # a payload change restarts the calibration's windows
        win = span.windows(since)
        cal.n_windows = len(win)
        if len(win) < cal.goal.min_windows:
            cal.last_error = f"{len(win)} still orientations so far, need at least {cal.goal.min_windows}"
            return
        try:
            fit = fit_static(win, None)
        except NotIdentifiable as e:
            cal.last_error = str(e)
            return
        load = fit.loads[0]
        if load.mass_std > cal.goal.mass_rel_std * load.mass or load.com_std.max() > cal.goal.com_std:
            cal.last_error = (f"not determined well enough yet (mass +- {load.mass_std * 1000:.1f} g, com +- "
                              f"{load.com_std.max() * 1000:.1f} mm): tilt the tool further, in two directions")
            return
        cal.fit = fit
        self.bias_prior = BiasPrior(fit.bias, np.maximum(fit.bias_std, CALIBRATED_FLOOR))
        span.load = load
        span.recognition = recognise(load, self.registry)
        span.reason = "calibration"
        log.info("calibrated: %.4f kg, com %s mm, bias %s", load.mass, np.round(load.com * 1000, 1).tolist(),
                 np.round(fit.bias, 4).tolist())

    def calibration_result(self) -> dict[str, Any]:
        """The calibration's outcome as a reply map (ValueError if it has not succeeded)."""
        cal, span = self.calibration, self.current
        if cal is None or cal.fit is None or span is None:
            raise ValueError("no calibration has succeeded")
        load = cal.fit.loads[0]
        return {**tool_message(load, span.tool_name, span.t_start),
                "bias": [round(float(b), 5) for b in cal.fit.bias],
                "bias_std": [round(float(b), 6) for b in cal.fit.bias_std],
                "n_windows": cal.n_windows, "cond": [round(c, 1) for c in cal.fit.cond],
                "distance": round(span.recognition.distance, 2) if span.recognition else None}

    # ---- naming an unknown tool -------------------------------------------------------------------------
    def name_current(self, name: str) -> dict[str, Any]:
        """Add the current estimate to the registry under `name` (saved if the registry has a path); the
        renamed `robot/tool` message. ValueError if there is no estimate, it is a known tool, or the name is
        taken."""
        span = self.estimate()
        if span is None:
            raise ValueError("no tool estimate yet: move the robot through a few still poses first")
        if span.tool_name != UNKNOWN:
            raise ValueError(f"the tool in use is already known as {span.tool_name!r}")
        assert span.load is not None
        self.registry = add_tool(self.registry, name, span.load)
        if self.registry_path is not None:
            save_registry(self.registry, self.registry_path)
        span.name = name.strip()
        msg = self.message(span)
        span.published = msg
        log.info("tool %r added to the registry (%.4f kg)", span.name, span.load.mass)
        return msg

    def agreement(self, announced: dict[str, Any]) -> float | None:
        """The recognition distance between the current estimate and a tool the cell announced."""
        span = self.estimate()
        if span is None or span.load is None:
            return None
        other = RegisteredTool(str(announced.get("name", "")), float(announced["mass"]),
                               tuple(float(c) for c in announced["com"]))  # type: ignore[arg-type]
        return distance(span.load, other)

    def summary(self) -> dict[str, Any]:
        """The current state for health and `tool/current`."""
        span = self.estimate()
        out: dict[str, Any] = {"spans": len(self.spans), "bias_prior": "calibrated" if self.bias_prior is not TARED
                               else "tared", **self.counters}
        if span is not None:
            out["tool"] = self.message(span)
            out["tool"]["reason"] = span.reason
            out["tool"]["n_windows"] = span.load.n_windows if span.load else 0
            if span.recognition is not None:
                out["tool"]["nearest"] = span.recognition.nearest
                out["tool"]["distance"] = round(span.recognition.distance, 2)
        if self.calibration is not None:
            c = self.calibration
            out["calibration"] = {"done": c.fit is not None, "n_windows": c.n_windows,
                                  **({} if c.fit is not None else {"waiting_for": c.last_error})}
        return out
