"""Every applied or rejected gain change is logged with its source and reason (issue 6)."""

from __future__ import annotations

import getpass
import os
import signal
import socket
import subprocess

import pytest

from sftb_optimizer.ros.live import LoopClient

pytestmark = pytest.mark.sim_time


def test_verdicts_are_logged_with_the_clients_declared_source(procs, ros_node, ros_env) -> None:
    controller = procs.start("sftb-controller", "--ros-args", "-p", "kp:=1e-7", "-p", "ki:=1e-6")
    gains = ["sftb-gains", "--timeout", "30", "set"]
    ok = subprocess.run([*gains, "--kp", "2e-7", "--ki", "2e-6"], env=ros_env, text=True,
                        capture_output=True, timeout=60)  # fmt: skip
    assert ok.returncode == 0, ok.stderr
    bad = subprocess.run([*gains, "--kp", "3e-7", "--ki=-1e-6"], env=ros_env, text=True,
                         capture_output=True, timeout=60)  # fmt: skip
    assert bad.returncode == 1 and "rejected" in bad.stdout
    client = LoopClient(ros_node)
    assert client.set_parameters("/sftb/controller", {"kp": 4e-7, "ki": 4e-6})[0]
    assert client.set_gains(5e-7, 5e-6, source="a lab script")[0]
    os.killpg(controller.pid, signal.SIGINT)
    log = controller.communicate(timeout=30)[1]
    lines = [line for line in log.splitlines() if "parameter change" in line]
    assert len(lines) == 4, log
    cli = f"from 'sftb-gains ({getpass.getuser()}@{socket.gethostname()}, pid "
    assert "kp=2e-07, ki=2e-06 " + cli in lines[0]
    assert lines[0].endswith(
        ": applied: envelope only: no model known, stability and margins not checked"
    )
    assert cli in lines[1] and "rejected: ki" in lines[1]
    assert "from an unnamed parameter client: applied" in lines[2]
    assert "kp=5e-07, ki=5e-06 from 'a lab script': applied" in lines[3]
