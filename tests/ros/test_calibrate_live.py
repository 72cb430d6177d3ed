"""sftb-calibrate on the user's real path: chirp trials recorded by the real sftb-optimizer
through the real twin (known perturbed parameters, sensor noise on) and controller, fitted
by the real entry point, and the fitted file loaded by a fresh twin."""

from __future__ import annotations

import math
import re
import subprocess
import time

import pytest
from conftest import spin_until

from sftb_sim.plant import PlantParameters, load_params_file, write_params_file

pytestmark = [pytest.mark.slow, pytest.mark.sim_time]

#: The rig: the nominal twin with four parameters off by 8-15 %.
TRUE = {"sensor_gain": 1.10, "b1": 115.0, "k12": 19_600.0, "b2": 880.0}
KP, KI = 7e-8, 7e-7  # GM 18.7 dB, PM 53 deg on the nominal deployed loop (1e-4 s, d = 1)
SEEDS = (21, 22)  # one noise seed per trial
DURATION_S = 0.4  # linear chirp 1 -> 50 Hz: 4001 samples per trial


def _call(node, client, request, timeout_s: float = 120.0):
    spin_until(node, client.service_is_ready, what=client.srv_name)
    future = client.call_async(request)
    spin_until(node, future.done, timeout_s, what=f"the answer of {client.srv_name}")
    return future.result()


def _latched_plant(node, topic: str) -> PlantParameters:
    """The first message of a latched ``plant_parameters`` topic."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from sftb_msgs.msg import PlantParameters as PlantMsg

    latched = QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )  # fmt: skip
    seen: list = []
    node.create_subscription(PlantMsg, topic, seen.append, latched)
    spin_until(node, lambda: seen, what=f"the latched {topic}")
    return PlantParameters.from_msg(seen[0])


def _fitted_table(report: str) -> dict[str, tuple[float, float, float]]:
    """``name -> (fitted, CI low, CI high)`` from the report's table."""
    rows = {}
    for line in report.splitlines():
        parts = line.split()
        if parts and parts[0] in TRUE and len(parts) >= 6:
            rows[parts[0]] = (float(parts[2]), float(parts[3]), float(parts[4]))
    return rows


def test_calibrate_recovers_the_twin_from_trials_recorded_through_ros(procs, ros_node, tmp_path):
    from sftb_controller.chirp import ChirpProfile
    from sftb_msgs.srv import RunTrial

    # A twin standing in for the rig, the controller, and the optimizer that records every
    # trial. The twin runs freely, as a user starts it: the first trial's recording also holds
    # the loop before the trial's reset (an earlier episode), which sftb-calibrate leaves out.
    perturbed = [a for name, value in TRUE.items() for a in ("-p", f"{name}:={value}")]
    procs.start("sftb-twin", "--ros-args", *perturbed)
    procs.start("sftb-controller", "--ros-args", "-p", f"kp:={KP}", "-p", f"ki:={KI}")
    procs.start("sftb-optimizer", "--ros-args", "-p", f"out_dir:={tmp_path}")
    rig = _latched_plant(ros_node, "/sftb/plant_parameters")
    assert rig == PlantParameters(**TRUE)
    client = ros_node.create_client(RunTrial, "/sftb/optimizer/run_trial")
    paths = []
    for seed in SEEDS:
        request = RunTrial.Request(trial_id=f"chirp-{seed}")
        ChirpProfile(duration_s=DURATION_S, noise_seed=seed).fill_msg(request.profile)
        result = _call(ros_node, client, request).result
        assert result.status == "ok", result.message
        assert result.samples == 4001 and result.gains.kp == KP
        paths.append(result.mcap_path)

    out, png = tmp_path / "fitted.yaml", tmp_path / "fit.png"
    started = time.monotonic()
    done = subprocess.run(
        ["sftb-calibrate", *paths, "--fit", ",".join(TRUE), "--out", str(out), "--plot",
         str(png)], capture_output=True, text=True, timeout=300, env=procs.env,
    )  # fmt: skip
    print(f"sftb-calibrate: {time.monotonic() - started:.1f} s\n{done.stdout}{done.stderr}")
    assert done.returncode == 0, done.stderr
    report = done.stdout
    assert "to 2 trial(s), 8002 samples: converged" in report
    start_rms, fitted_rms, noise_std = map(
        float,
        re.search(
            r"residual RMS (\S+) Pa at the start -> (\S+) Pa fitted; noise estimate (\S+) Pa std",
            report,
        ).groups(),
    )
    assert start_rms > 100 * fitted_rms
    assert fitted_rms == pytest.approx(math.sqrt(3.0), rel=0.05)  # the twin's noise floor
    assert noise_std == pytest.approx(math.sqrt(3.0), rel=0.05)
    table = _fitted_table(report)
    assert set(table) == set(TRUE), report
    for name, truth in TRUE.items():
        value, low, high = table[name]
        assert low < truth < high, (name, truth, table[name])
        assert value == pytest.approx(truth, rel=0.02), name
        assert high / low < 1.25, name  # b2 is the least determined: about +-5 %
    assert "warning" not in report and f"wrote {out}" in report

    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 30_000
    fitted, _ = load_params_file(out)
    assert {n: getattr(fitted, n) for n in TRUE} == pytest.approx(
        {n: v[0] for n, v in table.items()}, rel=1e-5
    )  # the report rounds to 6 digits
    assert fitted.replace(**{n: getattr(rig, n) for n in TRUE}, noise_variance=3.0) == rig

    # A fresh twin loads the file as written.
    procs.start("sftb-twin", "--namespace", "/fitted", "--ros-args", "--params-file", str(out))
    assert _latched_plant(ros_node, "/fitted/plant_parameters") == fitted


def test_the_twin_node_loads_a_params_file_as_written(procs, ros_node, tmp_path):
    """A params file with every parameter of the model (as sftb-calibrate writes it)."""
    path = tmp_path / "fitted.yaml"
    fitted = PlantParameters(sensor_gain=1.08, b1=150.0, k12=19000.0, b2=1300.0)
    write_params_file(path, fitted, node="/**")
    procs.start("sftb-twin", "--ros-args", "--params-file", str(path))
    assert _latched_plant(ros_node, "/sftb/plant_parameters") == fitted
