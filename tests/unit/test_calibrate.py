"""Calibration of the SFTB twin from recorded trials (sftb_optimizer.calibration.calibrate):
recordings made from the twin with known perturbed parameters and noise, written with mcap_io."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sftb_controller.analysis.loops import LoopModel
from sftb_controller.chirp import ChirpProfile
from sftb_optimizer.calibration.calibrate import TWIN_SETTINGS, calibrate, predict_load_cell
from sftb_optimizer.calibration.recordings import CalibrationError, read_trial
from sftb_optimizer.cli.calibrate_cli import main
from sftb_optimizer.design.simulate import simulate_trial
from sftb_optimizer.recording.mcap_io import TrialRecording
from sftb_optimizer.trials.checks import late_command_note
from sftb_sim.contracts import LOCKSTEP_MAX_IN_FLIGHT
from sftb_sim.plant import PlantParameters, load_params_file, write_params_file
from sftb_sim.twin_core import unit_noise

TRUE = PlantParameters(sensor_gain=1.08, b1=150.0, k12=19000.0, b2=1300.0)
FIT = ("sensor_gain", "b1", "k12", "b2")
KP, KI = 2e-7, 2e-6  # stable in the deployed loop at 1e-4 s with one sample of delay
DURATION_S = 0.5  # chirp 1 -> 50 Hz: 5001 samples per trial
TYPES = {
    "load_cell": "sensor_msgs/msg/FluidPressure",
    "command": "sftb_msgs/msg/ActuatorCommand",
    "controller_state": "sftb_msgs/msg/ControllerState",
}


def record(path: Path, params: PlantParameters, seed: int, **options) -> None:
    """Simulate a deployed chirp trial and write it as the lockstep loop's topics.

    ``options``: ``stamps`` (sample indices in the order received, default all; receive time
    = position * period), ``earlier`` (an episode of another trial written first: its seed
    and its sample indices in the order received), ``topics`` (which of load_cell, command,
    controller_state to write), ``lag`` (per topic, how many periods later the recorder takes
    it, as a recorder that takes each topic in bursts), ``shift`` (stamp offsets [ns] by
    sample index). The metadata give the period and the delay.
    """
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ActuatorCommand, ControllerState

    def simulate(noise_seed: int):
        profile = ChirpProfile(duration_s=DURATION_S, noise_seed=noise_seed)
        sim = simulate_trial(params, KP, KI, profile, LoopModel("deployed", 1e-4, 1))
        assert sim.stable_run
        return sim

    trial = simulate(seed)
    earlier_seed, earlier_stamps = options.get("earlier", (seed, ()))
    episodes = [(simulate(earlier_seed), earlier_stamps)] if earlier_stamps else []
    episodes.append((trial, options.get("stamps", range(trial.t_s.size))))
    sample, command, state = FluidPressure(), ActuatorCommand(), ControllerState()
    sample.variance = params.noise_variance
    state.kp, state.ki, state.period_s = KP, KI, 1e-4
    topics = options.get("topics", tuple(TYPES))
    lag = options.get("lag", {})
    position = 0
    with TrialRecording(path, {"period_s": "0.0001", "delay": "1"}) as rec:
        for sim, stamps in episodes:
            for k in stamps:
                stamp = k * 100_000 + options.get("shift", {}).get(k, 0)
                for msg in (sample, command, state):
                    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10**9)
                sample.fluid_pressure = float(sim.y_measured_pa[k])
                command.command_v = command.unsaturated_v = float(sim.u_v[k])
                state.reference_pa = float(sim.r_pa[k])
                state.measurement_pa = float(sim.y_measured_pa[k])
                state.error_pa = float(sim.e_pa[k])
                state.command_v = state.unsaturated_v = float(sim.u_v[k])
                messages = {"load_cell": sample, "command": command, "controller_state": state}
                for topic in topics:  # received in this order, 1 us apart
                    cdr = serialize_message(messages[topic])
                    receive_ns = (position + lag.get(topic, 0)) * 100_000 + 1000 * list(
                        messages
                    ).index(topic)
                    rec.write(f"/sftb/{topic}", TYPES[topic], cdr, stamp, receive_ns)
                position += 1


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> list[Path]:
    folder = tmp_path_factory.mktemp("trials")
    paths = [folder / f"trial-{seed}.mcap" for seed in (1, 2)]
    for seed, path in zip((1, 2), paths, strict=True):
        record(path, TRUE, seed)
    return paths


@pytest.fixture(scope="module")
def trials(recordings):
    return [read_trial(p) for p in recordings]


def test_recorded_commands_drive_the_twin_exactly(trials):
    trial = trials[0]
    assert trial.samples == 5001 and trial.period_s == 1e-4 and trial.delay == 1
    assert trial.t_s[-1] == pytest.approx(0.5) and np.isfinite(trial.reference_pa).all()
    residual = trial.load_cell_pa - predict_load_cell(TRUE, trial)
    np.testing.assert_allclose(residual, math.sqrt(3.0) * unit_noise(1, 5001), atol=1e-9)


def test_fit_recovers_the_parameters_within_their_intervals(trials):
    result = calibrate(trials, FIT)
    assert result.success and result.samples == 10002
    assert result.start_rms_pa > 1000.0
    assert result.residual_rms_pa == pytest.approx(math.sqrt(3.0), rel=0.02)  # the noise floor
    assert result.params.noise_variance == pytest.approx(3.0, rel=0.04)
    for f in result.fitted:
        truth = getattr(TRUE, f.name)
        assert f.ci_low < truth < f.ci_high, f
        assert f.ci_high / f.ci_low < 1.1 and not f.at_bound
    assert {f.name: f.value for f in result.fitted} == pytest.approx(
        {n: getattr(TRUE, n) for n in FIT}, rel=0.02
    )
    assert result.params.replace(noise_variance=3.0).as_dict() == pytest.approx(
        TRUE.as_dict() | {n: getattr(result.params, n) for n in FIT}
    )  # the other fields are the start's
    text = result.report()
    assert "b2" in text and "95% CI low" in text and "residual RMS" in text
    assert json.loads(json.dumps(result.to_json()))["fitted"][0]["name"] == "sensor_gain"
    twins = calibrate(trials[:1], ["sensor_gain", "cs"])  # both only scale the output
    assert all(f.ci_low == 0.0 and f.ci_high == math.inf for f in twins.fitted)
    assert "do not determine these parameters together" in twins.report()
    kept = calibrate(trials[:1], ["sensor_gain"], TRUE.replace(sensor_gain=1.0), keep_noise=True)
    assert kept.params.noise_variance == 3.0 and kept.fitted[0].value == pytest.approx(1.08, 1e-3)


def test_cli_writes_a_params_file_the_twin_reads_and_a_plot(recordings, tmp_path, capsys):
    start = tmp_path / "start.yaml"
    write_params_file(start, PlantParameters(), node="twin", extra={"period": 1e-4, "delay": 1})
    out, png = tmp_path / "fitted.yaml", tmp_path / "fit.png"
    status = main(
        [*map(str, recordings), "--fit", "sensor_gain,b1", "--fit", "k12,b2", "--params",
         str(start), "--out", str(out), "--plot", str(png)]
    )  # fmt: skip
    printed = capsys.readouterr().out
    assert status == 0 and "converged" in printed and f"wrote {out}" in printed
    fitted, extra = load_params_file(out, node="/sftb/twin", allowed_extra=TWIN_SETTINGS)
    assert extra == {"period": 1e-4, "delay": 1}
    assert fitted.b2 == pytest.approx(1300.0, rel=0.05) and fitted.model == "sftb"
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_module_entry_point(recordings, tmp_path):
    out = tmp_path / "gain.yaml"
    done = subprocess.run(
        [sys.executable, "-m", "sftb_optimizer.cli.calibrate_cli", str(recordings[0]), "--fit",
         "sensor_gain", "--params", str(_start_file(tmp_path)), "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["fitted"][0]["value"] == pytest.approx(1.08, rel=1e-3)
    assert load_params_file(out)[0].sensor_gain == pytest.approx(1.08, rel=1e-3)


def _start_file(folder: Path) -> Path:
    """TRUE but for the sensor gain, as a twin parameter file."""
    path = folder / "start.yaml"
    write_params_file(path, TRUE.replace(sensor_gain=1.0), node="/**")
    return path


def test_episode_retransmissions_and_missing_command_topic(tmp_path):
    path = tmp_path / "episodes.mcap"
    # An earlier episode of another trial (300 samples), then this trial with one sample
    # retransmitted; the commands only in the controller states.
    record(path, TRUE, 1, earlier=(9, range(300)), stamps=[*range(200), 199, *range(200, 5001)],
           topics=("load_cell", "controller_state"))  # fmt: skip
    trial = read_trial(path)
    assert trial.samples == 5001
    residual = trial.load_cell_pa - predict_load_cell(TRUE, trial)
    np.testing.assert_allclose(residual, math.sqrt(3.0) * unit_noise(1, 5001), atol=1e-9)


def test_pipelined_retransmissions_count_once(tmp_path):
    # The pipelined twin repeats every unanswered sample (up to LOCKSTEP_MAX_IN_FLIGHT), the
    # controller its answers: stamps that go back by a group are not a reset.
    path = tmp_path / "pipelined.mcap"
    window = LOCKSTEP_MAX_IN_FLIGHT
    stamps = [
        *range(200),
        *range(200 - window, 200),
        *range(200, 5001),
        *range(5001 - window, 5001),
    ]
    record(path, TRUE, 1, stamps=stamps)
    trial = read_trial(path)
    assert trial.samples == 5001
    residual = trial.load_cell_pa - predict_load_cell(TRUE, trial)
    np.testing.assert_allclose(residual, math.sqrt(3.0) * unit_noise(1, 5001), atol=1e-9)


@pytest.mark.parametrize(
    ("earlier", "lag"),
    [
        (range(300), {"load_cell": 50}),  # the new episode's first commands come first
        (range(300), {"command": 50, "controller_state": 50}),  # the old ones come last
        ([0, 0, 0], {"load_cell": 5}),  # an earlier twin stuck at sample 0 (other noise)
    ],
)
def test_each_topic_is_cut_at_its_own_reset(tmp_path, earlier, lag):
    # A live recorder takes each topic in bursts: receive times of different topics do not
    # order the episodes (the optimizer's recordings have the trial's controller states
    # tens of milliseconds before its first load-cell samples).
    path = tmp_path / "bursts.mcap"
    record(path, TRUE, 1, earlier=(9, earlier), lag=lag)
    trial = read_trial(path)
    assert trial.samples == 5001
    residual = trial.load_cell_pa - predict_load_cell(TRUE, trial)
    np.testing.assert_allclose(residual, math.sqrt(3.0) * unit_noise(1, 5001), atol=1e-9)


def test_a_gap_holds_the_last_command_and_skips_the_missing_samples(tmp_path, capsys):
    # Samples 100 and 101 never arrived (lost datagrams, or a rig that skipped them): nothing
    # answered them, so the rig held the command answering sample 99 over their periods.
    gap, whole = tmp_path / "gap.mcap", tmp_path / "whole.mcap"
    record(gap, TRUE, 1, stamps=[*range(100), *range(102, 300)])
    record(whole, TRUE, 1, stamps=range(300))
    trial, full = read_trial(gap), read_trial(whole)
    assert (trial.samples, trial.missing, trial.gaps) == (298, 2, 1)
    held = full.command_v.copy()
    held[100:102] = held[99]
    expected = predict_load_cell(TRUE, dataclasses.replace(full, command_v=held))
    present = np.r_[0:100, 102:300]
    np.testing.assert_array_equal(predict_load_cell(TRUE, trial), expected[present])
    np.testing.assert_array_equal(trial.load_cell_pa, full.load_cell_pa[present])
    assert main([str(gap), "--fit", "b1"]) in (0, 1)
    assert "2 of 300 samples missing in 1 gap(s)" in capsys.readouterr().err


def test_errors(tmp_path, recordings, capsys):
    with pytest.raises(CalibrationError, match=r"cannot be fitted"):
        calibrate([], ["noise_variance"])
    with pytest.raises(CalibrationError, match=r"b1: the start value is 0.0; .* log"):
        calibrate([], ["b1"], PlantParameters(b1=0.0))
    with pytest.raises(CalibrationError, match=r"give at least one recording"):
        calibrate([], ["b1"])
    with pytest.raises(CalibrationError, match=r"no such file"):
        read_trial(tmp_path / "none.mcap")
    gap = tmp_path / "gap.mcap"
    record(gap, TRUE, 1, stamps=[*range(100), *range(101, 200)], shift={150: 40_000})
    with pytest.raises(CalibrationError, match=r"not on a grid of 100000 ns: 140000 ns"):
        read_trial(gap)
    lonely = tmp_path / "lonely.mcap"
    record(lonely, TRUE, 1, stamps=range(50), topics=("load_cell",))
    with pytest.raises(CalibrationError, match=r"no /sftb/command \(nor /sftb/controller_state\)"):
        read_trial(lonely)
    # The user's likely mistakes: the wrong namespace, a recording of something else, a file
    # that is not MCAP, a name that is not a parameter.
    with pytest.raises(
        CalibrationError,
        match=r"no /rig/load_cell messages \(it has /sftb/load_cell: choose the namespace with "
        r"--namespace\)",
    ):
        read_trial(lonely, "/rig")
    states = tmp_path / "states.mcap"
    record(states, TRUE, 1, stamps=range(50), topics=("controller_state",))
    with pytest.raises(
        CalibrationError, match=r"it records /sftb/controller_state: not a loop trial"
    ):
        read_trial(states)
    text = tmp_path / "trial.csv"
    text.write_text("t,load_cell\n0,1\n")
    assert main([str(text), "--fit", "b1"]) == 1
    assert f"sftb-calibrate: {text}: not an MCAP file" in capsys.readouterr().err
    assert main([str(recordings[0]), "--fit", "b9"]) == 1
    assert "sftb-calibrate: --fit: b9: cannot be fitted" in capsys.readouterr().err
    assert main([str(recordings[0]), "--fit", "b1", "--max-evaluations", "0"]) == 1
    assert "max_evaluations: must be >= 1 (got 0)" in capsys.readouterr().err


def test_report_says_what_the_data_do_not_determine_and_a_fit_that_stopped(
    trials, recordings, tmp_path, capsys
):
    # The ring damper barely moves the load cell: its interval is no interval.
    loose = calibrate(trials[:1], ["bt"], TRUE)
    (bt,) = loose.fitted
    assert not bt.determined and math.isfinite(bt.value) and bt.ci_high / bt.ci_low > 1e6
    assert "NOT DETERMINED" in loose.report()
    assert "warning: the data do not determine bt (95% interval" in loose.report()
    assert loose.to_json()["fitted"][0]["determined"] is False
    far = calibrate(
        trials[:1], ["bt"]
    )  # from the nominal start: exp(log bt + 1.96 sigma) overflows
    assert far.fitted[0].ci_high == math.inf and "do not determine bt" in far.report()
    # A fit cut short is reported as such and writes no parameter file.
    out = tmp_path / "stopped.yaml"
    status = main([str(recordings[0]), "--fit", ",".join(FIT), "--max-evaluations", "2",
                   "--out", str(out)])  # fmt: skip
    printed = capsys.readouterr()
    assert status == 1 and not out.exists()
    assert "NOT converged" in printed.out and "warning: the fit did not converge" in printed.out
    assert "sftb-calibrate: the fit did not converge" in printed.err
    assert f"{out} not written" in printed.err


# ----------------------------------------------------------------------------------------------
# No quiet wrong answers (issue 17): a fit that does not explain the data, or a recording of
# another model, exits 1 and writes nothing.


def test_noise_level_is_the_std_of_white_noise_on_a_smooth_response():
    from sftb_optimizer.calibration.calibrate import noise_level
    from sftb_optimizer.calibration.recordings import RecordedTrial

    t = np.arange(20001) * 1e-4
    rng = np.random.default_rng(3)
    for sigma in (0.5, 1.7, 40.0):
        y = 5e4 * np.sin(2 * np.pi * 20 * t) + sigma * rng.standard_normal(t.size)
        trial = RecordedTrial("x", t, y, np.zeros_like(t), np.zeros_like(t), 1e-4, 1)
        assert noise_level([trial]) == pytest.approx(sigma, rel=0.05)
        declared = RecordedTrial("x", t, y, t * 0, t * 0, 1e-4, 1, (3 * sigma) ** 2)
        assert noise_level([declared]) == pytest.approx(3 * sigma)  # the larger one


def test_undetermined_parameters_or_a_residual_far_above_the_noise_write_nothing(
    recordings, tmp_path, capsys
):
    out = tmp_path / "bad.yaml"
    # The fit: nothing determined, the residual ~1500 x the 1.73-Pa noise.
    assert main([str(recordings[0]), "--fit", "kt,bt,b1", "--out", str(out)]) == 1
    printed = capsys.readouterr()
    assert not out.exists() and "verdict: NOT USABLE" in printed.out
    assert "the data do not determine kt, bt, b1" in printed.err
    level = float(printed.out.split("noise level of the data ")[1].split(" Pa")[0])
    assert level == pytest.approx(math.sqrt(3.0), rel=0.05)  # the twin's noise
    ratio = float(printed.err.split(" x the noise level")[0].rsplit(" ", 1)[1])
    assert ratio > 100 and f"{out} not written" in printed.err
    # Every parameter determined, the residual still far above the noise: the sensor gain
    # alone cannot explain a recording of another mechanism (b1, k12, b2 differ).
    assert main([str(recordings[0]), "--fit", "sensor_gain", "--out", str(out), "--json"]) == 1
    printed = capsys.readouterr()
    verdict = json.loads(printed.out)
    assert verdict["fitted"][0]["determined"] and not verdict["usable"] and not out.exists()
    assert verdict["residual_rms_pa"] > 3 * verdict["noise_level_pa"]
    assert "the model does not explain the recording" in printed.err
    # The rule is stated and can be moved by the user, not silently.
    assert main([str(recordings[0]), "--fit", "sensor_gain", "--out", str(out),
                 "--max-residual-ratio", "1e4"]) == 0  # fmt: skip
    assert out.exists() and "verdict: usable" in capsys.readouterr().out


def _rftb_recording(path: Path, metadata: dict[str, str], chain: bool) -> None:
    """An RFTB channel's loop topics under /sftb/left (and its latched chain_parameters)."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ActuatorCommand, ChainParameters, ControllerState

    with TrialRecording(path, metadata) as rec:
        if chain:
            cdr = serialize_message(ChainParameters(model="rftb", channel="left"))
            rec.write("/sftb/left/chain_parameters", "sftb_msgs/msg/ChainParameters", cdr, 0, 0)
        loop = {
            "load_cell": FluidPressure(fluid_pressure=1e5),
            "command": ActuatorCommand(command_v=3.2),
            "controller_state": ControllerState(reference_pa=1e5),
        }
        for k in range(50):
            stamp = k * 1_000_000
            for topic, msg in loop.items():
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10**9)
                rec.write(f"/sftb/left/{topic}", TYPES[topic], serialize_message(msg), stamp,
                          stamp + 1000)  # fmt: skip


