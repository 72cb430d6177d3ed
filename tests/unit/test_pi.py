"""Discrete PI law: the fixed form, saturation, anti-windup, bumpless gain changes, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sftb_controller.pi import (
    ANTI_WINDUP_MODES,
    PIConfig,
    PIConfigError,
    PIController,
    initial_state,
    pi_step,
)

TS = 1e-3


def run(ctrl: PIController, errors) -> np.ndarray:
    """Commands for an error sequence."""
    return np.array([ctrl.step(e).command for e in errors])


@given(
    st.lists(st.floats(-1e4, 1e4), min_size=1, max_size=60),
    st.floats(0.0, 1e-3),
    st.floats(0.0, 1e-1),
)
@settings(max_examples=60, deadline=None)
def test_law_is_kp_e_plus_ki_ts_cumulative_sum(errors, kp, ki):
    ctrl = PIController(PIConfig(kp, ki, TS, -1e12, 1e12))
    e = np.array(errors)
    expected = kp * e + ki * TS * np.cumsum(e)
    got = run(ctrl, e)
    scale = kp * np.abs(e).max() + ki * TS * np.abs(e).sum() + 1e-300
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * scale)


def test_step_result_terms():
    ctrl = PIController(PIConfig(2.0, 10.0, TS, -100.0, 100.0))
    first = ctrl.step(3.0)
    assert first.p_term == 6.0
    assert first.i_term == pytest.approx(10.0 * TS * 3.0, rel=1e-15)
    assert first.unsaturated == first.p_term + first.i_term == first.command
    assert not first.saturated
    second = ctrl.step(1.0)
    assert second.i_term == pytest.approx(10.0 * TS * 4.0, rel=1e-15)


def test_loading_the_kernel_leaves_the_law_as_it_is():
    """load_kernels (the controller node calls it at start-up) between samples changes no
    output and no state: the same outputs as a law that never called it."""
    ref, loaded = (PIController(PIConfig(2.0, 10.0, TS, -1.0, 1.0)) for _ in range(2))
    for k, e in enumerate([3.0, 0.01, -0.2, 0.05, 0.3]):
        if k in (0, 2):
            loaded.load_kernels()
        assert loaded.step(e) == ref.step(e)
    assert loaded.integral_v == ref.integral_v


def test_p_only_when_ki_is_zero():
    ctrl = PIController(PIConfig(0.5, 0.0, TS))
    for e in (1.0, -3.0, 7.0, 0.0):
        s = ctrl.step(e)
        assert s.i_term == 0.0
        assert s.command == 0.5 * e
    assert ctrl.integral_v == 0.0


def test_saturation_clips_and_flags():
    ctrl = PIController(PIConfig(1.0, 0.0, TS, -2.0, 3.0))
    high, low, inside = ctrl.step(5.0), ctrl.step(-5.0), ctrl.step(1.0)
    assert (high.command, high.unsaturated, high.saturated) == (3.0, 5.0, True)
    assert (low.command, low.unsaturated, low.saturated) == (-2.0, -5.0, True)
    assert (inside.command, inside.saturated) == (1.0, False)


# ----------------------------------------------------------------------------- anti-windup

KP, KI, U_MAX = 1.0, 100.0, 1.0  # Ki*Ts = 0.1 per unit error; Tt = Kp/Ki = 10 Ts


def windup(mode: str, push: int = 50) -> tuple[PIController, int]:
    """Saturate with e = +2 for ``push`` samples, then e = -0.5: samples until unsaturated."""
    ctrl = PIController(PIConfig(KP, KI, TS, -U_MAX, U_MAX, mode))
    run(ctrl, [2.0] * push)
    for n in range(1, 10_000):
        if not ctrl.step(-0.5).saturated:
            return ctrl, n
    raise AssertionError("never recovered")


def test_windup_none_integrates_through_saturation():
    ctrl = PIController(PIConfig(KP, KI, TS, -U_MAX, U_MAX, "none"))
    run(ctrl, [2.0] * 50)
    assert ctrl.integral_v == pytest.approx(50 * 0.2)
    # Recovery: u = -0.5 + 10 - 0.05 n <= 1  <=>  n >= 170 (up to rounding at the boundary).
    assert windup("none")[1] in (170, 171)


def test_windup_conditional_freezes_the_integral():
    ctrl = PIController(PIConfig(KP, KI, TS, -U_MAX, U_MAX, "conditional"))
    run(ctrl, [2.0] * 50)
    assert ctrl.integral_v == 0.0  # every increment would push further into saturation
    assert windup("conditional")[1] == 1
    # Inside saturation an error that pulls back out is still integrated.
    ctrl.reset()
    run(ctrl, [2.0] * 5)
    s = ctrl.step(-0.1)  # unsaturated -0.1 + 0 - 0.01: not saturated, integrates
    assert ctrl.integral_v == pytest.approx(-0.01) and not s.saturated
    ctrl.reset()
    ctrl.step(0.5)  # I = 0.05, u = 0.55
    s = ctrl.step(0.9)  # candidate 0.9 + 0.14 = 1.04 > 1 with a positive increment: skipped
    assert s.i_term == pytest.approx(0.05) and ctrl.integral_v == pytest.approx(0.05)
    assert s.command == pytest.approx(0.95) and not s.saturated


def test_windup_back_calculation_tracks_the_limit():
    ctrl = PIController(PIConfig(KP, KI, TS, -U_MAX, U_MAX, "back_calculation"))
    run(ctrl, [2.0] * 200)
    # Fixed point of I <- I + 0.2 + 0.1 (1 - (2 + I + 0.2)): I = 0.8.
    assert ctrl.integral_v == pytest.approx(0.8, rel=1e-9)
    assert windup("back_calculation")[1] == 1
    assert ctrl.config.tracking_gain == pytest.approx(0.1)


def test_windup_recovery_ordering_in_closed_loop():
    """First-order plant y' = (u - y)/tau, big reference step: windup overshoots most."""
    overshoot = {}
    for mode in ANTI_WINDUP_MODES:
        ctrl = PIController(PIConfig(2.0, 100.0, TS, -1.0, 1.0, mode))
        a = math.exp(-TS / 0.05)
        y, peak = 0.0, 0.0
        for _ in range(4000):
            u = ctrl.step(0.9 - y).command
            y = a * y + (1.0 - a) * u
            peak = max(peak, y)
        overshoot[mode] = peak - 0.9
        assert y == pytest.approx(0.9, abs=1e-3)
    assert overshoot["none"] > 0.05
    assert overshoot["none"] > 4 * max(overshoot["back_calculation"], overshoot["conditional"])


