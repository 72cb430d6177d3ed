"""The README's "Next to a rig" commands, exactly as printed, against the real entry points."""

from __future__ import annotations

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


def test_the_readme_rig_path_runs_as_printed(procs, tmp_path):
    commands = readme_commands()
    assert [c.split()[0] for c in commands[:4]] == list(LONG_RUNNING)
    trials = commands[4:]
    assert len(trials) == 3 and all(c.startswith("sftb-trial ") for c in trials)
    if "--rt-priority" in " ".join(commands) and not realtime_allowed():
        pytest.skip("the README's commands use --rt-priority; SCHED_FIFO is not permitted here")
    started = [procs.start(*shlex.split(c), cwd=str(tmp_path)) for c in commands[:4]]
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
