"""`OnlineSegmenter.recording(t_end)`: what the online core took in, trimmed, equals the offline recording."""

from __future__ import annotations

import numpy as np
import pytest

from services.segmenter.core import segment_recording
from services.segmenter.online import OnlineSegmenter
from services.segmenter.service import DEFAULT_MODEL
from services.sensor_sim.simulate import simulate
from shared.recording import Recording

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")]


def test_trimmed_online_input_is_the_recording_up_to_the_end():
    from services.segmenter.model import load_model

    model = load_model(DEFAULT_MODEL)
    rec = simulate("stamping-incorrect", 3)
    online = OnlineSegmenter(model)
    for key, t, msg in rec.messages():
        online.push(key, msg, t)
    t_end = rec.t1 - 1.0  # samples past the end came in before the end was heard of
    got = online.recording(t_end)
    cut = Recording.from_messages([(k, m) for k, t, m in rec.messages() if t <= t_end])
    for a, b in ((got.ft_t, cut.ft_t), (got.ft, cut.ft), (got.pose, cut.pose), (got.grip, cut.grip)):
        np.testing.assert_array_equal(a, b)
    assert [t for t, _ in got.tools] == [t for t, _ in cut.tools]
    assert segment_recording(got, model).skills() == segment_recording(cut, model).skills()
