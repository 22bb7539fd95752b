"""How a simulated demonstration looks to the segmenter: tool-compensated wrench and its level per truth span.

Used by the tests (and by hand) to check that contact skills are above the thesis's Contact thresholds
(|F| > 5 N or |tau| > 2 Nm after tool compensation) and free-space moves below them. Compensation follows
the contract: f_c = f - m R^T g, tau_c = tau - com x (m R^T g), R the sensor (= tool-centre) orientation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.recording import Recording

FORCE_THRESHOLD = 5.0  # N, thesis section 3.1.1
TORQUE_THRESHOLD = 2.0  # Nm
_G = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class SpanLevel:
    """The compensated wrench over one ground-truth span."""

    label: str
    t_start: float
    t_end: float
    above: float  # share of samples with |F| > 5 N or |tau| > 2 Nm
    median_force: float  # N
    p99_force: float  # N
    max_force: float  # N


def compensated(rec: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, |F|, |tau|) of the tool-compensated wrench at the FT rate (pose and tool held from their last sample)."""
    if not len(rec.ft_t) or not len(rec.pose_t) or not rec.tools:
        raise ValueError("the recording needs robot/ft, robot/pose and robot/tool samples")
    t = rec.ft_t
    q = rec.pose[np.clip(np.searchsorted(rec.pose_t, t, side="right") - 1, 0, len(rec.pose_t) - 1), 3:]
    tool_t = np.array([tt for tt, _ in rec.tools])
    k = np.clip(np.searchsorted(tool_t, t, side="right") - 1, 0, len(tool_t) - 1)
    mass = np.array([tool["mass"] for _, tool in rec.tools], float)[k]
    com = np.array([tool["com"] for _, tool in rec.tools], float)[k]
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    # the third row of R is enough for R^T g (g along -z of the base)
    r_row_z = np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)
    weight = mass[:, None] * _G[2] * r_row_z
    force = rec.ft[:, :3] - weight
    torque = rec.ft[:, 3:] - np.cross(com, weight)
    return t, np.linalg.norm(force, axis=1), np.linalg.norm(torque, axis=1)


def span_levels(rec: Recording) -> list[SpanLevel]:
    """One `SpanLevel` per truth span of the recording (spans without samples are left out)."""
    t, f, tau = compensated(rec)
    out = []
    for s in rec.truth:
        m = (t >= s["t_start"]) & (t < s["t_end"])
        if not m.any():
            continue
        fm = f[m]
        out.append(SpanLevel(s["label"], float(s["t_start"]), float(s["t_end"]),
                             float(np.mean((fm > FORCE_THRESHOLD) | (tau[m] > TORQUE_THRESHOLD))),
                             float(np.median(fm)), float(np.percentile(fm, 99)), float(fm.max())))
    return out
