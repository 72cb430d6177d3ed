"""Rig adapters of the bridge: one small interface, four transports.

Every adapter implements :class:`RigAdapter` (``open`` / ``read`` / ``write_command`` /
``close``) in *raw* units (see :mod:`sftb_sim.bridge.codec`):

``can``
    python-can bus; load-cell frames decoded and commands encoded by a
    :class:`~sftb_sim.bridge.codec.SignalCodec` (built-in layout or DBC signal); the built-in
    load-cell frame may carry an unsigned sample counter (``load_frame_counter_bits``, +1 per
    sample, wrapping at ``2**bits``), the sequence number of its readings.
``udp``
    a DAQ box that streams samples as datagrams (format below) and takes commands as
    datagrams; loopback by default.
``nidaqmx``
    NI-DAQmx (pip package ``nidaqmx``): one analog input, one analog output [V], read on
    demand once per period.
``labjack``
    LabJack T-series through LJM (pip package ``labjack-ljm``, module ``labjack.ljm``): one
    AIN, one DAC [V], read on demand once per period.

The vendor packages are imported only when their adapter is built; a missing one raises
:class:`MissingDriverError` naming the pip package.  Transport failures raise :class:`RigError`.

UDP datagram format (little-endian, fixed length, nothing else in the datagram)::

    sample  DAQ -> bridge   struct "<4sId"   16 bytes
        magic     4 bytes   b"SFS1"
        sequence  uint32    sample counter, +1 per sample, wraps at 2**32
        raw       float64   the reading [raw units, e.g. V at the load-cell amplifier]

    command bridge -> DAQ   struct "<4sIId"  20 bytes
        magic     4 bytes   b"SFC1"
        sequence  uint32    command counter, +1 per command, wraps at 2**32
        flags     uint32    bit 0: a safe value (sent by the bridge's watchdog or at
                            shutdown, or a command the controller marked safe);
                            other bits 0
        raw       float64   the demand [raw units, e.g. V at the actuator driver]

A sample from a host other than the configured peer counts as foreign; a datagram of
another length as bad length; 16 bytes without the magic as bad magic.
"""

from __future__ import annotations

import abc
import importlib
import math
import socket
import struct
import time
from collections.abc import Callable
from types import ModuleType

import can

from sftb_sim.bridge.codec import FrameLayout, Reading, SignalCodec, Status, read_frame

__all__ = [
    "ADAPTERS",
    "COMMAND_DATAGRAM",
    "COMMAND_MAGIC",
    "FLAG_SAFE",
    "SAMPLE_DATAGRAM",
    "SAMPLE_MAGIC",
    "CanAdapter",
    "LabJackAdapter",
    "MissingDriverError",
    "NidaqmxAdapter",
    "PolledAdapter",
    "RigAdapter",
    "RigError",
    "UdpAdapter",
    "can_bus_factory",
    "import_driver",
    "pack_command_datagram",
    "parse_sample_datagram",
]

#: Adapter names (the ``adapter`` parameter of ``sftb-bridge``).
ADAPTERS = ("can", "udp", "nidaqmx", "labjack")

SAMPLE_DATAGRAM = struct.Struct("<4sId")
COMMAND_DATAGRAM = struct.Struct("<4sIId")
SAMPLE_MAGIC = b"SFS1"
COMMAND_MAGIC = b"SFC1"
FLAG_SAFE = 0x1
#: At most this many frames or datagrams are taken per :meth:`RigAdapter.read` [count].
MAX_BATCH = 64


class MissingDriverError(RuntimeError):
    """The Python package (or vendor library) an adapter needs is not installed."""


class RigError(RuntimeError):
    """The transport failed (device not found, bus down, socket error)."""


