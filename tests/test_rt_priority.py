"""``--rt-priority``: the twin and controller can run under SCHED_FIFO, or say why not."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
from conftest import spin_until

from sftb_sim import rosutil


@pytest.mark.parametrize("priority", [0, -1, 100])
def test_priority_outside_1_to_99_is_refused(priority: int) -> None:
    with pytest.raises(ValueError, match=r"priority must be in 1\.\.99"):
        rosutil.set_realtime_priority(priority)


def test_missing_privilege_says_how_to_grant_it(monkeypatch) -> None:
    def refuse(*args) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(rosutil.os, "sched_setscheduler", refuse)
    with pytest.raises(PermissionError, match="CAP_SYS_NICE"):
        rosutil.set_realtime_priority(10)


@pytest.mark.parametrize("node", ["sftb-twin", "sftb-controller", "sftb-bridge"])
def test_bad_priority_stops_the_node_with_the_reason(ros_env, node: str) -> None:
    run = subprocess.run(
        [node, "--rt-priority", "100"], env=ros_env, capture_output=True, text=True, timeout=60
    )
    assert run.returncode != 0
    assert f"{node}: --rt-priority 100: SCHED_FIFO priority must be in 1..99" in run.stderr


@pytest.mark.ros
@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root or CAP_SYS_NICE")
def test_twin_and_its_dds_threads_run_under_sched_fifo(procs, ros_node) -> None:
    from sensor_msgs.msg import FluidPressure

    twin = procs.start("sftb-twin", "--rt-priority", "5")
    sub = ros_node.create_subscription(FluidPressure, "/sftb/load_cell", lambda m: None, 10)
    spin_until(ros_node, lambda: sub.get_publisher_count() > 0, what="the twin's load_cell")
    threads = [int(t.name) for t in Path(f"/proc/{twin.pid}/task").iterdir()]
    assert len(threads) > 3  # the interpreter plus Fast DDS's receive/event threads
    for tid in threads:
        assert os.sched_getscheduler(tid) == os.SCHED_FIFO
        assert os.sched_getparam(tid).sched_priority == 5
