"""sftb-optimizer with the real twin and controller: trials, recordings, co-design, push."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import spin_until

from sftb_controller.analysis.loops import LoopModel
from sftb_optimizer.ros.live import wait_known_by

pytestmark = pytest.mark.sim_time

KP, KI = 7e-8, 7e-7  # GM 18.7 dB, PM 53 deg at 1e-4 s
SEED = 3


TWIN_ARGS = ("sftb-twin", "--ros-args", "-p", "run_steps:=1")


SLOW_KP, SLOW_KI = 1e-8, 1e-7  # GM 22.4 dB, PM 102 deg at 5e-4 s (KP, KI fail there)


def launch_gains(period: float) -> tuple[float, float]:
    """Gains that pass the controller's start-up check at ``period``."""
    return (KP, KI) if period <= 1e-4 else (SLOW_KP, SLOW_KI)


def controller_args(period: float = 1e-4) -> tuple[str, ...]:
    kp, ki = launch_gains(period)
    return ("sftb-controller", "--ros-args", "-p", f"kp:={kp}", "-p", f"ki:={ki}",
            "-p", f"period:={period}")  # fmt: skip


def optimizer_args(tmp_path) -> tuple[str, ...]:
    return ("sftb-optimizer", "--ros-args", "-p", f"out_dir:={tmp_path}")


def start(procs, tmp_path, controller_period: float = 1e-4):
    """Start twin, controller and optimizer (lockstep); return their processes."""
    return (
        procs.start(*TWIN_ARGS),
        procs.start(*controller_args(controller_period)),
        procs.start(*optimizer_args(tmp_path)),
    )


def call(node, client, request, timeout_s=120.0):
    spin_until(node, client.service_is_ready, what=client.srv_name)
    future = client.call_async(request)
    spin_until(node, future.done, timeout_s, what=f"the answer of {client.srv_name}")
    return future.result()


def run_trial(node, seed: int = SEED, gains=None):
    from sftb_controller.chirp import thesis_chirp
    from sftb_msgs.srv import RunTrial

    client = node.create_client(RunTrial, "/sftb/optimizer/run_trial")
    req = RunTrial.Request(trial_id=f"t{seed}", use_gains=gains is not None)
    if gains:
        req.gains.kp, req.gains.ki = gains
    thesis_chirp(noise_seed=seed).fill_msg(req.profile)
    return call(node, client, req).result


