"""ROS 2 messages <-> InTAP payloads: the one topic mapping of the rosbag2 files (`shared.rosbag`), for the
ros-bridge to reuse on the live side.

- `robot/ft` <-> `geometry_msgs/msg/WrenchStamped`: `t` = header.stamp, `f` = wrench.force, `tau` =
  wrench.torque (sensor frame);
- `robot/pose` <-> `geometry_msgs/msg/PoseStamped`: `t` = header.stamp, `p` = pose.position, `q` = [w, x, y, z]
  of pose.orientation;
- `robot/gripper` <-> `sensor_msgs/msg/JointState`: `width` = position of the joint `gripper` (else of the
  message's first joint), `status` = position of the joint `gripper_status` where there is one, else 1
  (holding, as for a CSV without gripper columns: ARCHITECTURE.md section 5).

Times: header.stamp is seconds + nanoseconds; InTAP's `t` is the same instant in seconds (`stamp_seconds`,
`stamp_of`). The functions take and return message objects of a rosbags typestore (`typestore()`): the bridge's
own (rclpy) messages have the same fields.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
JOINT_STATE = "sensor_msgs/msg/JointState"
STRING = "std_msgs/msg/String"
#: the joints of the gripper's JointState: its opening (0 closed .. 1 open) and InTAP's status (-1, 0, 1)
GRIPPER_JOINT = "gripper"
GRIPPER_STATUS_JOINT = "gripper_status"
#: the frames InTAP's samples are in (ARCHITECTURE.md section 3)
SENSOR_FRAME = "ft_sensor"
BASE_FRAME = "base"


@functools.cache
def typestore() -> Any:
    """The ROS 2 (Humble) message types, from rosbags: what the bags are read and written with."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def stamp_seconds(stamp: Any) -> float:
    """A builtin_interfaces/Time as seconds (through integer nanoseconds: 0.002 s stays 0.002)."""
    return (int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)) / 1e9


def stamp_of(t: float) -> Any:
    """Seconds as a builtin_interfaces/Time (rounded to the nanosecond)."""
    ns = int(round(t * 1e9))
    return typestore().types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(t: float, frame_id: str) -> Any:
    return typestore().types["std_msgs/msg/Header"](stamp=stamp_of(t), frame_id=frame_id)


def _vector3(v: Any) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def wrench_to_ft(msg: Any) -> dict[str, Any]:
    """A WrenchStamped as a `robot/ft` payload."""
    return {"t": stamp_seconds(msg.header.stamp), "f": _vector3(msg.wrench.force),
            "tau": _vector3(msg.wrench.torque)}


def ft_to_wrench(payload: dict[str, Any], frame_id: str = SENSOR_FRAME) -> Any:
    """A `robot/ft` payload as a WrenchStamped."""
    types = typestore().types
    v3 = types["geometry_msgs/msg/Vector3"]
    return types[WRENCH_STAMPED](header=_header(payload["t"], frame_id), wrench=types["geometry_msgs/msg/Wrench"](
        force=v3(*map(float, payload["f"])), torque=v3(*map(float, payload["tau"]))))


def pose_to_payload(msg: Any) -> dict[str, Any]:
    """A PoseStamped as a `robot/pose` payload (quaternion reordered to [w, x, y, z])."""
    o = msg.pose.orientation
    return {"t": stamp_seconds(msg.header.stamp), "p": _vector3(msg.pose.position),
            "q": [float(o.w), float(o.x), float(o.y), float(o.z)]}


def payload_to_pose(payload: dict[str, Any], frame_id: str = BASE_FRAME) -> Any:
    """A `robot/pose` payload as a PoseStamped."""
    types = typestore().types
    w, x, y, z = map(float, payload["q"])
    pose = types["geometry_msgs/msg/Pose"](position=types["geometry_msgs/msg/Point"](*map(float, payload["p"])),
                                           orientation=types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
    return types[POSE_STAMPED](header=_header(payload["t"], frame_id), pose=pose)


def joint_state_to_gripper(msg: Any, joint: str = GRIPPER_JOINT) -> dict[str, Any]:
    """A gripper's JointState as a `robot/gripper` payload: the position of `joint` (else of the message's
    first joint) as the width, that of `gripper_status` as the status (1, holding, without one). ValueError
    for a message without a position."""
    names = list(msg.name)
    position = [float(x) for x in msg.position]
    if not position:
        raise ValueError("a JointState without positions")
    width = position[names.index(joint)] if joint in names and names.index(joint) < len(position) else position[0]
    status = 1
    if GRIPPER_STATUS_JOINT in names and names.index(GRIPPER_STATUS_JOINT) < len(position):
        value = position[names.index(GRIPPER_STATUS_JOINT)]
        status = int(value) if math.isfinite(value) and value == int(value) else value  # a non-integer: refused later
    return {"t": stamp_seconds(msg.header.stamp), "width": width, "status": status}


def gripper_to_joint_state(payload: dict[str, Any]) -> Any:
    """A `robot/gripper` payload as a JointState of two joints: `gripper` (its width) and `gripper_status`."""
    import numpy as np

    return typestore().types[JOINT_STATE](
        header=_header(payload["t"], BASE_FRAME), name=[GRIPPER_JOINT, GRIPPER_STATUS_JOINT],
        position=np.array([float(payload["width"]), float(payload["status"])]), velocity=np.empty(0),
        effort=np.empty(0))


def text_message(text: str) -> Any:
    """A std_msgs/String."""
    return typestore().types[STRING](data=text)


@dataclass(frozen=True)
class RosTopics:
    """Which bag topics hold the robot streams; None: picked from the types found."""

    ft: str | None = None
    pose: str | None = None
    gripper: str | None = None


def add_topic_args(p: Any) -> None:
    """The flags that choose a ROS 2 bag's topics (commands that read recordings)."""
    g = p.add_argument_group("ROS 2 bags (rosbag2 folder, ROS 2 .mcap or .db3; default: the one topic of each type)")
    g.add_argument("--ft-topic", metavar="TOPIC", help=f"the {WRENCH_STAMPED} topic of the wrench")
    g.add_argument("--pose-topic", metavar="TOPIC", help=f"the {POSE_STAMPED} topic of the tool pose")
    g.add_argument("--gripper-topic", metavar="TOPIC",
                   help=f"the gripper's {JOINT_STATE} topic (default: the one with 'gripper' in its name)")


def topics_from_args(args: Any) -> RosTopics:
    return RosTopics(getattr(args, "ft_topic", None), getattr(args, "pose_topic", None),
                     getattr(args, "gripper_topic", None))
