"""sftb-trial and sftb-optimize against the real twin, controller and optimizer."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import LOOP_KI as KI
from conftest import LOOP_KP as KP

pytestmark = pytest.mark.sim_time

SHORT = ("--duration", "0.2")  # a 0.2-s chirp: 2001 samples at the default 1e-4 s


def run(procs, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout,
                          env=procs.env)  # fmt: skip


def test_without_an_optimizer_both_say_what_is_missing_quickly(procs):
    for command in ("sftb-trial", "sftb-optimize"):
        started = time.monotonic()
        out = run(procs, command, "--timeout", "1", "--optimizer", "/nowhere/optimizer")
        assert out.returncode == 2, out.stderr
        assert "no sftb-optimizer at /nowhere/optimizer (waited 1 s): " in out.stderr
        # Then how to start one, or (when an earlier test's optimizer is still listed: DDS
        # keeps a killed one for ~20 s) the one the graph has.
        assert "start it with" in out.stderr or "use --optimizer /" in out.stderr, out.stderr
        assert time.monotonic() - started < 20, command


def test_trial_runs_through_the_live_loop_and_is_recorded(procs, twin_loop, tmp_path):
    from sftb_optimizer.recording.mcap_read import read_messages, read_metadata

    twin_loop(twin=("-p", "run_steps:=1"), optimizer_out=tmp_path)
    out = run(procs, "sftb-trial", *SHORT, "--kp", str(KP), "--ki", str(KI), "--seed", "3",
              "--trial-id", "short")  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "trial short (twin): ok"
    assert "linear 1 -> 50 Hz over 0.2 s" in out.stdout and "noise seed 3" in out.stdout
    assert f"kp={KP:g} V/Pa, ki={KI:g} V/(Pa*s)" in out.stdout
    assert "over 2001 samples" in out.stdout
    assert lines[-1] == f"  recording: {tmp_path / 'short.mcap'}"
    meta = read_metadata(tmp_path / "short.mcap")["sftb_trial"]
    assert json.loads(meta["samples"]) == 2001 and meta["status"] == "ok"
    iae = float(meta["iae"])
    assert f"IAE {iae:.6g} Pa*s" in out.stdout
    assert len(read_messages(tmp_path / "short.mcap", ["/sftb/controller_state"])) >= 2001

    # --json: the whole TrialResult; the same seed gives the same figures.
    again = run(procs, "sftb-trial", *SHORT, "--seed", "3", "--trial-id", "again", "--json")
    assert again.returncode == 0, again.stderr
    result = json.loads(again.stdout)
    assert result["status"] == "ok" and result["samples"] == 2001
    assert result["iae"] == pytest.approx(iae, rel=1e-12)
    assert result["mcap_path"] == str(tmp_path / "again.mcap")

    # A profile the client cannot check (it reaches past the actuator) is the optimizer's
    # and the controller's to refuse: the trial is not ok and the reason names the field.
    far = run(procs, "sftb-trial", *SHORT, "--amplitude", "1e9", "--trial-id", "far")
    assert far.returncode == 1, far.stdout + far.stderr
    assert "amplitude" in far.stdout.splitlines()[0], far.stdout


@pytest.mark.slow
def test_optimize_progress_result_rejection_and_cancel(procs, ros_node, twin_loop, tmp_path):
    twin_loop(twin=("-p", "run_steps:=1"), optimizer_out=tmp_path)
    # A small controller-only goal, pushed: one progress line per feedback, then the result.
    out = run(procs, "sftb-optimize", "--mode", "controller", "--starts", "1", *SHORT, "--push",
              timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    # Not a terminal: a line per phase, then the closing totals.
    progress = [ln for ln in out.stderr.splitlines()
                if re.match(r"sftb-optimize: \w+: \d+ evaluations, best IAE ", ln)]  # fmt: skip
    assert progress and progress[0].startswith("sftb-optimize: searching: ")
    assert progress[-1].startswith("sftb-optimize: verifying: ")
    assert "converged" in out.stdout.splitlines()[0] and "  pushed: yes" in out.stdout
    # The closing totals on stderr; the run's report, the file to open next, printed last.
    assert re.match(r"sftb-optimize: converged after \d+ evaluations", out.stderr.splitlines()[-1])
    report = Path(out.stdout.splitlines()[-1].removeprefix("report: "))
    assert report.is_absolute() and report.is_file() and report.suffix == ".html"
    live, predicted = re.search(r"; live (\S+) vs predicted (\S+)", out.stdout).groups()
    assert live == predicted and "parameters: unchanged" in out.stdout
    kp = float(out.stdout.split("gains: kp ")[1].split(" -> ")[1].split()[0])
    got = run(procs, "sftb-gains", "get")
    assert f"kp={kp:g}" in got.stdout, got.stdout

    # A long integrated goal: a second goal meanwhile is rejected; Ctrl-C cancels the first.
    long = procs.start("sftb-optimize", "--mode", "integrated", "--json")
    deadline = time.monotonic() + 60
    first = long.stderr.readline()
    while "searching" not in first:
        assert first and time.monotonic() < deadline, "no progress from sftb-optimize"
        first = long.stderr.readline()
    second = run(procs, "sftb-optimize", "--mode", "controller", "--starts", "1")
    assert second.returncode == 1 and "goal rejected by /sftb/optimizer: it is busy" in (
        second.stderr
    ), second.stderr
    long.send_signal(signal.SIGINT)
    stdout, stderr = long.communicate(timeout=60)
    assert long.returncode == 1, stderr
    assert "Ctrl-C: canceling the goal" in stderr and "goal canceled" in stderr, stderr
    result = json.loads(stdout)
    assert result["status"] == "canceled" and not result["pushed"]
    assert "canceled" in result["message"]

    # The optimizer is free again.
    after = run(procs, "sftb-trial", *SHORT, "--trial-id", "after")
    assert after.returncode == 0 and "trial after (twin): ok" in after.stdout, after.stdout
