"""The ROS 2 graph as rmw_zenoh (0.2.4 and later: Jazzy, Kilted, Rolling) writes it on Zenoh.

Formats from rmw_zenoh's ``docs/design.md`` and ``liveliness_utils.cpp`` /
``attachment_helpers.cpp`` / ``qos.cpp``, written anew here (the tests reproduce the design
document's examples character for character):

* **data key** (:func:`topic_keyexpr`): ``<domain_id>/<fully qualified name without leading
  or trailing '/'>/<type name>/<type hash>``, the type name as DDS declares it
  (``sensor_msgs::msg::dds_::Imu_``), the hash RIHS01 (REP 2011).
* **liveliness tokens** (:func:`liveliness_token`):
  ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>``
  for a node (kind ``NN``, entity id = node id), then for a publisher (``MP``),
  subscription (``MS``), service (``SS``) or client (``SC``)
  ``.../<qualified name>/<type name>/<type hash>/<qos>``; every name "mangled" (each ``/``
  written ``%``; an empty namespace or enclave is ``/``, so ``%``).
* **QoS** in rmw_zenoh's compact form (:func:`qos_to_keyexpr`):
  ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>``,
  each field empty when it equals rmw_zenoh's default (reliable, volatile, keep last,
  depth 42, infinite durations, automatic liveliness), else the rmw enum's number.
* **attachment** (:func:`attachment`), 33 bytes: int64 sequence number (from 1), int64
  source timestamp (ns since the epoch), then the 16-byte GID with its one-byte length
  prefix (zenoh-ext's serialisation of an int64, an int64 and a 16-byte array).

:func:`parse_liveliness_token` is a port of rmw_zenoh's token validation
(``Entity::make(keyexpr)`` and ``keyexpr_to_qos``): what an rmw_zenoh graph cache refuses,
it refuses (``ValueError``).

The GID: rmw_zenoh takes XXH3-128 of the token's key expression; subscribers use it as an
opaque id of the publisher. We take BLAKE2b-128 of the same string (stdlib): equally
stable and unique, without a hash library for one value.
"""

from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass

__all__ = [
    "ADMIN_SPACE",
    "RmwQos",
    "DEFAULT_QOS",
    "RELIABILITY",
    "DURABILITY",
    "HISTORY",
    "mangle",
    "demangle",
    "fully_qualified_name",
    "topic_keyexpr",
    "bridge_keyexpr",
    "qos_to_keyexpr",
    "keyexpr_to_qos",
    "liveliness_token",
    "parse_liveliness_token",
    "LivelinessEntity",
    "gid_of",
    "attachment",
    "parse_attachment",
    "ATTACHMENT",
    "validate_topic_name",
    "validate_namespace",
    "validate_node_name",
]

ADMIN_SPACE = "@ros2_lv"
ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")

# rmw's enums (rmw/types.h): the numbers rmw_zenoh writes
RELIABILITY = {"system_default": 0, "reliable": 1, "best_effort": 2, "unknown": 3, "best_available": 4}
DURABILITY = {"system_default": 0, "transient_local": 1, "volatile": 2, "unknown": 3, "best_available": 4}
HISTORY = {"system_default": 0, "keep_last": 1, "keep_all": 2, "unknown": 3}
LIVELINESS = {"system_default": 0, "automatic": 1, "manual_by_topic": 3, "unknown": 4, "best_available": 5}
DURATION_INFINITE = (9223372036, 854775807)  # RMW_DURATION_INFINITE (sec, nsec)


@dataclass(frozen=True)
class RmwQos:
    """An rmw QoS profile, the enums as rmw's numbers, durations as (sec, nsec)."""

    reliability: int = RELIABILITY["reliable"]
    durability: int = DURABILITY["volatile"]
    history: int = HISTORY["keep_last"]
    depth: int = 42
    deadline: tuple[int, int] = DURATION_INFINITE
    lifespan: tuple[int, int] = DURATION_INFINITE
    liveliness: int = LIVELINESS["automatic"]
    liveliness_lease_duration: tuple[int, int] = DURATION_INFINITE


#: rmw_zenoh's defaults (qos.cpp): what its compact form leaves empty
DEFAULT_QOS = RmwQos()


