"""Bad input through the real entry points: topics, services and parameters.

Each case is refused with a reason naming the field and the rule, nothing crashes and
nothing is half-applied. The pure validators behind them are covered by
``test_validators_property.py``.
"""

from __future__ import annotations

import math

import pytest
from conftest import spin_until

pytestmark = pytest.mark.sim_time

KP, KI = 7e-8, 7e-7  # GM 18.7 dB, PM 53 deg at 1e-4 s (above the 6 dB / 45 deg floors)
DRIVER = "/sftb_test_driver"  # the ros_node fixture: the test plays the twin
TS_NS = 100_000


def reliable(depth: int = 1000):
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def latched():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )  # fmt: skip


def call(node, srv_type, name: str, request):
    client = node.create_client(srv_type, name)
    spin_until(node, client.service_is_ready, what=name)
    future = client.call_async(request)
    spin_until(node, future.done, what=f"the answer of {name}")
    return future.result()


def double(name: str, value):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue

    if isinstance(value, str):
        val = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
    else:
        val = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    return Parameter(name=name, value=val)


def profile_msg(**fields):
    from sftb_msgs.msg import ChirpProfile

    base = {"kind": "linear", "f0": 1.0, "f1": 50.0, "duration": 0.01, "amplitude": 1e4}
    return ChirpProfile(**{**base, **fields})


