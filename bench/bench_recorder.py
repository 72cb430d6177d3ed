"""Benchmarks of the MCAP recorder, each figure printed with its ratio to an anchor measured in
the same run.

Run from the repository root, with the workspace environment::

    . ros_ws/env.sh && python bench/bench_recorder.py

1. Writer path: the lockstep loop's four message types (load_cell, command,
   controller_state, /clock; real CDR sizes) through :class:`McapWriter` into a file, with its
   chunk policy (zstd, 0.1 s of log time per chunk). Goal >= 50k msg/s. Anchors: a plain
   ``file.write`` of the same bytes, and the ``mcap`` library's ``Writer.add_message`` alone.
2. From DDS: a publisher process sends the four topics at 3000 samples/s each (12k msg/s, the
   lockstep loop's rate) for a few seconds; a :class:`Recorder` in this process records them
   under each executor configuration. Goal: no loss (recorded == published on every topic).
   Anchor: the publisher's own counts and achieved rate. Higher rates probe the headroom.
3. A trial's recording: real ``sftb-twin`` + ``sftb-controller``, 1-s lockstep chirp trials
   driven by :class:`LoopClient` as the optimizer drives them, recorded (a) not at all (the
   anchor), (b) by a :class:`Recorder` on the client's node, spun by its EventsExecutor
   between the loop's callbacks (no message info: publish time = receive time), (c) by a
   :class:`RecorderThread` (own node, SingleThreadedExecutor, own thread: publish time = the
   send time; the optimizer's trial recordings). Configurations alternate trial by trial
   (the machine's load drifts). Figures: steps/s (median), ratio to (a), and whether every
   sample of each loop topic is in the file. Recording costs CPU on the loop's cores, so (b)
   is the floor to keep: goal (c) / (b) >= 0.95 and nothing lost.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TOPICS = {
    "/sftb/load_cell": "sensor_msgs/msg/FluidPressure",
    "/sftb/command": "sftb_msgs/msg/ActuatorCommand",
    "/sftb/controller_state": "sftb_msgs/msg/ControllerState",
    "/clock": "rosgraph_msgs/msg/Clock",
}
PERIOD_NS = 100_000  # the loop's period, 1e-4 s
DDS_SECONDS = 5.0


def loop_messages():
    """One message of each loop topic, filled like the live loop's."""
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ActuatorCommand, ControllerState

    fp = FluidPressure(fluid_pressure=51234.5, variance=4.0)
    fp.header.frame_id = "load_cell"
    cmd = ActuatorCommand(command_v=0.0012, unsaturated_v=0.0012)
    state = ControllerState(reference_pa=5e4, measurement_pa=49000.0, error_pa=1000.0,
                            p_term_v=1e-4, i_term_v=2e-5, unsaturated_v=1.2e-4,
                            command_v=1.2e-4, kp=1e-7, ki=1e-6, period_s=1e-4)  # fmt: skip
    return {"/sftb/load_cell": fp, "/sftb/command": cmd, "/sftb/controller_state": state,
            "/clock": Clock()}  # fmt: skip


def verdict(met: bool) -> str:
    return "goal met" if met else "goal missed"


# ------------------------------------------------------------------------------ writer path


