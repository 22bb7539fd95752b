"""The ROS 2 bridge's pure core: its configuration, and the mapping between ROS 2 messages (CDR, through
rosbags) and InTAP's payloads (ARCHITECTURE.md section 3).

ROS -> InTAP: `geometry_msgs/WrenchStamped` -> `robot/ft {t, f, tau}`; `geometry_msgs/PoseStamped` (or the TF
transform between two named frames) -> `robot/pose {t, p, q: [w, x, y, z]}`; a gripper's
`sensor_msgs/JointState` -> `robot/gripper {t, width 0..1, status}`. `t` is the header stamp: the robot's
clock is ROS time. InTAP -> ROS: `robot/cmd {t, p, q, wrench?}` -> a `PoseStamped` target and a
`WrenchStamped` feed-forward (the topics of a Cartesian impedance controller such as cartesian_controllers'
`cartesian_compliance_controller`). Teaching: a `std_msgs/Bool` (true while teaching) or a `sensor_msgs/Joy`
button (a press toggles), and InTAP's own `teach/pedal`, -> `teach/state` (`TeachSwitch`).

Knows nothing of Zenoh; `rmw.py` holds rmw_zenoh's key and token conventions.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from services.ros_bridge import rmw
from shared.robot_limits import DEFAULT_LIMITS, CommandLimits

WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
JOINT_STATE = "sensor_msgs/msg/JointState"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
BOOL = "std_msgs/msg/Bool"
JOY = "sensor_msgs/msg/Joy"
#: ROS 2 distributions and their type stores; Humble's rmw_zenoh writes no type hashes
DISTROS = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY, "kilted": Stores.ROS2_KILTED}
NO_HASH_DISTROS = ("humble",)


class BadSample(ValueError):
    """A ROS sample the bridge cannot map; `reason` names its counter (`rejected.ros.<stream>.<reason>`)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class BridgeConfig:
    """What the bridge maps; the defaults are franka_ros2's topics with ros2_control's force-torque broadcaster
    and cartesian_controllers' compliance controller. Each field is a flag (`--ft-topic`, ...) and a key of the
    `--map FILE` YAML; a topic of None (`none` on the command line, `null` in YAML) is not bridged."""

    domain_id: int = 0  # ROS_DOMAIN_ID of the ROS 2 system (--domain-id; default $ROS_DOMAIN_ID or 0)
    distro: str = "jazzy"  # its ROS 2 distribution: message definitions and type hashes (humble, jazzy, kilted)
    node: str = "intap_bridge"  # the bridge's ROS 2 node name
    ros_namespace: str = "/"  # its ROS 2 namespace; relative topic names are resolved in it
    robot: str = "robot"  # InTAP service name of the robot: its token service/<robot> (`intap executor --robot`)
    silence_s: float = 0.5  # no ROS sample for this long (wall time): the robot's token goes until they resume
    #: geometry_msgs/WrenchStamped of the wrist sensor, sensor frame (ros2_control's force_torque_sensor_broadcaster)
    ft_topic: str | None = "/force_torque_sensor_broadcaster/wrench"
    #: geometry_msgs/PoseStamped of the tool centre in the base frame (franka_robot_state_broadcaster)
    pose_topic: str | None = "/franka_robot_state_broadcaster/current_pose"
    #: the pose from TF instead (both set): the transform from tf_base to tf_tool on /tf and /tf_static
    tf_base: str | None = None
    tf_tool: str | None = None
    #: sensor_msgs/JointState of the gripper's fingers (franka_gripper); the width is the sum of the joints' positions
    gripper_topic: str | None = "/franka_gripper/joint_states"
    gripper_joints: tuple[str, ...] = ()  # the finger joints to add up (empty: every joint of the message)
    gripper_max_width: float = 0.08  # m, the width of the open gripper (width 1)
    #: geometry_msgs/PoseStamped target and WrenchStamped feed-forward (base frame, at the TCP) from robot/cmd
    cmd_pose_topic: str | None = "/cartesian_compliance_controller/target_frame"
    cmd_wrench_topic: str | None = "/cartesian_compliance_controller/target_wrench"
    frame_id: str = "fr3_link0"  # the base frame named in the headers of the commands
    #: std_msgs/Bool of the teach button or pedal: true while the person teaches (a rising edge starts a
    #: demonstration, a falling edge ends it)
    teach_topic: str | None = "/intap/teaching"
    #: or sensor_msgs/Joy (a foot pedal or joystick): each press of button teach_joy_button toggles teaching
    teach_joy_topic: str | None = None
    teach_joy_button: int = 0  # the index into Joy.buttons, from 0 as ROS counts them
    #: the box a commanded tool-centre target must lie in, base frame, m: x0,y0,z0,x1,y1,z1 (a robot/cmd outside
    #: it is not passed on; the bridge's other limits are shared.robot_limits' defaults, docs/robot-side-limits.md)
    workspace: str = "0,-0.45,-0.02,0.85,0.45,0.6"

    def __post_init__(self) -> None:
        if not 0 <= self.domain_id <= 232:
            raise ValueError(f"domain_id is a ROS_DOMAIN_ID, 0..232; got {self.domain_id}")
        if self.distro not in DISTROS:
            raise ValueError(f"distro {self.distro!r} is not one of {', '.join(DISTROS)}")
        if not (self.silence_s > 0 and math.isfinite(self.silence_s)):
            raise ValueError(f"silence_s must be a positive number of seconds, got {self.silence_s}")
        if not (self.gripper_max_width > 0 and math.isfinite(self.gripper_max_width)):
            raise ValueError(f"gripper_max_width must be positive (m), got {self.gripper_max_width}")
        if (self.tf_base is None) != (self.tf_tool is None):
            raise ValueError("the pose from TF needs both tf_base and tf_tool")
        if self.teach_joy_button < 0:
            raise ValueError(f"teach_joy_button is an index into Joy.buttons (0, 1, ...), got {self.teach_joy_button}")
        if not self.node or "/" in self.node or not self.robot or "/" in self.robot or "*" in self.robot:
            raise ValueError(f"node and robot are single names without / or *: {self.node!r}, {self.robot!r}")
        for name in self.topics().values():
            rmw.qualified_name(name, self.ros_namespace)  # a clear error for a bad topic name
        self.limits()  # a clear error for a bad workspace

    def limits(self) -> CommandLimits:
        """The robot side's limits the bridge checks each robot/cmd against before ROS gets it."""
        try:
            box = [float(v) for v in self.workspace.split(",")]
        except ValueError:
            box = []
        if len(box) != 6 or not all(map(math.isfinite, box)) or any(box[i] >= box[i + 3] for i in range(3)):
            raise ValueError(f"workspace is six numbers x0,y0,z0,x1,y1,z1 (m, base frame) with x0 < x1, y0 < y1, "
                             f"z0 < z1; got {self.workspace!r}")
        return replace(DEFAULT_LIMITS, workspace_lo=tuple(box[:3]), workspace_hi=tuple(box[3:]))

    def topics(self) -> dict[str, str]:
        """The bridged topics by role (ft, pose, gripper, teach, teach_joy, cmd_pose, cmd_wrench), fully
        qualified."""
        roles = {"ft": self.ft_topic, "pose": None if self.uses_tf else self.pose_topic,
                 "gripper": self.gripper_topic, "teach": self.teach_topic, "teach_joy": self.teach_joy_topic,
                 "cmd_pose": self.cmd_pose_topic, "cmd_wrench": self.cmd_wrench_topic}
        return {role: rmw.qualified_name(t, self.ros_namespace) for role, t in roles.items() if t}

    @property
    def uses_tf(self) -> bool:
        return self.tf_base is not None


