"""`intap ros-bridge` (issue 20): a ROS 2 robot on rmw_zenoh's keys becomes an InTAP robot, and InTAP's robot/cmd
becomes ROS 2 messages.

No ROS is installed: the ROS side of these tests is written with rosbags (CDR) and plain Zenoh, its key
expressions, liveliness tokens and attachments spelt out here as rmw_zenoh's design document gives them
(docs/design.md of ros2/rmw_zenoh), not through the bridge's own helpers, so a mistake in those shows. The type
hashes are the values ROS 2 Jazzy itself reports (`ros2 topic info -v`, rosidl's RIHS01), quoted.
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from services.ros_bridge import core, rmw
from services.ros_bridge.service import RosBridgeService
from services.segmenter.service import DEFAULT_MODEL
from services.sensor_sim.simulate import demo_messages
from shared import keys, schema
from shared.cli_main import SERVICE_CMD
from shared.service import RemoteError, alive_services, call
from shared.session import SessionSettings, open_session
from tests.conftest import serving

TS = get_typestore(Stores.ROS2_JAZZY)
#: RIHS01 type hashes as ROS 2 Jazzy reports them
WRENCH_HASH = "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77"
POSE_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
JOINT_STATE_HASH = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
#: the default topics' keys, as rmw_zenoh spells them (domain 0)
FT_KEY = f"0/force_torque_sensor_broadcaster/wrench/geometry_msgs::msg::dds_::WrenchStamped_/{WRENCH_HASH}"
POSE_KEY = f"0/franka_robot_state_broadcaster/current_pose/geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}"
CMD_POSE_KEY = f"0/cartesian_compliance_controller/target_frame/geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}"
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


def attachment(seq: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment, byte by byte as its design document lists it."""
    return struct.pack("<qqB", seq, time.time_ns(), len(gid)) + gid


class RosRobot:
    """A ROS 2 robot driver on rmw_zenoh: a node `franka` publishing the wrench and the pose."""

    def __init__(self, session: zenoh.Session, domain: int = 0) -> None:
        zid = str(session.info.zid())
        lv = f"@ros2_lv/{domain}/{zid}/0"
        self.tokens = [session.liveliness().declare_token(f"{lv}/0/NN/%/%/franka")] + [
            session.liveliness().declare_token(
                f"{lv}/{i}/MP/%/%/franka/{topic.replace('/', '%')}/{dds}/{h}/2::,10:,:,:,,")
            for i, (topic, dds, h) in enumerate((
                ("/force_torque_sensor_broadcaster/wrench", "geometry_msgs::msg::dds_::WrenchStamped_", WRENCH_HASH),
                ("/franka_robot_state_broadcaster/current_pose", "geometry_msgs::msg::dds_::PoseStamped_",
                 POSE_HASH)), start=1)]
        block = zenoh.CongestionControl.BLOCK
        self.pubs = {keys.ROBOT_FT: session.declare_publisher(FT_KEY, congestion_control=block),
                     keys.ROBOT_POSE: session.declare_publisher(POSE_KEY, congestion_control=block)}
        self.gids = {keys.ROBOT_FT: bytes(range(16)), keys.ROBOT_POSE: bytes(range(16, 32))}
        self.seq = {k: 0 for k in self.pubs}

    def put(self, key: str, msg: dict[str, Any]) -> None:
        self.seq[key] += 1
        payload = wrench_cdr(msg) if key == keys.ROBOT_FT else pose_cdr(msg)
        self.pubs[key].put(payload, attachment=attachment(self.seq[key], self.gids[key]))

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
                 "tf_tool: tool0\ngripper_topic: none\ngripper_joints: [a, b]\nsilence_s: 1\n")
    c = core.make_config(core.load_map(f))
    assert (c.robot, c.domain_id, c.uses_tf, c.gripper_topic, c.gripper_joints, c.silence_s) == \
        ("ur5e", 7, True, None, ("a", "b"), 1.0)
    assert c.topics() == {"ft": "/ur/wrench", "cmd_pose": "/cartesian_compliance_controller/target_frame",
                          "cmd_wrench": "/cartesian_compliance_controller/target_wrench"}
    for values, match in (({"ft_topik": "/x"}, "unknown field.*ft_topik.*accepted"),
                          ({"domain_id": "7"}, "domain_id expects int"), ({"domain_id": 300}, "0..232"),
                          ({"distro": "noetic"}, "noetic"), ({"tf_base": "base"}, "both tf_base and tf_tool"),
                          ({"ft_topic": "a//b"}, "topic name"), ({"silence_s": 0}, "positive")):
        with pytest.raises(ValueError, match=match):
            core.make_config(values)
    f.write_text("- just\n- a list\n")
    with pytest.raises(ValueError, match="expected a mapping"):
        core.load_map(f)


