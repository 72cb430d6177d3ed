"""Twin + controller as real processes in lockstep: offline figures back, live gain changes."""

from __future__ import annotations

import json
import math
import signal
import subprocess

import numpy as np
import pytest
from conftest import LOOP_KI as KI
from conftest import LOOP_KP as KP
from conftest import spin_until

from sftb_controller.chirp import thesis_chirp
from sftb_optimizer.design.metrics import error_metrics
from sftb_optimizer.ros.live import LoopClient

SEED = 7


def test_lockstep_trial_reproduces_the_offline_figure(procs, ros_node, twin_loop):
    twin_loop(twin=("-p", f"seed:={SEED}"))
    client = LoopClient(ros_node)
    client.wait_ready()
    trial = client.run_trial(thesis_chirp(noise_seed=SEED), period_s=1e-4)
    live = error_metrics(trial.t, trial.e)
    offline = subprocess.run(
        ["sftb-codesign", "evaluate", "--loop", "deployed", "--period", "1e-4", "--delay", "1",
         "--seed", str(SEED), "--set", f"kp={KP}", "--set", f"ki={KI}", "--json"],
        capture_output=True, text=True, timeout=120, env=procs.env,
    )  # fmt: skip
    assert offline.returncode == 0, offline.stderr
    figures = json.loads(offline.stdout)
    assert trial.faults == 0 and len(trial.t) == 10001, trial.first_fault
    for name in ("iae", "ise", "itae", "itse"):
        assert getattr(live, name) == pytest.approx(figures[name], rel=1e-6), name
    # A second trial with the same seed starts identically: the same samples exactly.
    again = client.run_trial(thesis_chirp(noise_seed=SEED), period_s=1e-4)
    np.testing.assert_array_equal(again.e, trial.e)