def test_controller_refuses_bad_samples_gains_and_profiles(procs, ros_node):
    """The controller alone; the test is its twin: samples on load_cell, the model latched."""
    from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ControllerState, PlantParameters
    from sftb_msgs.srv import SetProfile
    from sftb_sim.plant import PlantParameters as Plant

    procs.start("sftb-controller", "--ros-args", "-p", f"kp:={KP}", "-p", f"ki:={KI}",
                "-p", f"twin_node:={DRIVER}")  # fmt: skip
    states: list = []
    ros_node.create_subscription(ControllerState, "/sftb/controller_state", states.append,
                                 reliable())  # fmt: skip
    pub = ros_node.create_publisher(FluidPressure, "/sftb/load_cell", reliable())
    plant_pub = ros_node.create_publisher(PlantParameters, "/sftb/plant_parameters", latched())
    plant_pub.publish(Plant().fill_msg(PlantParameters()))
    spin_until(ros_node, lambda: pub.get_subscription_count() > 0, what="the controller")
    spin_until(ros_node, lambda: ros_node.count_publishers("/sftb/controller_state") > 0,
               what="the controller's state publisher")  # fmt: skip
    spin_until(ros_node, lambda: plant_pub.get_subscription_count() > 0, what="the plant sub")

    def controller_knows_the_plant() -> bool:  # taken once the graph names its publisher
        req = SetProfile.Request(profile=profile_msg(amplitude=5e8))
        return not call(ros_node, SetProfile, "/sftb/controller/set_profile", req).success

    spin_until(ros_node, controller_knows_the_plant, what="the model taken by the controller")
    # a probe accepted before the model was taken installed its profile: clear it
    assert call(ros_node, SetProfile, "/sftb/controller/set_profile", SetProfile.Request()).success

    def sample(k: int, pressure: float):
        msg = FluidPressure(fluid_pressure=pressure)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * TS_NS, 10**9)
        count = len(states)
        pub.publish(msg)

        def answers():  # the watchdog may publish its own state in between: skip those
            return [s for s in states[count:] if s.header.stamp == msg.header.stamp]

        spin_until(ros_node, answers, what=f"the answer to sample {k}")
        return answers()[0]

    # --- samples: NaN/inf, stamps backwards, duplicates, missing lockstep steps
    first = [sample(k, 100.0) for k in range(5)]
    assert all(s.fault_code == 0 for s in first)
    assert sample(4, 100.0).i_term_v == first[-1].i_term_v  # a duplicate: not stepped twice
    for bad in (math.nan, math.inf, -math.inf):
        out = sample(5, bad)
        assert out.fault_code == ControllerState.FAULT_NON_FINITE_MEASUREMENT
        assert out.command_v == 0.0 and "not finite" in out.fault_text
        assert out.i_term_v == first[-1].i_term_v  # the law's state untouched
    again = sample(2, 100.0)  # a recent sample again (the twin's retransmission): same answer
    assert (again.fault_code, again.command_v) == (0, first[2].command_v)
    back = sample(2, 50.0)  # an earlier stamp with another value
    assert back.fault_code == ControllerState.FAULT_STAMP_ORDER and back.command_v == 0.0
    assert "went backwards (200000 ns after 500000 ns)" in back.fault_text
    gap = sample(9, 100.0)
    assert gap.fault_code == ControllerState.FAULT_STAMP_ORDER and gap.command_v != 0.0
    assert "skipped 3 sample(s)" in gap.fault_text
    assert sample(10, 100.0).fault_code == 0  # the loop goes on

    # --- gains: one bad of the pair refuses both; wrong types; destabilising
    def gains():
        req = GetParameters.Request(names=["kp", "ki"])
        values = call(ros_node, GetParameters, "/sftb/controller/get_parameters", req).values
        return values[0].double_value, values[1].double_value

    cases = [
        ([double("kp", 2e-7), double("ki", math.nan)], "ki: must be finite"),
        ([double("kp", -1e-7), double("ki", 2e-6)], "kp: must be >= 0"),
        ([double("kp", math.inf), double("ki", 2e-6)], "kp: must be finite"),
        ([double("kp", 2e-7), double("ki", 1.0)], "ki: 1 is outside the gain envelope"),
        ([double("kp", 1.4e-6), double("ki", 3.3e-5)], "closed loop unstable at period 0.0001"),
        ([double("kp", 2e-7), double("ki", 2e-6)], "phase margin below the floor"),
        ([double("u_max", 1e9)], "u_max: 1e+09 V is outside the actuator envelope [-10, 10] V"),
        ([double("u_min", 5.0)], "must contain the safe command 0 V"),
        ([double("tracking_time", math.nan)], "tracking_time: must be finite and >= 0"),
        ([double("safe_command_v", 1.0)], "read-only parameter: safe_command_v"),
        ([double("min_gain_margin_db", 1e-6)], "read-only parameter: min_gain_margin_db"),
        ([double("kp", 2e-7), double("period", 1e-3)], "read-only parameter: period"),
    ]
    for params, reason in cases:
        req = SetParametersAtomically.Request(parameters=params)
        result = call(
            ros_node, SetParametersAtomically, "/sftb/controller/set_parameters_atomically", req
        ).result
        assert not result.successful and reason in result.reason, (params, result.reason)
        assert gains() == (KP, KI), params  # neither applied
    (typed,) = call(ros_node, SetParameters, "/sftb/controller/set_parameters",
                    SetParameters.Request(parameters=[double("kp", "big")])).results  # fmt: skip
    assert not typed.successful and gains() == (KP, KI)
    # non-atomic set_parameters with the thesis's pair: each gain is checked as the pair it
    # would leave, (1.4e-6, KI) and (KP, 3.3e-5); both fail: nothing nobody checked applied
    thesis = [double("kp", 1.4e-6), double("ki", 3.3e-5)]
    results = call(ros_node, SetParameters, "/sftb/controller/set_parameters",
                   SetParameters.Request(parameters=thesis)).results  # fmt: skip
    assert not any(r.successful for r in results), [r.reason for r in results]
    assert gains() == (KP, KI)
    assert sample(11, 100.0).kp == KP  # the loop runs on the old gains

    # --- a profile request resent by a client that heard no answer (same id) is answered
    # as before and not applied again: the trial under way is not put to rest
    def set_profile(request_id: int) -> None:
        req = SetProfile.Request(request_id=request_id)
        assert call(ros_node, SetProfile, "/sftb/controller/set_profile", req).success

    set_profile(42)
    episode = [sample(k, 100.0) for k in range(3)]  # stamp 0: the handshake's episode
    assert all(s.fault_code == 0 for s in episode)
    set_profile(42)
    going_on = sample(3, 100.0)
    assert going_on.fault_code == 0
    assert abs(going_on.i_term_v) > abs(episode[-1].i_term_v) > abs(episode[0].i_term_v)

    # --- profiles: the sweep rules, and amplitudes beyond the actuator's reach
    bad_profiles = {
        "f1 <= f0": (profile_msg(f0=20.0, f1=20.0), "f1_hz: must be > f0_hz"),
        "f0 <= 0": (profile_msg(kind="log", f0=0.0), "f0_hz: must be > 0"),
        "duration 0": (profile_msg(duration=0.0), "duration_s: must be > 0"),
        "duration < 0": (profile_msg(duration=-1.0), "duration_s: must be > 0"),
        "unknown kind": (profile_msg(kind="square"), "kind: must be one of"),
        "beyond reach": (profile_msg(amplitude=2e8), "amplitude_pa: the reference"),
        "offset beyond": (profile_msg(offset=-1.4e8), "exceeds the actuator's reach"),
    }
    for case, (msg, reason) in bad_profiles.items():
        answer = call(ros_node, SetProfile, "/sftb/controller/set_profile",
                      SetProfile.Request(profile=msg))  # fmt: skip
        assert not answer.success and reason in answer.message, (case, answer.message)
    assert sample(12, 100.0).reference_pa == 0.0  # no profile was applied: the setpoint (0)
    ok = call(ros_node, SetProfile, "/sftb/controller/set_profile",
              SetProfile.Request(profile=profile_msg()))  # fmt: skip
    assert ok.success, ok.message