def config_fields() -> dict[str, Any]:
    """Each configuration field and its default."""
    return {f.name: f.default for f in fields(BridgeConfig)}


def make_config(values: Mapping[str, Any], base: BridgeConfig | None = None,
                where: str = "the bridge's map") -> BridgeConfig:
    """`base` (the defaults, ROS_DOMAIN_ID from the environment) with `values` applied, each checked for its type;
    ValueError naming the field for an unknown one or a wrong type."""
    base = base or BridgeConfig(domain_id=_env_domain())
    known = config_fields()
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {', '.join(unknown)}; accepted: {', '.join(known)}")
    out: dict[str, Any] = {}
    for name, value in values.items():
        out[name] = _typed(name, value, known[name], where)
    return replace(base, **out)


def _typed(name: str, value: Any, default: Any, where: str) -> Any:
    topic = name.endswith("_topic") or name in ("tf_base", "tf_tool")
    if topic and (value is None or (isinstance(value, str) and value.lower() == "none")):
        return None
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, tuple):
        ok = isinstance(value, list | tuple) and all(isinstance(v, str) for v in value)
        value = tuple(value) if ok else value
    else:
        ok = isinstance(value, str)
    if not ok:
        raise ValueError(f"{where}: {name} expects {type(default).__name__ if default is not None else 'text'}, "
                         f"got {value!r}")
    return value


