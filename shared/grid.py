"""Input checks and the 50 Hz grid of a recording's robot streams (thesis 3.1.2), shared by the segmenter
and the tool estimator.

Every step is local in time: a grid sample depends only on the raw samples that bracket it, a derivative
only on its two neighbours. So the online segmenter can compute the grid piece by piece with the same
functions and get the same numbers as the offline run over the whole recording.

Assumptions (documented in README-segmenter.md):
- the FT sensor frame has the orientation of the tool-centre frame given by `robot/pose` (base frame,
  gravity along -z);
- a raw reading is `external + tool weight + bias`, the tool weight being `m * R^T [0, 0, -g]` with the
  torque `com x F_weight` (com in the sensor frame, `shared.physics.tool_weight_wrench`); each announced
  tool applies from its time on, the first one also before it; without any tool announcement the mass is
  taken as zero. (The bias is the segmenter's and the tool estimator's own estimate.)
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from shared.physics import tool_weight_wrench
from shared.recording import Recording

log = logging.getLogger(__name__)

RATE_HZ = 50.0
DT = 1.0 / RATE_HZ
#: raw samples further apart than this are a gap the recording cannot be resampled across
MAX_GAP_S = 0.25
#: a hand-guided robot at rest (a still moment: the sensor bias, a tool estimator's still window)
STILL_SPEED = 0.02  # m/s: a hand-guided robot at rest still trembles a little
STILL_OMEGA = 0.1  # rad/s
STILL_FORCE_STD = 0.5  # N


@dataclass
class Raw:
    """The raw streams of a recording as arrays (checked), the input of `grid_samples`."""

    ft_t: np.ndarray
    ft: np.ndarray
    pose_t: np.ndarray
    pose: np.ndarray
    grip_t: np.ndarray
    grip: np.ndarray
    tool_t: np.ndarray
    tool_mass: np.ndarray
    tool_com: np.ndarray


@dataclass
class Grid:
    """Samples on the 50 Hz grid before derivatives: times, weight-compensated wrench (bias not yet
    removed), pose and gripper."""

    t: np.ndarray  # (n,)
    wrench: np.ndarray  # (n, 6) sensor frame
    pos: np.ndarray  # (n, 3)
    quat: np.ndarray  # (n, 4) unit [w, x, y, z]
    width: np.ndarray  # (n,)
    status: np.ndarray  # (n,)

    def __len__(self) -> int:
        return len(self.t)

    def slice(self, a: int, b: int) -> Grid:
        return Grid(self.t[a:b], self.wrench[a:b], self.pos[a:b], self.quat[a:b], self.width[a:b],
                    self.status[a:b])


def _check_stream(name: str, t: np.ndarray, x: np.ndarray, width: int, required: bool,
                  max_gap: float | None = MAX_GAP_S) -> None:
    if len(t) == 0:
        if required:
            raise ValueError(f"recording has no {name} samples (channel missing or empty)")
        return
    if x.ndim != 2 or x.shape != (len(t), width):
        raise ValueError(f"{name}: expected {width} values per sample, got shape {x.shape}")
    if not np.all(np.isfinite(t)) or not np.all(np.isfinite(x)):
        bad = int(np.flatnonzero(~np.isfinite(x).all(axis=1) | ~np.isfinite(t))[0])
        raise ValueError(f"{name}: NaN or infinite value at sample {bad} (t={t[bad]!r})")
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0])
        raise ValueError(f"{name}: time does not increase at t={t[i + 1]:.4f} s (after {t[i]:.4f} s)")
    if required and max_gap is not None and np.any(dt > max_gap):
        i = int(np.flatnonzero(dt > max_gap)[0])
        raise ValueError(f"{name}: gap of {dt[i]:.3f} s at t={t[i]:.3f} s (more than {max_gap:g} s)")


def check_recording(rec: Recording, max_gap: float | None = MAX_GAP_S) -> Raw:
    """Check a recording's streams and return them as arrays; raise ValueError with one line if unusable.

    Handled, not refused: any sample rate (resampled), no gripper data (closed and holding, section 5),
    gripper samples at any spacing (each value held until the next), no tool (mass zero, logged).
    A gap in ft or pose longer than `max_gap` is refused; with `max_gap=None` it is bridged as any other
    spacing (the grid samples in it interpolated linearly between the samples around it, as the online
    segmenter does with samples lost on the way).
    """
    ft_t, ft = np.asarray(rec.ft_t, float), np.asarray(rec.ft, float)
    pose_t, pose = np.asarray(rec.pose_t, float), np.asarray(rec.pose, float)
    _check_stream("robot/ft", ft_t, ft.reshape(len(ft_t), -1) if ft.size else ft.reshape(0, 6), 6, True, max_gap)
    _check_stream("robot/pose", pose_t, pose.reshape(len(pose_t), -1) if pose.size else pose.reshape(0, 7),
                  7, True, max_gap)
    grip_t, grip = (np.asarray(a, float) for a in rec.gripper_or_default())
    _check_stream("robot/gripper", grip_t, grip.reshape(len(grip_t), -1), 2, False)
    qn = np.linalg.norm(pose[:, 3:], axis=1)
    if np.any(qn < 0.5) or np.any(qn > 1.5):
        i = int(np.flatnonzero((qn < 0.5) | (qn > 1.5))[0])
        raise ValueError(f"robot/pose: quaternion at t={pose_t[i]:.3f} s is not a unit quaternion")
    if min(ft_t[-1], pose_t[-1]) - max(ft_t[0], pose_t[0]) < 2 * DT:
        raise ValueError("robot/ft and robot/pose do not overlap in time for at least two 50 Hz samples")
    tool_t, mass, com = [], [], []
    for t, tool in rec.tools:
        try:
            m, c = float(tool["mass"]), np.asarray(tool["com"], float).reshape(3)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"robot/tool at t={t}: needs mass and com [x, y, z] ({e})") from None
        if not (np.isfinite(m) and np.all(np.isfinite(c)) and m >= 0):
            raise ValueError(f"robot/tool at t={t}: mass and com must be finite, mass >= 0")
        tool_t.append(float(t))
        mass.append(m)
        com.append(c)
    if not tool_t:
        log.warning("recording announces no tool: tool weight taken as zero")
        tool_t, mass, com = [-np.inf], [0.0], [np.zeros(3)]
    order = np.argsort(tool_t, kind="stable")
    return Raw(ft_t, ft, pose_t, pose, grip_t, grip, np.asarray(tool_t)[order], np.asarray(mass)[order],
               np.asarray(com).reshape(-1, 3)[order])


def grid_times(raw: Raw) -> np.ndarray:
    """The 50 Hz grid: from the later start of ft and pose to the earlier end, in steps of 20 ms."""
    t0 = max(raw.ft_t[0], raw.pose_t[0])
    t1 = min(raw.ft_t[-1], raw.pose_t[-1])
    return t0 + DT * np.arange(int(np.floor((t1 - t0) / DT + 1e-9)) + 1)


def norm_rows(x: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """The Euclidean norm of each row of a 2-D array: `np.linalg.norm(x, axis=1)`'s own reduction without
    its argument handling (which costs more than the sum for a few rows)."""
    return np.sqrt(np.add.reduce(x * x, axis=1, keepdims=keepdims))


def _interp_rows(t: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(values (n, k), bracket index j) of every column of `fp` at `t`: the arithmetic of `np.interp`
    (slope * (t - xp[j]) + fp[j] with the edge values held), all columns at once; xp[j] <= t < xp[j + 1]
    where t is inside, else the first or last pair."""
    if len(xp) < 2:
        return np.repeat(fp[:1], len(t), axis=0), np.zeros(len(t), np.intp)
    j = np.searchsorted(xp[1:-1], t, side="right")  # the knots t is past, edges held: in [0, len - 2]
    x0, x1, f0, f1 = xp[j], xp[j + 1], fp[j], fp[j + 1]
    out = (f1 - f0) / (x1 - x0)[:, None] * (t - x0)[:, None] + f0
    out = np.where((t >= x1)[:, None], f1, out)
    return np.where((t <= x0)[:, None], f0, out), j


