"""The recorder against real publisher processes: the lockstep loop (sftb-twin +
sftb-controller) logged on its sample stamps, latched and headerless topics, selection."""

from __future__ import annotations

import itertools
import time
from collections import defaultdict

import pytest
from conftest import SUPPORT, spin_until

from sftb_optimizer.recording.mcap_io import TrialRecording
from sftb_optimizer.recording.mcap_read import read_messages, summarize
from sftb_optimizer.recording.recorder import Recorder

LOOP_TOPICS = {"/clock", "/sftb/load_cell", "/sftb/command", "/sftb/controller_state"}


def stamp_ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def spin_for(node, seconds: float) -> None:
    end = time.monotonic() + seconds
    spin_until(node, lambda: time.monotonic() > end, timeout_s=seconds + 10)


def test_the_lockstep_loop_is_recorded_on_its_sample_stamps(procs, ros_node, tmp_path):
    from sftb_sim.rosutil import make_executor

    procs.start("sftb-twin", "--ros-args", "-p", "seed:=7")
    procs.start("sftb-controller", "--ros-args", "-p", "kp:=7e-8", "-p", "ki:=7e-7")
    path = tmp_path / "loop.mcap"
    writer = TrialRecording(path, {"trial_id": "live"})
    recorder = Recorder(ros_node, writer, namespace="/sftb")
    wanted = LOOP_TOPICS | {"/sftb/plant_parameters"}
    # The executor the project's nodes use (rclpy's EventsExecutor unless SFTB_EXECUTOR says
    # otherwise), as in the optimizer node: the recorder takes one message per callback.
    executor = make_executor(ros_node.context)
    executor.add_node(ros_node)
    deadline = time.monotonic() + 30
    while not (wanted <= set(recorder.stats) and recorder.matched()):
        assert time.monotonic() < deadline, f"subscribed only to {sorted(recorder.stats)}"
        executor.spin_once(timeout_sec=0.05)
    end = time.monotonic() + 3.0
    while time.monotonic() < end or recorder.counts["/sftb/load_cell"] < 1000:
        assert time.monotonic() < deadline + 30, f"the loop barely ran: {recorder.counts}"
        executor.spin_once(timeout_sec=0.05)
    recorder.close()
    executor.remove_node(ros_node)
    writer.add_metadata("sftb_trial", {"recorded": recorder.counts})
    writer.close()
    assert recorder.counts == writer.counts

    by_topic: dict[str, list] = defaultdict(list)
    for m in read_messages(path):
        by_topic[m.topic].append(m)
    assert wanted <= set(by_topic)
    for topic in LOOP_TOPICS:
        for m in by_topic[topic]:  # the loop's samples: logged at their stamps
            stamp = m.message.clock if topic == "/clock" else m.message.header.stamp
            assert m.log_time_ns == stamp_ns(stamp), topic
            assert abs(m.publish_time_ns - time.time_ns()) < 600e9  # receive time, epoch
    # What the controller saw is what the twin sent, sample by sample (lockstep: one value
    # per stamp; a retransmission repeats it).
    pressure = {m.log_time_ns: m.message.fluid_pressure for m in by_topic["/sftb/load_cell"]}
    # Each topic is recorded from its own match on (discovery can lag by seconds under load).
    states = [s for s in by_topic["/sftb/controller_state"] if s.log_time_ns >= min(pressure)]
    common = [s for s in states if s.log_time_ns in pressure]
    assert len(common) > 0.9 * len(states) > 500
    assert all(s.message.measurement_pa == pressure[s.log_time_ns] for s in common)
    commands = {m.log_time_ns: m.message.command_v for m in by_topic["/sftb/command"]}
    assert all(s.message.command_v == commands[s.log_time_ns] for s in states
               if s.log_time_ns in commands)  # fmt: skip
    # The latched model (stamped with the wall clock) on the loop's time: the first sample's,
    # or the latest sample's when its topic was subscribed later (one time base per file).
    (model,) = by_topic["/sftb/plant_parameters"]
    loop_times = [m.log_time_ns for t in LOOP_TOPICS for m in by_topic[t]]
    assert min(loop_times) <= model.log_time_ns <= max(loop_times)
    topics = {t.topic: t for t in summarize(path).topics}
    # Each sample once per episode (a twin starting up restarts at stamp 0 a few times):
    # in file order each stamp follows its predecessor or starts an episode at 0.
    for topic in LOOP_TOPICS - {"/clock"}:
        stamps = [m.log_time_ns for m in sorted(by_topic[topic], key=lambda m: m.publish_time_ns)]
        assert all(b > a or b == 0 for a, b in itertools.pairwise(stamps)), topic
    assert "reliability: reliable" in topics["/sftb/load_cell"].metadata["offered_qos_profiles"]
    latched = topics["/sftb/plant_parameters"].metadata["offered_qos_profiles"]
    assert "durability: transient_local" in latched
    assert topics["/clock"].metadata["topic_type_hash"].startswith("RIHS01_")