def watch_send_times(node, topic: str, type_) -> tuple[object, dict[bytes, set[int]]]:
    """A raw subscription of the test's own whose callback takes the message info (served by
    a SingleThreadedExecutor, conftest.spin_until): CDR -> the DDS source timestamps [ns]
    it was sent with. Each callback also takes what is queued (one message per wait would
    make this reader the loop's slowest, measured: a 1-s trial took 43 s instead of ~5)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    sent: dict[bytes, set[int]] = {}
    holder: list = []

    def on_message(data: bytes, info) -> None:
        sent.setdefault(data, set()).add(info["source_timestamp"])
        handle = holder[0].handle
        with handle:
            while (taken := handle.take_message(type_, True)) is not None:
                sent.setdefault(taken[0], set()).add(taken[1]["source_timestamp"])

    qos = QoSProfile(depth=20_000, reliability=ReliabilityPolicy.RELIABLE)
    holder.append(node.create_subscription(type_, topic, on_message, qos, raw=True))
    return holder[0], sent


def check_publish_times_are_send_times(path, topic: str, sent: dict[bytes, set[int]]) -> None:
    """In the file (read with mcap's own reader), every message of ``topic`` has publish time
    = the send time the test's subscriber saw for it (rosbag2: publish_time is the source
    timestamp), never its log time (the sample stamp)."""
    from mcap.reader import make_reader

    n = 0
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=[topic]):
            assert message.publish_time in sent.get(message.data, ()), message.log_time
            assert message.publish_time != message.log_time
            n += 1
    assert n >= 10001


def test_run_trial_reproduces_the_offline_figure_and_records_it(procs, ros_node, tmp_path):
    from sftb_msgs.msg import ControllerState

    start(procs, tmp_path)
    watch, sent = watch_send_times(ros_node, "/sftb/controller_state", ControllerState)
    spin_until(ros_node, lambda: watch.get_publisher_count() > 0, what="the controller's state")
    result = run_trial(ros_node)
    assert result.status == "ok", result.message
    ros_node.destroy_subscription(watch)
    check_publish_times_are_send_times(result.mcap_path, "/sftb/controller_state", sent)
    offline = subprocess.run(
        ["sftb-codesign", "evaluate", "--seed", str(SEED), "--set", f"kp={KP}",
         "--set", f"ki={KI}", "--json"], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    figures = json.loads(offline.stdout)
    for name in ("iae", "ise", "itae", "itse"):
        assert getattr(result, name) == pytest.approx(figures[name], rel=1e-6), name
    assert result.samples == 10001 and result.gains.kp == KP
    assert (tmp_path / "t3.png").stat().st_size > 10_000

    # The recording opens in mcap_ros2 and in rosbags with identical values.
    from sftb_optimizer.recording.mcap_read import read_messages, read_metadata

    path = result.mcap_path
    recorded = read_messages(path, ["/sftb/controller_state"])
    assert len(recorded) >= 10001  # also: a held twin's answers at stamp 0, a safe answer
    meta = read_metadata(path)["sftb_trial"]
    assert json.loads(meta["iae"]) == pytest.approx(result.iae, rel=1e-12)
    from rosbags.highlevel import AnyReader

    values_mcap = [m.message.error_pa for m in recorded]
    values_rosbags = []
    with AnyReader([Path(path)]) as reader:  # the schemas come from the file itself
        conns = [c for c in reader.connections if c.topic == "/sftb/controller_state"]
        for conn, _, raw in reader.messages(connections=conns):
            values_rosbags.append(reader.deserialize(raw, conn.msgtype).error_pa)
    # A watchdog's safe answer after the trial has error NaN (no measurement): NaN == NaN here.
    np.testing.assert_array_equal(values_rosbags, values_mcap)

    # One time base (the samples' stamps), the trial's span, each sample once; the latched
    # model in force at the start logged at the first stamp.
    from recording_checks import check_recording

    n = result.samples
    loop = ("/clock", "/sftb/load_cell", "/sftb/command", "/sftb/controller_state")
    messages = check_recording(
        Path(path), span_ns=(0, (n - 1) * 100_000), samples=dict.fromkeys(loop, n)
    )
    assert [log for log, _ in messages["/sftb/plant_parameters"]] == [0]
    check_play_reproduces(procs, ros_node, Path(path), messages)
    check_export_round_trips(Path(path), tmp_path / "export")
    check_recover_at_60_percent(Path(path), tmp_path)


def check_play_reproduces(procs, ros_node, path, messages) -> None:
    """``sftb-mcap play`` into a fresh subscriber: the trial's messages byte for byte, in
    order, with its /clock. The loop is stopped first (its nodes would answer the played
    samples)."""
    import time

    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ControllerState
    from sftb_sim.rosutil import make_executor

    procs.stop_all()
    played = ("/sftb/load_cell", "/sftb/controller_state")
    types = {"/sftb/load_cell": FluidPressure, "/sftb/controller_state": ControllerState,
             "/clock": Clock}  # fmt: skip
    got: dict[str, list] = {t: [] for t in types}
    subs = [ros_node.create_subscription(types[t], t, got[t].append, 20_000, raw=True)
            for t in types]  # fmt: skip
    player = procs.start("sftb-mcap", "play", str(path), "--wait-subscribers", "30",
                         "--topics", *played)  # fmt: skip
    want: dict[str, list[bytes]] = {t: [] for t in played}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=list(played)):
            want[channel.topic].append(message.data)
    # rclpy's EventsExecutor (the nodes' own) takes a message per callback, not per wait.
    executor = make_executor(ros_node.context)
    executor.add_node(ros_node)
    deadline = time.monotonic() + 120
    while player.poll() is None or any(len(got[t]) < len(want[t]) for t in played):
        assert time.monotonic() < deadline, {t: len(v) for t, v in got.items()}
        executor.spin_once(timeout_sec=0.05)
    executor.remove_node(ros_node)
    assert player.returncode == 0
    for topic in played:
        assert got[topic] == want[topic], topic
    clocks = [stamp_ns(deserialize_message(c, Clock).clock) for c in got["/clock"]]
    assert clocks == [log for log, _ in messages["/clock"]]
    for sub in subs:
        ros_node.destroy_subscription(sub)


def stamp_ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def check_export_round_trips(path, out) -> None:
    """CSV and Parquet tables read back (csv module, pyarrow) hold rosbags' decoded values."""
    import csv

    import pyarrow.parquet as pq

    for fmt in ("csv", "parquet"):
        done = subprocess.run(["sftb-mcap", "export", str(path), "--format", fmt, "--out",
                               str(out), "--topics", "/sftb/controller_state"],
                              capture_output=True, text=True, timeout=120)  # fmt: skip
        assert done.returncode == 0, done.stderr
    with open(out / "sftb__controller_state.csv", newline="") as f:
        rows = list(csv.reader(f))
    table = pq.read_table(out / "sftb__controller_state.parquet").to_pydict()
    header = rows[0]
    assert header == list(table)
    assert "error_pa [Pa]" in header and "header.stamp.sec [s]" in header
    assert "kp [V/Pa]" in header and "log_time_ns [ns]" in header
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic == "/sftb/controller_state"]
        decoded = [(log, reader.deserialize(raw, c.msgtype))
                   for c, log, raw in reader.messages(connections=conns)]  # fmt: skip
    assert len(rows) - 1 == len(decoded) == len(table["error_pa [Pa]"])
    col = {name: k for k, name in enumerate(header)}
    for row, (log, msg), k in zip(rows[1:], decoded, range(len(decoded)), strict=True):
        assert int(row[col["log_time_ns [ns]"]]) == log == table["log_time_ns [ns]"][k]
        for name, unit in (("error_pa", "Pa"), ("command_v", "V"), ("measurement_pa", "Pa")):
            want = getattr(msg, name)
            got_csv, got_pq = float(row[col[f"{name} [{unit}]"]]), table[f"{name} [{unit}]"][k]
            assert (got_csv == want == got_pq) or (math.isnan(want) and math.isnan(got_csv)
                                                   and math.isnan(got_pq))  # fmt: skip
        assert int(row[col["header.stamp.nanosec [ns]"]]) == msg.header.stamp.nanosec
        assert row[col["saturated"]] == ("true" if msg.saturated else "false")
        assert table["saturated"][k] == msg.saturated


