"""The controller's gain gate, model pinning and sample judgement through the real entry
points (issues 12 and 13): a rig-style controller with ``model_file``, start-up gains next to
a twin, a twin restarted with another model, rogue participants of the test's own.

Oracles: python-control's discretisation and a dense-grid margin search
(``control_oracle.py``), and the PI law's integral written out from its definition.
"""

from __future__ import annotations

import signal
import subprocess
import time

import pytest
from conftest import spin_until
from control_oracle import control_margins
from test_bad_input_ros import call, double, latched, reliable

from sftb_sim.contracts import LOCKSTEP_MAX_IN_FLIGHT
from sftb_sim.plant import PlantParameters as Plant
from sftb_sim.plant import write_params_file

KP, KI = 7e-8, 7e-7  # GM 18.7 dB, PM 53 deg on Table 1 at 1e-4 s, one sample of delay
THESIS = (1.4e-6, 3.3e-5)  # unstable there
LOW_PM = (2e-7, 2e-6)  # stable, PM 18 deg: below the 45-deg floor
TS, TS_NS = 1e-4, 100_000


def gains(ros_env, node: str, kp: float, ki: float) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["sftb-gains", "--controller", node, "--timeout", "30", "set",
         "--kp", str(kp), "--ki", str(ki)],
        env=ros_env, text=True, capture_output=True, timeout=90,
    )  # fmt: skip


def test_rig_controller_with_a_model_file_checks_every_pair(procs, ros_env, tmp_path):
    """A rig has no twin: model_file (as sftb-calibrate --out writes it) gives the model."""
    fitted = tmp_path / "fitted.yaml"
    write_params_file(fitted, Plant(), node="/**", extra={"period": 1e-4, "delay": 1, "seed": 0})
    typo = tmp_path / "typo.yaml"
    typo.write_text("/**:\n  ros__parameters:\n    k122: 5.0\n")
    ctl = ("sftb-controller", "--namespace")
    rig = ("-p", "mode:=realtime", "-p", f"model_file:={fitted}")
    bad_start = procs.start(*ctl, "/rig_a", "--ros-args", "-p", f"kp:={THESIS[0]}",
                            "-p", f"ki:={THESIS[1]}", *rig)  # fmt: skip
    nominal = procs.start(*ctl, "/rig_b", "--ros-args", "-p", f"kp:={LOW_PM[0]}",
                          "-p", f"ki:={LOW_PM[1]}", "-p", "model_file:=nominal")  # fmt: skip
    bad_file = procs.start(*ctl, "/rig_c", "--ros-args", "-p", f"model_file:={typo}")
    procs.start(*ctl, "/rig", "--ros-args", "-p", f"kp:={KP}", "-p", f"ki:={KI}", *rig)
    gm_t, _ = control_margins(Plant(), *THESIS, TS)
    gm_l, pm_l = control_margins(Plant(), *LOW_PM, TS)
    gm_g, pm_g = control_margins(Plant(), 3e-8, 3e-7, TS)
    assert gm_t < 0 and pm_l < 45 < pm_g and gm_g > 6  # the oracle's verdicts

    unstable = gains(ros_env, "/rig/controller", *THESIS)
    assert unstable.returncode == 1, unstable
    assert "closed loop unstable at period 0.0001 s" in unstable.stdout, unstable.stdout
    assert f"GM {gm_t:.2f} dB (floor 6 dB)" in unstable.stdout, unstable.stdout
    low = gains(ros_env, "/rig/controller", *LOW_PM)
    assert low.returncode == 1, low
    assert "phase margin below the floor" in low.stdout, low.stdout
    assert f"PM {pm_l:.2f} deg (floor 45 deg)" in low.stdout, low.stdout
    good = gains(ros_env, "/rig/controller", 3e-8, 3e-7)
    assert good.returncode == 0 and "applied" in good.stdout, good  # rclpy drops the reason

    for proc, reason in (
        (bad_start, "closed loop unstable"),
        (nominal, f"phase margin below the floor at period 0.0001 s with 1 sample(s) of delay "
                  f"(GM {gm_l:.2f} dB (floor 6 dB), PM {pm_l:.2f} deg (floor 45 deg)"),
        (bad_file, "k122: not a plant field (did you mean 'k12'?)"),
    ):  # fmt: skip
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 1 and reason in err and "Traceback" not in err, (proc.args, err)


