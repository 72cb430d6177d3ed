"""MCAP recordings: schema text, QoS metadata, chunking, round trip through both readers,
recovery after truncation and after SIGKILL of a writing process."""

from __future__ import annotations

import mmap
import os
import random
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cdr_samples import CLOCK, FLUID, chunk_indexes, clock_cdr, fluid_cdr
from conftest import SUPPORT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.rosbag2.metadata import parse_qos

from sftb_optimizer.recording import mcap_format
from sftb_optimizer.recording.mcap_format import (
    McapFormatError,
    QosProfile,
    message_definition,
    qos_yaml,
)
from sftb_optimizer.recording.mcap_io import McapWriter, TrialRecording
from sftb_optimizer.recording.mcap_read import read_messages, read_metadata
from sftb_optimizer.recording.mcap_recover import recover

DELIM = "=" * 80


# --- schemas, stamps, QoS ----------------------------------------------------------------------


def test_schema_holds_every_nested_definition_once_in_rosbag2_layout():
    text = message_definition("sftb_msgs/msg/ControllerState")
    own = Path(os.environ["AMENT_PREFIX_PATH"].split(":")[0], "share/sftb_msgs/msg")
    assert text.startswith((own / "ControllerState.msg").read_text())
    assert f"\n{DELIM}\nMSG: std_msgs/Header\n" in text
    assert f"\n{DELIM}\nMSG: builtin_interfaces/Time\n" in text
    nested = message_definition("sftb_msgs/TrialResult")  # pkg/Name is accepted too
    for dep in ("sftb_msgs/ChirpProfile", "sftb_msgs/PIGains", "sftb_msgs/PlantParameters",
                "std_msgs/Header", "builtin_interfaces/Time"):  # fmt: skip
        assert nested.count(f"MSG: {dep}\n") == 1, dep
    assert nested.count(DELIM) == 5


def test_missing_definition_is_a_clear_error():
    with pytest.raises(McapFormatError, match="no definition of sftb_msgs/msg/NoSuchType"):
        message_definition("sftb_msgs/msg/NoSuchType")
    with pytest.raises(McapFormatError, match="expected pkg/msg/Name"):
        message_definition("NoPackage")


def test_leading_stamp_types_and_byte_orders():
    assert mcap_format.has_leading_stamp(FLUID)
    assert mcap_format.has_leading_stamp(CLOCK)
    assert mcap_format.has_leading_stamp("sftb_msgs/msg/ControllerState")  # after constants
    assert not mcap_format.has_leading_stamp("sftb_msgs/msg/ChirpProfile")
    assert mcap_format.leading_stamp_ns(clock_cdr(3_000_000_123)) == 3_000_000_123
    big = b"\x00\x00\x00\x00" + struct.pack(">iI", 2, 5)
    assert mcap_format.leading_stamp_ns(big) == 2_000_000_005


def test_qos_yaml_is_what_rosbag2_writes_and_rosbags_parses():
    latched = QosProfile(history="keep_last", depth=1, durability="transient_local")
    text = qos_yaml([QosProfile(), latched])
    assert text.startswith("- history: unknown\n  depth: 0\n  reliability: reliable\n")
    assert "  deadline:\n    sec: 9223372036\n    nsec: 854775807\n" in text
    parsed = parse_qos(text)
    assert [q.durability.name for q in parsed] == ["VOLATILE", "TRANSIENT_LOCAL"]
    assert parsed[1].depth == 1 and parsed[0].deadline.sec == 9223372036
    assert parsed[0].avoid_ros_namespace_conventions is False
    assert qos_yaml([]) == "[]"


# --- the round trip from real DDS bytes --------------------------------------------------------


# --- writing -----------------------------------------------------------------------------------


def test_chunks_close_on_log_time_span_and_on_size(tmp_path):
    path = tmp_path / "span.mcap"
    with McapWriter(path) as w:
        for k in range(20_000):  # 2 s of samples at 1e-4 s, two topics
            w.write("/sftb/load_cell", FLUID, fluid_cdr(k * 100_000, k), k * 100_000)
            w.write("/clock", CLOCK, clock_cdr(k * 100_000), k * 100_000)
        assert w.counts == {"/sftb/load_cell": 20_000, "/clock": 20_000}
    chunks = chunk_indexes(path)
    assert len(chunks) == 20  # 0.1 s of log time each
    assert all(c.message_end_time - c.message_start_time < 100_000_000 for c in chunks)
    assert all(c.compression == "zstd" for c in chunks)

    small = tmp_path / "size.mcap"
    with McapWriter(small, chunk_bytes=4096) as w:
        for k in range(1000):
            w.write("/sftb/load_cell", FLUID, fluid_cdr(k, k), k)  # all within 1 us
    sizes = [c.uncompressed_size for c in chunk_indexes(small)]
    schema = len(message_definition(FLUID))  # the first chunk also holds schema and channel
    record = len(fluid_cdr(0, 0)) + 31  # one message record [bytes]
    assert len(sizes) > 10 and max(sizes[1:]) <= 4096 + record
    assert sizes[0] <= 4096 + record + schema + 600