def test_bad_startup_parameters_exit_naming_the_field(procs):
    """Wrong types, non-physical values and nonsense settings: a one-line reason, no trace."""
    cases = [
        ("sftb-twin", "m1:=abc", "m1: must be of type DOUBLE (got STRING 'abc')"),
        ("sftb-twin", "period:=1", "period: must be of type DOUBLE (got INTEGER"),
        ("sftb-twin", "ks:=0.0", "ks: must be finite and > 0"),
        ("sftb-twin", "retransmit_s:=0.0", "retransmit_s: must be finite and > 0"),
        ("sftb-twin", "run_steps:=-3", "run_steps: must be >= 0"),
        ("sftb-controller", "kp:=1", "kp: must be of type DOUBLE (got INTEGER '1')"),
        ("sftb-controller", "watchdog_periods:=0", "watchdog_periods: must be >= 1"),
        ("sftb-controller", "kp:=-1.0", "kp: must be >= 0"),
        ("sftb-controller", "gain_envelope:=[1.0, 0.0, 0.0, 1.0]", "min must be <= max"),
        ("sftb-controller", "period:=1e-12", "period: must lie in [1e-05, 1] s (got 1e-12)"),
        ("sftb-controller", "tracking_time:=-5.0", "tracking_time: must be finite and >= 0 s"),
        ("sftb-controller", "u_max:=1e9", "u_max: 1e+09 V is outside the actuator envelope"),
        ("sftb-controller", "u_min:=5.0", "must contain the safe command 0 V"),
        ("sftb-controller", "actuator_limits:=[-10.0, 1e9]", "actuator_limits: must satisfy"),
        ("sftb-controller", "safe_command_v:=50.0", "safe_command_v: 50 V is outside"),
        ("sftb-controller", "min_gain_margin_db:=0.0", "min_gain_margin_db: must be >= 6 dB"),
        ("sftb-controller", "min_phase_margin_deg:=30.0", "min_phase_margin_deg: must lie in [45"),
        ("sftb-optimizer", "period:=abc", "period: must be of type DOUBLE (got STRING 'abc')"),
        ("sftb-bridge", "period:=abc", "period: expected a value like 0.0001 (got 'abc')"),
        ("sftb-twin", "mm1:=1.0", "mm1: no such parameter of /sftb/twin (did you mean 'm1'?)"),
        ("sftb-controller", "kpp:=1e-7", "kpp: no such parameter of /sftb/controller"),
        ("sftb-optimizer", "out_dri:=x", "out_dri: no such parameter of /sftb/optimizer"),
        ("sftb-bridge", "periood:=1e-4", "periood: no such parameter of /sftb/bridge"),
    ]
    started = [(procs.start(exe, "--ros-args", "-p", arg), why) for exe, arg, why in cases]
    for proc, reason in started:
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 1, (proc.args, err)
        assert reason in err and "Traceback" not in err, (proc.args, err)


def test_params_file_with_an_unknown_name_is_refused(procs, tmp_path):
    """A typo in a params file exits naming it instead of leaving the default in force."""
    path = tmp_path / "twin.yaml"
    path.write_text("/**:\n  ros__parameters:\n    m1: 1.0\n    k122: 5.0\n")
    proc = procs.start("sftb-twin", "--ros-args", "--params-file", str(path))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err
    assert "k122: no such parameter of /sftb/twin (did you mean 'k12'?)" in err, err
    assert "Traceback" not in err, err


