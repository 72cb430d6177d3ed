"""MCAP recordings of the SFTB: write, read, summarise and recover (DESIGN.md, Recording).

One file per trial (and per optimisation run), in the layout ``ros2 bag record`` writes:

- profile ``ros2``; one schema per message type, encoding ``ros2msg``, holding the full
  ``.msg`` text with every nested definition (rosbag2's convention: the top-level text,
  then for each dependency, depth first and each once, a line of 80 ``=``, a line
  ``MSG: pkg/Name`` and that definition);
- message encoding ``cdr``: the serialized bytes exactly as DDS delivered them;
- channel metadata ``offered_qos_profiles`` (the YAML rosbag2 writes) and, when known,
  ``topic_type_hash``;
- zstd chunks closed when they span :data:`CHUNK_SPAN_NS` of log time or hold
  :data:`CHUNK_BYTES` of records; every closed chunk is handed to the operating system at
  once, so a process killed mid-trial loses at most the chunk it was filling (< 0.1 s of log
  time) and :func:`recover` rebuilds a valid file from the rest;
- metadata records (``sftb_trial``: the trial's configuration, then its results), string
  values (anything else JSON-encoded), and the ``rosbag2`` record rosbag2's MCAP storage
  plugin writes (the bag's metadata, :func:`rosbag2_metadata_yaml`) when the file opens and
  when it closes;
- one time base per file (the recorder's: the samples' stamps or the wall clock), message
  ``sequence`` 0 as rosbag2 writes it unless a caller gives one.

Files open with the ``mcap`` reader and ``mcap_ros2.decoder.DecoderFactory``
(:func:`read_messages`), with ``rosbags`` (``rosbags.rosbag2.Reader(path)`` or
``rosbags.highlevel.AnyReader([path])`` on the ``.mcap`` file itself: no bag directory or
``metadata.yaml`` is needed) and with Foxglove. This module does not import rclpy; it reads
the installed ``.msg`` files (``share/<pkg>/msg/<Name>.msg`` under ``AMENT_PREFIX_PATH``).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import struct
from array import array
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

__all__ = [
    "CHUNK_BYTES",
    "CHUNK_SPAN_NS",
    "RECOVERY_METADATA",
    "ROSBAG2_METADATA",
    "TRIAL_METADATA",
    "McapFormatError",
    "McapWriter",
    "QosProfile",
    "RecordedMessage",
    "RecordingSummary",
    "RecoveryReport",
    "TopicSummary",
    "TrialRecording",
    "channel_metadata",
    "has_leading_stamp",
    "leading_stamp_ns",
    "message_definition",
    "qos_yaml",
    "read_messages",
    "read_metadata",
    "recover",
    "rosbag2_metadata_yaml",
    "summarize",
]

PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
LIBRARY = "sftb_optimizer.recording.mcap_io"
TRIAL_METADATA = "sftb_trial"
"""Name of the metadata record with a trial's configuration and results."""
RECOVERY_METADATA = "sftb_recovery"
"""Name of the metadata record :func:`recover` adds to a rebuilt file."""
CHUNK_SPAN_NS = 100_000_000
"""A chunk is closed before it would span this much log time [ns] (0.1 s)."""
CHUNK_BYTES = 786_432
"""A chunk is closed once its uncompressed records reach this size [bytes] (rosbag2's
default MCAP chunk size)."""
DURATION_INFINITE_NS = 2**63 - 1
"""RMW's infinite duration [ns], written as ``sec: 9223372036, nsec: 854775807``."""

_MAGIC = b"\x89MCAP0\r\n"
_DELIMITER = "=" * 80
_PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
})  # fmt: skip
# Field types of a .msg text, as rosbag2 finds them ("pkg/Name" in "pkg/Name[] name").
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_STAMP_TYPES = frozenset({"std_msgs/Header", "builtin_interfaces/Time"})
_MESSAGE_OVERHEAD = 31  # bytes of a Message record besides its data (opcode, length, fields)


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
                out += f"\n{_DELIMITER}\nMSG: {dep}\n" + expand(dep)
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
    return _text_has_leading_stamp(_definition_text(type_name), _split_type(type_name)[0])