def test_chunk_indexes_point_at_their_chunks_and_cost_little_memory_while_writing(tmp_path):
    """The summary's chunk indexes (kept packed until close) locate every chunk and its
    message indexes; waiting for the summary they cost < 200 B a chunk (mcap's own objects
    ~750 B: a 10-minute recording grew the recorder by 4 MiB)."""
    import tracemalloc

    from mcap.records import MessageIndex
    from mcap.stream_reader import StreamReader

    path = tmp_path / "long.mcap"
    n = 3000  # chunks of 0.1 s, two topics, 10 samples each
    with McapWriter(path) as w:
        for k in range(n * 10):
            if k == 1000:
                tracemalloc.start()
                before = tracemalloc.get_traced_memory()[0]
            w.write("/sftb/load_cell", FLUID, fluid_cdr(k * 10_000_000, k), k * 10_000_000)
            w.write("/clock", CLOCK, clock_cdr(k * 10_000_000), k * 10_000_000)
        per_chunk = (tracemalloc.get_traced_memory()[0] - before) / (n - 100)
        tracemalloc.stop()
    assert per_chunk < 200, per_chunk
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) == summary.statistics.chunk_count == n
        for ci in summary.chunk_indexes:
            f.seek(ci.chunk_start_offset)
            chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
            assert (chunk.message_start_time, chunk.message_end_time) == (
                ci.message_start_time, ci.message_end_time,
            )  # fmt: skip
            assert (len(chunk.data), chunk.uncompressed_size) == (
                ci.compressed_size, ci.uncompressed_size,
            )  # fmt: skip
            assert len(ci.message_index_offsets) == 2
            for channel_id, offset in ci.message_index_offsets.items():
                f.seek(offset)
                index = next(StreamReader(f, skip_magic=True).records)
                assert isinstance(index, MessageIndex) and index.channel_id == channel_id
                assert len(index.records) == 10
        times = [m.log_time for _, _, m in reader.iter_messages(topics=["/clock"])]
    assert times == [k * 10_000_000 for k in range(n * 10)]


def test_a_stamp_from_another_clock_closes_the_chunk_instead_of_widening_it(tmp_path):
    path = tmp_path / "mixed.mcap"
    wall = 1_790_000_000_000_000_000
    with McapWriter(path) as w:
        for k in range(3000):
            w.write("/sftb/load_cell", FLUID, fluid_cdr(k * 100_000, k), k * 100_000)
            if k % 1000 == 500:
                w.write("/sftb/plant_parameters", CLOCK, clock_cdr(wall), wall)
    assert all(c.message_end_time - c.message_start_time < 100_000_000
               for c in chunk_indexes(path))  # fmt: skip
    assert len(read_messages(path)) == 3003


def test_metadata_values_and_merging(tmp_path):
    path = tmp_path / "meta.mcap"
    with TrialRecording(path, {"mode": "integrated", "gm_db": float("inf"), "n": 3}) as rec:
        rec.add_metadata("sftb_trial", {"n": 4, "ok": True})
        rec.add_metadata("other", {"a": [1, 2]})
    meta = read_metadata(path)
    assert set(meta.pop("rosbag2")) == {"serialized_metadata"}
    assert meta == {
        "sftb_trial": {"mode": "integrated", "gm_db": "Infinity", "n": "4", "ok": "true"},
        "other": {"a": "[1, 2]"},
    }


def test_a_topic_keeps_its_type(tmp_path):
    with McapWriter(tmp_path / "t.mcap") as w:
        w.write("/clock", CLOCK, clock_cdr(0), 0)
        with pytest.raises(ValueError, match="recorded as rosgraph_msgs/msg/Clock"):
            w.add_channel("/clock", FLUID)
    with pytest.raises(ValueError, match="must be > 0"):
        McapWriter(tmp_path / "u.mcap", chunk_span_ns=0)


