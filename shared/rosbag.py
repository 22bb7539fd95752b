"""rosbag2 recordings: read any ROS 2 bag (a rosbag2 folder with db3 or mcap storage, or a bare .mcap / .db3
file of CDR messages) into a `Recording`, and write a Recording as a rosbag2 folder (mcap storage) that
`ros2 bag info` and `ros2 bag play` take.

Topics (`RosTopics`): WrenchStamped -> robot/ft, PoseStamped -> robot/pose, a gripper's JointState ->
robot/gripper (the mapping: `shared.ros_mapping`). Not given, each is the bag's one topic of its type (for the
gripper: its one JointState topic whose name has "gripper" in it); two candidates are an error that names
them and the flag to choose with.

What InTAP writes beside the standard types, all std_msgs/String of JSON text:
- `/intap/skills`: one message per skill at its start time, `{"skill": n (from 1), "index": n - 1, "label",
  "name", "t_start", "t_end"}` (the recording's ground truth or labels);
- `/intap/<key>` for the other messages of the recording (robot/tool, teach/pedal, teach/state, ...), each the
  key's payload as JSON;
- the recording's meta as the bag's custom data `intap.meta` (JSON).
Reading such a bag gives the recording back.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from shared import keys, ros_mapping, schema
from shared.recording import Recording
from shared.ros_mapping import RosTopics
from shared.skills import DISPLAY_NAMES

log = logging.getLogger(__name__)

SKILLS_TOPIC = "/intap/skills"
INTAP_PREFIX = "/intap/"
META_KEY = "intap.meta"


#: the topics InTAP writes
WRITTEN = RosTopics(ft=f"{INTAP_PREFIX}{keys.ROBOT_FT}", pose=f"{INTAP_PREFIX}{keys.ROBOT_POSE}",
                    gripper=f"{INTAP_PREFIX}{keys.ROBOT_GRIPPER}")
_STREAMS = (("ft", ros_mapping.WRENCH_STAMPED, "--ft-topic"), ("pose", ros_mapping.POSE_STAMPED, "--pose-topic"),
            ("gripper", ros_mapping.JOINT_STATE, "--gripper-topic"))


class RosbagError(ValueError):
    """A bag that cannot be read or written as a recording; the text names it and the problem."""


def is_rosbag(path: str | os.PathLike[str]) -> bool:
    """A rosbag2 folder, a .db3 file, or an .mcap file of the ROS 2 profile (InTAP's own are `intap`)."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    if p.suffix.lower() == ".db3":
        return True
    return p.suffix.lower() == ".mcap" and _mcap_profile(p) == "ros2"


def _mcap_profile(path: Path) -> str | None:
    """The profile in an MCAP file's header record (None if it has none, or is not MCAP)."""
    try:
        with open(path, "rb") as f:
            head = f.read(8 + 9 + 4 + 256)
    except OSError:
        return None
    if len(head) < 21 or head[8] != 0x01:
        return None
    n = int.from_bytes(head[17:21], "little")
    return head[21:21 + n].decode("utf-8", "replace") if n <= 256 else None


def pick_topics(found: Mapping[str, str], wanted: RosTopics, name: str) -> RosTopics:
    """The topics of the three streams among `found` (topic -> type): the flags' where given (checked), else
    the one topic of each type. RosbagError naming the topics and types found when it is not clear."""
    listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(found.items())) or "none"
    picked: dict[str, str | None] = {}
    for field, msgtype, flag in _STREAMS:
        given = getattr(wanted, field)
        if given is not None:
            if found.get(given) != msgtype:
                what = f"is a {found[given]}" if given in found else "is not in it"
                raise RosbagError(f"{name}: {flag} {given} {what}; expected a {msgtype} topic. Topics: {listing}")
            picked[field] = given
            continue
        candidates = sorted(t for t, ty in found.items() if ty == msgtype)
        if field == "gripper":
            candidates = [t for t in candidates if "gripper" in t.lower()]
        if len(candidates) > 1:
            raise RosbagError(f"{name}: {len(candidates)} {msgtype} topics ({', '.join(candidates)}); choose one "
                              f"with {flag}")
        picked[field] = candidates[0] if candidates else None
    if picked["ft"] is None and picked["pose"] is None:
        raise RosbagError(f"{name}: no {ros_mapping.WRENCH_STAMPED} or {ros_mapping.POSE_STAMPED} topic to read "
                          f"the robot from. Topics: {listing}")
    if picked["gripper"] is None:
        joints = [t for t, ty in found.items() if ty == ros_mapping.JOINT_STATE]
        if joints:
            log.info("%s: no gripper topic picked among the JointState topics %s (give --gripper-topic); the "
                     "gripper counts as closed and holding", name, ", ".join(sorted(joints)))
    return RosTopics(**picked)


