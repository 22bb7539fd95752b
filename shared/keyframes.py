"""Keyframes of a demonstration: the time-line based task graph (TBTG) the thesis's user study compares the
skill graph with (issue 24). A keyframe is a pose the robot passes through: where the path turns (Douglas-
Peucker on the tool positions, within `position_tol` metres), where the orientation has turned by more than
`rotation_tol` radians since the last keyframe, and where the gripper comes to rest in another state
(status -1 no object / 1 holding, after 0 moving). The first and last
samples are keyframes. Pure: numpy in, keyframes out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.recording import Recording

POSITION_TOL_M = 0.01
ROTATION_TOL_RAD = 0.2
#: why a sample is a keyframe
REASONS = ("start", "end", "path", "rotation", "gripper")


@dataclass(frozen=True)
class Keyframe:
    t: float
    pose: tuple[float, ...]  # x, y, z, qw, qx, qy, qz
    why: str  # one of REASONS

    def to_msg(self) -> dict[str, object]:
        """The keyframe as the `graph/keyframes` reply carries it: `{t, p, q, why}`."""
        return {"t": self.t, "p": list(self.pose[:3]), "q": list(self.pose[3:]), "why": self.why}


def douglas_peucker(points: np.ndarray, tol: float) -> list[int]:
    """Indices of the points that keep every point within `tol` of the polyline through them (iterative, so a
    long recording needs no deep recursion); the first and last always."""
    n = len(points)
    if n <= 2:
        return list(range(n))
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        seg = points[b] - points[a]
        length = float(np.linalg.norm(seg))
        rel = points[a + 1:b] - points[a]
        if length < 1e-12:
            dist = np.linalg.norm(rel, axis=1)
        else:
            dist = np.linalg.norm(np.cross(rel, seg / length), axis=1)
        k = int(np.argmax(dist))
        if dist[k] > tol:
            m = a + 1 + k
            keep[m] = True
            stack += [(a, m), (m, b)]
    return np.flatnonzero(keep).tolist()


def _angle(q0: np.ndarray, q1: np.ndarray) -> float:
    return 2.0 * float(np.arccos(min(1.0, abs(float(np.dot(q0, q1))))))


def keyframes(rec: Recording, position_tol: float = POSITION_TOL_M,
              rotation_tol: float = ROTATION_TOL_RAD) -> list[Keyframe]:
    """The keyframes of a recording's pose and gripper streams, in time order."""
    if not position_tol > 0 or not rotation_tol > 0:
        raise ValueError("the keyframe tolerances must be > 0")
    t, pose = rec.pose_t, rec.pose
    if len(t) == 0:
        return []
    why: dict[int, str] = {i: "path" for i in douglas_peucker(pose[:, :3], position_tol)}
    ref = pose[0, 3:]
    for i in range(1, len(t)):
        if i in why:
            ref = pose[i, 3:]
        elif _angle(ref, pose[i, 3:]) > rotation_tol:
            why[i] = "rotation"
            ref = pose[i, 3:]
    if rec.has_gripper:
        # the gripper comes to rest in another state (holding / no object) after moving: an opening or a grasp
        status = rec.grip[:, 1]
        settled = [j for j in range(1, len(status)) if status[j] != status[j - 1] and status[j] != 0]
        for j in settled:
            why[int(min(np.searchsorted(t, rec.grip_t[j]), len(t) - 1))] = "gripper"
    why[0], why[len(t) - 1] = "start", "end"
    return [Keyframe(float(t[i]), tuple(float(x) for x in pose[i]), why[i]) for i in sorted(why)]