def test_reading_a_file_cut_short_points_to_recover(tmp_path):
    path = tmp_path / "cut.mcap"
    with McapWriter(path) as w:
        w.write("/clock", CLOCK, clock_cdr(0), 0)
    data = path.read_bytes()
    path.write_bytes(data[:-20])
    with pytest.raises(McapFormatError, match=r"cut short .*sftb-mcap recover"):
        read_messages(path)
    (tmp_path / "x.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(McapFormatError, match="not an MCAP file"):
        read_metadata(tmp_path / "x.mcap")


# --- recovery ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def complete_file(tmp_path_factory) -> tuple[Path, int]:
    path = tmp_path_factory.mktemp("rec") / "complete.mcap"
    with TrialRecording(path, {"trial_id": "t"}, chunk_span_ns=10_000_000) as rec:
        for k in range(5000):  # 0.5 s at 1e-4 s: 50 chunks of 10 ms
            rec.write("/sftb/load_cell", FLUID, fluid_cdr(k * 100_000, k), k * 100_000)
        rec.add_metadata("sftb_trial", {"iae": 1.0})
    return path, 5000


def test_recovering_a_complete_file_keeps_everything(complete_file, tmp_path):
    path, n = complete_file
    report = recover(path, tmp_path / "copy.mcap")
    assert report.complete and report.messages == n and report.discarded_bytes == 0
    assert [m.message.fluid_pressure for m in read_messages(tmp_path / "copy.mcap")] == list(
        map(float, range(n))
    )
    meta = read_metadata(tmp_path / "copy.mcap")
    assert meta["sftb_trial"] == {"trial_id": "t", "iae": "1.0"}
    assert meta["sftb_recovery"]["complete"] == "true"


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(cut=st.floats(0.0, 1.0))
def test_a_file_cut_anywhere_recovers_to_a_valid_prefix(complete_file, tmp_path, cut):
    path, _ = complete_file
    data = path.read_bytes()
    size = int(8 + cut * (len(data) - 8))
    src = tmp_path / f"cut{size}.mcap"
    src.write_bytes(data[:size])
    out = tmp_path / f"out{size}.mcap"
    report = recover(src, out)
    values = [m.message.fluid_pressure for m in read_messages(out)]
    assert values == list(map(float, range(len(values))))  # a prefix, in order
    assert report.messages == len(values)
    with AnyReader([out]) as reader:
        assert reader.message_count == len(values)
    # Everything before the last intact chunk boundary is there: at most one chunk lost.
    chunks = chunk_indexes(path)
    whole = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= size]
    kept = sum(round((c.message_end_time - c.message_start_time) / 100_000) + 1 for c in whole)
    assert len(values) >= kept


def test_recover_refuses_bad_input(tmp_path, complete_file):
    path, _ = complete_file
    with pytest.raises(McapFormatError, match="must not be the input"):
        recover(path, path)
    (tmp_path / "x.mcap").write_bytes(b"garbage!" * 4)
    with pytest.raises(McapFormatError, match="not an MCAP file"):
        recover(tmp_path / "x.mcap", tmp_path / "y.mcap")
    with pytest.raises(McapFormatError, match="no such file"):
        recover(tmp_path / "missing.mcap", tmp_path / "y.mcap")


WRITER = """
import mmap, struct, sys, time
from sftb_optimizer.recording.mcap_io import TrialRecording
sys.path.insert(0, {support!r})
from cdr_samples import CLOCK, FLUID, clock_cdr, fluid_cdr
counter = open({counter!r}, "r+b")
shared = mmap.mmap(counter.fileno(), 8)
rec = TrialRecording({out!r}, {{"trial_id": "crash"}})
k = 0
print("writing", flush=True)
while True:
    stamp = k * 100_000  # a lockstep sample every 1e-4 s of log time
    rec.write("/sftb/load_cell", FLUID, fluid_cdr(stamp, k), stamp)
    rec.write("/clock", CLOCK, clock_cdr(stamp), stamp)
    shared[:8] = struct.pack("<q", k)  # sample k is written completely
    k += 1
    if k % 100 == 0:
        time.sleep(0.01)  # at most 10k samples/s: about the lockstep loop's pace
"""