def bench_writer(samples: int = 50_000) -> None:
    from mcap.writer import Writer
    from rclpy.serialization import serialize_message

    from sftb_optimizer.recording.mcap_format import channel_metadata, message_definition
    from sftb_optimizer.recording.mcap_io import McapWriter

    msgs = loop_messages()
    cdr = {}
    for topic, msg in msgs.items():
        stamp = msg.clock if topic == "/clock" else msg.header.stamp
        stamp.sec, stamp.nanosec = 1, 500_000
        cdr[topic] = serialize_message(msg)  # the sizes DDS carries
    stream = [(t, TOPICS[t], cdr[t], k * PERIOD_NS) for k in range(samples) for t in TOPICS]
    n = len(stream)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        start = time.perf_counter()
        with open(path, "wb") as f:
            for _, _, data, _ in stream:
                f.write(data)
        plain_s = time.perf_counter() - start

        start = time.perf_counter()
        with open(path, "wb") as f:
            raw = Writer(f)
            raw.start(profile="ros2")
            ids = {}
            for topic, kind in TOPICS.items():
                schema = raw.register_schema(kind, "ros2msg", message_definition(kind).encode())
                ids[topic] = raw.register_channel(topic, "cdr", schema, channel_metadata())
            for topic, _, data, log in stream:
                raw.add_message(ids[topic], log, data, log)
            raw.finish()
        library_s = time.perf_counter() - start

        start = time.perf_counter()
        with McapWriter(path) as writer:
            for topic, kind, data, log in stream:
                writer.write(topic, kind, data, log, log)
        ours_s = time.perf_counter() - start
        size = path.stat().st_size
    rate = n / ours_s
    print(f"1. writer path: {n} messages ({samples} samples x 4 topics), {size / n:.1f} B/msg")
    print(f"   McapWriter.write (0.1 s zstd chunks):   {rate:12,.0f} msg/s")
    print(f"   anchor plain file.write of the bytes:   {n / plain_s:12,.0f} msg/s   "
          f"ratio {plain_s / ours_s:.3f}")  # fmt: skip
    print(f"   anchor mcap Writer.add_message alone:   {n / library_s:12,.0f} msg/s   "
          f"ratio {library_s / ours_s:.3f}")  # fmt: skip
    print(f"   goal >= 50,000 msg/s: {verdict(rate >= 50_000)}")


# ------------------------------------------------------------------------------ from DDS


