"""``sftb-mcap``: summary, recover, record (against the real twin and controller), bad input."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from recording_checks import check_recording
from rosbags.highlevel import AnyReader
from test_mcap_io import CLOCK, FLUID, chunk_indexes, clock_cdr, fluid_cdr

from sftb_optimizer.mcap_cli import main
from sftb_optimizer.mcap_io import TrialRecording, read_messages, read_metadata, summarize

PERIOD_NS = 100_000  # the loop's period, 1e-4 s
LOOP_TOPICS = ("/clock", "/sftb/load_cell", "/sftb/command", "/sftb/controller_state")


@pytest.fixture
def trial_file(tmp_path) -> Path:
    path = tmp_path / "trial.mcap"
    with TrialRecording(path, {"trial_id": "cli", "kp": 1e-7}) as rec:
        for k in range(3000):  # 0.3 s of samples
            rec.write("/sftb/load_cell", FLUID, fluid_cdr(k * 100_000, k), k * 100_000)
            rec.write("/clock", CLOCK, clock_cdr(k * 100_000), k * 100_000)
        rec.add_metadata("sftb_trial", {"iae": 1418.5})
    return path


def run(*args: str) -> tuple[int, str, str]:
    done = subprocess.run(["sftb-mcap", *args], capture_output=True, text=True, timeout=120)
    return done.returncode, done.stdout, done.stderr


def test_summary_lists_topics_counts_time_range_and_metadata(trial_file, capsys):
    assert main(["summary", str(trial_file)]) == 0
    out = capsys.readouterr().out
    assert "profile ros2" in out and "messages: 6000 in 3 chunks" in out
    assert "log time: 0 .. 299900000 ns (span 299900000 ns = 0.299900000 s" in out
    assert (
        "/sftb/load_cell  sensor_msgs/msg/FluidPressure       3000       3000  0 .. 299900000"
        in out
    )
    assert (
        "/clock           rosgraph_msgs/msg/Clock             3000       3000  0 .. 299900000"
        in out
    )
    assert "metadata rosbag2: rosbag2 bag metadata, version 9" in out
    assert "metadata sftb_trial:" in out
    assert "  trial_id = cli" in out and "  kp = 1e-07" in out and "  iae = 1418.5" in out


def test_summary_tells_messages_from_samples(tmp_path, capsys):
    """A sample recorded twice (a file from before each-sample-once, or another writer) shows
    as one more message than samples."""
    path = tmp_path / "twice.mcap"
    with TrialRecording(path) as rec:
        for k in (0, 1, 1, 2):
            rec.write("/sftb/load_cell", FLUID, fluid_cdr(k * PERIOD_NS, k), k * PERIOD_NS)
    assert main(["summary", str(path)]) == 0
    out = capsys.readouterr().out
    assert (
        "/sftb/load_cell  sensor_msgs/msg/FluidPressure          4          3  0 .. 200000" in out
    )


def test_recover_rebuilds_a_file_cut_short(trial_file, tmp_path):
    cut = tmp_path / "cut.mcap"
    last = chunk_indexes(trial_file)[-1]
    cut.write_bytes(trial_file.read_bytes()[: last.chunk_start_offset + last.chunk_length // 2])
    fixed = tmp_path / "fixed.mcap"
    code, out, err = run("recover", str(cut), str(fixed))
    assert code == 0, err
    assert (
        "recovered 4000 messages, 2 schemas and 2 channels (ids kept) from 2 intact chunks" in out
    )
    assert "cut short" in out and out.rstrip().endswith("last log time 199900000 ns")
    assert len(read_messages(fixed)) == 4000
    check_recording(fixed, (0, 1999 * 100_000), {"/sftb/load_cell": 2000, "/clock": 2000})
    with AnyReader([fixed]) as reader:
        assert reader.message_count == 4000
    meta = read_metadata(fixed)
    assert meta["sftb_trial"]["trial_id"] == "cli"
    assert meta["sftb_recovery"]["complete"] == "false"
    code, out, _ = run("summary", str(fixed))
    assert code == 0 and "metadata sftb_recovery:" in out


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        ([], "the following arguments are required: command"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
        (["summary", "{tmp}/missing.mcap"], "missing.mcap: no such file"),
        (["summary", "{tmp}/junk.mcap"], "junk.mcap: not an MCAP file"),
        (["summary", "{tmp}/cut.mcap"], "cut short (no footer); use sftb-mcap recover"),
        (["recover", "{tmp}/junk.mcap", "{tmp}/o.mcap"], "junk.mcap: not an MCAP file"),
        (["recover", "{tmp}/cut.mcap", "{tmp}/cut.mcap"], "the output must not be the input"),
        (["recover", "{tmp}/cut.mcap", "{tmp}/no/such/dir/o.mcap"], "No such file or directory"),
        (["record", "--out", "{tmp}/r.mcap", "--duration", "0"], "--duration 0: must be > 0"),
        (["record", "--out", "{tmp}/r.mcap", "--namespace", "sftb"], "must start with '/'"),
        (["record", "--out", "{tmp}/no/r.mcap"], "does not exist"),
        (["record", "--duration", "1"], "the following arguments are required: --out"),
        (["record", "--out", "{tmp}/r.mcap", "--duration", "x"], "invalid float value: 'x'"),
        (["record", "--out", "{tmp}/r.mcap", "--time-base", "sim"], "invalid choice: 'sim'"),
        (["play", "{tmp}/cut.mcap"], "cut short (no footer); use sftb-mcap recover"),
        (["play", "{tmp}/junk.mcap", "--rate", "0"], "--rate 0: must be > 0"),
        (["export", "{tmp}/junk.mcap"], "junk.mcap: not an MCAP file"),
        (["export", "{tmp}/ok.mcap", "--format", "xls"], "invalid choice: 'xls'"),
        (["export", "{tmp}/ok.mcap", "--topics", "/nope"], "no topic /nope (it has /clock, /sftb"),
    ],
)
def test_bad_input_exits_2_with_one_line(trial_file, tmp_path, capsys, args, reason):
    (tmp_path / "junk.mcap").write_bytes(b"this is not mcap data")
    (tmp_path / "cut.mcap").write_bytes(trial_file.read_bytes()[:-100])
    (tmp_path / "ok.mcap").write_bytes(trial_file.read_bytes())
    args = [a.format(tmp=tmp_path) for a in args]
    assert main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sftb-mcap: error: "), captured.err
    assert reason in lines[0]
    assert captured.out == ""


def test_the_installed_entry_point_reports_bad_input(tmp_path):
    code, out, err = run("summary", str(tmp_path / "nothing.mcap"))
    assert code == 2 and out == "" and err.strip().endswith("nothing.mcap: no such file")


def start_loop(procs):
    procs.start("sftb-twin", "--ros-args", "-p", "seed:=3")
    procs.start("sftb-controller", "--ros-args", "-p", "kp:=7e-8", "-p", "ki:=7e-7")


def check_loop_recording(path: Path) -> dict[str, int]:
    """The loop's topics are there, logged at their sample stamps, every sample accounted for.

    Lockstep stamps are consecutive, so from a topic's first recorded sample on, a missing
    stamp is a lost message, and the recorder must have reported losses on that topic (on
    this 2-core machine a burst is lost now and then when other processes load it: the
    loop's publishers keep only 100 samples, about 30 ms, for a reliable reader to repair a
    dropped packet; DDS may report a few less than it lost).
    """
    check_recording(path)  # rosbags decodes every message, each sample once, rosbag2 record
    topics = {t.topic: t.count for t in summarize(path).topics}
    assert {"/clock", "/sftb/load_cell", "/sftb/command", "/sftb/controller_state",
            "/sftb/plant_parameters"} <= set(topics)  # fmt: skip
    meta = read_metadata(path)["sftb_recording"]
    lost = json.loads(meta["lost"])
    for topic in LOOP_TOPICS:
        samples = set()
        for m in read_messages(path, [topic]):
            stamp = m.message.clock if topic == "/clock" else m.message.header.stamp
            assert m.log_time_ns == stamp.sec * 1_000_000_000 + stamp.nanosec
            samples.add(m.log_time_ns // PERIOD_NS)
        assert len(samples) > 100, topic
        missing = max(samples) - min(samples) + 1 - len(samples)
        assert missing == 0 or lost[topic] > 0, (topic, missing)  # a loss is reported
    assert meta["namespace"] == "/sftb" and meta["command"] == "sftb-mcap record"
    assert json.loads(meta["counts"]) == topics
    return topics


def start_loop_and_wait(procs, ros_node) -> None:
    """Start the twin and the controller and wait until the loop runs (it free-runs)."""
    from conftest import spin_until
    from rosgraph_msgs.msg import Clock

    start_loop(procs)
    ticks: list = []
    sub = ros_node.create_subscription(Clock, "/clock", ticks.append, 10)
    spin_until(ros_node, lambda: len(ticks) > 50, what="the loop running")
    ros_node.destroy_subscription(sub)  # not a reader the twin waits on from now on


def read_until_subscribed(proc, topics, timeout_s: float = 30.0) -> list[str]:
    """Lines of ``sftb-mcap record`` up to the ones saying every topic is subscribed."""
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(
        target=lambda: [lines.put(x.rstrip()) for x in proc.stdout], daemon=True
    ).start()
    seen, missing = [], set(topics)
    deadline = time.monotonic() + timeout_s
    while missing:
        try:
            line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            pytest.fail(f"sftb-mcap record did not subscribe to {sorted(missing)}: {seen}")
        seen.append(line)
        missing -= {t for t in topics if line.startswith(f"subscribed to {t} (")}
    proc.lines = lines  # the rest, for the caller
    return seen


@pytest.mark.ros
def test_record_for_a_duration(procs, ros_node, tmp_path):
    start_loop_and_wait(procs, ros_node)
    out = tmp_path / "loop.mcap"
    rec = procs.start("sftb-mcap", "record", "--namespace", "/sftb", "--out", str(out),
                      "--duration", "6")  # fmt: skip
    lines = read_until_subscribed(rec, LOOP_TOPICS)
    assert lines[0] == f"recording /sftb and /clock to {out}"
    assert "subscribed to /sftb/load_cell (sensor_msgs/msg/FluidPressure)" in lines
    assert rec.wait(timeout=60) == 0
    time.sleep(0.2)  # the reader thread's last lines
    last = list(rec.lines.queue)[-1]
    topics = check_loop_recording(out)
    lost = sum(json.loads(read_metadata(out)["sftb_recording"]["lost"]).values())
    assert last == (f"recorded {sum(topics.values())} messages on {len(topics)} topics to "
                    f"{out} ({lost} lost)")  # fmt: skip


@pytest.mark.ros
def test_record_stops_cleanly_on_sigint(procs, ros_node, tmp_path):
    start_loop_and_wait(procs, ros_node)
    out = tmp_path / "loop.mcap"
    rec = procs.start("sftb-mcap", "record", "--out", str(out))
    read_until_subscribed(rec, (*LOOP_TOPICS, "/sftb/plant_parameters"))
    time.sleep(2.0)
    os.kill(rec.pid, signal.SIGINT)
    assert rec.wait(timeout=30) == 0
    check_loop_recording(out)


#: How long a stopped recorder may take to get back the samples it missed [s]. With Fast DDS's
#: default heartbeat (3 s) the rest came 6 s after the last publish, measured three times;
#: with the project's profile (every 20 ms) 0.55-0.59 s, most of it the recorder's own work.
RECOVERY_S = 2.0


@pytest.mark.ros
def test_a_recorder_stopped_behind_a_burst_records_every_sample(procs, ros_node, tmp_path):
    """A reader that misses samples (its shared-memory port overflows while it is stopped)
    gets them again from the writer's history within a heartbeat period of the profile."""
    from conftest import spin_until
    from sensor_msgs.msg import FluidPressure

    from sftb_sim.rosutil import sample_writer_qos

    topic, n = "/burst/load_cell", 3000
    pub = ros_node.create_publisher(FluidPressure, topic, sample_writer_qos(False))
    out = tmp_path / "burst.mcap"
    rec = procs.start("sftb-mcap", "record", "--namespace", "/burst", "--out", str(out))
    read_until_subscribed(rec, [topic])
    spin_until(ros_node, lambda: pub.get_subscription_count() > 0, 30, "the recorder's match")
    os.kill(rec.pid, signal.SIGSTOP)  # idle: its receive thread waits, holding no lock
    try:
        msg = FluidPressure()
        for k in range(n):  # 3000 samples > the 512 its port holds
            msg.header.stamp.nanosec = k * PERIOD_NS
            pub.publish(msg)
    finally:
        os.kill(rec.pid, signal.SIGCONT)
    time.sleep(RECOVERY_S)
    os.kill(rec.pid, signal.SIGINT)
    assert rec.wait(timeout=30) == 0
    stamps = sorted(m.log_time_ns for m in read_messages(out, [topic]))
    assert stamps == [k * PERIOD_NS for k in range(n)], f"{len(stamps)} of {n} recorded"