def _env_domain() -> int:
    text = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not text:
        return 0
    if not text.isdigit():
        raise ValueError(f"ROS_DOMAIN_ID must be a number, got {text!r}")
    return int(text)


def load_map(path: Path) -> dict[str, Any]:
    """The fields of a YAML map file (a flat mapping of `BridgeConfig` field names); ValueError in words."""
    from ruamel.yaml import YAML, YAMLError  # rosbags' own YAML library

    try:
        data = YAML(typ="safe", pure=True).load(path.read_text())
    except (OSError, YAMLError) as e:
        raise ValueError(f"cannot read the bridge's map {path}: {e}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of field: value, got {type(data).__name__}")
    return data


# ---- CDR through rosbags ----------------------------------------------------------------------------------
class Codec:
    """CDR (de)serialisation and type names of one ROS 2 distribution (rosbags' type store)."""

    def __init__(self, distro: str = "jazzy") -> None:
        self.distro = distro
        self.store = get_typestore(DISTROS[distro])
        self.types = self.store.types

    def type_hash(self, msgtype: str) -> str:
        """The type hash in the key expressions (RIHS01 per REP-2016; Humble has none)."""
        return rmw.NO_TYPE_HASH if self.distro in NO_HASH_DISTROS else self.store.hash_rihs01(msgtype)

    def accepts_hash(self, msgtype: str, type_hash: str) -> bool:
        """Whether a sample keyed with `type_hash` carries this distribution's `msgtype` (a publisher without type
        descriptions, as on Humble, writes no hash: its samples are taken)."""
        return type_hash in (rmw.NO_TYPE_HASH, self.type_hash(msgtype))

    def decode(self, data: bytes, msgtype: str) -> Any:
        try:
            return self.store.deserialize_cdr(data, msgtype)
        except Exception as e:  # rosbags raises SerdeError, and struct/index errors on some truncations
            raise BadSample("cdr", f"not a CDR {msgtype} ({len(data)} bytes): {e}") from None

    def encode(self, msg: Any) -> bytes:
        return bytes(self.store.serialize_cdr(msg, msg.__msgtype__))

    # -- message builders
    def header(self, t: float, frame_id: str) -> Any:
        sec, nanosec = to_stamp(t)
        return self.types["std_msgs/msg/Header"](stamp=self.types["builtin_interfaces/msg/Time"](
            sec=sec, nanosec=nanosec), frame_id=frame_id)

    def vector3(self, v: Iterable[float]) -> Any:
        x, y, z = (float(c) for c in v)
        return self.types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)

    def wrench_stamped(self, t: float, frame_id: str, force: Iterable[float], torque: Iterable[float]) -> Any:
        w = self.types["geometry_msgs/msg/Wrench"](force=self.vector3(force), torque=self.vector3(torque))
        return self.types[WRENCH_STAMPED](header=self.header(t, frame_id), wrench=w)

    def pose_stamped(self, t: float, frame_id: str, p: Iterable[float], q_wxyz: Iterable[float]) -> Any:
        x, y, z = (float(c) for c in p)
        qw, qx, qy, qz = (float(c) for c in q_wxyz)
        pose = self.types["geometry_msgs/msg/Pose"](
            position=self.types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=self.types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))
        return self.types[POSE_STAMPED](header=self.header(t, frame_id), pose=pose)


