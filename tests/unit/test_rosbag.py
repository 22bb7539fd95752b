"""ROS 2 bags in and out (`shared.rosbag`, `shared.ros_mapping`): `intap export --to rosbag2` writes a rosbag2
of standard types that rosbags reads back into the same recording; a bag another tool (rosbags) writes from
the peeling CSV segments as the CSV does; topics are picked by type, or by flag, with clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from cli.main import main as intap
from shared import keys, ros_mapping
from shared.recording_files import RecordingError, read_recording, write_mcap
from shared.rosbag import SKILLS_TOPIC, RosbagError, read_rosbag
from tests.conftest import HANDBOOK
from tests.unit.test_recording_files import assert_same, make_recording

PEELING = HANDBOOK / "data" / "peeling"


def write_bag(path: Path, streams: dict[str, tuple[str, list[dict]]], storage=StoragePlugin.MCAP) -> None:
    """A bag as another ROS 2 tool writes one: topic -> (type, InTAP payloads), through rosbags alone."""
    to_ros = {ros_mapping.WRENCH_STAMPED: ros_mapping.ft_to_wrench,
              ros_mapping.POSE_STAMPED: ros_mapping.payload_to_pose,
              ros_mapping.JOINT_STATE: ros_mapping.gripper_to_joint_state}
    store = ros_mapping.typestore()
    with Writer(path, version=9, storage_plugin=storage) as w:
        for topic, (msgtype, payloads) in streams.items():
            c = w.add_connection(topic, msgtype, typestore=store)
            for m in payloads:
                w.write(c, int(round(m["t"] * 1e9)), store.serialize_cdr(to_ros[msgtype](m), msgtype))


@pytest.mark.slow
def test_export_to_rosbag2_reads_back_with_rosbags_into_the_same_recording(tmp_path, capsys):
    rec = make_recording(seconds=3.0)
    assert rec.pedals and rec.states and rec.tools and rec.truth  # every kind of message goes into the bag
    src = tmp_path / "demo.mcap"
    write_mcap(rec, src)
    bag = tmp_path / "demo-bag"
    assert intap(["export", str(src), "--out", str(bag), "--to", "rosbag2"]) == 0
    assert f"wrote {bag}" in capsys.readouterr().out
    with Reader(bag) as reader:  # the standard types, as ros2 bag info lists them
        types = {c.topic: c.msgtype for c in reader.connections}
        skills = [json.loads(ros_mapping.typestore().deserialize_cdr(raw, ros_mapping.STRING).data)
                  for c, _, raw in reader.messages() if c.topic == SKILLS_TOPIC]
    assert types["/intap/robot/ft"] == ros_mapping.WRENCH_STAMPED
    assert types["/intap/robot/pose"] == ros_mapping.POSE_STAMPED
    assert types["/intap/robot/gripper"] == ros_mapping.JOINT_STATE
    assert types[SKILLS_TOPIC] == ros_mapping.STRING
    assert [(s["skill"], s["label"], s["t_start"], s["t_end"]) for s in skills] == [
        (i + 1, s["label"], s["t_start"], s["t_end"]) for i, s in enumerate(rec.truth)]
    back = read_recording(bag)
    assert_same(rec, back)
    assert back.meta["scenario"] == "stamping" and back.meta["rejected"] == 0
    # and back to an InTAP MCAP from the bag
    again = tmp_path / "again.mcap"
    assert intap(["export", str(bag), "--out", str(again)]) == 0
    assert_same(rec, read_recording(again))
    # the bag's storage file alone (a ROS 2 .mcap) reads the same
    (storage,) = bag.glob("*.mcap")
    assert_same(rec, read_recording(storage))
    assert intap(["export", str(src), "--out", str(bag), "--to", "rosbag2"]) == 2
    assert "exists already" in capsys.readouterr().err


def test_topics_are_picked_by_type_or_by_flag(tmp_path):
    ft = [{"t": i * 0.002, "f": [1.0, 2.0, float(i)], "tau": [0.0, 0.0, 0.1]} for i in range(50)]
    other = [{"t": i * 0.002, "f": [9.0, 9.0, 9.0], "tau": [0.0, 0.0, 0.0]} for i in range(50)]
    pose = [{"t": i * 0.01, "p": [0.4, 0.0, 0.3], "q": [1.0, 0.0, 0.0, 0.0]} for i in range(10)]
    grip = [{"t": i * 0.02, "width": 0.5, "status": 0} for i in range(5)]
    bag = tmp_path / "two-wrenches"
    write_bag(bag, {"/arm/wrench": (ros_mapping.WRENCH_STAMPED, ft),
                    "/tool/wrench": (ros_mapping.WRENCH_STAMPED, other),
                    "/tcp_pose": (ros_mapping.POSE_STAMPED, pose),
                    "/gripper/joint_states": (ros_mapping.JOINT_STATE, grip)}, storage=StoragePlugin.SQLITE3)
    with pytest.raises(RecordingError, match=r"2 geometry_msgs/msg/WrenchStamped topics \(/arm/wrench, "
                                             r"/tool/wrench\); choose one with --ft-topic"):
        read_recording(bag)
    rec = read_rosbag(bag, ros_mapping.RosTopics(ft="/arm/wrench"))
    np.testing.assert_array_equal(rec.ft[:, 2], np.arange(50.0))
    assert len(rec.pose_t) == 10 and rec.has_gripper and set(rec.grip[:, 1]) == {0.0}
    with pytest.raises(RosbagError, match=r"--pose-topic /arm/wrench is a geometry_msgs/msg/WrenchStamped"):
        read_rosbag(bag, ros_mapping.RosTopics(ft="/arm/wrench", pose="/arm/wrench"))
    lone = tmp_path / "joints-only"
    write_bag(lone, {"/joint_states": (ros_mapping.JOINT_STATE, grip)})
    with pytest.raises(RecordingError, match=r"no geometry_msgs/msg/WrenchStamped or .*PoseStamped topic.*"
                                             r"/joint_states \(sensor_msgs/msg/JointState\)"):
        read_recording(lone)


@pytest.mark.slow
@pytest.mark.skipif(not PEELING.is_dir(), reason="../shared/data/peeling is absent")
def test_a_bag_of_the_peeling_csv_segments_as_the_csv(tmp_path, capsys):
    csv = PEELING / "demo2.csv"
    rec = read_recording(csv)
    bag = tmp_path / "peeling"
    ft = [{"t": float(t), "f": w[:3].tolist(), "tau": w[3:].tolist()}
          for t, w in zip(rec.ft_t, rec.ft, strict=True)]
    pose = [{"t": float(t), "p": x[:3].tolist(), "q": x[3:].tolist()}
            for t, x in zip(rec.pose_t, rec.pose, strict=True)]
    write_bag(bag, {"/lwr/ft_sensor/wrench": (ros_mapping.WRENCH_STAMPED, ft),
                    "/lwr/tcp_pose": (ros_mapping.POSE_STAMPED, pose)})
    from_bag = read_recording(bag)
    for name in ("ft_t", "ft", "pose_t", "pose"):
        np.testing.assert_array_equal(getattr(from_bag, name), getattr(rec, name), err_msg=name)
    assert not from_bag.has_gripper
    assert intap(["segment", str(csv), "--json"]) == 0
    of_csv = json.loads(capsys.readouterr().out)
    assert intap(["segment", str(bag), "--json", "--ft-topic", "/lwr/ft_sensor/wrench"]) == 0
    of_bag = json.loads(capsys.readouterr().out)
    assert of_bag == of_csv and len(of_csv["skills"]) > 1


def test_the_mapping_round_trips_each_type():
    store = ros_mapping.typestore()
    for payload, to_ros, back, msgtype in (
        ({"t": 12.345678901, "f": [1.0, -2.0, 3.5], "tau": [0.1, 0.2, -0.3]}, ros_mapping.ft_to_wrench,
         ros_mapping.wrench_to_ft, ros_mapping.WRENCH_STAMPED),
        ({"t": 0.002, "p": [0.4, -0.1, 0.3], "q": [0.7071067811865476, 0.0, 0.7071067811865476, 0.0]},
         ros_mapping.payload_to_pose, ros_mapping.pose_to_payload, ros_mapping.POSE_STAMPED),
        ({"t": 7.5, "width": 0.25, "status": -1}, ros_mapping.gripper_to_joint_state,
         ros_mapping.joint_state_to_gripper, ros_mapping.JOINT_STATE),
    ):
        msg = store.deserialize_cdr(store.serialize_cdr(to_ros(payload), msgtype), msgtype)
        assert back(msg) == payload
    # a gripper without InTAP's status joint: holding (the section-5 default)
    js = store.types[ros_mapping.JOINT_STATE](
        header=ros_mapping.payload_to_pose({"t": 1.0, "p": [0, 0, 0], "q": [1, 0, 0, 0]}).header,
        name=["finger_joint"], position=np.array([0.04]), velocity=np.empty(0), effort=np.empty(0))
    assert ros_mapping.joint_state_to_gripper(js) == {"t": 1.0, "width": 0.04, "status": 1}
    assert keys.ROBOT_FT == "robot/ft"
