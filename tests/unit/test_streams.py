"""shared.streams: robot messages to rows, refused times, gaps, the time window, the pre-roll."""

from __future__ import annotations

import numpy as np
import pytest

from shared import keys
from shared.streams import WIDTH, PreRoll, Rows, Stream, sample_row


def test_sample_rows_put_time_first_in_the_contract_order() -> None:
    assert sample_row(keys.ROBOT_FT, {"t": 1, "f": [1, 2, 3], "tau": [4, 5, 6]}) == [1.0, 1, 2, 3, 4, 5, 6]
    assert sample_row(keys.ROBOT_POSE, {"t": 2, "p": [1, 2, 3], "q": [1, 0, 0, 0]}) == [2.0, 1, 2, 3, 1, 0, 0, 0]
    assert sample_row(keys.ROBOT_GRIPPER, {"t": 3, "width": 0.5, "status": 1}) == [3.0, 0.5, 1.0]
    for key, width in WIDTH.items():
        assert Stream.of(key).width == width
    with pytest.raises(KeyError, match="not a robot sample stream"):
        sample_row(keys.ROBOT_TOOL, {"t": 0.0, "mass": 1.0})


def test_rows_grow_past_their_capacity_and_keep_every_row() -> None:
    rows = Rows(2, capacity=4)
    for i in range(10):
        rows.append([i, 2 * i])
    rows.extend(np.array([[10, 20], [11, 22]]))
    assert rows.n == 12
    np.testing.assert_array_equal(rows.view[:, 0], np.arange(12))
    np.testing.assert_array_equal(rows.view[:, 1], 2 * np.arange(12))
    rows.drop_first(5)
    np.testing.assert_array_equal(rows.view[:, 0], np.arange(5, 12))


def test_duplicate_and_out_of_order_times_are_refused_and_counted() -> None:
    s = Stream(3)
    assert s.append([1.0, 0.1, 0.0])
    assert s.append([2.0, 0.2, 0.0])
    assert not s.append([2.0, 9.0, 9.0])  # duplicate time
    assert not s.append([1.5, 9.0, 9.0])  # out of order
    assert s.append([3.0, 0.3, 0.0])
    assert s.refused == 2
    assert s.last == 3.0
    np.testing.assert_array_equal(s.t, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(s.values[:, 0], [0.1, 0.2, 0.3])


def test_gaps_longer_than_max_gap_are_listed_and_the_samples_kept() -> None:
    s = Stream(2, max_gap=0.1)
    for t in [0.0, 0.01, 0.02, 0.5, 0.51, 0.61, 0.8]:
        s.append([t, t])
    assert [(before, round(length, 6)) for before, length in s.gaps] == [(0.02, 0.48), (0.61, 0.19)]
    assert s.n == 7
    no_limit = Stream(2)
    for t in [0.0, 10.0]:
        no_limit.append([t, t])
    assert no_limit.gaps == []


def test_the_time_window_keeps_the_sample_before_its_start() -> None:
    s = Stream(2, capacity=2)
    for t in range(10):
        s.append([float(t), 10.0 * t])
    np.testing.assert_array_equal(s.since(4.5)[:, 0], [4, 5, 6, 7, 8, 9])
    np.testing.assert_array_equal(s.since(4.0)[:, 0], [3, 4, 5, 6, 7, 8, 9])
    np.testing.assert_array_equal(s.since(-1.0)[:, 0], np.arange(10))
    np.testing.assert_array_equal(s.upto(3.0)[:, 0], [0, 1, 2, 3])
    assert len(s.upto(-1.0)) == 0
    s.forget_before(6.5)
    np.testing.assert_array_equal(s.t, [6, 7, 8, 9])
    np.testing.assert_array_equal(s.values[:, 0], [60, 70, 80, 90])
    assert s.append([10.0, 100.0]) and not s.append([9.5, 0.0])  # the latest time survives the trim
    with pytest.raises(TypeError):
        s.extend(np.zeros((1, 2)))


def test_a_pre_roll_by_count_keeps_the_latest_messages() -> None:
    pre = PreRoll(max_messages=3)
    for t in range(5):
        pre.append((keys.ROBOT_FT, {"t": float(t)}))
    assert [m["t"] for _, m in pre] == [2.0, 3.0, 4.0]
    assert [m["t"] for _, m in pre.since(3.0)] == [3.0, 4.0]
    pre.clear()
    assert len(pre) == 0


def test_a_pre_roll_by_time_drops_what_lies_further_behind_the_newest_message() -> None:
    pre = PreRoll(seconds=1.0)
    for key, t in [(keys.ROBOT_FT, 0.0), (keys.ROBOT_POSE, 0.6), (keys.ROBOT_FT, 1.0), (keys.ROBOT_GRIPPER, 1.5)]:
        pre.append((key, {"t": t}))
    # arrival order is kept (Zenoh orders per key only); 0.0 lies more than 1 s before 1.5, 0.6 does not
    assert [(k, m["t"]) for k, m in pre] == [(keys.ROBOT_POSE, 0.6), (keys.ROBOT_FT, 1.0), (keys.ROBOT_GRIPPER, 1.5)]