def gains_cli(procs, node, *args: str) -> subprocess.CompletedProcess:
    """Run ``sftb-gains ARGS`` while spinning ``node`` (its subscriptions keep up with the
    loop: unspun for the CLI's few seconds, a 10 000-deep reader of the loop's 10-kHz stream
    loses samples)."""
    proc = subprocess.Popen(
        ["sftb-gains", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=procs.env,
    )  # fmt: skip
    try:
        spin_until(node, lambda: proc.poll() is not None, 60, "sftb-gains")
    finally:
        if proc.poll() is None:
            proc.kill()
    out, err = proc.communicate()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_live_gain_change_is_bumpless_and_bad_gains_are_rejected(
    procs, ros_node, twin_loop, tmp_path
):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from test_mcap_record import read_until_subscribed

    from sftb_msgs.msg import ControllerState, Setpoint
    from sftb_optimizer.recording.mcap_read import read_messages

    twin_loop(twin=("-p", f"seed:={SEED}"))
    states: list = []
    ros_node.create_subscription(
        ControllerState, "/sftb/controller_state", states.append,
        QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE),
    )  # fmt: skip
    pub = ros_node.create_publisher(Setpoint, "/sftb/reference", 10)
    spin_until(ros_node, lambda: pub.get_subscription_count() > 0, what="the controller")
    pub.publish(Setpoint(pressure_pa=50_000.0))
    spin_until(ros_node, lambda: len(states) > 2000 and states[-1].reference_pa == 50_000.0,
               what="the loop running on the setpoint")  # fmt: skip
    spin_until(ros_node, lambda: ros_node.count_subscribers("/sftb/plant_parameters") > 0,
               what="the controller's plant model subscription")  # fmt: skip
    # The states around the change come from a recording: the loop runs 3 000-4 000 steps/s
    # here, faster than this process's subscriber takes states one by one (it then drops
    # some, seen); sftb-mcap record takes them in batches.
    recording = tmp_path / "change.mcap"
    rec = procs.start("sftb-mcap", "record", "--namespace", "/sftb", "--out", str(recording))
    read_until_subscribed(rec, ["/sftb/controller_state"])

    new_kp, new_ki = 3e-8, 3e-7  # GM 26.1 dB, PM 115 deg
    out = gains_cli(procs, ros_node, "set", "--kp", str(new_kp), "--ki", str(new_ki))
    assert out.returncode == 0 and "applied" in out.stdout, out.stdout + out.stderr
    # 60 s: the test's subscriber can run seconds behind the loop
    spin_until(ros_node, lambda: states[-1].kp == new_kp, 60, "the new gains in use")
    rec.send_signal(signal.SIGINT)
    assert rec.wait(timeout=30) == 0
    by_stamp: dict[int, object] = {}  # the first answer per stamp (retransmissions repeat it)
    for m in read_messages(recording, ["/sftb/controller_state"]):
        by_stamp.setdefault(m.log_time_ns, m.message)  # logged on its header stamp
    changed = min(t for t, x in by_stamp.items() if x.kp == new_kp)
    before, after = by_stamp[changed - 100_000], by_stamp[changed]  # the previous sample
    assert before.kp == KP
    jump = after.command_v - before.command_v
    allowed = abs(new_kp * (after.error_pa - before.error_pa)) + abs(new_ki * 1e-4 * after.error_pa)
    naive = abs((new_kp - KP) * after.error_pa)  # the jump without bumpless transfer
    around = [
        (t, by_stamp[t].kp, by_stamp[t].command_v, by_stamp[t].error_pa, by_stamp[t].fault_code)
        for t in range(changed - 400_000, changed + 400_000, 100_000)
        if t in by_stamp
    ]
    assert abs(jump) <= allowed * (1 + 1e-9) + 1e-15, around
    assert naive > 10 * allowed  # the test would see a non-bumpless change

    bad = {
        "nan": (["--kp", "nan", "--ki", "1e-6"], "kp: must be finite"),
        "negative": (["--kp", "1e-7", "--ki=-1e-6"], "ki: must be >= 0"),
        "envelope": (["--kp", "0.5", "--ki", "1e-6"], "outside the gain envelope"),
        "unstable": (["--kp", "1.4e-6", "--ki", "3.3e-5"], "closed loop unstable"),
    }
    for case, (args, reason) in bad.items():
        out = gains_cli(procs, ros_node, "set", *args)
        assert out.returncode == 1, (case, out.stdout, out.stderr)
        assert "rejected" in out.stdout and reason in out.stdout, (case, out.stdout)
    count = len(states)
    spin_until(ros_node, lambda: len(states) > count + 1000, what="the loop still running")
    assert states[-1].kp == new_kp and states[-1].ki == new_ki
    assert all(math.isfinite(s.command_v) for s in states[count:])
    got = gains_cli(procs, ros_node, "get")
    assert got.returncode == 0 and f"kp={new_kp:g}" in got.stdout and f"ki={new_ki:g}" in got.stdout


def test_ctrl_c_mid_loop_ends_both_nodes_cleanly(procs, ros_node, twin_loop):
    """SIGINT/SIGTERM while the lockstep loop runs at full speed: exit 0 at once, and no
    callback dies on a context shut down under it (rclpy's own handler did that)."""
    import os
    import signal
    import time

    from sftb_msgs.msg import ControllerState
    from sftb_sim.rosutil import sample_qos

    started = twin_loop(twin=("-p", f"seed:={SEED}"))
    twin, ctl = started["twin"], started["controller"]
    states: list = []
    ros_node.create_subscription(
        ControllerState, "/sftb/controller_state", states.append, sample_qos()
    )
    spin_until(ros_node, lambda: len(states) > 2000, what="the loop running")
    for proc, signum in ((ctl, signal.SIGINT), (twin, signal.SIGTERM)):
        t0 = time.monotonic()
        os.killpg(proc.pid, signum)
        assert proc.wait(timeout=5) == 0
        assert time.monotonic() - t0 < 2.0
        err = proc.stderr.read()
        for sign in ("FATAL", "Traceback", "Exception", "context is invalid"):
            assert sign not in err, err


def test_gains_cli_reports_a_missing_controller(procs, ros_node):
    out = gains_cli(procs, ros_node, "--timeout", "1", "get")
    assert out.returncode == 2 and "no controller at /sftb/controller" in out.stderr
