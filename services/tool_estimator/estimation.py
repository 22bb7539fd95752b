"""Estimate the tool below the FT sensor (mass, centre of mass) and the sensor bias from the raw wrench.

The static model (frames as in `shared/grid.py`): at rest a raw reading is
`f = m g_s + b_f` and `tau = h x g_s + b_tau = -[g_s]x h + b_tau` with `g_s = R^T g` the gravity in the
sensor frame, `h = m com`. Both are linear in the unknowns, so least squares on still moments at several
orientations gives `m, h, b_f, b_tau` (the force and the torque parts share no unknown and are solved
apart). The sensor bias is one per recording; the payload changes only at gripper events (a Pick or a
Place), so a recording is cut into spans between gripper events and fitted jointly: one bias, one
`(m, h)` per span. Adjacent spans whose masses do not differ significantly are merged (the payload did not
change, e.g. a Close Gripper on nothing).

Still moments: 0.2 s with speed and angular speed low, the gripper at rest and the force steady; the mean
acceleration over the window is taken into the effective gravity `g - a`. Contacts (a Press is still too)
are removed as outliers of the fit. Too little orientation diversity is reported (`NotIdentifiable`, with
the condition number) instead of an estimate; uncertainties come from the residual covariance.

Pure functions of arrays and recordings: no Zenoh, no files (the registry is in `registry.py`).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.grid import (
    DT,
    STILL_FORCE_STD,
    STILL_OMEGA,
    STILL_SPEED,
    Grid,
    check_recording,
    derivatives,
    grid_samples,
    grid_times,
)
from shared.physics import GRAVITY, rotation_matrices
from shared.recording import Recording

log = logging.getLogger(__name__)

GRAVITY_BASE = np.array([0.0, 0.0, -GRAVITY])
#: above this condition number of the column-normalised design matrix the orientations are too similar
COND_MAX = 1e3
#: the fewest still windows a fit needs (a calibration motion gives a dozen)
MIN_WINDOWS = 4
#: a window whose residual exceeds this many robust standard deviations (and the floor) is an outlier
OUTLIER_SIGMA = 4.0
OUTLIER_FLOOR = (0.15, 0.01)  # N, Nm: residuals below these are never outliers (noise, small dynamics)
#: a still window whose apparent mass differs more from its span's median is a contact, not a rest
CONSENSUS_KG = 0.05
#: two spans carry the same payload when their masses differ by less than 10 g plus 3 std, and never
#: when by more than 30 g (a poorly determined span must not swallow a held object)
SAME_MASS_SIGMA = 3.0
SAME_MASS_MIN = 0.01  # kg
SAME_MASS_MAX = 0.03  # kg
#: the gripper's width changing faster than this (1/s of the full stroke) is a gripper motion
WIDTH_RATE_MAX = 0.25
#: samples of a still window on the 50 Hz grid (0.2 s: ordinary demonstrations rest only briefly)
STILL_WINDOW = 10


class NotIdentifiable(ValueError):
    """The still moments do not determine the unknowns (too few, or orientations too similar); `span` is
    the span at fault when one is."""

    def __init__(self, message: str, span: int | None = None) -> None:
        super().__init__(message)
        self.span = span


@dataclass(frozen=True)
class StillWindows:
    """Mean readings over still moments: one row per window."""

    t: np.ndarray  # (k,) window start times
    gravity: np.ndarray  # (k, 3) effective gravity (g - a) in the sensor frame, m/s^2
    wrench: np.ndarray  # (k, 6) mean raw wrench, sensor frame
    span: np.ndarray  # (k,) index of the span between gripper events

    def __len__(self) -> int:
        return len(self.t)

    def select(self, keep: np.ndarray) -> StillWindows:
        return StillWindows(self.t[keep], self.gravity[keep], self.wrench[keep], self.span[keep])


@dataclass(frozen=True)
class LoadEstimate:
    """One payload: mass (kg) and centre of mass (m, sensor frame), with standard deviations."""

    mass: float
    com: np.ndarray  # (3,)
    mass_std: float
    com_std: np.ndarray  # (3,)
    n_windows: int


@dataclass(frozen=True)
class StaticFit:
    """The joint fit: the sensor bias and one load per span, with diagnostics."""

    bias: np.ndarray  # (6,) force and torque bias
    bias_std: np.ndarray  # (6,)
    loads: list[LoadEstimate]
    cond: tuple[float, float]  # condition numbers of the force and the torque design matrices
    residual_std: tuple[float, float]  # N, Nm per axis
    n_outliers: int


@dataclass(frozen=True)
class ToolSpan:
    """A stretch of a recording with one payload."""

    t_start: float
    t_end: float
    load: LoadEstimate


def _skew(v: np.ndarray) -> np.ndarray:
    """(k, 3, 3) cross-product matrices: skew(a) @ b == a x b."""
    z = np.zeros(len(v))
    x, y, w = v.T
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def _design(gravity: np.ndarray, span: np.ndarray, n_spans: int) -> tuple[np.ndarray, np.ndarray]:
    """Force design (3k, 3 + K) for [b_f, m_1..m_K] and torque design (3k, 3 + 3K) for [b_tau, h_1..h_K]."""
    k = len(gravity)
    a_f = np.zeros((k, 3, 3 + n_spans))
    a_f[:, :, :3] = np.eye(3)
    a_f[np.arange(k), :, 3 + span] = gravity
    a_t = np.zeros((k, 3, 3 + 3 * n_spans))
    a_t[:, :, :3] = np.eye(3)
    neg_skew = -_skew(gravity)
    for j in range(3):
        a_t[np.arange(k), :, 3 + 3 * span + j] = neg_skew[:, :, j]
    return a_f.reshape(3 * k, -1), a_t.reshape(3 * k, -1)


def _cond(a: np.ndarray) -> float:
    norms = np.linalg.norm(a, axis=0)
    if np.any(norms == 0):
        return float("inf")
    s = np.linalg.svd(a / norms, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


@dataclass(frozen=True)
class BiasPrior:
    """What is known of the sensor bias before the fit: a mean and a standard deviation per axis
    (a tared sensor: near zero; after a calibration motion: its estimate)."""

    mean: np.ndarray  # (6,)
    std: np.ndarray  # (6,)


#: a sensor tared in free space keeps its bias within about this (force N, torque Nm)
TARED = BiasPrior(np.zeros(6), np.array([0.1, 0.1, 0.1, 0.005, 0.005, 0.005]))
#: the centre of mass is within this distance of the sensor (m): a weak prior where tilts do not tell
COM_PRIOR_STD = 0.1
#: the noise of a window mean assumed before the residuals say better (N, Nm)
WINDOW_NOISE = (0.02, 0.002)


def _solve(a: np.ndarray, y: np.ndarray, prior_rows: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
           noise_floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Least squares with optional Gaussian prior rows (indices, means, stds): solution, covariance (the
    residual variance scaling the data rows), data residuals, residual std."""
    sigma = noise_floor
    for _ in range(2):
        if prior_rows is None:
            aa, yy = a, y
        else:
            idx, mean, std = prior_rows
            p = np.zeros((len(idx), a.shape[1]))
            p[np.arange(len(idx)), idx] = sigma / std
            aa, yy = np.vstack([a, p]), np.concatenate([y, sigma * mean / std])
        x, *_ = np.linalg.lstsq(aa, yy, rcond=None)
        r = y - a @ x
        dof = max(len(y) - (a.shape[1] if prior_rows is None else 0), 1)
        sigma = max(float(np.sqrt(r @ r / dof)), noise_floor if prior_rows is not None else 0.0)
        if prior_rows is None:
            break
    cov = sigma**2 * np.linalg.pinv(aa.T @ aa)
    return x, cov, r, sigma


