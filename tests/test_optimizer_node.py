"""sftb-optimizer with the real twin and controller: trials, recordings, co-design, push."""

from __future__ import annotations

import json
import math
import subprocess

import numpy as np
import pytest
from conftest import spin_until

from sftb_optimizer.live import wait_known_by

pytestmark = pytest.mark.ros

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


def test_run_trial_reproduces_the_offline_figure_and_records_it(procs, ros_node, tmp_path):
    start(procs, tmp_path)
    result = run_trial(ros_node)
    assert result.status == "ok", result.message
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
    from sftb_optimizer.mcap_io import read_messages, read_metadata

    path = result.mcap_path
    recorded = read_messages(path, ["/sftb/controller_state"])
    assert len(recorded) >= 10001
    meta = read_metadata(path)["sftb_trial"]
    assert json.loads(meta["iae"]) == pytest.approx(result.iae, rel=1e-12)
    from pathlib import Path

    from rosbags.highlevel import AnyReader

    values_mcap = [m.message.error_pa for m in recorded]
    values_rosbags = []
    with AnyReader([Path(path)]) as reader:  # the schemas come from the file itself
        conns = [c for c in reader.connections if c.topic == "/sftb/controller_state"]
        for conn, _, raw in reader.messages(connections=conns):
            values_rosbags.append(reader.deserialize(raw, conn.msgtype).error_pa)
    # A watchdog's safe answer after the trial has error NaN (no measurement): NaN == NaN here.
    np.testing.assert_array_equal(values_rosbags, values_mcap)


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
    sent = client.send_goal_async(
        Optimize.Goal(mode="controller", push=True, starts=2),
        feedback_callback=lambda fb: feedback.append(fb.feedback),
    )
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
    assert feedback and any(f.phase == "searching" for f in feedback)
    for kind in ("sensitivity", "convergence"):
        assert list(tmp_path.glob(f"optimize-controller-*-{kind}.png")), kind
    assert list(tmp_path.glob("optimize-controller-*-verify.mcap"))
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