def test_recordings_of_another_model_are_refused(tmp_path, capsys):
    meta = {"kind": json.dumps("disturbance"), "model": json.dumps("rftb"), "period_s": "0.001"}
    tagged, untagged = tmp_path / "rftb.mcap", tmp_path / "rftb-bare.mcap"
    _rftb_recording(tagged, meta, chain=True)
    _rftb_recording(untagged, {}, chain=True)
    with pytest.raises(CalibrationError, match=r"a disturbance trial of the rftb model"):
        read_trial(tagged, "/sftb/left")
    with pytest.raises(CalibrationError, match=r"/sftb/left/chain_parameters\) of the rftb"):
        read_trial(untagged, "/sftb/left")
    out = tmp_path / "x.yaml"
    assert main([str(tagged), "--namespace", "/sftb/left", "--fit", "b1", "--out", str(out)]) == 1
    assert "fits the SFTB twin's model only" in capsys.readouterr().err and not out.exists()
    plain = tmp_path / "plain.mcap"  # the same topics without a chain twin: read as usual
    _rftb_recording(plain, {}, chain=False)
    assert read_trial(plain, "/sftb/left").samples == 50


def test_help_is_plain_text(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "%%" not in text and "~95 % confidence" in text and "--max-residual-ratio" in text


def test_late_commands_act_when_the_bridge_says(tmp_path, capsys):
    """A rig trial whose commands partly acted late (the bridge's ``late_command``): the model
    applies each when it acted. Oracle: the fake rig's own physics (not the twin's), driven
    with the rule a rig follows (at each sample instant the newest command that has arrived),
    noise-free."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import FluidPressure, TimeReference

    from sftb_msgs.msg import ActuatorCommand
    from sftb_sim.fake_rig import FAKE_RIG_DEFAULTS, RigPhysics

    period_ns, n = 2_000_000, 600
    rig_params = FAKE_RIG_DEFAULTS.replace(noise_variance=0.0)
    t = np.arange(n) * period_ns * 1e-9
    u = np.where(np.arange(n) < 50, 0.0, 4e-4 * np.sin(2 * np.pi * (3 * t + 10 * t**2)))
    rng = np.random.default_rng(5)
    late = {int(k): int(rng.integers(1, 3)) for k in rng.choice(np.arange(60, n - 5), 80, False)}
    physics, newest, y = RigPhysics(rig_params, period_ns * 1e-9), -1, []
    arrives = {m: m + 1 + late.get(m, 0) for m in range(n)}  # the instant it acts from
    for k in range(n):
        y.append(physics.sensed_pa())
        newest = max([newest, *(m for m in range(max(0, k - 4), k) if arrives[m] == k)])
        physics.step(u[newest] if newest >= 0 else 0.0)
    base = 1_800_000_000 * 10**9  # wall-clock stamps
    path = tmp_path / "late.mcap"
    sample, command, timing = FluidPressure(), ActuatorCommand(), TimeReference()
    meta = {"period_s": "0.002", "delay": "1", "source": '"rig"'}
    with TrialRecording(path, meta) as rec:
        for k in range(n):
            stamp = base + k * period_ns
            for msg in (sample, command, timing):
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10**9)
            sample.fluid_pressure, command.command_v = float(y[k]), float(u[k])
            rec.write("/sftb/load_cell", TYPES["load_cell"], serialize_message(sample), stamp,
                      stamp + 100_000)  # fmt: skip
            rec.write("/sftb/command", TYPES["command"], serialize_message(command), stamp,
                      stamp + 500_000)  # fmt: skip
            if k in late:
                acts = stamp + (1 + late[k]) * period_ns
                timing.time_ref.sec, timing.time_ref.nanosec = divmod(acts, 10**9)
                rec.write("/sftb/late_command", "sensor_msgs/msg/TimeReference",
                          serialize_message(timing), stamp, acts)  # fmt: skip
    trial = read_trial(path)
    assert trial.late_commands == len(late) == 80
    predicted = predict_load_cell(rig_params, trial)
    scale = float(np.max(np.abs(y)))
    assert scale > 100.0  # Pa: the commands moved the rig
    np.testing.assert_allclose(predicted, y, rtol=0, atol=1e-6 * scale)
    as_sent = predict_load_cell(rig_params, dataclasses.replace(trial, grid_command_v=None))
    assert np.max(np.abs(as_sent - y)) > 0.01 * scale  # the late commands matter
    assert main([str(path), "--fit", "b1"]) in (0, 1)
    assert "80 command(s) reached the rig late" in capsys.readouterr().err
    # What the optimizer adds to a verification's verdict on the rig.
    assert late_command_note(str(path), "/sftb") == (
        "80 command(s) acted late on the rig in its recording"
    )
    assert late_command_note(str(path), "/other") == ""
