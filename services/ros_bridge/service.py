"""`intap ros-bridge`: a ROS 2 robot on InTAP's keys, through rmw_zenoh (ROS 2's Zenoh middleware) on the same
Zenoh router: no DDS and no ROS installation on this side (thin wiring around `core` and `rmw`).

It joins the ROS 2 graph as a node (`--node`, liveliness tokens as rmw_zenoh declares them), takes the robot's
topics (the wrench, the tool pose or its TF, the gripper's joint state: `core.BridgeConfig`, flags or `--map
FILE`), decodes their CDR with rosbags and publishes `robot/ft`, `robot/pose`, `robot/gripper` in the cell's
namespace, each with the robot time of its header stamp. `robot/cmd` goes out as a `PoseStamped` target and a
`WrenchStamped` feed-forward with rmw_zenoh's attachment. The robot's liveliness token `service/<robot>` is
held only while ROS samples arrive: it goes after `--silence-s` (0.5 s) without one and comes back with the
next, so the executor (`intap executor --robot NAME`) never moves a robot whose driver went quiet. Samples the
bridge cannot map (bad CDR, no stamp, a foreign type definition) are counted in its health and logged.

Teaching: the robot's teach button (`--teach-topic`, a `std_msgs/Bool`, true while teaching; or a
`sensor_msgs/Joy` button, `--teach-joy-topic`) and InTAP's own `teach/pedal` (the page, `intap teach`) start
and stop demonstrations: the bridge publishes `teach/state` at the robot time of the newest robot sample, every
second while recording, and ends a demonstration when the robot goes silent (`core.TeachSwitch`).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import fields, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from zenoh.ext import HistoryConfig, declare_advanced_subscriber

from services.ros_bridge import core, rmw
from shared import keys, schema
from shared.robot import CommandRefused, parse_cmd
from shared.robot_limits import PoseHistory, ThrottledLog, check_command
from shared.service import Service
from shared.session import SessionSettings, open_session, settings_from_args

#: the ROS type of each input stream and the InTAP key it feeds
INPUTS = {"ft": (core.WRENCH_STAMPED, keys.ROBOT_FT), "pose": (core.POSE_STAMPED, keys.ROBOT_POSE),
          "gripper": (core.JOINT_STATE, keys.ROBOT_GRIPPER)}
OUTPUTS = {"cmd_pose": core.POSE_STAMPED, "cmd_wrench": core.WRENCH_STAMPED}
TF_TOPICS = {"tf": "/tf", "tf_static": "/tf_static"}
#: the teach button or pedal: its ROS type by role
TEACH_INPUTS = {"teach": core.BOOL, "teach_joy": core.JOY}


class RosBridgeService(Service):
    """Bridge a ROS 2 robot (rmw_zenoh on the same router) to InTAP's robot keys."""

    name = "ros-bridge"
    tick_period = 0.05  # how often the robot's presence is judged

    def __init__(self, settings: SessionSettings | None = None, config: core.BridgeConfig | None = None) -> None:
        super().__init__(settings)
        self.config = config or core.make_config({})
        self.codec = core.Codec(self.config.distro)
        self.seq = core.SequenceCheck()
        self._ros: zenoh.Session | None = None
        self._ros_declared: list[Any] = []
        self._pubs: dict[str, tuple[zenoh.Publisher, bytes]] = {}  # role -> (publisher, its GID)
        self._sent: dict[str, int] = {}  # role -> sequence number of its last sample
        self._robot_token: Any = None
        self._last_sample = -1e9  # monotonic time of the last ROS sample mapped
        self._mappers: dict[str, Any] = {}
        self._tf = core.TfChain(self.config.tf_base, self.config.tf_tool) if self.config.uses_tf else None
        self.keys: dict[str, str] = {}  # role -> its ROS key expression
        self.teach = core.TeachSwitch(self.config.robot)
        self._robot_t: float | None = None  # robot time of the newest robot sample passed on
        # the robot side's own check of robot/cmd (docs/robot-side-limits.md): whoever puts a command, ROS gets
        # only one within the limits, near the last target passed on or the tool; a refused one is not passed on
        # and the controller keeps following its last target
        self.limits = self.config.limits()
        self._pose: np.ndarray | None = None  # (7,) the tool's newest pose passed on as robot/pose
        self._poses = PoseHistory(self.limits.max_age_s + 1.0)
        self._target: np.ndarray | None = None  # (7,) the last target passed on to ROS
        self._refusals = ThrottledLog(self.log)

    # ---- flags ---------------------------------------------------------------------------------------------
    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        g = parser.add_argument_group("ROS 2 mapping (defaults: franka_ros2, ros2_control's force-torque "
                                      "broadcaster, cartesian_controllers' compliance controller)")
        g.add_argument("--map", type=Path, metavar="FILE",
                       help="YAML file of the fields below (field: value, the names with underscores); flags win")
        for f in fields(core.BridgeConfig):
            flag = "--" + f.name.replace("_", "-")
            kind = {int: int, float: float}.get(type(f.default), str)
            shown = ",".join(f.default) if isinstance(f.default, tuple) else f.default
            g.add_argument(flag, dest=f"ros_{f.name}", type=kind, metavar=f.name.upper().split("_")[-1],
                           help=f"(default {shown if shown not in ('', None) else 'none'})"
                           + ("; 'none': not bridged" if f.name.endswith("_topic") else "")
                           + ("; comma-separated" if isinstance(f.default, tuple) else ""))

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> RosBridgeService:
        values = core.load_map(args.map) if args.map else {}
        for f in fields(core.BridgeConfig):
            given = getattr(args, f"ros_{f.name}")
            if given is not None:
                values[f.name] = [j for j in given.split(",") if j] if isinstance(f.default, tuple) else given
        where = f"the bridge's map {args.map}" if args.map else "the bridge's flags"
        return cls(settings_from_args(args), core.make_config(values, where=where))

    # ---- lifecycle -----------------------------------------------------------------------------------------
    def setup(self) -> None:
        c = self.config
        # ROS keys lie outside the cell's namespace: a session of the same identity without it
        self._ros = open_session(replace(self.settings, namespace=""))
        node = rmw.Node(c.domain_id, str(self._ros.info.zid()), 0, c.node, c.ros_namespace)
        self._token(node.token())
        put = self._enqueue
        topics = c.topics()
        entity = 0
        for role, (msgtype, _) in INPUTS.items():
            if role in topics:
                entity += 1
                self._ros_input(node, entity, role, topics[role], msgtype, put)
        for role, msgtype in TEACH_INPUTS.items():
            if role in topics:
                entity += 1
                self._ros_input(node, entity, role, topics[role], msgtype, put)
        if self._tf is not None:
            for role, topic in TF_TOPICS.items():
                entity += 1
                self._ros_input(node, entity, role, topic, core.TF_MESSAGE, put, history=role == "tf_static")
        if "gripper" in topics:
            self._mappers["gripper"] = core.GripperFromJoints(c.gripper_joints, c.gripper_max_width)
        for role, msgtype in OUTPUTS.items():
            if role in topics:
                entity += 1
                h = self.codec.type_hash(msgtype)
                token = node.entity_token(entity, rmw.PUBLISHER, topics[role], msgtype, h)
                self._token(token)
                self.keys[role] = rmw.topic_key(c.domain_id, topics[role], msgtype, h)
                pub = self._ros.declare_publisher(self.keys[role], congestion_control=zenoh.CongestionControl.BLOCK)
                self._ros_declared.append(pub)
                self._pubs[role] = (pub, rmw.gid(token))
        self.subscribe(keys.ROBOT_CMD, self._on_cmd)
        self.subscribe(keys.TEACH_PEDAL, self._on_pedal)
        self.queryable(keys.service_health(c.robot), lambda args, key: self.robot_health())
        self.log.info("ROS 2 domain %d (%s) as node %s: %s", c.domain_id, c.distro, c.node,
                      ", ".join(f"{r} {k}" for r, k in self.keys.items()))

    def _ros_input(self, node: rmw.Node, entity: int, role: str, topic: str, msgtype: str, put: Any,
                   history: bool = False) -> None:
        c = self.config
        h = self.codec.type_hash(msgtype)
        self._token(node.entity_token(entity, rmw.SUBSCRIPTION, topic, msgtype, h, rmw.QOS_BEST_EFFORT))
        # any hash chunk: a Humble publisher writes none; a foreign one is refused, counted, in _on_ros
        self.keys[role] = rmw.topic_key(c.domain_id, topic, msgtype, "*")

        def on_sample(s: zenoh.Sample, r: str = role) -> None:
            put(("ros", r, (str(s.key_expr), s.payload.to_bytes(),
                            None if s.attachment is None else s.attachment.to_bytes())))

        # on Zenoh's own thread, not one Python thread per subscriber (zenoh-python's default): so the worker
        # takes the ROS samples in the order they arrive across topics, and a press of the teach button is
        # stamped with the robot time of the sample that came just before it (with a thread per subscriber,
        # the button's sample was taken up to 130 ms of robot time late, behind the wrench's)
        on_sample = zenoh.handlers.Callback(on_sample, indirect=False)

        if history:  # TRANSIENT_LOCAL (tf_static): rmw_zenoh keeps it in an advanced publisher's cache
            sub = declare_advanced_subscriber(self._ros, self.keys[role], on_sample,
                                              history=HistoryConfig(detect_late_publishers=True))
        else:
            sub = self._ros.declare_subscriber(self.keys[role], on_sample)
        self._ros_declared.append(sub)

    def _token(self, key: str) -> None:
        self._ros_declared.append(self._ros.liveliness().declare_token(key))

    def teardown(self) -> None:
        ended = self.teach.stop(self._robot_t)
        if ended is not None:
            self._teach(ended, "stopped.bridge_stop")
            self.log.warning("the bridge stops: demonstration %s ended at robot time %.3f s", ended["demo_id"],
                             ended["t"])
        self._set_robot_alive(False)
        for d in reversed(self._ros_declared):
            try:
                d.undeclare()
            except Exception:  # already gone with a closing session
                pass
        if self._ros is not None:
            self._ros.close()

    def health_details(self) -> dict[str, Any]:
        c = self.config
        age = time.monotonic() - self._last_sample
        return {"robot": c.robot, "robot_alive": self._robot_token is not None,
                "last_ros_sample_s": round(age, 3) if age < 1e8 else None,
                "ros": {"domain_id": c.domain_id, "distro": c.distro, "node": c.node, "keys": dict(self.keys)},
                "teach": {"recording": self.teach.recording, "demo_id": self.teach.demo_id,
                          "t_start": self.teach.t_start},
                "ros_publishers": self.seq.publishers, "ros_lost": self.seq.lost, "ros_repeated": self.seq.repeated}

    def robot_health(self) -> dict[str, Any]:
        """The health of the robot the bridge stands for (`service/<robot>/health`)."""
        return {**self.health(), "name": self.config.robot, "bridged_by": self.name}

    # ---- ROS -> InTAP --------------------------------------------------------------------------------------
    def _dispatch(self, item: tuple[str, Any, Any]) -> None:
        kind, role, data = item
        if kind == "ros":
            self._guard(f"ros.{role}", self._on_ros, role, *data)
        else:
            super()._dispatch(item)

    def _on_ros(self, role: str, key: str, payload: bytes, attachment: bytes | None) -> None:
        self.counters[f"received.ros.{role}"] += 1
        self._check_attachment(role, attachment)  # whatever the payload: a gap in the sequence is a loss
        msgtype = core.TF_MESSAGE if role in TF_TOPICS else TEACH_INPUTS.get(role) or INPUTS[role][0]
        try:
            type_hash = key.rsplit("/", 1)[-1]
            if not self.codec.accepts_hash(msgtype, type_hash):
                raise core.BadSample("type_hash", f"type hash {type_hash} is not {self.config.distro}'s "
                                     f"{msgtype} ({self.codec.type_hash(msgtype)}): the robot's message "
                                     "definition differs; set --distro to the robot's ROS 2 distribution")
            msg = self.codec.decode(payload, msgtype)
            if role in TEACH_INPUTS:
                self._on_teach_input(role, msg)
                return
            if role in TF_TOPICS:
                out = self._tf.offer(msg, static=role == "tf_static")
                target = keys.ROBOT_POSE
            else:
                target = INPUTS[role][1]
                out = self._mappers[role](msg) if role in self._mappers else (
                    core.wrench_to_ft(msg) if role == "ft" else core.pose_to_intap(msg))
        except core.BadSample as e:
            self._rejected(f"rejected.ros.{role}.{e.reason}", f"rejected a ROS sample on {key}: {e}")
            return
        self._set_robot_alive(True)
        if out is None:
            return
        try:
            self.publish(target, out, drop=True)
        except schema.SchemaError as e:
            self._rejected(f"rejected.ros.{role}.value", f"rejected a ROS sample on {key}: as {target}: {e}")
            return
        self._robot_t = out["t"] if self._robot_t is None else max(self._robot_t, out["t"])
        if target == keys.ROBOT_POSE:
            self._pose = np.array([*out["p"], *out["q"]])
            self._poses.add(out["t"], self._pose)

    def _check_attachment(self, role: str, attachment: bytes | None) -> None:
        if attachment is None:
            self.counters[f"ros.no_attachment.{role}"] += 1
            return
        try:
            a = rmw.Attachment.decode(attachment)
        except ValueError as e:
            self._rejected(f"ros.bad_attachment.{role}", f"a ROS sample on {role} has a bad attachment: {e}")
            return
        self.seq.offer(a.source_gid, a.sequence_number)

    # ---- the robot's presence ------------------------------------------------------------------------------
    def on_tick(self) -> None:
        if self._robot_token is not None and time.monotonic() - self._last_sample > self.config.silence_s:
            self.log.warning("no ROS sample for %.2f s: the robot %s is gone (its token withdrawn) until they "
                             "resume", self.config.silence_s, self.config.robot)
            self._set_robot_alive(False)
            ended = self.teach.stop(self._robot_t)
            if ended is not None:
                self._teach(ended, "stopped.silence")
                self.log.warning("demonstration %s ended at robot time %.3f s: the robot's ROS streams went silent "
                                 "mid-demonstration (what it recorded up to there is kept); teach again once they "
                                 "resume", ended["demo_id"], ended["t"])
        self._teach(self.teach.due(self._robot_time()), "repeated")

    def _set_robot_alive(self, alive: bool) -> None:
        if alive:
            self._last_sample = time.monotonic()
            if self._robot_token is None:
                self._robot_token = self.session.liveliness().declare_token(keys.service_token(self.config.robot))
                self.counters["robot_token.declared"] += 1
                self.log.info("ROS samples arrive: the robot %s is here", self.config.robot)
        elif self._robot_token is not None:
            token, self._robot_token = self._robot_token, None
            try:
                token.undeclare()
            except Exception:  # already gone with a closing session
                pass
            self.counters["robot_token.withdrawn"] += 1

    # ---- teaching ------------------------------------------------------------------------------------------
    def _robot_time(self) -> float | None:
        """The robot time to stamp teaching with: the newest robot sample's, while the robot streams."""
        return self._robot_t if self._robot_token is not None else None

    def _on_teach_input(self, role: str, msg: Any) -> None:
        now = datetime.now(UTC)
        try:
            if role == "teach":
                state = self.teach.level(bool(msg.data), self._robot_time(), now)
            else:
                state = self.teach.button(core.joy_pressed(msg, self.config.teach_joy_button), self._robot_time(),
                                          now)
        except core.TeachRefused as e:
            self._rejected(f"teach.refused.{e.reason}", f"{role} on ROS: {e}")
            return
        self._teach_changed(state, f"ros.{role}")

    def _on_pedal(self, msg: dict[str, Any]) -> None:
        if msg["pedal"] != "teach":
            self.counters[f"pedal.not_bridged.{msg['pedal']}"] += 1
            if self.counters[f"pedal.not_bridged.{msg['pedal']}"] == 1:
                self.log.warning("teach/pedal %r has no ROS counterpart: the robot's own gripper control keeps it",
                                 msg["pedal"])
            return
        try:
            state = self.teach.toggle(self._robot_time(), datetime.now(UTC))
        except core.TeachRefused as e:
            self._rejected(f"teach.refused.{e.reason}", f"teach/pedal: {e}")
            return
        self._teach_changed(state, "pedal")

    def _teach_changed(self, state: dict[str, Any] | None, source: str) -> None:
        if state is not None:
            what = "started" if state["recording"] else "stopped"
            self._teach(state, f"{what}.{source}")
            self.log.info("demonstration %s %s (%s) at robot time %.3f s", state["demo_id"], what, source,
                          state["t"])

    def _teach(self, state: dict[str, Any] | None, counter: str) -> None:
        """Publish a `teach/state` (None: nothing changed) and count it as `teach.<counter>`."""
        if state is not None:
            self.publish(keys.TEACH_STATE, state)
            self.counters[f"teach.{counter}"] += 1

    # ---- InTAP -> ROS --------------------------------------------------------------------------------------
    def _on_cmd(self, msg: dict[str, Any]) -> None:
        msg.pop("_key", None)
        try:
            checked = parse_cmd(msg)
            if self._pose is None or self._robot_t is None:
                raise CommandRefused("no_pose", "robot/cmd refused: the bridge has not heard the robot's pose yet, "
                                     "so it cannot check the target against where the tool is; check the pose "
                                     "topic (the bridge's health lists its ROS keys: `intap status`)")
            check_command(checked, self._robot_t, self._pose if self._target is None else self._target,
                          self._pose, self._poses, self.limits)
        except CommandRefused as e:
            self.counters[f"refused.robot/cmd.{e.reason}"] += 1
            self._refusals.warning(e.reason, f"{e} (not passed to ROS: the controller keeps its last target)")
            return
        self._target = np.concatenate([checked.p, checked.q])
        cmd = core.cmd_to_ros(msg, self.codec, self.config.frame_id)
        for part in cmd.not_bridged:
            self.counters[f"cmd.not_bridged.{part}"] += 1
            if self.counters[f"cmd.not_bridged.{part}"] == 1:
                self.log.warning("robot/cmd carries %s, which the ROS side gets no message for (the controller "
                                 "keeps its own)", part)
        for role, ros_msg in (("cmd_pose", cmd.pose), ("cmd_wrench", cmd.wrench)):
            if role in self._pubs:
                self._put_ros(role, self.codec.encode(ros_msg))

    def _put_ros(self, role: str, payload: bytes) -> None:
        pub, gid = self._pubs[role]
        self._sent[role] = seq = self._sent.get(role, 0) + 1
        pub.put(payload, attachment=rmw.Attachment(seq, time.time_ns(), gid).encode())
        self.counters[f"published.ros.{role}"] += 1