def _interp_quat(t: np.ndarray, qt: np.ndarray, q: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Normalised linear interpolation between the bracketing raw quaternions q[j], q[j + 1] (normalised
    first, sign-aligned pairwise)."""
    if len(qt) < 2:
        return np.repeat(q[:1] / norm_rows(q[:1], keepdims=True), len(t), axis=0)
    a, b = q[j], q[j + 1]
    a = a / norm_rows(a, keepdims=True)
    b = b / norm_rows(b, keepdims=True)
    b = np.where((np.sum(a * b, axis=1) < 0)[:, None], -b, b)
    u = np.minimum(np.maximum((t - qt[j]) / (qt[j + 1] - qt[j]), 0.0), 1.0)[:, None]
    out = a + u * (b - a)
    return out / norm_rows(out, keepdims=True)


def _hold(t: np.ndarray, st: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The last value at or before each t (the first value before the first sample)."""
    return x[np.searchsorted(st[1:], t, side="right")]


def grid_samples(raw: Raw, t: np.ndarray) -> Grid:
    """The grid samples at times `t`: linear interpolation of wrench and position, normalised linear
    interpolation of the orientation, the gripper held, the tool weight removed (bias not yet).

    Each grid sample depends only on the raw samples that bracket it, with the same arithmetic whatever
    the number of samples asked for, so the online segmenter gets the offline numbers piece by piece."""
    ft, _ = _interp_rows(t, raw.ft_t, raw.ft)
    pos, j = _interp_rows(t, raw.pose_t, raw.pose[:, :3])
    quat = _interp_quat(t, raw.pose_t, raw.pose[:, 3:], j)
    grip = _hold(t, raw.grip_t, raw.grip)
    k = np.searchsorted(raw.tool_t[1:], t, side="right")  # as `_hold`
    wrench = ft - tool_weight_wrench(quat, raw.tool_mass[k], raw.tool_com[k])
    return Grid(t, wrench, pos, quat, grip[:, 0].copy(), grip[:, 1].copy())


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _rotvec_between(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Rotation vectors (base frame) of the rotations taking qa to qb."""
    inv = qa * np.array([1.0, -1.0, -1.0, -1.0])
    rel = _quat_mul(qb, inv)
    rel = np.where((rel[:, :1] < 0), -rel, rel)
    s = norm_rows(rel[:, 1:])
    angle = 2 * np.arctan2(s, rel[:, 0])
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)
    return rel[:, 1:] * scale[:, None]


def derivatives(pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and angular velocity: central differences inside, one-sided at both ends."""
    n = len(pos)
    vel = np.zeros_like(pos)
    omega = np.zeros_like(pos)
    if n < 2:
        return vel, omega
    vel[1:-1] = (pos[2:] - pos[:-2]) / (2 * DT)
    vel[0] = (pos[1] - pos[0]) / DT
    vel[-1] = (pos[-1] - pos[-2]) / DT
    # the central differences and the two one-sided ones in one call (row by row, the same numbers)
    rv = _rotvec_between(np.concatenate([quat[:-2], quat[:1], quat[-2:-1]]),
                         np.concatenate([quat[2:], quat[1:2], quat[-1:]]))
    omega[1:-1] = rv[:-2] / (2 * DT)
    omega[0] = rv[-2] / DT
    omega[-1] = rv[-1] / DT
    return vel, omega


