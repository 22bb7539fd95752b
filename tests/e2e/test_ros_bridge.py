"""`intap ros-bridge` (issue 20): a ROS 2 robot on rmw_zenoh's keys becomes an InTAP robot, and InTAP's robot/cmd
becomes ROS 2 messages.

No ROS is installed: the ROS side of these tests is written with rosbags (CDR) and plain Zenoh, its key
expressions, liveliness tokens and attachments spelt out here as rmw_zenoh's design document gives them
(docs/design.md of ros2/rmw_zenoh), not through the bridge's own helpers, so a mistake in those shows. The type
hashes are the values ROS 2 Jazzy itself reports (`ros2 topic info -v`, rosidl's RIHS01), quoted.
"""

from __future__ import annotations

import os
import struct
import subprocess
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from cli.system import SERVICE_CMD
from services.ros_bridge import core, rmw
from services.ros_bridge.service import RosBridgeService
from services.segmenter.service import DEFAULT_MODEL
from services.sensor_sim.simulate import demo_messages
from shared import keys, schema
from shared.service import RemoteError, alive_services, call
from shared.session import SessionSettings, open_session
from tests.conftest import serving, stop_processes, wait_for

TS = get_typestore(Stores.ROS2_JAZZY)
#: RIHS01 type hashes as ROS 2 Jazzy reports them
WRENCH_HASH = "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77"
POSE_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
JOINT_STATE_HASH = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
#: std_msgs/Bool and sensor_msgs/Joy: rosbags' RIHS01 (the Bool's equals the hash in published rmw_zenoh keys of
#: Jazzy systems)
BOOL_HASH = "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9"
JOY_HASH = "RIHS01_0d356c79cad3401e35ffeb75a96a96e08be3ef896b8b83841d73e890989372c5"
#: the default topics' keys, as rmw_zenoh spells them (domain 0)
FT_KEY = f"0/force_torque_sensor_broadcaster/wrench/geometry_msgs::msg::dds_::WrenchStamped_/{WRENCH_HASH}"
POSE_KEY = f"0/franka_robot_state_broadcaster/current_pose/geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}"
CMD_POSE_KEY = f"0/cartesian_compliance_controller/target_frame/geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}"
TEACH_KEY = f"0/intap/teaching/std_msgs::msg::dds_::Bool_/{BOOL_HASH}"
JOY_KEY = f"0/pedal/joy/sensor_msgs::msg::dds_::Joy_/{JOY_HASH}"
CMD_WRENCH_KEY = (f"0/cartesian_compliance_controller/target_wrench/geometry_msgs::msg::dds_::WrenchStamped_/"
                  f"{WRENCH_HASH}")
#: skill boundaries through ROS against those from InTAP's own keys (s): the same samples, only their arrival
#: order across streams differs (the bridge is one hop more for robot/ft and robot/pose)
BOUNDARY_TOLERANCE_S = 0.06
#: the demonstration is published at this multiple of real time
SPEED = 2.0


