"""Keyframes of a demonstration (the time-line view of issue 24): where the path turns, where the tool has
rotated, where the gripper settles; first and last sample always."""

from __future__ import annotations

import numpy as np
import pytest

from shared.keyframes import douglas_peucker, keyframes
from shared.recording import Recording


def recording(pos: np.ndarray, quat: np.ndarray | None = None, status: np.ndarray | None = None) -> Recording:
    n = len(pos)
    t = np.arange(n) * 0.01
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)) if quat is None else quat
    grip = (np.empty((0, 2)) if status is None else np.column_stack([np.where(status > 0, 0.2, 1.0), status]))
    return Recording(ft_t=t, ft=np.zeros((n, 6)), pose_t=t, pose=np.column_stack([pos, q]),
                     grip_t=t if status is not None else np.empty(0), grip=grip)


def test_an_l_shaped_path_has_its_corner_and_its_ends_and_a_straight_one_only_its_ends():
    leg = np.linspace(0, 0.2, 101)
    l_path = np.concatenate([np.column_stack([leg, 0 * leg, 0 * leg]),
                             np.column_stack([0 * leg[1:] + 0.2, leg[1:], 0 * leg[1:]])])
    l_path += np.random.default_rng(0).normal(0, 0.001, l_path.shape)  # sensor noise within the tolerance
    frames = keyframes(recording(l_path))
    assert [k.why for k in frames] == ["start", "path", "end"]
    assert np.allclose(frames[1].pose[:2], [0.2, 0.0], atol=0.005)
    assert douglas_peucker(np.column_stack([leg, leg, leg]), 0.01) == [0, 100]


def test_a_rotation_in_place_and_a_grasp_are_keyframes():
    n = 100
    pos = np.tile([0.4, 0.0, 0.1], (n, 1))
    angle = np.linspace(0, 0.9, n)  # 0.9 rad about z: a keyframe every 0.2 rad
    quat = np.column_stack([np.cos(angle / 2), 0 * angle, 0 * angle, np.sin(angle / 2)])
    rot = keyframes(recording(pos, quat))
    assert [k.why for k in rot].count("rotation") == 4
    status = np.concatenate([np.full(40, -1.0), np.zeros(10), np.ones(50)])  # no object, moving, holding
    grasp = keyframes(recording(pos, status=status))
    assert [(round(k.t, 2), k.why) for k in grasp] == [(0.0, "start"), (0.5, "gripper"), (0.99, "end")]


def test_tolerances_must_be_positive():
    with pytest.raises(ValueError, match="tolerances must be > 0"):
        keyframes(recording(np.zeros((3, 3))), position_tol=0.0)
    assert keyframes(Recording(*(np.empty((0,) if i % 2 == 0 else (0, c)) for i, c in
                                 enumerate((1, 6, 1, 7, 1, 2))))) == []
