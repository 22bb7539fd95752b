"""The online segmenter's incremental parts give the offline numbers: the 50 Hz grid computed sample by
sample, the feature inputs computed piece by piece, the contact guess, and the input checks of `push`."""

from __future__ import annotations

import numpy as np
import pytest

from services.segmenter import resample
from services.segmenter.features import sample_channels, segment_features
from services.segmenter.model import SvmArrays, load_model
from services.segmenter.online import GUESS_EVERY, GUESS_SPAN, OnlineSegmenter, _OvrScores
from services.segmenter.service import DEFAULT_MODEL
from services.sensor_sim.simulate import simulate
from shared import grid as shared_grid
from shared import keys
from shared.skills import CONTACT, is_contact

pytestmark = pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")


@pytest.fixture(scope="module")
def model():
    return load_model(DEFAULT_MODEL)


@pytest.fixture(scope="module")
def rec():
    return simulate("stamping", 1)


def test_interpolation_is_numpys_for_all_columns_at_once() -> None:
    rng = np.random.default_rng(0)
    xp = np.cumsum(rng.uniform(0.001, 0.01, 200))
    fp = rng.normal(size=(200, 6)) * 10
    t = np.concatenate([rng.uniform(xp[0] - 0.05, xp[-1] + 0.05, 500), xp[::7], [xp[0], xp[-1]]])
    got, _ = shared_grid._interp_rows(t, xp, fp)
    ref = np.stack([np.interp(t, xp, fp[:, i]) for i in range(6)], axis=1)
    np.testing.assert_array_equal(got, ref)
    one, _ = shared_grid._interp_rows(t[:5], xp[:1], fp[:1])
    np.testing.assert_array_equal(one, np.repeat(fp[:1], 5, axis=0))


@pytest.mark.slow
def test_grid_samples_one_at_a_time_equal_the_whole(rec) -> None:
    raw = resample.check_recording(rec)
    t = resample.grid_times(raw)
    whole = resample.grid_samples(raw, t)
    for i in range(0, len(t), 37):
        one = resample.grid_samples(raw, t[i:i + 1])
        for name in ("wrench", "pos", "quat", "width", "status"):
            np.testing.assert_array_equal(getattr(one, name), getattr(whole, name)[i:i + 1], err_msg=name)


def _fed(model, rec, until: float | None = None) -> OnlineSegmenter:
    online = OnlineSegmenter(model)
    for key, t, msg in rec.messages():
        if until is not None and t > until:
            break
        online.push(key, msg, t)
    return online


@pytest.mark.slow
def test_online_grid_and_feature_inputs_equal_the_offline_ones(model, rec) -> None:
    online = _fed(model, rec)
    n = online._grid.n
    raw = resample.check_recording(rec)
    offline = resample.grid_samples(raw, resample.grid_times(raw))
    grid = online._grid_view()
    for name in ("t", "wrench", "pos", "quat", "width", "status"):
        np.testing.assert_array_equal(getattr(grid, name), getattr(offline, name)[:n], err_msg=name)
    # filled piece by piece by the guesses and the interval solves, then to the end
    assert 0 < online._channels.n < n - 1
    whole = sample_channels(resample.signals(grid, online._bias))
    np.testing.assert_array_equal(online._channels_to(n - 1), whole[:n - 1])


def test_ovr_scores_are_the_svm_decision() -> None:
    rng = np.random.default_rng(1)
    classes = ("a", "b", "c", "d")
    sv = rng.normal(size=(12, 5))
    svm = SvmArrays(classes, 0.3, np.zeros(5), np.ones(5), sv, rng.normal(size=(3, 12)), rng.normal(size=6),
                    np.array([3, 3, 3, 3]))
    x = rng.normal(size=(40, 5))
    np.testing.assert_allclose(_OvrScores(svm)(x), svm.decision(x), rtol=1e-12, atol=1e-12)
    two = SvmArrays(classes[:2], 0.3, np.zeros(5), np.ones(5), sv[:6], rng.normal(size=(1, 6)), rng.normal(size=1),
                    np.array([3, 3]))
    np.testing.assert_array_equal(_OvrScores(two)(x), two.decision(x))


def test_the_guess_is_the_segment_svm_on_the_contact_so_far(model, rec) -> None:
    press = next(s for s in rec.truth if is_contact(s["label"]))
    online = _fed(model, rec, until=float(press["t_start"]) + 0.8 * (press["t_end"] - press["t_start"]))
    active = online._machine.finish(online._flagged)
    assert active is not None and active.label == CONTACT, "the demonstration should be in contact here"
    end = online._grid.n - 1
    first = max(active.start, end - GUESS_SPAN)
    steps = len(list(online._guess(active.start)))  # spread over samples, done before the next is due
    assert 1 < steps + 1 < GUESS_EVERY
    at, label = online._guesses[active.start]
    channels = sample_channels(resample.signals(online._grid_view(), online._bias))
    scores = model.segment.decision(segment_features(channels, [(first, end)], model.variant))[0]
    allowed = [i for i, c in enumerate(model.segment.classes) if is_contact(c)]
    assert at == online._flagged
    assert label == model.segment.classes[max(allowed, key=lambda i: scores[i])]


def test_bad_samples_are_refused_with_the_reason(model) -> None:
    online = OnlineSegmenter(model)
    ft = {"t": 1.0, "f": [0.0, 0.0, 1.0], "tau": [0.0, 0.0, 0.0]}
    online.push(keys.ROBOT_FT, ft)
    with pytest.raises(ValueError, match="time does not increase"):
        online.push(keys.ROBOT_FT, ft)
    with pytest.raises(ValueError, match="NaN or infinite"):
        online.push(keys.ROBOT_FT, {**ft, "t": 1.1, "f": [float("nan"), 0.0, 1.0]})
    online.push(keys.ROBOT_FT, {**ft, "t": 1.1})  # a refused sample changes nothing
    assert online._ft.n == 2