def test_latched_headerless_and_selected_topics(procs, ros_node, tmp_path):
    peers = {
        "/sftb/peer_gains": "sftb_msgs/msg/PIGains",  # stamped, transient-local
        "/sftb/peer_profile": "sftb_msgs/msg/ChirpProfile",  # no header: receive time
        "/sftb/peer_wrong": "sftb_msgs/msg/PIGains",  # asked for as Setpoint below
    }
    started = [procs.python(str(SUPPORT / "ros_peer.py"), "pub", kind, "--name", topic)
               for topic, kind in peers.items()]  # fmt: skip
    from sftb_msgs.msg import PIGains

    hidden = ros_node.create_publisher(PIGains, "/sftb/_hidden", 1)  # hidden: never recorded
    hidden.publish(PIGains())
    chosen_path, ns_path = tmp_path / "chosen.mcap", tmp_path / "ns.mcap"
    chosen_writer, ns_writer = TrialRecording(chosen_path), TrialRecording(ns_path)
    chosen = Recorder(
        ros_node,
        chosen_writer,
        [("/sftb/peer_gains", "sftb_msgs/PIGains"),
         ("/sftb/peer_profile", peers["/sftb/peer_profile"]),
         ("/sftb/peer_wrong", "sftb_msgs/msg/Setpoint")],
        clock=False,
        time_base="wall",
    )  # fmt: skip
    by_namespace = Recorder(ros_node, ns_writer, namespace="/sftb/", time_base="wall")
    before = time.time_ns()
    spin_until(ros_node, chosen.matched, what="the chosen topics subscribed")
    assert set(chosen.stats) == {"/sftb/peer_gains", "/sftb/peer_profile"}  # wrong type: skipped
    one_each = {"/sftb/peer_gains": 1, "/sftb/peer_profile": 1}
    spin_until(ros_node, lambda: chosen.counts == one_each
               and sum(by_namespace.counts.values()) == 3, what="a message per topic")  # fmt: skip
    spin_for(ros_node, 0.5)  # time for a wrongly recorded topic to show up
    chosen.close()
    by_namespace.close()
    spin_until(ros_node, lambda: all(p.poll() is not None for p in started),
               what="the peers to see their subscribers leave")  # fmt: skip
    assert [p.returncode for p in started] == [0, 0, 0]
    chosen_writer.close()
    ns_writer.close()

    assert set(by_namespace.counts) == {"/sftb/peer_gains", "/sftb/peer_profile",
                                        "/sftb/peer_wrong"}  # fmt: skip
    recorded = {m.topic: m for m in read_messages(chosen_path)}
    assert set(recorded) == {"/sftb/peer_gains", "/sftb/peer_profile"}
    gains = recorded["/sftb/peer_gains"]  # not a sample topic: its stamp is not the loop's
    assert before - 5e9 < gains.log_time_ns == gains.publish_time_ns < time.time_ns()
    assert gains.message.source.startswith("s")  # ros_peer's deterministic fill
    profile = recorded["/sftb/peer_profile"]
    assert before - 5e9 < profile.log_time_ns == profile.publish_time_ns < time.time_ns()
    assert profile.message.custom_time[1] - profile.message.custom_time[0] == 0.25
    topics = {t.topic: t for t in summarize(chosen_path).topics}
    qos = topics["/sftb/peer_gains"].metadata["offered_qos_profiles"]
    assert "durability: transient_local" in qos and "reliability: reliable" in qos
    assert chosen.stats["/sftb/peer_gains"].publishers == 1