def qos_to_keyexpr(qos: RmwQos) -> str:
    """rmw_zenoh's compact QoS string (see the module docstring)."""
    d = DEFAULT_QOS

    def f(v, dv) -> str:
        return "" if v == dv else str(v)

    return (f"{f(qos.reliability, d.reliability)}:{f(qos.durability, d.durability)}:"
            f"{f(qos.history, d.history)},{f(qos.depth, d.depth)}:"
            f"{f(qos.deadline[0], d.deadline[0])},{f(qos.deadline[1], d.deadline[1])}:"
            f"{f(qos.lifespan[0], d.lifespan[0])},{f(qos.lifespan[1], d.lifespan[1])}:"
            f"{f(qos.liveliness, d.liveliness)},{f(qos.liveliness_lease_duration[0], d.liveliness_lease_duration[0])},"
            f"{f(qos.liveliness_lease_duration[1], d.liveliness_lease_duration[1])}")


def _uint(text: str, default: int) -> int:
    """rmw_zenoh's ``str_to_size_t``: empty is the default; anything but digits is refused."""
    if text == "":
        return default
    if not text.isdigit():
        raise ValueError(f"QoS field {text!r} is not a number")
    return int(text)


def keyexpr_to_qos(text: str) -> RmwQos:
    """The inverse of :func:`qos_to_keyexpr`, with rmw_zenoh's checks (``ValueError``)."""
    parts = text.split(":")
    if len(parts) < 6:
        raise ValueError(f"QoS {text!r}: {len(parts)} ':'-parts, expected 6")
    hist, dl, ls, lv = (p.split(",") for p in parts[2:6])
    if len(hist) < 2 or len(dl) < 2 or len(ls) < 2 or len(lv) < 3:
        raise ValueError(f"QoS {text!r}: a component has too few ','-parts")
    d = DEFAULT_QOS

    def enum(v: str, table: dict[str, int], default: int, what: str) -> int:
        if v == "":
            return default
        if v not in {str(n) for n in table.values()}:
            raise ValueError(f"QoS {text!r}: {what} {v!r} is not a known value")
        return int(v)

    return RmwQos(
        reliability=enum(parts[0], RELIABILITY, d.reliability, "reliability"),
        durability=enum(parts[1], DURABILITY, d.durability, "durability"),
        history=enum(hist[0], HISTORY, d.history, "history"),
        depth=_uint(hist[1], d.depth),
        deadline=(_uint(dl[0], d.deadline[0]), _uint(dl[1], d.deadline[1])),
        lifespan=(_uint(ls[0], d.lifespan[0]), _uint(ls[1], d.lifespan[1])),
        liveliness=enum(lv[0], LIVELINESS, d.liveliness, "liveliness"),
        liveliness_lease_duration=(_uint(lv[1], d.liveliness_lease_duration[0]),
                                   _uint(lv[2], d.liveliness_lease_duration[1])),
    )


# ROS 2 names (design.ros2.org "Topic and Service name mapping"): tokens of letters,
# digits and underscores, not starting with a digit, no "__", separated by single '/'
_TOKEN_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _check_tokens(name: str, what: str, tokens: list[str]) -> None:
    for t in tokens:
        if not _TOKEN_RE.match(t):
            raise ValueError(f"{what} {name!r}: {t!r} is not a valid name token (letters, digits, '_'; "
                             "not starting with a digit)")
        if "__" in t:
            raise ValueError(f"{what} {name!r}: '__' is not allowed in a name")


def validate_topic_name(name: str) -> None:
    """A topic name, absolute (``/a/b``) or relative (``a/b``); no ``~`` or substitutions."""
    if not isinstance(name, str) or not name or name == "/":
        raise ValueError(f"topic name {name!r} is empty")
    if name.endswith("/"):
        raise ValueError(f"topic name {name!r} ends with '/'")
    _check_tokens(name, "topic name", name.removeprefix("/").split("/"))


def validate_namespace(ns: str) -> None:
    """A node namespace: empty (the root) or absolute without a trailing ``/``."""
    if ns in ("", "/"):
        return
    if not ns.startswith("/") or ns.endswith("/"):
        raise ValueError(f"namespace {ns!r} must start with '/' and not end with one (or be empty)")
    _check_tokens(ns, "namespace", ns[1:].split("/"))


def validate_node_name(name: str) -> None:
    if not isinstance(name, str) or not _TOKEN_RE.match(name) or "__" in name:
        raise ValueError(f"node name {name!r} is not valid (letters, digits, '_'; not starting with a digit)")


def fully_qualified_name(namespace: str, topic: str) -> str:
    """``/ns/topic`` for a relative topic, the topic itself when absolute."""
    if topic.startswith("/"):
        return topic
    ns = namespace.rstrip("/")
    return f"{ns}/{topic}"


def topic_keyexpr(domain_id: int, fq_name: str, type_name: str, type_hash: str) -> str:
    """rmw_zenoh's data key of a topic (``TopicInfo``)."""
    return f"{int(domain_id)}/{fq_name.strip('/')}/{type_name}/{type_hash}"


