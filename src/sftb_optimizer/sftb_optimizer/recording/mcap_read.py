"""Read and summarise the SFTB's MCAP recordings.

Files open with the ``mcap`` reader and ``mcap_ros2.decoder.DecoderFactory``
(:func:`read_messages`), with ``rosbags`` (``rosbags.rosbag2.Reader(path)`` or
``rosbags.highlevel.AnyReader([path])`` on the ``.mcap`` file itself: no bag directory or
``metadata.yaml`` is needed) and with Foxglove; this module does not import rclpy.
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader

from sftb_optimizer.recording.mcap_format import (
    MAGIC,
    McapFormatError,
    leading_stamp_ns,
    text_has_leading_stamp,
)

__all__ = [
    "RecordedMessage",
    "RecordingSummary",
    "TopicSummary",
    "check_file",
    "read_messages",
    "read_metadata",
    "summarize",
]


def check_file(path: Path) -> None:
    """Raise McapFormatError unless ``path`` is a complete MCAP file of the ros2 profile."""
    if not path.is_file():
        raise McapFormatError(f"{path}: no such file")
    with open(path, "rb") as f:
        head = f.read(8)
        if head != MAGIC:
            raise McapFormatError(f"{path}: not an MCAP file")
        f.seek(0, os.SEEK_END)
        size = f.tell()
        if size < 8 + 8 + 37:
            raise McapFormatError(f"{path}: cut short (no footer); use sftb-mcap recover")
        f.seek(-8, os.SEEK_END)
        if f.read(8) != MAGIC:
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
        writer has been flushed, :meth:`~.mcap_io.McapWriter.flush`, and is not closed yet: no
        summary, no footer), as a stream.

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
        check_file(path)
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
    check_file(path)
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
    check_file(path)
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
                if schema is not None and text_has_leading_stamp(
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