def test_recorder_arguments_are_checked(ros_node, tmp_path):
    with TrialRecording(tmp_path / "x.mcap") as writer:
        with pytest.raises(ValueError, match="either topics or namespace"):
            Recorder(ros_node, writer)
        with pytest.raises(ValueError, match="either topics or namespace"):
            Recorder(ros_node, writer, [("/a", "std_msgs/msg/String")], namespace="/sftb")
        with pytest.raises(ValueError, match="must be an absolute name"):
            Recorder(ros_node, writer, [("load_cell", "sensor_msgs/msg/FluidPressure")])
        with pytest.raises(ValueError, match="must start with '/'"):
            Recorder(ros_node, writer, namespace="sftb")
        with pytest.raises(ValueError, match="batch must be >= 1"):
            Recorder(ros_node, writer, namespace="/sftb", batch=0)
        with pytest.raises(ValueError, match="time_base must be one of"):
            Recorder(ros_node, writer, namespace="/sftb", time_base="sim")


PERIOD_NS = 100_000


def test_a_trial_is_recorded_once_per_sample_on_its_own_clock(ros_node, tmp_path):
    """What reaches a trial's file (lockstep, the recorder started before the trial): not
    the previous episode's tail, not a retransmission, not a foreign /clock; the latched
    gains in force at the trial's first sample, logged there; each topic's samples once, in
    the samples' time base."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import PIGains

    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)  # fmt: skip
    samples = ros_node.create_publisher(FluidPressure, "/t16/load_cell", reliable)
    clock = ros_node.create_publisher(Clock, "/clock", reliable)
    gains = ros_node.create_publisher(PIGains, "/t16/gains", latched)
    old = PIGains(kp=1.0)
    old.header.stamp.sec = 1_797_000_000  # a wall-clock stamp: not the loop's time
    gains.publish(old)
    new = PIGains(kp=2.0)
    new.header.stamp.sec = 1_797_000_001
    gains.publish(new)  # the one in force

    def sample(k: int, value: float) -> FluidPressure:
        msg = FluidPressure(fluid_pressure=value)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * PERIOD_NS, 10**9)
        return msg

    def tick(stamp_ns: int) -> Clock:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(stamp_ns, 10**9)
        return msg

    path = tmp_path / "trial.mcap"
    writer = TrialRecording(path, {"trial_id": "once"})
    recorder = Recorder(ros_node, writer, namespace="/t16", trial=True)
    spin_until(ros_node, lambda: recorder.matched(["/clock", "/t16/load_cell", "/t16/gains"]),
               what="the recorder's subscriptions")  # fmt: skip
    spin_until(ros_node, lambda: samples.get_subscription_count() > 0, what="a match")
    # The latched gains in force at the trial's start have reached the recorder (a matched
    # subscription gets the transient-local history a moment later).
    spin_until(ros_node, lambda: "/t16/gains" in recorder._pending, what="the latched gains")
    for k in (5, 6, 7):  # the previous episode's tail
        samples.publish(sample(k, -1.0))
    recorder.begin()
    samples.publish(sample(0, -2.0))  # a twin held at sample 0
    n = 200
    for k in range(n):
        clock.publish(tick(k * PERIOD_NS))
        clock.publish(tick(k * PERIOD_NS + 12_345))  # a foreign clock between the samples
        samples.publish(sample(k, float(k)))
        if k % 10 == 0:
            samples.publish(sample(k, float(k)))  # a retransmission
    clock.publish(tick(10**15))  # a foreign clock far ahead
    spin_until(ros_node, lambda: recorder.counts.get("/t16/load_cell", 0) >= n
               and recorder.counts.get("/clock", 0) >= n, what="the samples")  # fmt: skip
    time.sleep(0.2)
    spin_for(ros_node, 0.3)
    recorder.close()
    writer.close()

    by_topic = defaultdict(list)
    for m in read_messages(path):
        by_topic[m.topic].append(m)
    stamps = [k * PERIOD_NS for k in range(n)]
    pressure = by_topic["/t16/load_cell"]
    assert [m.log_time_ns for m in pressure] == [0, *stamps]
    # Both messages stamped 0 after begin(): the held twin's and the trial's (its reader
    # tells them apart), each once; every later sample once.
    assert [m.message.fluid_pressure for m in pressure] == [-2.0] + [float(k) for k in range(n)]
    assert [m.log_time_ns for m in by_topic["/clock"]] == stamps
    assert [stamp_ns(m.message.clock) for m in by_topic["/clock"]] == stamps
    (in_force,) = by_topic["/t16/gains"]
    assert in_force.message.kp == 2.0 and in_force.log_time_ns == 0
    s = summarize(path)
    assert (s.start_ns, s.end_ns) == (0, stamps[-1])
    assert {t.topic: (t.count, t.samples) for t in s.topics} == {
        "/t16/load_cell": (n + 1, n), "/clock": (n, n), "/t16/gains": (1, 1)}  # fmt: skip
    stats = recorder.stats
    # Not written: every 10th sample's retransmission, the previous episode's tail.
    assert (stats["/t16/load_cell"].repeated, stats["/t16/load_cell"].outside) == (n // 10, 3)
    assert stats["/clock"].received == n


def test_a_chain_twins_clock_is_recorded_once_per_stamp(ros_node, tmp_path):
    """A chain twin publishes each channel's load_cell and one /clock per sample; each
    channel's trial episode starts on its own topic. A /clock sent again after the second
    channel's start (the twin resends unanswered samples with their clock) is not recorded
    again (an RFTB trial's file once held one /clock twice)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import FluidPressure

    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    channels = {c: ros_node.create_publisher(FluidPressure, f"/t16c/{c}/load_cell", reliable)
                for c in ("left", "right")}  # fmt: skip
    clock = ros_node.create_publisher(Clock, "/clock", reliable)
    path = tmp_path / "chain.mcap"
    writer = TrialRecording(path, {"trial_id": "chain"})
    recorder = Recorder(ros_node, writer, namespace="/t16c", trial=True)
    topics = ["/clock", "/t16c/left/load_cell", "/t16c/right/load_cell"]
    spin_until(ros_node, lambda: recorder.matched(topics), what="the recorder's subscriptions")
    spin_until(ros_node, lambda: all(p.get_subscription_count() for p in channels.values()),
               what="a match")  # fmt: skip
    recorder.begin()
    n = 40

    def stamped(msg, k: int):
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * PERIOD_NS, 10**9)
        return msg

    for k in range(n):
        tick = Clock()
        tick.clock.sec, tick.clock.nanosec = divmod(k * PERIOD_NS, 10**9)
        clock.publish(tick)
        channels["left"].publish(stamped(FluidPressure(fluid_pressure=float(k)), k))
    for k in range(n):  # the right channel's samples reach the recorder later
        channels["right"].publish(stamped(FluidPressure(fluid_pressure=-float(k)), k))
    right = "/t16c/right/load_cell"
    spin_until(ros_node, lambda: recorder.counts.get(right, 0) >= n, what="the right channel")
    clock.publish(Clock())  # sample 0's clock again, after both channels' starts
    tick = recorder.stats["/clock"]  # written (received) or not (repeated): taken
    spin_until(ros_node, lambda: tick.received + tick.repeated >= n + 1, what="the resend")
    spin_for(ros_node, 0.3)
    recorder.close()
    writer.close()
    clocks = [m.log_time_ns for m in read_messages(path) if m.topic == "/clock"]
    assert clocks == [k * PERIOD_NS for k in range(n)]
    assert recorder.stats["/clock"].repeated == 1


