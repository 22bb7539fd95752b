"""Features of the data-driven segmentation (thesis 3.1.2), vectorised over windows.

Per 50 Hz sample, five series (norms of velocity, angular velocity, Euler rotation, force, torque) get
tsfresh's minimal feature set, computed here with the same numpy calls as tsfresh's own calculators
(tsfresh is the test oracle), for all windows at once. The seven contact features of table 3.3 follow.
The `directional` variant adds six direction-aware features (where the force points relative to gravity
and to the motion, and how steady its direction is), so that Slide (pressing down on a surface) and
Contour (pressing against a side and following it) separate; `thesis` leaves them out for the ablation;
`invariant` is `directional` without the Euler-rotation series, for robots whose frames differ from the
simulated cell's (issue 18).

A window is 0.4 s (20 samples) centred on its sample, [i - 10, i + 10), the recording's first and last
sample repeated beyond its ends. A whole segment is one window of its own length.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from services.segmenter.resample import Signals
from services.segmenter.semantic import contact_flag
from shared.grid import DT, norm_rows

WINDOW = 20
HALF = WINDOW // 2
VARIANTS = ("thesis", "directional", "invariant")

SERIES = ("velocity", "angular_velocity", "euler_rotation", "force", "torque")
TSFRESH_MINIMAL = ("sum_values", "median", "mean", "length", "standard_deviation", "variance",
                   "root_mean_square", "maximum", "absolute_maximum", "minimum")
CONTACT_FEATURES = ("mean_power_f", "mean_power_t", "slope_to_max_force", "slope_from_max_force",
                    "length_contact", "movement", "cov_torque_force")
DIRECTIONAL_FEATURES = ("vertical_force_share", "force_motion_alignment", "force_direction_steadiness",
                        "motion_direction_steadiness", "force_direction_turn", "torque_per_force")

# channel layout of the per-sample matrix
_NORMS = slice(0, 5)
_POWER_F, _POWER_T, _CONTACT = 5, 6, 7
_POS = slice(8, 11)
_FDIR = slice(11, 14)
_VERTICAL, _ALIGN = 14, 15
_VDIR = slice(16, 19)
_TAU_PER_F = 19
N_CHANNELS = 20
_MIN_FORCE = 1.0  # N: below this the force has no meaningful direction
_MIN_SPEED = 0.005  # m/s


def series(variant: str) -> tuple[int, ...]:
    """The per-sample series (positions in SERIES) whose tsfresh features `variant` uses: `invariant` leaves
    out the Euler rotation, the tool's orientation in the base frame, whose value depends on how a robot's
    base and tool frames are set up (on the real peeling recordings it lay 9 and -23 training sd away,
    services/segmenter/README.md)."""
    return (0, 1, 3, 4) if variant == "invariant" else (0, 1, 2, 3, 4)


def feature_names(variant: str) -> list[str]:
    names = [f"{SERIES[i]}__{f}" for i in series(variant) for f in TSFRESH_MINIMAL] + list(CONTACT_FEATURES)
    return names + list(DIRECTIONAL_FEATURES) if variant in ("directional", "invariant") else names


def _unit(x: np.ndarray, norm: np.ndarray, floor: float) -> np.ndarray:
    return np.where((norm > floor)[:, None], x / np.maximum(norm, 1e-12)[:, None], 0.0)


def sample_channels(sig: Signals, a: int = 0, b: int | None = None) -> np.ndarray:
    """(n, N_CHANNELS) per-sample inputs of the features for samples [a, b)."""
    b = len(sig) if b is None else b
    f, tau = sig.force_base[a:b], sig.torque_base[a:b]
    v, w = sig.vel[a:b], sig.omega[a:b]
    fn, tn, vn = (norm_rows(x) for x in (f, tau, v))
    out = np.empty((b - a, N_CHANNELS))
    out[:, 0] = vn
    out[:, 1] = norm_rows(w)
    out[:, 2] = norm_rows(sig.euler[a:b])
    out[:, 3] = fn
    out[:, 4] = tn
    out[:, _POWER_F] = np.sum(f * v, axis=1)
    out[:, _POWER_T] = np.sum(tau * w, axis=1)
    out[:, _CONTACT] = contact_flag(sig.wrench[a:b])
    out[:, _POS] = sig.pos[a:b]
    fu, vu = _unit(f, fn, _MIN_FORCE), _unit(v, vn, _MIN_SPEED)
    out[:, _FDIR] = fu
    out[:, _VERTICAL] = np.abs(fu[:, 2])
    out[:, _ALIGN] = np.abs(np.sum(fu * vu, axis=1))
    out[:, _VDIR] = vu
    out[:, _TAU_PER_F] = np.where(fn > _MIN_FORCE, tn / np.maximum(fn, 1e-12), 0.0)
    return out


def tsfresh_minimal(x: np.ndarray) -> np.ndarray:
    """(..., 10) tsfresh's minimal features of series along the last axis.

    The same arithmetic as tsfresh's calculators (numpy's own reductions), sharing the intermediate
    results: np.mean is the sum over the length, np.std the root of np.var, the absolute maximum the
    larger of |max| and |min|, the median the middle (or mean of the two middle) of a partition.
    """
    n = x.shape[-1]
    x = np.ascontiguousarray(x)
    total = np.sum(x, axis=-1)
    mean = total / n
    var = np.var(x, axis=-1)
    hi, lo = np.max(x, axis=-1), np.min(x, axis=-1)
    k = n // 2
    part = np.partition(x, (k - 1, k) if n % 2 == 0 else k, axis=-1)
    median = (part[..., k - 1] + part[..., k]) / 2 if n % 2 == 0 else part[..., k]
    return np.stack([total, median, mean, np.full(total.shape, float(n)), np.sqrt(var), var,
                     np.sqrt(np.mean(np.square(x), axis=-1)), hi, np.maximum(np.abs(hi), np.abs(lo)), lo], axis=-1)


def _contact_features(win: np.ndarray) -> np.ndarray:
    """(m, 7) table 3.3 features of windows (m, N_CHANNELS, L)."""
    m, _, length = win.shape
    force, torque, contact = win[:, 3], win[:, 4], win[:, _CONTACT] > 0.5
    rows = np.arange(m)
    has = contact.any(axis=1)
    first = np.argmax(contact, axis=1)
    last = length - 1 - np.argmax(contact[:, ::-1], axis=1)
    peak = np.argmax(np.where(contact, force, -np.inf), axis=1)
    f_first, f_peak, f_last = force[rows, first], force[rows, peak], force[rows, last]
    slope_to = np.where(has & (peak > first), (f_peak - f_first) / (np.maximum(peak - first, 1) * DT), 0.0)
    slope_from = np.where(has & (last > peak), (f_last - f_peak) / (np.maximum(last - peak, 1) * DT), 0.0)
    pos = win[:, _POS]
    movement = norm_rows(pos[:, :, -1] - pos[:, :, 0])
    fc = force - force.mean(axis=1, keepdims=True)
    tc = torque - torque.mean(axis=1, keepdims=True)
    denom = np.sqrt(np.sum(fc * fc, axis=1) * np.sum(tc * tc, axis=1))
    corr = np.where(denom > 1e-12, np.sum(fc * tc, axis=1) / np.maximum(denom, 1e-300), 0.0)
    return np.stack([win[:, _POWER_F].mean(axis=1), win[:, _POWER_T].mean(axis=1), slope_to, slope_from,
                     contact.sum(axis=1) * DT, movement, corr], axis=1)


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    na, nb = norm_rows(a), norm_rows(b)
    ok = (na > 1e-6) & (nb > 1e-6)
    cos = np.sum(a * b, axis=1) / np.maximum(na * nb, 1e-12)
    return np.where(ok, np.arccos(np.clip(cos, -1.0, 1.0)), 0.0)


def _directional_features(win: np.ndarray) -> np.ndarray:
    """(m, 6) direction-aware features of windows (m, N_CHANNELS, L)."""
    half = win.shape[2] // 2
    fdir, vdir = win[:, _FDIR], win[:, _VDIR]
    return np.stack([
        win[:, _VERTICAL].mean(axis=1),
        win[:, _ALIGN].mean(axis=1),
        norm_rows(fdir.mean(axis=2)),
        norm_rows(vdir.mean(axis=2)),
        _angle(fdir[:, :, :max(half, 1)].mean(axis=2), fdir[:, :, half:].mean(axis=2)),
        win[:, _TAU_PER_F].mean(axis=1),
    ], axis=1)


def _minimal_features(win: np.ndarray) -> np.ndarray:
    """(m, 50) tsfresh's minimal features of the five series of windows (m, N_CHANNELS, L)."""
    return tsfresh_minimal(win[:, _NORMS]).reshape(len(win), -1)


