"""MCAP recordings of the SFTB: the writer (DESIGN.md, Recording).


One file per trial (and per optimisation run), in the layout ``ros2 bag record`` writes:

- profile ``ros2``; one schema per message type, encoding ``ros2msg``, holding the full
  ``.msg`` text with every nested definition (rosbag2's convention: the top-level text,
  then for each dependency, depth first and each once, a line of 80 ``=``, a line
  ``MSG: pkg/Name`` and that definition);
- message encoding ``cdr``: the serialized bytes exactly as DDS delivered them;
- channel metadata ``offered_qos_profiles`` (the YAML rosbag2 writes) and, when known,
  ``topic_type_hash``;
- zstd chunks closed when they span :data:`~.mcap_format.CHUNK_SPAN_NS` of log time or
  hold :data:`~.mcap_format.CHUNK_BYTES` of records; every closed chunk is handed to the
  operating system at once, so a process killed mid-trial loses at most the chunk it was
  filling (< 0.1 s of log time) and :func:`~.mcap_recover.recover` rebuilds a valid file
  from the rest;
- metadata records (``sftb_trial``: the trial's configuration, then its results), string
  values (anything else JSON-encoded), and the ``rosbag2`` record rosbag2's MCAP storage
  plugin writes (the bag's metadata, :func:`~.mcap_format.rosbag2_metadata_yaml`) when the
  file opens and when it closes;
- one time base per file (the recorder's: the samples' stamps or the wall clock), message
  ``sequence`` 0 as rosbag2 writes it unless a caller gives one.

The layout's pieces (definitions, QoS, the ``rosbag2`` record) are in
:mod:`sftb_optimizer.recording.mcap_format`; reading and summaries in
:mod:`sftb_optimizer.recording.mcap_read`, recovery in
:mod:`sftb_optimizer.recording.mcap_recover`.
"""

from __future__ import annotations

import json
import os
from array import array
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, ChunkIndex, Schema
from mcap.writer import CompressionType, Writer

from sftb_optimizer.recording.mcap_format import (
    CHUNK_BYTES,
    CHUNK_SPAN_NS,
    LIBRARY,
    MESSAGE_ENCODING,
    PROFILE,
    ROSBAG2_METADATA,
    SCHEMA_ENCODING,
    TRIAL_METADATA,
    channel_metadata,
    full_type_name,
    message_definition,
    rosbag2_metadata_yaml,
)

__all__ = ["McapWriter", "TrialRecording"]

_MESSAGE_OVERHEAD = 31  # bytes of a Message record besides its data (opcode, length, fields)


def _metadata_strings(values: Mapping[str, Any]) -> dict[str, str]:
    """Strings stay as they are; other values are JSON (non-finite floats as NaN/Infinity)."""
    return {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in values.items()}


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
            Channel metadata; :func:`~.mcap_format.channel_metadata` of a default profile
            when omitted.
        definition
            ``ros2msg`` schema text; :func:`~.mcap_format.message_definition` of the type
            when omitted.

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
        """Register a schema read from another file (:func:`~.mcap_recover.recover`); returns
        its new id."""
        schema_id = self._writer.register_schema(schema.name, schema.encoding, schema.data)
        self._schemas.setdefault(schema.name, schema_id)
        return schema_id

    def copy_channel(self, channel: Channel, schema_id: int, type_name: str) -> int:
        """Register a channel read from another file (:func:`~.mcap_recover.recover`); returns
        its new id.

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
            the earlier ones in :func:`~.mcap_read.read_metadata`.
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
        complete the record for :func:`~.mcap_read.read_metadata`).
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
