"""Plant description files (sftb_sim.chain): the SFTB file against plant.py, derivatives,
validation messages, and the sampled chain twin against the SFTB twin."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from thesis_tables import TABLE3, TABLE7, TABLE8, TRUE_BAND, as_printed

from sftb_controller.analysis.loops import LoopModel
from sftb_controller.chirp import thesis_chirp
from sftb_controller.pi import PIConfig, PIController
from sftb_optimizer.design import sensitivity
from sftb_optimizer.design.metrics import error_metrics
from sftb_optimizer.design.simulate import simulate_trial
from sftb_sim import plant
from sftb_sim.chain import (
    MODEL_DIR,
    ChainTwin,
    DescriptionError,
    builtin_models,
    load_description,
    parse_description,
    read_document,
)
from sftb_sim.plant import PARAMETER_NAMES, SENSITIVITY_NAMES, PlantParameters, discretize_zoh
from sftb_sim.sample_time import last_sample_index
from sftb_sim.twin_core import DiscreteTwin, discrete_matrices

SFTB = load_description("sftb")
RFTB = load_description("rftb")


def chain_of(p: PlantParameters):
    """The SFTB file's model at the values of ``p`` (the file's names are the fields)."""
    return SFTB.model({name: getattr(p, name) for name in SFTB.parameter_names})


SFTB_DOCUMENT = read_document(MODEL_DIR / "sftb.yaml")


# ----------------------------------------------------------------------------------------------
# The SFTB file is the hand-written model


def test_shipped_files():
    assert {"rftb", "sftb"} <= set(builtin_models())
    assert SFTB.parameter_names == (
        *PARAMETER_NAMES,
        "sensor_gain",
        "sensor_pole",
        "noise_variance",
    )
    assert SFTB.nominal_values() == {
        k: v for k, v in PlantParameters().as_dict().items() if k != "model"
    }
    assert SFTB.sensor.kind == "capacitive" and SFTB.channels == ("sftb",)


@pytest.mark.parametrize("p", [PlantParameters(), TABLE7], ids=["nominal", "table7"])
def test_sftb_matrices_and_derivatives_equal_plant_py(p):
    model = chain_of(p)
    for mine, theirs in zip(
        model.physical_state_space(), plant.physical_state_space(p), strict=True
    ):
        np.testing.assert_array_equal(mine, theirs)
    for name in PARAMETER_NAMES:
        for mine, theirs in zip(
            model.derivatives(name), plant.state_space_derivatives(p, name), strict=True
        ):
            np.testing.assert_array_equal(mine, theirs, err_msg=name)
    scaled, reference = model.plant_with_sensor(), p.plant_with_sensor()
    for attr in ("A", "B", "C", "D", "state_scale"):
        np.testing.assert_array_equal(getattr(scaled, attr), getattr(reference, attr), attr)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(0.3, 3.0), min_size=len(PARAMETER_NAMES), max_size=len(PARAMETER_NAMES)))
def test_sftb_equals_plant_py_anywhere(factors):
    nominal = PlantParameters()
    p = nominal.replace(
        **{n: getattr(nominal, n) * f for n, f in zip(PARAMETER_NAMES, factors, strict=True)}
    )
    model = chain_of(p)
    for mine, theirs in zip(
        model.physical_state_space(), plant.physical_state_space(p), strict=True
    ):
        np.testing.assert_allclose(mine, theirs, rtol=1e-15, atol=0.0)
    np.testing.assert_allclose(
        model.plant_with_sensor().A, p.plant_with_sensor().A, rtol=1e-14, atol=1e-300
    )


@pytest.fixture
def chain_sensitivities(monkeypatch):
    """sensitivity.py evaluated on the chain model's matrices instead of plant.py's."""
    monkeypatch.setattr(
        PlantParameters, "plant_state_space", lambda p: chain_of(p).plant_state_space()
    )
    monkeypatch.setattr(
        sensitivity, "state_space_derivatives", lambda p, name: chain_of(p).derivatives(name)
    )


@pytest.mark.parametrize(("p", "table"), [(PlantParameters(), TABLE3), (TABLE7, TABLE8)],
                         ids=["table3", "table8"])  # fmt: skip
def test_tables_3_and_8_from_the_description(chain_sensitivities, p, table):
    values = sensitivity.max_sensitivities(p, band="thesis").values
    for name, printed in zip(SENSITIVITY_NAMES, table, strict=True):
        assert as_printed(values[name], printed) == printed, name


def test_true_band_from_the_description(chain_sensitivities):
    values = sensitivity.max_sensitivities(PlantParameters(), band="hz").values
    for name, expected in TRUE_BAND.items():
        assert values[name] == pytest.approx(expected, rel=5e-4), name


def test_deployed_loop_iae_through_the_same_discretisation():
    p, period = PlantParameters(), 1e-4
    ad, bd = discretize_zoh(chain_of(p).plant_with_sensor(), period)
    ad_t, bd_ref, c_ref = discrete_matrices(p, period)
    np.testing.assert_array_equal(ad.T, ad_t)
    np.testing.assert_array_equal(bd[:, 0], bd_ref)
    np.testing.assert_array_equal(chain_of(p).plant_with_sensor().C[0], c_ref)
    # The chain twin (numpy arithmetic) in the deployed loop gives the optimizer's IAE.
    kp, ki, profile = 2e-7, 2e-6, thesis_chirp()
    reference = simulate_trial(p, kp, ki, profile, LoopModel("deployed", period, 1))
    twin = ChainTwin(chain_of(p), period, 1, profile.noise_seed)
    controller = PIController(PIConfig(kp, ki, period))
    n = last_sample_index(profile.duration_s, twin.period_ns) + 1
    errors = np.empty(n)
    for k in range(n):
        errors[k] = profile.evaluate(twin.time_s) - twin.measure()
        twin.apply(controller.step(errors[k]).command)
    np.testing.assert_allclose(errors, reference.e_pa, rtol=0.0, atol=1e-6)
    assert error_metrics(reference.t_s, errors).iae == pytest.approx(
        reference.metrics.iae, rel=1e-10
    )


def test_chain_twin_matches_the_sftb_twin_with_delay_and_parameter_change():
    p = PlantParameters()
    mine, theirs = ChainTwin(chain_of(p), 1e-4, 2, 7), DiscreteTwin(p, 1e-4, 2, 7)
    rng = np.random.default_rng(0)
    for k in range(600):
        if k == 300:
            mine.set_plant(chain_of(TABLE7))
            theirs.set_plant(TABLE7)
        assert mine.measure() == pytest.approx(theirs.measure(), rel=1e-9, abs=1e-9)
        u = float(rng.normal(0.0, 1e-3))
        mine.apply(u)
        theirs.apply(u)
    np.testing.assert_allclose(mine.physical_state, theirs.physical_state, rtol=1e-9, atol=1e-20)
    mine.reset()
    assert mine.sample_index == 0 and not np.any(mine.physical_state)
    with pytest.raises(ValueError, match="description"):
        mine.set_plant(RFTB.model())


# ----------------------------------------------------------------------------------------------
# Derivatives


FORCE_CHAIN = {
    "model": "shaker",
    "parameters": {
        "m": {"value": 2.0, "unit": "kg"},
        "k": {"value": 5.0e4, "unit": "N/m"},
        "k2": {"value": 2.0e5, "unit": "N/m"},
        "b": {"value": 30.0, "unit": "N*s/m"},
        "g": {"value": 12.0, "unit": "N/V"},
        "area": {"value": 2.0e-3, "unit": "m^2"},
        "gain": {"value": 0.9, "unit": "1"},
        "pole": {"value": 40.0, "unit": "rad/s"},
        "noise": {"value": 0.0, "unit": "Pa^2"},
    },
    "bodies": [{"name": "table", "mass": "m"}, {"name": "probe", "mass": "m"}],
    "springs": [
        {"name": "flexure", "rate": "k", "between": ["table", "ground"]},
        {"name": "cell", "rate": "k2", "between": ["table", "probe"]},
        {"name": "mount", "rate": "k", "between": ["probe", "ground"]},
    ],
    "dampers": [{"name": "air", "rate": "b", "between": ["probe", "table"]}],
    "actuator": {"name": "coil", "kind": "force", "body": "table", "gain": "g"},
    "load_cell": {"spring": "cell", "area": "area"},
    "sensor": {"kind": "capacitive", "gain": "gain", "pole": "pole", "noise_variance": "noise"},
}


@pytest.mark.parametrize(
    "model",
    [RFTB.model(), parse_description(FORCE_CHAIN).model()],
    ids=["rftb", "force actuator, shared parameters"],
)
@pytest.mark.parametrize("with_sensor", [False, True])
def test_derivatives_match_central_differences(model, with_sensor):
    for name, value in model.values.items():
        if value == 0.0:
            continue
        h = value * 1e-6
        plus = model.replace(**{name: value + h}).physical_state_space(with_sensor)
        minus = model.replace(**{name: value - h}).physical_state_space(with_sensor)
        analytic = model.derivatives(name, with_sensor)
        for exact, p_, m_ in zip(analytic, plus, minus, strict=False):
            numeric = (p_ - m_) / (2 * h)
            scale = max(np.abs(numeric).max(), np.abs(exact).max(), 1e-300)
            np.testing.assert_allclose(exact, numeric, rtol=0, atol=1e-6 * scale, err_msg=name)


def test_a_body_at_rest_statically_keeps_a_finite_scale():
    def absorber(doc):
        doc["bodies"].append({"name": "absorber", "mass": "m3"})
        doc["dampers"].append({"name": "tuned", "rate": "b2", "between": ["stamp", "absorber"]})
        doc["springs"].append({"name": "hold", "rate": "ks", "between": ["absorber", "ground"]})

    model = parse_description(mutate(absorber)).model()
    scale = model.state_scale()
    assert np.all(np.isfinite(scale)) and np.all(scale > 0.0)
    assert scale[3] == scale[:4].max()  # no static displacement: the largest one's scale


def test_sensor_kinds_and_static_gains():
    A, B, C, _ = RFTB.model().physical_state_space(with_sensor=True)
    A0, B0, C0, _ = RFTB.model().physical_state_space()
    dc = (-C @ np.linalg.solve(A, B))[0, 0]
    assert dc == pytest.approx((-C0 @ np.linalg.solve(A0, B0))[0, 0], rel=1e-12)  # resistive: K = 1
    A, B, C, _ = SFTB.model().physical_state_space(with_sensor=True)
    assert abs((-C @ np.linalg.solve(A, B))[0, 0]) < 1e-6  # capacitive: zero at s = 0
    ss = parse_description(FORCE_CHAIN).model().plant_with_sensor()
    assert ss.n_states == 5 and ss.D[0, 0] == 0.0
    assert RFTB.model().derivatives("noise_variance")[0].any() == np.False_


# ----------------------------------------------------------------------------------------------
# Validation


def mutate(change) -> dict:
    doc = copy.deepcopy(SFTB_DOCUMENT)
    change(doc)
    return doc


def _set(path, value):
    def change(doc):
        target = doc
        for key in path[:-1]:
            target = target[key]
        if value is KeyError:
            del target[path[-1]]
        else:
            target[path[-1]] = value

    return change


def _add_body(doc):
    doc["bodies"].append({"name": "loose", "mass": "m1"})


def _add_floating(doc):
    doc["bodies"].append({"name": "float", "mass": "m1"})
    doc["dampers"].append({"name": "drag", "rate": "b1", "between": ["float", "stamp"]})


def _damped_cell(doc):
    doc["bodies"].append({"name": "pad", "mass": "m3"})
    doc["dampers"].append({"name": "glue", "rate": "bt", "between": ["platform", "pad"]})
    doc["springs"][4]["between"] = ["pad", "ground"]  # the cell sees the chain through a damper
    doc["springs"].append({"name": "base", "rate": "kc", "between": ["platform", "ground"]})


def _add_island(doc):
    doc["bodies"].append({"name": "island", "mass": "m1"})
    doc["springs"].append({"name": "isle", "rate": "ks", "between": ["island", "ground"]})


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (_add_body, r"body 'loose': dangling: not connected to anything"),
        (_add_island, r"body 'island': not coupled to the actuator 'cam'"),
        (_add_floating, r"body 'float': no spring path to ground"),
        (_damped_cell, r"load_cell: spring 'load_cell' carries no static force"),
        (_set(["actuator"], KeyError), r"description: missing actuator"),
        (_set(["load_cell"], KeyError), r"description: missing load_cell"),
        (_set(["bodies"], []), r"bodies: at least one body"),
        (
            _set(["springs", 1, "between"], ["lever", "stam"]),
            r"spring 'large_spring': between: "
            r"unknown end 'stam'",
        ),
        (_set(["bodies", 0, "mass"], "m9"), r"body 'lever': mass: unknown parameter 'm9'"),
        (_set(["load_cell", "spring"], "kc"), r"load_cell: spring: unknown spring 'kc'"),
        (_set(["bodies", 2, "name"], "stamp"), r"body 'stamp': duplicate name"),
        (_set(["dampers", 0, "name"], "cam"), r"damper 'cam': duplicate name .*actuator"),
        (
            _set(["parameters", "m1", "value"], -0.28),
            r"parameter 'm1': a mass must be finite "
            r"and > 0 kg",
        ),
        (_set(["parameters", "k0", "value"], 0.0), r"parameter 'k0': a spring rate must .* > 0"),
        (_set(["parameters", "b1", "value"], -1.0), r"parameter 'b1': a damping must .* >= 0"),
        (
            _set(["parameters", "cs", "value"], float("nan")),
            r"parameter 'cs': value: must be "
            r"finite",
        ),
        (
            _set(["parameters", "kt", "unit"], "kg"),
            r"parameter 'kt': unit 'kg' does not fit its "
            r"use as the spring rate of spring 'sample'",
        ),
        (
            _set(["parameters", "spare"], {"value": 1.0, "unit": "kg"}),
            r"parameter 'spare': not "
            r"used",
        ),
        (
            _set(["springs", 4, "between"], ["platform", "cam"]),
            r"load_cell: spring 'load_cell' "
            r"attaches to the actuator",
        ),
        (
            _set(["dampers", 0, "between"], ["lever", "cam"]),
            r"damper 'lever_friction': between: "
            r"unknown end 'cam' \(a damper cannot attach to the actuator",
        ),
        (
            _set(["springs", 0, "between"], ["lever", "lever"]),
            r"spring 'cam_shaft': between: both ends are 'lever'",
        ),
        (
            _set(["springs", 2, "between"], ["ground", "cam"]),
            r"spring 'support_springs': between: must attach to at least one body",
        ),
        (_set(["sensor", "kind"], "piezo"), r"sensor: kind must be one of capacitive, resistive"),
        (_set(["actuator", "kind"], "hydraulic"), r"actuator 'cam': kind must be one of"),
        (
            _set(["actuator", "gain"], -1.0),
            r"actuator 'cam': gain: a displacement actuator gain "
            r"must be finite and > 0 m/V",
        ),
        (_set(["colour"], "red"), r"description: unknown key colour"),
        (_set(["bodies", 0, "name"], "ground"), r"bodies\[0\]: name 'ground' is reserved"),
        (
            _set(["trial"], {"reference_pa": 1e4, "duration_s": 0.0}),
            r"trial: duration_s must "
            r"be > 0",
        ),
    ],
)
def test_invalid_descriptions_name_the_element_and_the_rule(change, message):
    with pytest.raises(DescriptionError, match=r"^sftb\.yaml: " + message):
        parse_description(mutate(change), "sftb.yaml")


def _disturbance(**entry):
    def change(doc):
        doc["disturbances"] = [{"name": "w", "kind": "displacement", "spring": "sample",
                                "signal": "step", "nominal": {"time_s": 0.1, "height": 1e-6},
                                **entry}]  # fmt: skip

    return change


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"spring": "load_cell"}, r"disturbance 'w': cannot act in the load-cell spring"),
        ({"spring": "nip"}, r"disturbance 'w': a displacement disturbance needs 'spring:'"),
        (
            {
                "signal": "periodic",
                "max_rpm": 80.0,
                "nominal": {"rpm": 90.0, "amplitude": 1e-6, "phase_rad": 0.0},
            },
            r"disturbance 'w': rpm must be <= max_rpm = 80",
        ),
        ({"nominal": {"time_s": -1.0, "height": 1e-6}}, r"disturbance 'w': time_s: must be >= 0"),
        ({"signal": "ramp"}, r"disturbance 'w': signal must be one of step, periodic"),
        ({"max_rpm": 80.0}, r"disturbance 'w': max_rpm: only periodic"),
    ],
)
def test_invalid_disturbances(entry, message):
    with pytest.raises(DescriptionError, match=message):
        parse_description(mutate(_disturbance(**entry)), "sftb.yaml")


def test_file_errors(tmp_path):
    with pytest.raises(DescriptionError, match=r"no such description file .*shipped: rftb, sftb"):
        load_description(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: [unclosed\n")
    with pytest.raises(DescriptionError, match=r"bad\.yaml: not valid YAML"):
        load_description(bad)
    text = (MODEL_DIR / "sftb.yaml").read_text()
    dup = tmp_path / "dup.yaml"
    dup.write_text(text.replace("  m2: {", "  m1: {value: 1.0, unit: kg}\n  m2: {", 1))
    with pytest.raises(DescriptionError, match=r"dup\.yaml: line \d+: duplicate key 'm1'"):
        load_description(dup)
    exp = tmp_path / "exp.yaml"  # 1e9 without a dot reads as a number (YAML 1.2, as ROS)
    exp.write_text(text.replace("value: 1.05e9", "value: 1e9"))
    assert load_description(exp).parameters["kc"].value == 1e9


def test_model_values_are_validated():
    model = SFTB.model()
    with pytest.raises(DescriptionError, match=r"sftb: m1: a mass must be finite and > 0"):
        model.replace(m1=0.0)
    with pytest.raises(DescriptionError, match=r"unknown parameter zz"):
        SFTB.model({"zz": 1.0})
    with pytest.raises(DescriptionError, match=r"zz: not a parameter"):
        model.derivatives("zz")
    assert model.replace(b1=0.0).values["b1"] == 0.0  # undamped is valid
    assert math.isclose(model.noise_variance, 3.0)