def _minimal_invariant(win: np.ndarray) -> np.ndarray:
    """(m, 40) tsfresh's minimal features of the series of `series("invariant")`."""
    return tsfresh_minimal(win[:, list(series("invariant"))]).reshape(len(win), -1)


def window_feature_blocks(variant: str) -> list[Callable[[np.ndarray], np.ndarray]]:
    """The functions of the column blocks of `window_matrix_features` (tsfresh's, table 3.3's, the
    directional ones), so that a caller can spread their cost (the online contact guess)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown feature variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    blocks = [_minimal_invariant if variant == "invariant" else _minimal_features, _contact_features]
    return [*blocks, _directional_features] if variant in ("directional", "invariant") else blocks


def window_matrix_features(win: np.ndarray, variant: str) -> np.ndarray:
    """(m, n_features) of windows (m, N_CHANNELS, L) of per-sample channels."""
    return np.concatenate([block(win) for block in window_feature_blocks(variant)], axis=1)


def sliding_features(channels: np.ndarray, variant: str, lo: int = 0, hi: int | None = None,
                     first: bool = True, last: bool = True) -> np.ndarray:
    """Features of the windows centred on samples [lo, hi) of `channels` (n, N_CHANNELS).

    `channels` must hold HALF samples either side of [lo, hi), except where `first`/`last` say it
    starts/ends the recording: there the edge sample is repeated, as for the whole recording.
    """
    hi = len(channels) if hi is None else hi
    a, b = lo - HALF, hi + HALF - 1
    pad_a, pad_b = max(0, -a), max(0, b - len(channels))
    if (pad_a and not first) or (pad_b and not last):
        raise ValueError("sliding_features: not enough samples around the windows")
    part = channels[max(a, 0):min(b, len(channels))]
    if pad_a or pad_b:
        part = np.concatenate([np.repeat(part[:1], pad_a, 0), part, np.repeat(part[-1:], pad_b, 0)])
    win = np.lib.stride_tricks.sliding_window_view(part, WINDOW, axis=0)  # (m, C, WINDOW)
    return window_matrix_features(win, variant)


def _ragged_minimal(v: np.ndarray, seg: np.ndarray, offsets: np.ndarray, lengths: np.ndarray,
                    mean: np.ndarray) -> np.ndarray:
    """(P, C, 10) tsfresh's minimal features of P consecutive runs of the rows of v (T, C)."""
    n = lengths[:, None].astype(float)
    total = np.add.reduceat(v, offsets, axis=0)
    dev = v - mean[seg]
    var = np.add.reduceat(dev * dev, offsets, axis=0) / n
    hi, lo = np.maximum.reduceat(v, offsets, axis=0), np.minimum.reduceat(v, offsets, axis=0)
    lo_mid, hi_mid = offsets + (lengths - 1) // 2, offsets + lengths // 2
    median = np.empty_like(total)
    for c in range(v.shape[1]):
        ordered = v[np.lexsort((v[:, c], seg)), c]
        median[:, c] = (ordered[lo_mid] + ordered[hi_mid]) / 2
    rms = np.sqrt(np.add.reduceat(v * v, offsets, axis=0) / n)
    return np.stack([total, median, mean, np.broadcast_to(n, total.shape), np.sqrt(var), var, rms, hi,
                     np.maximum(np.abs(hi), np.abs(lo)), lo], axis=-1)


