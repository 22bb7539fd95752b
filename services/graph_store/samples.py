"""The recorded samples a stored skill carries for execution: buffering, slicing, joining, compact bytes.

Samples live in a `shared.recording.Recording` (ft (N,6), pose (M,7), grip (K,2), with their times, and the
tools announced). `DemoBuffer` collects the robot streams of one demonstration compactly; `slice_samples`
cuts one skill's span out of it; `join_samples` concatenates merged skills' samples; `to_blobs` /
`from_blobs` give the raw float64 little-endian form the store keeps (one blob per array, rows implied
by the column count); `samples_msg` is the list form of the `skills/<index>` reply.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from shared import keys
from shared.demo_samples import COLUMNS, STREAMS, from_blobs, to_blobs
from shared.recording import Recording
from shared.streams import WIDTH, Rows, sample_row

__all__ = ["COLUMNS", "STREAMS", "DemoBuffer", "empty_samples", "from_blobs", "join_samples", "samples_msg",
           "slice_samples", "to_blobs", "tool_at", "tool_info"]


def empty_samples() -> Recording:
    return Recording(*(np.empty((0,) if c == 1 else (0, c)) for c in COLUMNS.values()))


class DemoBuffer:
    """The robot streams of one demonstration: the samples with t0 <= t <= t1 (t1 once the recording
    ended), whatever order they arrive in relative to `teach/state` (Zenoh keeps the order per key only).
    Each stream comes in time order (the service's `time_checked` subscriptions, `shared.clock`), on the time
    line `line` (the robot's clock restarts: a new line, whose samples belong to other buffers).

    Unlike `shared.streams.Stream`, the rows need not increase in time: a stream whose line the clock moves
    back alone (its first samples were off) keeps both parts, and `add_earlier` appends earlier samples
    after later ones; `recording()` sorts them. Every sample of the demonstration is kept."""

    def __init__(self, demo_id: str, t0: float, tool: dict[str, Any] | None = None,
                 max_samples: int = 1_000_000, line: int = 0) -> None:
        self.demo_id = demo_id
        self.t0 = t0
        self.line = line
        self.t1: float | None = None
        self.max_samples = max_samples  # per stream; later samples are dropped and counted
        self.rows: dict[str, Rows] = {k: Rows(w) for k, w in WIDTH.items()}  # rows [t, values...]
        self.seen: dict[str, float] = {}  # per stream: the latest time seen, kept or not
        self.tools: list[tuple[float, dict[str, Any]]] = [(t0, tool)] if tool is not None else []
        #: the samples before this time are missing (nobody held them when this buffer joined late); None: none
        self.missing_until: float | None = None

    def first(self) -> float | None:
        """The time of the earliest ft or pose sample held (None: none yet)."""
        times = [float(self.rows[k].view[:, 0].min()) for k in (keys.ROBOT_FT, keys.ROBOT_POSE) if self.rows[k].n]
        return min(times) if times else None

    def first_per_stream(self, default: float | None = None) -> dict[str, float]:
        """Per times array name of a Recording (ft_t, pose_t, grip_t): the earliest sample held, else `default`
        (where the demonstration was heard of: a stream's later samples are still on their way)."""
        out = {}
        for key, (tname, _) in zip(WIDTH, STREAMS, strict=True):
            rows = self.rows[key]
            out[tname] = float(rows.view[:, 0].min()) if rows.n else (math.inf if default is None else default)
        return out

    def add_earlier(self, rec: Recording) -> int:
        """Take the samples of `rec` with t0 <= t (another service's copy of what this buffer missed, all
        earlier than what it holds); returns how many. The rows need no order: `recording()` sorts them."""
        n = 0
        for key, (tname, vname) in zip(WIDTH, STREAMS, strict=True):
            t, v = getattr(rec, tname), getattr(rec, vname)
            keep = t >= self.t0
            if self.t1 is not None:
                keep &= t <= self.t1
            block = np.column_stack([t[keep], v[keep]]) if keep.any() else np.empty((0, WIDTH[key]))
            self.rows[key].extend(block)
            if len(block):
                self.seen[key] = max(self.seen.get(key, -math.inf), float(block[-1, 0]))
            n += len(block)
        for t, tool in rec.tools:
            if not any(tt == t for tt, _ in self.tools):
                self.tools.append((t, tool))
        self.tools.sort(key=lambda e: e[0])
        return n

    def close(self, t1: float) -> None:
        """The recording ended at `t1`: later samples are not part of it."""
        self.t1 = t1 if self.t1 is None else min(self.t1, t1)

    def offer(self, key: str, msg: Mapping[str, Any]) -> str | None:
        """Take one validated message of `robot/ft|pose|gripper|tool` if it belongs to the recording;
        else say why not: "outside" (before t0 or after t1), "full" (the stream holds `max_samples`)."""
        if key == keys.ROBOT_TOOL:
            if self.t1 is not None:
                return "outside"
            self.tools.append((float(msg.get("t", max(self.seen.values(), default=self.t0))), tool_info(msg)))
            return None
        t = float(msg["t"])
        self.seen[key] = max(self.seen.get(key, t), t)
        if t < self.t0 or (self.t1 is not None and t > self.t1):
            return "outside"
        rows = self.rows[key]
        if rows.n >= self.max_samples:
            return "full"
        rows.append(sample_row(key, msg))
        return None

    def complete(self, until: float) -> bool:
        """True once every stream seen has reached time `until` (each stream arrives in order, so none
        of its samples before `until` is still on its way)."""
        return bool(self.seen) and all(t >= until for t in self.seen.values())

    def __len__(self) -> int:
        return sum(rows.n for rows in self.rows.values())

    def recording(self) -> Recording:
        def split(key: str) -> tuple[np.ndarray, np.ndarray]:
            a = self.rows[key].view
            # in time order already, but for a stream whose line the clock moved back alone (its first samples
            # were off): slicing needs sorted times
            a = a[np.argsort(a[:, 0], kind="stable")]
            return a[:, 0].copy(), a[:, 1:].copy()

        ft_t, ft = split(keys.ROBOT_FT)
        pose_t, pose = split(keys.ROBOT_POSE)
        grip_t, grip = split(keys.ROBOT_GRIPPER)
        return Recording(ft_t, ft, pose_t, pose, grip_t, grip, tools=list(self.tools),
                         meta={"demo_id": self.demo_id})


def tool_info(msg: Mapping[str, Any]) -> dict[str, Any]:
    """The tool fields worth keeping (`robot/tool` without the transport's extras)."""
    return {k: v for k, v in msg.items() if k not in ("v", "_key", "t")}


def tool_at(rec: Recording, t: float) -> dict[str, Any] | None:
    """The tool in use at time `t`: the last one announced at or before `t`, else the first announced."""
    chosen = None
    for tt, tool in rec.tools:
        if tt <= t or chosen is None:
            chosen = tool
    return chosen


def slice_samples(rec: Recording, t_start: float, t_end: float) -> Recording:
    """The samples with t_start <= t <= t_end of every stream, and the tool in use at t_start."""
    out: dict[str, np.ndarray] = {}
    for tname, vname in STREAMS:
        t = getattr(rec, tname)
        lo, hi = np.searchsorted(t, t_start, "left"), np.searchsorted(t, t_end, "right")
        out[tname], out[vname] = t[lo:hi].copy(), getattr(rec, vname)[lo:hi].copy()
    tool = tool_at(rec, t_start)
    return Recording(**out, tools=[(t_start, tool)] if tool is not None else [])


def join_samples(parts: Sequence[Recording]) -> Recording:
    """Concatenate in order; a sample whose time is not after the previous part's last is dropped (a
    boundary sample both neighbours hold). The tool is the first part's."""
    if not parts:
        return empty_samples()
    out: dict[str, np.ndarray] = {}
    for tname, vname in STREAMS:
        ts, vs, last = [], [], -np.inf
        for p in parts:
            t, v = getattr(p, tname), getattr(p, vname)
            keep = t > last
            ts.append(t[keep])
            vs.append(v[keep])
            if len(t):
                last = max(last, float(t[-1]))
        out[tname], out[vname] = np.concatenate(ts), np.concatenate(vs)
    tools = next((p.tools[:1] for p in parts if p.tools), [])
    return Recording(**out, tools=list(tools))


def samples_msg(rec: Recording | None) -> dict[str, Any]:
    """The samples part of the `skills/<index>` reply: arrays as (nested) lists of floats, and the tool."""
    rec = rec if rec is not None else empty_samples()
    msg: dict[str, Any] = {name: getattr(rec, name).tolist() for name in COLUMNS}
    msg["tool"] = rec.tools[0][1] if rec.tools else None
    return msg
