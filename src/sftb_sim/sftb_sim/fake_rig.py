"""``sftb-fake-rig``: a stand-in SFTB rig on the wall clock, for tests, the README and demos.

Not the twin: its physics is a plain, separate integration of the three-mass mechanism and
the capacitive load cell (thesis Eq. 8-13, written out again here, discretised exactly with
:func:`scipy.linalg.expm` on a balanced matrix), with its own parameters
(:data:`FAKE_RIG_DEFAULTS`: deliberately not Table 1), Gaussian sensor noise and an I/O
delay.  It behaves like a DAQ box with a hardware sample clock: every ``period`` it sends the
sensed pressure, and the actuator holds the latest command that arrived at least
``io_delay`` before the sample instant (commands answering sample ``k`` thus act from sample
``k + 1`` on: the deployed loop's one sample of delay). Arrival is when the datagram or frame
reached the rig (the kernel's receive stamp, the bus's timestamp), as a DAQ latches it, not
when the rig's thread got to read it: a late thread does not make a command late.  A late
process does not burst: the plant advances over the missed periods and their samples are
skipped (the sequence number jumps, the bridge counts them as lost).  The actuator saturates at
:data:`sftb_sim.contracts.ACTUATOR_LIMITS_V`.

Transports: the bridge's UDP datagrams (:mod:`sftb_sim.bridge.daq`, packed here with
:mod:`struct` from the documented format), as the ``sftb-fake-rig`` process; and CAN frames
on a python-can bus (:class:`CanTransport`, in-process: python-can's ``virtual`` bus links
buses of one process only).

stdout (process): one JSON line ``{"ready": {"port": P, "bridge_port": B, "parameters":
{...}}}`` once, then nothing unless ``--verbose``.  Exit 0 on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import select
import signal
import socket
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from sftb_sim.contracts import ACTUATOR_LIMITS_V, SAFE_COMMAND_V
from sftb_sim.plant import ParameterError, PlantParameters, load_params_file
from sftb_sim.rosutil import add_rt_priority_argument, apply_rt_priority

__all__ = [
    "FAKE_RIG_DEFAULTS",
    "CanLayout",
    "CanTransport",
    "FakeRig",
    "RigPhysics",
    "UdpTransport",
    "main",
]

#: The fake rig's hidden parameters: Table 1 with deliberate differences (a rig is never its
#: nominal design): sensor gain +10 %, lever damper b1 +15 %, spring k12 -10 %, noise 4 Pa^2.
FAKE_RIG_DEFAULTS = PlantParameters(sensor_gain=1.1, b1=115.0, k12=15760.8, noise_variance=4.0)

_SAMPLE = struct.Struct("<4sId")  # b"SFS1", uint32 sequence, float64 raw
#: Linux's SO_TIMESTAMPNS (asm-generic/socket.h; the socket module does not name it): the
#: kernel stamps each datagram's arrival (CLOCK_REALTIME, a struct timespec).
_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@qq")  # tv_sec, tv_nsec


def _monotonic_of(wall_s: float) -> float:
    """A wall-clock time [s, ``time.time``] on the ``time.monotonic`` clock, never later
    than now."""
    now_s = time.monotonic()
    return min(now_s, now_s - (time.time() - wall_s))


def _arrival_s(ancillary: list[tuple[int, int, bytes]]) -> float:
    """A datagram's kernel receive stamp on the ``time.monotonic`` clock [s] (now without
    one)."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return _monotonic_of(sec + nsec * 1e-9)
    return time.monotonic()


_COMMAND = struct.Struct("<4sIId")  # b"SFC1", uint32 sequence, uint32 flags, float64 raw