def _text_has_leading_stamp(text: str, pkg: str) -> bool:
    """Whether the first field of a ``.msg`` text (of package ``pkg``) is a stamp."""
    for line in text.split(_DELIMITER, 1)[0].splitlines():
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


def _metadata_strings(values: Mapping[str, Any]) -> dict[str, str]:
    """Strings stay as they are; other values are JSON (non-finite floats as NaN/Infinity)."""
    return {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in values.items()}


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


# --- writing ---------------------------------------------------------------------------------


@dataclass
class _ChannelState:
    channel_id: int
    type_name: str
    count: int = 0
    topic: str = ""
    metadata: dict[str, str] = field(default_factory=dict)
    encoding: str = MESSAGE_ENCODING


class _PackedChunkIndexes:
    """The summary's chunk indexes of a file being written, packed into integer arrays.

    ``mcap``'s writer keeps one ``ChunkIndex`` object per chunk until the summary is written,
    about 750 B of Python objects each: with a chunk every 0.1 s a long recording grew the
    recorder by ~0.4 MiB a minute. Packed, a chunk costs 56 B plus 16 B per channel in it.
    """

    _INTS = 7  # start, end, chunk offset, chunk length, index length, compressed, uncompressed

    def __init__(self) -> None:
        self._ints = array("q")
        self._offsets = array("q")  # per chunk: its channel count, then (channel, offset) pairs
        self._compression: str | None = None

    def take(self, indexes: list[ChunkIndex]) -> None:
        """Pack and remove every entry of ``indexes`` (the writer's own list), in order."""
        for ci in indexes:
            if self._compression is None:
                self._compression = ci.compression
            if ci.compression != self._compression:  # one writer compresses one way
                raise ValueError(
                    f"chunk compression {ci.compression!r} after {self._compression!r}"
                )
            self._ints.extend((
                ci.message_start_time, ci.message_end_time, ci.chunk_start_offset,
                ci.chunk_length, ci.message_index_length, ci.compressed_size,
                ci.uncompressed_size,
            ))  # fmt: skip
            self._offsets.append(len(ci.message_index_offsets))
            for channel_id, offset in ci.message_index_offsets.items():
                self._offsets.extend((channel_id, offset))
        indexes.clear()

    def unpack(self) -> list[ChunkIndex]:
        """The packed entries as ``ChunkIndex`` records, in the order they were taken."""
        out, pos = [], 0
        for k in range(len(self._ints) // self._INTS):
            start, end, offset, length, index_length, compressed, uncompressed = self._ints[
                k * self._INTS : (k + 1) * self._INTS
            ]
            n = self._offsets[pos]
            pairs = self._offsets[pos + 1 : pos + 1 + 2 * n]
            pos += 1 + 2 * n
            out.append(
                ChunkIndex(
                    message_start_time=start,
                    message_end_time=end,
                    chunk_start_offset=offset,
                    chunk_length=length,
                    message_index_offsets=dict(zip(pairs[::2], pairs[1::2], strict=True)),
                    message_index_length=index_length,
                    compression=self._compression or "",
                    compressed_size=compressed,
                    uncompressed_size=uncompressed,
                )
            )
        return out


class McapWriter:
    """Write an SFTB MCAP file: ``ros2`` profile, ``cdr`` messages, short zstd chunks.

    Parameters
    ----------
    path
        File to create (overwritten if present); its folder must exist.
    chunk_bytes
        A chunk is closed once its message records reach this size [bytes].
    chunk_span_ns
        A chunk is closed before a message would make it span this much log time [ns].

    Notes
    -----
    Chunks are closed by this class (the ``mcap`` writer's own size limit is disabled) and
    each closed chunk is flushed to the operating system, so a killed process loses only the
    chunk being filled. Log times need not be monotonic: a message whose log time falls
    outside the open chunk's span window (for example a wall-clock stamp among simulated
    ones) closes that chunk. The chunk indexes wait for the summary packed (a few dozen bytes
    a chunk), so a long recording's memory stays flat.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_bytes: int = CHUNK_BYTES,
        chunk_span_ns: int = CHUNK_SPAN_NS,
        rosbag2: bool = True,
    ) -> None:
        if chunk_bytes <= 0 or chunk_span_ns <= 0:
            raise ValueError("chunk_bytes and chunk_span_ns must be > 0")
        self.path = Path(path)
        self.chunk_bytes = int(chunk_bytes)
        self.chunk_span_ns = int(chunk_span_ns)
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed by close())
        self._writer = Writer(
            self._file, chunk_size=2**62, compression=CompressionType.ZSTD, enable_crcs=True
        )
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._file.flush()
        # mcap's writer has no public access to its pending chunk indexes (pinned mcap 1.x).
        self._pending_indexes: list[ChunkIndex] = self._writer._Writer__chunk_indices
        self._packed = _PackedChunkIndexes()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, _ChannelState] = {}
        self._chunk_messages = 0
        self._chunk_size = 0
        self._chunk_lo = 0
        self._chunk_hi = 0
        self._by_id: dict[int, _ChannelState] = {}
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self.closed = False
        self._rosbag2 = rosbag2
        if rosbag2:  # as rosbag2's writer when it opens the bag
            self._write_rosbag2_metadata()

    # -- channels

    def add_channel(
        self,
        topic: str,
        type_name: str,
        metadata: Mapping[str, str] | None = None,
        definition: str | None = None,
    ) -> None:
        """Declare a topic before its first message (else :meth:`write` declares it).

        Parameters
        ----------
        topic
            Fully qualified topic name, e.g. ``/sftb/load_cell``.
        type_name
            ``pkg/msg/Name`` (``pkg/Name`` is accepted).
        metadata
            Channel metadata; :func:`channel_metadata` of a default profile when omitted.
        definition
            ``ros2msg`` schema text; :func:`message_definition` of the type when omitted.

        Raises
        ------
        ValueError
            If the topic is already declared with another type.
        """
        name = full_type_name(type_name)
        known = self._channels.get(topic)
        if known is not None:
            if known.type_name != name:
                raise ValueError(f"{topic}: recorded as {known.type_name}, not {name}")
            return
        schema_id = self._schemas.get(name)
        if schema_id is None:
            text = message_definition(name) if definition is None else definition
            schema_id = self._writer.register_schema(name, SCHEMA_ENCODING, text.encode())
            self._schemas[name] = schema_id
        meta = dict(channel_metadata() if metadata is None else metadata)
        channel_id = self._writer.register_channel(topic, MESSAGE_ENCODING, schema_id, meta)
        state = _ChannelState(channel_id, name, topic=topic, metadata=meta)
        self._channels[topic] = state
        self._by_id[channel_id] = state

    def copy_schema(self, schema: Schema) -> int:
        """Register a schema read from another file (:func:`recover`); returns its new id."""
        schema_id = self._writer.register_schema(schema.name, schema.encoding, schema.data)
        self._schemas.setdefault(schema.name, schema_id)
        return schema_id

    def copy_channel(self, channel: Channel, schema_id: int, type_name: str) -> int:
        """Register a channel read from another file (:func:`recover`); returns its new id.

        Messages go to it through :meth:`write_to`; a topic's first channel is also the one
        :meth:`write` uses.
        """
        channel_id = self._writer.register_channel(
            channel.topic, channel.message_encoding, schema_id, dict(channel.metadata)
        )
        state = _ChannelState(
            channel_id, type_name, topic=channel.topic, metadata=dict(channel.metadata),
            encoding=channel.message_encoding,
        )  # fmt: skip
        self._channels.setdefault(channel.topic, state)
        self._by_id[channel_id] = state
        return channel_id

    # -- messages

    def write(
        self,
        topic: str,
        type_name: str,
        cdr: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
        """Append one serialized message.

        Parameters
        ----------
        topic, type_name
            As in :meth:`add_channel` (declared on first use).
        cdr
            The message's CDR bytes, encapsulation header included (as a ``raw=True``
            subscription delivers them).
        log_time_ns
            Log time [ns]: the sample's stamp for stamped messages.
        publish_time_ns
            Publish time [ns]: the send time (the DDS source timestamp, as rosbag2 writes
            it) where known; ``log_time_ns`` when omitted.
        sequence
            Sequence number of the message (e.g. the DDS publication sequence number),
            modulo 2**32.
        """
        state = self._channels.get(topic)
        if state is None:
            self.add_channel(topic, type_name)
            state = self._channels[topic]
        self._append(state, cdr, log_time_ns, publish_time_ns, sequence)

    def write_to(
        self, channel_id: int, data: bytes, log_time_ns: int, publish_time_ns: int, sequence: int
    ) -> None:
        """Append one message to a channel registered by :meth:`copy_channel`."""
        self._append(self._by_id[channel_id], data, log_time_ns, publish_time_ns, sequence)

    def _append(
        self,
        state: _ChannelState,
        cdr: bytes,
        log_time_ns: int,
        publish_time_ns: int | None,
        sequence: int,
    ) -> None:
        if self._start_ns is None or log_time_ns < self._start_ns:
            self._start_ns = log_time_ns
        if self._end_ns is None or log_time_ns > self._end_ns:
            self._end_ns = log_time_ns
        if self._chunk_messages:
            lo = min(self._chunk_lo, log_time_ns)
            hi = max(self._chunk_hi, log_time_ns)
            if hi - lo >= self.chunk_span_ns:
                self.flush()
                lo = hi = log_time_ns
        else:
            lo = hi = log_time_ns
        self._writer.add_message(
            state.channel_id,
            log_time_ns,
            cdr,
            log_time_ns if publish_time_ns is None else publish_time_ns,
            sequence & 0xFFFFFFFF,
        )
        state.count += 1
        self._chunk_lo, self._chunk_hi = lo, hi
        self._chunk_messages += 1
        self._chunk_size += len(cdr) + _MESSAGE_OVERHEAD
        if self._chunk_size >= self.chunk_bytes:
            self.flush()

    def add_metadata(self, name: str, values: Mapping[str, Any]) -> None:
        """Write a metadata record now (strings as they are, other values as JSON).

        Parameters
        ----------
        name
            Record name, e.g. :data:`TRIAL_METADATA`.
        values
            Key -> value. A later record with the same name adds to (and overrides keys of)
            the earlier ones in :func:`read_metadata`.
        """
        self._writer.add_metadata(name, _metadata_strings(values))
        self.flush()

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the operating system."""
        self._writer.flush()
        self._packed.take(self._pending_indexes)
        self._chunk_messages = 0
        self._chunk_size = 0

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic [count]."""
        return {topic: s.count for topic, s in self._channels.items()}

    def _write_rosbag2_metadata(self) -> None:
        topics = [
            (
                st.topic, st.type_name, st.encoding,
                st.metadata.get("offered_qos_profiles", "[]"),
                st.metadata.get("topic_type_hash", ""), st.count,
            )
            for st in sorted(self._by_id.values(), key=lambda st: (st.topic, st.channel_id))
        ]  # fmt: skip
        text = rosbag2_metadata_yaml(self.path.name, topics, self._start_ns, self._end_ns)
        self._writer.add_metadata(ROSBAG2_METADATA, {"serialized_metadata": text})
        self.flush()

    @property
    def log_time_range(self) -> tuple[int, int] | None:
        """Earliest and latest log time written [ns] (None before the first message)."""
        return None if self._start_ns is None else (self._start_ns, self._end_ns)

    def close(self) -> None:
        """Write the last chunk, the ``rosbag2`` metadata record (as rosbag2 does when it
        closes a bag), the summary (indexes, statistics) and the footer."""
        if self.closed:
            return
        if self._rosbag2:
            self._write_rosbag2_metadata()
        self.closed = True
        self._pending_indexes[:0] = self._packed.unpack()
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class TrialRecording(McapWriter):
    """The MCAP file of one trial: an :class:`McapWriter` that starts with its metadata.

    Parameters
    ----------
    path
        File to create.
    metadata
        The trial's configuration, written at once as record ``name`` (so it survives a
        crash). Add the results with :meth:`add_metadata` before closing (same name: they
        complete the record for :func:`read_metadata`).
    name
        Metadata record name.
    **kwargs
        Chunk limits, see :class:`McapWriter`.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: Mapping[str, Any] | None = None,
        *,
        name: str = TRIAL_METADATA,
        **kwargs: int,
    ) -> None:
        super().__init__(path, **kwargs)
        self.metadata_name = name
        if metadata:
            self.add_metadata(name, metadata)

    def __enter__(self) -> TrialRecording:
        return self