def _tilt_spread_deg(gravity: np.ndarray) -> float:
    u = gravity / np.linalg.norm(gravity, axis=1, keepdims=True)
    mean = u.mean(axis=0)
    mean /= np.linalg.norm(mean)
    return float(np.degrees(np.arccos(np.clip(u @ mean, -1.0, 1.0))).max())


def _weight_consensus(windows: StillWindows) -> np.ndarray:
    """Windows in free space by their apparent mass f.g / |g|^2 (signed: a hard press can reverse the
    force): a contact (a Press is still too) changes the force by newtons, far more than bias or tilt do.
    Per span, the windows within `CONSENSUS_KG` of the first window's apparent mass (the person lifts after
    a Pick and moves away after a Place before any contact) if at least two are, else of the most common
    apparent mass; a window whose apparent mass is negative is a press, never the reference (a payload
    weighs something). From there the centre moves to the median of the windows within reach until it
    settles (a mean shift to the nearby mode): the first still moment after a Pick may come before the
    object has quite left the table (0.97 kg for a 1.02 kg payload), and with one set-down moment near it
    that pair alone was the estimate."""
    apparent = np.sum(windows.wrench[:, :3] * windows.gravity, axis=1) / np.sum(windows.gravity**2, axis=1)
    keep = np.zeros(len(windows), bool)
    for k in np.unique(windows.span):
        idx = np.flatnonzero(windows.span == k)
        idx = idx[np.argsort(windows.t[idx], kind="stable")]
        plausible = idx[apparent[idx] > -CONSENSUS_KG]
        if len(plausible):
            idx = plausible
        close = np.abs(apparent[idx][:, None] - apparent[idx][None, :]) < CONSENSUS_KG
        ref = 0 if close[0].sum() >= 2 else int(np.argmax(close.sum(axis=1)))
        members = close[ref]
        for _ in range(10):
            centre = float(np.median(apparent[idx][members]))
            moved = np.abs(apparent[idx] - centre) < CONSENSUS_KG
            if np.array_equal(moved, members) or not moved.any():
                break
            members = moved
        keep[idx[members]] = True
    return keep