def import_driver(module: str, pip_name: str, adapter: str) -> ModuleType:
    """Import a vendor module for ``adapter``.

    Parameters
    ----------
    module : str
        Module to import (e.g. ``"labjack.ljm"``).
    pip_name : str
        The pip package that provides it (e.g. ``"labjack-ljm"``).
    adapter : str
        Adapter name, for the message.

    Raises
    ------
    MissingDriverError
        If the package is not installed, or its native library fails to load.
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingDriverError(
            f"adapter {adapter!r} needs the Python package {pip_name!r}, which is not "
            f"installed: pip install {pip_name}"
        ) from None
    except Exception as exc:  # vendor wrappers raise their own types when the C library is absent
        raise MissingDriverError(
            f"adapter {adapter!r}: module {module} (pip package {pip_name}) failed to load its "
            f"vendor driver: {exc}"
        ) from None


class RigAdapter(abc.ABC):
    """A transport to the rig, in raw units.  Used from two threads: one calls
    :meth:`read`, the other :meth:`write_command`."""

    @property
    @abc.abstractmethod
    def value_range(self) -> tuple[float, float]:
        """Command values the output can carry [raw units]."""

    @abc.abstractmethod
    def open(self) -> None:
        """Connect; raises :class:`RigError`."""

    @abc.abstractmethod
    def read(self, timeout_s: float) -> list[Reading]:
        """What arrived within ``timeout_s`` [s] (possibly nothing); raises :class:`RigError`."""

    @abc.abstractmethod
    def write_command(self, raw: float, safe: bool) -> None:
        """Send the demand ``raw`` [raw units] (``safe``: it is a safe value)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Disconnect (idempotent)."""

    @abc.abstractmethod
    def describe(self) -> str:
        """One line for the start-up log."""


# --- CAN ------------------------------------------------------------------------------------


def can_bus_factory(
    interface: str, channel: str, bitrate: int, fd: bool
) -> Callable[[], can.BusABC]:
    """A function opening a thread-safe python-can bus.

    Parameters
    ----------
    interface, channel : str
        python-can interface (``socketcan``, ``pcan``, ``kvaser``, ``virtual``, ...) and
        channel (``can0``, ``PCAN_USBBUS1``, ...).
    bitrate : int
        Bit rate [bit/s]; 0 leaves the interface's configuration alone (socketcan).
    fd : bool
        Open for CAN FD (frames longer than 8 bytes).
    """

    def open_bus() -> can.BusABC:
        kwargs: dict = {"fd": True} if fd else {}
        if bitrate:
            kwargs["bitrate"] = int(bitrate)
        return can.ThreadSafeBus(interface=interface, channel=channel, **kwargs)

    return open_bus


class CanAdapter(RigAdapter):
    """Load-cell frames in, command frames out, on one python-can bus.

    Parameters
    ----------
    load, command : SignalCodec
        The load-cell signal (decoded) and the command signal (encoded).
    open_bus : callable
        Returns the bus on :meth:`open` (see :func:`can_bus_factory`; a test passes an
        already-built ``virtual`` bus).  The adapter shuts it down on :meth:`close`.
    label : str
        Names the bus in messages (e.g. ``"socketcan can0"``).
    send_timeout_s : float
        Longest wait for room in the transmit queue [s].
    counter : FrameLayout, optional
        The load-cell frame's sample counter (unsigned, +1 per sample, wrapping at
        ``2**bits``): the readings carry it as their sequence number.
    """

    def __init__(
        self,
        load: SignalCodec,
        command: SignalCodec,
        open_bus: Callable[[], can.BusABC],
        label: str = "CAN bus",
        send_timeout_s: float = 0.01,
        counter: FrameLayout | None = None,
    ) -> None:
        self.label = label
        self.counter = counter
        self.load = load
        self.command = command
        self._open_bus = open_bus
        self._send_timeout_s = float(send_timeout_s)
        self._bus: can.BusABC | None = None

    @property
    def value_range(self) -> tuple[float, float]:
        """What the command signal carries [raw units]."""
        return self.command.value_range

    def open(self) -> None:
        """Open the bus; raises :class:`RigError`."""
        try:
            self._bus = self._open_bus()
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise RigError(f"{self.label}: {exc}") from None

    @property
    def sequence_modulus(self) -> int:
        """Where the sample counter wraps (``2**32`` without one: unused)."""
        return 1 << (self.counter.bits if self.counter is not None else 32)

    def _frame(self, msg: can.Message) -> Reading:
        reading = read_frame(
            self.load,
            msg.arbitration_id,
            msg.is_extended_id,
            bytes(msg.data),
            msg.is_remote_frame,
            msg.is_error_frame,
        )
        if self.counter is not None and reading.status is Status.OK:
            return Reading(Status.OK, reading.raw, self.counter.decode_count(bytes(msg.data)))
        return reading

    def read(self, timeout_s: float) -> list[Reading]:
        """Frames received within ``timeout_s`` [s] (the first one waited for, then the
        queued ones, at most :data:`MAX_BATCH`)."""
        try:
            msg = self._bus.recv(timeout_s)
            out = []
            while msg is not None:
                out.append(self._frame(msg))
                msg = self._bus.recv(0.0) if len(out) < MAX_BATCH else None
        except (can.CanError, OSError) as exc:
            raise RigError(f"{self.label} receive: {exc}") from None
        return out

    def write_command(self, raw: float, safe: bool) -> None:
        """Send one command frame carrying ``raw`` (``safe`` is not on the wire)."""
        data = self.command.encode(raw)
        msg = can.Message(
            arbitration_id=self.command.frame_id,
            is_extended_id=self.command.extended_id,
            data=data,
            is_fd=len(data) > 8,
        )
        try:
            self._bus.send(msg, timeout=self._send_timeout_s)
        except (can.CanError, OSError) as exc:
            raise RigError(f"{self.label} send: {exc}") from None

    def close(self) -> None:
        """Shut the bus down."""
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def describe(self) -> str:
        """One line for the start-up log."""
        return f"{self.label}: load cell {self.load.describe()}; command {self.command.describe()}"


# --- UDP ------------------------------------------------------------------------------------


def parse_sample_datagram(data: bytes, source_host: str, peer_host: str) -> Reading:
    """Classify one received datagram (format in the module docstring).

    Parameters
    ----------
    data : bytes
        The datagram.
    source_host : str
        Its sender's IP address.
    peer_host : str
        The DAQ's IP address: datagrams from elsewhere are foreign.

    Returns
    -------
    Reading
        Never raises.
    """
    if source_host != peer_host:
        return Reading(Status.FOREIGN)
    if len(data) != SAMPLE_DATAGRAM.size:
        return Reading(Status.BAD_LENGTH)
    magic, sequence, raw = SAMPLE_DATAGRAM.unpack(data)
    if magic != SAMPLE_MAGIC:
        return Reading(Status.BAD_MAGIC)
    return Reading(Status.OK, raw, sequence)


def pack_command_datagram(sequence: int, raw: float, safe: bool) -> bytes:
    """One command datagram (format in the module docstring)."""
    flags = FLAG_SAFE if safe else 0
    return COMMAND_DATAGRAM.pack(COMMAND_MAGIC, sequence % (1 << 32), flags, raw)


def _resolve(host: str, port: int) -> tuple[int, tuple]:
    try:
        family, _, _, _, address = socket.getaddrinfo(host, int(port), type=socket.SOCK_DGRAM)[0]
    except (OSError, ValueError, OverflowError) as exc:
        raise RigError(f"UDP address {host}:{port}: {exc}") from None
    return family, address


class UdpAdapter(RigAdapter):
    """Samples from a streaming DAQ box, commands back to it, as UDP datagrams.

    Parameters
    ----------
    bind_host, bind_port : str, int
        Where the bridge listens for samples (default loopback in the node).
    peer_host, peer_port : str, int
        The DAQ box: samples must come from this host; commands go to this address.
    """

    def __init__(self, bind_host: str, bind_port: int, peer_host: str, peer_port: int) -> None:
        self._bind = (bind_host, int(bind_port))
        self._peer = (peer_host, int(peer_port))
        self._sock: socket.socket | None = None
        self._peer_address: tuple = ()
        self._sequence = 0

    @property
    def value_range(self) -> tuple[float, float]:
        """A float64 carries any finite value: the calibration's range decides."""
        return -math.inf, math.inf

    def open(self) -> None:
        """Bind the socket and resolve the peer; raises :class:`RigError`."""
        family, bind_address = _resolve(*self._bind)
        peer_family, self._peer_address = _resolve(*self._peer)
        if peer_family != family:
            raise RigError(f"UDP: bind {self._bind[0]} and peer {self._peer[0]} differ in family")
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.bind(bind_address)
        except OSError as exc:
            sock.close()
            raise RigError(f"UDP bind {self._bind[0]}:{self._bind[1]}: {exc}") from None
        self._sock = sock

    def read(self, timeout_s: float) -> list[Reading]:
        """Datagrams received within ``timeout_s`` [s] (then the queued ones)."""
        out = []
        peer_host = self._peer_address[0]
        try:
            self._sock.settimeout(timeout_s)
            while len(out) < MAX_BATCH:
                try:
                    data, source = self._sock.recvfrom(2048)
                except (TimeoutError, BlockingIOError):
                    break
                out.append(parse_sample_datagram(data, source[0], peer_host))
                self._sock.settimeout(0.0)
        except OSError as exc:
            raise RigError(f"UDP receive: {exc}") from None
        return out

    def write_command(self, raw: float, safe: bool) -> None:
        """Send one command datagram to the peer."""
        datagram = pack_command_datagram(self._sequence, raw, safe)
        self._sequence = (self._sequence + 1) % (1 << 32)
        try:
            self._sock.sendto(datagram, self._peer_address)
        except OSError as exc:
            raise RigError(f"UDP send: {exc}") from None

    def close(self) -> None:
        """Close the socket."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def describe(self) -> str:
        """One line for the start-up log."""
        return (
            f"UDP: samples on {self._bind[0]}:{self._bind[1]} from {self._peer[0]}, commands "
            f"to {self._peer[0]}:{self._peer[1]}"
        )


# --- on-demand DAQ devices ------------------------------------------------------------------


class PolledAdapter(RigAdapter):
    """A device read on demand, once per period (software timing).

    :meth:`read` waits for the next period boundary (at most ``timeout_s``) and returns one
    reading; boundaries missed because a read was late are skipped, not caught up.
    Subclasses implement :meth:`_read_once`.

    Parameters
    ----------
    period_s : float
        Sample period [s].
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = float(period_s)
        self._next_s: float | None = None

    @abc.abstractmethod
    def _read_once(self) -> float:
        """One on-demand reading [raw units]; raises :class:`RigError`."""

    def read(self, timeout_s: float) -> list[Reading]:
        """One reading at the next period boundary, or nothing within ``timeout_s`` [s]."""
        now = time.monotonic()
        if self._next_s is None:
            self._next_s = now
        wait_s = self._next_s - now
        if wait_s > timeout_s:
            time.sleep(timeout_s)
            return []
        if wait_s > 0.0:
            time.sleep(wait_s)
        raw = self._read_once()
        self._next_s += self.period_s
        now = time.monotonic()
        if self._next_s < now:  # late: skip the boundaries already passed
            self._next_s += math.ceil((now - self._next_s) / self.period_s) * self.period_s
        return [Reading(Status.OK, raw)]


