"""The controller node's per-sample rules and gain validation (pure, no ROS)."""

from __future__ import annotations

import math
import re

import pytest
from control_oracle import control_margins
from hypothesis import given
from hypothesis import strategies as st

from sftb_controller.analysis.loops import LoopModel
from sftb_controller.pi import PIConfig
from sftb_controller.supervisor import (
    ENVELOPE_ONLY,
    FAULT_FOREIGN_PUBLISHER,
    FAULT_GAINS_UNSAFE,
    FAULT_NON_FINITE_MEASUREMENT,
    FAULT_NONE,
    FAULT_SAMPLE_REJECTED,
    FAULT_STAMP_ORDER,
    GainEnvelope,
    GainRejectedError,
    LoopSupervisor,
    check_command_limits,
    check_gains,
)
from sftb_sim.contracts import LOCKSTEP_MAX_IN_FLIGHT
from sftb_sim.plant import PlantParameters

TS = 1e-4
STABLE = (5e-8, 5e-7)  # GM 21.7 dB, PM 83 deg on the nominal plant at 1e-4 s, one sample delay
LOW_PM = (2e-7, 2e-6)  # stable there, but PM 18 deg (python-control: 18.2)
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
    fresh.arm()  # the next trial's handshake
    again = fresh.on_sample(0, 5.0)  # stamp 0 then starts an episode, under the new gains
    assert again.kp == 2e-6 and again.command_v != start.command_v


def test_stamp_zero_with_another_value_starts_a_new_episode():
    sup, fresh = supervisor(), supervisor()
    sup.setpoint_pa = fresh.setpoint_pa = 1000.0
    sup.on_sample(0, 5.0)
    sup.arm()  # the trial's handshake (SetProfile)
    again = sup.on_sample(0, 7.0)  # a reset twin with another seed: not a retransmission
    assert again == fresh.on_sample(0, 7.0)  # from rest, not stepped on top of the first
    assert sup.pi.integral_v == fresh.pi.integral_v


def test_stamp_zero_after_later_ones_starts_a_new_episode():
    sup = supervisor()
    sup.setpoint_pa = 1000.0
    first = sup.on_sample(0, 0.0)
    for k in range(1, 50):
        sup.on_sample(k * 100_000, 0.0)
    sup.arm()
    sup.on_sample(50 * 100_000, 0.0)  # the old episode's samples may still come after the arming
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


def test_safe_command_is_the_fixed_safe_value():
    sup = LoopSupervisor(PIConfig(1e-7, 1e-6, TS, u_min_v=-1.0, u_max_v=5.0), safe_command_v=0.5)
    assert sup.on_sample(0, math.nan).command_v == 0.5


def test_command_limits_inside_the_actuator_envelope_and_around_the_safe_value():
    check_command_limits(-10.0, 10.0, (-10.0, 10.0), 0.0)
    cases = [
        ((-10.0, 1e9), "u_max: 1e+09 V is outside the actuator envelope [-10, 10] V"),
        ((-11.0, 10.0), "u_min: -11 V is outside the actuator envelope"),
        ((5.0, 10.0), "must contain the safe command 0 V"),
        ((50.0, 50.0), "u_min: 50 V is outside"),
    ]
    for (lo, hi), message in cases:
        with pytest.raises(GainRejectedError, match=re.escape(message)):
            check_command_limits(lo, hi, (-10.0, 10.0), 0.0)


TS_NS = 100_000


def _run(sup: LoopSupervisor, ks, pressure: float = 100.0) -> list:
    return [sup.on_sample(k * TS_NS, pressure) for k in ks]


def test_a_sample_far_ahead_is_dropped_without_latching_the_loop():
    """Issue 13: one sample stamped 1e6 s latched the loop safe until the next stamp 0."""
    sup = LoopSupervisor(PIConfig(*STABLE, TS), lockstep=True, max_gap_s=0.5)
    ref = LoopSupervisor(PIConfig(*STABLE, TS), lockstep=True, max_gap_s=0.5)
    sup.setpoint_pa = ref.setpoint_pa = 1e4
    _run(sup, range(10)), _run(ref, range(10))
    assert sup.on_sample(10**15, 100.0) is None  # 1e6 s: no answer at all
    assert sup.rejected_samples == 1
    after, expected = sup.on_sample(10 * TS_NS, 100.0), ref.on_sample(10 * TS_NS, 100.0)
    assert after.fault_code == FAULT_SAMPLE_REJECTED and not after.safe
    assert "dropped a sample stamped 1000000000000000 ns" in after.fault_text
    assert (after.command_v, after.i_term_v) == (expected.command_v, expected.i_term_v)
    nxt = sup.on_sample(11 * TS_NS, 100.0)
    assert nxt.fault_code == FAULT_NONE and nxt == ref.on_sample(11 * TS_NS, 100.0)
    # 0.5 s ahead is still the loop (a gap, flagged); beyond it only after a resync
    assert sup.on_sample(11 * TS_NS + 500_000_000, 1.0).fault_code == FAULT_STAMP_ORDER
    sup.resync()  # the watchdog tripped: the partner may come back anywhere
    assert sup.on_sample(10**15, 100.0).fault_code == FAULT_NONE