def fit_static(windows: StillWindows, bias_prior: BiasPrior | None = None,
               reject_outliers: bool = True) -> StaticFit:
    """Joint least squares over still windows: one bias, one load per span (spans numbered 0..K-1).

    Without `bias_prior` (a calibration): the data alone must determine every unknown, else
    `NotIdentifiable` (condition number above `COND_MAX`). With one (ordinary demonstrations): the bias
    prior and a weak centre-of-mass prior fill in what the orientations do not tell, and the posterior
    standard deviations say what was identified. Too few windows raise `NotIdentifiable` in both cases.
    """
    if len(windows) == 0:
        raise NotIdentifiable("no still moment to estimate the tool from")
    spans = np.unique(windows.span)
    if not np.array_equal(spans, np.arange(len(spans))):
        raise ValueError(f"span indices must be 0..K-1, got {spans.tolist()}")
    if not (np.all(np.isfinite(windows.gravity)) and np.all(np.isfinite(windows.wrench))):
        raise ValueError("still windows contain NaN or infinite values")
    n_spans = len(spans)
    keep = _weight_consensus(windows) if reject_outliers else np.ones(len(windows), bool)
    for _ in range(6 if reject_outliers else 1):
        w = windows.select(keep)
        counts = np.bincount(w.span, minlength=n_spans)
        if len(w) < (MIN_WINDOWS if bias_prior is None else 1) or np.any(counts == 0):
            raise NotIdentifiable(f"{len(w)} usable still windows ({counts.tolist()} per span): too few, "
                                  f"need at least {MIN_WINDOWS} and one per span",
                                  int(np.argmin(counts)) if np.any(counts == 0) else None)
        a_f, a_t = _design(w.gravity, w.span, n_spans)
        cond = (_cond(a_f), _cond(a_t))
        if bias_prior is None:
            if max(cond) > COND_MAX:
                raise NotIdentifiable(
                    f"orientations too similar to separate tool and bias (condition number {max(cond):.3g} > "
                    f"{COND_MAX:.0e}; orientations within {_tilt_spread_deg(w.gravity):.1f} deg): "
                    "tilt the tool in two directions, or run a calibration motion")
            prior_f = prior_t = None
        else:
            prior_f = (np.arange(3), bias_prior.mean[:3], bias_prior.std[:3])
            # mass guess per span from the force magnitude: scales the com prior to a moment prior
            m_guess = np.array([np.median(np.linalg.norm(w.wrench[w.span == k, :3], axis=1)) / GRAVITY
                                for k in range(n_spans)])
            h_std = np.repeat(np.maximum(m_guess, 0.01) * COM_PRIOR_STD, 3)
            prior_t = (np.arange(3 + 3 * n_spans), np.concatenate([bias_prior.mean[3:], np.zeros(3 * n_spans)]),
                       np.concatenate([bias_prior.std[3:], h_std]))
        x_f, cov_f, r_f, s_f = _solve(a_f, w.wrench[:, :3].reshape(-1), prior_f, WINDOW_NOISE[0])
        x_t, cov_t, r_t, s_t = _solve(a_t, w.wrench[:, 3:].reshape(-1), prior_t, WINDOW_NOISE[1])
        if not reject_outliers:
            break
        res_f = np.linalg.norm(r_f.reshape(-1, 3), axis=1)
        res_t = np.linalg.norm(r_t.reshape(-1, 3), axis=1)
        lim_f = max(OUTLIER_FLOOR[0], OUTLIER_SIGMA * 1.4826 * float(np.median(res_f)))
        lim_t = max(OUTLIER_FLOOR[1], OUTLIER_SIGMA * 1.4826 * float(np.median(res_t)))
        bad = (res_f > lim_f) | (res_t > lim_t)
        if not bad.any():
            break
        # drop the worse half of the outliers at a time: a large contact must not hide smaller ones
        score = np.maximum(res_f / lim_f, res_t / lim_t)
        keep[np.flatnonzero(keep)[bad & (score >= np.median(score[bad]))]] = False
    loads = []
    for k in range(n_spans):
        m, var_m = float(x_f[3 + k]), float(cov_f[3 + k, 3 + k])
        h = x_t[3 + 3 * k:6 + 3 * k]
        cov_h = cov_t[3 + 3 * k:6 + 3 * k, 3 + 3 * k:6 + 3 * k]
        if m <= 0:
            raise NotIdentifiable(f"span {k}: estimated mass {m:.3g} kg is not positive", k)
        com = h / m
        cov_com = cov_h / m**2 + np.outer(h, h) * var_m / m**4  # first order; force and torque independent
        loads.append(LoadEstimate(m, com, float(np.sqrt(var_m)), np.sqrt(np.diag(cov_com)),
                                  int(np.sum(w.span == k))))
    bias = np.concatenate([x_f[:3], x_t[:3]])
    bias_std = np.sqrt(np.concatenate([np.diag(cov_f)[:3], np.diag(cov_t)[:3]]))
    return StaticFit(bias, bias_std, loads, cond, (s_f, s_t), int(np.sum(~keep)))


