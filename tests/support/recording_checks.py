"""Checks every kind of MCAP file the project writes must pass, with rosbags (an independent
reader): it opens, every message decodes, one time base (the span is the trial's), each
sample once, the rosbag2 metadata record as rosbag2 writes it."""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path

import yaml
from rosbags.highlevel import AnyReader

#: Top-level keys of rosbag2's serialized BagMetadata, in the order Jazzy's
#: convert<BagMetadata>::encode inserts them (rosbag2_storage/yaml.hpp, jazzy branch).
BAG_METADATA_KEYS = [
    "version", "storage_identifier", "duration", "starting_time", "message_count",
    "topics_with_message_count", "compression_format", "compression_mode",
    "relative_file_paths", "files", "custom_data", "ros_distro",
]  # fmt: skip


#: The loop's sample topics (by last name part), whose stamps are the loop's time.
SAMPLE_NAMES = ("load_cell", "command", "controller_state", "clock")


def is_sample_topic(topic: str) -> bool:
    return topic.rsplit("/", 1)[-1] in SAMPLE_NAMES


def stamp_of(msg) -> int | None:
    """A decoded message's leading stamp [ns], or None without one."""
    stamp = getattr(msg, "clock", None) or getattr(getattr(msg, "header", None), "stamp", None)
    return None if stamp is None else stamp.sec * 1_000_000_000 + stamp.nanosec


def read_all(path: Path) -> dict[str, list[tuple[int, object]]]:
    """Every message, decoded by rosbags: topic -> [(log time [ns], message)]."""
    out: dict[str, list] = defaultdict(list)
    with AnyReader([Path(path)]) as reader:
        for conn, log_ns, raw in reader.messages():
            out[conn.topic].append((log_ns, reader.deserialize(raw, conn.msgtype)))
        assert reader.message_count == sum(len(v) for v in out.values())
    return dict(out)


def check_recording(
    path: Path,
    span_ns: tuple[int, int] | None = None,
    samples: dict[str, int] | None = None,
    stamp_base: bool = True,
) -> dict[str, list[tuple[int, object]]]:
    """The checks above; ``span_ns`` the trial's first and last stamp, ``samples`` the
    expected message count per topic (each sample once). Returns :func:`read_all`."""
    from mcap.reader import make_reader

    messages = read_all(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        records = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
    assert records, "no rosbag2 metadata record"
    meta = yaml.safe_load(records[-1].metadata["serialized_metadata"])
    assert list(meta) == BAG_METADATA_KEYS
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["message_count"] == stats.message_count
    counts = {t["topic_metadata"]["name"]: t["message_count"]
              for t in meta["topics_with_message_count"]}  # fmt: skip
    assert counts == {t: len(v) for t, v in messages.items()} | {
        t: 0 for t in counts if t not in messages
    }
    if stats.message_count:
        assert meta["starting_time"]["nanoseconds_since_epoch"] == stats.message_start_time
        assert meta["duration"]["nanoseconds"] == stats.message_end_time - stats.message_start_time
    if span_ns is not None:
        assert (stats.message_start_time, stats.message_end_time) == span_ns
    with open(path, "rb") as f:
        raw: dict[str, list[bytes]] = defaultdict(list)
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            raw[channel.topic].append(message.data)
    distinct = {}
    for topic, items in messages.items():
        if not is_sample_topic(topic):
            continue
        stamps = [stamp_of(m) for _, m in items]
        if stamp_base:
            assert all(log == s for (log, _), s in zip(items, stamps, strict=True)), topic
        # Each sample once: no message twice (a retransmission); another message at a
        # sample's stamp (the controller's safe answer to a silent twin) is not a sample.
        again = [n for n in Counter(raw[topic]).values() if n > 1]
        assert not again, (topic, len(again))
        distinct[topic] = len(set(stamps))
    if samples is not None:
        assert {t: distinct.get(t, len(messages.get(t, []))) for t in samples} == samples
    return messages
