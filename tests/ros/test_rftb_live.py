"""The RFTB through ROS: the chain twin's channels in lockstep, one controller per channel, the
disturbance-rejection trial through sftb-optimizer against the offline figures."""

from __future__ import annotations

import json
import math
import subprocess

import pytest
from conftest import spin_until

from sftb_optimizer.cli.up import RFTB_GAINS, RFTB_PERIOD_S
from sftb_optimizer.design.disturbance import DisturbanceTrial, simulate_disturbance_trial
from sftb_optimizer.ros.live import wait_known_by
from sftb_sim.chain import (
    PeriodicDisturbance,
    StepDisturbance,
    load_description,
)

pytestmark = pytest.mark.sim_time

PERIOD_S = RFTB_PERIOD_S  # the RFTB's loop is slow ("tenths of a second")
KP, KI = RFTB_GAINS  # the description's nominal gains, stable at this period
SEED = 5
CHANNELS = ("left", "right")
#: 1.0 s of simulated time (1001 samples per channel): the steady window is one revolution at
#: 80 RPM (0.75 s) after the sample enters at 0.2 s.
TRIAL = DisturbanceTrial(
    reference_pa=1e5,
    duration_s=1.0,
    signals={
        "sample_entry": StepDisturbance(time_s=0.2, height=1e-4),
        "roller_runout": PeriodicDisturbance(rpm=80.0, amplitude=2e-5),
    },
    noise_seed=SEED,
)
FIGURES = (
    "steady_state_error_pa", "steady_std_pa", "rotation_amplitude_pa", "peak_deviation_pa",
    "recovery_time_s", "band_pa", "event_time_s", "window_s",
)  # fmt: skip


def start_twin(procs, run_steps: int = 1):
    return procs.start(
        "sftb-twin", "--ros-args", "-p", "model:=rftb", "-p", f"period:={PERIOD_S}",
        "-p", f"seed:={SEED}", "-p", f"run_steps:={run_steps}",
    )  # fmt: skip


def start_controllers(procs, kp: float = KP, ki: float = KI):
    for channel in CHANNELS:
        procs.start(
            "sftb-controller", "--namespace", f"/sftb/{channel}", "--ros-args",
            "-p", f"kp:={kp}", "-p", f"ki:={ki}", "-p", f"period:={PERIOD_S}",
        )  # fmt: skip


def latched():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )  # fmt: skip