# --- reading ---------------------------------------------------------------------------------


def _check_file(path: Path) -> None:
    """Raise McapFormatError unless ``path`` is a complete MCAP file of the ros2 profile."""
    if not path.is_file():
        raise McapFormatError(f"{path}: no such file")
    with open(path, "rb") as f:
        head = f.read(8)
        if head != _MAGIC:
            raise McapFormatError(f"{path}: not an MCAP file")
        f.seek(0, os.SEEK_END)
        size = f.tell()
        if size < 8 + 8 + 37:
            raise McapFormatError(f"{path}: cut short (no footer); use sftb-mcap recover")
        f.seek(-8, os.SEEK_END)
        if f.read(8) != _MAGIC:
            raise McapFormatError(f"{path}: cut short (no footer); use sftb-mcap recover")


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording, decoded."""

    topic: str
    type_name: str
    """``pkg/msg/Name``."""
    log_time_ns: int
    """Log time [ns] (the sample stamp for stamped messages)."""
    publish_time_ns: int
    """Publish time [ns]: the message's send time (DDS source timestamp, system clock) in the
    project's recordings; a file written without message info holds the receive time."""
    sequence: int
    message: Any
    """Decoded by ``mcap_ros2``: attributes named as the message fields."""


class _Unseekable(io.RawIOBase):
    """A file read as a stream (mcap's stream reader: no summary, no footer needed)."""

    def __init__(self, f) -> None:
        self._f = f

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        return self._f.readinto(buffer)