def test_a_twin_resending_its_first_samples_before_the_trial_is_not_recorded(ros_node, tmp_path):
    """A free-running twin waiting at its first samples for a controller that joined late
    resends them until the trial's reset; with the trial's noise seed its sample 0 has the
    trial's bytes, its sample 1 not (the command differs). The file holds the trial's
    episode only, each sample once (a fresh-clone run recorded both episodes' samples 0
    and 1)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import FluidPressure

    from sftb_sim.contracts import LOCKSTEP_MAX_IN_FLIGHT

    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    samples = ros_node.create_publisher(FluidPressure, "/t17/load_cell", reliable)

    def sample(k: int, value: float) -> FluidPressure:
        msg = FluidPressure(fluid_pressure=value)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * PERIOD_NS, 10**9)
        return msg

    path = tmp_path / "stuck.mcap"
    writer = TrialRecording(path, {"trial_id": "stuck"})
    recorder = Recorder(ros_node, writer, namespace="/t17", clock=False, trial=True)
    spin_until(ros_node, lambda: recorder.matched(["/t17/load_cell"]), what="a match")
    spin_until(ros_node, lambda: samples.get_subscription_count() > 0, what="a match")
    recorder.begin()
    for _ in range(3):  # the waiting twin's resends
        samples.publish(sample(0, -80.0))
        samples.publish(sample(1, -132.4))
    n = 3 * LOCKSTEP_MAX_IN_FLIGHT
    trial = [-80.0, *(float(k) for k in range(1, n))]  # sample 0 as the waiting twin's
    samples.publish(sample(0, trial[0]))
    samples.publish(sample(1, trial[1]))
    samples.publish(sample(0, trial[0]))  # the trial's own resends (a controller is slow)
    samples.publish(sample(1, trial[1]))
    for k in range(2, n):
        samples.publish(sample(k, trial[k]))
    spin_until(ros_node, lambda: recorder.counts.get("/t17/load_cell", 0) >= n, what="the trial")
    spin_for(ros_node, 0.3)
    recorder.close()
    writer.close()
    pressure = [m for m in read_messages(path) if m.topic == "/t17/load_cell"]
    assert [m.log_time_ns for m in pressure] == [k * PERIOD_NS for k in range(n)]
    assert [m.message.fluid_pressure for m in pressure] == trial
    stats = recorder.stats["/t17/load_cell"]
    assert stats.received == n and stats.outside + stats.repeated == 8
    ros_node.destroy_publisher(samples)


def test_messages_delivered_after_close_are_dropped(ros_node, tmp_path):
    """rclpy's EventsExecutor can run a subscription's callback for an event queued before
    the subscription was destroyed; after close() that must not write to the closed file."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    pub = ros_node.create_publisher(String, "/late/text", 10)
    with TrialRecording(tmp_path / "late.mcap") as writer:
        recorder = Recorder(ros_node, writer, namespace="/late")
        spin_until(ros_node, recorder.matched, what="the recorder's subscription")
        (sub,) = recorder._subscriptions
        data = serialize_message(String(data="before"))
        sub.callback(data)
        recorder.close()
    sub.callback(data)  # the file is closed: dropped, not an error
    assert recorder.counts == {"/late/text": 1}
    assert recorder.discover() == []  # nor does a late discovery subscribe again
    assert [m.message.data for m in read_messages(tmp_path / "late.mcap")] == ["before"]
    ros_node.destroy_publisher(pub)


