"""Hand-made CDR bytes of the loop's messages and the chunk index of an MCAP file."""

from __future__ import annotations

import struct
from pathlib import Path

from mcap.reader import make_reader

FLUID = "sensor_msgs/msg/FluidPressure"


CLOCK = "rosgraph_msgs/msg/Clock"


def fluid_cdr(stamp_ns: int, value: float) -> bytes:
    """CDR of a sensor_msgs/FluidPressure with frame_id "load_cell" (little endian)."""
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    frame = b"load_cell\x00"
    body = struct.pack("<iII", sec, nsec, len(frame)) + frame
    body += b"\x00" * (-(len(body)) % 8)  # float64 alignment (relative to the body)
    return b"\x00\x01\x00\x00" + body + struct.pack("<dd", value, 4.0)


def clock_cdr(stamp_ns: int) -> bytes:
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return b"\x00\x01\x00\x00" + struct.pack("<iI", sec, nsec)


def chunk_indexes(path: Path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes
