"""Feature values of the data-driven segmentation against tsfresh's own calculators, and table 3.3 by hand."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from tsfresh import extract_features
from tsfresh.feature_extraction import MinimalFCParameters

from services.segmenter.features import (
    DIRECTIONAL_FEATURES,
    HALF,
    N_CHANNELS,
    SERIES,
    TSFRESH_MINIMAL,
    WINDOW,
    feature_names,
    segment_features,
    sliding_features,
    window_matrix_features,
)

N_TS = len(SERIES) * len(TSFRESH_MINIMAL)


def _channels(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ch = rng.normal(size=(n, N_CHANNELS))
    ch[:, :5] = np.abs(ch[:, :5]) * [0.1, 0.5, 3.0, 8.0, 1.0]
    ch[:, 7] = ch[:, 3] > 5
    return ch


def _tsfresh(windows: list[np.ndarray]) -> np.ndarray:
    """tsfresh's minimal features of each window (rows) for the five norm series, in our column order."""
    frames = [pd.DataFrame({"id": k, "time": np.arange(len(w)), **{s: w[:, i] for i, s in enumerate(SERIES)}})
              for k, w in enumerate(windows)]
    out = extract_features(pd.concat(frames), column_id="id", column_sort="time",
                           default_fc_parameters=MinimalFCParameters(), n_jobs=0, disable_progressbar=True)
    return out[[f"{s}__{f}" for s in SERIES for f in TSFRESH_MINIMAL]].to_numpy()


def test_sliding_window_features_equal_tsfresh() -> None:
    ch = _channels(60)
    ours = sliding_features(ch, "thesis")
    padded = np.concatenate([np.repeat(ch[:1], HALF, 0), ch, np.repeat(ch[-1:], HALF - 1, 0)])
    picks = [0, 3, 10, 31, 50, 59]
    ref = _tsfresh([padded[i:i + WINDOW, :5] for i in picks])
    np.testing.assert_allclose(ours[picks, :N_TS], ref, rtol=1e-12, atol=1e-12)


def test_segment_features_equal_tsfresh_for_any_length() -> None:
    ch = _channels(80, seed=1)
    spans = [(0, 1), (5, 12), (12, 19), (20, 77)]
    ours = segment_features(ch, spans, "directional")
    ref = _tsfresh([ch[a:b, :5] for a, b in spans])
    np.testing.assert_allclose(ours[:, :N_TS], ref, rtol=1e-12, atol=1e-12)
    assert ours.shape == (4, len(feature_names("directional")))


def test_partial_windows_give_the_same_features_as_the_whole() -> None:
    """The online segmenter computes windows from pieces: they must agree with the offline run."""
    ch = _channels(100, seed=2)
    whole = sliding_features(ch, "directional")
    piece = sliding_features(ch[30 - HALF:60 + HALF - 1], "directional", HALF, HALF + 30,
                             first=False, last=False)
    np.testing.assert_array_equal(piece, whole[30:60])
    end = sliding_features(ch[80 - HALF:], "directional", HALF, None, first=False, last=True)
    np.testing.assert_array_equal(end, whole[80:])
    with pytest.raises(ValueError, match="not enough samples"):
        sliding_features(ch[:40], "thesis", 0, 40, first=False)


def test_contact_features_by_hand() -> None:
    """A press: force 0, 6, 10, 8, 3 N (contact in the middle three), moving 0.01 m along x per sample."""
    ch = np.zeros((5, N_CHANNELS))
    ch[:, 3] = [0, 6, 10, 8, 3]
    ch[:, 4] = [0, 1, 2, 1.5, 0.5]
    ch[:, 5] = [1, 2, 3, 4, 5]  # power f.v
    ch[:, 6] = [0, 0, 1, 1, 0]
    ch[:, 7] = [0, 1, 1, 1, 0]
    ch[:, 8] = np.arange(5) * 0.01
    f = dict(zip(feature_names("thesis"), segment_features(ch, [(0, 5)], "thesis")[0], strict=True))
    assert f["mean_power_f"] == pytest.approx(3.0)
    assert f["mean_power_t"] == pytest.approx(0.4)
    assert f["slope_to_max_force"] == pytest.approx((10 - 6) / 0.02)
    assert f["slope_from_max_force"] == pytest.approx((8 - 10) / 0.02)
    assert f["length_contact"] == pytest.approx(0.06)
    assert f["movement"] == pytest.approx(0.04)
    assert f["cov_torque_force"] == pytest.approx(np.corrcoef(ch[:, 3], ch[:, 4])[0, 1])
    assert f["force__length"] == 5


def test_contact_features_without_contact_are_zero() -> None:
    ch = np.zeros((20, N_CHANNELS))
    f = dict(zip(feature_names("thesis"), segment_features(ch, [(0, 20)], "thesis")[0], strict=True))
    for name in ("slope_to_max_force", "slope_from_max_force", "length_contact", "cov_torque_force"):
        assert f[name] == 0.0


def test_directional_features_tell_pressing_down_from_pressing_sideways() -> None:
    down, side = np.zeros((20, N_CHANNELS)), np.zeros((20, N_CHANNELS))
    for ch, fdir in ((down, [0, 0, -1]), (side, [0, 1, 0])):
        ch[:, 11:14] = fdir
        ch[:, 14] = abs(fdir[2])
        ch[:, 16:19] = [1, 0, 0]
    fd, fs = (dict(zip(feature_names("directional"), segment_features(c, [(0, 20)], "directional")[0],
                       strict=True)) for c in (down, side))
    assert fd["vertical_force_share"] == 1.0 and fs["vertical_force_share"] == 0.0
    assert fd["force_direction_steadiness"] == pytest.approx(1.0)
    assert set(DIRECTIONAL_FEATURES) <= set(fd)
    with pytest.raises(ValueError, match="unknown feature variant"):
        segment_features(down, [(0, 20)], "other")


def test_segment_features_equal_per_segment_windows() -> None:
    """The ragged computation over many segments equals each segment computed as one window."""
    ch = _channels(120, seed=3)
    ch[:, 11:14] /= np.linalg.norm(ch[:, 11:14], axis=1, keepdims=True)
    spans = [(0, 1), (0, 2), (3, 20), (10, 35), (40, 41), (50, 120)]
    ours = segment_features(ch, spans, "directional")
    for row, (a, b) in zip(ours, spans, strict=True):
        ref = window_matrix_features(ch[a:b].T[None], "directional")[0]
        np.testing.assert_allclose(row, ref, rtol=1e-10, atol=1e-12)


def test_the_invariant_variant_is_the_directional_one_without_the_orientation_series() -> None:
    """Issue 18: `invariant` leaves out the Euler-rotation series (the tool's orientation in the base frame,
    which depends on how a robot's frames are set up): its features are the directional ones minus those ten,
    windows and segments alike, and they do not change when that series does."""
    from services.segmenter.features import feature_names

    ch = _channels(120, seed=4)
    ch[:, 11:14] /= np.linalg.norm(ch[:, 11:14], axis=1, keepdims=True)
    names_d, names_i = feature_names("directional"), feature_names("invariant")
    assert [n for n in names_d if not n.startswith("euler_rotation__")] == names_i
    assert len(names_i) == len(names_d) - 10
    keep = [names_d.index(n) for n in names_i]
    spans = [(0, 5), (3, 60), (60, 120)]
    np.testing.assert_allclose(segment_features(ch, spans, "invariant"),
                               segment_features(ch, spans, "directional")[:, keep])
    turned = ch.copy()
    turned[:, 2] += 2.5  # the same motion with the tool mounted differently
    np.testing.assert_allclose(segment_features(turned, spans, "invariant"),
                               segment_features(ch, spans, "invariant"))
    win = np.lib.stride_tricks.sliding_window_view(ch[:40], WINDOW, axis=0)
    np.testing.assert_allclose(window_matrix_features(win, "invariant"),
                               window_matrix_features(win, "directional")[:, keep])
