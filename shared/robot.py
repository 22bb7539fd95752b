"""The robot seam: the small robot interface and the `robot/cmd` command every robot side parses.

A robot joins InTAP on the key space (`robot/ft`, `robot/pose`, `robot/gripper` out, `robot/cmd` in, the
token `service/robot`); two robot sides do that today: the MuJoCo cell (`services/sensor_sim`, whose `Cell`
implements `Robot`) and the ROS 2 bridge (`services/ros_bridge`, for a real arm's ROS driver). Both parse a
command with `parse_cmd` and check it against the robot side's own limits (`shared.robot_limits`,
docs/robot-side-limits.md) before the arm follows it: whoever sends a command, a command outside them is
refused and the arm holds its last accepted target.

`Robot` follows LeRobot's `Robot` (connect / read / send / disconnect) and reachy_mini's split between one
abstract backend and its simulated and real implementations: a Python driver of an arm without ROS 2
implements it. Payload formats are the contract's; nothing here knows of Zenoh.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared import keys
from shared.schema import SchemaError, validate


class CommandError(ValueError):
    """A robot command that cannot be executed (malformed, out of range, outside the workspace)."""


class CommandRefused(CommandError):
    """A command the robot does not follow; `reason` names the limit (a health counter's last part)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class RobotCommand:
    """A 6-D impedance target for the tool-centre point, base frame (the `robot/cmd` payload, parsed)."""

    p: np.ndarray  # (3,) m
    q: np.ndarray  # (4,) [w, x, y, z], unit
    wrench: np.ndarray | None = None  # (6,) feed-forward [fx, fy, fz, tx, ty, tz] the robot applies at the TCP
    stiffness: np.ndarray | None = None  # (6,) [kx, ky, kz] N/m, [krx, kry, krz] Nm/rad
    gripper: str | None = None  # "open" / "close"
    t: float | None = None  # s, robot time of the newest sample its sender had seen (None: not checked)


@dataclass(frozen=True)
class RobotSample:
    """The latest reading of every stream, units as in the contract."""

    t: float
    ft: np.ndarray  # (6,) raw wrench in the sensor frame, tool weight included
    pose: np.ndarray  # (7,) tool-centre [x, y, z, qw, qx, qy, qz], base frame
    width: float  # gripper opening 0 (closed) .. 1 (open)
    status: int  # -1 no object, 0 moving, 1 holding


class Robot(ABC):
    """A robot arm with a wrist force/torque sensor and a two-finger gripper."""

    @abstractmethod
    def connect(self) -> None:
        """Open the connection (a simulator: build and settle the scene)."""

    @abstractmethod
    def disconnect(self) -> None:
        """Release the robot; further reads and sends are errors."""

    @property
    @abstractmethod
    def is_connected(self) -> bool: ...

    @abstractmethod
    def read(self) -> RobotSample:
        """The latest sample of all streams."""

    @abstractmethod
    def send(self, cmd: RobotCommand) -> None:
        """Set the impedance target (and the gripper, if the command names it), within the robot's limits.

        Raises `CommandRefused` for a command outside them (stale, a jump, too much force or stiffness);
        the robot then keeps following its last accepted target, at most at its speed limit."""

    @property
    @abstractmethod
    def tool(self) -> dict[str, Any]:
        """The payload below the sensor, `{name, mass, com}` (com in the sensor frame), as `robot/tool`."""


def parse_cmd(msg: Mapping[str, Any]) -> RobotCommand:
    """Validate a `robot/cmd` payload's form (schema, unit quaternion) into a `RobotCommand`.

    Raises `CommandRefused` saying what is wrong; the robot's limits are checked when it is sent.
    """
    try:
        m = validate(keys.ROBOT_CMD, msg)
    except SchemaError as e:
        raise CommandRefused("schema", f"bad robot/cmd: {e}") from None
    q = np.array(m["q"])
    n = float(np.linalg.norm(q))
    if not 0.9 < n < 1.1:
        raise CommandRefused("quaternion", f"bad robot/cmd: q has norm {n:.3g}, expected a unit quaternion "
                             "[w, x, y, z]")
    wrench = np.array(m["wrench"]) if "wrench" in m else None
    stiffness = np.array(m["stiffness"]) if "stiffness" in m else None
    return RobotCommand(p=np.array(m["p"]), q=q / n, wrench=wrench, stiffness=stiffness, gripper=m.get("gripper"),
                        t=float(m["t"]))
