"""A fake streaming DAQ box on UDP, for the bridge tests (not part of the product).

Run as a process: it streams load-cell samples of the product's stand-in rig physics
(:class:`sftb_sim.fake_rig.RigPhysics` at Table 1, not the twin) to the bridge every
``--period`` seconds in the bridge's sample datagram format, mixes in
a garbage datagram after every ``--garbage-every`` samples, and applies every command
datagram it receives to the plant (the plant advances one period).  It packs and unpacks
datagrams with :mod:`struct` from the documented format (``sftb_sim.bridge.daq``), not
with the bridge's code.

stdout: one JSON object per line, ``{"ready": port}`` once, then ``{"sample": seq,
"raw": value}`` per valid sample, ``{"garbage": kind}`` per garbage datagram,
``{"command": raw, "seq": n, "flags": f, "t": s}`` per command datagram received, ``t``
its arrival on the system-wide ``time.monotonic()`` clock [s] (``"bad": true`` when its
magic or length is wrong).  stdin: the lines ``silent`` (stop sending
samples) and ``resume``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import select
import socket
import struct
import sys
import threading
import time

SAMPLE = struct.Struct("<4sId")  # magic b"SFS1", uint32 sequence, float64 raw
COMMAND = struct.Struct("<4sIId")  # magic b"SFC1", uint32 sequence, uint32 flags, float64 raw
GARBAGE_KINDS = ("bad_magic", "bad_length", "non_finite", "out_of_range", "duplicate", "foreign")
#: Raw value of the out-of-range garbage (the tests' p_max is far below it) [raw units].
OUT_OF_RANGE_RAW = 1.0e9
#: Raw value of the duplicate garbage: never a plausible sample [raw units].
DUPLICATE_RAW = 4321.0


def emit(record: dict) -> None:
    print(json.dumps(record), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--host", default="127.0.0.1", help="loopback address of both ends")
    parser.add_argument("--port", type=int, required=True, help="where commands arrive")
    parser.add_argument("--bridge-port", type=int, required=True, help="where samples go")
    parser.add_argument("--foreign-host", default="127.0.0.2", help="source of foreign garbage")
    parser.add_argument("--period", type=float, default=0.002, help="sample period [s]")
    parser.add_argument("--garbage-every", type=int, default=4)
    parser.add_argument("--pressure-gain", type=float, default=1.0, help="bridge's Pa per raw")
    parser.add_argument("--pressure-offset", type=float, default=0.0, help="bridge's offset [Pa]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--start-silent", action="store_true", help="send no samples until stdin says resume"
    )
    args = parser.parse_args()

    from sftb_sim.fake_rig import RigPhysics
    from sftb_sim.plant import PlantParameters

    plant = RigPhysics(PlantParameters(), args.period, seed=args.seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((args.host, args.port))
    foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    foreign.bind((args.foreign_host, 0))
    bridge = (args.host, args.bridge_port)
    silent = threading.Event()
    if args.start_silent:
        silent.set()

    def control() -> None:
        for line in sys.stdin:
            if line.strip() == "silent":
                silent.set()
            elif line.strip() == "resume":
                silent.clear()

    threading.Thread(target=control, daemon=True).start()
    kinds = itertools.cycle(GARBAGE_KINDS)
    seq = 0
    sent = 0
    emit({"ready": args.port})
    next_s = time.monotonic()
    try:
        while True:
            wait_s = max(0.0, next_s - time.monotonic())
            if select.select([sock], [], [], wait_s)[0]:
                data, _ = sock.recvfrom(2048)
                arrived_s = time.monotonic()
                if len(data) == COMMAND.size and data[:4] == b"SFC1":
                    _, cseq, flags, raw = COMMAND.unpack(data)
                    emit({"command": raw, "seq": cseq, "flags": flags, "t": arrived_s})
                    if math.isfinite(raw):
                        plant.step(raw)
                else:
                    emit({"command": None, "bad": True})
                continue
            next_s += args.period
            if silent.is_set():
                continue
            seq += 1
            raw = (plant.sensed_pa() - args.pressure_offset) / args.pressure_gain
            sock.sendto(SAMPLE.pack(b"SFS1", seq, raw), bridge)
            emit({"sample": seq, "raw": raw})
            sent += 1
            if args.garbage_every and sent % args.garbage_every == 0:
                kind = next(kinds)
                if kind == "bad_magic":
                    sock.sendto(SAMPLE.pack(b"XXXX", seq + 1, 0.5), bridge)
                elif kind == "bad_length":
                    sock.sendto(SAMPLE.pack(b"SFS1", seq + 1, 0.5)[:-1], bridge)
                elif kind == "non_finite":
                    seq += 1
                    sock.sendto(SAMPLE.pack(b"SFS1", seq, math.nan), bridge)
                elif kind == "out_of_range":
                    seq += 1
                    sock.sendto(SAMPLE.pack(b"SFS1", seq, OUT_OF_RANGE_RAW), bridge)
                elif kind == "duplicate":
                    sock.sendto(SAMPLE.pack(b"SFS1", seq, DUPLICATE_RAW), bridge)
                else:
                    foreign.sendto(SAMPLE.pack(b"SFS1", seq + 1, 0.5), bridge)
                emit({"garbage": kind})
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
        foreign.close()


if __name__ == "__main__":
    main()
