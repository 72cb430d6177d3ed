"""The RFTB description (two resistive load-cell channels, soft roller, disturbance inputs) and
the exactness of the chain twin's disturbance generators."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sftb_sim.chain import (
    MODEL_DIR,
    ChainTwin,
    DescriptionError,
    PeriodicDisturbance,
    StepDisturbance,
    channel_noise_seed,
    load_description,
)

RFTB = load_description("rftb")
QUIET = RFTB.model({"noise_variance": 0.0})
PSI_PA = 6894.757


def series_rate(values: dict[str, float]) -> float:
    """Static stiffness [N/m] of actuator rod, nip and load cell in series."""
    return 1.0 / (1.0 / values["k_actuator"] + 1.0 / values["k_roller"] + 1.0 / values["kc"])


def run(twin: ChainTwin, samples: int, command_v: float = 0.0) -> np.ndarray:
    out = np.empty(samples)
    for k in range(samples):
        out[k] = twin.measure()
        twin.apply(command_v)
    return out


def test_description_says_its_values_are_estimates():
    text = (MODEL_DIR / "rftb.yaml").read_text()
    assert "NO parameter values" in text and "ESTIMATE" in text
    for name, parameter in RFTB.parameters.items():
        if name != "sensor_gain":
            assert "estimate" in parameter.note, name
    assert RFTB.channels == ("left", "right")
    assert RFTB.sensor.kind == "resistive"
    assert RFTB.parameters["k_roller"].role == "spring rate"
    kinds = {d.name: (d.kind, d.target, d.signal, d.max_rpm) for d in RFTB.disturbances}
    assert kinds == {
        "sample_entry": ("displacement", "nip", "step", None),
        "roller_runout": ("displacement", "nip", "periodic", 80.0),
    }
    assert RFTB.controller == {"kp": 5e-6, "ki": 4.8e-4}
    assert channel_noise_seed(7, 1) == 8 and channel_noise_seed(2**32 - 1, 1) == 0


def test_type_0_plant_and_resistive_load_cell():
    values = RFTB.nominal_values()
    A, B, C, _ = RFTB.model().physical_state_space(with_sensor=True)
    dc = (-C @ np.linalg.solve(A, B))[0, 0]
    expected = values["actuator_gain"] * series_rate(values) / values["nip_area"]
    assert dc == pytest.approx(expected, rel=1e-12)  # finite: type 0; no zero at s = 0
    assert np.all(np.linalg.eigvals(A).real < 0.0)


def test_soft_roller_keeps_the_sample_step_under_half_a_psi():
    steps = []
    for k_roller in (1e4, 2e4, 5e4):
        model = QUIET.replace(k_roller=k_roller)
        signal = {"sample_entry": StepDisturbance(0.0, 1e-4)}
        steps.append(run(ChainTwin(model, 1e-4, 1, 0, signal), 10001)[-1])
        assert steps[-1] == pytest.approx(1e-4 * series_rate(model.values) / 6e-4, rel=1e-9)
    assert steps[0] < steps[1] < steps[2]  # a hot (softer) roller feels the sample less
    assert steps[1] < 0.5 * PSI_PA  # nominal: "not registered" by the load cells


def test_step_acts_from_its_first_sample():
    signal = {"sample_entry": StepDisturbance(time_s=0.01234, height=1e-4)}
    y = run(ChainTwin(QUIET, 1e-3, 1, 0, signal), 20)
    assert not np.any(y[:13])  # samples k <= 12 (t <= 0.012 s) precede the step
    assert y[13] == 0.0 and y[14] > 0.0  # it acts over [t_13, t_14) and after


def test_periodic_disturbance_is_exact_between_samples():
    signal = PeriodicDisturbance(rpm=80.0, amplitude=2e-5, phase_rad=0.4)
    period = 1e-3
    y = run(ChainTwin(QUIET, period, 1, 0, {"roller_runout": signal}), 2501)
    # Continuous steady state: w = A sin(wt + phi) through G_w(s) = C (sI - A)^-1 Bw.
    A, _, C, _ = QUIET.physical_state_space(with_sensor=True)
    Bw = np.vstack([QUIET.disturbance_matrix()[:, [1]], [[0.0]]])
    omega = signal.omega_rad_s
    gain = (C @ np.linalg.solve(1j * omega * np.eye(A.shape[0]) - A, Bw))[0, 0]
    t = np.arange(2000, 2501) * period
    expected = signal.amplitude * np.abs(gain) * np.sin(omega * t + 0.4 + np.angle(gain))
    np.testing.assert_allclose(y[2000:], expected, rtol=0, atol=1e-9 * np.abs(expected).max())
    # 1.33 Hz is quasi-static for the chain; the load cell's 10 Hz low-pass takes 0.9 %.
    quasi_static = 2e-5 * series_rate(QUIET.values) / 6e-4
    filtered = 62.83 / abs(1j * omega + 62.83)
    assert np.abs(gain) * signal.amplitude == pytest.approx(quasi_static * filtered, rel=1e-3)


def test_command_delay_and_parameter_change_keep_the_generators():
    y1 = run(ChainTwin(QUIET, 1e-4, 1, 0), 3, command_v=1.0)
    y0 = run(ChainTwin(QUIET, 1e-4, 0, 0), 3, command_v=1.0)
    assert y1[1] == 0.0 and y1[2] > 0.0 and y0[1] > 0.0  # the command acts d samples later
    signals = RFTB.nominal_disturbances()
    a, b = ChainTwin(QUIET, 1e-4, 1, 0, signals), ChainTwin(QUIET, 1e-4, 1, 0, signals)
    run(a, 500)
    run(b, 500)
    b.set_plant(QUIET.replace(k_roller=2e4))  # same values: nothing changes
    np.testing.assert_allclose(run(a, 12000), run(b, 12000), rtol=1e-9, atol=1e-9)
    a.reset()
    assert a.sample_index == 0 and not np.any(a.physical_state)
    np.testing.assert_array_equal(run(a, 100), run(ChainTwin(QUIET, 1e-4, 1, 0, signals), 100))
    a.reset(signals={})
    assert a.signals == {} and not np.any(run(a, 100))
    with pytest.raises(DescriptionError, match=r"unknown disturbance wobble"):
        a.reset(signals={"wobble": StepDisturbance(0.0, 1.0)})
    assert a.signals == {}


def test_noise_and_channel_seeds():
    left = ChainTwin(RFTB.model(), 1e-4, 1, channel_noise_seed(5, 0))
    right = ChainTwin(RFTB.model(), 1e-4, 1, channel_noise_seed(5, 1))
    a, b = run(left, 2000), run(right, 2000)
    assert np.std(a) == pytest.approx(100.0, rel=0.05) and not np.allclose(a, b)


def test_signal_errors():
    with pytest.raises(DescriptionError, match=r"rftb: unknown disturbance wobble"):
        ChainTwin(QUIET, signals={"wobble": StepDisturbance(0.0, 1.0)})
    with pytest.raises(DescriptionError, match=r"'roller_runout': takes a periodic signal"):
        ChainTwin(QUIET, signals={"roller_runout": StepDisturbance(0.0, 1.0)})
    with pytest.raises(DescriptionError, match=r"rpm must be <= max_rpm = 80"):
        ChainTwin(QUIET, signals={"roller_runout": PeriodicDisturbance(81.0, 1e-5)})
    with pytest.raises(DescriptionError, match=r"rpm: must be >= 0"):
        PeriodicDisturbance(-1.0, 1e-5)
    with pytest.raises(DescriptionError, match=r"height: must be finite"):
        StepDisturbance(0.0, math.nan)
    with pytest.raises(ValueError, match=r"delay"):
        ChainTwin(QUIET, delay=-1)
    twin = ChainTwin(QUIET)
    with pytest.raises(ValueError, match=r"command_v: must be finite"):
        twin.apply(math.inf)
    assert twin.sample_index == 0
