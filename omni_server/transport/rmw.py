"""rmw_zenoh's names and framing: what makes a zenoh session a node on a ROS 2 graph.

After rmw_zenoh's design document (Jazzy and later; Kilted and Rolling are the same here):

- a topic's data travels on ``<domain>/<topic without its outer slashes>/<DDS type>/<type hash>``,
  the DDS type being ``pkg::msg::dds_::Name_`` and the hash the type's RIHS01 hash (REP 2011),
  which a subscriber must match exactly;
- the graph is liveliness tokens under ``@ros2_lv``: one for the node (``NN``) and one per
  publisher (``MP``) and subscription (``MS``), each naming its node, topic, type, hash and QoS,
  with every ``/`` inside a field written ``%``;
- every sample carries a 33-byte attachment: its sequence number (from 1), its source timestamp
  (ns since the epoch), both little-endian int64, then 16 and the publisher's 16-byte GID, the
  XXH3-128 hash of its token;
- the payload is CDR, with the 4-byte encapsulation header (``transport/cdr.py``).

Humble's rmw_zenoh writes ``TypeHashNotSupported`` in place of the hash, so its nodes see these
topics in the graph but exchange no data with them.
"""

from __future__ import annotations

import dataclasses
import struct

import xxhash

ADMIN = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"

#: rmw's enums (rmw/types.h), as the QoS field of a token writes them.
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST = 1
#: rmw_zenoh leaves a QoS component out where it equals its default: reliable, volatile, keep
#: last 42, infinite deadline, lifespan and lease, automatic liveliness.
DEFAULT_DEPTH = 42

ATTACHMENT = struct.Struct("<qqB16s")


def dds_type(typename: str) -> str:
    """``sensor_msgs/msg/JointState`` -> ``sensor_msgs::msg::dds_::JointState_``."""
    package, kind, name = typename.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def data_key(domain: int, topic: str, typename: str, type_hash: str) -> str:
    """The key expression a topic's samples travel on."""
    return f"{domain}/{topic.strip('/')}/{dds_type(typename)}/{type_hash}"


def mangled(name: str) -> str:
    """A name as a token field: every ``/`` as ``%`` (the root namespace ``/`` is ``%``)."""
    return name.replace("/", "%") or "%"


@dataclasses.dataclass(frozen=True)
class Qos:
    """The QoS rmw_zenoh writes in a token: ``reliability`` and ``durability`` (the enums above),
    keep-last ``depth``."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    depth: int = 10

    def token_field(self) -> str:
        """``<reliability>:<durability>:<history>,<depth>:<deadline>:<lifespan>:<liveliness>``, a
        default component left empty, as rmw_zenoh writes it (``::,10:,:,:,,``)."""
        reliability = "" if self.reliability == RELIABLE else str(self.reliability)
        durability = "" if self.durability == VOLATILE else str(self.durability)
        depth = "" if self.depth == DEFAULT_DEPTH else str(self.depth)
        return f"{reliability}:{durability}:,{depth}:,:,:,,"


@dataclasses.dataclass(frozen=True)
class Node:
    """A node on the graph: its ``domain``, the session's zenoh id ``zid`` (hex), ``namespace``
    (``/omni0``) and ``name``. Entity ids count from 0 per node, the node's own first."""

    domain: int
    zid: str
    namespace: str
    name: str

    def token(self) -> str:
        return f"{ADMIN}/{self.domain}/{self.zid}/0/0/{NODE}/%/{mangled(self.namespace)}/{self.name}"

    def endpoint_token(self, entity_id: int, kind: str, topic: str, typename: str, type_hash: str, qos: Qos) -> str:
        """A publisher's (MP) or subscription's (MS) token: ``topic`` fully qualified (``/omni0/pose``)."""
        return (f"{ADMIN}/{self.domain}/{self.zid}/0/{entity_id}/{kind}/%/{mangled(self.namespace)}/{self.name}/"
                f"{mangled(topic)}/{dds_type(typename)}/{type_hash}/{qos.token_field()}")  # fmt: skip

    def topic(self, name: str) -> str:
        """A relative topic name in this node's namespace; an absolute one (``/tf``) as it is."""
        return name if name.startswith("/") else f"{self.namespace.rstrip('/')}/{name}"


def gid(token: str) -> bytes:
    """An endpoint's GID as rmw_zenoh makes it: XXH3-128 of its token, 16 bytes little-endian."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")


def attachment(sequence: int, timestamp_ns: int, publisher_gid: bytes) -> bytes:
    """The 33 bytes every sample carries."""
    return ATTACHMENT.pack(sequence, timestamp_ns, 16, publisher_gid)


def read_attachment(raw: bytes) -> tuple[int, int, bytes]:
    """(sequence, source timestamp ns, GID) of a sample's attachment; ValueError if it is not one."""
    if len(raw) != ATTACHMENT.size:
        raise ValueError(f"an rmw_zenoh attachment is {ATTACHMENT.size} bytes, got {len(raw)}")
    sequence, timestamp_ns, size, publisher_gid = ATTACHMENT.unpack(raw)
    if size != 16:
        raise ValueError(f"an rmw_zenoh attachment's GID is 16 bytes, it says {size}")
    return sequence, timestamp_ns, publisher_gid