def to_stamp(t: float) -> tuple[int, int]:
    """Seconds as a ROS stamp (sec, nanosec), rounded to the nanosecond."""
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"a ROS stamp is a time >= 0, got {t}")
    ns = round(t * 1e9)
    return ns // 1_000_000_000, ns % 1_000_000_000


def stamp_seconds(header: Any) -> float:
    """The header's stamp in seconds; BadSample for an unstamped header (0: the publisher set no time)."""
    s = header.stamp
    if s.sec == 0 and s.nanosec == 0:
        raise BadSample("unstamped", f"a message of frame {header.frame_id!r} has no header stamp (0 s): the "
                        "robot's time comes from it; make its publisher stamp it")
    return s.sec + s.nanosec * 1e-9


# ---- ROS -> InTAP -----------------------------------------------------------------------------------------
def wrench_to_ft(msg: Any) -> dict[str, Any]:
    """WrenchStamped -> robot/ft."""
    f, tau = msg.wrench.force, msg.wrench.torque
    return {"t": stamp_seconds(msg.header), "f": [f.x, f.y, f.z], "tau": [tau.x, tau.y, tau.z]}


def _unit_wxyz(x: float, y: float, z: float, w: float) -> list[float]:
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not (math.isfinite(n) and n > 1e-6):
        raise BadSample("quaternion", f"orientation ({x}, {y}, {z}, {w}) is not a rotation (norm {n:.3g})")
    return [w / n, x / n, y / n, z / n]


def pose_to_intap(msg: Any) -> dict[str, Any]:
    """PoseStamped -> robot/pose (the quaternion as w, x, y, z, normalised)."""
    p, o = msg.pose.position, msg.pose.orientation
    return {"t": stamp_seconds(msg.header), "p": [p.x, p.y, p.z], "q": _unit_wxyz(o.x, o.y, o.z, o.w)}


class GripperFromJoints:
    """robot/gripper from a gripper's JointState: the width is the sum of the finger joints' positions over
    `max_width`; the status is moving (0) while the fingers move, else holding (1) when they stopped between
    closed and open (on an object), empty (-1) when closed or open.

    A JointState says nothing of contact: a gripper stopped half open on purpose reads as holding. Fingers move
    while their velocity (where the message has one) or their width's change exceeds `moving_m_s`."""

    def __init__(self, joints: tuple[str, ...], max_width: float, moving_m_s: float = 0.005,
                 closed_m: float = 0.002, open_margin_m: float = 0.002) -> None:
        self.joints = joints
        self.max_width = max_width
        self.moving_m_s = moving_m_s
        self.closed_m = closed_m
        self.open_margin_m = open_margin_m
        self._last: tuple[float, float] | None = None  # (t, width m)

    def __call__(self, msg: Any) -> dict[str, Any]:
        t = stamp_seconds(msg.header)
        names = list(msg.name)
        wanted = self.joints or tuple(names)
        idx = [names.index(j) for j in wanted if j in names]
        if len(idx) != len(wanted) or not idx or len(msg.position) < len(names):
            raise BadSample("joints", f"a gripper JointState with joints {names} and {len(msg.position)} positions "
                            f"lacks {', '.join(j for j in wanted if j not in names) or 'positions'}: set "
                            "gripper_joints to its finger joints")
        width = float(sum(msg.position[i] for i in idx))
        if not math.isfinite(width):
            raise BadSample("value", f"gripper joint positions are not finite: {list(msg.position)}")
        speed = 0.0
        if len(msg.velocity) == len(names):
            speed = float(sum(abs(msg.velocity[i]) for i in idx))
        if self._last is not None and t > self._last[0]:
            speed = max(speed, abs(width - self._last[1]) / (t - self._last[0]))
        self._last = (t, width)
        if speed > self.moving_m_s:
            status = 0
        elif self.closed_m < width < self.max_width - self.open_margin_m:
            status = 1
        else:
            status = -1
        return {"t": t, "width": min(1.0, max(0.0, width / self.max_width)), "status": status}


