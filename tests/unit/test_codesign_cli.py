"""``sftb-codesign evaluate``: the thesis's figures at the thesis's points, labelled."""

from __future__ import annotations

import json
import subprocess

import pytest

TABLE7_CONTROLLER = ["--set", "kp=1.465e-6", "--set", "ki=3.256e-5"]
TABLE7_INTEGRATED = [
    *("--set", "m1=0.746", "--set", "m2=0.746", "--set", "m3=1.373", "--set", "k12=53058"),
    *("--set", "ks=296", "--set", "kp=9.701e-7", "--set", "ki=1.407e-5"),
]


def evaluate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["sftb-codesign", "evaluate", *args], capture_output=True, text=True, timeout=120
    )


def evaluate_json(*args: str) -> dict:
    out = evaluate(*args, "--json")
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.mark.parametrize(
    ("design", "thesis_iae", "tolerance"),
    [([], 1418, 0.01), (TABLE7_CONTROLLER, 1368, 0.01), (TABLE7_INTEGRATED, 937, 0.06)],
)
def test_thesis_points_on_the_continuous_loop(design, thesis_iae, tolerance):
    result = evaluate_json("--loop", "continuous", *design)
    assert result["iae"] == pytest.approx(thesis_iae, rel=tolerance)
    assert result["stable"] is True and result["loop"]["model"] == "continuous"
    for key in ("ise", "itae", "itse"):
        assert result[key] > 0
    assert set(result["max_sensitivity"]) == {"hz", "thesis"}
    assert result["sensitivity_bands"]["hz"]["band"] == "hz"
    assert {"gain_db", "phase_deg"} <= set(result["margins"])
    assert {"m1", "k12", "cs", "kp", "ki"} <= set(result["parameters"])


def test_table3_on_the_thesis_band_and_true_band_values():
    result = evaluate_json("--loop", "continuous")
    thesis, hz = result["max_sensitivity"]["thesis"], result["max_sensitivity"]["hz"]
    assert thesis["k0"] == pytest.approx(0.2243, rel=5e-4)
    assert thesis["k12"] == pytest.approx(0.7757, rel=5e-4)
    assert thesis["b1"] == pytest.approx(0.0011, rel=0.05)
    assert hz["b1"] == pytest.approx(0.5286, rel=1e-3)
    assert hz["k0"] == pytest.approx(0.5553, rel=1e-3)


@pytest.mark.parametrize("period", ["1e-3", "5e-4", "2e-4", "1e-4"])
def test_thesis_gains_are_unstable_when_deployed_with_one_sample_of_delay(period):
    result = evaluate_json("--period", period)
    assert result["loop"] == {"model": "deployed", "period_s": float(period), "delay": 1}
    assert result["stable"] is False and result["stable_run"] is False
    assert result["iae"] is None  # diverged: no figure rather than a meaningless one


def test_readable_table_names_band_and_loop():
    out = evaluate("--loop", "continuous")
    assert out.returncode == 0
    assert "continuous loop" in out.stdout and "band hz (1-50 Hz" in out.stdout
    assert "IAE 1418 Pa*s" in out.stdout


def test_params_file_and_overrides(tmp_path):
    from sftb_sim.plant import PlantParameters, write_params_file

    path = tmp_path / "design.yaml"
    write_params_file(path, PlantParameters(m1=0.746), extra={"kp": 1e-7, "ki": 1e-6})
    result = evaluate_json("--params", str(path), "--set", "ki=2e-6")
    assert result["parameters"]["m1"] == 0.746
    assert result["parameters"]["kp"] == 1e-7 and result["parameters"]["ki"] == 2e-6
    assert result["stable"] is True and result["iae"] > 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "m9=1"], "--set m9: unknown name"),
        (["--set", "m1"], "expected NAME=VALUE"),
        (["--set", "m1=abc"], "is not a number"),
        (["--set", "m1=-1"], "m1"),
        (["--set", "kp=nan"], "kp"),
        (["--loop", "hybrid"], "invalid choice"),
        (["--params", "/nonexistent.yaml"], "--params /nonexistent.yaml"),
        (["--period", "0"], "period"),
        (["--delay", "-1"], "delay"),
        (["--loop", "continuous", "--delay", "2"], "the continuous loop has no sample delay"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, message):
    out = evaluate(*args)
    assert out.returncode == 2, out.stdout
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], out.stderr