def test_explicit_tracking_time():
    cfg = PIConfig(KP, KI, TS, -U_MAX, U_MAX, "back_calculation", tracking_time_s=4 * TS)
    assert cfg.tracking_gain == 0.25
    assert PIConfig(0.0, KI, TS, anti_windup="back_calculation").tracking_gain == 1.0
    assert PIConfig(KP, 0.0, TS, anti_windup="back_calculation").tracking_gain == 0.0


# ----------------------------------------------------------------------------- bumpless


@pytest.mark.parametrize(("kp2", "ki2"), [(3.0, 40.0), (0.2, 0.0), (0.0, 5.0), (1.0, 10.0)])
def test_bumpless_gain_change_with_constant_error(kp2, ki2):
    """Definition: after set_gains, the new gains on the last error give the last output
    (zero jump), so with a constant error the next output differs from the last one by
    exactly the new integral increment Ki'*Ts*e, as it would without a change."""
    e = 0.37
    ctrl = PIController(PIConfig(1.0, 10.0, TS, -1e6, 1e6))
    last = run(ctrl, [e] * 25)[-1]
    ctrl.set_gains(kp2, ki2)
    assert kp2 * e + ctrl.integral_v == pytest.approx(last, rel=1e-14, abs=1e-15)
    nxt = ctrl.step(e)
    assert nxt.command - last == pytest.approx(ki2 * TS * e, rel=1e-9, abs=1e-14)
    assert (ctrl.config.kp, ctrl.config.ki) == (kp2, ki2)