class TfChain:
    """The transform from `base` to `tool` out of TF's edges (each child frame has one parent): the pose is
    known once every edge on the way is, and its time is the stamp of the newest dynamic edge."""

    def __init__(self, base: str, tool: str) -> None:
        self.base = base
        self.tool = tool
        self._edges: dict[str, tuple[str, np.ndarray, Rotation, float]] = {}  # child -> (parent, p, R, t)

    def offer(self, msg: Any, static: bool = False) -> dict[str, Any] | None:
        """Take a TFMessage's transforms; the robot/pose they make now (None while the chain is incomplete or
        the message touched none of its edges)."""
        children = set()
        for tr in msg.transforms:
            child = tr.child_frame_id.lstrip("/")
            parent = tr.header.frame_id.lstrip("/")
            v, r = tr.transform.translation, tr.transform.rotation
            wxyz = _unit_wxyz(r.x, r.y, r.z, r.w)
            t = -math.inf if static else stamp_seconds(tr.header)
            self._edges[child] = (parent, np.array([v.x, v.y, v.z]),
                                  Rotation.from_quat([wxyz[1], wxyz[2], wxyz[3], wxyz[0]]), t)
            children.add(child)
        return self.pose() if children & self._chain_frames() else None

    def _chain_frames(self) -> set[str]:
        frames, frame = set(), self.tool
        while frame in self._edges and frame not in frames and frame != self.base:
            frames.add(frame)
            frame = self._edges[frame][0]
        return frames

    def pose(self) -> dict[str, Any] | None:
        p, rot, t, frame, seen = np.zeros(3), Rotation.identity(), -math.inf, self.tool, set()
        while frame != self.base:
            if frame not in self._edges or frame in seen:
                return None
            seen.add(frame)
            parent, p_e, r_e, t_e = self._edges[frame]
            p, rot = p_e + r_e.apply(p), r_e * rot  # the chain so far, expressed in the parent's frame
            t = max(t, t_e)
            frame = parent
        if not math.isfinite(t):
            return None  # static edges only: no robot time
        x, y, z, w = rot.as_quat()
        return {"t": t, "p": [float(c) for c in p], "q": _unit_wxyz(x, y, z, w)}


class SequenceCheck:
    """Per publisher (its GID): samples lost on the way (gaps in the sequence numbers) and repeated ones."""

    def __init__(self) -> None:
        self._last: dict[bytes, int] = {}
        self.lost = 0
        self.repeated = 0

    def offer(self, gid: bytes, seq: int) -> None:
        last = self._last.get(gid)
        if last is not None:
            if seq > last + 1:
                self.lost += seq - last - 1
            elif seq <= last:
                self.repeated += 1
                return
        self._last[gid] = seq

    @property
    def publishers(self) -> int:
        return len(self._last)


# ---- teaching ---------------------------------------------------------------------------------------------
#: teach/state is repeated this often (robot time) while recording, as the simulator does: a service that
#: (re)starts mid-demonstration learns of it, and of its start (`t_start`)
STATE_EVERY_S = 1.0