# ---- the bridge live: presence, bad samples, commands ------------------------------------------------------------
def wait(cond: Callable[[], Any], timeout: float, what: str) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = cond()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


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
        wait(lambda: len(ft) == 20, 5, "20 robot/ft")
        assert ft[5] == {"t": pytest.approx(10.01, abs=1e-9), "f": [1.0, 2.0, 3.0], "tau": [0.1, 0.2, 5.0]}
        assert "franka" in alive_services(cell)
        gone = wait(lambda: "franka" not in alive_services(cell) and time.monotonic(), 3, "the robot's token to go")
        robot.put(keys.ROBOT_FT, {"t": 11.0, "f": [0.0] * 3, "tau": [0.0] * 3})
        wait(lambda: "franka" in alive_services(cell), 3, "the robot's token to come back")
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
        # a command from the executor's side
        cell.put(keys.ROBOT_CMD, schema.encode(keys.ROBOT_CMD, {
            "t": 11.2, "p": [0.4, 0.0, 0.3], "q": [0.0, 1.0, 0.0, 0.0], "wrench": [0, 0, -4, 0, 0, 0],
            "stiffness": [800, 800, 800, 30, 30, 30]}))
        wait(lambda: len(got) == 2, 5, "the command on the ROS side")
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
    assert health["ros_lost"] == 1 and health["ros_publishers"] == 1 and health["robot_alive"]
    assert robot_health["name"] == "franka" and robot_health["bridged_by"] == "ros-bridge"
    # the bridge as a ROS 2 node: its node, three subscriptions and two publishers, as rmw_zenoh announces them
    mine = [t for t in tokens if t.endswith("/intap_bridge") or "/intap_bridge/" in t]
    assert len(mine) == 6 and any(t.endswith("/0/0/NN/%/%/intap_bridge") for t in mine)
    assert any(f"/MP/%/%/intap_bridge/%cartesian_compliance_controller%target_frame/geometry_msgs::msg::dds_::"
               f"PoseStamped_/{POSE_HASH}/" in t for t in mine)
    assert any(f"/MS/%/%/intap_bridge/%force_torque_sensor_broadcaster%wrench/geometry_msgs::msg::dds_::"
               f"WrenchStamped_/{WRENCH_HASH}/" in t for t in mine)
    by_key = {k: (p, a) for k, p, a in got}
    pose = TS.deserialize_cdr(by_key[CMD_POSE_KEY][0], "geometry_msgs/msg/PoseStamped")
    assert (pose.header.stamp.sec, pose.header.stamp.nanosec, pose.header.frame_id) == (11, 200_000_000, "fr3_link0")
    assert (pose.pose.position.x, pose.pose.orientation.x, pose.pose.orientation.w) == (0.4, 1.0, 0.0)
    wrench = TS.deserialize_cdr(by_key[CMD_WRENCH_KEY][0], "geometry_msgs/msg/WrenchStamped")
    assert wrench.wrench.force.z == -4.0
    for _, a in by_key.values():
        seq, stamp, n = struct.unpack_from("<qqB", a)
        assert (seq, n, len(a)) == (1, 16, 33) and abs(stamp - time.time_ns()) < 60e9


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
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


