"""A node started with --rt-priority runs its loop and its DDS threads under SCHED_FIFO."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from conftest import spin_until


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
