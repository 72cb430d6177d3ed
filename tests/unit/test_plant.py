"""Tests of the SFTB plant model (sftb_sim.plant): parameters, files, models, derivatives."""

from __future__ import annotations

import dataclasses
import math
import types

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from sftb_sim.plant import (
    FIELD_NAMES,
    PARAMETER_NAMES,
    REFERENCE_PRESSURE_PA,
    SENSITIVITY_NAMES,
    SENSOR_NAMES,
    ParameterError,
    PlantParameters,
    discretize_zoh,
    load_params_file,
    physical_state_space,
    series,
    state_space_derivatives,
    write_params_file,
)

NOMINAL = PlantParameters()
NUMERIC_FIELDS = (*PARAMETER_NAMES, *SENSOR_NAMES)
NON_NEGATIVE = ("b1", "b2", "bt", "noise_variance")
POSITIVE = tuple(name for name in NUMERIC_FIELDS if name not in NON_NEGATIVE)


def _response(A, B, C, D, omega):
    """Direct evaluation of C (jw I - A)^-1 B + D by solves (reference)."""
    out = []
    for w in np.atleast_1d(omega):
        out.append((C @ np.linalg.solve(1j * w * np.eye(A.shape[0]) - A, B) + D)[0, 0])
    return np.array(out)


# ----------------------------------------------------------------------------------------------
# Nominal values and the model


def test_names_and_nominal_table_1():
    assert PARAMETER_NAMES == (
        "m1", "m2", "m3", "k0", "k12", "ks", "kc", "kt", "b1", "b2", "bt", "cs"
    )  # fmt: skip
    assert SENSITIVITY_NAMES == ("ks", "k0", "k12", "kc", "b1", "b2", "kt", "bt")
    assert NOMINAL.as_dict() == {
        "m1": 0.280, "m2": 1.700, "m3": 0.4977, "k0": 60577.0, "k12": 17512.0, "ks": 630.0,
        "kc": 1.05e9, "kt": 1e9, "b1": 100.0, "b2": 1000.0, "bt": 1.0, "cs": 0.001,
        "sensor_gain": 1.0, "sensor_pole": 0.1, "noise_variance": 3.0, "model": "sftb",
    }  # fmt: skip


def test_physical_matrices_follow_eq_10_to_12():
    A, B, C, D = physical_state_space(NOMINAL)
    p = NOMINAL
    assert A[3, 0] == pytest.approx(-(p.k0 + p.k12) / p.m1)
    assert A[4, 1] == pytest.approx(-(p.k12 + p.ks + p.kt) / p.m2)
    assert A[4, 4] == pytest.approx(-(p.bt + p.b2) / p.m2)
    assert A[5, 2] == pytest.approx(-(p.kt + p.kc) / p.m3)
    assert A[5, 4] == pytest.approx(p.bt / p.m3)
    np.testing.assert_array_equal(A[:3], np.hstack([np.zeros((3, 3)), np.eye(3)]))
    assert B[:, 0].tolist() == [0, 0, 0, p.k0 / p.m1, 0, 0]
    assert C[0].tolist() == [0, 0, p.kc / p.cs, 0, 0, 0]
    assert D.shape == (1, 1) and D[0, 0] == 0.0


def test_nominal_open_loop_modes():
    values = np.linalg.eigvals(NOMINAL.plant_state_space().A)
    values = values[values.imag > 0]
    natural_hz = np.abs(values) / (2 * math.pi)
    zeta = -values.real / np.abs(values)
    order = np.argsort(natural_hz)[::-1]
    natural_hz, zeta = natural_hz[order], zeta[order]
    assert natural_hz / 1e3 == pytest.approx([10.59, 2.66, 0.084], abs=0.005)
    assert f"{zeta[0]:.1e}" == "3.5e-04"
    assert round(zeta[1], 3) == 0.016
    assert round(zeta[2], 2) == 0.34


def test_scaling_is_a_similarity_and_states_are_order_one():
    A, B, C, D = physical_state_space(NOMINAL)
    ss = NOMINAL.plant_state_space()
    T = ss.state_scale
    np.testing.assert_allclose(ss.A, np.diag(1 / T) @ A @ np.diag(T), rtol=1e-14)
    omega = np.array([1.0, 300.0, 1.6e4, 6.6e4])
    np.testing.assert_allclose(
        _response(ss.A, ss.B, ss.C, ss.D, omega), _response(A, B, C, D, omega), rtol=1e-9
    )
    # Static state for an output of REFERENCE_PRESSURE_PA: displacements exactly 1 in scale.
    z = np.linalg.solve(ss.A, -ss.B)[:, 0]
    z *= REFERENCE_PRESSURE_PA / (ss.C @ z)[0]
    np.testing.assert_allclose(np.abs(z[:3]), 1.0, rtol=1e-12)
    # Well conditioned: eigenvectors of the scaled A vs the physical one.
    assert np.linalg.cond(np.linalg.eig(ss.A)[1]) < 10
    assert np.linalg.cond(np.linalg.eig(A)[1]) > 1e4
    assert ss.state_names[0].startswith("x1") and ss.input_names and ss.output_names