def test_a_stamp_zero_sample_starts_an_episode_only_after_the_handshake():
    """Issue 13: a rogue stamp-0 sample must not reset the integrator mid-run."""
    sup = LoopSupervisor(PIConfig(*STABLE, TS), lockstep=True, max_gap_s=0.5)
    sup.setpoint_pa = 1e4
    answers = _run(sup, range(20))
    integral = sup.pi.integral_v
    assert sup.on_sample(0, 100.0) is None and sup.pi.integral_v == integral
    nxt = sup.on_sample(20 * TS_NS, 100.0)
    assert (
        nxt.fault_code == FAULT_SAMPLE_REJECTED and "without a trial's handshake" in nxt.fault_text
    )
    assert sup.pi.integral_v != 0.0
    sup.arm()
    start = sup.on_sample(0, 100.0)
    assert start == answers[0] and start.fault_code == FAULT_NONE  # from rest
    _run(sup, range(1, 5))
    assert sup.on_sample(0, 50.0) is None  # armed once: another stamp-0 sample is dropped


def test_gains_unsafe_hold_the_safe_command_until_checked_gains_are_set():
    sup = LoopSupervisor(PIConfig(*STABLE, TS), lockstep=True, safe_command_v=0.0)
    sup.setpoint_pa = 1e4
    _run(sup, range(5))
    sup.hold_safe("unstable on the new model")
    held = _run(sup, range(5, 20))
    assert all(o.safe and o.command_v == 0.0 and o.fault_code == FAULT_GAINS_UNSAFE for o in held)
    assert held[0].fault_text == "unstable on the new model"
    sup.reconfigure(PIConfig(1e-8, 1e-7, TS))
    out = sup.on_sample(20 * TS_NS, 100.0)
    assert not out.safe and out.fault_code == FAULT_NONE and out.kp == 1e-8
    assert out.i_term_v == pytest.approx(1e-7 * TS * (1e4 - 100.0))  # the law from rest


def test_a_foreign_publisher_holds_the_safe_command_while_it_exists():
    sup = LoopSupervisor(PIConfig(*STABLE, TS), lockstep=True)
    sup.setpoint_pa = 1e4
    _run(sup, range(5))
    sup.set_foreign("load_cell has 2 publishers (/rogue foreign)")
    (held,) = _run(sup, [5])
    assert held.safe and held.fault_code == FAULT_FOREIGN_PUBLISHER and "/rogue" in held.fault_text
    sup.set_foreign(None)
    assert not sup.on_sample(6 * TS_NS, 100.0).safe


def test_reference_comes_from_the_profile_at_the_stamp():
    from sftb_controller.chirp import thesis_chirp

    sup = supervisor()
    sup.profile = thesis_chirp()
    out = sup.on_sample(2_500_000, 0.0)
    assert out.reference_pa == pytest.approx(float(sup.profile.evaluate(2.5e-3)), rel=0, abs=0)


def test_gain_checks_name_the_rule_and_quote_the_margins():
    env = GainEnvelope()
    plant = PlantParameters()
    gm, pm = control_margins(plant, *STABLE, TS)
    assert gm > 6.0 and pm > 45.0  # the oracle: STABLE passes the floors
    verdict = check_gains(*STABLE, env, plant, TS, 1)
    assert f"GM {gm:.2f} dB (floor 6 dB)" in verdict and "PM 83.3" in verdict, verdict
    gm_low, pm_low = control_margins(plant, *LOW_PM, TS)
    assert pm_low < 45.0 < 180 and gm_low > 6.0  # the oracle: PM below the floor
    cases = [
        ((math.nan, 1e-6), "kp: must be finite"),
        ((1e-7, -1.0), "ki: must be >= 0"),
        ((1.0, 0.0), "outside the gain envelope"),
        (THESIS, "unstable at period 0.0001 s with 1 sample"),
        (LOW_PM, rf"phase margin below the floor .*PM {pm_low:.2f} deg \(floor 45 deg\)"),
    ]
    for gains, message in cases:
        with pytest.raises(GainRejectedError, match=message):
            check_gains(*gains, env, plant, TS, 1)
    # the floors are the caller's: 15 deg lets LOW_PM pass
    check_gains(*LOW_PM, env, plant, TS, 1, 6.0, 15.0)
    assert check_gains(*THESIS, env, None, TS, 1) == ENVELOPE_ONLY  # no model: envelope only


