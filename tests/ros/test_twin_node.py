"""sftb-twin as a process: plant changes validated, the lockstep protocol, real-time mode."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import spin_until
from scheduling import realtime


def set_params(node, target: str, **values):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    client = node.create_client(SetParameters, f"{target}/set_parameters")
    spin_until(node, client.service_is_ready, what=f"{target}/set_parameters")
    req = SetParameters.Request()
    for name, value in values.items():
        val = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
        req.parameters.append(Parameter(name=name, value=val))
    future = client.call_async(req)
    spin_until(node, future.done, what="the parameter verdict")
    return future.result().results


def test_plant_changes_are_validated_and_published(procs, ros_node):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from sftb_msgs.msg import PlantParameters

    procs.start("sftb-twin")
    latched = QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )  # fmt: skip
    seen: list = []
    ros_node.create_subscription(PlantParameters, "/sftb/plant_parameters", seen.append, latched)
    spin_until(ros_node, lambda: seen, what="the latched plant parameters")
    assert seen[-1].m1 == pytest.approx(0.280) and seen[-1].model == "sftb"

    (bad,) = set_params(ros_node, "/sftb/twin", m1=-1.0)
    assert not bad.successful and "m1" in bad.reason and "> 0" in bad.reason
    (good,) = set_params(ros_node, "/sftb/twin", k12=53058.0)
    assert good.successful
    spin_until(ros_node, lambda: seen[-1].k12 == 53058.0, what="the new model published")

    # One path for the model: the parameter service, which tells the model in force; the
    # free set_plant_parameters topic is gone (nobody subscribes it).
    from rcl_interfaces.srv import GetParameters

    client = ros_node.create_client(GetParameters, "/sftb/twin/get_parameters")
    spin_until(ros_node, client.service_is_ready, what="the twin's parameter service")
    future = client.call_async(GetParameters.Request(names=["k12", "m1"]))
    spin_until(ros_node, future.done, what="the twin's parameters")
    assert [v.double_value for v in future.result().values] == [53058.0, seen[-1].m1]
    assert ros_node.get_subscriptions_info_by_topic("/sftb/set_plant_parameters") == []


@pytest.mark.parametrize("delay", [0, 1, 3, 10])
def test_lockstep_runs_ahead_by_the_delay_and_retransmits_the_unanswered(procs, ros_node, delay):
    """Sample k + 1 needs only u_{k-d}: d + 1 samples (at most LOCKSTEP_MAX_IN_FLIGHT) go out
    before the first answer, each answer releases one more, and a retransmission repeats
    exactly the unanswered ones."""
    import time

    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ActuatorCommand
    from sftb_sim.contracts import LOCKSTEP_MAX_IN_FLIGHT
    from sftb_sim.rosutil import sample_qos

    period_ns = 100_000
    # The test's node is the twin's controller here (the twin takes no other's commands).
    procs.start("sftb-twin", "--ros-args", "-p", f"delay:={delay}", "-p", "retransmit_s:=0.2",
                "-p", f"controller:={ros_node.get_fully_qualified_name()}")  # fmt: skip
    got: list = []
    received = [0.0]  # when the last sample came [s, monotonic]

    def on_sample(msg) -> None:
        got.append(msg)
        received[0] = time.monotonic()

    ros_node.create_subscription(FluidPressure, "/sftb/load_cell", on_sample, sample_qos())
    pub = ros_node.create_publisher(ActuatorCommand, "/sftb/command", sample_qos())
    spin_until(ros_node, lambda: pub.get_subscription_count() > 0, what="the twin")

    def stamps() -> list[int]:
        return [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in got]

    def settle(seconds: float) -> None:
        end = time.monotonic() + seconds
        spin_until(ros_node, lambda: time.monotonic() > end, what="the twin's next moves")

    out = min(delay + 1, LOCKSTEP_MAX_IN_FLIGHT)
    # Published before we matched: the retransmission brings them.
    spin_until(ros_node, lambda: set(stamps()) >= {k * period_ns for k in range(out)})
    settle(0.5)  # two retransmissions: the same samples, nothing further
    assert set(stamps()) == {k * period_ns for k in range(out)}
    first = {}
    for m, stamp in zip(got, stamps(), strict=True):
        assert first.setdefault(stamp, m.fluid_pressure) == m.fluid_pressure  # same values

    episode = got[0].header.frame_id  # a command answers a sample by echoing its header
    assert episode == "load_cell#1"  # the twin's first episode
    stale = ActuatorCommand(command_v=1e-3)
    stale.header.frame_id = "load_cell#0"  # stamped 0 too, of another episode: not an answer
    pub.publish(stale)
    settle(0.3)
    assert set(stamps()) <= {k * period_ns for k in range(out)}
    for answered in range(2):
        # Between two retransmissions (every 0.2 s, a burst of milliseconds): a burst still
        # arriving would come before the answer's sample.
        spin_until(ros_node, lambda: time.monotonic() - received[0] > 0.03, what="a pause")
        got.clear()
        cmd = ActuatorCommand()
        cmd.header.stamp.nanosec = answered * period_ns
        cmd.header.frame_id = episode
        cmd.command_v = 1e-3
        pub.publish(cmd)
        settle(0.5)  # the next sample at once, then retransmissions of the unanswered
        unanswered = {k * period_ns for k in range(answered + 1, out + answered + 1)}
        assert set(stamps()) == unanswered
        assert stamps()[0] == (out + answered) * period_ns  # released by the answer


def test_realtime_mode_runs_on_the_wall_clock(procs, ros_node):
    import time

    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import FluidPressure

    # Under SCHED_FIFO where permitted, as real-time work runs (README): at normal priority a
    # loaded machine ran the 2-ms timer late enough to miss 13 % of its steps (CI, 2026-12-25).
    procs.start("sftb-twin", *realtime(), "--ros-args", "-p", "mode:=realtime",
                "-p", "period:=0.002")  # fmt: skip
    got: list = []
    ros_node.create_subscription(
        FluidPressure, "/sftb/load_cell", got.append,
        QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE),
    )  # fmt: skip
    spin_until(ros_node, lambda: len(got) > 10, what="real-time samples")
    got.clear()
    t0 = time.monotonic()
    spin_until(ros_node, lambda: time.monotonic() - t0 > 1.0, what="one second")
    assert len(got) <= 520  # 500 Hz on the wall clock, not as fast as it can
    # Stamped with the wall time a period apart, whatever the load: a slow test process
    # receives fewer in its window, so the rate is read from the stamps, not the count.
    stamps = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in got])
    assert abs(stamps[-1] - time.time()) < 1.0  # wall time, not sample index
    # Within 10 %: CI once saw a median of 2.155 ms (a loaded machine runs the timer late).
    assert np.median(np.diff(stamps)) == pytest.approx(0.002, rel=0.1)
    assert stamps[-1] - stamps[0] > 0.5 and len(got) >= 0.9 * (stamps[-1] - stamps[0]) / 0.002


def test_bad_startup_parameters_exit_with_the_reason(procs):
    proc = procs.start("sftb-twin", "--ros-args", "-p", "m2:=-3.0")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "m2" in err


def test_commands_beyond_the_actuator_envelope_are_clipped_and_counted(procs, ros_node):
    """A writer answering with 1e6 V drives the plant exactly as one answering with the
    envelope's edge (10 V), and the twin says how many it clipped."""
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ActuatorCommand
    from sftb_msgs.srv import ResetTwin
    from sftb_sim.contracts import ACTUATOR_LIMITS_V
    from sftb_sim.rosutil import sample_qos

    n = 20
    procs.start("sftb-twin", "--ros-args", "-p", "run_steps:=1",
                "-p", f"controller:={ros_node.get_fully_qualified_name()}")  # fmt: skip
    pub = ros_node.create_publisher(ActuatorCommand, "/sftb/command", sample_qos())
    answer = {"u": 0.0, "starts": 0}
    got: dict[int, float] = {}

    def on_sample(msg) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if stamp == 0:
            got.clear()  # a new episode (the reset's sample 0)
            answer["starts"] += 1
        if stamp in got:
            return
        got[stamp] = msg.fluid_pressure
        cmd = ActuatorCommand(command_v=answer["u"])
        cmd.header = msg.header  # stamp and episode, as the controller answers
        pub.publish(cmd)

    ros_node.create_subscription(FluidPressure, "/sftb/load_cell", on_sample, sample_qos())
    reset = ros_node.create_client(ResetTwin, "/sftb/twin/reset")
    spin_until(ros_node, reset.service_is_ready, what="the twin's reset")
    spin_until(ros_node, lambda: pub.get_subscription_count() > 0, what="the twin")

    def episode(u: float, request_id: int = 0) -> tuple[list[float], str]:
        answer["u"] = u
        request = ResetTwin.Request(reseed=True, noise_seed=0, run_steps=n + 1)
        request.request_id = request_id
        future = reset.call_async(request)
        spin_until(ros_node, future.done, what="the reset")
        spin_until(ros_node, lambda: len(got) == n + 1, what=f"{n + 1} samples")
        return [got[k] for k in sorted(got)], future.result().message

    beyond, _ = episode(1e6)
    edge, said = episode(ACTUATOR_LIMITS_V[1])
    inside, first = episode(5.0, request_id=77)
    assert beyond == edge and beyond != inside
    # The answers to samples 0 .. n - 1, and to sample n unless the reset overtook it.
    clipped = re.search(r"(\d+) command\(s\) clipped to the actuator envelope", said)
    assert clipped and int(clipped.group(1)) in (n, n + 1), said

    # The same reset again (a client that heard no answer resends it): answered as before,
    # not applied, so no new episode starts.
    before = answer["starts"]
    again = ResetTwin.Request(reseed=True, noise_seed=0, run_steps=n + 1)
    again.request_id = 77
    future = reset.call_async(again)
    spin_until(ros_node, future.done, what="the resent reset")
    assert future.result().success and future.result().message == first
    ros_node.create_timer(1.0, lambda: answer.__setitem__("waited", True))
    spin_until(ros_node, lambda: answer.get("waited", False), what="a second")
    assert answer["starts"] == before, "a resent reset restarted the episode"