def read_messages(
    path: str | os.PathLike[str], topics: Iterable[str] | None = None, *, written: bool = False
) -> list[RecordedMessage]:
    """Decode the messages of a recording with ``mcap`` and ``mcap_ros2``.

    Parameters
    ----------
    path
        A complete MCAP file, or with ``written`` one still being written.
    topics
        Only these topics (all when None).
    written
        Read what the file holds so far, up to its last complete record (a recording whose
        writer has been flushed, :meth:`McapWriter.flush`, and is not closed yet: no summary,
        no footer), as a stream.

    Returns
    -------
    list of RecordedMessage
        In log-time order (file order among equal log times).

    Raises
    ------
    McapFormatError
        If the file is not a complete MCAP file (unless ``written``) or cannot be decoded.
    """
    from mcap.exceptions import EndOfFile
    from mcap_ros2.decoder import DecoderFactory

    path = Path(path)
    if not written:
        _check_file(path)
    wanted = None if topics is None else list(topics)
    out: list[RecordedMessage] = []
    try:
        with open(path, "rb") as f:
            stream = _Unseekable(f) if written else f
            reader = make_reader(stream, decoder_factories=[DecoderFactory()])
            # A stream: file order, sorted below (stable); one cut short raises at its end.
            cut = contextlib.suppress(EndOfFile) if written else contextlib.nullcontext()
            with cut:
                for schema, channel, message, decoded in reader.iter_decoded_messages(
                    wanted, log_time_order=not written
                ):
                    out.append(
                        RecordedMessage(
                            channel.topic,
                            schema.name if schema else "",
                            message.log_time,
                            message.publish_time,
                            message.sequence,
                            decoded,
                        )
                    )
    except (McapError, ValueError, KeyError, struct.error) as exc:
        raise McapFormatError(f"{path}: cannot decode: {exc}") from exc
    if written:
        out.sort(key=lambda m: m.log_time_ns)
    return out


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """Metadata records of a recording, merged by name in file order.

    Parameters
    ----------
    path
        A complete MCAP file.

    Returns
    -------
    dict
        Record name -> key -> string value (JSON for non-string values at writing).
    """
    path = Path(path)
    _check_file(path)
    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f:
        for record in make_reader(f).iter_metadata():
            out.setdefault(record.name, {}).update(record.metadata)
    return out


