"""The conventions of rmw_zenoh (ROS 2's Zenoh middleware) that a Zenoh program must keep to meet ROS 2 nodes.

From rmw_zenoh's design document (github.com/ros2/rmw_zenoh, docs/design.md, sections "Topic and Service name
mapping to Zenoh key expressions", "Graph Cache" and "Publishers"):

- a topic's samples travel on `<domain_id>/<fully_qualified_name>/<dds_type_name>/<type_hash>`, the name without
  its leading and trailing `/`, e.g. `0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...`; the payload is the
  CDR serialisation of the message (with its 4-byte encapsulation header);
- every node and every publisher/subscription holds a liveliness token
  `@ros2_lv/<domain_id>/<session_id>/<node_id>/<entity_id>/<entity_kind>/<mangled_enclave>/<mangled_namespace>/
  <node_name>[/<mangled_qualified_name>/<type_name>/<type_hash>/<qos>]` (a node's entity id is its node id; a
  mangled name has each `/` replaced by `%`, an empty one is `%`);
- each published sample carries an attachment: the sequence number (int64), the source timestamp (int64 ns since
  the UNIX epoch) and the publisher's GID (16 bytes, length-prefixed), serialised with zenoh-ext's serializer,
  the one rmw_zenoh uses (`zenoh::ext::Serializer`).

Nothing here opens a session: these are names and bytes, testable without a network.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from zenoh import ZBytes
from zenoh.ext import Int64, ZDeserializeError, z_deserialize, z_serialize

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
#: the type hash rmw_zenoh writes on distributions without type descriptions (Humble)
NO_TYPE_HASH = "TypeHashNotSupported"
#: the QoS chunk of a token (rmw_zenoh's `qos_to_keyexpr`: reliability:durability:history,depth:deadline:lifespan:
#: liveliness, each left empty where it is the default): reliable, volatile, keep last 10 (the talker's with 10)
QOS_RELIABLE = "::,10:,:,:,,"
#: best effort (RMW_QOS_POLICY_RELIABILITY_BEST_EFFORT = 2), keep last 10: what franka_ros2's convenience topics
#: publish with; a best-effort subscription matches reliable and best-effort publishers alike
QOS_BEST_EFFORT = "2::,10:,:,:,,"
GID_SIZE = 16


def dds_type_name(msgtype: str) -> str:
    """`geometry_msgs/msg/WrenchStamped` -> `geometry_msgs::msg::dds_::WrenchStamped_` (the name DDS and
    rmw_zenoh give a ROS 2 message type)."""
    package, kind, name = _split_type(msgtype)
    return f"{package}::{kind}::dds_::{name}_"


def ros_type_name(dds_name: str) -> str:
    """The inverse of `dds_type_name`."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        raise ValueError(f"not a DDS type name of a ROS 2 message: {dds_name!r}")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def _split_type(msgtype: str) -> tuple[str, str, str]:
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"a ROS 2 type name is package/msg/Name, got {msgtype!r}")
    return parts[0], parts[1], parts[2]


def qualified_name(name: str, namespace: str = "/") -> str:
    """The fully qualified name of a topic: `name` as given when it starts with `/`, else under `namespace`."""
    name = name.strip()
    if not name or name == "/" or "//" in name or "*" in name or "$" in name or "#" in name or "?" in name:
        raise ValueError(f"not a ROS 2 topic name: {name!r}")
    if name.startswith("/"):
        return name.rstrip("/")
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{ns}/{name.rstrip('/')}"


def mangle(name: str) -> str:
    """A name as a single key chunk: each `/` replaced by `%`; `%` for an empty name (the root namespace)."""
    return name.replace("/", "%") if name.strip("/") else "%"


def topic_key(domain_id: int, topic: str, msgtype: str, type_hash: str) -> str:
    """The key expression of a topic's samples."""
    return f"{domain_id}/{qualified_name(topic).strip('/')}/{dds_type_name(msgtype)}/{type_hash}"


@dataclass(frozen=True)
class Node:
    """A ROS 2 node as rmw_zenoh announces it (the bridge's own)."""

    domain_id: int
    session_id: str  # the Zenoh session id, as text
    node_id: int  # the node's id within its context
    name: str
    namespace: str = "/"
    enclave: str = "/"

    def _prefix(self, entity_id: int, kind: str) -> str:
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.session_id}/{self.node_id}/{entity_id}/{kind}/"
                f"{mangle(self.enclave)}/{mangle(self.namespace)}/{self.name}")

    def token(self) -> str:
        """The node's liveliness token."""
        return self._prefix(self.node_id, NODE)

    def entity_token(self, entity_id: int, kind: str, topic: str, msgtype: str, type_hash: str,
                     qos: str = QOS_RELIABLE) -> str:
        """The liveliness token of one of its publishers (`MP`) or subscriptions (`MS`)."""
        if kind not in (PUBLISHER, SUBSCRIPTION):
            raise ValueError(f"entity kind is {PUBLISHER} or {SUBSCRIPTION}, got {kind!r}")
        return (f"{self._prefix(entity_id, kind)}/{mangle(qualified_name(topic, self.namespace))}/"
                f"{dds_type_name(msgtype)}/{type_hash}/{qos}")


def gid(token: str) -> bytes:
    """A publisher's 16-byte GID, derived from its liveliness token (unique per entity and session; rmw_zenoh
    hashes the token too, with xxHash3: the value only has to be unique and stable, subscribers compare it)."""
    return hashlib.sha256(token.encode()).digest()[:GID_SIZE]


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to each published sample."""

    sequence_number: int
    source_timestamp_ns: int
    source_gid: bytes

    def encode(self) -> bytes:
        if len(self.source_gid) != GID_SIZE:
            raise ValueError(f"a GID has {GID_SIZE} bytes, got {len(self.source_gid)}")
        return z_serialize((Int64(self.sequence_number), Int64(self.source_timestamp_ns),
                            bytes(self.source_gid))).to_bytes()

    @classmethod
    def decode(cls, data: bytes) -> Attachment:
        """ValueError in words for bytes that are not an rmw_zenoh attachment."""
        try:
            seq, ts, source = z_deserialize(tuple[Int64, Int64, bytes], ZBytes(data))
        except (ZDeserializeError, ValueError, TypeError) as e:
            raise ValueError(f"not an rmw_zenoh attachment ({len(data)} bytes: {e})") from None
        if len(source) != GID_SIZE:
            raise ValueError(f"an rmw_zenoh attachment's GID has {GID_SIZE} bytes, got {len(source)}")
        return cls(int(seq), int(ts), bytes(source))
