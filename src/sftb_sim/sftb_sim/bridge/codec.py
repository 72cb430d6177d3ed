"""Wire codecs of the rig bridge: CAN frame layouts, DBC signals, calibration.

Pure Python (no rclpy, no python-can import; cantools is imported only for a DBC).

Two unit systems meet here:

* **raw** units are what the wire carries after the frame's own scaling: the load-cell
  amplifier's reading (e.g. mV, V or counts) and the actuator driver's demand (e.g. V or
  mA).  A built-in :class:`FrameLayout` converts its integer field to raw units with
  ``raw = count * scale + offset``; a DBC signal with its factor and offset.
* **SI** units are what the ROS side carries: pressure [Pa] on ``load_cell``, command [V]
  on ``command``.  :class:`Calibration` converts between the two (gain and offset each
  way) and holds the validity ranges.

Decoding never raises on bad input: :func:`read_frame` turns any frame into a
:class:`Reading` whose :class:`Status` says what was wrong.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from sftb_sim.validation import finite_float

__all__ = [
    "FRAME_LENGTHS",
    "Calibration",
    "CodecConfigError",
    "DbcSignalCodec",
    "FrameError",
    "FrameLayout",
    "Reading",
    "SignalCodec",
    "Status",
    "parse_message_key",
    "read_frame",
]

#: Largest CAN identifiers [1]: standard (11-bit) and extended (29-bit).
MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFF_FFFF
#: Data lengths a CAN frame can have [bytes]: 0..8 (classic CAN and FD) and the FD lengths.
FRAME_LENGTHS = (*range(9), 12, 16, 20, 24, 32, 48, 64)


class Status(enum.StrEnum):
    """What the transport layer made of one received frame or datagram."""

    OK = "ok"  #: a well-formed sample; :attr:`Reading.raw` holds its value
    FOREIGN = "foreign"  #: another frame id / sender: ignored, only counted
    BAD_LENGTH = "bad_length"  #: the right id but the wrong data length
    BAD_MAGIC = "bad_magic"  #: a datagram of the right length without the magic
    BAD_FRAME = "bad_frame"  #: the right id but a remote (RTR) frame
    DECODE_ERROR = "decode_error"  #: the DBC could not decode it (or lacks the signal)
    ERROR_FRAME = "error_frame"  #: a CAN error frame reported by the interface


@dataclass(frozen=True)
class Reading:
    """One frame or datagram from the rig, decoded as far as the transport goes.

    Parameters
    ----------
    status : Status
        :attr:`Status.OK` when ``raw`` holds a sample.
    raw : float
        The reading in raw units (not yet checked for finiteness or range); NaN unless OK.
    sequence : int, optional
        The sender's sample counter when the transport has one (UDP), else None.
    """

    status: Status
    raw: float = math.nan
    sequence: int | None = None


class CodecConfigError(ValueError):
    """A frame layout, DBC selection or calibration is invalid."""


class FrameError(Exception):
    """A frame that cannot be decoded; :attr:`status` says why."""

    def __init__(self, status: Status, detail: str = "") -> None:
        super().__init__(detail or status.value)
        self.status = status


class SignalCodec(Protocol):
    """One signal in one CAN frame: what :func:`read_frame` and the CAN adapter need."""

    frame_id: int
    extended_id: bool

    @property
    def length(self) -> int:
        """Data length every frame of this id must have [bytes]."""
        ...

    @property
    def value_range(self) -> tuple[float, float]:
        """Smallest and largest value the frame can carry [raw units]."""
        ...

    def decode(self, data: bytes) -> float:
        """Raw value of the signal in ``data``; raises :class:`FrameError`."""
        ...

    def encode(self, value: float) -> bytes:
        """Data field carrying ``value`` [raw units] (clipped to :attr:`value_range`)."""
        ...

    def describe(self) -> str:
        """One line for the start-up log."""
        ...


def _check_frame_id(frame_id: int, extended: bool) -> int:
    top = MAX_EXTENDED_ID if extended else MAX_STANDARD_ID
    if isinstance(frame_id, bool) or int(frame_id) != frame_id or not 0 <= frame_id <= top:
        kind = "extended (29-bit)" if extended else "standard (11-bit)"
        raise CodecConfigError(f"frame_id: must be a {kind} CAN id 0..{top:#x} (got {frame_id!r})")
    return int(frame_id)


def parse_message_key(text: str) -> str | int:
    """A DBC message given by name or by frame id (``"LoadCell"``, ``"256"``, ``"0x100"``).

    Parameters
    ----------
    text : str
        Message name, or a frame id in decimal or ``0x`` hexadecimal.

    Returns
    -------
    str or int
        The frame id when ``text`` is a number, else the stripped name.
    """
    text = text.strip()
    try:
        return int(text, 0)
    except ValueError:
        return text


@dataclass(frozen=True)
class FrameLayout:
    """Built-in layout: one byte-aligned integer field in a CAN frame, linearly scaled.

    ``raw = count * scale + offset`` where ``count`` is the integer stored in ``bits / 8``
    bytes from ``byte_offset``, two's complement when ``signed``.

    Parameters
    ----------
    frame_id : int
        CAN identifier.
    length : int
        Data length every frame with this id must have [bytes]: 1..8, or a CAN FD length
        (12, 16, 20, 24, 32, 48, 64).
    byte_offset : int
        First byte of the field [bytes].
    bits : int
        Field width [bits]: 8, 16, ..., 64.
    signed : bool
        Two's-complement field (else unsigned).
    byte_order : str
        ``"little"`` (Intel) or ``"big"`` (Motorola).
    scale : float
        Raw units per count, non-zero.
    offset : float
        Raw value of count 0 [raw units].
    extended_id : bool
        29-bit identifier (else 11-bit).

    Raises
    ------
    CodecConfigError
        If any field is out of its domain or the field does not fit in ``length``.
    """

    frame_id: int
    length: int = 8
    byte_offset: int = 0
    bits: int = 32
    signed: bool = True
    byte_order: str = "little"
    scale: float = 1.0
    offset: float = 0.0
    extended_id: bool = False

    def __post_init__(self) -> None:
        _check_frame_id(self.frame_id, self.extended_id)
        if self.bits not in range(8, 65, 8):
            raise CodecConfigError(f"bits: must be one of 8, 16, ..., 64 (got {self.bits!r})")
        if self.length not in FRAME_LENGTHS[1:]:
            raise CodecConfigError(
                f"length: must be 1..8 or a CAN FD length 12..64 bytes (got {self.length!r})"
            )
        if self.byte_offset < 0 or self.byte_offset + self.bits // 8 > self.length:
            raise CodecConfigError(
                f"byte_offset: a {self.bits}-bit field at byte {self.byte_offset} does not fit "
                f"in {self.length} bytes"
            )
        if self.byte_order not in ("little", "big"):
            raise CodecConfigError(f"byte_order: 'little' or 'big' (got {self.byte_order!r})")
        if finite_float("scale", self.scale, CodecConfigError) == 0.0:
            raise CodecConfigError("scale: must be non-zero")
        finite_float("offset", self.offset, CodecConfigError)

    @property
    def count_range(self) -> tuple[int, int]:
        """Smallest and largest integer the field holds."""
        if self.signed:
            return -(1 << (self.bits - 1)), (1 << (self.bits - 1)) - 1
        return 0, (1 << self.bits) - 1

    @property
    def value_range(self) -> tuple[float, float]:
        """Smallest and largest value the field carries [raw units]."""
        lo, hi = (c * self.scale + self.offset for c in self.count_range)
        return (lo, hi) if lo <= hi else (hi, lo)

    def decode_count(self, data: bytes) -> int:
        """The integer field of ``data``.

        Raises
        ------
        FrameError
            :attr:`Status.BAD_LENGTH` when ``len(data) != length``.
        """
        if len(data) != self.length:
            raise FrameError(Status.BAD_LENGTH, f"{len(data)} bytes, expected {self.length}")
        field = data[self.byte_offset : self.byte_offset + self.bits // 8]
        return int.from_bytes(field, self.byte_order, signed=self.signed)  # type: ignore[arg-type]

    def encode_count(self, count: int) -> bytes:
        """A frame (zero-filled) holding the integer ``count``, clipped to :attr:`count_range`."""
        lo, hi = self.count_range
        field = min(max(int(count), lo), hi).to_bytes(
            self.bits // 8,
            self.byte_order,  # type: ignore[arg-type]
            signed=self.signed,
        )
        data = bytearray(self.length)
        data[self.byte_offset : self.byte_offset + len(field)] = field
        return bytes(data)

    def decode(self, data: bytes) -> float:
        """Raw value carried by ``data`` [raw units]; raises :class:`FrameError`."""
        return self.decode_count(data) * self.scale + self.offset

    def encode(self, value: float) -> bytes:
        """Frame carrying ``value`` [raw units], rounded to the nearest count and clipped.

        Raises
        ------
        ValueError
            If ``value`` is not finite.
        """
        if not math.isfinite(value):
            raise ValueError(f"value: must be finite (got {value!r})")
        return self.encode_count(round((value - self.offset) / self.scale))

    def describe(self) -> str:
        """One line for the start-up log."""
        sign = "int" if self.signed else "uint"
        return (
            f"frame {self.frame_id:#x}{' (ext)' if self.extended_id else ''}, {self.length} "
            f"bytes, {sign}{self.bits} {self.byte_order}-endian at byte {self.byte_offset}, "
            f"scale {self.scale:g}, offset {self.offset:g}"
        )


class DbcSignalCodec:
    """One signal of one message of a DBC file, through cantools.

    Parameters
    ----------
    dbc_path : str or Path
        The DBC file.
    message : str or int
        Message name or frame id; a string holding a number is a frame id (see
        :func:`parse_message_key`).
    signal : str
        Signal name in that message; its DBC factor/offset give raw units.

    Raises
    ------
    CodecConfigError
        If the file cannot be read, or the message or signal does not exist.

    Notes
    -----
    Encoding a message that holds other signals sets each of them to its DBC initial value
    (``GenSigStartValue``), or to 0 clipped to its range when it has none.
    """

    def __init__(self, dbc_path: str | Path, message: str | int, signal: str) -> None:
        import cantools

        try:
            db = cantools.database.load_file(str(dbc_path), database_format="dbc")
        except Exception as exc:  # cantools raises many types (parse, OS, format)
            raise CodecConfigError(f"dbc_file {dbc_path}: cannot load: {exc}") from None
        if isinstance(message, str):
            message = parse_message_key(message)
        try:
            if isinstance(message, int):
                self._message = db.get_message_by_frame_id(message)
            else:
                self._message = db.get_message_by_name(message)
        except KeyError:
            names = ", ".join(m.name for m in db.messages) or "none"
            raise CodecConfigError(
                f"dbc_file {dbc_path}: no message {message!r} (messages: {names})"
            ) from None
        try:
            self._signal = self._message.get_signal_by_name(signal)
        except KeyError:
            names = ", ".join(s.name for s in self._message.signals)
            raise CodecConfigError(
                f"dbc_file {dbc_path}: message {self._message.name} has no signal {signal!r} "
                f"(signals: {names})"
            ) from None
        self.frame_id = int(self._message.frame_id)
        self.extended_id = bool(self._message.is_extended_frame)
        self._decode_error = cantools.database.DecodeError
        self._others = {
            s.name: self._default_value(s) for s in self._message.signals if s.name != signal
        }

    @staticmethod
    def _default_value(signal) -> float:
        if signal.initial is not None:
            return float(signal.initial)
        lo = -math.inf if signal.minimum is None else signal.minimum
        hi = math.inf if signal.maximum is None else signal.maximum
        return float(min(max(0.0, lo), hi))

    @property
    def length(self) -> int:
        """Data length of the message [bytes]."""
        return int(self._message.length)

    @property
    def value_range(self) -> tuple[float, float]:
        """Values the signal carries [raw units]: its bit range within its DBC min/max."""
        sig = self._signal
        if sig.is_float:
            lo, hi = -math.inf, math.inf
        else:
            if sig.is_signed:
                counts = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1)
            else:
                counts = (0, (1 << sig.length) - 1)
            lo, hi = sorted(c * sig.scale + sig.offset for c in counts)
        if sig.minimum is not None:
            lo = max(lo, float(sig.minimum))
        if sig.maximum is not None:
            hi = min(hi, float(sig.maximum))
        return float(lo), float(hi)

    def decode(self, data: bytes) -> float:
        """Raw value of the signal in ``data`` [raw units].

        Raises
        ------
        FrameError
            :attr:`Status.BAD_LENGTH` for a wrong data length, :attr:`Status.DECODE_ERROR`
            when cantools rejects the data or the signal is absent (multiplexing).
        """
        if len(data) != self.length:
            raise FrameError(Status.BAD_LENGTH, f"{len(data)} bytes, expected {self.length}")
        try:
            values = self._message.decode(
                data, decode_choices=False, scaling=True, allow_excess=False
            )
        except self._decode_error as exc:
            raise FrameError(Status.DECODE_ERROR, str(exc)) from None
        value = values.get(self._signal.name)
        if not isinstance(value, (int, float)):
            raise FrameError(Status.DECODE_ERROR, f"signal {self._signal.name} absent")
        return float(value)

    def encode(self, value: float) -> bytes:
        """Message data carrying ``value`` [raw units], clipped to :attr:`value_range`.

        Raises
        ------
        ValueError
            If ``value`` is not finite.
        """
        if not math.isfinite(value):
            raise ValueError(f"value: must be finite (got {value!r})")
        lo, hi = self.value_range
        values = dict(self._others)
        values[self._signal.name] = min(max(float(value), lo), hi)
        return bytes(self._message.encode(values, scaling=True, strict=True))

    def describe(self) -> str:
        """One line for the start-up log."""
        unit = self._signal.unit or "raw units"
        return (
            f"DBC message {self._message.name} (frame {self.frame_id:#x}, {self.length} bytes), "
            f"signal {self._signal.name} [{unit}]"
        )


def read_frame(
    codec: SignalCodec,
    arbitration_id: int,
    extended_id: bool,
    data: bytes,
    remote: bool = False,
    error: bool = False,
) -> Reading:
    """Classify one received CAN frame and decode it when it is the load-cell frame.

    Parameters
    ----------
    codec : SignalCodec
        The load-cell signal.
    arbitration_id : int
        Identifier of the received frame.
    extended_id : bool
        The frame has a 29-bit identifier.
    data : bytes
        Its data field.
    remote, error : bool
        Remote (RTR) frame; error frame reported by the interface.

    Returns
    -------
    Reading
        Never raises: a frame that is not a well-formed sample gets its :class:`Status`.
    """
    if error:
        return Reading(Status.ERROR_FRAME)
    if arbitration_id != codec.frame_id or bool(extended_id) != codec.extended_id:
        return Reading(Status.FOREIGN)
    if remote:
        return Reading(Status.BAD_FRAME)
    try:
        return Reading(Status.OK, codec.decode(bytes(data)))
    except FrameError as exc:
        return Reading(exc.status)


@dataclass(frozen=True)
class Calibration:
    """Raw units <-> SI units, with the validity ranges of both directions.

    Pressure: ``p [Pa] = raw_in * pressure_gain + pressure_offset``; a reading is valid
    when finite and within ``[p_min, p_max]``.  Command: ``raw_out = u [V] * command_gain
    + command_offset``, clipped to ``[command_raw_min, command_raw_max]``.

    Parameters
    ----------
    pressure_gain : float
        Pa per raw input unit, non-zero.
    pressure_offset : float
        Pressure at raw input 0 [Pa].
    p_min, p_max : float
        Valid pressure range [Pa], ``p_min < p_max``.
    command_gain : float
        Raw output units per V, non-zero.
    command_offset : float
        Raw output at 0 V [raw units].
    command_raw_min, command_raw_max : float
        Range the actuator accepts [raw units], ``command_raw_min < command_raw_max``.

    Raises
    ------
    CodecConfigError
        If a value is not finite, a gain is zero or a range is empty.
    """

    pressure_gain: float = 1.0
    pressure_offset: float = 0.0
    p_min: float = -1.0e6
    p_max: float = 1.0e6
    command_gain: float = 1.0
    command_offset: float = 0.0
    command_raw_min: float = -10.0
    command_raw_max: float = 10.0

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            finite_float(name, getattr(self, name), CodecConfigError)
        for name in ("pressure_gain", "command_gain"):
            if getattr(self, name) == 0.0:
                raise CodecConfigError(f"{name}: must be non-zero")
        if not self.p_min < self.p_max:
            raise CodecConfigError(f"p_min < p_max required (got {self.p_min}, {self.p_max})")
        if not self.command_raw_min < self.command_raw_max:
            raise CodecConfigError(
                "command_raw_min < command_raw_max required "
                f"(got {self.command_raw_min}, {self.command_raw_max})"
            )

    def pressure_pa(self, raw: float) -> float:
        """Pressure [Pa] of a raw reading (not range-checked; see :meth:`pressure_valid`)."""
        return raw * self.pressure_gain + self.pressure_offset

    def pressure_valid(self, pressure_pa: float) -> bool:
        """True when ``pressure_pa`` is finite and within ``[p_min, p_max]``."""
        return math.isfinite(pressure_pa) and self.p_min <= pressure_pa <= self.p_max

    def command_raw(self, command_v: float) -> tuple[float, bool]:
        """Raw output for a finite command [V], clipped to the raw range.

        Returns
        -------
        raw : float
            ``command_v * command_gain + command_offset`` clipped [raw units].
        clipped : bool
            True when the value had to be clipped.
        """
        raw = command_v * self.command_gain + self.command_offset
        clipped = min(max(raw, self.command_raw_min), self.command_raw_max)
        return clipped, clipped != raw

    def within(self, value_range: tuple[float, float]) -> Calibration:
        """The same calibration with the command range narrowed to what a wire can carry.

        Parameters
        ----------
        value_range : tuple of float
            ``(lo, hi)`` the command frame or output can carry [raw units].

        Raises
        ------
        CodecConfigError
            If the ranges do not overlap.
        """
        lo = max(self.command_raw_min, value_range[0])
        hi = min(self.command_raw_max, value_range[1])
        if not lo < hi:
            raise CodecConfigError(
                f"command range [{self.command_raw_min:g}, {self.command_raw_max:g}] does not "
                f"overlap what the command frame carries [{value_range[0]:g}, {value_range[1]:g}]"
            )
        return dataclasses.replace(self, command_raw_min=lo, command_raw_max=hi)