class NidaqmxAdapter(PolledAdapter):
    """NI-DAQmx: one analog input voltage channel and one analog output voltage channel.

    Parameters
    ----------
    ai_channel, ao_channel : str
        Physical channels, e.g. ``"Dev1/ai0"`` and ``"Dev1/ao0"``.
    ai_range_v, ao_range_v : tuple of float
        Input and output ranges [V]; the output range bounds the commands.
    period_s : float
        Sample period [s].

    Raises
    ------
    MissingDriverError
        If the ``nidaqmx`` package is not installed.
    """

    def __init__(
        self,
        ai_channel: str,
        ao_channel: str,
        ai_range_v: tuple[float, float],
        ao_range_v: tuple[float, float],
        period_s: float,
    ) -> None:
        super().__init__(period_s)
        self._nidaqmx = import_driver("nidaqmx", "nidaqmx", "nidaqmx")
        self._error = self._nidaqmx.errors.Error
        self.ai_channel, self.ao_channel = ai_channel, ao_channel
        self.ai_range_v = (float(ai_range_v[0]), float(ai_range_v[1]))
        self.ao_range_v = (float(ao_range_v[0]), float(ao_range_v[1]))
        self._ai = self._ao = None

    @property
    def value_range(self) -> tuple[float, float]:
        """The analog output range [V]."""
        return self.ao_range_v

    def open(self) -> None:
        """Create the input and output tasks; raises :class:`RigError`."""
        try:
            self._ai = self._nidaqmx.Task()
            self._ai.ai_channels.add_ai_voltage_chan(
                self.ai_channel, min_val=self.ai_range_v[0], max_val=self.ai_range_v[1]
            )
            self._ao = self._nidaqmx.Task()
            self._ao.ao_channels.add_ao_voltage_chan(
                self.ao_channel, min_val=self.ao_range_v[0], max_val=self.ao_range_v[1]
            )
        except self._error as exc:
            self.close()
            raise RigError(f"NI-DAQmx: {exc}") from None

    def _read_once(self) -> float:
        try:
            return float(self._ai.read())
        except self._error as exc:
            raise RigError(f"NI-DAQmx read {self.ai_channel}: {exc}") from None

    def write_command(self, raw: float, safe: bool) -> None:
        """Write ``raw`` [V] to the analog output."""
        try:
            self._ao.write(float(raw), auto_start=True)
        except self._error as exc:
            raise RigError(f"NI-DAQmx write {self.ao_channel}: {exc}") from None

    def close(self) -> None:
        """Close both tasks."""
        for task in (self._ai, self._ao):
            if task is not None:
                task.close()
        self._ai = self._ao = None

    def describe(self) -> str:
        """One line for the start-up log."""
        return (
            f"NI-DAQmx: input {self.ai_channel} {list(self.ai_range_v)} V, output "
            f"{self.ao_channel} {list(self.ao_range_v)} V, on demand every {self.period_s:g} s"
        )


