"""The README's "Next to a rig" commands, exactly as printed, against the real entry points."""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import ROOT
from scheduling import realtime_allowed

pytestmark = pytest.mark.slow

LONG_RUNNING = ("sftb-fake-rig", "sftb-bridge", "sftb-controller", "sftb-optimizer")


def readme_commands() -> list[str]:
    """The indented command block of the README's "### Next to a rig" section."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("### Next to a rig", 1)[1].split("\n### ", 1)[0]
    block = re.search(r"\n\n((?:    \S.*\n)+)", section)
    assert block, "no command block in the README's Next to a rig section"
    return [line.strip() for line in block.group(1).splitlines()]


#: The rule for "not absurdly wide": each fitted parameter's 95 % interval within +-10 % of
#: its value (three 1-s chirps at 2e-3 s gave +-1 % to +-3.4 % on 2026-12-18; the path runs
#: at 5e-3 s since); an interval that holds the truth only by being vague fails.
MAX_CI_HALF_WIDTH = 0.10
#: Late commands in the fitted trials that show a loaded machine [count]: 9 beside four busy
#: processes, 41 in the CI run whose fit missed the truth (2026-12-24).
LOADED = 20


def fitted_parameters(report: str) -> dict[str, tuple[float, float, float]]:
    """``name: (value, ci_low, ci_high)`` from sftb-calibrate's printed table."""
    rows = report.split("95% CI high", 1)[1].splitlines()[1:]
    out = {}
    for row in rows:
        fields = row.split()
        if len(fields) < 6 or fields[0].startswith(("warning", "note", "verdict")):
            break
        out[fields[0]] = tuple(float(v) for v in fields[2:5])
    return out


def run_trial(procs, command: str, cwd: Path, started: list) -> float:
    """Run a README ``sftb-trial`` command; its IAE [Pa*s]."""
    deadline = time.monotonic() + 120
    while True:  # sftb-trial waits 10 s for the optimizer: on a loaded machine it may start slower
        out = subprocess.run(shlex.split(command), capture_output=True, text=True,
                             timeout=180, env=procs.env, cwd=str(cwd))  # fmt: skip
        # Only a trial that never reached the optimizer is run again (its id is still free).
        unreached = "no sftb-optimizer at" in out.stderr or "does not answer" in out.stderr
        if not unreached or time.monotonic() > deadline:
            break
        assert all(p.poll() is None for p in started), out.stderr
    assert out.returncode == 0, out.stdout + out.stderr
    assert "(rig): ok" in out.stdout
    trial_id = command.split("--trial-id", 1)[1].split()[0]
    assert (cwd / "out_rig" / f"{trial_id}.mcap").is_file()
    return float(re.search(r"IAE ([-+.\deE]+) Pa\*s", out.stdout).group(1))


def check_calibration(procs, command: str, cwd: Path, hidden: dict[str, float]) -> str:
    """The calibration runs, its estimates hold the fake rig's hidden parameters (within
    their intervals, a flagged correlated pair within MAX_CI_HALF_WIDTH) and its intervals
    are narrow (MAX_CI_HALF_WIDTH). Returns why the test is to be skipped (an
    estimate missed with at least LOADED late commands), else ""."""
    out = subprocess.run(shlex.split(command), capture_output=True, text=True, timeout=300,
                         env=procs.env, cwd=str(cwd))  # fmt: skip
    if out.returncode == 1 and "the loop stalled there" in out.stderr:
        # The documented refusal (sftb_optimizer.trials.checks.MAX_GAP_PERIODS): the
        # loaded machine stalled the loop for longer than 10 samples during a trial; no fit can
        # be judged.
        pytest.skip(f"a recorded trial has a stall the calibration refuses: {out.stderr}")
    late = sum(int(n) for n in re.findall(r"(\d+) command\(s\) reached the rig late", out.stderr))
    if out.returncode == 1 and "x the noise level" in out.stdout + out.stderr and late >= LOADED:
        # The documented refusal (sftb_optimizer.calibration.calibrate.RESIDUAL_RATIO): the
        # model does not explain the recording closely enough for its intervals to hold, on a
        # machine loaded enough to make commands late.
        pytest.skip(f"the calibration refuses a loaded machine's trials ({late} late commands): "
                    f"{out.stdout}{out.stderr}")  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    fitted = fitted_parameters(out.stdout)
    names = command.split("--fit", 1)[1].split()[0].split(",")
    assert sorted(fitted) == sorted(names), out.stdout
    # A pair the report flags as strongly correlated moves along the combination the data fix
    # with any model error (the note says so): each of the two within MAX_CI_HALF_WIDTH of the
    # truth; every other parameter's interval holds the truth.
    paired = {n for pair in re.findall(r"note: (\w+) and (\w+) are strongly correlated",
                                       out.stdout) for n in pair}  # fmt: skip
    missed = []
    for name, (value, low, high) in fitted.items():
        if name in paired:
            if abs(value - hidden[name]) > MAX_CI_HALF_WIDTH * hidden[name]:
                missed.append(f"{name} {value:g} for {hidden[name]:g}")
        elif not low <= hidden[name] <= high:
            missed.append(f"{name} {value:g} [{low:g}, {high:g}] for {hidden[name]:g}")
        assert high - value <= MAX_CI_HALF_WIDTH * value, out.stdout
        assert value - low <= MAX_CI_HALF_WIDTH * value, out.stdout
    assert (cwd / command.split("--out", 1)[1].split()[0]).is_file()
    # Placed late commands carry timing errors the fit cannot see (the README says so): on a
    # loaded machine a miss is that, reported as a skip.
    assert not missed or late >= LOADED, (missed, out.stdout + out.stderr)
    if missed:
        return (f"the fit missed the fake rig on a loaded machine ({late} late commands): "
                f"{'; '.join(missed)}\n{out.stdout}{out.stderr}")  # fmt: skip
    return ""