class TeachRefused(ValueError):
    """A start of teaching the bridge cannot honour; `reason` names its counter (`teach.refused.<reason>`)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def joy_pressed(msg: Any, button: int) -> bool:
    """Whether button `button` of a sensor_msgs/Joy is down; BadSample when the Joy has no such button."""
    if button >= len(msg.buttons):
        raise BadSample("button", f"a Joy with {len(msg.buttons)} buttons has no button {button} (counted from "
                        "0): set teach_joy_button to the pedal's button")
    return bool(msg.buttons[button])


class TeachSwitch:
    """`teach/state` of a ROS robot: a demonstration spans from a start to a stop, each at the robot time of the
    newest robot sample (`t`): a Bool has no header, a Joy's stamp is the joystick computer's clock, InTAP's
    `teach/pedal` carries wall time.

    A Bool acts by its edges only (a Bool repeated at a rate changes nothing, so a pedal press in between is not
    undone by the next sample); presses (a Joy button going down, `teach/pedal`) toggle; `stop` also ends a
    demonstration when the robot goes silent. Each start is a new demonstration `<robot>-<UTC time>`. Each method
    returns the `teach/state` to publish, or None when nothing changes."""

    def __init__(self, robot: str, every_s: float = STATE_EVERY_S) -> None:
        self.robot = robot
        self.every_s = every_s
        self.recording = False
        self.demo_id = ""
        self.t_start: float | None = None
        self._level = False  # the Bool's last value
        self._button = False  # the Joy button's last state
        self._next = math.inf  # robot time of the next periodic teach/state: on a grid from the start
        self._last_base = ""  # the last demo_id's time part, and how many demonstrations began in that second
        self._same = 0

    def level(self, on: bool, t: float | None, now: datetime) -> dict[str, Any] | None:
        """The Bool said `on`. TeachRefused for a start without robot time (the edge is spent all the same: the
        next start needs the next rising edge)."""
        changed, self._level = on != self._level, on
        if not changed:
            return None
        return self.start(t, now) if on else self.stop(t)

    def button(self, pressed: bool, t: float | None, now: datetime) -> dict[str, Any] | None:
        """A Joy button's state: going down toggles."""
        down, self._button = pressed and not self._button, pressed
        return self.toggle(t, now) if down else None

    def toggle(self, t: float | None, now: datetime) -> dict[str, Any] | None:
        """A press (`teach/pedal`, a Joy button)."""
        return self.stop(t) if self.recording else self.start(t, now)

    def start(self, t: float | None, now: datetime) -> dict[str, Any] | None:
        if self.recording:
            return None
        if t is None:
            raise TeachRefused("no_robot", f"teaching not started: no sample of robot {self.robot}'s streams "
                               "within silence_s, so there is no robot time to start at (is its driver running, "
                               "are the topics right? `intap status`); press again once it streams")
        base = f"{self.robot}-{now.astimezone(UTC):%Y%m%dT%H%M%SZ}"
        self._same = self._same + 1 if base == self._last_base else 1
        self._last_base = base
        self.recording, self.t_start, self._next = True, t, t + self.every_s
        self.demo_id = base if self._same == 1 else f"{base}-{self._same}"
        return self._state(t)

    def stop(self, t: float | None) -> dict[str, Any] | None:
        if not self.recording:
            return None
        self.recording = False
        return self._state(self.t_start if t is None else t)

    def due(self, t: float | None) -> dict[str, Any] | None:
        """The periodic `teach/state` while recording: once every `every_s` of robot time since the start."""
        if not self.recording or t is None:
            return None
        if t < self._next - self.every_s:  # the robot's clock went back: its grid starts again here
            self._next = t
        if t < self._next:
            return None
        self._next += self.every_s * (math.floor((t - self._next) / self.every_s) + 1)
        return self._state(t)

    def _state(self, t: float) -> dict[str, Any]:
        msg: dict[str, Any] = {"t": t, "recording": self.recording, "demo_id": self.demo_id}
        return {**msg, "t_start": self.t_start} if self.recording else msg


# ---- InTAP -> ROS -----------------------------------------------------------------------------------------
@dataclass
class RosCommand:
    """One robot/cmd as ROS messages; what ROS gets no message for is named in `not_bridged`."""

    pose: Any
    wrench: Any
    not_bridged: list[str] = field(default_factory=list)


def cmd_to_ros(cmd: Mapping[str, Any], codec: Codec, frame_id: str) -> RosCommand:
    """robot/cmd -> a PoseStamped target and a WrenchStamped feed-forward (zero when the command has none: a
    compliance controller keeps its last target wrench, and InTAP's command without one means none)."""
    t = float(cmd["t"])
    wrench = list(cmd.get("wrench") or [0.0] * 6)
    return RosCommand(pose=codec.pose_stamped(t, frame_id, cmd["p"], cmd["q"]),
                      wrench=codec.wrench_stamped(t, frame_id, wrench[:3], wrench[3:]),
                      not_bridged=[k for k in ("gripper", "stiffness") if k in cmd])