def publish(rate: float, seconds: float) -> None:
    """Publisher process: the loop's topics at ``rate`` samples/s each; prints its counts."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from sftb_sim.rosutil import apply_network_defaults

    apply_network_defaults()
    rclpy.init()
    node = rclpy.create_node("bench_publisher")
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)  # as the twin's
    msgs = loop_messages()
    pubs = {t: node.create_publisher(type(m), t, qos) for t, m in msgs.items()}
    deadline = time.monotonic() + 30
    while any(p.get_subscription_count() == 0 for p in pubs.values()):
        if time.monotonic() > deadline:
            sys.exit("bench publisher: no recorder subscribed within 30 s")
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.5)
    stamps = [m.clock if t == "/clock" else m.header.stamp for t, m in msgs.items()]
    total = int(rate * seconds)
    start = time.perf_counter()
    k = 0
    while k < total:
        due = min(total, int((time.perf_counter() - start) * rate) + 1)
        while k < due:
            sec, nsec = divmod(k * PERIOD_NS, 1_000_000_000)
            for stamp in stamps:
                stamp.sec, stamp.nanosec = sec, nsec
            for topic, pub in pubs.items():
                pub.publish(msgs[topic])
            k += 1
        time.sleep(max(0.0, start + k / rate - time.perf_counter()))
    elapsed = time.perf_counter() - start
    print(json.dumps({"published": {t: k for t in pubs}, "seconds": elapsed}), flush=True)
    time.sleep(1.0)  # let reliable delivery finish before the writers go away
    node.destroy_node()
    rclpy.shutdown()


def record_once(rate: float, executor_name: str, batch: int) -> tuple[dict, dict, float, int]:
    """Record one publisher run; return (published, recorded, publish seconds, lost)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.experimental import EventsExecutor

    from sftb_optimizer.recording.mcap_io import McapWriter
    from sftb_optimizer.recording.mcap_read import summarize
    from sftb_optimizer.recording.recorder import Recorder

    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("bench_recorder", context=context)
    if executor_name == "single":
        executor = SingleThreadedExecutor(context=context)
    else:
        executor = EventsExecutor(context=context)
    executor.add_node(node)
    pub = subprocess.Popen(
        [sys.executable, __file__, "--publish", str(rate), str(DDS_SECONDS)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "dds.mcap"
            with McapWriter(path) as writer:
                recorder = Recorder(node, writer, namespace="/sftb", batch=batch,
                                    count_lost=executor_name == "single")  # fmt: skip
                last, still = -1, 0.0
                while pub.poll() is None or still < 1.0:
                    executor.spin_once(timeout_sec=0.05)
                    total = sum(recorder.counts.values())
                    if pub.poll() is not None:
                        still = still + 0.05 if total == last else 0.0
                    last = total
                recorder.close()
            on_file = {t.topic: t.count for t in summarize(path).topics}
        report = json.loads(pub.stdout.read().strip().splitlines()[-1])
    finally:
        if pub.poll() is None:
            pub.kill()
        pub.wait(timeout=10)
        pub.stdout.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    assert on_file == recorder.counts, (on_file, recorder.counts)
    return report["published"], recorder.counts, report["seconds"], recorder.lost


def bench_dds() -> None:
    configs = [
        ("SingleThreadedExecutor, batch=1000 (sftb-mcap record)", "single", 1000),
        ("SingleThreadedExecutor, batch=1", "single", 1),
        ("EventsExecutor, batch=1 (the optimizer node)", "events", 1),
    ]
    print(f"2. from DDS: a publisher process, 4 topics, {DDS_SECONDS:g} s per run; "
          "ratio = recorded / published")  # fmt: skip
    for rate in (3000, 6000, 10000):
        for label, kind, batch in configs:
            if rate > 3000 and batch == 1 and kind == "single":
                continue  # already at its ceiling at 3000
            published, recorded, seconds, lost = record_once(rate, kind, batch)
            sent = sum(published.values())
            got = sum(recorded.get(t, 0) for t in published)
            worst = min(recorded.get(t, 0) / n for t, n in published.items())
            goal = f"   goal no loss at 3000/s: {verdict(got == sent)}" if rate == 3000 else ""
            print(f"   {rate:>5} samples/s ({sent / seconds:>8,.0f} msg/s published), {label}: "
                  f"recorded {got}/{sent}, ratio {got / sent:.4f} (worst topic {worst:.4f}), "
                  f"DDS-reported lost {lost}{goal}")  # fmt: skip


# ------------------------------------------------------------------------------ trial recording

TRIAL_CONFIGS = {
    "none": "no recorder (anchor)",
    "inline": "Recorder on the client's node (EventsExecutor)",
    "thread": "RecorderThread (own node and thread, message info)",
}
LOOP_SAMPLE_TOPICS = ["/clock", "/sftb/load_cell", "/sftb/command", "/sftb/controller_state"]


def trial_once(client, record_node, how: str, seed: int) -> tuple[float, float, bool]:
    """One trial recorded as ``how`` (:data:`TRIAL_CONFIGS`); returns (steps/s, this
    process's CPU time per step [s], whether every sample of each loop topic is in the
    file)."""
    from sftb_controller.chirp import thesis_chirp
    from sftb_optimizer.recording.mcap_io import TrialRecording
    from sftb_optimizer.recording.mcap_read import read_messages
    from sftb_optimizer.recording.recorder import Recorder, RecorderThread

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trial.mcap"
        with TrialRecording(path, {"trial_id": f"bench-{how}"}) as rec:
            recorder = None
            if how == "inline":
                recorder = Recorder(client.node, rec, namespace="/sftb", trial=True)
            elif how == "thread":
                recorder = RecorderThread(record_node, rec, namespace="/sftb", trial=True)
            if recorder is not None:
                client.spin_until(lambda: recorder.matched(LOOP_SAMPLE_TOPICS), 10.0, "match")
                recorder.begin()
            t0, cpu0 = time.perf_counter(), time.process_time()
            trial = client.run_trial(thesis_chirp(noise_seed=seed), period_s=PERIOD_NS * 1e-9)
            rate = trial.t.size / (time.perf_counter() - t0)
            if recorder is not None:
                last = int(trial.stamps_ns[-1])
                give_up = time.monotonic() + 10.0
                while recorder.behind(LOOP_SAMPLE_TOPICS, last) and time.monotonic() < give_up:
                    client.drain(0.05)
                recorder.close()
            cpu = (time.process_time() - cpu0) / trial.t.size
        complete = True
        if recorder is not None:
            want = {int(s) for s in trial.stamps_ns}
            for topic in LOOP_SAMPLE_TOPICS:
                complete &= want <= {m.log_time_ns for m in read_messages(path, [topic])}
    return rate, cpu, complete


def bench_trials(trials: int) -> None:
    import rclpy
    from rclpy.context import Context

    from sftb_optimizer.ros.live import LoopClient
    from sftb_sim.rosutil import apply_network_defaults

    apply_network_defaults()
    procs = [
        subprocess.Popen(["sftb-twin"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
        subprocess.Popen(["sftb-controller", "--ros-args", "-p", "kp:=7e-8", "-p", "ki:=7e-7"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
    ]  # fmt: skip
    context = Context()
    rclpy.init(context=context)
    rates: dict[str, list[float]] = {how: [] for how in TRIAL_CONFIGS}
    cpus: dict[str, list[float]] = {how: [] for how in TRIAL_CONFIGS}
    complete = dict.fromkeys(TRIAL_CONFIGS, True)
    try:
        node = rclpy.create_node("bench_trial_client", namespace="/sftb", context=context)
        record_node = rclpy.create_node("bench_trial_recorder", namespace="/sftb",
                                        context=context)  # fmt: skip
        client = LoopClient(node)
        client.wait_ready()
        for k in range(trials + 1):  # round 0 warms caches up
            for how in TRIAL_CONFIGS:
                rate, cpu, ok = trial_once(client, record_node, how, seed=k)
                if k:
                    rates[how].append(rate)
                    cpus[how].append(cpu)
                    complete[how] &= ok
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.wait(timeout=10)
        rclpy.shutdown(context=context)
    anchor = statistics.median(rates["none"])
    print(f"3. trial recording: 1-s lockstep trials at Ts = 1e-4 s, {trials} per configuration, "
          "alternating; ratio = steps/s / the anchor's")  # fmt: skip
    for how, label in TRIAL_CONFIGS.items():
        med = statistics.median(rates[how])
        runs = ", ".join(f"{r:.0f}" for r in rates[how])
        lost = "" if how == "none" else f", every sample recorded: {complete[how]}"
        cpu_us = statistics.median(cpus[how]) * 1e6
        print(f"   {label}: {med:.0f} steps/s ({runs}), ratio {med / anchor:.3f}; "
              f"this process {cpu_us:.0f} us CPU/step{lost}")  # fmt: skip
    # Paired by round (adjacent trials share the machine's load of the moment).
    paired = [t / i for t, i in zip(rates["thread"], rates["inline"], strict=True)]
    print(
        f"   per round, RecorderThread / Recorder on the client's node: "
        f"{', '.join(f'{r:.2f}' for r in paired)}"
    )
    ratio = statistics.median(paired)
    print(f"   RecorderThread / Recorder on the client's node: ratio {ratio:.3f} -> goal >= 0.95 "
          f"and nothing lost: {verdict(ratio >= 0.95 and complete['thread'])}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--publish", nargs=2, type=float, metavar=("RATE", "SECONDS"),
                        help=argparse.SUPPRESS)  # fmt: skip
    parser.add_argument("--trials", type=int, default=5, help="trials per configuration (3.)")
    parser.add_argument("--only", choices=("writer", "dds", "trials"), help="one benchmark")
    args = parser.parse_args()
    if args.publish:
        publish(*args.publish)
        return
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randrange(200, 230)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    print(f"bench_recorder: {os.cpu_count()} CPUs, ROS_DOMAIN_ID {os.environ['ROS_DOMAIN_ID']}")
    if args.only in (None, "writer"):
        bench_writer()
    if args.only in (None, "dds"):
        bench_dds()
    if args.only in (None, "trials"):
        bench_trials(args.trials)


if __name__ == "__main__":
    main()
