"""One loop per namespace, honest results, bounded requests (issues 12 and 13), with the
real entry points and rogue nodes of the test's own."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import numpy as np
import pytest
from conftest import spin_until
from test_bridge_node import Lines, wait_for

THESIS = (1.4e-6, 3.3e-5)  # unstable on the deployed loop (GM -7.6 dB)
SAFE = (5e-8, 5e-7)  # GM 21.7 dB, PM 83 deg on the deployed loop
TWIN = ("sftb-twin", "--ros-args", "-p", "run_steps:=1")


def controller(kp: float, ki: float) -> tuple[str, ...]:
    return ("sftb-controller", "--ros-args", "-p", f"kp:={kp}", "-p", f"ki:={ki}")


def optimizer(tmp_path) -> tuple[str, ...]:
    return ("sftb-optimizer", "--ros-args", "-p", f"out_dir:={tmp_path}")


def trial_cli(procs, *args: str, timeout: float = 120.0) -> tuple[subprocess.Popen, str, str]:
    proc = procs.start("sftb-trial", *args)
    out, err = proc.communicate(timeout=timeout)
    return proc, out, err


def request_trial(node, trial_id: str, duration_s: float = 0.2):
    """Send a RunTrial request; returns the future."""
    from sftb_controller.chirp import thesis_chirp
    from sftb_msgs.srv import RunTrial

    client = node.create_client(RunTrial, "/sftb/optimizer/run_trial")
    spin_until(node, client.service_is_ready, what="the optimizer")
    req = RunTrial.Request(trial_id=trial_id)
    thesis_chirp().fill_msg(req.profile)
    req.profile.duration = duration_s
    return client.call_async(req)


def under_way(node, states: list, future=None) -> None:
    """Spin until ``states`` (controller_state messages) show a trial past 1 ms; with the
    trial's ``future``, fail saying why if the trial ended first."""

    def ended() -> bool:
        return future is not None and future.done()

    spin_until(
        node,
        lambda: ended() or any(s.header.stamp.nanosec > 1_000_000 for s in states),
        60,
        what="a trial under way",
    )
    if ended():
        result = future.result().result
        pytest.fail(f"trial {result.trial_id} ended before it ran: {result.status}: "
                    f"{result.message}")  # fmt: skip


def run_trial(node, trial_id: str, duration_s: float = 0.2, timeout_s: float = 60.0):
    future = request_trial(node, trial_id, duration_s)
    spin_until(node, future.done, timeout_s, what=f"trial {trial_id}")
    return future.result().result


def test_unstable_gains_never_end_ok_and_a_second_twin_exits(procs, ros_node, tmp_path):
    """The issue's scenario: the controller starts with the thesis's gains before any twin
    (no model to check them against); the trial must not be ok."""
    from rosbags.highlevel import AnyReader

    ctl = procs.start(*controller(*THESIS))
    spin_until(
        ros_node,
        lambda: ("controller", "/sftb") in ros_node.get_node_names_and_namespaces(),
        what="the controller",
    )
    first = procs.start(*TWIN)
    procs.start(*optimizer(tmp_path))

    proc, out, err = trial_cli(procs, "--duration", "0.2", "--trial-id", "thesis", "--json")
    assert proc.returncode == 1, (out, err)
    result = json.loads(out)
    assert result["status"] in ("unstable", "aborted"), result
    if result["status"] == "unstable":  # the controller ran the gains: the samples say so
        assert result["diverged"] and "diverged" in result["message"]
        assert "unstable" in err and "thesis" in err and result["mcap_path"] in err
        # Oracle: the recorded controller states, read by rosbags (independent reader).
        path = tmp_path / "thesis.mcap"
        with AnyReader([path]) as reader:
            conns = [c for c in reader.connections if c.topic == "/sftb/controller_state"]
            states = {}
            for conn, t, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                states.setdefault(t, msg)
        sat = np.array([states[k].saturated for k in sorted(states)][: result["samples"]])
        assert result["saturated_fraction"] == pytest.approx(sat.mean(), abs=2e-3)
        assert result["saturated_fraction"] > 0.05
        from sftb_optimizer.recording.mcap_read import read_metadata

        meta = read_metadata(str(path))
        meta = next(iter(meta.values())) if "status" not in meta else meta
        assert meta["status"] == "unstable"
    elif ctl.poll() is None:  # a controller that re-checks its gains on the model faults
        assert "FAULT_GAINS_UNSAFE" in result["message"], result
    else:  # the twin's model came within the controller's start-up: its gains refused, exit 1
        assert ctl.wait(timeout=10) == 1
        assert "sftb-controller" in ctl.stderr.read()

    # A second twin in the namespace refuses to start, naming the first; the first (still
    # within its own 10-s watch for a second loop) keeps running.
    second = procs.start(*TWIN)
    _, err = second.communicate(timeout=60)
    assert second.returncode == 1, err
    assert "another node publishes /sftb/load_cell: /sftb/twin" in err
    assert first.poll() is None, "the running twin was stopped by the newcomer"


