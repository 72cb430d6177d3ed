"""The README's "Next to a rig" commands, exactly as printed, against the real entry points."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import time

import pytest
from conftest import ROOT

pytestmark = [pytest.mark.ros, pytest.mark.slow]

LONG_RUNNING = ("sftb-fake-rig", "sftb-bridge", "sftb-controller", "sftb-optimizer")


def readme_commands() -> list[str]:
    """The indented command block of the README's "### Next to a rig" section."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("### Next to a rig", 1)[1].split("\n### ", 1)[0]
    block = re.search(r"\n\n((?:    \S.*\n)+)", section)
    assert block, "no command block in the README's Next to a rig section"
    return [line.strip() for line in block.group(1).splitlines()]


def realtime_allowed() -> bool:
    try:
        param = os.sched_getparam(0)
        policy = os.sched_getscheduler(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, policy, param)
        return True
    except PermissionError:
        return False


#: The rule for "not absurdly wide": each fitted parameter's 95 % interval within +-10 % of
#: its value (three 1-s chirps at 2e-3 s gave +-1 % to +-3.4 % on 2026-12-18); an interval that
#: holds the truth only by being vague fails.
MAX_CI_HALF_WIDTH = 0.10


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


def test_the_readme_rig_path_runs_as_printed(procs, tmp_path):
    commands = readme_commands()
    assert [c.split()[0] for c in commands[:4]] == list(LONG_RUNNING)
    trials, calibration = commands[4:7], commands[7]
    assert len(commands) == 8 and all(c.startswith("sftb-trial ") for c in trials)
    assert calibration.startswith("sftb-calibrate ")
    if "--rt-priority" in " ".join(commands) and not realtime_allowed():
        pytest.skip("the README's commands use --rt-priority; SCHED_FIFO is not permitted here")
    started = [procs.start(*shlex.split(c), cwd=str(tmp_path)) for c in commands[:4]]
    # The oracle for the calibration: the parameters the fake rig says it runs with.
    hidden = json.loads(started[0].stdout.readline())["ready"]["parameters"]
    deadline = time.monotonic() + 120
    for command in trials:
        # sftb-trial waits 10 s for the optimizer: on a loaded machine it may start slower.
        while True:
            out = subprocess.run(shlex.split(command), capture_output=True, text=True,
                                 timeout=180, env=procs.env, cwd=str(tmp_path))  # fmt: skip
            if out.returncode != 2 or time.monotonic() > deadline:
                break
            assert all(p.poll() is None for p in started), out.stderr
        assert out.returncode == 0, out.stdout + out.stderr
        assert "(rig): ok" in out.stdout
        trial_id = command.split("--trial-id", 1)[1].split()[0]
        assert (tmp_path / "out_rig" / f"{trial_id}.mcap").is_file()

    # Calibration from those recordings: the fake rig's hidden parameters lie within the
    # reported 95 % intervals, and the intervals are narrow (MAX_CI_HALF_WIDTH).
    out = subprocess.run(shlex.split(calibration), capture_output=True, text=True, timeout=300,
                         env=procs.env, cwd=str(tmp_path))  # fmt: skip
    if out.returncode == 1 and "the loop stalled there" in out.stderr:
        # The documented refusal (sftb_optimizer.calibrate.MAX_GAP_PERIODS): the loaded machine
        # stalled the loop for longer than 10 samples during a trial; no fit can be judged.
        pytest.skip(f"a recorded trial has a stall the calibration refuses: {out.stderr}")
    assert out.returncode == 0, out.stdout + out.stderr
    fitted = fitted_parameters(out.stdout)
    names = calibration.split("--fit", 1)[1].split()[0].split(",")
    assert sorted(fitted) == sorted(names), out.stdout
    for name, (value, low, high) in fitted.items():
        assert low <= hidden[name] <= high, f"{name}: {hidden[name]} not in [{low}, {high}]"
        assert high - value <= MAX_CI_HALF_WIDTH * value, out.stdout
        assert value - low <= MAX_CI_HALF_WIDTH * value, out.stdout
    assert (tmp_path / calibration.split("--out", 1)[1].split()[0]).is_file()