def check_recover_at_60_percent(path, tmp_path) -> None:
    """A trial cut at 60 % recovers with every channel and schema, ids kept."""
    from mcap.reader import make_reader
    from recording_checks import read_all

    data = path.read_bytes()
    cut = tmp_path / "cut60.mcap"
    cut.write_bytes(data[: int(0.6 * len(data))])
    fixed = tmp_path / "fixed60.mcap"
    done = subprocess.run(["sftb-mcap", "recover", str(cut), str(fixed)], capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "(ids kept)" in done.stdout
    with open(path, "rb") as f:
        whole = make_reader(f).get_summary()
    with open(fixed, "rb") as f:
        rebuilt = make_reader(f).get_summary()
    assert {i: (c.topic, c.schema_id, c.metadata) for i, c in rebuilt.channels.items()} == {
        i: (c.topic, c.schema_id, c.metadata) for i, c in whole.channels.items()}  # fmt: skip
    assert {i: (s.name, s.data) for i, s in rebuilt.schemas.items()} == {
        i: (s.name, s.data) for i, s in whole.schemas.items()}  # fmt: skip
    read_all(fixed)  # every message decodes


def known_by_optimizer(node) -> None:
    """Wait until the optimizer has matched this node's clients (its answers would be lost)."""
    wait_known_by(node, lambda *a: spin_until(node, *a), "/sftb/optimizer", 60.0)


def test_optimize_pushes_verified_gains(procs, ros_node, tmp_path):
    from rclpy.action import ActionClient

    from sftb_msgs.action import Optimize

    start(procs, tmp_path)
    client = ActionClient(ros_node, Optimize, "/sftb/optimizer/optimize")
    spin_until(ros_node, client.server_is_ready, what="the optimize action")
    known_by_optimizer(ros_node)
    feedback = []
    # Near-zero floors in the goal: nothing below the controller's floor may be pushed.
    sent = client.send_goal_async(
        Optimize.Goal(
            mode="controller", push=True, starts=2, min_gain_margin_db=1e-6,
            min_phase_margin_deg=1e-6,
        ),
        feedback_callback=lambda fb: feedback.append(fb.feedback),
    )  # fmt: skip
    spin_until(ros_node, sent.done, what="acceptance")
    handle = sent.result()
    assert handle.accepted
    # A second goal while one runs is rejected, never interleaved.
    second = client.send_goal_async(Optimize.Goal(mode="controller"))
    spin_until(ros_node, second.done, what="the second goal's answer")
    assert not second.result().accepted
    result_future = handle.get_result_async()
    spin_until(ros_node, result_future.done, 600, what="the co-design")
    res = result_future.result().result.result
    assert res.status == "converged", res.message
    assert res.pushed, res.message
    assert res.live_iae == pytest.approx(res.final_iae, rel=1e-6)
    assert res.gain_margin_db >= 6 - 1e-6 and res.phase_margin_deg >= 45 - 1e-6
    assert "raised to the controller's" in res.message
    from sftb_controller.analysis.margins import (
        MIN_GAIN_MARGIN_DB,
        MIN_PHASE_MARGIN_DEG,
        loop_margins,
    )
    from sftb_sim.plant import PlantParameters

    pushed = loop_margins(PlantParameters(), res.final_gains.kp, res.final_gains.ki,
                          LoopModel("deployed", 1e-4, 1))  # fmt: skip
    assert pushed.stable and pushed.gain_db >= MIN_GAIN_MARGIN_DB - 1e-6
    assert pushed.phase_deg >= MIN_PHASE_MARGIN_DEG - 1e-6
    assert feedback and any(f.phase == "searching" for f in feedback)
    for kind in ("sensitivity", "convergence", "bode", "nyquist", "sensitivity-st", "step"):
        assert list(tmp_path.glob(f"optimize-controller-*-{kind}.png")), kind
    (verify,) = tmp_path.glob("optimize-controller-*-verify.mcap")
    from recording_checks import check_recording

    n = 10001  # the thesis chirp's samples
    loop = ("/clock", "/sftb/load_cell", "/sftb/command", "/sftb/controller_state")
    check_recording(verify, (0, (n - 1) * 100_000), dict.fromkeys(loop, n))
    # The run as data: its convergence history and final design on topics.
    from sftb_optimizer.recording.mcap_read import read_metadata

    (run,) = [p for p in tmp_path.glob("optimize-controller-*.mcap") if p != verify]
    history = json.loads(read_metadata(run)["sftb_optimization"]["history"])
    messages = check_recording(run, (history[0][0] * 10**9, history[-1][0] * 10**9),
                               {"/optimization/history": len(history),
                                "/optimization/result": 1})  # fmt: skip
    steps = [m for _, m in messages["/optimization/history"]]
    assert [(s.evaluation, s.best_objective, s.constraint_violation) for s in steps] == [
        tuple(h) for h in history]  # fmt: skip
    (final,) = [m for _, m in messages["/optimization/result"]]
    assert (final.final_gains.kp, final.final_gains.ki) == (res.final_gains.kp, res.final_gains.ki)
    assert final.final_iae == res.final_iae and final.status == res.status
    got = subprocess.run(["sftb-gains", "get"], capture_output=True, text=True, timeout=60,
                         env=procs.env)  # fmt: skip
    assert f"kp={res.final_gains.kp:g}" in got.stdout and f"ki={res.final_gains.ki:g}" in got.stdout


def test_design_failing_margins_at_the_controllers_period_is_not_pushed(procs, ros_node, tmp_path):
    from rclpy.action import ActionClient

    from sftb_msgs.action import Optimize

    start(procs, tmp_path, controller_period=5e-4)
    client = ActionClient(ros_node, Optimize, "/sftb/optimizer/optimize")
    spin_until(ros_node, client.server_is_ready, what="the optimize action")
    known_by_optimizer(ros_node)
    sent = client.send_goal_async(Optimize.Goal(mode="controller", push=True, starts=2))
    spin_until(ros_node, sent.done, what="acceptance")
    result_future = sent.result().get_result_async()
    spin_until(ros_node, result_future.done, 600, what="the co-design")
    res = result_future.result().result.result
    assert not res.pushed
    assert "not pushed" in res.message and "controller's period 0.0005 s" in res.message
    got = subprocess.run(["sftb-gains", "get"], capture_output=True, text=True, timeout=60,
                         env=procs.env)  # fmt: skip
    kp, ki = launch_gains(5e-4)
    assert f"kp={kp:g}" in got.stdout and f"ki={ki:g}" in got.stdout  # previous gains kept
    assert math.isfinite(res.final_iae)