# ---- the ROS side, as a ROS 2 node on rmw_zenoh would write it ------------------------------------------------
def header(t: float, frame: str) -> Any:
    ns = round(t * 1e9)
    return TS.types["std_msgs/msg/Header"](stamp=TS.types["builtin_interfaces/msg/Time"](
        sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)


def vec(v: list[float]) -> Any:
    return TS.types["geometry_msgs/msg/Vector3"](x=v[0], y=v[1], z=v[2])


def wrench_cdr(msg: dict[str, Any]) -> bytes:
    w = TS.types["geometry_msgs/msg/Wrench"](force=vec(msg["f"]), torque=vec(msg["tau"]))
    return bytes(TS.serialize_cdr(TS.types["geometry_msgs/msg/WrenchStamped"](header=header(msg["t"], "ft_sensor"),
                                                                               wrench=w),
                                  "geometry_msgs/msg/WrenchStamped"))


def pose_cdr(msg: dict[str, Any]) -> bytes:
    (x, y, z), (qw, qx, qy, qz) = msg["p"], msg["q"]
    pose = TS.types["geometry_msgs/msg/Pose"](position=TS.types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
                                              orientation=TS.types["geometry_msgs/msg/Quaternion"](
                                                  x=qx, y=qy, z=qz, w=qw))
    return bytes(TS.serialize_cdr(TS.types["geometry_msgs/msg/PoseStamped"](header=header(msg["t"], "fr3_link0"),
                                                                             pose=pose),
                                  "geometry_msgs/msg/PoseStamped"))


def bool_cdr(on: bool) -> bytes:
    return bytes(TS.serialize_cdr(TS.types["std_msgs/msg/Bool"](data=on), "std_msgs/msg/Bool"))


def joy_cdr(t: float, buttons: list[int]) -> bytes:
    import numpy as np
    return bytes(TS.serialize_cdr(TS.types["sensor_msgs/msg/Joy"](
        header=header(t, "joy"), axes=np.array([], dtype=np.float32), buttons=np.array(buttons, dtype=np.int32)),
        "sensor_msgs/msg/Joy"))


def attachment(seq: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment, byte by byte as its design document lists it."""
    return struct.pack("<qqB", seq, time.time_ns(), len(gid)) + gid


class RosRobot:
    """A ROS 2 robot driver on rmw_zenoh: a node `franka` publishing the wrench, the pose and the teach button
    (`/intap/teaching`, std_msgs/Bool)."""

    def __init__(self, session: zenoh.Session, domain: int = 0) -> None:
        zid = str(session.info.zid())
        lv = f"@ros2_lv/{domain}/{zid}/0"
        self.tokens = [session.liveliness().declare_token(f"{lv}/0/NN/%/%/franka")] + [
            session.liveliness().declare_token(
                f"{lv}/{i}/MP/%/%/franka/{topic.replace('/', '%')}/{dds}/{h}/2::,10:,:,:,,")
            for i, (topic, dds, h) in enumerate((
                ("/force_torque_sensor_broadcaster/wrench", "geometry_msgs::msg::dds_::WrenchStamped_", WRENCH_HASH),
                ("/franka_robot_state_broadcaster/current_pose", "geometry_msgs::msg::dds_::PoseStamped_",
                 POSE_HASH),
                ("/intap/teaching", "std_msgs::msg::dds_::Bool_", BOOL_HASH)), start=1)]
        block = zenoh.CongestionControl.BLOCK
        self.pubs = {keys.ROBOT_FT: session.declare_publisher(FT_KEY, congestion_control=block),
                     keys.ROBOT_POSE: session.declare_publisher(POSE_KEY, congestion_control=block),
                     "teaching": session.declare_publisher(TEACH_KEY, congestion_control=block)}
        self.gids = {keys.ROBOT_FT: bytes(range(16)), keys.ROBOT_POSE: bytes(range(16, 32)),
                     "teaching": bytes(range(32, 48))}
        self.seq = {k: 0 for k in self.pubs}

    def put(self, key: str, msg: dict[str, Any]) -> None:
        self.seq[key] += 1
        payload = wrench_cdr(msg) if key == keys.ROBOT_FT else pose_cdr(msg)
        self.pubs[key].put(payload, attachment=attachment(self.seq[key], self.gids[key]))

    def teaching(self, on: bool) -> None:
        """The teach button: true while the person teaches."""
        self.seq["teaching"] += 1
        self.pubs["teaching"].put(bool_cdr(on), attachment=attachment(self.seq["teaching"], self.gids["teaching"]))

    def close(self) -> None:
        for t in self.tokens:
            t.undeclare()
        for p in self.pubs.values():
            p.undeclare()


# ---- pure parts: rmw_zenoh's conventions -----------------------------------------------------------------------
def test_key_expressions_and_tokens_are_those_of_the_design_document() -> None:
    assert rmw.topic_key(0, "chatter", "std_msgs/msg/String", STRING_HASH) == \
        f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert rmw.topic_key(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH) == \
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    talker = rmw.Node(2, "8b20917502ee955ac4476e0266340d5c", 0, "talker")
    listener = rmw.Node(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener")
    assert listener.token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    assert talker.entity_token(10, rmw.PUBLISHER, "chatter", "std_msgs/msg/String", STRING_HASH, "::,7:,:,:,,") == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        f"{STRING_HASH}/::,7:,:,:,,")
    ns = rmw.Node(0, "ab", 3, "bridge", namespace="/lab/cell")
    assert ns.token() == "@ros2_lv/0/ab/3/3/NN/%/%lab%cell/bridge"
    assert "/%lab%cell%target/" in ns.entity_token(4, rmw.SUBSCRIPTION, "target", "std_msgs/msg/String", "h")
    assert rmw.ros_type_name("geometry_msgs::msg::dds_::WrenchStamped_") == "geometry_msgs/msg/WrenchStamped"
    for bad in ("", "/", "a//b", "a/*", "x?y"):
        with pytest.raises(ValueError, match="topic name"):
            rmw.qualified_name(bad)


def test_type_hashes_are_ros_2s_own() -> None:
    """rosbags computes RIHS01 (REP-2016) as rosidl does: the values a Jazzy system reports."""
    codec = core.Codec("jazzy")
    assert codec.type_hash("geometry_msgs/msg/WrenchStamped") == WRENCH_HASH
    assert codec.type_hash("geometry_msgs/msg/PoseStamped") == POSE_HASH
    assert codec.type_hash("sensor_msgs/msg/JointState") == JOINT_STATE_HASH
    assert codec.type_hash("std_msgs/msg/String") == STRING_HASH
    assert core.Codec("humble").type_hash("geometry_msgs/msg/PoseStamped") == rmw.NO_TYPE_HASH
    assert codec.accepts_hash(core.POSE_STAMPED, rmw.NO_TYPE_HASH) and codec.accepts_hash(core.POSE_STAMPED, POSE_HASH)
    assert not codec.accepts_hash(core.POSE_STAMPED, WRENCH_HASH)


def test_attachment_is_rmw_zenohs_layout() -> None:
    gid = bytes(range(16))
    data = rmw.Attachment(7, 1_700_000_000_123_456_789, gid).encode()
    assert data == struct.pack("<qqB", 7, 1_700_000_000_123_456_789, 16) + gid
    assert rmw.Attachment.decode(attachment(3, gid)).sequence_number == 3
    for bad in (b"", data[:12], struct.pack("<qqB", 1, 2, 4) + b"abcd"):
        with pytest.raises(ValueError, match="attachment"):
            rmw.Attachment.decode(bad)


# ---- pure parts: the mapping -----------------------------------------------------------------------------------
def test_wrench_and_pose_map_to_intap_with_the_header_time() -> None:
    codec = core.Codec()
    ft = core.wrench_to_ft(codec.decode(wrench_cdr({"t": 12.345678901, "f": [1, 2, 3], "tau": [4, 5, 6]}),
                                        core.WRENCH_STAMPED))
    assert ft == {"t": pytest.approx(12.345678901, abs=1e-9), "f": [1, 2, 3], "tau": [4, 5, 6]}
    pose = core.pose_to_intap(codec.decode(pose_cdr({"t": 3.5, "p": [0.1, 0.2, 0.3], "q": [0, 0, 2, 0]}),
                                           core.POSE_STAMPED))
    assert pose == {"t": 3.5, "p": [0.1, 0.2, 0.3], "q": [0, 0, 1, 0]}  # w, x, y, z; normalised
    schema.encode(keys.ROBOT_FT, ft)
    with pytest.raises(core.BadSample, match="no header stamp") as e:
        core.wrench_to_ft(codec.decode(wrench_cdr({"t": 0.0, "f": [0] * 3, "tau": [0] * 3}), core.WRENCH_STAMPED))
    assert e.value.reason == "unstamped"
    with pytest.raises(core.BadSample, match="not a rotation"):
        core.pose_to_intap(codec.decode(pose_cdr({"t": 1.0, "p": [0, 0, 0], "q": [0, 0, 0, 0]}), core.POSE_STAMPED))
    with pytest.raises(core.BadSample, match="not a CDR") as e:
        codec.decode(wrench_cdr({"t": 1.0, "f": [0] * 3, "tau": [0] * 3})[:30], core.WRENCH_STAMPED)
    assert e.value.reason == "cdr"


def joint_state(t: float, names: list[str], pos: list[float], vel: list[float] | None = None) -> Any:
    import numpy as np
    return TS.types["sensor_msgs/msg/JointState"](header=header(t, ""), name=names, position=np.array(pos),
                                                  velocity=np.array(vel or []), effort=np.array([]))


def test_gripper_joint_state_gives_width_and_status() -> None:
    grip = core.GripperFromJoints(("fr3_finger_joint1", "fr3_finger_joint2"), 0.08)
    names = ["fr3_finger_joint1", "fr3_finger_joint2"]
    assert grip(joint_state(1.0, names, [0.04, 0.04])) == {"t": 1.0, "width": 1.0, "status": -1}  # open, empty
    assert grip(joint_state(1.1, names, [0.03, 0.03]))["status"] == 0  # closing: 0.2 m/s
    assert grip(joint_state(1.2, names, [0.02, 0.02], [0.01, 0.01]))["status"] == 0  # velocity says moving
    held = grip(joint_state(1.3, names, [0.02, 0.02], [0.0, 0.0]))
    assert held == {"t": 1.3, "width": pytest.approx(0.5), "status": 1}  # stopped on an object
    assert grip(joint_state(1.5, names, [0.0005, 0.0005]))["status"] == 0
    assert grip(joint_state(2.5, names, [0.0005, 0.0005]))["status"] == -1  # closed on nothing
    with pytest.raises(core.BadSample, match="gripper_joints"):
        grip(joint_state(3.0, ["panda_finger_joint1"], [0.01]))


def test_tf_chain_gives_the_tool_pose_in_the_base_frame() -> None:
    import numpy as np
    from scipy.spatial.transform import Rotation

    def tf(t: float, parent: str, child: str, p: list[float], r: Rotation) -> Any:
        x, y, z, w = r.as_quat()
        return TS.types["geometry_msgs/msg/TransformStamped"](
            header=header(t, parent), child_frame_id=child,
            transform=TS.types["geometry_msgs/msg/Transform"](
                translation=vec(p), rotation=TS.types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)))

    def msg(*trs: Any) -> Any:
        return TS.types["tf2_msgs/msg/TFMessage"](transforms=list(trs))

    chain = core.TfChain("base", "tcp")
    r1 = Rotation.from_euler("z", 90, degrees=True)
    assert chain.offer(msg(tf(1.0, "base", "link7", [0.5, 0, 0.4], r1))) is None  # tcp not known yet
    assert chain.offer(msg(tf(0.0, "link7", "tcp", [0, 0, 0.1], Rotation.identity())), static=True) is not None
    r2 = Rotation.from_euler("x", 90, degrees=True)
    pose = chain.offer(msg(tf(2.0, "base", "link7", [0.5, 0, 0.4], r2), tf(2.0, "world", "base", [9, 9, 9], r1)))
    assert pose["t"] == 2.0
    assert pose["p"] == pytest.approx([0.5, -0.1, 0.4])  # the 0.1 m along the tool's z, turned by x 90 degrees
    w, x, y, z = pose["q"]
    assert np.allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), r2.as_matrix())
    assert chain.offer(msg(tf(3.0, "world", "camera", [1, 1, 1], r1))) is None  # not on the chain


def test_cmd_goes_out_as_a_pose_target_and_a_wrench_feed_forward() -> None:
    codec = core.Codec()
    cmd = {"t": 5.25, "p": [0.4, 0.1, 0.3], "q": [1.0, 0.0, 0.0, 0.0], "wrench": [0, 0, -5, 0, 0, 0.5],
           "gripper": "close"}
    out = core.cmd_to_ros(cmd, codec, "fr3_link0")
    pose = TS.deserialize_cdr(codec.encode(out.pose), "geometry_msgs/msg/PoseStamped")
    assert (pose.header.stamp.sec, pose.header.stamp.nanosec, pose.header.frame_id) == (5, 250_000_000, "fr3_link0")
    assert (pose.pose.orientation.w, pose.pose.position.y) == (1.0, 0.1)
    wrench = TS.deserialize_cdr(codec.encode(out.wrench), "geometry_msgs/msg/WrenchStamped")
    assert (wrench.wrench.force.z, wrench.wrench.torque.z) == (-5.0, 0.5)
    assert out.not_bridged == ["gripper"]
    none = core.cmd_to_ros({"t": 1.0, "p": [0, 0, 0], "q": [1, 0, 0, 0]}, codec, "base")
    assert none.wrench.wrench.force.z == 0.0 and not none.not_bridged


def test_config_from_yaml_and_its_errors(tmp_path: Path) -> None:
    f = tmp_path / "ur.yaml"
    f.write_text("robot: ur5e\ndomain_id: 7\nft_topic: /ur/wrench\npose_topic: null\ntf_base: base\n"
                 "tf_tool: tool0\ngripper_topic: none\ngripper_joints: [a, b]\nsilence_s: 1\nteach_topic: null\n"
                 "teach_joy_topic: pedal\nteach_joy_button: 3\nros_namespace: /ur\n")
    c = core.make_config(core.load_map(f))
    assert (c.robot, c.domain_id, c.uses_tf, c.gripper_topic, c.gripper_joints, c.silence_s, c.teach_joy_button) == \
        ("ur5e", 7, True, None, ("a", "b"), 1.0, 3)
    assert c.topics() == {"ft": "/ur/wrench", "teach_joy": "/ur/pedal",
                          "cmd_pose": "/cartesian_compliance_controller/target_frame",
                          "cmd_wrench": "/cartesian_compliance_controller/target_wrench"}
    for values, match in (({"ft_topik": "/x"}, "unknown field.*ft_topik.*accepted"),
                          ({"domain_id": "7"}, "domain_id expects int"), ({"domain_id": 300}, "0..232"),
                          ({"distro": "noetic"}, "noetic"), ({"tf_base": "base"}, "both tf_base and tf_tool"),
                          ({"ft_topic": "a//b"}, "topic name"), ({"silence_s": 0}, "positive"),
                          ({"teach_joy_button": -1}, "index into Joy.buttons")):
        with pytest.raises(ValueError, match=match):
            core.make_config(values)
    f.write_text("- just\n- a list\n")
    with pytest.raises(ValueError, match="expected a mapping"):
        core.load_map(f)


def test_teach_switch_starts_and_stops_on_edges_presses_and_silence() -> None:
    sw = core.TeachSwitch("franka", every_s=1.0)
    noon = datetime(2025, 3, 4, 12, 0, 5, tzinfo=UTC)
    with pytest.raises(core.TeachRefused, match="no robot time") as e:
        sw.level(True, None, noon)  # the button before the robot streams
    assert e.value.reason == "no_robot" and not sw.recording
    assert sw.level(True, 10.0, noon) is None  # that edge is spent: still true is no new edge
    assert sw.level(False, 10.1, noon) is None  # falling while not recording: nothing
    start = sw.level(True, 10.2, noon)
    assert start == {"t": 10.2, "recording": True, "demo_id": "franka-20250304T120005Z", "t_start": 10.2}
    assert sw.level(True, 10.3, noon) is None  # repeated at a rate: nothing
    assert sw.due(10.9) is None and sw.due(11.2) == {**start, "t": 11.2}  # once a second of robot time
    assert sw.due(11.5) is None
    assert sw.toggle(11.6, noon) == {"t": 11.6, "recording": False, "demo_id": "franka-20250304T120005Z"}
    assert sw.level(False, 11.7, noon) is None  # the pedal ended it: the Bool's fall changes nothing
    again = sw.toggle(12.0, noon)  # a pedal press in the same second: a demonstration of its own
    assert again["demo_id"] == "franka-20250304T120005Z-2" and again["t_start"] == 12.0
    assert sw.button(True, 12.5, noon) == {"t": 12.5, "recording": False, "demo_id": again["demo_id"]}
    assert sw.button(True, 12.6, noon) is None  # held down: one press
    assert sw.button(False, 12.7, noon) is None
    later = datetime(2025, 3, 4, 12, 0, 9, tzinfo=UTC)
    assert sw.button(True, 13.0, later)["demo_id"] == "franka-20250304T120009Z"
    assert sw.stop(13.4) == {"t": 13.4, "recording": False, "demo_id": "franka-20250304T120009Z"}  # silence
    assert sw.stop(13.5) is None and sw.due(20.0) is None
    joy = TS.deserialize_cdr(joy_cdr(1.0, [0, 1]), "sensor_msgs/msg/Joy")
    assert core.joy_pressed(joy, 1) and not core.joy_pressed(joy, 0)
    with pytest.raises(core.BadSample, match="no button 2"):
        core.joy_pressed(joy, 2)


# ---- the bridge live: presence, bad samples, commands ------------------------------------------------------------

@pytest.mark.slow
def test_bridge_presence_bad_samples_and_commands(zsettings: SessionSettings) -> None:
    ros_settings = SessionSettings(mode="client", connect=zsettings.connect, namespace="")
    bridge = RosBridgeService(zsettings, core.make_config({"robot": "franka"}))
    got: list[tuple[str, bytes, bytes]] = []
    with serving(bridge), open_session(ros_settings) as ros, open_session(zsettings) as cell:
        subs = [ros.declare_subscriber(k, lambda s: got.append((str(s.key_expr), s.payload.to_bytes(),
                                                                 s.attachment.to_bytes())))
                for k in (CMD_POSE_KEY, CMD_WRENCH_KEY)]
        ft: list[dict[str, Any]] = []
        sub_ft = cell.declare_subscriber(keys.ROBOT_FT, lambda s: ft.append(schema.decode(keys.ROBOT_FT,
                                                                                        s.payload.to_bytes())))
        tokens = [str(r.ok.key_expr) for r in ros.liveliness().get("@ros2_lv/**", timeout=1.0) if r.ok]
        robot = RosRobot(ros)
        time.sleep(0.3)
        assert "franka" not in alive_services(cell)  # no ROS sample yet: no robot
        for i in range(20):
            robot.put(keys.ROBOT_FT, {"t": 10 + i * 0.002, "f": [1.0, 2.0, 3.0], "tau": [0.1, 0.2, i]})
        wait_for(lambda: len(ft) == 20, 5, "20 robot/ft")
        assert ft[5] == {"t": pytest.approx(10.01, abs=1e-9), "f": [1.0, 2.0, 3.0], "tau": [0.1, 0.2, 5.0]}
        assert "franka" in alive_services(cell)
        gone = wait_for(lambda: "franka" not in alive_services(cell) and time.monotonic(), 3, "the robot's token to go")
        robot.put(keys.ROBOT_FT, {"t": 11.0, "f": [0.0] * 3, "tau": [0.0] * 3})
        wait_for(lambda: "franka" in alive_services(cell), 3, "the robot's token to come back")
        # bad samples: broken CDR, no stamp, a foreign definition's hash, a missing sequence number
        robot.seq[keys.ROBOT_FT] += 1
        robot.pubs[keys.ROBOT_FT].put(b"\x00\x01\x00\x00garbage",
                                      attachment=attachment(robot.seq[keys.ROBOT_FT], robot.gids[keys.ROBOT_FT]))
        robot.put(keys.ROBOT_FT, {"t": 0.0, "f": [0.0] * 3, "tau": [0.0] * 3})
        zero = {"f": [0.0] * 3, "tau": [0.0] * 3}
        ros.put(FT_KEY.replace(WRENCH_HASH, "RIHS01_" + "0" * 64), wrench_cdr({"t": 11.1, **zero}))
        robot.seq[keys.ROBOT_FT] += 1  # one sequence number skipped: a sample lost on the way
        robot.put(keys.ROBOT_FT, {"t": 11.2, **zero})
        ros.put(FT_KEY, wrench_cdr({"t": 11.3, **zero}))  # a good sample without the attachment
        # the robot side's own limits: no pose heard yet, so no target can be checked and none is passed on
        def command(**fields: Any) -> None:
            cell.put(keys.ROBOT_CMD, schema.encode(keys.ROBOT_CMD, {
                "t": 11.2, "p": [0.4, 0.0, 0.3], "q": [0.0, 1.0, 0.0, 0.0], **fields}))

        command()
        wait_for(lambda: bridge.counters["refused.robot/cmd.no_pose"] == 1, 5, "the command without a pose refused")
        robot.put(keys.ROBOT_POSE, {"t": 11.2, "p": [0.41, 0.0, 0.3], "q": [0.0, 1.0, 0.0, 0.0]})
        wait_for(lambda: bridge._pose is not None, 5, "the pose passed on")
        command(p=[0.4, 0.3, 0.3])  # 30 cm from the tool: a jump
        command(t=5.0)  # 6 s older than the robot's clock
        command(p=[0.4, 0.0, 0.9])  # above the workspace
        command(wrench=[0, 0, -90, 0, 0, 0])  # more push than the robot side allows
        wait_for(lambda: sum(bridge.counters[f"refused.robot/cmd.{r}"] for r in ("jump", "stale", "workspace",
                                                                                 "force")) == 4, 5, "four refusals")
        # a command from the executor's side: near the tool, fresh, within the limits
        command(wrench=[0, 0, -4, 0, 0, 0], stiffness=[800, 800, 800, 30, 30, 30])
        wait_for(lambda: len(got) == 2, 5, "the command on the ROS side")
        time.sleep(0.2)
        assert len(got) == 2, "only the good command reached ROS"
        health = call(cell, keys.service_health(bridge.name))
        robot_health = call(cell, keys.service_health("franka"))
        robot.close()
        for s in (*subs, sub_ft):
            s.undeclare()
    assert gone
    c = health["counters"]
    assert c["rejected.ros.ft.cdr"] == 1 and c["rejected.ros.ft.unstamped"] == 1 and c["rejected.ros.ft.type_hash"] == 1
    assert c["ros.no_attachment.ft"] == 2  # the foreign-hash sample and the good one without
    assert c["robot_token.declared"] == 2 and c["robot_token.withdrawn"] == 1
    assert c["published.robot/ft"] == 23 and c["cmd.not_bridged.stiffness"] == 1
    refusals = ("no_pose", "jump", "stale", "workspace", "force")
    assert {r: c[f"refused.robot/cmd.{r}"] for r in refusals} == dict.fromkeys(refusals, 1)
    assert health["ros_lost"] == 1 and health["ros_publishers"] == 2 and health["robot_alive"]  # wrench, pose
    assert robot_health["name"] == "franka" and robot_health["bridged_by"] == "ros-bridge"
    # the bridge as a ROS 2 node: its node, four subscriptions (wrench, pose, gripper, teach button) and two
    # publishers, as rmw_zenoh announces them
    mine = [t for t in tokens if t.endswith("/intap_bridge") or "/intap_bridge/" in t]
    assert len(mine) == 7 and any(t.endswith("/0/0/NN/%/%/intap_bridge") for t in mine)
    assert any(f"/MP/%/%/intap_bridge/%cartesian_compliance_controller%target_frame/geometry_msgs::msg::dds_::"
               f"PoseStamped_/{POSE_HASH}/" in t for t in mine)
    assert any(f"/MS/%/%/intap_bridge/%force_torque_sensor_broadcaster%wrench/geometry_msgs::msg::dds_::"
               f"WrenchStamped_/{WRENCH_HASH}/" in t for t in mine)
    assert any(f"/MS/%/%/intap_bridge/%intap%teaching/std_msgs::msg::dds_::Bool_/{BOOL_HASH}/" in t for t in mine)
    by_key = {k: (p, a) for k, p, a in got}
    pose = TS.deserialize_cdr(by_key[CMD_POSE_KEY][0], "geometry_msgs/msg/PoseStamped")
    assert (pose.header.stamp.sec, pose.header.stamp.nanosec, pose.header.frame_id) == (11, 200_000_000, "fr3_link0")
    assert (pose.pose.position.x, pose.pose.orientation.x, pose.pose.orientation.w) == (0.4, 1.0, 0.0)
    wrench = TS.deserialize_cdr(by_key[CMD_WRENCH_KEY][0], "geometry_msgs/msg/WrenchStamped")
    assert wrench.wrench.force.z == -4.0
    for _, a in by_key.values():
        seq, stamp, n = struct.unpack_from("<qqB", a)
        assert (seq, n, len(a)) == (1, 16, 33) and abs(stamp - time.time_ns()) < 60e9


class Streaming:
    """The robot's wrench at 100 Hz of robot time (from t=100 s) in a thread, while `on`; `sent` its times."""

    def __init__(self, robot: RosRobot) -> None:
        self.robot = robot
        self.sent: list[float] = []
        self.on = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t = 100.0
        while not self._stop.wait(0.01):
            if self.on.is_set():
                t = round(t + 0.01, 6)
                self.robot.put(keys.ROBOT_FT, {"t": t, "f": [0.0, 0.0, 1.0], "tau": [0.0] * 3})
                self.sent.append(t)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


@pytest.mark.slow
def test_teaching_from_the_ros_button_the_pedal_and_silence(zsettings: SessionSettings) -> None:
    """A std_msgs/Bool and a Joy button on the ROS side, and InTAP's teach/pedal, start and stop demonstrations
    (teach/state at the robot time of the newest sample); silence of the robot ends one."""
    ros_settings = SessionSettings(mode="client", connect=zsettings.connect, namespace="")
    config = core.make_config({"robot": "franka", "teach_joy_topic": "/pedal/joy", "teach_joy_button": 2})
    bridge = RosBridgeService(zsettings, config)
    states: list[dict[str, Any]] = []
    with serving(bridge), open_session(ros_settings) as ros, open_session(zsettings) as cell:
        sub = cell.declare_subscriber(keys.TEACH_STATE, lambda s: states.append(
            schema.decode(keys.TEACH_STATE, s.payload.to_bytes())))
        robot = RosRobot(ros)
        stream = Streaming(robot)
        time.sleep(0.3)

        def changes() -> list[dict[str, Any]]:  # the starts and stops, without the repeated states
            out: list[dict[str, Any]] = []
            for m in states:
                if not out or (m["recording"], m["demo_id"]) != (out[-1]["recording"], out[-1]["demo_id"]):
                    out.append(m)
            return out

        def pedal(which: str = "teach") -> None:
            cell.put(keys.TEACH_PEDAL, schema.encode(keys.TEACH_PEDAL, {"t": time.time(), "pedal": which}))

        robot.teaching(True)  # the robot does not stream yet: refused
        wait_for(lambda: bridge.counters["teach.refused.no_robot"] == 1, 5, "the refusal")
        stream.on.set()
        wait_for(lambda: "franka" in alive_services(cell), 5, "the robot to stream")
        robot.teaching(False)
        robot.teaching(True)  # a rising edge: teaching starts
        first = wait_for(lambda: changes()[:1], 5, "teach/state recording")[0]
        robot.teaching(True)  # a Bool repeated: nothing new
        time.sleep(1.3)  # over a second of robot time: the state is repeated, with its start
        robot.teaching(False)
        wait_for(lambda: len(changes()) == 2, 5, "teach/state stopped")
        repeated = [m for m in states if m["recording"] and m["t"] > first["t"]]
        pedal()
        wait_for(lambda: len(changes()) == 3, 5, "the pedal to start teaching")
        pedal("gripper")  # not bridged
        pedal()
        wait_for(lambda: len(changes()) == 4, 5, "the pedal to stop teaching")
        joy = ros.declare_publisher(JOY_KEY)
        for buttons in ([0, 0, 1], [0, 0, 1], [0, 0, 0], [0, 0, 1], [1]):  # press, held, release, press, bad
            joy.put(joy_cdr(stream.sent[-1], buttons))
            time.sleep(0.1)
        wait_for(lambda: len(changes()) == 6, 5, "the Joy button to start and stop teaching")
        pedal()
        wait_for(lambda: len(changes()) == 7, 5, "the pedal to start teaching")
        stream.on.clear()  # the robot goes silent mid-demonstration
        wait_for(lambda: len(changes()) == 8, 5, "silence to end the demonstration")
        last_sent = stream.sent[-1]
        wait_for(lambda: "franka" not in alive_services(cell), 5, "the robot's token to go")
        pedal()  # while the robot is silent: refused
        wait_for(lambda: bridge.counters["teach.refused.no_robot"] == 2, 5, "the second refusal")
        health = call(cell, keys.service_health(bridge.name))
        stream.close()
        joy.undeclare()
        robot.close()
        sub.undeclare()
    seen = changes()
    assert [m["recording"] for m in seen] == [True, False] * 4
    assert all(m["demo_id"].startswith("franka-20") and m["demo_id"].endswith(("Z", "Z-2", "Z-3", "Z-4"))
               for m in seen)
    assert len({m["demo_id"] for m in seen}) == 4  # each start a demonstration of its own
    for start, stop in zip(seen[::2], seen[1::2], strict=True):
        assert start["demo_id"] == stop["demo_id"] and start["t_start"] == start["t"] <= stop["t"]
        assert start["t"] in stream.sent and stop["t"] in stream.sent  # robot times, of samples sent
    assert seen[-1]["t"] == last_sent  # silence ends the demonstration at its last sample
    assert repeated and all(m["t_start"] == first["t"] and m["demo_id"] == first["demo_id"] for m in repeated)
    c = health["counters"]
    assert (c["teach.started.ros.teach"], c["teach.stopped.ros.teach"]) == (1, 1)
    assert (c["teach.started.pedal"], c["teach.stopped.pedal"]) == (2, 1)
    assert (c["teach.started.ros.teach_joy"], c["teach.stopped.ros.teach_joy"]) == (1, 1)
    assert c["teach.stopped.silence"] == 1 and c["pedal.not_bridged.gripper"] == 1
    assert c["rejected.ros.teach_joy.button"] == 1 and c["teach.refused.no_robot"] == 2
    assert health["teach"] == {"recording": False, "demo_id": seen[-1]["demo_id"], "t_start": seen[-2]["t"]}


# ---- the done criterion: the same task graph through ROS as from InTAP's own keys -----------------------------
@pytest.fixture(scope="module")
def demonstration() -> tuple[list[tuple[str, dict[str, Any]]], dict[str, Any]]:
    return demo_messages("stamping", 3)


class Procs:
    """Services as processes of their own, as `intap up` runs them."""

    def __init__(self, endpoint: str, tmp: Path) -> None:
        self.env = {**os.environ, "INTAP_CONNECT": endpoint, "INTAP_MODE": "client"}
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, label: str, namespace: str, *argv: str) -> None:
        with open(self.tmp / f"{label}.log", "ab") as log:
            self.procs[label] = subprocess.Popen([*SERVICE_CMD, "-v", *argv], stdout=log, stderr=subprocess.STDOUT,
                                                 env={**self.env, "INTAP_NAMESPACE": namespace})

    def log(self, label: str) -> str:
        return (self.tmp / f"{label}.log").read_text(errors="replace")[-3000:]

    def stop(self) -> None:
        stop_processes(self.procs.values())


@pytest.fixture
def procs(router: str, tmp_path: Path) -> Iterator[Procs]:
    p = Procs(router, tmp_path)
    try:
        yield p
    finally:
        p.stop()


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")
def test_task_graph_through_ros_equals_the_one_from_intap_keys(router: str, procs: Procs, demonstration,
                                                               record_property) -> None:
    """One simulated stamping demonstration, published at once on a cell's own keys and, for a second cell, the
    wrench and pose as CDR on rmw_zenoh's keys through `intap ros-bridge`, and the teaching as the robot's
    std_msgs/Bool, which the bridge turns into teach/state (the gripper and the tool on InTAP's keys: the sim's
    gripper status comes from contact, which a JointState does not carry)."""
    messages, meta = demonstration
    direct, bridged = "intap/ros-direct", "intap/ros-bridged"
    for ns in (direct, bridged):
        procs.start(f"segmenter-{ns[-6:]}", ns, "segmenter")
        procs.start(f"store-{ns[-6:]}", ns, "graph-store", "--db", str(procs.tmp / f"{ns[-6:]}.db"))
    procs.start("bridge", bridged, "ros-bridge", "--robot", "franka")
    ros_settings = SessionSettings(mode="client", connect=[router], namespace="")
    with open_session(ros_settings) as s:
        def up() -> bool:
            alive = {str(r.ok.key_expr) for r in s.liveliness().get("**/service/*", timeout=1.0) if r.ok}
            return all(f"{ns}/service/{n}" in alive for ns in (direct, bridged) for n in ("segmenter", "graph-store")) \
                and f"{bridged}/service/ros-bridge" in alive
        wait_for(up, 90, "the segmenters, graph stores and bridge to start")
        robot = RosRobot(s)
        block = zenoh.CongestionControl.BLOCK
        pubs = {(ns, k): s.declare_publisher(f"{ns}/{k}", congestion_control=block)
                for ns in (direct, bridged) for k in {k for k, _ in messages}}
        time.sleep(0.5)
        ended = [(k, m) for k, m in messages if k == keys.TEACH_STATE and not m["recording"]]
        wall0, t0 = time.monotonic(), messages[0][1]["t"]
        seen_robot = False
        teaching = "off"  # the ROS button: off, pressed (at the robot's next sample: a start needs robot time), on
        streamed = False
        for n, (key, msg) in enumerate(messages):
            if key == keys.SIM_TRUTH:
                continue
            ahead = (msg["t"] - t0) / SPEED - (time.monotonic() - wall0)
            if ahead > 0.002:
                time.sleep(ahead)
            if key == keys.TEACH_STATE:  # for the bridged cell, the button's edges; the bridge repeats the state
                if msg["recording"] and teaching == "off":
                    teaching = "pressed"
                    if streamed:
                        robot.teaching(True)
                        teaching = "on"
                elif not msg["recording"] and teaching == "on":
                    robot.teaching(False)
                    teaching = "off"
            elif key in (keys.ROBOT_FT, keys.ROBOT_POSE):
                robot.put(key, msg)
                streamed = True
                if teaching == "pressed":
                    robot.teaching(True)
                    teaching = "on"
            elif key != keys.TEACH_PEDAL:  # a pedal would toggle the bridge's teaching
                pubs[(bridged, key)].put(schema.encode(key, msg))
            if (key, msg) not in ended:
                pubs[(direct, key)].put(schema.encode(key, msg))
            if n == len(messages) // 2:  # mid-demonstration: the ROS robot is an InTAP robot
                seen_robot = "franka" in alive_services_in(s, bridged)
        sent = robot.seq[keys.ROBOT_FT]

        def passed_on() -> bool:
            try:  # a loaded machine: the bridge answers after its backlog of samples
                health = call(s, f"{bridged}/service/ros-bridge/health", timeout=10.0)
            except RemoteError:
                return False
            return health["counters"].get("published.robot/ft") == sent
        wait_for(passed_on, 60, f"the bridge to pass on all {sent} robot/ft")
        time.sleep(0.3)
        for key, msg in ended:
            pubs[(direct, key)].put(schema.encode(key, msg))

        def stored(ns: str) -> list[dict[str, Any]]:
            try:
                skills = call(s, f"{ns}/graph/current", timeout=10.0)["skills"]
            except RemoteError:
                return []
            return skills if skills and all(k["status"] == "final" for k in skills) else []
        graphs = {ns: wait_for(lambda ns=ns: stored(ns), 60, f"the graph of {ns}") for ns in (direct, bridged)}
        gone = wait_for(lambda: "franka" not in alive_services_in(s, bridged), 5, "the robot's token to go")
        health = call(s, f"{bridged}/service/ros-bridge/health", timeout=10.0)
        robot.close()
        for p in pubs.values():
            p.undeclare()
    a, b = graphs[direct], graphs[bridged]
    shift = max(max(abs(x["t_start"] - y["t_start"]), abs(x["t_end"] - y["t_end"])) for x, y in zip(a, b, strict=False))
    record_property("skills", len(a))
    record_property("max_boundary_shift_s", round(shift, 4))
    print(f"{len(a)} skills from InTAP keys, {len(b)} through ROS; largest boundary shift {shift * 1000:.1f} ms; "
          f"bridge counters {health['counters']}")
    assert seen_robot and gone
    assert [k["label"] for k in b] == [k["label"] for k in a], (procs.log("bridge"), a, b)
    assert len({k["demo_id"] for k in b}) == 1 and b[0]["demo_id"].startswith("franka-")  # the bridge's demonstration
    assert shift <= BOUNDARY_TOLERANCE_S, [(x["label"], x["t_start"], y["t_start"], x["t_end"], y["t_end"])
                                           for x, y in zip(a, b, strict=True)]
    c = health["counters"]
    assert (c["published.robot/ft"], c["published.robot/pose"]) == (sent, robot.seq[keys.ROBOT_POSE])
    losses = ("rejected", "errors", "dropped", "ros.no_attachment", "teach.refused")
    assert not [k for k in c if k.startswith(losses)], c
    starts = [m for k, m in messages if k == keys.TEACH_STATE and m["recording"]]
    assert len(ended) == 1 and (c["teach.started.ros.teach"], c["teach.stopped.ros.teach"]) == (1, 1)
    # the bridge repeats the state once a second of robot time, as the simulator does
    assert c["teach.repeated"] >= int(ended[-1][1]["t"] - starts[0]["t"]) - 1
    assert health["ros_lost"] == 0
    assert len(a) >= 5, a  # a stamping demonstration: move, pick, ..., place


def alive_services_in(session: zenoh.Session, namespace: str) -> list[str]:
    return [str(r.ok.key_expr).rsplit("/", 1)[-1]
            for r in session.liveliness().get(f"{namespace}/service/*", timeout=1.0) if r.ok]