#: A live process that publishes a load_cell and never answers (its node is not spun): what a
#: twin on a loaded machine looks like to a newcomer's probe, made certain.
SILENT_PUBLISHER = """
import time
from sftb_sim.rosutil import apply_network_defaults
apply_network_defaults()
import rclpy
from sensor_msgs.msg import FluidPressure
rclpy.init()
node = rclpy.create_node("silent", namespace="/sftb")
pub = node.create_publisher(FluidPressure, "/sftb/load_cell", 10)
print("ready", flush=True)
time.sleep(600)
"""


def test_a_twin_refuses_a_live_publisher_that_cannot_answer_and_starts_once_it_is_killed(
    procs, ros_node
):
    """The newcomer's probe gets no answer from a publisher whose process runs: a live loop
    all the same, so the twin refuses, naming it (it used to start beside it, taking the
    silence for a killed process). Once it is killed, the twin starts."""
    silent = procs.python("-c", SILENT_PUBLISHER)
    assert silent.stdout.readline().strip() == "ready", silent.stderr.read()
    spin_until(
        ros_node,
        lambda: ros_node.get_publishers_info_by_topic("/sftb/load_cell"),
        what="the silent publisher's load_cell",
    )
    refused = procs.start(*TWIN)
    _, err = refused.communicate(timeout=60)
    assert refused.returncode == 1, err
    assert "another node publishes /sftb/load_cell: /sftb/silent, whose process is alive" in err

    silent.kill()
    silent.wait(timeout=10)
    twin = procs.start(*TWIN)
    lines = Lines(twin.stderr)
    wait_for(lambda: "twin up" in lines.text(), 60, "the twin's start after the kill")
    assert twin.poll() is None


def test_a_rogue_command_writer_is_named_and_the_loop_put_to_rest(procs, ros_node, tmp_path):
    import rclpy
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ActuatorCommand, ControllerState
    from sftb_sim.rosutil import sample_qos

    twin = procs.start(*TWIN)
    ctl_log = Lines(procs.start(*controller(*SAFE)).stderr)
    procs.start(*optimizer(tmp_path))
    assert run_trial(ros_node, "before").status == "ok"

    samples: list = []
    ros_node.create_subscription(FluidPressure, "/sftb/load_cell", samples.append, sample_qos())
    states: list = []
    ros_node.create_subscription(ControllerState, "/sftb/controller_state", states.append, 100)
    # A rogue node of our own starts publishing on the command topic during a trial.
    future = request_trial(ros_node, "rogue", duration_s=2.0)
    under_way(ros_node, states, future)
    rogue = rclpy.create_node("node", namespace="/rogue", context=ros_node.context)
    pub = rogue.create_publisher(ActuatorCommand, "/sftb/command", sample_qos())
    try:
        spin_until(ros_node, future.done, 60, what="the trial's end")
        result = future.result().result
        assert result.status == "aborted", result.message
        assert "second publisher on /sftb/command: /rogue/node" in result.message
        assert result.trial_id == "rogue"

        # The loop at rest: the twin holds (nothing but sample 0 again), the controller's
        # reference cleared (rest: its reference at 0 Pa).
        time.sleep(0.5)
        samples.clear()
        states.clear()
        end = time.monotonic() + 1.0
        spin_until(ros_node, lambda: time.monotonic() > end, what="a second of the loop")
        stamps = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in samples}
        assert stamps <= {0}, sorted(stamps)[:5]
        assert all(s.reference_pa == 0.0 for s in states)
        pub.publish(ActuatorCommand(command_v=1e6))
    finally:
        rogue.destroy_node()
    # The controller holds its safe value while the graph lists the rogue, and looks every
    # GRAPH_CHECK_PERIOD_S: the loop runs again once the rogue is gone and it has looked.
    spin_until(
        ros_node,
        lambda: "node" not in {i.node_name for i in ros_node.get_publishers_info_by_topic(
            "/sftb/command")},
        30,
        what="the rogue off the graph",
    )  # fmt: skip
    wait_for(lambda: "foreign publishers gone" in ctl_log.text(), 30,
             "the controller's word that the rogue is gone")  # fmt: skip

    # A twin stopped (SIGSTOP) during a trial: the trial aborts (stalled), the loop is put to
    # rest, and SIGCONT does not resume the aborted chirp.
    states.clear()
    future = request_trial(ros_node, "stopped", duration_s=2.0)
    under_way(ros_node, states, future)
    twin.send_signal(signal.SIGSTOP)
    try:
        spin_until(ros_node, future.done, 60, what="the stalled trial's end")
    finally:
        twin.send_signal(signal.SIGCONT)
    assert future.result().result.status == "aborted"
    end = time.monotonic() + 1.5  # the twin works off what queued while it was stopped
    spin_until(ros_node, lambda: time.monotonic() > end, what="the twin resumed")
    samples.clear()
    end = time.monotonic() + 1.0
    spin_until(ros_node, lambda: time.monotonic() > end, what="a second of the loop")
    stamps = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in samples}
    assert stamps <= {0}, sorted(stamps)[:5]

    twin.send_signal(signal.SIGINT)
    _, err = twin.communicate(timeout=10)
    assert "second publisher on /sftb/command: /rogue/node" in err


