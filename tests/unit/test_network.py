"""No DDS packet leaves the loopback (issue 6, security stance): the pieces without ROS.

The session-wide guard (``conftest.loopback_guard``) captures every non-loopback interface
for the whole test run and fails the session if one RTPS datagram crosses one. Here: the
frame parser recognises RTPS in the frame shapes it meets, and processes default to loopback
discovery with the project's profiles; the loop's processes on the wire are in
``tests/ros/test_network_ros.py``.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import pytest
from netwatch import is_rtps_frame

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
    text = profiles.read_text()  # installed with the package
    assert "<heartbeatPeriod>" in text
    # User data on UDPv4 127.0.0.1 only (no shared-memory locator announced).
    assert re.search(r"<defaultUnicastLocatorList>\s*<locator>\s*<udpv4>\s*"
                     r"<address>127\.0\.0\.1</address>", text)  # fmt: skip
    configured = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "FASTRTPS_DEFAULT_PROFILES_FILE": "x"}
    apply_network_defaults(configured)  # a lab's explicit choices are kept
    assert configured["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert configured["FASTRTPS_DEFAULT_PROFILES_FILE"] == "x"