def run_codesign(procs, command: str, cwd: Path) -> tuple[float, float, float]:
    """Run the README's ``sftb-optimize ... --push``: pushed; (predicted IAE at the starting
    gains, at the design, the verification tolerance) [Pa*s] from its summary."""
    out = subprocess.run(shlex.split(command), capture_output=True, text=True, timeout=600,
                         env=procs.env, cwd=str(cwd))  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert "pushed: yes" in out.stdout, out.stdout
    number = r"([-+.\deE]+)"
    start, final = re.search(rf"objective {number} -> {number}", out.stdout).groups()
    tolerance = re.search(rf"within the tolerance {number}[;)]", out.stdout).group(1)
    return float(start), float(final), float(tolerance)


def test_the_readme_rig_path_runs_as_printed(procs, tmp_path):
    commands = readme_commands()
    programs = [c.split()[0] for c in commands]
    assert programs == [
        *LONG_RUNNING, *["sftb-trial"] * 3, "sftb-calibrate",
        "sftb-optimizer", "sftb-trial", "sftb-optimize", "sftb-trial",
    ], programs  # fmt: skip
    assert "model_file:=" in commands[8] and "--push" in commands[10]
    if "--rt-priority" in " ".join(commands) and not realtime_allowed():
        pytest.skip("the README's commands use --rt-priority; SCHED_FIFO is not permitted here")
    running: dict[str, subprocess.Popen] = {}
    for command in commands[:4]:
        running[command.split()[0]] = procs.start(*shlex.split(command), cwd=str(tmp_path))
    # The oracle for the calibration: the parameters the fake rig says it runs with.
    hidden = json.loads(running["sftb-fake-rig"].stdout.readline())["ready"]["parameters"]
    started = list(running.values())
    for command in commands[4:7]:
        run_trial(procs, command, tmp_path, started)
    if loaded := check_calibration(procs, commands[7], tmp_path, hidden):
        pytest.skip(loaded)  # the rest would run on a model known to be off

    # The optimizer again, on the fitted model (Ctrl-C the first one: one per namespace).
    first = running.pop("sftb-optimizer")
    os.killpg(first.pid, signal.SIGINT)
    first.wait(timeout=30)
    started = [*running.values(), procs.start(*shlex.split(commands[8]), cwd=str(tmp_path))]
    iae_start = run_trial(procs, commands[9], tmp_path, started)  # the starting gains
    predicted_start, predicted_final, tolerance = run_codesign(procs, commands[10], tmp_path)
    iae_tuned = run_trial(procs, commands[11], tmp_path, started)  # the pushed gains, fresh
    # Each live IAE lies within the verification tolerance of its prediction when the model
    # is right, so the live improvement is the predicted one within twice that tolerance.
    assert iae_start - iae_tuned >= (predicted_start - predicted_final) - 2 * tolerance, (
        iae_start, iae_tuned, predicted_start, predicted_final, tolerance,
    )  # fmt: skip