@settings(max_examples=40, deadline=None)
@given(
    st.fixed_dictionaries(
        {name: st.floats(min_value=0.1, max_value=10.0) for name in PARAMETER_NAMES}
    )
)
def test_scaled_model_is_exact_and_well_conditioned_over_a_wide_design_space(factors):
    p = NOMINAL.replace(**{name: getattr(NOMINAL, name) * f for name, f in factors.items()})
    ss = p.plant_state_space()
    omega = np.array([1.0, 300.0, 5000.0])
    np.testing.assert_allclose(
        _response(ss.A, ss.B, ss.C, ss.D, omega),
        _response(*physical_state_space(p), omega),
        rtol=1e-6,
    )
    assert np.linalg.cond(np.linalg.eig(ss.A)[1]) < 1e3


def test_sensor_and_series():
    sensor = NOMINAL.replace(sensor_gain=2.0, sensor_pole=0.5).sensor_state_space()
    H = _response(sensor.A, sensor.B, sensor.C, sensor.D, [0.0, 0.5, 1e6])
    np.testing.assert_allclose(H, [0.0, 2.0 * 0.5j / (0.5j + 0.5), 2.0], atol=1e-5)
    ps = NOMINAL.plant_with_sensor()
    assert ps.n_states == 7 and ps.state_scale.shape == (7,)
    omega = np.array([0.05, 10.0, 500.0, 2e4])
    G = _response(*physical_state_space(NOMINAL), omega)
    expected = G * 1j * omega / (1j * omega + 0.1)
    np.testing.assert_allclose(_response(ps.A, ps.B, ps.C, ps.D, omega), expected, rtol=1e-9)
    doubled = series(NOMINAL.sensor_state_space(), NOMINAL.sensor_state_space())
    assert doubled.n_states == 2


def test_models_are_shared_read_only_and_follow_the_values():
    # Equal values share one model (a search meets each plant several times); nobody can
    # change a shared model in place; other values get their own, exact model.
    same = PlantParameters(**NOMINAL.as_dict())
    assert same.plant_with_sensor() is NOMINAL.plant_with_sensor()
    for ss in (NOMINAL.plant_state_space(), NOMINAL.plant_with_sensor()):
        for array in (ss.A, ss.B, ss.C, ss.D, ss.state_scale):
            with pytest.raises(ValueError, match="read-only"):
                array[(0,) * array.ndim] = 1.0
    heavier = NOMINAL.replace(m1=2.0 * NOMINAL.m1)
    omega = np.array([0.05, 10.0, 500.0, 2e4])
    ps = heavier.plant_with_sensor()
    G = _response(*physical_state_space(heavier), omega)
    expected = G * 1j * omega / (1j * omega + heavier.sensor_pole)
    np.testing.assert_allclose(_response(ps.A, ps.B, ps.C, ps.D, omega), expected, rtol=1e-9)
    assert not np.allclose(ps.A, NOMINAL.plant_with_sensor().A)


@pytest.mark.parametrize("period_s", [1e-4, 1e-3])
def test_discretize_zoh_matches_scipy(period_s):
    ps = NOMINAL.plant_with_sensor()
    Ad, Bd = discretize_zoh(ps, period_s)
    Ar, Br, *_ = scipy.signal.cont2discrete((ps.A, ps.B, ps.C, ps.D), period_s, method="zoh")
    np.testing.assert_allclose(Ad, Ar, atol=1e-12)
    np.testing.assert_allclose(Bd, Br, atol=1e-12 * np.max(np.abs(Br)))
    # Exact on a first-order lag: a = exp(-T), b = 1 - exp(-T).
    sensor = NOMINAL.replace(sensor_pole=1.0).sensor_state_space()
    a, b = discretize_zoh(sensor, 0.5)
    assert a[0, 0] == pytest.approx(math.exp(-0.5))
    assert b[0, 0] * sensor.state_scale[0] == pytest.approx(1 - math.exp(-0.5))


@pytest.mark.parametrize("bad", [0.0, -1e-4, math.nan, math.inf])
def test_discretize_zoh_rejects_bad_period(bad):
    with pytest.raises(ValueError, match="period_s"):
        discretize_zoh(NOMINAL.plant_state_space(), bad)