def bridge_keyexpr(fq_name: str) -> str:
    """zenoh-bridge-ros2dds's key of a topic: its name without the leading ``/``."""
    return fq_name.strip("/")


def mangle(name: str) -> str:
    return name.replace("/", "%")


def demangle(name: str) -> str:
    return name.replace("%", "/")


def liveliness_token(domain_id: int, zid: str, node_id: str | int, entity_id: str | int, kind: str, enclave: str,
                     namespace: str, node_name: str, topic: str | None = None, type_name: str | None = None,
                     type_hash: str | None = None, qos: RmwQos | None = None) -> str:
    """rmw_zenoh's liveliness key expression of an entity (``Entity::Entity``).

    ``enclave`` and ``namespace`` as rcl gives them (``/`` when none); ``topic`` the fully
    qualified name. A node (``NN``) takes no topic.
    """
    if kind not in ENTITY_KINDS:
        raise ValueError(f"entity kind {kind!r} is not one of {', '.join(ENTITY_KINDS)}")
    parts = [ADMIN_SPACE, str(int(domain_id)), zid, str(node_id), str(entity_id), kind, mangle(enclave or "/"),
             mangle(namespace or "/"), mangle(node_name)]
    if kind != "NN":
        if topic is None or type_name is None or type_hash is None or qos is None:
            raise ValueError(f"a {kind} token needs a topic, a type name, a type hash and a QoS")
        parts += [mangle(topic), mangle(type_name), mangle(type_hash), qos_to_keyexpr(qos)]
    return "/".join(parts)


@dataclass(frozen=True)
class LivelinessEntity:
    """A token as rmw_zenoh's graph cache reads it (:func:`parse_liveliness_token`)."""

    domain_id: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    enclave: str
    namespace: str
    node_name: str
    topic: str | None = None
    type_name: str | None = None
    type_hash: str | None = None
    qos: RmwQos | None = None


def parse_liveliness_token(keyexpr: str) -> LivelinessEntity:
    """A port of rmw_zenoh's ``Entity::make(keyexpr)``: at least 9 non-empty parts, the admin
    space, a known kind, a numeric domain, and for other kinds than nodes 13 parts with a
    valid QoS. Raises ``ValueError`` where rmw_zenoh logs "invalid liveliness token"."""
    parts = keyexpr.split("/")
    if len(parts) < 9:
        raise ValueError(f"invalid liveliness token with {len(parts)}/9 parts: {keyexpr}")
    if any(p == "" for p in parts):
        raise ValueError(f"invalid liveliness token with empty parts: {keyexpr}")
    if parts[0] != ADMIN_SPACE:
        raise ValueError(f"liveliness token with invalid admin space: {keyexpr}")
    kind = parts[5]
    if kind not in ENTITY_KINDS:
        raise ValueError(f"liveliness token with invalid entity {kind}")
    if not parts[1].isdigit():  # std::stoul
        raise ValueError(f"liveliness token with invalid domain id {parts[1]!r}")
    ent = dict(domain_id=int(parts[1]), zid=parts[2], node_id=parts[3], entity_id=parts[4], kind=kind,
               enclave=demangle(parts[6]), namespace=demangle(parts[7]), node_name=demangle(parts[8]))
    if kind != "NN":
        if len(parts) < 13:
            raise ValueError("liveliness token for non-node entity without required parameters")
        ent.update(topic=demangle(parts[9]), type_name=demangle(parts[10]), type_hash=demangle(parts[11]),
                   qos=keyexpr_to_qos(parts[12]))
    return LivelinessEntity(**ent)


def gid_of(token: str) -> bytes:
    """The 16-byte GID of an entity, from its token (see the module docstring)."""
    return hashlib.blake2b(token.encode(), digest_size=16).digest()


ATTACHMENT = struct.Struct("<qqB16s")  # 33 bytes


def attachment(seq: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's sample attachment (``AttachmentData::serialize_to_zbytes``)."""
    if len(gid) != 16:
        raise ValueError(f"a GID has 16 bytes, got {len(gid)}")
    return ATTACHMENT.pack(seq, source_timestamp_ns, 16, gid)


def parse_attachment(raw: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, gid) of an attachment; ValueError if malformed."""
    if len(raw) != ATTACHMENT.size:
        raise ValueError(f"an rmw_zenoh attachment has {ATTACHMENT.size} bytes, got {len(raw)}")
    seq, ts, n, gid = ATTACHMENT.unpack(raw)
    if n != 16:
        raise ValueError(f"GID length prefix {n}, expected 16")
    return seq, ts, gid
