"""The samples of a demonstration in progress as one service hands them to another (shared.demo_samples): the
reply's round trip, its checks, and the store's buffer filled in from another's copy."""

from __future__ import annotations

import numpy as np
import pytest

from services.graph_store.samples import DemoBuffer
from shared import demo_samples, keys, schema
from shared.recording import Recording


def streams(t0: float, t1: float) -> list[tuple[str, dict]]:
    """Robot messages of t0..t1: ft at 500 Hz, pose at 100 Hz, gripper at 50 Hz."""
    out = []
    for i, t in enumerate(np.arange(t0, t1, 0.002)):
        t = round(float(t), 6)
        out.append((keys.ROBOT_FT, {"t": t, "f": [i * 0.1, 0.0, -2.0], "tau": [0.0, 0.01, 0.0]}))
        if i % 5 == 0:
            out.append((keys.ROBOT_POSE, {"t": t, "p": [0.4, 0.0, 0.2 + t * 1e-3], "q": [1.0, 0.0, 0.0, 0.0]}))
        if i % 10 == 0:
            out.append((keys.ROBOT_GRIPPER, {"t": t, "width": 0.5, "status": 0}))
    return out


def test_a_reply_round_trips_through_msgpack_unchanged():
    rec = Recording.from_messages(streams(1.0, 3.0))
    rec.tools = [(1.0, {"name": "peeler", "mass": 0.3, "com": [0.0, 0.0, 0.05]})]
    msg = schema.unpack(schema.pack(demo_samples.samples_reply("d1", 1.0, rec)), schema.LARGE)
    back = demo_samples.read_reply(msg)
    for tname, vname in demo_samples.STREAMS:
        assert np.array_equal(getattr(back, tname), getattr(rec, tname))
        assert np.array_equal(getattr(back, vname), getattr(rec, vname))
    assert back.tools == rec.tools and msg["t_start"] == 1.0


@pytest.mark.parametrize(("change", "error"), [
    (lambda m: {**m, "ft": m["ft"][:-3]}, "ft: expected whole rows of 6 float64 values"),
    (lambda m: {**m, "pose_t": m["pose_t"][8:]}, "pose_t has 199 times for 200 rows of pose"),
    (lambda m: {**m, "ft_t": np.full(1000, 2.0).tobytes()}, "ft_t: the times are not increasing"),
    (lambda m: {**m, "grip": np.full(200, np.nan).tobytes()}, "grip: a value is not finite"),
    (lambda m: {**m, "ft": "not bytes"}, "ft: expected whole rows of 6 float64 values"),
    (lambda m: {**m, "tools": [[1.0]]}, "tools: expected a list of [t, tool]"),
])
def test_a_malformed_reply_is_refused_with_what_is_wrong(change, error):
    msg = demo_samples.samples_reply("d1", 1.0, Recording.from_messages(streams(1.0, 3.0)))
    with pytest.raises(ValueError, match=error.replace("[", r"\[").replace("]", r"\]")):
        demo_samples.read_reply(change(msg))


def test_a_buffer_that_joined_late_and_was_filled_in_holds_what_an_undisturbed_one_holds():
    messages = streams(10.0, 16.0)
    whole = DemoBuffer("d1", 10.0)
    for key, msg in messages:
        whole.offer(key, msg)
    late = DemoBuffer("d1", 10.0)
    for key, msg in messages:
        if msg["t"] >= 13.0:  # joined 3 s in: its own samples begin there
            late.offer(key, msg)
    assert demo_samples.missed(late.t0, late.first())
    other = Recording.from_messages(messages[: len(messages) * 3 // 4])  # another service's copy, up to ~14.5 s
    n = late.add_earlier(demo_samples.before(other, late.first_per_stream()))
    assert n == sum(1 for _, m in messages if m["t"] < 13.0)
    a, b = whole.recording(), late.recording()
    for tname, vname in demo_samples.STREAMS:
        assert np.array_equal(getattr(a, tname), getattr(b, tname)), tname
        assert np.array_equal(getattr(a, vname), getattr(b, vname)), vname
    assert not demo_samples.missed(late.t0, late.first())
    # the live samples after the fill are taken as before
    assert late.offer(keys.ROBOT_FT, {"t": 16.5, "f": [0.0] * 3, "tau": [0.0] * 3}) is None
