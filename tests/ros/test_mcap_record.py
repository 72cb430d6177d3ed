"""``sftb-mcap record`` against the real twin and controller: every sample, clean stops."""

from __future__ import annotations

import json
import os
import queue
import signal
import threading
import time
from pathlib import Path

import pytest
from recording_checks import check_recording

from sftb_optimizer.recording.mcap_read import read_messages, read_metadata, summarize

PERIOD_NS = 100_000  # the loop's period, 1e-4 s
LOOP_TOPICS = ("/clock", "/sftb/load_cell", "/sftb/command", "/sftb/controller_state")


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


def start_loop_and_wait(twin_loop, ros_node) -> None:
    """Start the twin and the controller and wait until the loop runs (it free-runs)."""
    from conftest import spin_until
    from rosgraph_msgs.msg import Clock

    twin_loop(twin=("-p", "seed:=3"))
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


def test_record_for_a_duration(procs, ros_node, twin_loop, tmp_path):
    start_loop_and_wait(twin_loop, ros_node)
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


def test_record_stops_cleanly_on_sigint(procs, ros_node, twin_loop, tmp_path):
    start_loop_and_wait(twin_loop, ros_node)
    out = tmp_path / "loop.mcap"
    rec = procs.start("sftb-mcap", "record", "--out", str(out))
    read_until_subscribed(rec, (*LOOP_TOPICS, "/sftb/plant_parameters"))
    time.sleep(2.0)
    os.kill(rec.pid, signal.SIGINT)
    assert rec.wait(timeout=30) == 0
    check_loop_recording(out)


RECOVERY_S = 2.0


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
