"""Trials next to a rig: ``sftb-fake-rig`` (not the twin) on UDP and on the virtual CAN bus,
the real ``sftb-bridge``, ``sftb-controller`` (real time), ``sftb-optimizer -p source:=rig``
and ``sftb-trial``, all on the wall clock (no ``/clock``).

Oracles: the chirp the test computes itself from the thesis's Eq. 7 (linear sweep), the
trapezoid rule written out with numpy, rosbags as an independent MCAP reader.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import spin_until
from rosbags.highlevel import AnyReader
from scheduling import realtime, realtime_allowed
from test_bridge_node import Lines, free_udp_port, wait_for

from sftb_optimizer.recording.recorder import DEFAULT_DEPTH

# A rate a slow 2-core machine holds in real time with the recorder beside it. At 2 ms the
# rig, the bridge and the controller under SCHED_FIFO took both cores on a slow day
# (2026-12-24: 16 % of the commands late) and the optimizer got none for 8 s.
PERIOD_S = 0.005
WATCHDOG_PERIODS = 40  # 0.2 s: no false trips under load
KP, KI = 3e-8, 3e-7  # stable at 2e-3 and 5e-3 s (the README's bridge example)
CHIRP = {"f0": 1.0, "f1": 5.0, "amplitude": 1000.0, "offset": 5000.0}
GAIN_PA, OFFSET_PA = 1.0e4, -50.0  # the UDP calibration: Pa = raw * 1e4 - 50


def chirp_args(duration_s: float) -> list[str]:
    return ["--duration", str(duration_s), *(f"--{k}={v}" for k, v in CHIRP.items())]


def reference(t: np.ndarray, duration_s: float) -> np.ndarray:
    """Thesis Eq. 7, linear sweep f0 -> f1 over the duration [Pa]."""
    f0, f1 = CHIRP["f0"], CHIRP["f1"]
    phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) / duration_s * t**2)
    return CHIRP["offset"] + CHIRP["amplitude"] * np.sin(phase)


def start_controller_and_optimizer(procs, ros_node, out_dir: Path, rt: bool = True):
    """The controller (real time where permitted with ``rt``, as the README runs it: the loop
    keeps its period only as well as its least punctual process) and the optimizer on the
    rig."""
    from sftb_msgs.srv import RunTrial

    controller = procs.start(
        "sftb-controller", *(realtime() if rt else []), "--ros-args", "-p", "mode:=realtime",
        "-p", f"period:={PERIOD_S}",
        "-p", f"kp:={KP}", "-p", f"ki:={KI}", "-p", f"watchdog_periods:={WATCHDOG_PERIODS}",
    )  # fmt: skip
    procs.start(
        "sftb-optimizer", "--ros-args", "-p", "source:=rig", "-p", f"period:={PERIOD_S}",
        "-p", f"out_dir:={out_dir}",
    )  # fmt: skip
    service = ros_node.create_client(RunTrial, "/sftb/optimizer/run_trial")
    spin_until(ros_node, service.service_is_ready, 90, what="the optimizer")
    return Lines(controller.stderr)


def run(procs, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout,
                          env=procs.env)  # fmt: skip


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def check_rig_recording(result: dict, duration_s: float) -> None:
    """The MCAP of an ``ok`` rig trial, read with rosbags: wall-clock log times, no /clock,
    a controller state for every load-cell sample of the trial, and the indices of those
    states. (How many samples the fake rig sends depends on the machine's load: a late rig
    skips samples, see :mod:`sftb_sim.fake_rig`.)"""
    path = Path(result["mcap_path"])
    with AnyReader([path]) as reader:
        topics = {c.topic for c in reader.connections}
        assert "/clock" not in topics
        assert {"/sftb/load_cell", "/sftb/command", "/sftb/controller_state"} <= topics
        states, samples = [], []
        for conn, log_ns, raw in reader.messages(
            [
                c
                for c in reader.connections
                if c.topic in ("/sftb/controller_state", "/sftb/load_cell")
            ]
        ):
            msg = reader.deserialize(raw, conn.msgtype)
            # One time base, the wall clock: logged when the recorder received it, after the
            # bridge stamped the sample (same machine clock), and before the recorder's queue
            # of DEFAULT_DEPTH samples would have overflowed (a reader starved of CPU lags by
            # seconds: 5.0 s once on a loaded 2-core machine; every sample is checked below).
            assert 0 <= log_ns - stamp_ns(msg) < DEFAULT_DEPTH * PERIOD_S * 1e9
            (states if conn.topic.endswith("state") else samples).append(msg)
    now_ns = time.time_ns()
    assert all(now_ns - 600e9 < stamp_ns(m) <= now_ns for m in states)  # wall, not trial, time
    r0 = reference(np.zeros(1), duration_s)[0]
    # The trial: from the state whose reference is the chirp's start, for the duration.
    firsts = [i for i, m in enumerate(states) if m.fault_code == 0 and m.reference_pa == r0]
    for i in firsts:
        t0 = stamp_ns(states[i])
        window = [m for m in states[i:] if 0 <= stamp_ns(m) - t0 <= duration_s * 1e9]
        t = np.array([(stamp_ns(m) - t0) * 1e-9 for m in window])
        r = np.array([m.reference_pa for m in window])
        if np.allclose(r, reference(t, duration_s), rtol=0, atol=1e-6):
            break
    else:
        raise AssertionError("no state of the recording starts the trial's chirp")
    e = np.array([m.error_pa for m in window])
    assert len(window) == result["samples"]
    # One state per sample, in order; samples a loaded machine loses are missing, never
    # doubled.
    assert np.all(np.diff(t) > 0)
    # Stamped on the rig's sample clock (its counter, UDP and CAN alike): whole periods apart,
    # within the 10 % the bridge's anchor may move when a sample arrives early.
    periods = np.diff(t) / PERIOD_S
    assert np.all(np.abs(periods - np.rint(periods)) < 0.1), periods
    in_trial = {stamp_ns(m): m.fluid_pressure for m in samples
                if 0 <= stamp_ns(m) - t0 <= duration_s * 1e9}  # fmt: skip
    assert {stamp_ns(m): m.measurement_pa for m in window} == in_trial  # every sample
    assert len(window) > 0.25 * (duration_s / PERIOD_S + 1)  # the trial ran
    iae = float(np.sum(0.5 * np.diff(t) * (np.abs(e[1:]) + np.abs(e[:-1]))))
    assert result["iae"] == pytest.approx(iae, rel=1e-12)
    assert np.allclose(e, r - np.array([m.measurement_pa for m in window]), rtol=0, atol=1e-9)


def check_mcap_readable(path: str) -> dict[str, int]:
    from sftb_optimizer.recording.mcap_read import summarize

    summary = summarize(path)  # raises unless footer, summary and indexes are intact
    with AnyReader([Path(path)]) as reader:
        assert reader.message_count == summary.message_count
    return {t.topic: t.count for t in summary.topics}


def test_udp_rig_trial_recorded_on_the_wall_clock_and_a_lost_rig_aborts(procs, ros_node, tmp_path):
    bridge_port = free_udp_port()
    # Real time as in the README where permitted: on this loaded machine an ordinary fake
    # rig skipped 5.6 % of its 2-ms instants once (a trial lacking > 5 % fails).
    rt = realtime()
    rig = procs.start(
        "sftb-fake-rig", *rt, "--port", "0", "--bridge-port", str(bridge_port), "--period",
        str(PERIOD_S), "--io-delay", "0.0002", "--pressure-gain", str(GAIN_PA),
        "--pressure-offset", str(OFFSET_PA),
    )  # fmt: skip
    ready = json.loads(rig.stdout.readline())["ready"]
    bridge = procs.start(
        "sftb-bridge", *rt, "--ros-args", "-p", "adapter:=udp", "-p", f"period:={PERIOD_S}",
        "-p", f"udp_bind_port:={bridge_port}", "-p", f"udp_peer_port:={ready['port']}",
        "-p", f"pressure_gain:={GAIN_PA}", "-p", f"pressure_offset:={OFFSET_PA}",
        "-p", f"watchdog_periods:={WATCHDOG_PERIODS}",
        "-p", f"command_watchdog_periods:={WATCHDOG_PERIODS}", "-p", "stats_period_s:=0.0",
    )  # fmt: skip
    bridge_log = Lines(bridge.stderr)
    controller_log = start_controller_and_optimizer(procs, ros_node, tmp_path)

    out = run(procs, "sftb-trial", *chirp_args(1.0), "--trial-id", "rig-ok", "--json")
    assert out.returncode == 0, out.stdout + out.stderr
    result = json.loads(out.stdout)
    assert result["status"] == "ok" and result["source"] == "rig", result["message"]
    check_rig_recording(result, 1.0)

    # No model of the rig: a co-design says what is missing instead of waiting for a twin.
    out = run(procs, "sftb-optimize", "--mode", "controller", "--timeout", "60")
    assert out.returncode == 1, out.stdout + out.stderr
    assert "no model of the rig: start sftb-optimizer with -p model_file:=FILE" in out.stdout

    # The rig dies 0.5 s into a 3-s trial: the bridge commands the safe value, the
    # controller's watchdog reports it, the trial ends aborted with that reason.
    profiles = controller_log.text().count("profile linear")
    trial = procs.start("sftb-trial", *chirp_args(3.0), "--trial-id", "rig-lost")
    wait_for(lambda: controller_log.text().count("profile linear") > profiles, 60, "the trial")
    time.sleep(0.5)
    os.killpg(rig.pid, signal.SIGKILL)
    stdout, stderr = trial.communicate(timeout=120)
    assert trial.returncode == 1, stdout + stderr
    assert "(rig): aborted:" in stdout
    assert "no measurement for 0.2 s" in stdout  # the controller's watchdog, quoted
    wait_for(lambda: "rig_silent: no sample from the rig for 0.2 s" in bridge_log.text(), 10,
             "the bridge's watchdog")  # fmt: skip
    assert "actuator commanded to its safe value (0 raw)" in bridge_log.text()
    from sftb_optimizer.recording.mcap_read import read_metadata

    path = str(tmp_path / "rig-lost.mcap")
    counts = check_mcap_readable(path)
    assert counts["/sftb/controller_state"] > 0  # the loop before the kill
    meta = read_metadata(path)["sftb_trial"]
    assert meta["status"] == "aborted" and "no measurement" in meta["message"]


@pytest.fixture
def fast_thread_switch():
    """The test process switches Python threads every 0.2 ms (5 ms by default)."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(2e-4)
    yield
    sys.setswitchinterval(before)


