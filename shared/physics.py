"""The physics several parts need: gravity, frames of unit quaternions, the wrench a tool's weight puts on
the sensor, and the minimum-jerk blend.

Quaternions are [w, x, y, z]; a frame's rotation takes frame coordinates to the base frame, gravity along
-z of the base. These functions are vectorised over rows (n samples at once) and Zenoh- and MuJoCo-free.
"""

from __future__ import annotations

from typing import overload

import numpy as np

GRAVITY = 9.81  # m/s^2


def rotation_matrices(quat: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations (frame -> base) of unit quaternions [w, x, y, z]."""
    w, x, y, z = quat.T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)


def tool_weight_wrench(quat: np.ndarray, mass: np.ndarray, com: np.ndarray) -> np.ndarray:
    """(n, 6) wrench the tool's weight puts on the sensor, in the sensor frame."""
    w, x, y, z = quat.T
    # the last row of `rotation_matrices` (R^T [0, 0, 1]), the cross product written out as np.cross does it
    rz = (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    f0, f1, f2 = (-GRAVITY * mass * r for r in rz)
    c0, c1, c2 = com.T
    return np.stack([f0, f1, f2, c1 * f2 - c2 * f1, c2 * f0 - c0 * f2, c0 * f1 - c1 * f0], axis=1)


@overload
def min_jerk(s: float) -> float: ...
@overload
def min_jerk(s: np.ndarray) -> np.ndarray: ...
def min_jerk(s: float | np.ndarray) -> float | np.ndarray:
    """The minimum-jerk blend 0..1 of s (clipped to [0, 1]): 10 s^3 - 15 s^4 + 6 s^5."""
    # a plain float stays a float (the simulated person's profiles call this per physics step)
    s = min(1.0, max(0.0, s)) if isinstance(s, float | int) else np.clip(s, 0.0, 1.0)
    return s * s * s * (10 - 15 * s + 6 * s * s)