# ----------------------------------------------------------------------------------------------
# Loop views and export (issue 17)


def test_plot_and_export_the_deployed_loop(tmp_path):
    import math
    from pathlib import Path

    import numpy as np
    import scipy.io

    control = pytest.importorskip("control")
    mat, views = tmp_path / "loop.mat", tmp_path / "views"
    gains = ["--set", "kp=2e-7", "--set", "ki=2e-6"]
    out = evaluate(*gains, "--plot", str(views), "--export", str(mat), "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    files = doc["files"]
    assert files["export"] == str(mat.resolve())
    for name in ("bode", "nyquist", "sensitivity-st", "step"):
        path = Path(files[f"{name} view"])
        assert path == views.resolve() / f"{name}.png" and path.read_bytes()[:4] == b"\x89PNG"

    # MATLAB's file, read back and rebuilt with python-control: L = PI * delay * (H G)_zoh.
    m = scipy.io.loadmat(mat)
    ts = float(m["Ts"][0, 0])
    assert ts == 1e-4 and float(m["delay"][0, 0]) == 1 and float(m["kp"][0, 0]) == 2e-7

    def block(name: str):
        return control.ss(*(m[f"{name}_{part}"] for part in "ABCD"), ts)

    L = control.series(block("pi"), block("delay"), block("plant_sensor_zoh"))
    margins = doc["margins"]
    w = np.geomspace(1e-3, 0.999 * math.pi / ts, 4000)
    gm, pm, _, wpc, wgc, _ = control.stability_margins(control.frd(L(np.exp(1j * w * ts)), w))
    assert 20 * math.log10(gm) == pytest.approx(margins["gain_db"], abs=1e-6)
    assert pm == pytest.approx(margins["phase_deg"], abs=1e-5)
    assert wgc / (2 * math.pi) == pytest.approx(margins["gain_crossover_hz"], rel=1e-6)
    assert wpc / (2 * math.pi) == pytest.approx(margins["phase_crossover_hz"], rel=1e-6)
    # Closed loop: the pole at z = 1 the sensor's zero cancels, then the project's radius.
    radii = np.sort(np.abs(control.feedback(L, 1).poles()))[::-1]
    assert radii[0] == pytest.approx(1.0, abs=1e-9)
    assert radii[1] == pytest.approx(doc["poles"]["spectral_radius"], abs=1e-9)
    assert float(m["gain_margin_db"][0, 0]) == pytest.approx(margins["gain_db"], rel=1e-12)
    # The continuous plant and sensor, held and sampled, are the discrete block.
    both = control.series(block_c := control.ss(*(m[f"plant_{p}"] for p in "ABCD")),
                          control.ss(*(m[f"sensor_{p}"] for p in "ABCD")))  # fmt: skip
    assert block_c.nstates == 6
    held = control.c2d(both, ts, method="zoh")
    z = np.exp(1j * 2 * math.pi * np.array([1.0, 50.0, 300.0]) * ts)
    np.testing.assert_allclose(held(z), block("plant_sensor_zoh")(z), rtol=1e-6)


def test_export_python_control_objects_and_refusals(tmp_path):
    control = pytest.importorskip("control")
    from sftb_optimizer.views.loop_export import deployed_loop_systems
    from sftb_sim.plant import PlantParameters

    systems = deployed_loop_systems(PlantParameters(), 1e-7, 1e-6, 1e-4, 2)
    assert isinstance(systems["open_loop"], control.StateSpace)
    assert systems["delay"].nstates == 2 and systems["closed_loop"].dt == 1e-4
    mat = tmp_path / "loop.mat"
    for args, message in (
        (["--export", str(tmp_path / "loop.txt")], "the suffix must be one of .mat"),
        (["--export", str(tmp_path / "none" / "l.mat")], "does not exist"),
        (["--loop", "continuous", "--export", str(mat)], "only the deployed loop"),
    ):
        out = evaluate(*args)
        assert out.returncode == 2 and message in out.stderr, (args, out.stderr)
    assert not mat.exists()