@pytest.mark.parametrize("name", PARAMETER_NAMES)
def test_state_space_derivatives_match_central_differences(name):
    value = getattr(NOMINAL, name)
    h = 1e-3 * value  # the matrices are linear or 1/m in each parameter
    plus = physical_state_space(NOMINAL.replace(**{name: value + h}))
    minus = physical_state_space(NOMINAL.replace(**{name: value - h}))
    analytic = state_space_derivatives(NOMINAL, name)
    for d, hi, lo in zip(analytic, plus[:3], minus[:3], strict=True):
        numeric = (hi - lo) / (2 * h)
        # Entries independent of the parameter are bit-identical, so their difference is 0.
        np.testing.assert_array_equal(d == 0, numeric == 0)
        np.testing.assert_allclose(d, numeric, rtol=1e-5, atol=0)


def test_state_space_derivatives_reject_unknown_name():
    with pytest.raises(ParameterError, match="sensor_gain: not a mechanical parameter"):
        state_space_derivatives(NOMINAL, "sensor_gain")


# ----------------------------------------------------------------------------------------------
# Validation


@pytest.mark.parametrize("name", NUMERIC_FIELDS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, -1.0])
def test_non_finite_or_negative_rejected_with_the_name(name, bad):
    with pytest.raises(ParameterError, match=rf"^{name}: must be finite"):
        PlantParameters(**{name: bad})


@pytest.mark.parametrize("name", POSITIVE)
def test_zero_rejected_where_positive(name):
    with pytest.raises(ParameterError, match=rf"^{name}: must be finite and > 0"):
        PlantParameters(**{name: 0.0})


@pytest.mark.parametrize("name", NON_NEGATIVE)
def test_zero_allowed_for_dampers_and_noise(name):
    assert getattr(PlantParameters(**{name: 0}), name) == 0.0


def test_message_is_explicit():
    with pytest.raises(ParameterError) as info:
        PlantParameters(m1=math.nan)
    assert str(info.value) == "m1: must be finite and > 0 kg (got nan)"


@pytest.mark.parametrize("name", NUMERIC_FIELDS)
@pytest.mark.parametrize("bad", ["1.0", None, True, [1.0], 1 + 0j])
def test_wrong_types_rejected_with_the_name(name, bad):
    with pytest.raises(ParameterError, match=rf"^{name}: must be a real number"):
        PlantParameters(**{name: bad})


@pytest.mark.parametrize("bad", ["rftb", 3, None])
def test_model_must_be_known(bad):
    with pytest.raises(ParameterError, match=r"^model: must be one of sftb"):
        PlantParameters(model=bad)


def test_values_are_stored_as_float():
    p = PlantParameters(k0=60577, m1=np.float32(0.5))
    assert type(p.k0) is float and type(p.m1) is float
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.m1 = 1.0  # type: ignore[misc]


#: Table 1 (thesis), written out here as the oracle of the plausible ranges.
TABLE1 = {
    "m1": 0.280, "m2": 1.700, "m3": 0.4977, "k0": 60577.0, "k12": 17512.0, "ks": 630.0,
    "kc": 1.05e9, "kt": 1e9, "b1": 100.0, "b2": 1000.0, "bt": 1.0, "cs": 0.001,
    "sensor_gain": 1.0, "sensor_pole": 0.1, "noise_variance": 3.0,
}  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(
    st.fixed_dictionaries(
        {name: st.floats(min_value=1e-3, max_value=1e3) for name in NUMERIC_FIELDS}
    )
)
def test_any_value_within_a_factor_1000_of_table1_accepted(factors):
    values = {name: TABLE1[name] * f for name, f in factors.items()}
    values["noise_variance"] = min(values["noise_variance"], 1e12)
    p = PlantParameters(**values)
    assert p.as_dict() == {**values, "model": "sftb"}


@pytest.mark.parametrize(
    ("name", "value"),
    [("m1", 1e-300), ("k0", 1e300), ("b1", 1e300), ("sensor_pole", 1e300), ("kc", 1e5),
     ("bt", 1.1e3), ("noise_variance", 1e13)],
)  # fmt: skip
def test_implausible_values_refused_naming_the_range(name, value):
    """Values that pass 'finite and > 0' but are no physical SFTB (issue 13) are refused."""
    with pytest.raises(ParameterError, match=rf"^{name}: must lie in \[.*plausible range"):
        NOMINAL.replace(**{name: value})


@settings(max_examples=60, deadline=None)
@given(
    st.sampled_from(NUMERIC_FIELDS),
    st.sampled_from([math.nan, math.inf, -math.inf]) | st.floats(max_value=-1e-300),
)
def test_any_non_finite_or_negative_value_rejected_naming_it(name, bad):
    with pytest.raises(ParameterError) as info:
        NOMINAL.replace(**{name: bad})
    assert str(info.value).startswith(f"{name}: ")


