"""Features of the data-driven segmentation (thesis 3.1.2), vectorised over windows.

Per 50 Hz sample, five series (norms of velocity, angular velocity, Euler rotation, force, torque) get
tsfresh's minimal feature set, computed here with the same numpy calls as tsfresh's own calculators
(tsfresh is the test oracle), for all windows at once. The seven contact features of table 3.3 follow.
The `directional` variant adds six direction-aware features (where the force points relative to gravity
and to the motion, and how steady its direction is), so that Slide (pressing down on a surface) and
Contour (pressing against a side and following it) separate; `thesis` leaves them out for the ablation.

A window is 0.4 s (20 samples) centred on its sample, [i - 10, i + 10), the recording's first and last
sample repeated beyond its ends. A whole segment is one window of its own length.
"""

from __future__ import annotations

import numpy as np

from services.segmenter.resample import DT, Signals
from services.segmenter.semantic import contact_flag

WINDOW = 20
HALF = WINDOW // 2
VARIANTS = ("thesis", "directional")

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


def feature_names(variant: str) -> list[str]:
    names = [f"{s}__{f}" for s in SERIES for f in TSFRESH_MINIMAL] + list(CONTACT_FEATURES)
    return names + list(DIRECTIONAL_FEATURES) if variant == "directional" else names


def _unit(x: np.ndarray, norm: np.ndarray, floor: float) -> np.ndarray:
    return np.where((norm > floor)[:, None], x / np.maximum(norm, 1e-12)[:, None], 0.0)


def sample_channels(sig: Signals, a: int = 0, b: int | None = None) -> np.ndarray:
    """(n, N_CHANNELS) per-sample inputs of the features for samples [a, b)."""
    b = len(sig) if b is None else b
    f, tau = sig.force_base[a:b], sig.torque_base[a:b]
    v, w = sig.vel[a:b], sig.omega[a:b]
    fn, tn, vn = (np.linalg.norm(x, axis=1) for x in (f, tau, v))
    out = np.empty((b - a, N_CHANNELS))
    out[:, 0] = vn
    out[:, 1] = np.linalg.norm(w, axis=1)
    out[:, 2] = np.linalg.norm(sig.euler[a:b], axis=1)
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
    """(..., 10) tsfresh's minimal features of series along the last axis, calculator by calculator."""
    return np.stack([
        np.sum(x, axis=-1),
        np.median(x, axis=-1),
        np.mean(x, axis=-1),
        np.full(x.shape[:-1], float(x.shape[-1])),
        np.std(x, axis=-1),
        np.var(x, axis=-1),
        np.sqrt(np.mean(np.square(x), axis=-1)),
        np.max(x, axis=-1),
        np.max(np.absolute(x), axis=-1),
        np.min(x, axis=-1),
    ], axis=-1)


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
    movement = np.linalg.norm(pos[:, :, -1] - pos[:, :, 0], axis=1)
    fc = force - force.mean(axis=1, keepdims=True)
    tc = torque - torque.mean(axis=1, keepdims=True)
    denom = np.sqrt(np.sum(fc * fc, axis=1) * np.sum(tc * tc, axis=1))
    corr = np.where(denom > 1e-12, np.sum(fc * tc, axis=1) / np.maximum(denom, 1e-300), 0.0)
    return np.stack([win[:, _POWER_F].mean(axis=1), win[:, _POWER_T].mean(axis=1), slope_to, slope_from,
                     contact.sum(axis=1) * DT, movement, corr], axis=1)


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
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
        np.linalg.norm(fdir.mean(axis=2), axis=1),
        np.linalg.norm(vdir.mean(axis=2), axis=1),
        _angle(fdir[:, :, :max(half, 1)].mean(axis=2), fdir[:, :, half:].mean(axis=2)),
        win[:, _TAU_PER_F].mean(axis=1),
    ], axis=1)


def window_matrix_features(win: np.ndarray, variant: str) -> np.ndarray:
    """(m, n_features) of windows (m, N_CHANNELS, L) of per-sample channels."""
    parts = [tsfresh_minimal(win[:, _NORMS]).reshape(len(win), -1), _contact_features(win)]
    if variant == "directional":
        parts.append(_directional_features(win))
    elif variant != "thesis":
        raise ValueError(f"unknown feature variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    return np.concatenate(parts, axis=1)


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


def segment_features(channels: np.ndarray, segments: list[tuple[int, int]], variant: str) -> np.ndarray:
    """(len(segments), n_features): each [start, end) of `channels` as one window; same-length segments
    are computed together."""
    out = np.empty((len(segments), len(feature_names(variant))))
    by_len: dict[int, list[int]] = {}
    for k, (s, e) in enumerate(segments):
        if e <= s:
            raise ValueError(f"empty segment [{s}, {e})")
        by_len.setdefault(e - s, []).append(k)
    for length, ks in by_len.items():
        starts = np.array([segments[k][0] for k in ks])
        win = channels[starts[:, None] + np.arange(length)].transpose(0, 2, 1)
        out[ks] = window_matrix_features(win, variant)
    return out