class RigPhysics:
    """The SFTB mechanism and load cell, sampled exactly at ``period_s`` (zero-order hold).

    State ``[x1, x2, x3, v1, v2, v3, q]``: displacements [m] and velocities [m/s] of lever,
    stamp and load cell, and the load cell's high-pass state ``q`` [Pa] (``H(s) = K s/(s+p)``
    as ``y = K (P - q)``, ``q' = p (P - q)``, ``P = kc x3 / cs`` the pressure on the sample).
    Input: cam displacement command [V] (1 V = 1 m), force ``k0 u`` on the lever.

    Parameters
    ----------
    params : PlantParameters
        Mechanical and sensor parameters (only used as a validated container).
    period_s : float
        Sample period [s].
    seed : int
        Seed of the sensor noise.
    """

    def __init__(self, params: PlantParameters, period_s: float, seed: int = 0) -> None:
        p = params
        a = np.zeros((7, 7))
        a[0, 3] = a[1, 4] = a[2, 5] = 1.0
        # m1 x1'' = k0 (u - x1) - k12 (x1 - x2) - b1 v1
        a[3, 0], a[3, 1], a[3, 3] = -(p.k0 + p.k12) / p.m1, p.k12 / p.m1, -p.b1 / p.m1
        # m2 x2'' = k12 (x1 - x2) - ks x2 - kt (x2 - x3) - b2 v2 - bt (v2 - v3)
        a[4, 0], a[4, 1], a[4, 2] = p.k12 / p.m2, -(p.k12 + p.ks + p.kt) / p.m2, p.kt / p.m2
        a[4, 4], a[4, 5] = -(p.b2 + p.bt) / p.m2, p.bt / p.m2
        # m3 x3'' = kt (x2 - x3) - kc x3 - bt (v3 - v2)
        a[5, 1], a[5, 2], a[5, 4], a[5, 5] = (
            p.kt / p.m3, -(p.kt + p.kc) / p.m3, p.bt / p.m3, -p.bt / p.m3,
        )  # fmt: skip
        pressure = np.zeros(7)
        pressure[2] = p.kc / p.cs
        a[6] = p.sensor_pole * pressure
        a[6, 6] = -p.sensor_pole
        b = np.zeros(7)
        b[3] = p.k0 / p.m1
        # Exact ZOH: expm of [[A, B], [0, 0]] T. The states differ by ten orders of magnitude
        # (x1 ~ 1e-3 m, x3 ~ 1e-11 m per volt): balance first, undo after.
        big = np.zeros((8, 8))
        big[:7, :7], big[:7, 7] = a * period_s, b * period_s
        balanced, (scale, _) = scipy.linalg.matrix_balance(big, permute=False, separate=True)
        phi = scipy.linalg.expm(balanced)
        phi = scale[:, None] * phi / scale[None, :]
        self.ad, self.bd = phi[:7, :7], phi[:7, 7]
        self.pressure_row = pressure
        self.sense_row = p.sensor_gain * pressure
        self.sense_row[6] = -p.sensor_gain
        self.noise_sd = math.sqrt(p.noise_variance)
        self.period_s = float(period_s)
        self.x = np.zeros(7)
        self.rng = np.random.default_rng(seed)

    def step(self, command_v: float) -> None:
        """Advance one period with ``command_v`` [V] held (clipped to the actuator's range)."""
        u = min(max(float(command_v), ACTUATOR_LIMITS_V[0]), ACTUATOR_LIMITS_V[1])
        self.x = self.ad @ self.x + self.bd * u

    def pressure_pa(self) -> float:
        """Pressure on the sample now [Pa]."""
        return float(self.pressure_row @ self.x)

    def sensed_pa(self) -> float:
        """The load cell's reading now, with noise [Pa]."""
        return float(self.sense_row @ self.x) + self.noise_sd * float(self.rng.standard_normal())


