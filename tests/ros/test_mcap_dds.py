"""The recorder's writer against DDS: bytes taken from rclpy read back identically in
mcap-ros2-support and rosbags."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader as RosbagsReader

from sftb_optimizer.recording import mcap_format
from sftb_optimizer.recording.mcap_io import TrialRecording
from sftb_optimizer.recording.mcap_read import read_messages, read_metadata
from sftb_sim.rosutil import message_to_dict

pytestmark = pytest.mark.sim_time


def sample_messages():
    """(topic, message) pairs of several types, nested and with empty and filled arrays."""
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import (
        ActuatorCommand,
        ChirpProfile,
        ControllerState,
        OptimizationResult,
        TrialResult,
    )

    out = []
    for k in range(3):
        stamp = dict(sec=1, nanosec=k * 100_000)
        fp = FluidPressure(fluid_pressure=5e4 + k, variance=2.5)
        fp.header.stamp.sec, fp.header.stamp.nanosec = stamp["sec"], stamp["nanosec"]
        fp.header.frame_id = "load_cell"
        cmd = ActuatorCommand(command_v=0.1 * k, unsaturated_v=0.2 * k, saturated=k == 2)
        cmd.header.stamp = fp.header.stamp
        state = ControllerState(reference_pa=1.0, measurement_pa=2.0 + k, error_pa=-1.0 - k,
                                kp=1e-7, ki=1e-6, period_s=1e-4, deadline_misses=k,
                                fault_code=k, fault_text=f"fault {k}" if k else "")  # fmt: skip
        state.header.stamp = fp.header.stamp
        clock = Clock()
        clock.clock = fp.header.stamp
        out += [("/sftb/load_cell", fp), ("/sftb/command", cmd),
                ("/sftb/controller_state", state), ("/clock", clock)]  # fmt: skip
    empty = TrialResult(trial_id="empty arrays", iae=1418.0, samples=10001, status="ok")
    empty.header.stamp.sec = 2
    filled = TrialResult(trial_id="filled", mcap_path="/tmp/x.mcap")
    filled.header.stamp.sec = 3
    filled.profile.kind = "custom"
    filled.profile.custom_time = [0.0, 0.5, 1.0]
    filled.profile.custom_frequency = [1.0, 25.0, 50.0]
    filled.gains.kp, filled.gains.source = 1.4e-6, "nominal"
    filled.parameters.model, filled.parameters.m1 = "sftb", 1.25
    profile = ChirpProfile(kind="linear", f0=1.0, f1=50.0)  # ends with two empty arrays
    result = OptimizationResult(mode="integrated", sensitivity_names=["k0", "ks"],
                                sensitivity_values=[0.5, 1e-6], binding=[])  # fmt: skip
    result.header.stamp.sec = 4
    return [*out, ("/sftb/trial_result", empty), ("/sftb/trial_result", filled),
            ("/sftb/profile", profile), ("/sftb/optimization_result", result)]  # fmt: skip


def raw_from_dds(node, pairs):
    """Publish each message and take it back through a raw=True subscription (real CDR)."""
    from conftest import spin_until
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    got: dict[str, list[bytes]] = {}
    pubs = {}
    for topic, msg in pairs:
        if topic not in pubs:
            got[topic] = []
            node.create_subscription(type(msg), topic, got[topic].append, qos, raw=True)
            pubs[topic] = node.create_publisher(type(msg), topic, qos)
    spin_until(node, lambda: all(p.get_subscription_count() for p in pubs.values()),
               what="raw subscriptions matched")  # fmt: skip
    for topic, msg in pairs:
        pubs[topic].publish(msg)
    want = {t: sum(1 for tt, _ in pairs if tt == t) for t in pubs}
    spin_until(node, lambda: all(len(got[t]) == n for t, n in want.items()), what="raw echoes")
    return got


def plain(decoded, template):
    """A decoded message (mcap_ros2 or rosbags) as plain data, guided by the ROS message."""
    if hasattr(template, "get_fields_and_field_types"):
        return {n: plain(getattr(decoded, n), getattr(template, n))
                for n in template.get_fields_and_field_types()}  # fmt: skip
    if isinstance(decoded, (list, tuple, np.ndarray)):
        return [plain(v, None) for v in decoded]
    if isinstance(decoded, np.generic):
        return decoded.item()
    return decoded


def test_round_trip_of_dds_bytes_reads_identically_in_mcap_ros2_and_rosbags(ros_node, tmp_path):
    pairs = sample_messages()
    raw = raw_from_dds(ros_node, pairs)
    path = tmp_path / "trial.mcap"
    config = {"trial_id": "rt", "kp": 1e-7, "profile": {"f0": 1.0, "f1": 50.0}}
    types = {t: type(m) for t, m in pairs}
    with TrialRecording(path, config) as rec:
        for topic, chunks in raw.items():
            name = f"{types[topic].__module__.split('.')[0]}/msg/{types[topic].__name__}"
            for i, cdr in enumerate(chunks):
                stamped = mcap_format.has_leading_stamp(name)
                log = mcap_format.leading_stamp_ns(cdr) if stamped else 10 + i
                rec.write(topic, name, cdr, log, 99)
        rec.add_metadata("sftb_trial", {"iae": 1418.25, "status": "ok"})

    expected: dict[str, list] = {}
    for topic, msg in pairs:
        expected.setdefault(topic, []).append(msg)

    via_mcap: dict[str, list] = {}
    for m in read_messages(path):
        template = expected[m.topic][len(via_mcap.get(m.topic, []))]
        via_mcap.setdefault(m.topic, []).append(plain(m.message, template))
        if mcap_format.has_leading_stamp(m.type_name):
            stamp = getattr(m.message, "header", m.message)
            stamp = getattr(stamp, "stamp", getattr(m.message, "clock", None))
            assert m.log_time_ns == stamp.sec * 1_000_000_000 + stamp.nanosec
        assert m.publish_time_ns == 99

    via_rosbags: dict[str, list] = {}
    with AnyReader([path]) as reader:
        for conn in reader.connections:
            qos = conn.ext.offered_qos_profiles
            assert qos and qos[0].reliability.name == "RELIABLE", conn.topic
        for conn, _, data in reader.messages():
            template = expected[conn.topic][len(via_rosbags.get(conn.topic, []))]
            decoded = reader.deserialize(data, conn.msgtype)
            via_rosbags.setdefault(conn.topic, []).append(plain(decoded, template))

    want = {t: [message_to_dict(m) for m in ms] for t, ms in expected.items()}
    assert via_mcap == want
    assert via_rosbags == want
    meta = read_metadata(path)["sftb_trial"]
    assert meta["trial_id"] == "rt" and meta["kp"] == "1e-07" and meta["iae"] == "1418.25"
    assert meta["profile"] == '{"f0": 1.0, "f1": 50.0}'
    with RosbagsReader(path) as reader:  # the plain rosbag2 reader opens the file too
        assert reader.message_count == len(pairs)
        assert {c.topic for c in reader.connections} == set(expected)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == len(pairs)
    for channel in summary.channels.values():
        assert channel.message_encoding == "cdr"
        assert "offered_qos_profiles" in channel.metadata
    for schema in summary.schemas.values():
        assert schema.encoding == "ros2msg"
    schema = next(s for s in summary.schemas.values() if s.name.endswith("ControllerState"))
    assert b"MSG: std_msgs/Header" in schema.data
    assert b"MSG: builtin_interfaces/Time" in schema.data
