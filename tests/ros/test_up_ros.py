"""``sftb-up`` (issue 14, item 6): a loop's nodes from one terminal, ready when they have met,
all stopped on Ctrl-C; a node that cannot start is reported with its log, and nothing is left
running."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time

import pytest

pytestmark = pytest.mark.sim_time


def pids_started(text: str) -> dict[str, int]:
    return {m[1]: int(m[2]) for m in re.finditer(r"started (\S+): .* \(pid (\d+), log", text)}


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is not running
        return f.read().split(") ", 1)[1][0] != "Z"


def test_up_starts_the_twin_loop_ready_for_a_trial_and_ctrl_c_stops_it(procs, tmp_path):
    out = tmp_path / "out"
    up = procs.start("sftb-up", "twin", "--out", str(out))
    lines = []
    deadline = time.monotonic() + 90
    while not any("ready after" in s for s in lines):
        assert time.monotonic() < deadline, "".join(lines)
        line = up.stdout.readline()
        assert line, up.stderr.read()
        lines.append(line)
    pids = pids_started("".join(lines))
    assert set(pids) == {"twin", "controller", "optimizer"}
    for name in pids:
        assert (out / "logs" / f"{name}.log").is_file()
    # Ready means a trial runs at once.
    trial = subprocess.run(["sftb-trial", "--duration", "0.1"], capture_output=True, text=True,
                           timeout=120, env=procs.env)  # fmt: skip
    assert trial.returncode == 0, trial.stdout + trial.stderr
    assert str(out) in trial.stdout
    os.killpg(up.pid, signal.SIGINT)  # Ctrl-C in its terminal
    assert up.wait(timeout=30) == 0
    assert not [name for name, pid in pids.items() if alive(pid)]
    assert "stopping them all" in up.stderr.read()


def test_up_reports_a_node_that_cannot_start_and_leaves_nothing_running(procs, tmp_path):
    # Gains outside the controller's gain envelope: the controller exits at start.
    up = procs.start("sftb-up", "twin", "--out", str(tmp_path), "--kp", "1", "--ki", "1")
    assert up.wait(timeout=90) == 1
    out, err = up.stdout.read(), up.stderr.read()
    assert "the loop did not come up" in err and "sftb-controller" in err
    assert "outside the gain envelope" in err  # the end of its log
    assert not [name for name, pid in pids_started(out).items() if alive(pid)]
