"""Recover an SFTB MCAP recording cut short (e.g. by a crash) into a complete file."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Chunk, DataEnd, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from sftb_optimizer.recording.mcap_format import (
    MAGIC,
    PROFILE,
    RECOVERY_METADATA,
    ROSBAG2_METADATA,
    McapFormatError,
)
from sftb_optimizer.recording.mcap_io import McapWriter

__all__ = ["RecoveryReport", "recover"]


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
        if f.read(8) != MAGIC:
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