def segment_features(channels: np.ndarray, segments: list[tuple[int, int]], variant: str) -> np.ndarray:
    """(len(segments), n_features): each [start, end) of `channels` as one window of its own length.

    All segments at once over their concatenated samples (numpy's `reduceat`), so a pool of segments of
    many lengths costs a few array operations; the values equal `window_matrix_features` of each segment
    up to the order of summation.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown feature variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    bounds = np.asarray(segments, dtype=np.int64).reshape(-1, 2)
    starts, ends = bounds[:, 0], bounds[:, 1]
    if np.any(ends <= starts):
        k = int(np.flatnonzero(ends <= starts)[0])
        raise ValueError(f"empty segment [{starts[k]}, {ends[k]})")
    lengths = ends - starts
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    seg = np.repeat(np.arange(len(bounds)), lengths)
    local = np.arange(len(seg)) - offsets[seg]
    x = channels[starts[seg] + local]
    n = lengths[:, None].astype(float)
    mean = np.add.reduceat(x, offsets, axis=0) / n  # (P, C): every channel's mean
    used = list(series(variant))
    parts = [_ragged_minimal(x[:, used], seg, offsets, lengths, mean[:, used]).reshape(len(bounds), -1)]

    force, torque, contact = x[:, 3], x[:, 4], x[:, _CONTACT] > 0.5
    big = np.iinfo(np.int64).max
    has = np.add.reduceat(contact.astype(np.int64), offsets) > 0
    first = np.minimum.reduceat(np.where(contact, local, big), offsets)
    last = np.maximum.reduceat(np.where(contact, local, -1), offsets)
    masked = np.where(contact, force, -np.inf)
    peak_force = np.maximum.reduceat(masked, offsets)
    peak = np.minimum.reduceat(np.where(contact & (masked == peak_force[seg]), local, big), offsets)
    first, last, peak = (np.where(has, i, 0) for i in (first, last, peak))
    f_first, f_peak, f_last = (force[offsets + i] for i in (first, peak, last))
    slope_to = np.where(has & (peak > first), (f_peak - f_first) / (np.maximum(peak - first, 1) * DT), 0.0)
    slope_from = np.where(has & (last > peak), (f_last - f_peak) / (np.maximum(last - peak, 1) * DT), 0.0)
    movement = norm_rows(channels[ends - 1, _POS] - channels[starts, _POS])
    fc, tc = force - mean[seg, 3], torque - mean[seg, 4]
    denom = np.sqrt(np.add.reduceat(fc * fc, offsets) * np.add.reduceat(tc * tc, offsets))
    corr = np.where(denom > 1e-12, np.add.reduceat(fc * tc, offsets) / np.maximum(denom, 1e-300), 0.0)
    parts.append(np.stack([mean[:, _POWER_F], mean[:, _POWER_T], slope_to, slope_from,
                           np.add.reduceat(contact.astype(float), offsets) * DT, movement, corr], axis=1))

    if variant in ("directional", "invariant"):
        half = lengths // 2
        padded = np.concatenate([x[:, _FDIR], np.zeros((1, 3))])
        first_half = np.add.reduceat(padded, np.stack([offsets, offsets + np.maximum(half, 1)], 1).ravel(),
                                     axis=0)[::2] / np.maximum(half, 1)[:, None]
        second_half = np.add.reduceat(padded, np.stack([offsets + half, offsets + lengths], 1).ravel(),
                                      axis=0)[::2] / (lengths - half)[:, None]
        parts.append(np.stack([
            mean[:, _VERTICAL], mean[:, _ALIGN], norm_rows(mean[:, _FDIR]),
            norm_rows(mean[:, _VDIR]), _angle(first_half, second_half), mean[:, _TAU_PER_F],
        ], axis=1))
    return np.concatenate(parts, axis=1)