@dataclass(frozen=True)
class TopicSummary:
    """One channel of a recording."""

    topic: str
    type_name: str
    count: int
    """Messages [count]."""
    first_ns: int | None
    """Earliest log time on the topic [ns] (None without messages)."""
    last_ns: int | None
    """Latest log time on the topic [ns] (None without messages)."""
    metadata: dict[str, str]
    """Channel metadata (``offered_qos_profiles`` ...)."""
    samples: int = 0
    """Distinct samples [count]: distinct leading stamps of a stamped type (each sample
    once: equal to ``count`` when no sample was recorded twice), else ``count``."""


@dataclass(frozen=True)
class RecordingSummary:
    """What ``sftb-mcap summary`` prints."""

    path: Path
    profile: str
    library: str
    topics: list[TopicSummary]
    message_count: int
    start_ns: int
    """Earliest log time [ns]."""
    end_ns: int
    """Latest log time [ns]."""
    chunk_count: int
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def summarize(path: str | os.PathLike[str]) -> RecordingSummary:
    """Read the summary section of a complete recording.

    Parameters
    ----------
    path
        A complete MCAP file.

    Returns
    -------
    RecordingSummary

    Raises
    ------
    McapFormatError
        If the file is not a complete MCAP file with a summary.
    """
    path = Path(path)
    _check_file(path)
    ranges: dict[int, tuple[int, int]] = {}
    stamps: dict[int, set[int]] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            header = reader.get_header()
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                raise McapFormatError(f"{path}: no summary section; use sftb-mcap recover")
            for ch in summary.channels.values():
                schema = summary.schemas.get(ch.schema_id)
                if schema is not None and _text_has_leading_stamp(
                    schema.data.decode(errors="replace"), schema.name.split("/")[0]
                ):
                    stamps[ch.id] = set()
            for _, channel, message in reader.iter_messages(log_time_order=False):
                lo, hi = ranges.get(channel.id, (message.log_time, message.log_time))
                ranges[channel.id] = (min(lo, message.log_time), max(hi, message.log_time))
                if channel.id in stamps and len(message.data) >= 12:
                    stamps[channel.id].add(leading_stamp_ns(message.data))
    except (McapError, ValueError, struct.error) as exc:
        raise McapFormatError(f"{path}: unreadable: {exc}") from exc
    stats = summary.statistics
    topics = [
        TopicSummary(
            ch.topic,
            summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "",
            stats.channel_message_counts.get(ch.id, 0),
            *ranges.get(ch.id, (None, None)),
            dict(ch.metadata),
            len(stamps[ch.id]) if ch.id in stamps else stats.channel_message_counts.get(ch.id, 0),
        )
        for ch in summary.channels.values()
    ]
    return RecordingSummary(
        path=path,
        profile=header.profile,
        library=header.library,
        topics=sorted(topics, key=lambda t: t.topic),
        message_count=stats.message_count,
        start_ns=stats.message_start_time,
        end_ns=stats.message_end_time,
        chunk_count=stats.chunk_count,
        metadata=read_metadata(path),
    )


