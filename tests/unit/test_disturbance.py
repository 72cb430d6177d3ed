"""Disturbance-rejection trial (sftb_optimizer.design.disturbance): metrics, loop, channels."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sftb_controller.pi import PIConfig, PIController
from sftb_optimizer.design.disturbance import (
    DisturbanceTrial,
    disturbance_metrics,
    simulate_channel,
    simulate_disturbance_trial,
)
from sftb_sim.chain import ChainTwin, DescriptionError, StepDisturbance, load_description

RFTB = load_description("rftb")


@pytest.fixture(scope="module")
def nominal():
    return simulate_disturbance_trial(RFTB)


# ----------------------------------------------------------------------------------------------
# Metrics on hand-made records


def test_metric_definitions():
    t = np.arange(1001) * 1e-3  # 0 .. 1 s
    e = np.zeros_like(t)
    e[500:520] = 30.0  # leaves the 2 % band (20 Pa of 1000 Pa) at the event, back at 0.52 s
    e[600] = -25.0  # and once more, briefly
    e[-250:] += 5.0 * np.sin(2 * np.pi * 4.0 * t[-250:]) + 1.0
    m = disturbance_metrics(t, e, 1000.0, 0.5, 0.25, 0.02, 2 * np.pi * 4.0)
    assert m.event_time_s == 0.5 and m.band_pa == 20.0
    assert m.peak_deviation_pa == 30.0
    assert m.recovery_time_s == pytest.approx(0.101)  # from t = 0.5 to the sample after 0.6 s
    assert m.steady_state_error_pa == pytest.approx(1.0)
    assert m.rotation_amplitude_pa == pytest.approx(5.0, rel=1e-9)
    assert m.window_s == pytest.approx(0.25)
    assert disturbance_metrics(t, np.zeros_like(t), 1e3, 0.5, 0.25).recovery_time_s == 0.0
    e[-1] = 50.0
    m = disturbance_metrics(t, e, 1000.0, 0.5, 0.25)
    assert m.recovery_time_s == math.inf and m.rotation_amplitude_pa is None
    assert m.to_json()["recovery_time_s"] is None
    with pytest.raises(ValueError, match="after the last sample"):
        disturbance_metrics(t, e, 1000.0, 2.0, 0.25)


def test_trial_rules():
    trial = DisturbanceTrial.nominal(RFTB)
    assert trial.reference_pa == 1e5 and trial.duration_s == 2.5
    assert trial.event_time_s == 1.0 and trial.window_s == pytest.approx(0.75)
    assert trial.rotation_rad_s == pytest.approx(2 * np.pi * 80 / 60)
    assert (
        DisturbanceTrial(1e5, 1.0).window_s == 0.5 and DisturbanceTrial(1e5, 1.0).event_time_s == 0
    )
    with pytest.raises(ValueError, match=r"duration_s: 1.5 s leaves no steady window of 0.75 s"):
        DisturbanceTrial.nominal(RFTB, duration_s=1.5)
    with pytest.raises(ValueError, match="band_fraction: must be < 1"):
        DisturbanceTrial(1e5, 1.0, band_fraction=1.0)
    with pytest.raises(ValueError, match="reference_pa: must be finite and > 0"):
        DisturbanceTrial(-1.0, 1.0)
    with pytest.raises(ValueError, match="not a disturbance signal"):
        DisturbanceTrial(1e5, 1.0, signals={"sample_entry": 1e-4})
    bad = DisturbanceTrial(1e5, 1.0, signals={"wobble": StepDisturbance(0.1, 1e-4)})
    with pytest.raises(DescriptionError, match="unknown disturbance wobble"):
        simulate_disturbance_trial(RFTB, trial=bad)


# ----------------------------------------------------------------------------------------------
# The nominal RFTB trial


def test_nominal_trial_rejects_both_disturbances(nominal):
    values = RFTB.nominal_values()
    k = 1 / (1 / values["k_actuator"] + 1 / values["k_roller"] + 1 / values["kc"])
    step_pa = 1e-4 * k / values["nip_area"]  # sample step with the actuator held
    runout_pa = 2e-5 * k / values["nip_area"]  # runout without control
    assert set(nominal.channels) == {"left", "right"}
    for channel in nominal.channels.values():
        m = channel.metrics
        assert channel.stable_run and channel.saturated_samples == 0
        assert abs(m.steady_state_error_pa) < 10.0  # integral action: no steady-state error
        assert 0.5 * step_pa < m.peak_deviation_pa < step_pa  # the loop acts within the step
        assert 0.0 < m.recovery_time_s < 0.2  # back in the 2 % band within tenths of a second
        assert m.rotation_amplitude_pa < 0.6 * runout_pa  # visibly reduced (thesis, Ch. 4)
        assert m.steady_std_pa < m.band_pa / 4
        assert channel.u_v.max() == pytest.approx(1e5 / 31220.7, rel=0.05)  # ~3.2 V to hold
    summary = json.loads(nominal.to_json())
    assert summary["loop"] == {"model": "deployed", "period_s": 1e-4, "delay": 1}
    assert summary["channels"]["left"]["metrics"]["recovery_time_s"] > 0.0
    assert summary["trial"]["signals"]["roller_runout"]["kind"] == "periodic"


def test_channels_reuse_the_twin_and_the_pi_law(nominal):
    trial = DisturbanceTrial.nominal(RFTB)
    config = PIConfig(kp=5e-6, ki=4.8e-4, period_s=1e-4)
    twin = ChainTwin(RFTB.model(), 1e-4, 1, 1, trial.signals)  # right: channel seed 0 + 1
    controller = PIController(config)
    y = np.empty(1000)
    for k in range(1000):
        y[k] = twin.measure()
        twin.apply(controller.step(trial.reference_pa - y[k]).command)
    right = nominal.channels["right"]
    np.testing.assert_array_equal(right.y_measured_pa[:1000], y)
    assert right.noise_seed == 1 and nominal.channels["left"].noise_seed == 0


def test_integral_action_is_needed_and_channels_are_independent():
    trial = DisturbanceTrial.nominal(RFTB, duration_s=2.0)
    hot = {"left": RFTB.model(), "right": RFTB.model({"k_roller": 1.0e4})}
    result = simulate_disturbance_trial(hot, trial=trial)
    left, right = result.channels["left"].metrics, result.channels["right"].metrics
    assert right.peak_deviation_pa < left.peak_deviation_pa  # the hot roller absorbs more
    assert result.channels["right"].values["k_roller"] == 1.0e4
    p_only = simulate_channel(RFTB.model(), PIConfig(kp=5e-6, ki=0.0, period_s=1e-4), trial)
    assert p_only.metrics.steady_state_error_pa > trial.band_fraction * trial.reference_pa
    assert p_only.metrics.recovery_time_s == math.inf


def test_divergence_and_gain_errors():
    trial = DisturbanceTrial.nominal(RFTB, duration_s=2.0)
    diverged = simulate_disturbance_trial(
        RFTB, kp=1e-3, ki=0.1, trial=trial, u_min=-1e6, u_max=1e6
    )  # unstable, and no saturation to bound it
    for channel in diverged.channels.values():
        assert not channel.stable_run and channel.metrics is None
        assert channel.errors.iae == math.inf and channel.t_s.size < 20001
    with pytest.raises(ValueError, match=r"kp: needs exactly the channels left, right"):
        simulate_disturbance_trial(RFTB, kp={"left": 5e-6}, trial=trial)
    with pytest.raises(ValueError, match=r"ki: not given and sftb has no controller gains"):
        simulate_disturbance_trial(load_description("sftb"), kp=1e-7, trial=trial)


# ----------------------------------------------------------------------------------------------
# A trial from its message: every field given is applied, bad signals are refused (issue 17)


def profile(duration_s=0.0, reference_pa=0.0, signals=(), **fields):
    """An sftb_msgs/DisturbanceProfile-like object (the message's defaults)."""
    from types import SimpleNamespace

    values = {"noise_seed": 0, "band_fraction": 0.0, "settle_window_s": 0.0, **fields}
    return SimpleNamespace(
        duration_s=duration_s, reference_pa=reference_pa, signals=list(signals), **values
    )


def signal(name, kind, **values):
    from types import SimpleNamespace

    numbers = {"time_s": 0.0, "height": 0.0, "rpm": 0.0, "amplitude": 0.0, "phase_rad": 0.0}
    return SimpleNamespace(name=name, kind=kind, **(numbers | values))


def test_options_apply_without_a_duration():
    from sftb_sim.chain import PeriodicDisturbance

    # The command: --reference-pa 5e4 --periodic roller_runout=40:1e-4, no --duration.
    runout = signal("roller_runout", "periodic", rpm=40.0, amplitude=1e-4)
    trial = DisturbanceTrial.from_msg(profile(reference_pa=5e4, signals=[runout]), RFTB)
    assert trial.reference_pa == 5e4 and trial.duration_s == 2.5  # the nominal duration
    assert trial.signals["roller_runout"] == PeriodicDisturbance(40.0, 1e-4)
    assert trial.signals["sample_entry"] == RFTB.nominal_disturbances()["sample_entry"]
    assert trial.window_s == pytest.approx(60 / 40)  # one revolution at the rpm given
    banded = DisturbanceTrial.from_msg(profile(band_fraction=0.05, noise_seed=4), RFTB)
    assert banded == DisturbanceTrial.nominal(RFTB, band_fraction=0.05, noise_seed=4)
    # With a duration only the listed signals act; no reference is the nominal one.
    step = signal("sample_entry", "step", time_s=0.5, height=2e-4)
    explicit = DisturbanceTrial.from_msg(profile(duration_s=2.0, signals=[step]), RFTB)
    assert explicit.reference_pa == 1e5 and explicit.duration_s == 2.0
    assert explicit.signals == {"sample_entry": StepDisturbance(0.5, 2e-4)}


@pytest.mark.parametrize("duration_s", [0.0, 2.5])
def test_signals_the_rig_does_not_have_are_refused(duration_s):
    typo = signal("sample_entri", "step", time_s=1.0, height=1e-4)
    with pytest.raises(DescriptionError, match=r"unknown disturbance sample_entri \(inputs: "):
        DisturbanceTrial.from_msg(profile(duration_s, 1e5, [typo]), RFTB)
    fast = signal("roller_runout", "periodic", rpm=120.0, amplitude=2e-5)
    with pytest.raises(DescriptionError, match=r"roller_runout.*rpm must be <= max_rpm = 80"):
        DisturbanceTrial.from_msg(profile(duration_s, 1e5, [fast]), RFTB)
    wrong_kind = signal("roller_runout", "step", time_s=1.0, height=1e-4)
    with pytest.raises(DescriptionError, match=r"roller_runout.*takes a periodic signal"):
        DisturbanceTrial.from_msg(profile(duration_s, 1e5, [wrong_kind]), RFTB)


def test_cli_refuses_malformed_signals_before_contacting_anything(capsys):
    from sftb_optimizer.cli.disturbance_cli import main

    for argv, reason in (
        (["--periodic", "roller_runout=-5:2e-5"], "--periodic roller_runout: rpm: must be >= 0"),
        (["--step", "sample_entry=1.0"], "--step: expected NAME=TIME_S:HEIGHT"),
        (["--reference-pa", "-1"], "--reference-pa: must be finite and > 0"),
    ):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2
        assert reason in capsys.readouterr().err, argv