def test_gains_are_checked_at_start_and_on_every_new_model_of_the_twin(procs, ros_node, ros_env):
    """Start-up gains unstable next to a twin: exit 1. A twin restarted with another model on
    which the gains in force are unstable: the safe command from its first samples on (at
    most the twin's in-flight window answered on the old model) and FAULT_GAINS_UNSAFE until
    gains that pass are set."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ControllerState, PlantParameters
    from sftb_sim.contracts import SAMPLE_DEPTH

    twin = procs.start("sftb-twin")
    spin_until(ros_node, lambda: ros_node.count_publishers("/sftb/plant_parameters") >= 1,
               what="the twin's model")  # fmt: skip
    refused = procs.start("sftb-controller", "--ros-args", "-p", f"kp:={THESIS[0]}",
                          "-p", f"ki:={THESIS[1]}")  # fmt: skip
    _, err = refused.communicate(timeout=60)
    assert refused.returncode == 1, err
    assert "start-up gains refused on the model from the twin /sftb/twin" in err, err
    assert "closed loop unstable at period 0.0001 s" in err and "Traceback" not in err, err

    states: list = []
    models: list = []
    # The test watches best-effort: the times it compares are when the messages arrive, and
    # a reliable reader that lost packets under load gets them only after the writers'
    # repairs (seconds late, in order), so it would see the loop as it was, not as it is.
    watching = QoSProfile(depth=SAMPLE_DEPTH, reliability=ReliabilityPolicy.BEST_EFFORT)
    ros_node.create_subscription(
        ControllerState, "/sftb/controller_state",
        lambda m: states.append((time.monotonic(), m)), watching,
    )  # fmt: skip
    ros_node.create_subscription(
        PlantParameters, "/sftb/plant_parameters",
        lambda m: models.append((time.monotonic(), m.sensor_gain)), latched(),
    )  # fmt: skip
    samples: list[float] = []
    ros_node.create_subscription(
        FluidPressure, "/sftb/load_cell", lambda m: samples.append(time.monotonic()), watching
    )
    procs.start("sftb-controller", "--ros-args", "-p", f"kp:={KP}", "-p", f"ki:={KI}")
    spin_until(ros_node, lambda: any(m.fault_code == 0 and m.kp == KP for _, m in states[-50:]),
               60, "the loop running on the good gains")  # fmt: skip
    twin.send_signal(signal.SIGINT)
    twin.wait(timeout=30)

    def quiet() -> bool:  # nothing has arrived for 0.3 s
        arrivals = samples[-1:] + [t for t, _ in states[-1:]]
        return time.monotonic() - max(arrivals, default=0.0) > 0.3

    # This node spins only inside spin_until: what the dead twin's loop sent meanwhile is
    # still queued here, and would arrive (and be timed) after the kill. Take it in first.
    spin_until(ros_node, quiet, 30, "the old loop's last messages")
    t_killed = time.monotonic()
    other = Plant(sensor_gain=20.0)
    gm, _ = control_margins(other, KP, KI, TS)
    assert gm < 0.0  # the oracle: the gains in force are unstable on the new model
    procs.start("sftb-twin", "--ros-args", "-p", "sensor_gain:=20.0")
    spin_until(ros_node, lambda: any(g == 20.0 for _, g in models), 60, "the new twin's model")

    def unsafe():
        return [(t, m) for t, m in states if m.fault_code == ControllerState.FAULT_GAINS_UNSAFE]

    spin_until(ros_node, lambda: len(unsafe()) > 20, 60, "the safe answers")
    t_first, first = unsafe()[0]
    # DDS orders nothing across topics, and every reader meets the new twin's writers in its
    # own time: the restarted twin's first samples may reach the controller before its
    # latched model does (or before the graph names its publisher); those few are answered
    # on the old model, at most the twin's in-flight window. Judged by count, not by arrival
    # times here, which include this node's own discovery of the new twin (seconds on a
    # slow day): every answer since the kill before the first safe one (but the watchdog's).
    timeout = ControllerState.FAULT_MEASUREMENT_TIMEOUT
    normal = [m.header.stamp.nanosec for t, m in states
              if t_killed < t < t_first and m.fault_code != timeout]  # fmt: skip
    assert len(normal) <= LOCKSTEP_MAX_IN_FLIGHT, normal
    assert first.command_v == 0.0 and "gains in force unsafe on the new model" in first.fault_text
    assert "closed loop unstable" in first.fault_text, first.fault_text
    later = [m for t, m in states if t > t_first]  # every answer after the first safe one
    odd = [(m.header.stamp.nanosec, m.fault_code, m.command_v) for m in later
           if m.command_v != 0.0 or m.fault_code not in (first.fault_code, timeout)]  # fmt: skip
    assert later and not odd, odd[:5]

    # gains that pass on the new model (the loop gain is 20 times larger): the loop runs again
    kp, ki = KP / 20.0, KI / 20.0
    gm_new, pm_new = control_margins(other, kp, ki, TS)
    assert gm_new > 6.0 and pm_new > 45.0
    proc = subprocess.Popen(
        ["sftb-gains", "--timeout", "30", "set", "--kp", str(kp), "--ki", str(ki)],
        env=ros_env, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    spin_until(ros_node, lambda: proc.poll() is not None, 60, "sftb-gains")
    out, _ = proc.communicate()
    assert proc.returncode == 0 and "applied" in out, out
    spin_until(ros_node, lambda: any(m.fault_code == 0 and m.kp == kp for _, m in states[-50:]),
               60, "the loop running on the new gains")  # fmt: skip


def test_rogue_samples_and_rogue_publishers_cannot_drive_the_loop(procs, ros_node):
    """The test plays the twin; a sample stamped 1e6 s and a stamp-0 sample mid-run are
    dropped without latching or resetting the loop; a rogue node of the test's own publishing
    a model and load_cell samples is ignored and reported, the loop held safe meanwhile."""
    import rclpy
    from rcl_interfaces.srv import SetParametersAtomically
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ControllerState, PlantParameters
    from sftb_msgs.srv import SetProfile

    procs.start("sftb-controller", "--ros-args", "-p", f"kp:={KP}", "-p", f"ki:={KI}",
                "-p", "twin_node:=/sftb_test_driver")  # fmt: skip
    states: list = []
    ros_node.create_subscription(ControllerState, "/sftb/controller_state", states.append,
                                 reliable())  # fmt: skip
    pub = ros_node.create_publisher(FluidPressure, "/sftb/load_cell", reliable())
    model_pub = ros_node.create_publisher(PlantParameters, "/sftb/plant_parameters", latched())
    model_pub.publish(Plant().fill_msg(PlantParameters()))
    spin_until(ros_node, lambda: pub.get_subscription_count() > 0, what="the controller")
    spin_until(ros_node, lambda: ros_node.count_publishers("/sftb/controller_state") > 0,
               what="the controller's state publisher")  # fmt: skip

    def send(stamp_ns: int, pressure: float = 100.0, publisher=pub) -> None:
        msg = FluidPressure(fluid_pressure=pressure)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
        publisher.publish(msg)

    def sample(k: int, pressure: float = 100.0):
        count = len(states)
        send(k * TS_NS, pressure)
        stamp = divmod(k * TS_NS, 10**9)

        def answers():
            return [s for s in states[count:]
                    if (s.header.stamp.sec, s.header.stamp.nanosec) == stamp]  # fmt: skip

        spin_until(ros_node, answers, what=f"the answer to sample {k}")
        return answers()[0]

    def integral(n: int) -> float:  # the PI's integral after n samples of error -100 Pa
        return n * KI * TS * (0.0 - 100.0)

    # until the controller has taken the model (the graph names its publisher a little
    # after the data: the loop is held safe meanwhile), then a trial's handshake: from rest
    warm, deadline = 0, time.monotonic() + 30.0
    while sample(warm).fault_code != 0 and time.monotonic() < deadline:
        warm += 1
    answer = call(ros_node, SetProfile, "/sftb/controller/set_profile", SetProfile.Request())
    assert answer.success, answer.message
    first = [sample(k) for k in range(10)]
    assert all(s.fault_code == 0 for s in first)
    assert first[-1].i_term_v == pytest.approx(integral(10), rel=1e-12)

    # --- one sample stamped 1e6 s: dropped, no answer, the loop goes on (not latched safe)
    count = len(states)
    send(10**15)
    after = sample(10)
    assert all(s.header.stamp.sec != 10**6 for s in states[count:])  # never answered
    assert after.fault_code == ControllerState.FAULT_SAMPLE_REJECTED and after.command_v != 0.0
    assert "dropped a sample stamped 1000000000000000 ns" in after.fault_text
    assert after.rejected_samples == 1
    assert after.i_term_v == pytest.approx(integral(11), rel=1e-12)
    nxt = [sample(k) for k in range(11, 20)]
    assert all(s.fault_code == 0 and s.command_v != 0.0 for s in nxt)

    # --- a stamp-0 sample mid-run: no episode without the trial's handshake
    send(0, 55.0)
    rogue_zero = sample(20)
    assert rogue_zero.fault_code == ControllerState.FAULT_SAMPLE_REJECTED
    assert "stamped 0 without a trial's handshake" in rogue_zero.fault_text
    assert rogue_zero.i_term_v == pytest.approx(integral(21), rel=1e-12)  # not reset
    answer = call(ros_node, SetProfile, "/sftb/controller/set_profile", SetProfile.Request())
    assert answer.success, answer.message
    start = sample(0)  # the handshake armed it: a new episode from rest
    assert start.fault_code == 0 and start.i_term_v == pytest.approx(integral(1), rel=1e-12)

    # --- a rogue node: a model (sensor_gain 0.001) and samples of its own
    rogue = rclpy.create_node("rogue", namespace="/sftb", context=ros_node.context)
    try:
        rogue_model = rogue.create_publisher(PlantParameters, "/sftb/plant_parameters", latched())
        rogue_cell = rogue.create_publisher(FluidPressure, "/sftb/load_cell", reliable())
        rogue_model.publish(Plant(sensor_gain=0.001).fill_msg(PlantParameters()))
        k = 1
        held = None
        deadline = time.monotonic() + 30.0
        while held is None and time.monotonic() < deadline:
            out = sample(k)
            k += 1
            if out.fault_code == ControllerState.FAULT_FOREIGN_PUBLISHER:
                held = out
        assert held is not None, "no FAULT_FOREIGN_PUBLISHER within 30 s"
        assert held.command_v == 0.0 and "/sftb/rogue" in held.fault_text, held.fault_text
        assert "second publisher on /sftb/plant_parameters: /sftb/rogue (" in held.fault_text
        assert "second publisher on /sftb/load_cell: /sftb/rogue (" in held.fault_text
        send((k + 5) * TS_NS, 1e6, rogue_cell)  # the rogue's sample gets no unsafe command
        # the rogue's model was not taken: the thesis pair is still unstable on the twin's
        req = SetParametersAtomically.Request(
            parameters=[double("kp", THESIS[0]), double("ki", THESIS[1])]
        )
        verdict = call(ros_node, SetParametersAtomically,
                       "/sftb/controller/set_parameters_atomically", req).result  # fmt: skip
        assert not verdict.successful and "closed loop unstable" in verdict.reason, verdict
    finally:
        rogue.destroy_node()
    deadline = time.monotonic() + 30.0
    out = sample(k)
    while out.fault_code == ControllerState.FAULT_FOREIGN_PUBLISHER and time.monotonic() < deadline:
        k += 1
        out = sample(k)
    assert out.fault_code in (0, ControllerState.FAULT_STAMP_ORDER) and out.command_v != 0.0
