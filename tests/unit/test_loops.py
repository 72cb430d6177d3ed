"""Tests of the linear PI loops (sftb_controller.analysis.loops): models, responses, poles,
stability."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from thesis_tables import TABLE7

from sftb_controller.analysis import loops
from sftb_controller.analysis.loops import (
    LoopModel,
    LoopResponse,
    closed_loop_continuous,
    closed_loop_deployed,
    closed_loop_poles,
    loop_frequency_response,
    open_loop_modes,
    sensed_plant_response_zoh,
    transition_matrix,
)
from sftb_sim.plant import (
    PlantParameters,
    discretize_zoh,
    physical_state_space,
)

NOMINAL = PlantParameters()
DESIGNS = {
    "nominal": (NOMINAL, 1.4e-6, 3.3e-5),
    "controller-only": (NOMINAL, 1.465e-6, 3.256e-5),
    "integrated": (TABLE7, 9.701e-7, 1.407e-5),
}
KP, KI = 1.4e-6, 3.3e-5


def _reference_loop_continuous(p, kp, ki, omega):
    """C(jw) H(jw) G(jw) from the physical matrices by direct solves."""
    A, B, C, _ = physical_state_space(p)
    out = []
    for w in omega:
        s = 1j * w
        G = (C @ np.linalg.solve(s * np.eye(6) - A, B))[0, 0]
        H = p.sensor_gain * s / (s + p.sensor_pole)
        out.append((kp + ki / s) * H * G)
    return np.array(out)


def _siso(Phi, Gamma, C, D, z, inp, out):
    """Transfer function of a discrete (or, with z = s, continuous) model at one point."""
    return C[out] @ np.linalg.solve(z * np.eye(Phi.shape[0]) - Phi, Gamma[:, inp]) + D[out, inp]


# ----------------------------------------------------------------------------------------------
# Continuous loop


def test_continuous_nominal_poles():
    result = closed_loop_poles(NOMINAL, KP, KI, LoopModel("continuous"))
    assert result.cancelled_modes == 1 and result.stable
    assert result.poles.size == 7 and result.spectral_radius is None
    pairs = result.poles[result.poles.imag > 0]
    dominant = pairs[np.argmin(np.abs(pairs))]
    assert abs(dominant) / (2 * math.pi) == pytest.approx(379.7, abs=0.5)
    assert -dominant.real / abs(dominant) == pytest.approx(0.07, abs=0.002)
    assert result.max_real_part_rad_s == pytest.approx(np.max(result.poles.real))
    assert result.max_real_part_rad_s < 0


def test_continuous_full_loop_has_an_exact_zero_eigenvalue():
    cl = closed_loop_continuous(NOMINAL, KP, KI)
    assert cl.n_states == 8 and cl.state_scale.shape == (8,)
    values = np.linalg.eigvals(cl.A)
    k = np.argmin(np.abs(values))
    assert abs(values[k]) < 1e-9  # the other poles are >= 22 rad/s away
    remaining = np.delete(values, k)
    reduced = closed_loop_poles(NOMINAL, KP, KI, LoopModel("continuous")).poles
    for pole in reduced:
        assert np.min(np.abs(remaining - pole)) < 1e-8 * abs(pole)


def test_continuous_without_integrator_cancels_nothing():
    for ki in (0.0, 1e-17):
        result = closed_loop_poles(NOMINAL, KP, ki, LoopModel("continuous"))
        assert result.cancelled_modes == 0 and result.poles.size == 7
        cl = closed_loop_continuous(NOMINAL, KP, ki)
        assert cl.n_states == 7
        np.testing.assert_allclose(
            np.sort_complex(np.linalg.eigvals(cl.A)), np.sort_complex(result.poles), rtol=1e-9
        )
        assert np.min(np.abs(result.poles)) > 1e-4


def test_continuous_closed_loop_transfer_functions():
    cl = closed_loop_continuous(NOMINAL, KP, KI)
    for w in (0.3, 50.0, 2400.0, 1.7e4):
        L = _reference_loop_continuous(NOMINAL, KP, KI, [w])[0]
        s = 1j * w
        e_r = _siso(cl.A, cl.B, cl.C, cl.D, s, 0, 0)
        e_n = _siso(cl.A, cl.B, cl.C, cl.D, s, 1, 0)
        u_r = _siso(cl.A, cl.B, cl.C, cl.D, s, 0, 1)
        assert e_r == pytest.approx(1 / (1 + L), rel=1e-7)
        assert e_n == pytest.approx(-1 / (1 + L), rel=1e-7)
        assert u_r == pytest.approx((KP + KI / s) / (1 + L), rel=1e-7)


def test_continuous_loop_response_matches_direct_products():
    omega = np.geomspace(1e-3, 1e5, 41)
    np.testing.assert_allclose(
        loop_frequency_response(NOMINAL, KP, KI, omega, LoopModel("continuous")),
        _reference_loop_continuous(NOMINAL, KP, KI, omega),
        rtol=1e-8,
    )
    # Finite at w = 0 (the sensor's zero cancels the integrator): K Ki G(0)/p.
    G0 = 60577.0 * 17512.0 / (60577.0 + 17512.0) / 0.001  # approx, springs in series
    L0 = loop_frequency_response(NOMINAL, KP, KI, 0.0, LoopModel("continuous"))
    assert L0.real == pytest.approx(KI * G0 / 0.1, rel=1e-3) and abs(L0.imag) < 1e-9 * L0.real


# ----------------------------------------------------------------------------------------------
# Deployed loop


@pytest.mark.parametrize("delay", [0, 1, 2])
def test_deployed_full_loop_has_an_exact_unit_eigenvalue(delay):
    Phi, Gamma, Cout, Dout = closed_loop_deployed(NOMINAL, KP, KI, 1e-4, delay)
    assert Phi.shape == (8 + delay, 8 + delay) and Gamma.shape == (8 + delay, 2)
    assert Cout.shape == (2, 8 + delay) and Dout.shape == (2, 2)
    values = np.linalg.eigvals(Phi)
    k = np.argmin(np.abs(values - 1))
    assert abs(values[k] - 1) < 1e-12
    result = closed_loop_poles(NOMINAL, KP, KI, LoopModel("deployed", 1e-4, delay))
    assert result.cancelled_modes == 1 and result.poles.size == 7 + delay
    remaining = np.delete(values, k)
    for pole in result.poles:
        assert np.min(np.abs(remaining - pole)) < 1e-10
    assert result.spectral_radius == pytest.approx(np.max(np.abs(remaining)), rel=1e-12)


@pytest.mark.parametrize("design", DESIGNS)
@pytest.mark.parametrize("period_s", [1e-3, 5e-4, 2e-4, 1e-4])
def test_thesis_gains_are_unstable_as_deployed(design, period_s):
    p, kp, ki = DESIGNS[design]
    result = closed_loop_poles(p, kp, ki, LoopModel("deployed", period_s, 1))
    assert not result.stable
    assert result.spectral_radius > 1.02
    assert result.cancelled_modes == 1
    # The same gains are stable in the thesis's continuous loop.
    assert closed_loop_poles(p, kp, ki, LoopModel("continuous")).stable


def test_nominal_without_delay_is_barely_stable():
    result = closed_loop_poles(NOMINAL, KP, KI, LoopModel("deployed", 1e-4, 0))
    assert result.stable and 0.99 < result.spectral_radius < 1.0


def test_deployed_time_domain_semantics():
    """u_k = Kp e_k + Ki Ts sum_{j<=k} e_j, applied over [t_{k+d}, t_{k+d+1}) through a hold."""
    period_s = 2e-4
    ps = NOMINAL.plant_with_sensor()
    Ad, Bd = discretize_zoh(ps, period_s)
    rng = np.random.default_rng(1)
    steps = 40
    r = 1e4 * np.sin(np.arange(steps) * 0.3)
    n = rng.normal(0, 1.7, steps)
    for delay in (0, 1, 3):
        Phi, Gamma, Cout, Dout = closed_loop_deployed(NOMINAL, KP, KI, period_s, delay)
        state = np.zeros(Phi.shape[0])
        xi = np.zeros(7)
        commands = [0.0] * delay
        integral = 0.0
        for k in range(steps):
            e = r[k] - (ps.C[0] @ xi + n[k])
            integral += period_s * e
            u = KP * e + KI * integral
            commands.append(u)
            out = Cout @ state + Dout @ [r[k], n[k]]
            assert out[0] == pytest.approx(e, rel=1e-9, abs=1e-9)
            assert out[1] == pytest.approx(u, rel=1e-9, abs=1e-15)
            state = Phi @ state + Gamma @ [r[k], n[k]]
            xi = Ad @ xi + Bd[:, 0] * commands[k]
        np.testing.assert_allclose(state[:7], xi, rtol=1e-9, atol=1e-12)


def test_zoh_keeps_the_zero_at_one_exactly():
    """(H G)_zoh(z) = (z - 1) F_imp(z): the cancellation-free form equals the direct one."""
    for period_s in (1e-4, 1e-3):
        omega = np.linspace(0.5, math.pi / period_s, 13)
        direct = sensed_plant_response_zoh(NOMINAL, omega, period_s)
        # kp = 1, ki = 0, no delay: L(z) = (H G)_zoh(z).
        form = loop_frequency_response(NOMINAL, 1.0, 0.0, omega, LoopModel("deployed", period_s, 0))
        np.testing.assert_allclose(form, direct, rtol=1e-8)


@pytest.mark.parametrize("delay", [0, 1])
def test_deployed_loop_response_and_closed_loop_agree(delay):
    period_s = 1e-4
    Phi, Gamma, Cout, Dout = closed_loop_deployed(NOMINAL, KP, KI, period_s, delay)
    for w in (3.0, 500.0, 2370.0, 2.0e4):
        z = np.exp(1j * w * period_s)
        gain = loop_frequency_response(NOMINAL, KP, KI, w, LoopModel("deployed", period_s, delay))
        Cz = KP + KI * period_s * z / (z - 1)
        hg = sensed_plant_response_zoh(NOMINAL, w, period_s)
        assert gain == pytest.approx(Cz * z ** (-delay) * hg, rel=1e-7)
        assert _siso(Phi, Gamma, Cout, Dout, z, 0, 0) == pytest.approx(1 / (1 + gain), rel=1e-7)
        assert _siso(Phi, Gamma, Cout, Dout, z, 0, 1) == pytest.approx(Cz / (1 + gain), rel=1e-7)


def test_direct_solve_fallback_matches_modal_evaluation(monkeypatch):
    omega = np.geomspace(0.1, math.pi / 1e-4, 50)
    cases = [
        LoopModel("continuous"),
        LoopModel("deployed", 1e-4, 1),
        LoopModel("deployed", 1e-3, 0),
    ]
    modal = [LoopResponse(NOMINAL, KP, KI, case)(omega) for case in cases]
    poles = [closed_loop_poles(NOMINAL, KP, KI, case).poles for case in cases]
    monkeypatch.setattr(loops, "EIGENVECTOR_COND_LIMIT", 0.0)
    for case, expected, expected_poles in zip(cases, modal, poles, strict=True):
        np.testing.assert_allclose(LoopResponse(NOMINAL, KP, KI, case)(omega), expected, rtol=1e-8)
        np.testing.assert_allclose(
            np.sort_complex(closed_loop_poles(NOMINAL, KP, KI, case).poles),
            np.sort_complex(expected_poles),
            rtol=1e-9,
            atol=1e-12,
        )


def test_modal_form_reproduces_the_response_solved_directly(monkeypatch):
    # L = x^-d sum_k w_k / (x - p_k), the form the co-design's compiled refinement evaluates.
    omega = np.geomspace(0.1, math.pi / 1e-4, 50)
    cases = [("continuous", 1e-4, 0), ("deployed", 1e-4, 1), ("deployed", 1e-3, 2)]
    formula = []
    for kind, period_s, delay in cases:
        poles, weights = LoopResponse(NOMINAL, KP, KI, LoopModel(kind, period_s, delay)).modal_form
        x = 1j * omega if kind == "continuous" else np.exp(1j * omega * period_s)
        formula.append((weights / (x[:, None] - poles)).sum(axis=1) * x ** (-delay))
    monkeypatch.setattr(loops, "EIGENVECTOR_COND_LIMIT", 0.0)  # direct solves
    for case, expected in zip(cases, formula, strict=True):
        solved = LoopResponse(NOMINAL, KP, KI, LoopModel(*case))
        assert solved.modal_form is None
        np.testing.assert_allclose(solved(omega), expected, rtol=1e-8)


def test_transition_matrix_matches_expm():
    A = TABLE7.plant_with_sensor().A
    for period_s in (1e-4, 1e-3):
        expected = scipy.linalg.expm(A * period_s)
        np.testing.assert_allclose(transition_matrix(A, period_s), expected, atol=1e-11)


def test_open_loop_modes_alias_in_the_deployed_loop():
    centres, widths = open_loop_modes(NOMINAL, LoopModel("continuous"))
    assert np.max(centres) == pytest.approx(66534.4, rel=1e-5)
    aliased, _ = open_loop_modes(NOMINAL, LoopModel("deployed", 1e-4))
    assert np.all(aliased <= math.pi / 1e-4)
    assert np.min(np.abs(aliased - (66534.4 - 2 * math.pi / 1e-4))) < 1.0
    assert np.all(widths >= 0)


# ----------------------------------------------------------------------------------------------
# Argument checks


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"kp": -1e-6}, "kp"),
        ({"kp": math.nan}, "kp"),
        ({"ki": math.inf}, "ki"),
        ({"ki": "1e-5"}, "ki"),
        ({"period_s": 0.0}, "period_s"),
        ({"delay": -1}, "delay"),
        ({"delay": 1.5}, "delay"),
        ({"delay": True}, "delay"),
        ({"kind": "hybrid"}, "loop"),
    ],
)
def test_bad_arguments_are_named(kwargs, name):
    gains = {"kp": KP, "ki": KI}
    fields = {"kind": "deployed", "period_s": 1e-4, "delay": 1}
    for key, value in kwargs.items():
        (gains if key in gains else fields)[key] = value
    with pytest.raises(ValueError, match=rf"^{name}: "):
        closed_loop_poles(NOMINAL, loop=LoopModel(**fields), **gains)
