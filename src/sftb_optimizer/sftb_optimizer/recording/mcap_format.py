"""The layout of the SFTB's MCAP recordings: constants, message definitions, QoS, rosbag2 metadata.

What :mod:`sftb_optimizer.recording.mcap_io` writes and :mod:`sftb_optimizer.recording.mcap_read`
and :mod:`sftb_optimizer.recording.mcap_recover` check: the ``.msg`` definitions with every
nested one (rosbag2's schema text), a message's leading stamp, the ``offered_qos_profiles``
YAML and the ``rosbag2`` metadata record.  This module does not import rclpy; it reads the
installed ``.msg`` files (``share/<pkg>/msg/<Name>.msg`` under ``AMENT_PREFIX_PATH``).
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "CHUNK_BYTES",
    "CHUNK_SPAN_NS",
    "DELIMITER",
    "DURATION_INFINITE_NS",
    "LIBRARY",
    "MAGIC",
    "MESSAGE_ENCODING",
    "PROFILE",
    "RECOVERY_METADATA",
    "ROSBAG2_METADATA",
    "ROSBAG2_METADATA_VERSION",
    "SCHEMA_ENCODING",
    "TRIAL_METADATA",
    "McapFormatError",
    "QosProfile",
    "channel_metadata",
    "full_type_name",
    "has_leading_stamp",
    "leading_stamp_ns",
    "message_definition",
    "qos_yaml",
    "rosbag2_metadata_yaml",
    "text_has_leading_stamp",
]

PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
LIBRARY = "sftb_optimizer.recording.mcap_io"
"""The header's ``library``: the module that writes the files."""
TRIAL_METADATA = "sftb_trial"
"""Name of the metadata record with a trial's configuration and results."""
RECOVERY_METADATA = "sftb_recovery"
"""Name of the metadata record :func:`~.mcap_recover.recover` adds to a rebuilt file."""
CHUNK_SPAN_NS = 100_000_000
"""A chunk is closed before it would span this much log time [ns] (0.1 s)."""
CHUNK_BYTES = 786_432
"""A chunk is closed once its uncompressed records reach this size [bytes] (rosbag2's
default MCAP chunk size)."""
DURATION_INFINITE_NS = 2**63 - 1
"""RMW's infinite duration [ns], written as ``sec: 9223372036, nsec: 854775807``."""

MAGIC = b"\x89MCAP0\r\n"
"""The bytes an MCAP file starts and ends with."""
DELIMITER = "=" * 80
"""The line between the definitions of a ``ros2msg`` schema (rosbag2's)."""
_PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
})  # fmt: skip
# Field types of a .msg text, as rosbag2 finds them ("pkg/Name" in "pkg/Name[] name").
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_STAMP_TYPES = frozenset({"std_msgs/Header", "builtin_interfaces/Time"})


class McapFormatError(ValueError):
    """A file is not an SFTB recording that can be read (or recovered) as asked."""


# --- message definitions ---------------------------------------------------------------------


def _split_type(type_name: str) -> tuple[str, str]:
    """``pkg/msg/Name`` or ``pkg/Name`` -> ``(pkg, Name)``."""
    parts = type_name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise McapFormatError(f"message type {type_name!r}: expected pkg/msg/Name or pkg/Name")


def full_type_name(type_name: str) -> str:
    """Return the ROS 2 name ``pkg/msg/Name`` of ``pkg/Name`` or ``pkg/msg/Name``."""
    pkg, name = _split_type(type_name)
    return f"{pkg}/msg/{name}"


def _search_path() -> list[Path]:
    prefixes = os.environ.get("AMENT_PREFIX_PATH", "")
    return [Path(p) / "share" for p in prefixes.split(os.pathsep) if p]


def _definition_text(type_name: str) -> str:
    pkg, name = _split_type(type_name)
    for share in _search_path():
        path = share / pkg / "msg" / f"{name}.msg"
        if path.is_file():
            return path.read_text()
    raise McapFormatError(
        f"no definition of {type_name}: {pkg}/msg/{name}.msg is not under the share/ "
        "folder of any AMENT_PREFIX_PATH entry (source ros_ws/env.sh)"
    )