def test_twin_refuses_bad_plant_updates_and_keeps_its_model(procs, ros_node):
    from rcl_interfaces.srv import SetParameters, SetParametersAtomically

    from sftb_msgs.msg import PlantParameters

    procs.start("sftb-twin", "--ros-args", "-p", "run_steps:=1")
    seen: list = []
    ros_node.create_subscription(PlantParameters, "/sftb/plant_parameters", seen.append,
                                 latched())  # fmt: skip
    spin_until(ros_node, lambda: seen, what="the latched plant parameters")
    req = SetParametersAtomically.Request(parameters=[double("m2", 1.2), double("b1", -5.0)])
    result = call(ros_node, SetParametersAtomically, "/sftb/twin/set_parameters_atomically",
                  req).result  # fmt: skip
    assert not result.successful and "b1: must be finite and >= 0" in result.reason
    for param, reason in [
        (double("period", 1e-3), "read-only parameter: period"),
        (double("cs", math.inf), "cs: must be finite and > 0"),
        (double("m1", "heavy"), ""),  # rclpy refuses the type before the twin sees it
    ]:
        (res,) = call(ros_node, SetParameters, "/sftb/twin/set_parameters",
                      SetParameters.Request(parameters=[param])).results  # fmt: skip
        assert not res.successful and reason in res.reason, (param.name, res.reason)
    (good,) = call(ros_node, SetParameters, "/sftb/twin/set_parameters",
                   SetParameters.Request(parameters=[double("k12", 2e4)])).results  # fmt: skip
    assert good.successful
    spin_until(ros_node, lambda: seen[-1].k12 == 2e4, what="the valid change published")
    assert len(seen) == 2  # the refused ones published nothing (the latched topic is ordered)
    assert seen[-1].m2 == pytest.approx(1.7) and seen[-1].b1 == 100.0  # nothing half-applied


def test_run_trial_refuses_bad_profiles_without_recording(procs, ros_node, tmp_path):
    from sftb_msgs.msg import TrialResult
    from sftb_msgs.srv import RunTrial, SetProfile

    procs.start("sftb-twin", "--ros-args", "-p", "run_steps:=1")
    procs.start("sftb-controller", "--ros-args", "-p", f"kp:={KP}", "-p", f"ki:={KI}")
    procs.start("sftb-optimizer", "--ros-args", "-p", f"out_dir:={tmp_path}")
    spin_until(ros_node, lambda: ros_node.count_subscribers("/sftb/plant_parameters") >= 2,
               what="controller and optimizer on the plant model")  # fmt: skip

    def controller_knows_the_plant() -> bool:  # subscribed is not yet delivered: probe it
        req = SetProfile.Request(profile=profile_msg(amplitude=5e8))
        return not call(ros_node, SetProfile, "/sftb/controller/set_profile", req).success

    spin_until(ros_node, controller_knows_the_plant, what="the latched model at the controller")
    cases = {
        "f1 <= f0": (profile_msg(f0=5.0, f1=1.0), TrialResult.STATUS_FAILED, "f1_hz: must be"),
        "duration": (profile_msg(duration=0.0), TrialResult.STATUS_FAILED, "duration_s: must"),
        "reach": (
            profile_msg(amplitude=5e8),
            TrialResult.STATUS_ABORTED,
            "controller refused the profile: profile rejected: amplitude_pa: the reference",
        ),
    }
    for case, (msg, status, reason) in cases.items():
        req = RunTrial.Request(profile=msg, trial_id=f"bad-{case.replace(' ', '')}")
        result = call(ros_node, RunTrial, "/sftb/optimizer/run_trial", req).result
        assert result.status == status and reason in result.message, (case, result.message)
    assert not list(tmp_path.glob("bad-f1*")) and not list(tmp_path.glob("bad-duration*"))
    req = RunTrial.Request(profile=profile_msg(), use_gains=True, trial_id="good")
    req.gains.kp, req.gains.ki = 2e-7, math.nan
    result = call(ros_node, RunTrial, "/sftb/optimizer/run_trial", req).result
    assert result.status == TrialResult.STATUS_ABORTED and "ki: must be finite" in result.message