# ----- still moments of a recording ---------------------------------------------------------------------

def raw_grid(rec: Recording) -> Grid:
    """The recording on the 50 Hz grid with the raw wrench (no tool weight removed)."""
    raw = check_recording(rec)
    raw = dataclasses.replace(raw, tool_t=np.array([-np.inf]), tool_mass=np.zeros(1), tool_com=np.zeros((1, 3)))
    return grid_samples(raw, grid_times(raw))


def gripper_spans(grid: Grid) -> list[tuple[int, int]]:
    """[a, b) sample ranges between gripper events: the gripper neither moving (status 0) nor changing width
    faster than `WIDTH_RATE_MAX` (a held object's compliance makes the width tremble a little)."""
    moving = grid.status == 0
    moving[1:] |= np.abs(np.diff(grid.width)) > WIDTH_RATE_MAX * DT
    spans, a = [], None
    for i, m in enumerate(moving):
        if not m and a is None:
            a = i
        elif m and a is not None:
            spans.append((a, i))
            a = None
    if a is not None:
        spans.append((a, len(moving)))
    return spans


def still_windows(grid: Grid, spans: Sequence[tuple[int, int]], window: int = STILL_WINDOW) -> StillWindows:
    """Non-overlapping still windows of `window` samples inside each span, their mean wrench and effective
    gravity in the sensor frame."""
    vel, omega = derivatives(grid.pos, grid.quat)
    still = (np.linalg.norm(vel, axis=1) < STILL_SPEED) & (np.linalg.norm(omega, axis=1) < STILL_OMEGA)
    rot = rotation_matrices(grid.quat)
    ts, gs, ws, ks = [], [], [], []
    for k, (a, b) in enumerate(spans):
        i = a + 1  # skip the span's first sample (its derivative reaches into the gripper motion)
        while i + window <= b - 1:
            if not still[i:i + window].all():
                i += 1
                continue
            sl = slice(i, i + window)
            if np.all(grid.wrench[sl, :3].std(axis=0) < STILL_FORCE_STD):
                acc = (vel[i + window - 1] - vel[i]) / ((window - 1) * DT)
                g_s = np.einsum("nji,j->ni", rot[sl], GRAVITY_BASE - acc).mean(axis=0)
                ts.append(grid.t[i])
                gs.append(g_s)
                ws.append(grid.wrench[sl].mean(axis=0))
                ks.append(k)
            i += window
    return StillWindows(np.asarray(ts, float), np.asarray(gs, float).reshape(-1, 3),
                        np.asarray(ws, float).reshape(-1, 6), np.asarray(ks, int))