def test_can_rig_trial_on_the_virtual_bus(procs, ros_node, ros_env, tmp_path, fast_thread_switch):
    """The same rig class on python-can's virtual bus, with the bridge in this process (a
    virtual bus links buses of one process only), both at the README's ``--rt-priority 50``.

    Without it the rig's sample clock skipped 12 % of its 2-ms instants on this loaded 2-core
    machine (p99 lateness 39 ms: the test process preempted by others), 6.4 % with only the
    rig's thread real-time (it then waits for the GIL held by a preempted ordinary thread),
    0.2 % with the rig, the bridge's reader and its executor real-time (max 5 ms late: the
    GIL's switch interval; measured 2026-12-18). The rig's thread then still waited for the
    GIL behind the bridge's threads: 5.4 % of its instants skipped on an idle machine on
    2026-12-24. A real rig is another machine, so the process switches threads every 0.2 ms
    while the rig shares it (:func:`fast_thread_switch`)."""
    if not realtime_allowed():
        pytest.skip("the rig's and the bridge's threads need SCHED_FIFO, not permitted here")
    import can
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from sftb_sim.bridge.node import BridgeNode
    from sftb_sim.fake_rig import FAKE_RIG_DEFAULTS, CanLayout, CanTransport, FakeRig, RigPhysics

    channel = f"rig-test-{os.getpid()}-{time.monotonic_ns()}"
    bridge_bus = can.Bus(interface="virtual", channel=channel)
    rig_bus = can.Bus(interface="virtual", channel=channel)
    layout = CanLayout()
    params = {
        **layout.bridge_parameters(),
        "period": PERIOD_S,
        "watchdog_periods": WATCHDOG_PERIODS,
        "command_watchdog_periods": WATCHDOG_PERIODS,
        "command_raw_min": -10.0,
        "command_raw_max": 10.0,
        "stats_period_s": 0.0,
    }
    context = Context()
    stop = threading.Event()
    rig = FakeRig(RigPhysics(FAKE_RIG_DEFAULTS, PERIOD_S, seed=1), CanTransport(rig_bus, layout))
    # The threads started here (DDS's, the bridge's reader, its executor, the rig's sample
    # clock) inherit SCHED_FIFO 50, as the README's processes; the processes started after
    # (controller, optimizer, sftb-trial) run as ordinary processes (see below)
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    try:
        rclpy.init(context=context, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
        bridge = BridgeNode(
            "bridge", "/sftb", can_bus=bridge_bus, context=context,
            parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
        )  # fmt: skip
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(bridge.node)

        def spin() -> None:
            while not stop.is_set():
                executor.spin_once(timeout_sec=0.02)

        spinner = threading.Thread(target=spin, daemon=True)
        bridge.start()
        spinner.start()
        rig.start()
    finally:
        os.sched_setscheduler(0, policy, param)
    try:
        # An ordinary controller: this process's real-time threads (the bridge's and the
        # rig's) already take about one core, and with a real-time controller beside them the
        # optimizer got so little CPU on a loaded 2-core machine that it answered nothing for
        # 8 s (its first plot's matplotlib import took more than 20 s).
        start_controller_and_optimizer(procs, ros_node, tmp_path, rt=False)
        out = run(procs, "sftb-trial", *chirp_args(1.0), "--trial-id", "can-ok", "--json")
        clock = f"the rig: {rig.samples} samples sent, {rig.skipped} instants skipped (late)"
        print(clock)
        assert out.returncode == 0, out.stdout + out.stderr + clock
        result = json.loads(out.stdout)
        assert result["status"] == "ok", (result["message"], clock)
        check_rig_recording(result, 1.0)
        assert rig.commands >= result["samples"]
        assert math.isfinite(result["iae"])
    finally:
        rig.stop()
        stop.set()
        spinner.join(timeout=5)
        executor.shutdown()
        bridge.close()
        rig_bus.shutdown()
        context.try_shutdown()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["-p", "model_file:=/nonexistent.yaml"], "model_file: only with source:=rig"),
        (["-p", "source:=rig", "-p", "model_file:=/nonexistent.yaml"],
         "model_file: [Errno 2] No such file or directory: '/nonexistent.yaml'"),
    ],
)  # fmt: skip
def test_a_bad_model_file_exits_1_naming_it(procs, args, message):
    proc = procs.start("sftb-optimizer", "--ros-args", *args)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err
    assert message in err and "Traceback" not in err
