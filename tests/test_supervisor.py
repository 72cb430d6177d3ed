"""The controller node's per-sample rules and gain validation (pure, no ROS)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sftb_controller.pi import PIConfig
from sftb_controller.supervisor import (
    FAULT_NON_FINITE_MEASUREMENT,
    FAULT_NONE,
    FAULT_STAMP_ORDER,
    GainEnvelope,
    GainRejectedError,
    LoopSupervisor,
    check_gains,
)
from sftb_sim.plant import PlantParameters
from sftb_sim.twin_core import LOCKSTEP_MAX_IN_FLIGHT

TS = 1e-4
STABLE = (2e-7, 2e-6)  # stable on the nominal plant at Ts = 1e-4 s with one sample of delay
THESIS = (1.4e-6, 3.3e-5)  # unstable there (FINDINGS)


def supervisor(**kw) -> LoopSupervisor:
    return LoopSupervisor(PIConfig(kp=kw.pop("kp", 1e-6), ki=kw.pop("ki", 1e-5), period_s=TS, **kw))


def test_same_stamp_is_answered_again_without_stepping_twice():
    sup = supervisor()
    sup.setpoint_pa = 1000.0
    first = sup.on_sample(0, 10.0)
    integral = sup.pi.integral_v
    again = sup.on_sample(0, 10.0)
    assert again == first and sup.pi.integral_v == integral


def test_recent_samples_again_are_answered_again_in_any_order():
    """The pipelined twin retransmits every unanswered sample: up to LOCKSTEP_MAX_IN_FLIGHT."""
    sup = supervisor()
    sup.setpoint_pa = 1000.0
    period_ns = 100_000
    first = [sup.on_sample(k * period_ns, 3.0 * k) for k in range(LOCKSTEP_MAX_IN_FLIGHT + 2)]
    integral = sup.pi.integral_v
    recent = range(2, LOCKSTEP_MAX_IN_FLIGHT + 2)
    for k in recent:  # the in-flight window again, oldest first
        assert sup.on_sample(k * period_ns, 3.0 * k) == first[k]
    assert sup.pi.integral_v == integral
    older = sup.on_sample(1 * period_ns, 3.0)  # beyond the window: refused, not re-stepped
    assert older.fault_code == FAULT_STAMP_ORDER and older.safe
    newest = LOCKSTEP_MAX_IN_FLIGHT + 1
    other = sup.on_sample(newest * period_ns, 99.0)  # the newest stamp with another value
    assert other.fault_code == FAULT_STAMP_ORDER and "another value" in other.fault_text
    assert sup.pi.integral_v == integral
    sup.reconfigure(PIConfig(kp=2e-6, ki=1e-5, period_s=TS))  # answers given still hold
    assert sup.on_sample(5 * period_ns, 15.0) == first[5] and first[5].kp == 1e-6
    fresh = supervisor()
    start = fresh.on_sample(0, 5.0)
    fresh.reconfigure(PIConfig(kp=2e-6, ki=1e-5, period_s=TS))
    again = fresh.on_sample(0, 5.0)  # but stamp 0 now starts an episode, under the new gains
    assert again.kp == 2e-6 and again.command_v != start.command_v


def test_stamp_zero_with_another_value_starts_a_new_episode():
    sup, fresh = supervisor(), supervisor()
    sup.setpoint_pa = fresh.setpoint_pa = 1000.0
    sup.on_sample(0, 5.0)
    again = sup.on_sample(0, 7.0)  # a reset twin with another seed: not a retransmission
    assert again == fresh.on_sample(0, 7.0)  # from rest, not stepped on top of the first
    assert sup.pi.integral_v == fresh.pi.integral_v


def test_stamp_zero_after_later_ones_starts_a_new_episode():
    sup = supervisor()
    sup.setpoint_pa = 1000.0
    first = sup.on_sample(0, 0.0)
    for k in range(1, 50):
        sup.on_sample(k * 100_000, 0.0)
    assert sup.on_sample(0, 0.0) == first  # the PI is back at rest


def test_stamp_going_backwards_is_a_fault_with_the_safe_command():
    sup = supervisor()
    sup.on_sample(500_000, 1.0)
    out = sup.on_sample(200_000, 1.0)
    assert out.fault_code == FAULT_STAMP_ORDER and out.safe and out.command_v == 0.0
    assert "backwards" in out.fault_text


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_measurement_gives_safe_command_and_keeps_state(bad):
    sup = supervisor()
    sup.setpoint_pa = 100.0
    sup.on_sample(0, 1.0)
    integral = sup.pi.integral_v
    out = sup.on_sample(100_000, bad)
    assert out.fault_code == FAULT_NON_FINITE_MEASUREMENT and out.safe
    assert out.command_v == 0.0 and sup.pi.integral_v == integral
    assert sup.on_sample(200_000, 1.0).fault_code == FAULT_NONE


def test_safe_command_is_clipped_into_limits():
    sup = supervisor(u_min_v=1.0, u_max_v=5.0)
    assert sup.on_sample(0, math.nan).command_v == 1.0


def test_reference_comes_from_the_profile_at_the_stamp():
    from sftb_controller.chirp import thesis_chirp

    sup = supervisor()
    sup.profile = thesis_chirp()
    out = sup.on_sample(2_500_000, 0.0)
    assert out.reference_pa == pytest.approx(float(sup.profile.evaluate(2.5e-3)), rel=0, abs=0)


def test_gain_checks_name_the_rule():
    env = GainEnvelope()
    plant = PlantParameters()
    check_gains(*STABLE, env, plant, TS, 1)
    cases = [
        ((math.nan, 1e-6), "kp: must be finite"),
        ((1e-7, -1.0), "ki: must be >= 0"),
        ((1.0, 0.0), "outside the gain envelope"),
        (THESIS, "unstable at period 0.0001 s with 1 sample"),
    ]
    for gains, message in cases:
        with pytest.raises(GainRejectedError, match=message):
            check_gains(*gains, env, plant, TS, 1)
    check_gains(*THESIS, env, None, TS, 1)  # no model known: only finite/sign/envelope


def test_envelope_validation():
    with pytest.raises(GainRejectedError, match="min must be <= max"):
        GainEnvelope.from_list([1.0, 0.0, 0.0, 1.0])
    with pytest.raises(GainRejectedError, match=r"\[kp_min, kp_max, ki_min, ki_max\]"):
        GainEnvelope.from_list([1.0])
    with pytest.raises(GainRejectedError, match="kp_max: must be finite"):
        GainEnvelope.from_list([0.0, math.inf, 0.0, 1.0])


@given(
    kp=st.floats(allow_nan=True, allow_infinity=True),
    ki=st.floats(allow_nan=True, allow_infinity=True),
)
def test_gain_check_accepts_only_finite_non_negative_gains_in_the_envelope(kp, ki):
    env = GainEnvelope()
    ok = all(math.isfinite(v) and v >= 0 for v in (kp, ki))
    ok = ok and env.kp_min <= kp <= env.kp_max and env.ki_min <= ki <= env.ki_max
    try:
        check_gains(kp, ki, env, None, TS, 1)
    except GainRejectedError:
        assert not ok
    else:
        assert ok
