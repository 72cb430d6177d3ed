"""No DDS packet leaves the loopback (issue 6, security stance).

The session-wide guard (``conftest.loopback_guard``) captures every non-loopback interface
for the whole test run and fails the session if one RTPS datagram crosses one. These tests
show the capture works (it sees the loop's traffic on ``lo``), that the loop's processes
join no RTPS multicast group outside the loopback, and that the frame parser recognises
RTPS in the frame shapes it meets.
"""

from __future__ import annotations

import os
import struct
import time
from pathlib import Path

import pytest
from netwatch import RtpsWatch, is_rtps_frame, rtps_multicast_joined

from sftb_sim.rosutil import apply_network_defaults

ETH = b"\x00" * 12


def udp(payload: bytes) -> bytes:
    return struct.pack("!HHHH", 7410, 7411, 8 + len(payload), 0) + payload


def ipv4(body: bytes, protocol: int = 17, options: bytes = b"") -> bytes:
    ihl = 5 + len(options) // 4
    return bytes([0x40 | ihl]) + b"\x00" * 8 + bytes([protocol]) + b"\x00" * 10 + options + body


def ipv6(body: bytes, next_header: int = 17) -> bytes:
    return b"\x60" + b"\x00" * 5 + bytes([next_header]) + b"\x00" * 33 + body


RTPS = b"RTPS\x02\x04\x01\x0f" + b"\x00" * 12


@pytest.mark.parametrize(
    ("frame", "expected"),
    [
        (ETH + b"\x08\x00" + ipv4(udp(RTPS)), True),
        (ETH + b"\x08\x00" + ipv4(udp(RTPS), options=b"\x01\x01\x01\x00"), True),
        (ETH + b"\x86\xdd" + ipv6(udp(RTPS)), True),
        (ETH + b"\x81\x00\x00\x01" + b"\x08\x00" + ipv4(udp(RTPS)), True),
        (ETH + b"\x08\x00" + ipv4(udp(b"DNS?" + RTPS)), False),
        (ETH + b"\x08\x00" + ipv4(udp(RTPS), protocol=6), False),  # TCP
        (ETH + b"\x08\x06" + b"\x00" * 28, False),  # ARP
        (ETH + b"\x08\x00", False),  # cut short
        (b"", False),
    ],
)
def test_rtps_frames_are_recognised(frame: bytes, expected: bool) -> None:
    assert is_rtps_frame(frame) is expected


def test_processes_default_to_loopback_discovery_and_the_projects_profiles() -> None:
    env: dict[str, str] = {}
    apply_network_defaults(env)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    profiles = Path(env["FASTRTPS_DEFAULT_PROFILES_FILE"])
    assert "<heartbeatPeriod>" in profiles.read_text()  # installed with the package
    configured = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "FASTRTPS_DEFAULT_PROFILES_FILE": "x"}
    apply_network_defaults(configured)  # a lab's explicit choices are kept
    assert configured["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert configured["FASTRTPS_DEFAULT_PROFILES_FILE"] == "x"


@pytest.mark.ros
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


@pytest.mark.ros
def test_no_rtps_multicast_group_joined_outside_loopback(procs, ros_node) -> None:
    from conftest import spin_until
    from sensor_msgs.msg import FluidPressure

    procs.start("sftb-twin")
    sub = ros_node.create_subscription(FluidPressure, "/sftb/load_cell", lambda m: None, 10)
    spin_until(ros_node, lambda: sub.get_publisher_count() > 0, what="the twin's load_cell")
    # Fast DDS joins 239.255.0.1 on every interface for discovery unless the range is
    # LOCALHOST; neither the twin nor this test process may have joined it outside lo.
    assert rtps_multicast_joined() == []
