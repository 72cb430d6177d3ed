"""Parametric sensitivities (sftb_optimizer.design.sensitivity): Tables 3 and 8, bands."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from thesis_tables import TABLE3, TABLE7, TABLE8, TRUE_BAND, as_printed

from sftb_controller.analysis import loops
from sftb_optimizer.design.sensitivity import (
    band_omega,
    matlab_colon,
    max_sensitivities,
    sensitivities_at,
    sensitivity_functions,
    sensitivity_grid,
    sensitivity_magnitudes,
)
from sftb_sim.plant import (
    PARAMETER_NAMES,
    SENSITIVITY_NAMES,
    PlantParameters,
    state_space_derivatives,
)

NOMINAL = PlantParameters()


def _plant_response(p, omega):
    """G(jw) by direct solves on the scaled model (the physical one loses ~6 digits)."""
    ss = p.plant_state_space()
    return np.array(
        [(ss.C @ np.linalg.solve(1j * w * np.eye(6) - ss.A, ss.B))[0, 0] for w in omega]
    )


# ----------------------------------------------------------------------------------------------
# Bands


def test_thesis_grid_is_the_matlab_colon_range():
    omega = band_omega("thesis")
    assert omega.size == 86
    assert omega[0] == math.pi / 180
    assert omega[-1] == pytest.approx(math.pi / 180 + 0.85, abs=1e-15)
    np.testing.assert_allclose(np.diff(omega), 0.01, atol=1e-15)
    assert band_omega("thesis", 1.0, 50.0, points=7).size == 86  # points only for "hz"


def test_matlab_colon_semantics():
    v = matlab_colon(0.0, 0.1, 1.0)
    assert v.size == 11 and v[-1] == 1.0 and v[5] == 0.5 and v[3] == 0.30000000000000004
    assert matlab_colon(0.0, 0.1, 0.3).tolist()[-1] == 0.3  # 0.1*3 != 0.3, MATLAB ends at 0.3
    assert matlab_colon(1.0, 1.0, 0.5).size == 0
    assert matlab_colon(1.0, 0.3, 2.0).tolist() == pytest.approx([1.0, 1.3, 1.6, 1.9])
    with pytest.raises(ValueError, match=r"^step"):
        matlab_colon(0.0, 0.0, 1.0)


def test_true_band():
    omega = band_omega("hz", 1.0, 50.0, points=500)
    assert omega.size == 500
    assert omega[0] == pytest.approx(2 * math.pi) and omega[-1] == pytest.approx(100 * math.pi)
    assert np.all(np.diff(omega) > 0)


@pytest.mark.parametrize(
    ("args", "match"),
    [(("octave",), "band"), (("hz", 0.0, 50.0), "fmin_hz"), (("hz", 50.0, 1.0), "fmin_hz")],
)
def test_bad_band_arguments(args, match):
    with pytest.raises(ValueError, match=rf"^{match}"):
        band_omega(*args)


# ----------------------------------------------------------------------------------------------
# The thesis's tables and the true band


@pytest.mark.parametrize(("p", "table"), [(NOMINAL, TABLE3), (TABLE7, TABLE8)], ids=["3", "8"])
def test_tables_3_and_8_on_the_thesis_grid(p, table):
    result = max_sensitivities(p, band="thesis")
    assert result.band == "thesis" and result.points == 86
    assert tuple(result.values) == SENSITIVITY_NAMES
    for name, printed in zip(SENSITIVITY_NAMES, table, strict=True):
        assert as_printed(result.values[name], printed) == printed, name
        significant = float(printed)
        assert result.values[name] == pytest.approx(
            significant, rel=5e-4 if "e" in printed else 0.05
        )


def test_thesis_grid_is_in_effect_dc():
    """On 0.017-0.87 rad/s the masses never enter; k0 and k12 reduce to stiffness ratios."""
    for p in (NOMINAL, TABLE7):
        values = max_sensitivities(p, band="thesis").values
        assert values["k0"] == pytest.approx(p.k12 / (p.k0 + p.k12), rel=1e-4)
        assert values["k12"] == pytest.approx(p.k0 / (p.k0 + p.k12), rel=1e-4)
        heavier = max_sensitivities(p.replace(m1=5.0, m2=5.0, m3=5.0), band="thesis").values
        for name in SENSITIVITY_NAMES:
            assert heavier[name] == pytest.approx(values[name], rel=1e-3), name


def test_true_band_nominal_maxima():
    result = max_sensitivities(NOMINAL, band="hz")
    for name, expected in TRUE_BAND.items():
        assert f"{result.values[name]:.3e}" == f"{expected:.3e}", name
    # All nominal maxima lie on a band edge (k12 at 1 Hz, the others at 50 Hz).
    assert result.argmax_omega_rad_s["k12"] == pytest.approx(2 * math.pi)
    assert result.argmax_omega_rad_s["b1"] == pytest.approx(100 * math.pi)


def test_true_band_breaks_the_table_5_ceilings_for_b1_and_kt():
    values = max_sensitivities(NOMINAL, band="hz").values
    assert values["b1"] / 0.0025 == pytest.approx(211, abs=0.5)
    assert values["kt"] / 5e-5 == pytest.approx(7.0, abs=0.05)


def test_result_carries_its_band():
    result = max_sensitivities(NOMINAL, band="hz", names=("k12", "b1"))
    data = json.loads(json.dumps(result.to_json()))
    assert data["band"] == "hz" and "2*pi*f" in data["band_description"]
    assert set(data["values"]) == {"k12", "b1"}
    assert data["omega_min_rad_s"] == pytest.approx(2 * math.pi)
    assert data["omega_max_rad_s"] == pytest.approx(100 * math.pi)
    thesis = max_sensitivities(NOMINAL, band="thesis").to_json()
    assert thesis["band"] == "thesis" and "pi/180" in thesis["band_description"]


def test_a_lightly_damped_mode_in_the_band_is_resolved():
    # m1 mode at about 20 Hz with zeta ~ 0.003: a sharp interior peak.
    p = NOMINAL.replace(k0=2000.0, k12=2000.0, m1=0.25, b1=0.1)
    omega_mode = np.linalg.eigvals(p.plant_state_space().A)
    omega_mode = omega_mode[(omega_mode.imag > 0) & (np.abs(omega_mode) < 300)][0]
    assert 2 * math.pi < omega_mode.imag < 100 * math.pi
    result = max_sensitivities(p, band="hz", names=("k12", "b1"))
    fine = np.linspace(omega_mode.imag - 2.0, omega_mode.imag + 2.0, 40001)
    exact = sensitivity_magnitudes(p, fine, ("k12", "b1")).max(axis=1)
    assert result.values["k12"] == pytest.approx(exact[0], rel=1e-3)
    assert result.values["b1"] == pytest.approx(exact[1], rel=1e-3)
    assert sensitivity_grid(p).size > band_omega("hz").size


# ----------------------------------------------------------------------------------------------
# Analytic derivatives, accuracy, speed


# A design on which every parameter matters, so that finite differences of G resolve all twelve
# sensitivities (at the nominal design S_bt is ~1e-16 at low frequency, below rounding).
PROBE = NOMINAL.replace(kt=2e6, kc=3e6, bt=300.0, ks=2e4, b2=80.0, cs=0.01)


@pytest.mark.parametrize("p", [NOMINAL, PROBE], ids=["nominal", "probe"])
@pytest.mark.parametrize("name", PARAMETER_NAMES)
def test_sensitivity_matches_central_differences(p, name):
    omega = np.array([0.05, 2 * math.pi, 100 * math.pi, 2000.0, 16000.0])
    value = getattr(p, name)
    h = 1e-3 * value
    G = _plant_response(p, omega)
    dG = (
        _plant_response(p.replace(**{name: value + h}), omega)
        - _plant_response(p.replace(**{name: value - h}), omega)
    ) / (2 * h)
    numeric = dG * value / G
    analytic = sensitivity_functions(p, omega, (name,))[0]
    resolved = np.abs(numeric) > 1e-8  # finite differences lose the smaller ones to rounding
    assert resolved.sum() >= (1 if p is NOMINAL else 4)
    np.testing.assert_allclose(analytic[resolved], numeric[resolved], rtol=1e-4)


def test_sensitivity_of_cs_is_minus_one_and_derivatives_are_consistent():
    omega = np.array([1.0, 100.0, 5000.0])
    np.testing.assert_allclose(sensitivity_functions(NOMINAL, omega, ("cs",))[0], -1.0)
    dA, _, _ = state_space_derivatives(NOMINAL, "b1")
    assert np.count_nonzero(dA) == 1


def _direct_sensitivities(p, omega, names=SENSITIVITY_NAMES):
    """Reference: batched solves for R B and C R, then the analytic formula."""
    ss = p.plant_state_space()
    T = ss.state_scale
    shifted = 1j * omega[:, None, None] * np.eye(6) - ss.A
    right = np.linalg.solve(shifted, np.broadcast_to(ss.B.astype(complex), (omega.size, 6, 1)))
    left = np.linalg.solve(
        np.swapaxes(shifted, 1, 2), np.broadcast_to(ss.C.T.astype(complex), (omega.size, 6, 1))
    )
    right, left = right[..., 0], left[..., 0]
    G = right @ ss.C[0]
    out = []
    for name in names:
        dA, dB, dC = state_space_derivatives(p, name)
        dA = dA * T[None, :] / T[:, None]
        dG = np.einsum("ni,ij,nj->n", left, dA, right) + right @ (dC[0] * T) + left @ (dB[:, 0] / T)
        out.append(dG * getattr(p, name) / G)
    return np.array(out)


def test_modal_evaluation_matches_direct_solves_on_30k_points():
    omega = 2 * math.pi * np.linspace(1.0, 50.0, 30000)
    for p in (NOMINAL, TABLE7):
        fast = sensitivity_functions(p, omega)
        reference = _direct_sensitivities(p, omega)
        np.testing.assert_allclose(fast, reference, rtol=1e-8)


def test_sensitivities_at_are_each_parameters_function_at_its_own_frequency():
    # The co-design's Danskin gradients: S_p at the frequency of p's maximum, one per name.
    omega = 2 * math.pi * np.array([1.0, 3.0, 7.0, 12.0, 20.0, 31.0, 44.0, 50.0])
    for p in (NOMINAL, TABLE7):
        reference = _direct_sensitivities(p, omega)  # (names, frequencies)
        np.testing.assert_allclose(sensitivities_at(p, omega), np.diag(reference), rtol=1e-8)
    names = ("b1", "kt")
    np.testing.assert_allclose(
        sensitivities_at(TABLE7, omega[:2], names),
        np.diag(_direct_sensitivities(TABLE7, omega[:2], names)),
        rtol=1e-8,
    )
    with pytest.raises(ValueError, match=r"^omega_rad_s: one frequency per name"):
        sensitivities_at(NOMINAL, omega[:3])


def test_sensitivities_at_of_many_plants_are_each_plants_own():
    # A gradient's stencil in one call: row q is plant q's figures, as if asked alone.
    omega = 2 * math.pi * np.array([1.0, 3.0, 7.0, 12.0, 20.0, 31.0, 44.0, 50.0])
    plants = [NOMINAL, TABLE7, NOMINAL.replace(b1=0.0, m2=3.4), TABLE7.replace(kt=2e6)]
    rows = sensitivities_at(plants, omega)
    assert rows.shape == (len(plants), len(SENSITIVITY_NAMES))
    for row, p in zip(rows, plants, strict=True):
        np.testing.assert_allclose(row, np.diag(_direct_sensitivities(p, omega)), rtol=1e-8)


def test_direct_solve_fallback(monkeypatch):
    omega = 2 * math.pi * np.geomspace(1.0, 50.0, 200)
    expected = sensitivity_functions(TABLE7, omega)
    monkeypatch.setattr(loops, "EIGENVECTOR_COND_LIMIT", 0.0)
    np.testing.assert_allclose(sensitivity_functions(TABLE7, omega), expected, rtol=1e-9)


def test_bad_names():
    with pytest.raises(ValueError, match=r"^names: sensor_gain"):
        max_sensitivities(NOMINAL, names=("ks", "sensor_gain"))
    with pytest.raises(ValueError, match=r"^names"):
        sensitivity_functions(NOMINAL, np.array([1.0]), ())