class LabJackAdapter(PolledAdapter):
    """LabJack T-series through LJM: one analog input and one DAC.

    Parameters
    ----------
    device_type, connection_type, identifier : str
        As for ``ljm.openS`` (``"ANY"``, ``"T7"``; ``"ANY"``, ``"USB"``, ``"ETHERNET"``;
        ``"ANY"``, a serial number, an IP address or a name).
    ain, dac : str
        Register names, e.g. ``"AIN0"`` and ``"DAC0"``.
    dac_range_v : tuple of float
        Output range of the DAC [V] (T7: 0..5 V); bounds the commands.
    period_s : float
        Sample period [s].

    Raises
    ------
    MissingDriverError
        If ``labjack-ljm`` is not installed or the LJM library does not load.
    """

    def __init__(
        self,
        device_type: str,
        connection_type: str,
        identifier: str,
        ain: str,
        dac: str,
        dac_range_v: tuple[float, float],
        period_s: float,
    ) -> None:
        super().__init__(period_s)
        self._ljm = import_driver("labjack.ljm", "labjack-ljm", "labjack")
        self._error = self._ljm.LJMError
        self.open_args = (device_type, connection_type, identifier)
        self.ain, self.dac = ain, dac
        self.dac_range_v = (float(dac_range_v[0]), float(dac_range_v[1]))
        self._handle: int | None = None

    @property
    def value_range(self) -> tuple[float, float]:
        """The DAC range [V]."""
        return self.dac_range_v

    def open(self) -> None:
        """Open the device; raises :class:`RigError`."""
        try:
            self._handle = self._ljm.openS(*self.open_args)
        except self._error as exc:
            raise RigError(f"LabJack open {self.open_args}: {exc}") from None

    def _read_once(self) -> float:
        try:
            return float(self._ljm.eReadName(self._handle, self.ain))
        except self._error as exc:
            raise RigError(f"LabJack read {self.ain}: {exc}") from None

    def write_command(self, raw: float, safe: bool) -> None:
        """Write ``raw`` [V] to the DAC."""
        try:
            self._ljm.eWriteName(self._handle, self.dac, float(raw))
        except self._error as exc:
            raise RigError(f"LabJack write {self.dac}: {exc}") from None

    def close(self) -> None:
        """Close the device."""
        if self._handle is not None:
            self._ljm.close(self._handle)
            self._handle = None

    def describe(self) -> str:
        """One line for the start-up log."""
        return (
            f"LabJack {'/'.join(self.open_args)}: input {self.ain}, output {self.dac} "
            f"{list(self.dac_range_v)} V, on demand every {self.period_s:g} s"
        )