def test_a_trial_whose_recording_fails_its_check_says_so_in_the_file(
    procs, ros_node, tmp_path, monkeypatch
):
    """The optimizer checks a trial's recording against the states its indices used; when a
    state is missing from the file the trial fails, and the file's metadata (read with mcap's
    own reader) gives that verdict, not the one before the check."""
    import dataclasses

    import rclpy
    from mcap.reader import make_reader

    from sftb_controller.chirp import thesis_chirp
    from sftb_optimizer.ros.node import OptimizerNode

    procs.start("sftb-twin", "--ros-args", "-p", "run_steps:=1")
    procs.start("sftb-controller", "--ros-args", "-p", "kp:=7e-8", "-p", "ki:=7e-7")
    profile = dataclasses.replace(thesis_chirp(noise_seed=3), duration_s=0.3)  # 3001 samples
    dropped_ns = 1500 * PERIOD_NS
    # The optimizer in this process (its node on the domain ros_node's fixture set), so that
    # its recorder can lose one message on the way to the file.
    rclpy.init(args=["sftb-optimizer", "--ros-args", "-p", f"out_dir:={tmp_path}"])
    try:
        opt = OptimizerNode("optimizer", "/sftb")
        make_recorder = opt.trials.trial_recorder

        def losing_one(rec):
            recorder = make_recorder(rec)
            write = recorder._write

            def write_but_one(topic, type_name, data, log_ns, publish_ns):
                if not (topic == "/sftb/controller_state" and log_ns == dropped_ns):
                    write(topic, type_name, data, log_ns, publish_ns)

            recorder._write = write_but_one
            return recorder

        monkeypatch.setattr(opt.trials, "trial_recorder", losing_one)
        opt.client.wait_ready()
        result, trial = opt.trials.run_trial(profile, None, "lossy")
    finally:
        rclpy.shutdown()
    assert trial is not None and result.status == "failed", result.message
    assert result.message == (
        "the recording lacks 1 and differs in 0 of 3001 controller states on /sftb/controller_state"
    )
    with open(result.mcap_path, "rb") as f:
        records = [m.metadata for m in make_reader(f).iter_metadata() if m.name == "sftb_trial"]
    verdicts = [(r["status"], r["message"]) for r in records if "status" in r]
    assert verdicts == [("failed", result.message)]
