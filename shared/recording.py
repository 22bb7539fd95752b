"""One demonstration (or execution) in memory: the sensor streams as arrays, plus tool, pedals and truth.

A `Recording` is what the simulator produces, what MCAP and CSV files hold (see `shared.recording_files`),
and what the segmenter reads. It converts to and from the stream of contract messages
(`messages()` / `from_messages()`), so the live system and the files share one representation.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared import keys

#: the gripper reading assumed when a recording has none (ARCHITECTURE.md section 5): closed, holding
NO_GRIPPER_WIDTH = 0.0
NO_GRIPPER_STATUS = 1


@dataclass
class Recording:
    """Streams of one demonstration; times in seconds on the robot's clock, units as in section 3.

    ft:     (N, 6) raw wrench [fx, fy, fz, tx, ty, tz] in the sensor frame, tool weight not removed
    pose:   (M, 7) tool-centre pose [x, y, z, qw, qx, qy, qz] in the base frame
    grip:   (K, 2) [width 0..1, status -1/0/1]
    tools:  (t, {name, mass, com}) each time the tool in use is announced
    truth:  ground-truth skills {label, t_start, t_end} (simulation), in time order
    """

    ft_t: np.ndarray
    ft: np.ndarray
    pose_t: np.ndarray
    pose: np.ndarray
    grip_t: np.ndarray
    grip: np.ndarray
    tools: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    truth: list[dict[str, Any]] = field(default_factory=list)
    pedals: list[tuple[float, str]] = field(default_factory=list)
    states: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    extra: list[tuple[str, float, dict[str, Any]]] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def has_gripper(self) -> bool:
        return len(self.grip_t) > 0

    @property
    def t0(self) -> float:
        return float(min(a[0] for a in (self.ft_t, self.pose_t) if len(a)))

    @property
    def t1(self) -> float:
        return float(max(a[-1] for a in (self.ft_t, self.pose_t) if len(a)))

    @property
    def duration(self) -> float:
        return self.t1 - self.t0

    @property
    def tool(self) -> dict[str, Any] | None:
        """The first tool announced (the one in use at the start), or None."""
        return self.tools[0][1] if self.tools else None

    def gripper_or_default(self) -> tuple[np.ndarray, np.ndarray]:
        """(times, [width, status]) with the section-5 default (closed and holding) when there is none."""
        if self.has_gripper:
            return self.grip_t, self.grip
        t = np.array([self.t0, self.t1])
        return t, np.array([[NO_GRIPPER_WIDTH, NO_GRIPPER_STATUS]] * 2, dtype=float)

    def messages(self) -> Iterator[tuple[str, float, dict[str, Any]]]:
        """All contract messages (key, t, payload) in time order, as a live cell would publish them."""
        streams: list[Iterable[tuple[float, int, str, dict[str, Any]]]] = [
            ((float(t), 0, keys.ROBOT_FT, {"t": float(t), "f": w[:3].tolist(), "tau": w[3:].tolist()})
             for t, w in zip(self.ft_t, self.ft, strict=True)),
            ((float(t), 1, keys.ROBOT_POSE, {"t": float(t), "p": x[:3].tolist(), "q": x[3:].tolist()})
             for t, x in zip(self.pose_t, self.pose, strict=True)),
            ((float(t), 2, keys.ROBOT_GRIPPER, {"t": float(t), "width": float(g[0]), "status": int(g[1])})
             for t, g in zip(self.grip_t, self.grip, strict=True)),
            ((t, -1, keys.ROBOT_TOOL, dict(tool)) for t, tool in self.tools),
            ((t, 3, keys.TEACH_PEDAL, {"t": t, "pedal": p}) for t, p in self.pedals),
            ((t, 3, keys.TEACH_STATE, dict(s)) for t, s in self.states),
            ((float(s["t_end"]), 4, keys.SIM_TRUTH, dict(s)) for s in self.truth),
            ((t, 5, k, dict(m)) for k, t, m in self.extra),
        ]
        for t, _, key, msg in heapq.merge(*streams, key=lambda e: (e[0], e[1])):
            yield key, t, msg

    @classmethod
    def from_messages(cls, messages: Iterable[tuple[str, dict[str, Any]]],
                      meta: dict[str, Any] | None = None) -> Recording:
        """Collect (key, payload) messages (already validated) into a recording; unknown keys go to `extra`."""
        ft_t: list[float] = []
        ft: list[list[float]] = []
        pose_t: list[float] = []
        pose: list[list[float]] = []
        grip_t: list[float] = []
        grip: list[list[float]] = []
        rec = cls(*(np.empty(0),) * 6, meta=dict(meta or {}))
        last_t = 0.0
        for key, m in messages:
            if key == keys.ROBOT_FT:
                ft_t.append(m["t"])
                ft.append([*m["f"], *m["tau"]])
            elif key == keys.ROBOT_POSE:
                pose_t.append(m["t"])
                pose.append([*m["p"], *m["q"]])
            elif key == keys.ROBOT_GRIPPER:
                grip_t.append(m["t"])
                grip.append([m["width"], m["status"]])
            elif key == keys.ROBOT_TOOL:
                rec.tools.append((float(m.get("t", last_t)), {k: v for k, v in m.items() if k != "v"}))
            elif key == keys.TEACH_PEDAL:
                rec.pedals.append((m["t"], m["pedal"]))
            elif key == keys.TEACH_STATE:
                rec.states.append((m["t"], {k: v for k, v in m.items() if k != "v"}))
            elif key == keys.SIM_TRUTH:
                rec.truth.append({k: m[k] for k in ("label", "t_start", "t_end")})
            else:
                rec.extra.append((key, float(m.get("t", last_t)), m))
            last_t = float(m.get("t", last_t))
        rec.ft_t, rec.ft = np.asarray(ft_t, float), np.asarray(ft, float).reshape(-1, 6)
        rec.pose_t, rec.pose = np.asarray(pose_t, float), np.asarray(pose, float).reshape(-1, 7)
        rec.grip_t, rec.grip = np.asarray(grip_t, float), np.asarray(grip, float).reshape(-1, 2)
        rec.truth.sort(key=lambda s: s["t_start"])
        return rec