def _same_payload_pair(fit: StaticFit) -> tuple[int, int] | None:
    """The two loads most alike in mass among those whose masses do not differ significantly, or None."""
    best, best_z = None, np.inf
    for i in range(len(fit.loads)):
        for j in range(i + 1, len(fit.loads)):
            a, b = fit.loads[i], fit.loads[j]
            dm = abs(a.mass - b.mass)
            z = dm / max(float(np.hypot(a.mass_std, b.mass_std)), 1e-12)
            sigma = float(np.hypot(a.mass_std, b.mass_std))
            if dm < min(SAME_MASS_MIN + SAME_MASS_SIGMA * sigma, SAME_MASS_MAX) and z < best_z:
                best, best_z = (i, j), z
    return best


def _inherit(payload: np.ndarray) -> np.ndarray:
    """Spans without a payload (-1) take the one before them (leading ones: the first after)."""
    out = payload.copy()
    known = np.flatnonzero(out >= 0)
    if len(known) == 0:
        raise NotIdentifiable("no still moment in free space in the recording")
    for k in range(len(out)):
        if out[k] < 0:
            before = known[known < k]
            out[k] = out[before[-1]] if len(before) else out[known[0]]
    return out


def estimate_tool_spans(rec: Recording, bias_prior: BiasPrior | None = TARED,
                        window: int = STILL_WINDOW) -> tuple[StaticFit, list[ToolSpan]]:
    """The sensor bias and the payload of each stretch between payload changes of a recording.

    Spans between gripper events get one payload each and are fitted jointly (one bias); payloads whose
    masses do not differ significantly are merged (the same tool again, or a Close Gripper on nothing) and
    the fit repeated; a span without a usable still moment keeps the payload of the span before it.
    Returns the fit (its loads indexed by payload) and the stretches of constant payload in time order.
    Raises `NotIdentifiable` if the recording does not determine them.
    """
    grid = raw_grid(rec)
    spans = gripper_spans(grid)
    if not spans:
        raise NotIdentifiable("the gripper moves during the whole recording: no span to estimate")
    win = still_windows(grid, spans, window)
    payload = np.full(len(spans), -1)
    payload[np.unique(win.span)] = np.arange(len(np.unique(win.span)))
    usable = payload >= 0  # spans whose windows take part
    while True:
        full = _inherit(np.where(usable, payload, -1))
        ids, full = np.unique(full, return_inverse=True)
        w = win.select(usable[win.span])
        try:
            fit = fit_static(dataclasses.replace(w, span=full[w.span]), bias_prior)
        except NotIdentifiable as e:
            if e.span is None:
                raise
            bad = (full == e.span) & usable
            log.info("spans at %s s give no payload (%s): payload taken from the neighbour",
                     [round(float(grid.t[spans[k][0]]), 2) for k in np.flatnonzero(bad)], e)
            usable &= ~bad
            continue
        pair = _same_payload_pair(fit)
        if pair is None:
            break
        payload = np.where(full == pair[1], pair[0], full)
        usable = usable.copy()
    out: list[ToolSpan] = []
    for k in range(len(spans)):
        load = fit.loads[int(full[k])]
        if not out:
            out.append(ToolSpan(float(grid.t[0]), float(grid.t[-1]), load))
        elif load is not out[-1].load:
            t = _change_time(grid, spans, usable, k, load.mass > out[-1].load.mass)
            out[-1] = ToolSpan(out[-1].t_start, t, out[-1].load)
            out.append(ToolSpan(t, float(grid.t[-1]), load))
    return fit, out


def _change_time(grid: Grid, spans: Sequence[tuple[int, int]], usable: np.ndarray, k: int, grasp: bool) -> float:
    """When the payload changed between span k-1 and span k: a grasp adds its object when the fingers have
    closed on it (the status says holding, however long they tremble on it after), a release drops it as
    they start to open. Spans without a still moment just before span k (the fingers trembling on the
    object, or settling) took the old payload by inheritance: a grasp goes back over those that hold
    already, a release over those that hold no more."""
    j = k
    if grasp:
        while j - 1 > 0 and not usable[j - 1] and grid.status[spans[j - 1][0]] == 1:
            j -= 1
        a, floor = spans[j][0], spans[j - 1][1] if j > 0 else 0
        while a - 1 >= floor and grid.status[a - 1] == 1:
            a -= 1
        return float(grid.t[a])
    while j - 1 > 0 and not usable[j - 1] and grid.status[spans[j - 1][0]] != 1:
        j -= 1
    return float(grid.t[spans[j - 1][1]])