def test_bad_requests_are_refused_and_the_optimizer_lives(procs, ros_node, tmp_path):
    from rclpy.action import ActionClient

    from sftb_msgs.action import Optimize

    twin = procs.start(*TWIN)
    procs.start(*controller(*SAFE))
    opt = procs.start(*optimizer(tmp_path))
    for bad in ("no/such/dir/x", "x" * 300, "/abs/path"):
        result = run_trial(ros_node, bad)
        assert result.status == "failed" and "trial_id:" in result.message, result.message
    assert not list(tmp_path.glob("**/x*")) and not (tmp_path / "no").exists()
    assert run_trial(ros_node, "once").status == "ok"
    again = run_trial(ros_node, "once")
    assert (
        again.status == "failed"
        and "taken" in again.message
        and "never overwritten" in (again.message)
    )
    long = run_trial(ros_node, "long", duration_s=1e6)
    assert long.status == "failed" and "duration: at most 60 s" in long.message

    client = ActionClient(ros_node, Optimize, "/sftb/optimizer/optimize")
    spin_until(ros_node, client.server_is_ready, what="the optimize action")
    sent = client.send_goal_async(Optimize.Goal(mode="controller", starts=4294967295))
    spin_until(ros_node, sent.done, what="the goal's answer")
    done = sent.result().get_result_async()
    spin_until(ros_node, done.done, 30, what="the goal's result")
    res = done.result().result.result
    assert res.status == "failed" and "starts: must be 1 to 256" in res.message
    assert opt.poll() is None

    # The twin gone before a trial: reported within PARTNER_S (4 s) of the request, plus
    # the optimizer's own checks before it.
    twin.send_signal(signal.SIGINT)
    twin.wait(timeout=10)
    started = time.monotonic()
    result = run_trial(ros_node, "twinless")
    assert time.monotonic() - started < 5.0
    assert result.status == "aborted" and "no twin" in result.message
    assert "/sftb/twin/reset" in result.message and "sftb-twin" in result.message

    # sftb-trial notices a killed optimizer within seconds (SERVER_SILENCE_S), not at its
    # --timeout: the optimizer is killed while the CLI waits on it.
    from sftb_msgs.msg import ControllerState

    states: list = []
    ros_node.create_subscription(ControllerState, "/sftb/controller_state", states.append, 100)
    procs.start(*TWIN)
    cli = procs.start("sftb-trial", "--duration", "30", "--timeout", "300")
    under_way(ros_node, states)
    opt.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    _, err = cli.communicate(timeout=60)
    assert cli.returncode == 2, err
    assert time.monotonic() - killed < 8.0 + 3.0, err
    assert "/sftb/optimizer" in err and "no result" in err