def test_without_rebase_the_output_would_jump():
    e = 0.37
    ctrl = PIController(PIConfig(1.0, 10.0, TS))
    last = run(ctrl, [e] * 25)[-1]
    integral = ctrl.integral_v
    ctrl.set_gains(3.0, 10.0)
    assert ctrl.integral_v == pytest.approx(integral - 2.0 * e)
    assert abs((3.0 * e + integral) - last) == pytest.approx(2.0 * e)


def test_rejected_gain_change_leaves_controller_unchanged():
    ctrl = PIController(PIConfig(1.0, 10.0, TS))
    run(ctrl, [0.5] * 5)
    before = (ctrl.config, ctrl.integral_v)
    with pytest.raises(PIConfigError, match="kp"):
        ctrl.set_gains(-1.0, 10.0)
    with pytest.raises(PIConfigError, match="ki"):
        ctrl.set_gains(1.0, math.nan)
    assert (ctrl.config, ctrl.integral_v) == before


def test_reset_returns_to_rest():
    ctrl = PIController(PIConfig(1.0, 10.0, TS))
    first = run(ctrl, [1.0, -2.0, 3.0])
    ctrl.reset()
    assert ctrl.integral_v == 0.0
    np.testing.assert_array_equal(run(ctrl, [1.0, -2.0, 3.0]), first)
    ctrl.reset()
    ctrl.set_gains(2.0, 10.0)  # no last error after a reset: nothing to re-base
    assert ctrl.integral_v == 0.0


def test_non_finite_error_is_rejected_without_state_change():
    ctrl = PIController(PIConfig(1.0, 10.0, TS))
    ctrl.step(1.0)
    integral = ctrl.integral_v
    with pytest.raises(ValueError, match="error"):
        ctrl.step(math.inf)
    assert ctrl.integral_v == integral


def test_class_and_kernel_agree_bit_for_bit():
    cfg = PIConfig(1.3, 27.0, TS, -0.4, 0.6, "back_calculation")
    ctrl = PIController(cfg)
    arr, state = cfg.kernel_array(), initial_state()
    for e in np.random.default_rng(3).normal(0.0, 1.0, 300):
        s = ctrl.step(e)
        assert (s.p_term, s.i_term, s.unsaturated, s.command, s.saturated) == pi_step(arr, state, e)


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kp": -1.0}, "kp"),
        ({"kp": math.inf}, "kp"),
        ({"kp": "a"}, "kp"),
        ({"ki": -1e-9}, "ki"),
        ({"ki": math.nan}, "ki"),
        ({"period_s": 0.0}, "period_s"),
        ({"period_s": -1e-4}, "period_s"),
        ({"u_min_v": 1.0, "u_max_v": 1.0}, "u_min_v"),
        ({"u_max_v": math.inf}, "u_max_v"),
        ({"anti_windup": "clamp"}, "anti_windup"),
        ({"tracking_time_s": 1e-5}, "tracking_time_s"),
        ({"tracking_time_s": math.nan}, "tracking_time_s"),
    ],
)
def test_validation_names_field_and_rule(kwargs, field):
    values = {"kp": 1e-6, "ki": 3e-5, "period_s": 1e-4, **kwargs}
    with pytest.raises(PIConfigError) as info:
        PIConfig(**values)
    assert str(info.value).startswith(f"{field}: must")


def test_defaults():
    cfg = PIConfig(1.4e-6, 3.3e-5, 1e-4)
    assert (cfg.u_min_v, cfg.u_max_v, cfg.anti_windup) == (-10.0, 10.0, "none")
    assert ANTI_WINDUP_MODES == ("none", "conditional", "back_calculation")