def test_disturbance_trial_through_ros_reproduces_the_offline_figures(procs, ros_node, tmp_path):
    from sftb_msgs.msg import DisturbanceSignal
    from sftb_msgs.srv import RunDisturbanceTrial

    start_twin(procs, run_steps=0)  # running freely before the trial, as a user starts it
    start_controllers(procs)
    procs.start(
        "sftb-optimizer", "--ros-args", "-p", f"out_dir:={tmp_path}", "-p", f"period:={PERIOD_S}"
    )
    client = ros_node.create_client(RunDisturbanceTrial, "/sftb/optimizer/run_disturbance_trial")
    spin_until(ros_node, client.service_is_ready, what="the optimizer's disturbance service")
    # Its answer is dropped unless the optimizer has matched our client (what the CLIs wait
    # for too): two fresh-clone runs waited 180 s for an answer that never came.
    wait_known_by(ros_node, lambda *a: spin_until(ros_node, *a), "/sftb/optimizer", 60.0)
    request = RunDisturbanceTrial.Request(trial_id="rftb1")
    TRIAL.fill_msg(request.profile, DisturbanceSignal)
    future = client.call_async(request)
    spin_until(ros_node, future.done, 180, what="the disturbance trial")
    result = future.result().result
    assert result.status == "ok", result.message
    assert result.model == "rftb" and [c.channel for c in result.channels] == list(CHANNELS)

    offline = simulate_disturbance_trial(
        load_description("rftb"), KP, KI, TRIAL, period_s=PERIOD_S, delay=1
    )
    for live in result.channels:
        expected = offline.channels[live.channel]
        assert live.samples == 1001 and live.faults == 0 and live.kp == KP
        for name in FIGURES:
            assert getattr(live, name) == pytest.approx(
                getattr(expected.metrics, name), rel=1e-6
            ), (live.channel, name)
        assert live.iae == pytest.approx(expected.errors.iae, rel=1e-6)
    # The channels have their own noise (seed + i), so their figures differ.
    assert result.channels[0].steady_state_error_pa != result.channels[1].steady_state_error_pa
    assert math.isfinite(result.channels[0].recovery_time_s)

    # Both channels' samples are in the recording; the plot is next to it.
    from sftb_optimizer.recording.mcap_read import read_messages, read_metadata

    for channel in CHANNELS:
        states = read_messages(result.mcap_path, [f"/sftb/{channel}/controller_state"])
        stamps = sorted({m.log_time_ns for m in states})  # the trial's only
        assert stamps == [k * 1_000_000 for k in range(1001)], channel
    from pathlib import Path

    from recording_checks import check_recording

    loop = ["/clock"] + [f"/sftb/{c}/{t}" for c in CHANNELS
                         for t in ("load_cell", "command", "controller_state")]  # fmt: skip
    check_recording(Path(result.mcap_path), (0, 1000 * 1_000_000), dict.fromkeys(loop, 1001))
    meta = read_metadata(result.mcap_path)["sftb_trial"]
    assert json.loads(meta["trial"])["signals"]["roller_runout"]["rpm"] == 80.0
    assert result.plot_path.endswith("rftb1.png")
    assert (tmp_path / "rftb1.png").stat().st_size > 10_000

    # The CLI runs the same trial and prints the same figures.
    out = subprocess.run(
        ["sftb-disturbance", "--reference-pa", "1e5", "--duration", "1.0", "--seed", str(SEED),
         "--step", "sample_entry=0.2:1e-4", "--periodic", "roller_runout=80:2e-5", "--json"],
        capture_output=True, text=True, timeout=180, env=procs.env,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    printed = json.loads(out.stdout)
    assert printed["status"] == "ok"
    left = printed["channels"][0]
    assert left["peak_deviation_pa"] == result.channels[0].peak_deviation_pa


def test_channel_parameters_gains_and_signals_are_validated(procs, ros_node):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    from sftb_msgs.msg import ChainParameters, DisturbanceSignal
    from sftb_msgs.srv import ResetTwin

    start_twin(procs)
    start_controllers(procs)
    seen: dict[str, list] = {c: [] for c in CHANNELS}
    for channel in CHANNELS:
        ros_node.create_subscription(
            ChainParameters, f"/sftb/{channel}/chain_parameters", seen[channel].append, latched()
        )
    spin_until(ros_node, lambda: all(seen.values()), what="both channels' chain parameters")
    left = dict(zip(seen["left"][-1].names, seen["left"][-1].values, strict=True))
    assert left["k_roller"] == 2e4 and seen["left"][-1].model == "rftb"

    # A channel's spring rate is a parameter <channel>.<name>, validated by the chain model.
    params = ros_node.create_client(SetParameters, "/sftb/twin/set_parameters")
    spin_until(ros_node, params.service_is_ready, what="the twin's parameters")

    def set_param(name: str, value: float):
        val = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
        future = params.call_async(
            SetParameters.Request(parameters=[Parameter(name=name, value=val)])
        )
        spin_until(ros_node, future.done, what="the parameter verdict")
        return future.result().results[0]

    bad = set_param("left.k_roller", -1.0)
    assert not bad.successful and "k_roller" in bad.reason and "> 0" in bad.reason
    assert set_param("right.k_roller", 1.5e4).successful
    spin_until(ros_node, lambda: 1.5e4 in seen["right"][-1].values, what="the softer right roller")
    assert dict(zip(seen["left"][-1].names, seen["left"][-1].values, strict=True)) == left

    # Each channel's controller checks gains against that channel's model.
    def gains(channel: str, kp: float, ki: float) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["sftb-gains", "--controller", f"/sftb/{channel}/controller", "set",
             "--kp", str(kp), "--ki", str(ki)],
            capture_output=True, text=True, timeout=60, env=procs.env,
        )  # fmt: skip

    spin_until(
        ros_node,
        lambda: ros_node.count_subscribers("/sftb/left/chain_parameters") >= 2,
        what="the left controller's model subscription",
    )
    out = gains("left", 1e-4, 1e-3)
    assert out.returncode == 1 and "closed loop unstable" in out.stdout, out.stdout + out.stderr
    out = gains("left", 1e-5, 1e-3)
    assert out.returncode == 0 and "applied" in out.stdout, out.stdout + out.stderr

    # The twin refuses signals its description does not allow, and keeps running.
    reset = ros_node.create_client(ResetTwin, "/sftb/twin/reset")
    spin_until(ros_node, reset.service_is_ready, what="the twin's reset")
    fast = DisturbanceSignal(name="roller_runout", kind="periodic", rpm=120.0, amplitude=1e-5)
    for signal, reason in ((fast, "max_rpm"), (DisturbanceSignal(name="x", kind="step"), "x")):
        future = reset.call_async(ResetTwin.Request(disturbances=[signal]))
        spin_until(ros_node, future.done, what="the reset verdict")
        answer = future.result()
        assert not answer.success and reason in answer.message, answer.message


def test_sftb_twin_refuses_disturbances(procs, ros_node):
    from sftb_msgs.msg import DisturbanceSignal
    from sftb_msgs.srv import ResetTwin

    procs.start("sftb-twin", "--ros-args", "-p", "run_steps:=1")
    reset = ros_node.create_client(ResetTwin, "/sftb/twin/reset")
    spin_until(ros_node, reset.service_is_ready, what="the twin's reset")
    step = DisturbanceSignal(name="sample_entry", kind="step", time_s=0.1, height=1e-4)
    future = reset.call_async(ResetTwin.Request(disturbances=[step]))
    spin_until(ros_node, future.done, what="the reset verdict")
    assert not future.result().success and "no disturbance inputs" in future.result().message