def test_a_spectral_radius_of_0_9999_is_refused_for_want_of_margin():
    """Issue 12: stable on paper (radius < 1), no margin: refused, quoting GM and the floor."""
    from sftb_controller.analysis.loops import closed_loop_poles

    plant = PlantParameters()

    def radius(scale: float) -> float:
        return closed_loop_poles(
            plant, 1e-6 * scale, 1e-5 * scale, LoopModel("deployed", TS, 1)
        ).spectral_radius

    lo, hi = 0.1, 1.0  # 0.99942 at 0.1 (1e-7, 1e-6), 1.011 at 1 (1e-6, 1e-5)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if radius(mid) < 0.9999 else (lo, mid)
    kp, ki = 1e-6 * lo, 1e-5 * lo
    assert radius(lo) == pytest.approx(0.9999, abs=1e-6)
    gm, _ = control_margins(plant, kp, ki, TS)
    assert gm < 6.0  # the oracle
    with pytest.raises(GainRejectedError, match=r"gain margin below the floor.*floor 6 dB"):
        check_gains(kp, ki, GainEnvelope(), plant, TS, 1)


def test_chain_channel_margins_match_python_control():
    """The RFTB's resistive load cell (no cancellation): the same check, on the chain model."""
    from sftb_controller.analysis.margins import loop_margins
    from sftb_sim.chain import load_description

    model = load_description("rftb").model()
    kp, ki, period = 5e-6, 4.8e-4, 1e-3  # the README's RFTB example
    gm, pm = control_margins(model, kp, ki, period)
    m = loop_margins(model, kp, ki, LoopModel("deployed", period, 1))
    assert m.stable and m.gain_db == pytest.approx(gm, abs=1e-3)
    assert m.phase_deg == pytest.approx(pm, abs=1e-2)
    assert "stable at period 0.001 s" in check_gains(kp, ki, GainEnvelope(), model, period, 1)
    with pytest.raises(GainRejectedError, match=r"gain margin below the floor .*GM 3\.71 dB"):
        check_gains(5e-5, 4.8e-3, GainEnvelope(), model, period, 1)  # python-control: 3.71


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


def test_a_lockstep_twin_holding_after_the_trial_is_routine_a_silence_mid_trial_is_not():
    """The watchdog's log level (INFO when routine, ERROR for a fault) follows the loop's
    state: the lockstep twin holds after the trial profile's last sample (its run_steps) or
    at sample 0 (reset, at rest); a silence mid-trial, without a profile or in real time is
    a fault."""
    from sftb_controller.chirp import thesis_chirp

    period_ns = round(TS * 1e9)
    sup = LoopSupervisor(PIConfig(kp=1e-6, ki=1e-5, period_s=TS), lockstep=True)
    assert sup.trip_is_routine(None, TS)  # nothing received since start: nothing driven
    assert sup.trip_is_routine(0, TS)  # held at sample 0 (reset with run_steps 1)
    assert not sup.trip_is_routine(5 * period_ns, TS)  # a free-running twin went silent
    sup.profile = thesis_chirp()  # 1 s: samples 0 .. 10000
    last_ns = 10_000 * period_ns
    assert sup.trip_is_routine(last_ns, TS)  # the twin holds after the trial's last sample
    assert not sup.trip_is_routine(last_ns - period_ns, TS)  # one sample short: lost
    assert not sup.trip_is_routine(4_000 * period_ns, TS)  # the twin died mid-trial
    realtime = LoopSupervisor(PIConfig(kp=1e-6, ki=1e-5, period_s=TS), lockstep=False)
    realtime.profile = thesis_chirp()
    assert not realtime.trip_is_routine(last_ns, TS)  # a rig's silence is always a fault
    assert not realtime.trip_is_routine(0, TS)
    assert realtime.trip_is_routine(None, TS)  # the bridge or the rig is not up yet