def read_rosbag(path: str | os.PathLike[str], topics: RosTopics | None = None) -> Recording:
    """Read a ROS 2 bag as a Recording (see the module docstring); every message checked by its key's schema,
    bad ones counted (`meta["rejected"]`) and skipped."""
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    path = Path(path)
    name = str(path)
    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, FileNotFoundError, OSError, ValueError) as e:
        raise RosbagError(f"{name}: not a readable rosbag2 ({e})") from None
    store = ros_mapping.typestore()
    try:
        found = {c.topic: c.msgtype for c in reader.connections}
        picked = pick_topics(found, topics or RosTopics(), name)
        decoders: dict[str, tuple[str, Any]] = {}
        for field, msgtype, _ in _STREAMS:
            topic = getattr(picked, field)
            if topic is not None:
                decoders[topic] = (msgtype, {"ft": ros_mapping.wrench_to_ft, "pose": ros_mapping.pose_to_payload,
                                             "gripper": ros_mapping.joint_state_to_gripper}[field])
        stream_keys = {picked.ft: keys.ROBOT_FT, picked.pose: keys.ROBOT_POSE, picked.gripper: keys.ROBOT_GRIPPER}
        wanted = [c for c in reader.connections if c.topic in decoders
                  or (c.topic.startswith(INTAP_PREFIX) and c.msgtype == ros_mapping.STRING)]
        messages: list[tuple[str, dict[str, Any]]] = []
        truth: list[dict[str, Any]] = []
        tool_times: list[float] = []
        rejected, first_error = 0, ""
        for connection, timestamp, data in reader.messages(connections=wanted):
            topic = connection.topic
            try:
                if topic in decoders:
                    msgtype, convert = decoders[topic]
                    key = stream_keys[topic]
                    msg = schema.validate(key, convert(store.deserialize_cdr(data, msgtype)))
                elif topic == SKILLS_TOPIC:
                    skill = json.loads(store.deserialize_cdr(data, ros_mapping.STRING).data)
                    truth.append(schema.validate(keys.SIM_TRUTH, {k: skill.get(k) for k in
                                                                  ("label", "t_start", "t_end")}))
                    continue
                else:
                    key = topic[len(INTAP_PREFIX):]
                    if key in (keys.ROBOT_FT, keys.ROBOT_POSE, keys.ROBOT_GRIPPER) or key not in schema.SCHEMAS:
                        continue  # a stream topic not picked, or a key InTAP does not know
                    msg = schema.decode_json(key, store.deserialize_cdr(data, ros_mapping.STRING).data.encode())
                    if key == keys.ROBOT_TOOL:
                        tool_times.append(float(msg.get("t", timestamp / 1e9)))
            except (schema.SchemaError, ValueError, KeyError, TypeError, AttributeError) as e:
                rejected += 1
                first_error = first_error or f"{topic}: {e}"
                continue
            messages.append((key, msg))
        custom = getattr(getattr(reader.storage, "metadata", None), "custom", None) or {}
    except ReaderError as e:
        raise RosbagError(f"{name}: cannot read the bag ({e})") from None
    finally:
        reader.close()
    meta: dict[str, Any] = {}
    if META_KEY in custom:
        try:
            meta = dict(json.loads(custom[META_KEY]))
        except (ValueError, TypeError):
            log.warning("%s: custom data %s is not a JSON map; ignored", name, META_KEY)
    meta.update({"source": meta.get("source", "rosbag2"), "file": path.name,
                 "ros_topics": {k: v for k, v in vars(picked).items() if v}})
    rec = Recording.from_messages(messages, meta=meta)  # in the bag's time order
    rec.tools = [(t, tool) for t, (_, tool) in zip(tool_times, rec.tools, strict=True)]
    rec.truth = sorted(truth, key=lambda s: s["t_start"])
    rec.meta["rejected"] = rejected
    if rejected:
        log.warning("%s: skipped %d invalid message(s), the first: %s", name, rejected, first_error)
    return rec


def _json_value(v: Any) -> Any:
    item = getattr(v, "tolist", None)  # numpy scalars and arrays in a simulator's meta
    if item is not None:
        return item()
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


def write_rosbag2(rec: Recording, path: str | os.PathLike[str]) -> None:
    """Write `rec` as a rosbag2 folder (version 9, mcap storage) of standard types (see the module docstring);
    the folder must not exist (rosbags writes only new bags)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.errors import WriterError

    path = Path(path)
    if path.exists():
        raise RosbagError(f"{path}: exists already; a rosbag2 is written as a new folder")
    store = ros_mapping.typestore()
    try:
        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
    except (WriterError, OSError) as e:
        raise RosbagError(f"{path}: cannot write a rosbag2 ({e})") from None
    try:
        connections: dict[str, Any] = {}

        def put(topic: str, msgtype: str, msg: Any, t: float) -> None:
            c = connections.get(topic)
            if c is None:
                c = connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(c, int(round(t * 1e9)), store.serialize_cdr(msg, msgtype))

        for key, t, msg in rec.messages():
            if key == keys.ROBOT_FT:
                put(WRITTEN.ft, ros_mapping.WRENCH_STAMPED, ros_mapping.ft_to_wrench(msg), t)
            elif key == keys.ROBOT_POSE:
                put(WRITTEN.pose, ros_mapping.POSE_STAMPED, ros_mapping.payload_to_pose(msg), t)
            elif key == keys.ROBOT_GRIPPER:
                put(WRITTEN.gripper, ros_mapping.JOINT_STATE, ros_mapping.gripper_to_joint_state(msg), t)
            elif key != keys.SIM_TRUTH:  # the truth goes to /intap/skills, at each skill's start
                text = schema.encode_json(key, msg).decode()
                put(INTAP_PREFIX + key, ros_mapping.STRING, ros_mapping.text_message(text), t)
        for i, s in enumerate(sorted(rec.truth, key=lambda s: s["t_start"])):
            label = str(s["label"])
            text = json.dumps({"skill": i + 1, "index": i, "label": label, "name": DISPLAY_NAMES.get(label, label),
                               "t_start": float(s["t_start"]), "t_end": float(s["t_end"])})
            put(SKILLS_TOPIC, ros_mapping.STRING, ros_mapping.text_message(text), float(s["t_start"]))
        meta = {k: v for k, v in rec.meta.items() if k not in ("truncated", "rejected", "ros_topics")}
        writer.set_custom_data(META_KEY, json.dumps(meta, default=_json_value))
    except BaseException:
        writer.close()
        shutil.rmtree(path, ignore_errors=True)
        raise
    writer.close()

