"""The loop's processes on the wire: their DDS traffic stays on the loopback, they join no
RTPS multicast group outside it, open no Fast DDS shared-memory port, and a killed node's
shared-memory segment is removed by the next node that starts (issue 19)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from netwatch import RtpsWatch, rtps_multicast_joined

from sftb_sim.rosutil import SHM_DIR


def test_the_loop_talks_on_loopback_only(procs, loopback_guard) -> None:
    if loopback_guard is None:
        pytest.skip(
            "packet capture needs root or CAP_NET_RAW; the multicast check below still runs"
        )
    on_lo = RtpsWatch(["lo"])
    try:
        procs.start("sftb-twin")
        procs.start("sftb-controller", "--ros-args", "-p", "kp:=7e-8", "-p", "ki:=7e-7")
        deadline = time.monotonic() + 30
        while sum(on_lo.snapshot().values()) < 50:  # discovery and the latched parameters
            assert time.monotonic() < deadline, "no RTPS traffic on lo: is the capture blind?"
            time.sleep(0.1)
    finally:
        on_lo.stop()
    assert on_lo.snapshot().get(("lo", "out"), 0) > 0
    # The guard has watched every other interface since the session began.
    assert loopback_guard.left_loopback() == {}
    assert os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST") == "LOCALHOST"


def test_no_rtps_multicast_group_joined_outside_loopback(procs, ros_node) -> None:
    from conftest import spin_until
    from sensor_msgs.msg import FluidPressure

    procs.start("sftb-twin")
    sub = ros_node.create_subscription(FluidPressure, "/sftb/load_cell", lambda m: None, 10)
    spin_until(ros_node, lambda: sub.get_publisher_count() > 0, what="the twin's load_cell")
    # Fast DDS joins 239.255.0.1 on every interface for discovery unless the range is
    # LOCALHOST; neither the twin nor this test process may have joined it outside lo.
    assert rtps_multicast_joined() == []


def shm_locks_held_by(pid: int) -> set[str]:
    """Names of the ``/dev/shm`` lock files (``*_el``) that process ``pid`` holds (flock),
    from ``/proc/locks`` (pid and inode of every lock)."""
    inodes = set()
    for line in Path("/proc/locks").read_text().splitlines():
        fields = line.split()
        if len(fields) > 5 and fields[1] == "FLOCK" and fields[4] == str(pid):
            inodes.add(int(fields[5].rsplit(":", 1)[1]))
    return {p.name for p in SHM_DIR.glob("fastrtps_*_el") if _inode(p) in inodes}


def _inode(path: Path) -> int | None:
    try:
        return path.stat().st_ino
    except FileNotFoundError:
        return None


def test_no_shared_memory_port_and_a_killed_nodes_segment_is_removed_at_start_up(procs):
    """Shared memory carries nothing: a node opens no Fast DDS shared-memory port (a port
    is what a peer would push samples to, and what a dead process's lock blocks). The one
    segment Fast DDS 2.14 still creates per participant is left by a SIGKILL and removed by
    the next node of the project that starts, once no live process holds its lock."""
    import signal
    import time

    from sftb_sim.rosutil import SHM_LOCK_GRACE_S

    if not Path("/proc/locks").exists() or not SHM_DIR.is_dir():
        pytest.skip("needs Linux /proc/locks and /dev/shm")

    def wait_locks(proc) -> set[str]:
        deadline = time.monotonic() + 30
        while not shm_locks_held_by(proc.pid):
            assert time.monotonic() < deadline, "the node holds no Fast DDS lock file"
            time.sleep(0.1)
        time.sleep(1.0)  # discovery done: any port it would open is open by now
        return shm_locks_held_by(proc.pid)

    first = procs.start("sftb-twin")
    other = procs.start("sftb-controller", "--ros-args", "-p", "kp:=7e-8", "-p", "ki:=7e-7")
    held = wait_locks(first)
    assert not [n for n in held | wait_locks(other) if n.startswith("fastrtps_port")], held
    first.kill()
    first.wait(timeout=10)
    left = [SHM_DIR / n for n in held] + [SHM_DIR / n.removesuffix("_el") for n in held]
    assert all(p.exists() for p in left)  # a SIGKILL leaves them
    time.sleep(SHM_LOCK_GRACE_S)
    second = procs.start("sftb-twin", "--namespace", "/shm_test")
    wait_locks(second)
    assert not [p for p in left if p.exists()], "the dead node's segment is still there"
    assert wait_locks(other) and other.poll() is None  # a live node's files are kept
    second.send_signal(signal.SIGINT)