def test_a_twins_own_sample_0_before_the_trials_does_not_use_up_the_handshake():
    """A twin that has just come up sends its sample 0; the trial's reset follows at once
    with another sample 0. Both start the episode (the trial's last, from rest); once the
    episode moves past stamp 0 the handshake is spent and a stray stamp-0 sample is dropped
    (a fresh-clone run looped for 36 s on the trial's dropped sample 0)."""
    sup = supervisor()
    sup.setpoint_pa = 1000.0
    for k in range(5):
        sup.on_sample(k * 100_000, 0.0)  # the loop before the trial
    sup.arm()
    assert sup.on_sample(0, 3.0).fault_code == FAULT_NONE  # the new twin's own sample 0
    trial = sup.on_sample(0, 7.0)  # the trial's sample 0
    fresh = supervisor()
    fresh.setpoint_pa = 1000.0
    assert trial == fresh.on_sample(0, 7.0)  # from rest
    assert sup.on_sample(100_000, 7.0).fault_code == FAULT_NONE
    assert sup.on_sample(0, 9.0) is None  # no handshake left


def test_a_twins_first_samples_after_the_handshake_do_not_use_it_up():
    """A controller that has answered nothing yet gets the trial's handshake, then the
    freshly started twin's own samples 0 and 1 (two in flight at one sample of delay), then
    the trial's reset's sample 0: that one starts the trial, from rest (a fresh-clone CI run
    dropped it at every resend for 70 s: samples 0 and 1 had spent the handshake). The
    handshake is spent once the trial has moved past the samples in flight."""
    sup = supervisor()
    sup.setpoint_pa = 1000.0
    sup.arm()
    assert sup.on_sample(0, 0.62).fault_code == FAULT_NONE  # the twin's own episode
    assert sup.on_sample(100_000, 0.7).fault_code == FAULT_NONE
    trial = sup.on_sample(0, 5.0)  # the trial's sample 0
    fresh = supervisor()
    fresh.setpoint_pa = 1000.0
    assert trial == fresh.on_sample(0, 5.0)  # from rest
    for k in range(1, LOCKSTEP_MAX_IN_FLIGHT + 2):
        assert sup.on_sample(k * 100_000, 5.0).fault_code == FAULT_NONE
    assert sup.on_sample(0, 9.0) is None  # no handshake left


def test_a_trial_reseeded_like_the_twins_start_is_not_taken_for_a_retransmission():
    """The twin starts with seed 7 and the trial reseeds 7: the trial's first samples equal
    those of the twin's own first episode. Their episode (frame id) differs, so the trial's
    sample 0 starts the trial from rest; a fresh-clone run took samples 0-2 for resends
    and then failed on sample 3 ("measurement stamp repeated with another value")."""
    sup = supervisor()
    sup.setpoint_pa = 1000.0
    sup.arm()
    for k, y in enumerate((0.5, 0.6, 0.7, 0.8)):
        assert sup.on_sample(k * 100_000, y, "load_cell#0").fault_code == FAULT_NONE
    fresh = supervisor()
    fresh.setpoint_pa = 1000.0
    answers = []
    for k, y in enumerate((0.5, 0.6, 0.7, 0.9)):  # the same samples, then another value
        answers.append(sup.on_sample(k * 100_000, y, "load_cell#1"))
        assert answers[-1] == fresh.on_sample(k * 100_000, y, "load_cell#1"), k
    assert sup.on_sample(200_000, 0.7, "load_cell#1") == answers[2]  # a resend within it


def test_sample_0_sent_again_after_a_safe_hold_starts_the_loop():
    """A controller that comes up holds safe until its model's publisher is named; the twin,
    which ignored that answer (the controller's own writer not yet named either), sends
    sample 0 again: it must be answered from rest, not dropped as an unannounced episode
    (a fresh-clone run stalled on it for 60 s)."""
    sup = supervisor()
    sup.setpoint_pa = 1000.0
    sup.hold_safe("a new model awaits its publisher's name")
    assert sup.on_sample(0, 5.0).fault_code == FAULT_GAINS_UNSAFE
    assert sup.on_sample(0, 5.0).fault_code == FAULT_GAINS_UNSAFE  # again, still held
    sup.reconfigure(sup.pi.config)  # the model is judged: the gains pass, the hold ends
    fresh = supervisor()
    fresh.setpoint_pa = 1000.0
    assert sup.on_sample(0, 5.0) == fresh.on_sample(0, 5.0)
    assert sup.on_sample(100_000, 6.0) == fresh.on_sample(100_000, 6.0)
    assert sup.on_sample(0, 7.0) is None  # a stepped stamp 0 again: no episode unannounced