# --- recovery --------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecoveryReport:
    """Outcome of :func:`recover`."""

    messages: int
    """Messages copied to the rebuilt file [count]."""
    chunks: int
    """Intact chunks read from the source [count]."""
    last_log_time_ns: int | None
    """Latest log time recovered [ns] (None without messages)."""
    discarded_bytes: int
    """Bytes of the source after its last intact record [bytes]."""
    complete: bool
    """True when the source was a complete file (nothing was lost)."""
    reason: str
    """Why reading stopped."""
    schemas: int = 0
    """Intact schemas copied [count]."""
    channels: int = 0
    """Intact channels copied, with or without messages [count]."""
    ids_kept: bool = True
    """Whether every schema and channel kept its id (False: the source's ids had gaps)."""


def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> RecoveryReport:
    """Rebuild a recording cut short (e.g. by a crash) into a complete file.

    Every intact record of the source's data section is kept: every schema and channel
    (with its id, messages or not), the messages of every chunk whose CRC checks in order,
    the metadata records (the source's ``rosbag2`` record is replaced by the rebuilt file's
    own). Log and publish times are copied unchanged (the file's time base). Reading stops at the
    first truncated or corrupt record (in a file written by :class:`McapWriter`, the chunk
    that was being written). The result is re-chunked like a fresh recording and gets a
    :data:`RECOVERY_METADATA` record describing what was recovered.

    Parameters
    ----------
    src
        The damaged (or complete) MCAP file.
    dst
        The file to write; must differ from ``src``.

    Returns
    -------
    RecoveryReport

    Raises
    ------
    McapFormatError
        If ``src`` is not an MCAP file, or ``dst`` is ``src``.
    """
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise McapFormatError(f"{src}: no such file")
    if dst.exists() and dst.resolve() == src.resolve():
        raise McapFormatError(f"{dst}: the output must not be the input")
    size = src.stat().st_size
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    items: list[Message | Metadata] = []
    chunks = 0
    good_offset = 0
    complete = False
    reason = "end of file"
    with open(src, "rb") as f:
        if f.read(8) != _MAGIC:
            raise McapFormatError(f"{src}: not an MCAP file")
        f.seek(0)
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Chunk):
                    inner = breakup_chunk(record, validate_crc=True)
                    chunks += 1
                else:
                    inner = [record]
                for rec in inner:
                    if isinstance(rec, Schema):
                        schemas.setdefault(rec.id, rec)
                    elif isinstance(rec, Channel):
                        channels.setdefault(rec.id, rec)
                    elif isinstance(rec, (Message, Metadata)):
                        items.append(rec)
                    elif isinstance(rec, Header) and rec.profile != PROFILE:
                        raise McapFormatError(f"{src}: profile {rec.profile!r}, not ros2")
                good_offset = f.tell()
                if isinstance(record, DataEnd):
                    complete = True
                    reason = "complete file"
                    break
        except McapFormatError:
            raise
        except Exception as exc:  # any damage ends the intact part: EOF, CRC, zstd, struct
            reason = f"{type(exc).__name__} at byte {good_offset}: {exc}".rstrip(": ")
    messages = 0
    last_log: int | None = None
    kept_ids = True
    with McapWriter(dst) as out:
        # Every intact schema and channel, with its id (ids are given in order from 1: a
        # source whose ids have gaps is renumbered, and the report says so).
        schema_ids: dict[int, int] = {}
        for sid in sorted(schemas):
            schema_ids[sid] = out.copy_schema(schemas[sid])
            kept_ids &= schema_ids[sid] == sid
        channel_ids: dict[int, int] = {}
        for cid in sorted(channels):
            ch = channels[cid]
            schema = schemas.get(ch.schema_id)
            channel_ids[cid] = out.copy_channel(
                ch, schema_ids.get(ch.schema_id, 0), schema.name if schema else ""
            )
            kept_ids &= channel_ids[cid] == cid
        for rec in items:
            if isinstance(rec, Metadata):
                if rec.name != ROSBAG2_METADATA:  # the writer writes the rebuilt file's own
                    out.add_metadata(rec.name, rec.metadata)
                continue
            if rec.channel_id not in channel_ids:
                continue  # cannot happen with McapWriter files: channels precede messages
            out.write_to(
                channel_ids[rec.channel_id], rec.data, rec.log_time, rec.publish_time,
                rec.sequence,
            )  # fmt: skip
            messages += 1
            last_log = rec.log_time if last_log is None else max(last_log, rec.log_time)
        report = RecoveryReport(
            messages=messages,
            chunks=chunks,
            last_log_time_ns=last_log,
            discarded_bytes=0 if complete else size - good_offset,
            complete=complete,
            reason=reason,
            schemas=len(schemas),
            channels=len(channels),
            ids_kept=kept_ids,
        )
        out.add_metadata(
            RECOVERY_METADATA,
            {"source": str(src), **{k: v for k, v in report.__dict__.items()}},
        )
    return report