class UdpTransport:
    """The bridge's UDP datagrams (see :mod:`sftb_sim.bridge.daq`), on loopback.

    Parameters
    ----------
    host : str
        Address of both ends.
    port : int
        Where commands arrive (0: a free port, see :attr:`port`).
    bridge_port : int
        Where samples go.
    pressure_gain, pressure_offset : float
        The bridge's calibration: it computes ``Pa = raw * gain + offset`` [Pa/raw, Pa].
    command_gain, command_offset : float
        The bridge's command calibration: ``raw = V * gain + offset`` [raw/V, raw].
    """

    def __init__(
        self,
        host: str,
        port: int,
        bridge_port: int,
        pressure_gain: float = 1.0,
        pressure_offset: float = 0.0,
        command_gain: float = 1.0,
        command_offset: float = 0.0,
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        with contextlib.suppress(OSError):  # else the time it is read stands for its arrival
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        self.sock.bind((host, port))
        self.port = self.sock.getsockname()[1]
        self.bridge = (host, int(bridge_port))
        self.gain, self.offset = pressure_gain, pressure_offset
        self.command_gain, self.command_offset = command_gain, command_offset

    def recv(self, timeout_s: float) -> list[tuple[float, float]]:
        """Commands that arrive within ``timeout_s`` [s] (then the queued ones): (arrival
        [s, ``time.monotonic``], command [V]); the arrival is the kernel's receive stamp of
        the datagram, so a late reader still applies a command from when it arrived."""
        out: list[tuple[float, float]] = []
        wait = max(timeout_s, 0.0)
        while select.select([self.sock], [], [], wait)[0]:
            data, ancillary, _, _ = self.sock.recvmsg(2048, socket.CMSG_SPACE(_TIMESPEC.size))
            wait = 0.0
            if len(data) == _COMMAND.size and data[:4] == b"SFC1":
                raw = _COMMAND.unpack(data)[3]
                if math.isfinite(raw):
                    arrived = _arrival_s(ancillary)
                    out.append((arrived, (raw - self.command_offset) / self.command_gain))
        return out

    def send(self, sequence: int, sensed_pa: float) -> None:
        """Send sample ``sequence`` (mod 2**32) of the sensed pressure [Pa]."""
        raw = (sensed_pa - self.offset) / self.gain
        self.sock.sendto(_SAMPLE.pack(b"SFS1", sequence % (1 << 32), raw), self.bridge)

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


@dataclass(frozen=True)
class CanLayout:
    """Frame layouts of :class:`CanTransport` [ids, counts] and the matching bridge settings.

    Load cell: 8 bytes, int24 little-endian at byte 2, ``load_mv_per_count`` mV per count,
    ``pressure_gain`` Pa per mV plus ``pressure_offset``, and the sample counter (uint16
    little-endian at byte 5, +1 per sample, wrapping at 2**16); command: 4 bytes, int32
    big-endian at byte 0, ``command_v_per_count`` V per count.
    """

    load_id: int = 0x100
    load_mv_per_count: float = 0.01
    command_id: int = 0x200
    command_v_per_count: float = 1e-7
    pressure_gain: float = 100.0
    pressure_offset: float = -50.0

    def bridge_parameters(self) -> dict[str, object]:
        """The ``sftb-bridge`` parameters that read and write these frames."""
        return {
            "load_frame_id": self.load_id,
            "load_frame_length": 8,
            "load_frame_byte_offset": 2,
            "load_frame_bits": 24,
            "load_frame_signed": True,
            "load_frame_byte_order": "little",
            "load_frame_scale": self.load_mv_per_count,
            "load_frame_counter_bits": 16,
            "load_frame_counter_byte_offset": 5,
            "command_frame_id": self.command_id,
            "command_frame_length": 4,
            "command_frame_byte_offset": 0,
            "command_frame_bits": 32,
            "command_frame_signed": True,
            "command_frame_byte_order": "big",
            "command_frame_scale": self.command_v_per_count,
            "pressure_gain": self.pressure_gain,
            "pressure_offset": self.pressure_offset,
        }


class CanTransport:
    """Load-cell frames out, command frames in, on a python-can bus (:class:`CanLayout`).

    Parameters
    ----------
    bus : can.BusABC
        The rig's end of the bus.
    layout : CanLayout
        Frame layouts.
    """

    INT24 = (-(1 << 23), (1 << 23) - 1)

    def __init__(self, bus, layout: CanLayout | None = None) -> None:
        self.bus = bus
        self.layout = layout or CanLayout()

    def recv(self, timeout_s: float) -> list[tuple[float, float]]:
        """Commands that arrive within ``timeout_s`` [s] (then the queued ones): (arrival
        [s, ``time.monotonic``], command [V]); the arrival is the frame's bus timestamp."""
        out: list[tuple[float, float]] = []
        msg = self.bus.recv(timeout=max(timeout_s, 0.0))
        while msg is not None:
            if msg.arbitration_id == self.layout.command_id and len(msg.data) == 4:
                count = int.from_bytes(bytes(msg.data), "big", signed=True)
                out.append((_monotonic_of(msg.timestamp), count * self.layout.command_v_per_count))
            msg = self.bus.recv(timeout=0.0)
        return out

    def send(self, sequence: int, sensed_pa: float) -> None:
        """Send sample ``sequence`` (its counter mod 2**16) of the sensed pressure [Pa] as a
        load-cell frame."""
        import can

        lay = self.layout
        mv = (sensed_pa - lay.pressure_offset) / lay.pressure_gain
        count = min(max(round(mv / lay.load_mv_per_count), self.INT24[0]), self.INT24[1])
        data = (
            bytes([0xA5, 0x5A])
            + count.to_bytes(3, "little", signed=True)
            + (sequence % (1 << 16)).to_bytes(2, "little")
            + bytes(1)
        )
        self.bus.send(can.Message(arbitration_id=lay.load_id, is_extended_id=False, data=data))

    def close(self) -> None:
        """Nothing to close: the bus belongs to the caller."""


class FakeRig:
    """The rig's sample clock: physics, transport and I/O delay, in a thread.

    Parameters
    ----------
    physics : RigPhysics
        The plant.
    transport : UdpTransport or CanTransport
        Anything with ``recv(timeout_s) -> list of (arrival [s, monotonic], command [V])`` and
        ``send(sequence, sensed_pa)``.
    io_delay_s : float
        A command acts at the first sample instant at least this long after its arrival [s].

    Attributes
    ----------
    samples : int
        Samples sent [count].
    skipped : int
        Sample instants missed because the process was late [count].
    commands : int
        Commands received [count].
    stale : int
        Sample instants at which no command had arrived since the previous one (the loop's
        answer was late: the actuator held the one before) [count].
    silent : threading.Event
        Set: send no samples (the physics keeps running); clear: resume.
    """

    def __init__(self, physics: RigPhysics, transport, io_delay_s: float = 0.0) -> None:
        if not (math.isfinite(io_delay_s) and io_delay_s >= 0.0):
            raise ValueError(f"io_delay: must be finite and >= 0 s (got {io_delay_s!r})")
        self.physics, self.transport, self.io_delay_s = physics, transport, float(io_delay_s)
        self.samples = self.skipped = self.commands = self.stale = 0
        self.command_v = SAFE_COMMAND_V
        self.silent = threading.Event()
        self._pending: deque[tuple[float, float]] = deque()  # (arrival [s], command [V])
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Run :meth:`run` in a daemon thread."""
        self._thread = threading.Thread(target=self.run, name="sftb-fake-rig", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (the transport stays open)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def run(self) -> None:
        """The sample clock, until :meth:`stop` (or the process ends)."""
        period = self.physics.period_s
        next_s = time.monotonic()
        sequence = 0
        while not self._stop.is_set():
            for arrived_s, command in self.transport.recv(next_s - time.monotonic()):
                self._pending.append((arrived_s, command))
                self.commands += 1
            now = time.monotonic()
            if now < next_s:
                continue
            late = int((now - next_s) // period)  # whole periods missed: no burst
            for _ in range(late):
                self._apply_due(next_s)
                self.physics.step(self.command_v)
                next_s += period
                sequence += 1
                self.skipped += 1
            # Sample instant: read the load cell, then the actuator holds the latest command
            # due by now over the next period.
            if not self.silent.is_set():
                self.transport.send(sequence, self.physics.sensed_pa())
                self.samples += 1
            else:
                self.physics.sensed_pa()  # the noise stream does not depend on silence
            sequence += 1
            self._apply_due(next_s)
            self.physics.step(self.command_v)
            next_s += period

    def _apply_due(self, instant_s: float) -> None:
        fresh = False
        while self._pending and self._pending[0][0] + self.io_delay_s <= instant_s:
            self.command_v = self._pending.popleft()[1]
            fresh = True
        self.stale += not fresh and self.commands > 0


def _parse_set(items: Sequence[str]) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise ParameterError(f"--set {item!r}: expected NAME=NUMBER") from None
    return out


def parameters_from(params_file: str | None, sets: Sequence[str]) -> PlantParameters:
    """The rig's parameters: :data:`FAKE_RIG_DEFAULTS`, a params file's, then ``--set``."""
    params = FAKE_RIG_DEFAULTS
    if params_file:
        loaded, _ = load_params_file(params_file, allowed_extra=("period", "delay", "kp", "ki"))
        params = loaded
    return params.replace(**_parse_set(sets))


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-fake-rig``."""
    parser = argparse.ArgumentParser(
        prog="sftb-fake-rig",
        description="A stand-in SFTB rig (not the twin) on the wall clock, speaking the "
        "bridge's UDP datagrams on loopback: its own physics and parameters (default: Table 1 "
        "with sensor_gain 1.1, b1 115, k12 15760.8, noise_variance 4), sensor noise, I/O delay.",
    )
    # (name, type, default, help): every default shown in --help
    # (tests/unit/test_cli_conventions.py)
    for name, kind, default, text in (
        ("--host", str, "127.0.0.1", "loopback address of both ends"),
        ("--port", int, 15801, "where commands arrive (0: any free port)"),
        ("--bridge-port", int, 15800, "where samples go (the bridge's bind port)"),
        ("--period", float, 0.005, "sample period [s]"),
        ("--io-delay", float, 0.0, "command I/O delay [s]"),
    ):
        parser.add_argument(name, type=kind, default=default, help=f"{text} (default {default})")
    parser.add_argument("--params-file", help="ROS 2 parameter file of the rig's plant fields")
    parser.add_argument(
        "--set", action="append", default=[], metavar="NAME=VALUE", help="one plant field"
    )
    for name, kind, default, text in (
        ("--seed", int, 0, "seed of the sensor noise"),
        ("--pressure-gain", float, 1.0, "bridge's pressure_gain [Pa/raw]"),
        ("--pressure-offset", float, 0.0, "bridge's pressure_offset [Pa]"),
    ):
        parser.add_argument(name, type=kind, default=default, help=f"{text} (default {default})")
    add_rt_priority_argument(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-fake-rig``."""
    args = build_parser().parse_args(argv)
    apply_rt_priority("sftb-fake-rig", args.rt_priority)
    try:
        params = parameters_from(args.params_file, args.set)
        if not (math.isfinite(args.period) and 1e-5 <= args.period <= 1.0):
            raise ParameterError(f"--period: must be within [1e-5, 1] s (got {args.period!r})")
        if args.pressure_gain == 0.0 or not math.isfinite(args.pressure_gain):
            raise ParameterError("--pressure-gain: must be finite and non-zero")
        if not (math.isfinite(args.io_delay) and args.io_delay >= 0.0):
            raise ParameterError(f"--io-delay: must be finite and >= 0 s (got {args.io_delay!r})")
        transport = UdpTransport(
            args.host, args.port, args.bridge_port, args.pressure_gain, args.pressure_offset
        )
    except (ParameterError, OSError) as exc:
        print(f"sftb-fake-rig: {exc}", file=sys.stderr)
        return 1
    rig = FakeRig(RigPhysics(params, args.period, args.seed), transport, args.io_delay)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    ready = {"port": transport.port, "bridge_port": args.bridge_port, "period_s": args.period,
             "io_delay_s": args.io_delay, "parameters": params.as_dict()}  # fmt: skip
    print(json.dumps({"ready": ready}), flush=True)
    print(
        f"sftb-fake-rig: commands on {args.host}:{transport.port}, samples to "
        f"{args.host}:{args.bridge_port} every {args.period:g} s, I/O delay {args.io_delay:g} s",
        file=sys.stderr,
        flush=True,
    )
    rig.start()
    while not stop.wait(0.5):
        pass
    rig.stop()
    transport.close()
    print(f"sftb-fake-rig: {rig.samples} samples sent, {rig.skipped} skipped (late), "
          f"{rig.commands} commands, {rig.stale} sample instants without a new one",
          file=sys.stderr)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