@pytest.fixture
def procs(router: str, tmp_path: Path) -> Iterator[Procs]:
    p = Procs(router, tmp_path)
    try:
        yield p
    finally:
        p.stop()


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no packaged segmentation model")
def test_task_graph_through_ros_equals_the_one_from_intap_keys(router: str, procs: Procs, demonstration,
                                                               record_property) -> None:
    """One simulated stamping demonstration, published at once on a cell's own keys and, for a second cell, the
    wrench and pose as CDR on rmw_zenoh's keys through `intap ros-bridge` (the gripper, tool and teach state
    on InTAP's keys: the sim's gripper status comes from contact, which a JointState does not carry)."""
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
        wait(up, 90, "the segmenters, graph stores and bridge to start")
        robot = RosRobot(s)
        block = zenoh.CongestionControl.BLOCK
        pubs = {(ns, k): s.declare_publisher(f"{ns}/{k}", congestion_control=block)
                for ns in (direct, bridged) for k in {k for k, _ in messages}}
        time.sleep(0.5)
        ended = [(k, m) for k, m in messages if k == keys.TEACH_STATE and not m["recording"]]
        wall0, t0 = time.monotonic(), messages[0][1]["t"]
        seen_robot = False
        for n, (key, msg) in enumerate(messages):
            if key == keys.SIM_TRUTH or (key, msg) in ended:
                continue
            ahead = (msg["t"] - t0) / SPEED - (time.monotonic() - wall0)
            if ahead > 0.002:
                time.sleep(ahead)
            payload = schema.encode(key, msg)
            pubs[(direct, key)].put(payload)
            if key in (keys.ROBOT_FT, keys.ROBOT_POSE):
                robot.put(key, msg)
            else:
                pubs[(bridged, key)].put(payload)
            if n == len(messages) // 2:  # mid-demonstration: the ROS robot is an InTAP robot
                seen_robot = "franka" in alive_services_in(s, bridged)
        sent = robot.seq[keys.ROBOT_FT]

        def passed_on() -> bool:
            try:  # a loaded machine: the bridge answers after its backlog of samples
                health = call(s, f"{bridged}/service/ros-bridge/health", timeout=10.0)
            except RemoteError:
                return False
            return health["counters"].get("published.robot/ft") == sent
        wait(passed_on, 60, f"the bridge to pass on all {sent} robot/ft")
        time.sleep(0.3)
        for key, msg in ended:
            for ns in (direct, bridged):
                pubs[(ns, key)].put(schema.encode(key, msg))

        def stored(ns: str) -> list[dict[str, Any]]:
            try:
                skills = call(s, f"{ns}/graph/current", timeout=10.0)["skills"]
            except RemoteError:
                return []
            return skills if skills and all(k["status"] == "final" for k in skills) else []
        graphs = {ns: wait(lambda ns=ns: stored(ns), 60, f"the graph of {ns}") for ns in (direct, bridged)}
        gone = wait(lambda: "franka" not in alive_services_in(s, bridged), 5, "the robot's token to go")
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
    assert shift <= BOUNDARY_TOLERANCE_S
    c = health["counters"]
    assert (c["published.robot/ft"], c["published.robot/pose"]) == (sent, robot.seq[keys.ROBOT_POSE])
    assert not [k for k in c if k.startswith(("rejected", "errors", "dropped", "ros.no_attachment"))], c
    assert health["ros_lost"] == 0
    assert len(a) >= 5, a  # a stamping demonstration: move, pick, ..., place


def alive_services_in(session: zenoh.Session, namespace: str) -> list[str]:
    return [str(r.ok.key_expr).rsplit("/", 1)[-1]
            for r in session.liveliness().get(f"{namespace}/service/*", timeout=1.0) if r.ok]