def kill_writer_and_recover(tmp_path: Path, run: int, after_s: float) -> tuple[int, int]:
    """SIGKILL a writing process after ``after_s``; return (last written, last recovered)."""
    counter = tmp_path / f"counter{run}"
    counter.write_bytes(struct.pack("<q", -1))
    out = tmp_path / f"crash{run}.mcap"
    script = WRITER.format(support=str(SUPPORT), counter=str(counter), out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "writing"
        time.sleep(after_s)
        with open(counter, "r+b") as f, mmap.mmap(f.fileno(), 8) as shared:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            last_written = struct.unpack("<q", shared[:8])[0]
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        proc.stdout.close()
    fixed = tmp_path / f"fixed{run}.mcap"
    done = subprocess.run(["sftb-mcap", "recover", str(out), str(fixed)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr
    samples = [m.message.fluid_pressure for m in read_messages(fixed, ["/sftb/load_cell"])]
    assert samples == list(map(float, range(len(samples))))
    clocks = read_messages(fixed, ["/clock"])
    assert [c.log_time_ns for c in clocks] == [k * 100_000 for k in range(len(clocks))]
    with AnyReader([fixed]) as reader:
        assert reader.message_count == len(samples) + len(clocks)
    assert read_metadata(fixed)["sftb_trial"] == {"trial_id": "crash"}
    return last_written, len(samples) - 1


@pytest.mark.slow
def test_sigkill_mid_write_loses_at_most_the_last_tenth_of_a_second(tmp_path):
    rng = random.Random(11)
    for run in range(3):
        last_written, last_recovered = kill_writer_and_recover(tmp_path, run, rng.uniform(0.5, 1.5))
        assert last_written > 2000  # well past the first chunks
        assert last_recovered <= last_written + 1  # +1: killed between write and counter
        # Samples are 1e-4 s apart: everything logged 0.1 s or more before the last written
        # sample is there (the open chunk spans < 0.1 s: at most 1000 samples).
        assert last_written - last_recovered <= 1000, (run, last_written, last_recovered)


# --- rosbag2 conventions -------------------------------------------------------------------


def test_the_rosbag2_metadata_record_is_the_one_rosbag2_writes(tmp_path):
    """The ``rosbag2`` record (serialized BagMetadata, version 9) holds what rosbags' own
    rosbag2 writer (version 9, MCAP storage) puts there for the same topics and messages, in
    the key order of Jazzy's encoder; and rosbag2's first record (at open) comes first."""
    import yaml
    from recording_checks import BAG_METADATA_KEYS
    from rosbags.rosbag2 import StoragePlugin, Writer

    latched = QosProfile(history="keep_last", depth=1, durability="transient_local")
    ours = tmp_path / "ours.mcap"
    with McapWriter(ours) as w:
        w.add_channel(
            "/sftb/load_cell", FLUID, mcap_format.channel_metadata([QosProfile()], "RIHS01_a")
        )
        w.add_channel("/sftb/gains", "sftb_msgs/msg/PIGains",
                      mcap_format.channel_metadata([latched], "RIHS01_b"))  # fmt: skip
        for k in range(5):
            w.write("/sftb/load_cell", FLUID, fluid_cdr(k * 100_000, k), k * 100_000 + 7)
    theirs_dir = tmp_path / "theirs"
    writer = Writer(theirs_dir, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {
        topic: writer.add_connection(topic, kind, msgdef=message_definition(kind), rihs01=hsh,
                                     offered_qos_profiles=parse_qos(qos_yaml([q])))
        for topic, kind, hsh, q in (("/sftb/load_cell", FLUID, "RIHS01_a", QosProfile()),
                                    ("/sftb/gains", "sftb_msgs/msg/PIGains", "RIHS01_b", latched))
    }  # fmt: skip
    for k in range(5):
        writer.write(conns["/sftb/load_cell"], k * 100_000 + 7, fluid_cdr(k * 100_000, k))
    writer.close()
    (theirs,) = theirs_dir.glob("*.mcap")

    def records(path: Path) -> list[dict]:
        with open(path, "rb") as f:
            return [yaml.safe_load(m.metadata["serialized_metadata"])
                    for m in make_reader(f).iter_metadata() if m.name == "rosbag2"]  # fmt: skip

    first, last = records(ours)
    (want,) = records(theirs)
    assert list(last) == BAG_METADATA_KEYS
    for meta in (last, want):
        meta["ros_distro"] = "-"
        meta["relative_file_paths"] = ["-"]
        meta["files"][0]["path"] = "-"
        meta["topics_with_message_count"].sort(key=lambda t: t["topic_metadata"]["name"])
    assert last == want
    # At open: nothing yet, starting_time the largest time point (rosbag2's init_metadata).
    assert first["message_count"] == 0 and first["topics_with_message_count"] == []
    assert first["starting_time"]["nanoseconds_since_epoch"] == 2**63 - 1