@pytest.mark.ros
def test_record_gives_each_message_its_send_time_as_publish_time(procs, ros_node, tmp_path):
    """As rosbag2's MCAP storage: publish_time = the DDS source timestamp (the sender's clock
    when it published), log_time = the receive time (``--time-base wall``). The oracle is a
    subscriber of the test's own whose callback takes the message info, served by a
    SingleThreadedExecutor (conftest.spin_until); read back with mcap's own reader."""
    from conftest import spin_until
    from mcap.reader import make_reader
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import FluidPressure

    topic, n = "/sent/load_cell", 200
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    sent: dict[bytes, set[int]] = {}

    def on_message(data: bytes, info) -> None:
        sent.setdefault(data, set()).add(info["source_timestamp"])

    watch = ros_node.create_subscription(FluidPressure, topic, on_message, qos, raw=True)
    pub = ros_node.create_publisher(FluidPressure, topic, qos)
    out = tmp_path / "sent.mcap"
    rec = procs.start("sftb-mcap", "record", "--namespace", "/sent", "--out", str(out),
                      "--time-base", "wall")  # fmt: skip
    read_until_subscribed(rec, [topic])
    spin_until(ros_node, lambda: pub.get_subscription_count() == 2, 30, "both subscribers")
    msg = FluidPressure()
    for k in range(n):
        msg.header.stamp.nanosec = k * PERIOD_NS
        msg.fluid_pressure = float(k)
        pub.publish(msg)
        time.sleep(0.001)  # distinct send times
    spin_until(ros_node, lambda: sum(map(len, sent.values())) == n, 30, "the test's copies")
    time.sleep(1.0)  # the recorder's copies
    os.kill(rec.pid, signal.SIGINT)
    assert rec.wait(timeout=30) == 0
    ros_node.destroy_subscription(watch)
    with open(out, "rb") as f:
        recorded = [m for _, _, m in make_reader(f).iter_messages(topics=[topic])]
    assert len(recorded) == n
    for m in recorded:
        assert m.publish_time in sent[m.data]
        assert m.publish_time < m.log_time  # sent before received, on the same system clock
