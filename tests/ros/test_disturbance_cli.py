"""``sftb-disturbance`` against a running RFTB twin and optimizer (issue 17): every option
given is applied, with or without ``--duration``; a signal the twin's description does not
allow is refused before anything runs (exit 2, naming it, nothing recorded)."""

from __future__ import annotations

import json
import subprocess

import pytest
from conftest import spin_until

pytestmark = pytest.mark.sim_time

PERIOD_S = 1e-3  # the RFTB's loop is slow: 1 ms keeps the 2.5-s nominal trial at 2501 samples


def run(procs, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["sftb-disturbance", *args], capture_output=True, text=True, timeout=240, env=procs.env
    )


def test_options_are_applied_or_refused(procs, ros_node, tmp_path):
    from sftb_msgs.srv import RunDisturbanceTrial

    procs.start("sftb-twin", "--ros-args", "-p", "model:=rftb", "-p", f"period:={PERIOD_S}")
    for channel in ("left", "right"):
        procs.start(
            "sftb-controller", "--namespace", f"/sftb/{channel}", "--ros-args",
            "-p", "kp:=5e-6", "-p", "ki:=4.8e-4", "-p", f"period:={PERIOD_S}",
        )  # fmt: skip
    procs.start(
        "sftb-optimizer", "--ros-args", "-p", f"out_dir:={tmp_path}", "-p", f"period:={PERIOD_S}"
    )
    client = ros_node.create_client(RunDisturbanceTrial, "/sftb/optimizer/run_disturbance_trial")
    spin_until(ros_node, client.service_is_ready, what="the optimizer's disturbance service")

    # A misspelt input and an rpm above the roller's max_rpm: refused, named, nothing recorded.
    for args, reason in (
        (["--step", "sample_entri=1.0:1e-4"], "unknown disturbance sample_entri"),
        (["--periodic", "roller_runout=120:2e-5"], "rpm must be <= max_rpm = 80"),
        (["--duration", "2.5", "--periodic", "roller_runout=120:2e-5"], "max_rpm = 80"),
    ):
        out = run(procs, *args)
        assert out.returncode == 2, (args, out.stdout, out.stderr)
        assert "refused the trial" in out.stderr and reason in out.stderr, out.stderr
    assert not list(tmp_path.glob("*.mcap"))

    # The command, without --duration: the nominal trial with these parts replaced.
    out = run(procs, "--reference-pa", "5e4", "--periodic", "roller_runout=40:1e-4", "--json")
    assert out.returncode == 0, out.stdout + out.stderr
    result = json.loads(out.stdout)
    profile = result["profile"]
    assert profile["reference_pa"] == 5e4 and profile["duration_s"] == 2.5
    signals = {s["name"]: s for s in profile["signals"]}
    assert signals["roller_runout"]["rpm"] == 40.0
    assert signals["roller_runout"]["amplitude"] == 1e-4
    assert signals["sample_entry"]["time_s"] == 1.0  # the nominal step stays
    assert all(ch["samples"] == 2501 for ch in result["channels"])

    # A trial longer than the client's --timeout: the optimizer is told the client's wait
    # and ends the run itself, so the client gets the aborted result, not its own timeout
    # (60 s at 1 ms is 60 001 lockstep samples per channel: far over 10 s at any rate seen).
    out = run(procs, "--duration", "60", "--timeout", "20", "--json")
    assert out.returncode == 1, out.stdout + out.stderr
    result = json.loads(out.stdout)
    assert result["status"] == "aborted" and "timed out after 10 s" in result["message"], result