def test_replace_validates_and_rejects_unknown_names():
    assert NOMINAL.replace(k12=53058.0).k12 == 53058.0
    assert NOMINAL.k12 == 17512.0
    with pytest.raises(ParameterError, match=r"^ks: must be finite"):
        NOMINAL.replace(ks=-1.0)
    with pytest.raises(ParameterError) as info:
        NOMINAL.replace(k13=1.0)
    message = str(info.value)
    assert message.startswith("k13: unknown plant parameter")
    assert all(name in message for name in FIELD_NAMES)


def test_dict_round_trip_and_unknown_keys():
    p = NOMINAL.replace(m1=0.746, b1=0.0)
    assert PlantParameters.from_dict(p.as_dict()) == p
    assert PlantParameters.from_dict({"m2": 0.5}) == NOMINAL.replace(m2=0.5)
    with pytest.raises(ParameterError, match=r"^kp: unknown plant parameter"):
        PlantParameters.from_dict({**p.as_dict(), "kp": 1.0})


def test_message_duck_type_round_trip():
    p = NOMINAL.replace(m3=1.373, sensor_gain=2.5, noise_variance=0.0)
    msg = p.fill_msg(types.SimpleNamespace(header=None))
    assert msg.m3 == 1.373 and msg.model == "sftb" and msg.header is None
    assert PlantParameters.from_msg(msg) == p
    del msg.kc
    with pytest.raises(ParameterError, match=r"^kc: missing from message"):
        PlantParameters.from_msg(msg)
    bad = p.fill_msg(types.SimpleNamespace())
    bad.ks = math.nan
    with pytest.raises(ParameterError, match=r"^ks: must be finite"):
        PlantParameters.from_msg(bad)


# ----------------------------------------------------------------------------------------------
# Parameter files


def test_yaml_round_trip_with_extra(tmp_path):
    path = tmp_path / "twin.yaml"
    p = NOMINAL.replace(k12=53058.0, ks=296.0, bt=0.0)
    write_params_file(path, p, extra={"kp": np.float64(9.701e-7), "ki": 1.407e-5, "delay": 1})
    loaded, extra = load_params_file(path, allowed_extra=("kp", "ki", "delay"))
    assert loaded == p
    assert extra == {"kp": 9.701e-7, "ki": 1.407e-5, "delay": 1}
    loaded, _ = load_params_file(path, node="sftb_twin", allowed_extra=("kp", "ki", "delay"))
    assert loaded == p
    assert "sftb_twin:" in path.read_text().splitlines()[0]


def test_yaml_unknown_keys_and_nodes(tmp_path):
    path = tmp_path / "twin.yaml"
    write_params_file(path, NOMINAL, extra={"kp": 1.4e-6})
    with pytest.raises(ParameterError, match=r"^kp: unknown parameter"):
        load_params_file(path)
    with pytest.raises(ParameterError, match="no entry for node 'other'"):
        load_params_file(path, node="other", allowed_extra=("kp",))
    with pytest.raises(ParameterError, match=r"^m1: plant fields"):
        write_params_file(path, NOMINAL, extra={"m1": 1.0, "kp": 1.0})


def test_yaml_ros_forms(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text(
        "/**:\n  ros__parameters:\n    kc: 1.05e9\n    kt: 1e9\n    m1: 1\n    period: 1.0e-4\n"
    )
    p, extra = load_params_file(path, node="sftb_twin", allowed_extra=("period",))
    assert p == NOMINAL.replace(m1=1.0) and extra == {"period": 1.0e-4}
    path.write_text("/sftb/twin:\n  ros__parameters:\n    m1: .nan\n")
    with pytest.raises(ParameterError, match=r"^m1: must be finite"):
        load_params_file(path, node="/sftb/twin")
    path.write_text("a:\n  ros__parameters: {}\nb:\n  ros__parameters: {}\n")
    with pytest.raises(ParameterError, match="several nodes"):
        load_params_file(path)
    assert load_params_file(path, node="b") == (NOMINAL, {})
    path.write_text("twin:\n  m1: 1.0\n")
    with pytest.raises(ParameterError, match="ros__parameters"):
        load_params_file(path)
    path.write_text("twin:\n  ros__parameters:\n    m1: 'heavy'\n")
    with pytest.raises(ParameterError, match=r"^m1: must be a real number"):
        load_params_file(path)


def test_discretisation_is_exact_against_expm_of_scaled_model():
    ps = NOMINAL.plant_with_sensor()
    Ad, _ = discretize_zoh(ps, 1e-4)
    np.testing.assert_allclose(Ad, scipy.linalg.expm(ps.A * 1e-4), atol=1e-13)
    assert np.max(np.abs(np.linalg.eigvals(Ad))) < 1.0
