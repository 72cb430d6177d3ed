"""Watch the machine's network interfaces for DDS (RTPS) packets while the tests run.

The suite's ROS processes keep discovery on the loopback
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``). :class:`RtpsWatch` proves it: a raw packet
socket (``AF_PACKET``, needs root or ``CAP_NET_RAW``) on every interface counts the UDP
datagrams whose payload starts with the RTPS magic ``b"RTPS"``, split into outgoing and
incoming. Without the privilege the capture is unavailable and :func:`rtps_multicast_joined`
(``/proc/net/igmp``, no privilege needed) is the weaker check left.
"""

from __future__ import annotations

import socket
import struct
import threading
from collections import Counter
from pathlib import Path

ETH_P_ALL = 0x0003
PACKET_OUTGOING = 4
#: The RTPS default multicast group 239.255.0.1 as /proc/net/igmp prints it.
RTPS_MULTICAST_IGMP = "0100FFEF"


def is_rtps_frame(frame: bytes) -> bool:
    """Whether an Ethernet frame carries a UDP datagram with an RTPS message.

    Parameters
    ----------
    frame
        The frame as a packet socket delivers it (Ethernet header first; one 802.1Q tag
        allowed; IPv4 with options, or IPv6 with UDP as the first next header).

    Returns
    -------
    bool
        True when the UDP payload starts with ``b"RTPS"``.
    """
    if len(frame) < 14:
        return False
    offset = 12
    (ethertype,) = struct.unpack_from("!H", frame, offset)
    if ethertype == 0x8100:  # VLAN tag
        offset += 4
        if len(frame) < offset + 2:
            return False
        (ethertype,) = struct.unpack_from("!H", frame, offset)
    offset += 2
    if ethertype == 0x0800 and len(frame) >= offset + 20:
        protocol = frame[offset + 9]
        offset += (frame[offset] & 0x0F) * 4
    elif ethertype == 0x86DD and len(frame) >= offset + 40:
        protocol = frame[offset + 6]
        offset += 40
    else:
        return False
    return protocol == 17 and frame[offset + 8 : offset + 12] == b"RTPS"


def interfaces() -> list[str]:
    """Names of the machine's network interfaces (``/sys/class/net``)."""
    return sorted(p.name for p in Path("/sys/class/net").iterdir())


def rtps_multicast_joined() -> list[str]:
    """Non-loopback interfaces on which some process joined the RTPS multicast group."""
    joined, device = [], None
    for line in Path("/proc/net/igmp").read_text().splitlines()[1:]:
        if not line.startswith("\t"):
            device = line.split()[1]
        elif line.split()[0] == RTPS_MULTICAST_IGMP and device != "lo":
            joined.append(device)
    return joined


class RtpsWatch:
    """Count RTPS datagrams per interface and direction until :meth:`stop`.

    Parameters
    ----------
    names
        Interfaces to watch (default: all of them).

    Raises
    ------
    PermissionError
        If this process may not open packet sockets.
    """

    def __init__(self, names: list[str] | None = None) -> None:
        self.counts: Counter[tuple[str, str]] = Counter()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._sockets = []
        for name in names or interfaces():
            sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
            try:
                sock.bind((name, 0))
            except OSError:  # an interface that is down or vanished: nothing crosses it
                sock.close()
                continue
            sock.settimeout(0.2)
            self._sockets.append((name, sock))
        self._threads = [
            threading.Thread(target=self._run, args=item, daemon=True) for item in self._sockets
        ]
        for thread in self._threads:
            thread.start()

    def _run(self, name: str, sock: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                frame, address = sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            if is_rtps_frame(frame):
                direction = "out" if address[2] == PACKET_OUTGOING else "in"
                with self._lock:
                    self.counts[name, direction] += 1

    def snapshot(self) -> dict[tuple[str, str], int]:
        """The counts so far: (interface, ``"out"``/``"in"``) -> RTPS datagrams."""
        with self._lock:
            return dict(self.counts)

    def left_loopback(self) -> dict[tuple[str, str], int]:
        """RTPS datagrams seen so far on any interface other than ``lo``."""
        return {key: n for key, n in self.snapshot().items() if key[0] != "lo" and n}

    def stop(self) -> None:
        """End the capture threads and close the sockets."""
        self._stop.set()
        for thread in self._threads:
            thread.join()
        for _name, sock in self._sockets:
            sock.close()