def _dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a .msg text, sorted (rosbag2 keeps them in a std::set)."""
    deps = set()
    for match in _FIELD_TYPE.finditer(text):
        kind = match.group(1)
        if kind not in _PRIMITIVE_TYPES:
            deps.add(kind if "/" in kind else f"{package}/{kind}")
    return sorted(deps)


_DEFINITIONS: dict[str, str] = {}


def message_definition(type_name: str) -> str:
    """Return the ``ros2msg`` schema text of a message type, nested definitions included.

    Parameters
    ----------
    type_name
        ``pkg/msg/Name`` or ``pkg/Name``.

    Returns
    -------
    str
        The type's ``.msg`` text, then for each dependency (depth first, each once) a line
        of 80 ``=``, ``MSG: pkg/Name`` and its text, as rosbag2 writes it.

    Raises
    ------
    McapFormatError
        If a definition file is missing.
    """
    key = full_type_name(type_name)
    if key in _DEFINITIONS:
        return _DEFINITIONS[key]
    seen: set[str] = set()

    def expand(name: str) -> str:
        text = _definition_text(name)
        out = text
        for dep in _dependencies(text, _split_type(name)[0]):
            if dep not in seen:
                seen.add(dep)
                out += f"\n{DELIMITER}\nMSG: {dep}\n" + expand(dep)
        return out

    _DEFINITIONS[key] = expand(key)
    return _DEFINITIONS[key]


def has_leading_stamp(type_name: str) -> bool:
    """Whether a type's first field is a stamp (``std_msgs/Header`` or a ``Time``).

    Such messages (every SFTB sample, ``rosgraph_msgs/Clock``) are logged at that stamp.

    Parameters
    ----------
    type_name
        ``pkg/msg/Name`` or ``pkg/Name``.

    Returns
    -------
    bool
        True when the serialized message starts with ``int32 sec, uint32 nanosec``.
    """
    return text_has_leading_stamp(_definition_text(type_name), _split_type(type_name)[0])


def text_has_leading_stamp(text: str, pkg: str) -> bool:
    """Whether the first field of a ``.msg`` text (of package ``pkg``) is a stamp."""
    for line in text.split(DELIMITER, 1)[0].splitlines():
        words = line.split("#", 1)[0].split()
        if not words or "=" in line.split("#", 1)[0]:
            continue  # blank, comment or constant
        kind = words[0] if "/" in words[0] else f"{pkg}/{words[0]}"
        return kind in _STAMP_TYPES
    return False


def leading_stamp_ns(cdr: bytes) -> int:
    """Stamp [ns] at the start of a serialized message (see :func:`has_leading_stamp`).

    Parameters
    ----------
    cdr
        CDR bytes with their 4-byte encapsulation header (byte 1: 0 big, 1 little endian).

    Returns
    -------
    int
        ``sec * 1e9 + nanosec`` [ns].
    """
    sec, nanosec = struct.unpack_from("<iI" if cdr[1] & 1 else ">iI", cdr, 4)
    return sec * 1_000_000_000 + nanosec


# --- QoS and channel metadata ----------------------------------------------------------------


@dataclass(frozen=True)
class QosProfile:
    """QoS a publisher offers, in rosbag2's terms (names as in its metadata version 9).

    The defaults describe what discovery reports for an rclpy publisher created with a
    reliable ``QoSProfile``: history and depth are not visible through discovery.
    """

    history: str = "unknown"
    """``keep_last``, ``keep_all``, ``system_default`` or ``unknown``."""
    depth: int = 0
    """History depth [messages] (0 when unknown)."""
    reliability: str = "reliable"
    """``reliable``, ``best_effort``, ``system_default`` or ``unknown``."""
    durability: str = "volatile"
    """``volatile``, ``transient_local``, ``system_default`` or ``unknown``."""
    deadline_ns: int = DURATION_INFINITE_NS
    """Deadline [ns]."""
    lifespan_ns: int = DURATION_INFINITE_NS
    """Lifespan [ns]."""
    liveliness: str = "automatic"
    """``automatic``, ``manual_by_topic``, ``system_default`` or ``unknown``."""
    liveliness_lease_duration_ns: int = DURATION_INFINITE_NS
    """Liveliness lease duration [ns]."""
    avoid_ros_namespace_conventions: bool = False


def _duration_yaml(name: str, ns: int) -> str:
    sec, nsec = divmod(ns, 1_000_000_000)
    return f"  {name}:\n    sec: {sec}\n    nsec: {nsec}\n"


def qos_yaml(profiles: Sequence[QosProfile]) -> str:
    """Serialise offered QoS profiles as rosbag2 stores them (``offered_qos_profiles``).

    Parameters
    ----------
    profiles
        One profile per publisher of the topic.

    Returns
    -------
    str
        A YAML list (block style, rosbag2's key order); ``"[]"`` for no profile.
    """
    if not profiles:
        return "[]"
    items = []
    for q in profiles:
        items.append(
            f"- history: {q.history}\n  depth: {q.depth}\n  reliability: {q.reliability}\n"
            f"  durability: {q.durability}\n"
            + _duration_yaml("deadline", q.deadline_ns)
            + _duration_yaml("lifespan", q.lifespan_ns)
            + f"  liveliness: {q.liveliness}\n"
            + _duration_yaml("liveliness_lease_duration", q.liveliness_lease_duration_ns)
            + f"  avoid_ros_namespace_conventions: {str(q.avoid_ros_namespace_conventions).lower()}"
        )
    return "\n".join(items)


def channel_metadata(profiles: Sequence[QosProfile] = (), type_hash: str = "") -> dict[str, str]:
    """Channel metadata as rosbag2 writes it.

    Parameters
    ----------
    profiles
        Offered QoS of the topic's publishers; one default :class:`QosProfile` when empty.
    type_hash
        The type's ``RIHS01_...`` hash, when known (omitted when empty).

    Returns
    -------
    dict
        ``offered_qos_profiles`` and, with a hash, ``topic_type_hash``.
    """
    meta = {"offered_qos_profiles": qos_yaml(list(profiles) or [QosProfile()])}
    if type_hash:
        meta["topic_type_hash"] = type_hash
    return meta


ROSBAG2_METADATA = "rosbag2"
"""Name of the metadata record rosbag2's MCAP storage plugin writes (key
``serialized_metadata``: the bag's ``BagMetadata`` as YAML)."""
ROSBAG2_METADATA_VERSION = 9
"""``BagMetadata.version`` of Jazzy's rosbag2."""
_TIME_MAX_NS = 2**63 - 1  # rosbag2's starting_time before the first message


def _indent(text: str, spaces: int) -> str:
    return "\n".join(" " * spaces + line for line in text.splitlines())


def rosbag2_metadata_yaml(
    file_name: str,
    topics: Sequence[tuple[str, str, str, str, str, int]],
    start_ns: int | None,
    end_ns: int | None,
    ros_distro: str | None = None,
) -> str:
    """``serialized_metadata`` of the ``rosbag2`` record, as Jazzy's rosbag2 writes it.

    rosbag2_storage_mcap's ``update_metadata`` stores ``YAML::Dump`` of the node that
    rosbag2_storage's ``convert<BagMetadata>::encode`` builds (version 9: QoS profiles as
    YAML lists, not strings); the sequential writer sends it when the bag opens (no topics,
    ``starting_time`` the largest time point) and when it closes. This function renders that
    node as yaml-cpp's emitter does (block style, 2-space indentation, keys in insertion
    order, ``""`` for an empty string, ``~`` for the empty ``custom_data``).

    Parameters
    ----------
    file_name
        The MCAP file's name (``relative_file_paths`` and ``files[0].path``).
    topics
        ``(topic, type, serialization format, offered_qos_profiles YAML, type hash,
        message count)`` per channel, the QoS as :func:`qos_yaml` writes it.
    start_ns, end_ns
        Earliest and latest log time [ns], None without messages.
    ros_distro
        ``ROS_DISTRO`` (the environment's, else ``jazzy``).

    Returns
    -------
    str
        The YAML text (ends with a newline-free last line, as ``YAML::Dump``).
    """
    distro = ros_distro or os.environ.get("ROS_DISTRO") or "jazzy"
    start = _TIME_MAX_NS if start_ns is None else int(start_ns)
    duration = 0 if start_ns is None or end_ns is None else int(end_ns) - int(start_ns)
    count = sum(t[5] for t in topics)
    lines = [
        f"version: {ROSBAG2_METADATA_VERSION}",
        "storage_identifier: mcap",
        f"duration:\n  nanoseconds: {duration}",
        f"starting_time:\n  nanoseconds_since_epoch: {start}",
        f"message_count: {count}",
    ]
    if topics:
        lines.append("topics_with_message_count:")
        empty = '""'
        for name, type_name, encoding, qos, type_hash, n in topics:
            qos_text = (
                "offered_qos_profiles: []"
                if qos.strip() in ("", "[]")
                else ("offered_qos_profiles:\n" + _indent(qos, 8))
            )
            lines.append(
                f"  - topic_metadata:\n      name: {name}\n      type: {type_name}\n"
                f"      serialization_format: {encoding}\n      {qos_text.lstrip()}\n"
                f"      type_description_hash: {type_hash or empty}\n"
                f"    message_count: {n}"
            )
    else:
        lines.append("topics_with_message_count: []")
    lines += [
        'compression_format: ""',
        'compression_mode: ""',
        f"relative_file_paths:\n  - {file_name}",
        f"files:\n  - path: {file_name}\n    starting_time:\n"
        f"      nanoseconds_since_epoch: {start}\n    duration:\n      nanoseconds: {duration}\n"
        f"    message_count: {count}",
        "custom_data: ~",
        f"ros_distro: {distro}",
    ]
    return "\n".join(lines)
