"""The segmenter's input: the 50 Hz grid of a recording (`shared.grid`) with the sensor bias removed, and
the derived signals (thesis 3.1.2).

The bias is the residual of the weight-compensated wrench in the first still moment (0.4 s with the tool
and gripper at rest, a steady wrench below the contact thresholds, so a Press does not count) within the
first `BIAS_SEARCH_S` seconds, assumed to be in free space; without one the bias is zero. Like the grid,
every step is local in time, so the online segmenter gets the offline numbers piece by piece.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from services.segmenter.semantic import contact_flag
from shared.grid import (
    DT,
    MAX_GAP_S,
    STILL_FORCE_STD,
    STILL_OMEGA,
    STILL_SPEED,
    Grid,
    check_recording,
    derivatives,
    grid_samples,
    grid_times,
)
from shared.physics import rotation_matrices
from shared.recording import Recording

log = logging.getLogger(__name__)

#: the bias is looked for in this first part of a recording (then the online segmenter need not wait long)
BIAS_SEARCH_S = 5.0
BIAS_WINDOW = 20  # samples: 0.4 s


@dataclass
class Signals:
    """Everything the segmentation reads, one row per 50 Hz sample."""

    t: np.ndarray  # (n,)
    wrench: np.ndarray  # (n, 6) compensated, sensor frame
    force_base: np.ndarray  # (n, 3) compensated force in the base frame
    torque_base: np.ndarray  # (n, 3)
    pos: np.ndarray  # (n, 3)
    vel: np.ndarray  # (n, 3) base frame
    omega: np.ndarray  # (n, 3) base frame
    euler: np.ndarray  # (n, 3) roll, pitch, yaw (ZYX)
    width: np.ndarray  # (n,)
    status: np.ndarray  # (n,)
    bias: np.ndarray  # (6,)

    def __len__(self) -> int:
        return len(self.t)


def euler_zyx(quat: np.ndarray) -> np.ndarray:
    """(n, 3) roll, pitch, yaw of unit quaternions."""
    w, x, y, z = quat.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=1)


def estimate_bias(grid: Grid) -> tuple[np.ndarray, float | None, bool]:
    """(bias, time of the still moment used or None, decided): the mean compensated wrench over the first
    0.4 s within the first `BIAS_SEARCH_S` s where tool and gripper are at rest and the force is steady.

    `grid` may be the beginning of a recording (online): `decided` says the answer cannot change with more
    samples (a still moment found away from the end, or the search span covered); the answer for a whole
    recording is always final.
    """
    n_search = int(round(BIAS_SEARCH_S / DT))
    n = min(len(grid), n_search)
    decided = len(grid) >= n_search
    if n < BIAS_WINDOW + 2:
        return np.zeros(6), None, decided
    g = grid.slice(0, n)
    vel, omega = derivatives(g.pos, g.quat)
    still = ((np.linalg.norm(vel, axis=1) < STILL_SPEED) & (np.linalg.norm(omega, axis=1) < STILL_OMEGA)
             & (g.status != 0))
    # a still contact (a Press) is no free space: the bias is far below the contact thresholds
    still &= ~contact_flag(g.wrench)
    still[1:] &= np.diff(g.width) == 0
    still[0] = False  # a one-sided derivative
    ok = np.lib.stride_tricks.sliding_window_view(still[:n - 1], BIAS_WINDOW).all(axis=1)
    if ok.any():
        forces = np.lib.stride_tricks.sliding_window_view(g.wrench[:n - 1, :3], BIAS_WINDOW, axis=0)
        ok &= np.all(forces.std(axis=2) < STILL_FORCE_STD, axis=1)
    if ok.any():
        i = int(np.argmax(ok))
        return g.wrench[i:i + BIAS_WINDOW].mean(axis=0), float(g.t[i]), True
    return np.zeros(6), None, decided


def signals(grid: Grid, bias: np.ndarray) -> Signals:
    """The derived signals of grid samples, with the bias removed."""
    wrench = grid.wrench - bias
    rot = rotation_matrices(grid.quat)
    force_base = np.einsum("nij,nj->ni", rot, wrench[:, :3])
    torque_base = np.einsum("nij,nj->ni", rot, wrench[:, 3:])
    vel, omega = derivatives(grid.pos, grid.quat)
    return Signals(grid.t, wrench, force_base, torque_base, grid.pos, vel, omega, euler_zyx(grid.quat),
                   grid.width, grid.status, np.asarray(bias, float))


def prepare(rec: Recording, max_gap: float | None = MAX_GAP_S) -> Signals:
    """Check, resample to 50 Hz, compensate tool weight and bias, derive: the segmentation's input
    (`max_gap` as in `check_recording`)."""
    raw = check_recording(rec, max_gap)
    grid = grid_samples(raw, grid_times(raw))
    bias, when, _ = estimate_bias(grid)
    if when is None:
        log.info("no still moment in the first %.0f s: sensor bias taken as zero", BIAS_SEARCH_S)
    return signals(grid, bias)

