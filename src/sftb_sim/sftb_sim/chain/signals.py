"""Disturbance signals of a trial (a step, a roller's runout) and their ROS message form.

A disturbance input of a chain description (:mod:`sftb_sim.chain.schema`) takes one signal
per trial; :class:`sftb_sim.chain.twin.ChainTwin` generates it exactly between samples.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sftb_sim.chain.errors import DescriptionError
from sftb_sim.validation import finite_float

__all__ = [
    "SIGNAL_KINDS",
    "DisturbanceSignal",
    "PeriodicDisturbance",
    "StepDisturbance",
    "fill_signal_msg",
    "signal_from_msg",
    "signals_from_msgs",
]

SIGNAL_KINDS = ("step", "periodic")
"""The kinds of signal a disturbance input takes."""


@dataclass(frozen=True)
class StepDisturbance:
    """A step of size ``height`` (m or N) from ``time_s`` [s] on (e.g. a sample entering the nip).

    The step acts from the first sample at or after ``time_s`` (samples ``k`` with
    ``k * period_ns >= round(time_s * 1e9)``), constant over the following holds.
    """

    time_s: float
    height: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "time_s", finite_float("time_s", self.time_s, DescriptionError))
        object.__setattr__(self, "height", finite_float("height", self.height, DescriptionError))
        if self.time_s < 0.0:
            raise DescriptionError(f"time_s: must be >= 0 s (got {self.time_s!r})")


@dataclass(frozen=True)
class PeriodicDisturbance:
    """``amplitude * sin(2 pi rpm/60 t + phase_rad)`` (m or N): e.g. a roller's runout.

    ``rpm`` [1/min] >= 0 is the rotation rate, ``phase_rad`` [rad] the phase at ``t = 0``.
    """

    rpm: float
    amplitude: float
    phase_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("rpm", "amplitude", "phase_rad"):
            object.__setattr__(
                self, name, finite_float(name, getattr(self, name), DescriptionError)
            )
        if self.rpm < 0.0:
            raise DescriptionError(f"rpm: must be >= 0 1/min (got {self.rpm!r})")

    @property
    def omega_rad_s(self) -> float:
        """Angular frequency ``2 pi rpm / 60`` [rad/s]."""
        return 2.0 * math.pi * self.rpm / 60.0

    @property
    def revolution_s(self) -> float:
        """Duration of one revolution ``60/rpm`` [s] (inf at rest)."""
        return 60.0 / self.rpm if self.rpm > 0.0 else math.inf


DisturbanceSignal = StepDisturbance | PeriodicDisturbance


def signal_from_msg(msg: Any) -> tuple[str, DisturbanceSignal]:
    """A disturbance signal from an ``sftb_msgs/DisturbanceSignal``-like object.

    Parameters
    ----------
    msg
        Anything with ``name``, ``kind`` (``"step"`` or ``"periodic"``), ``time_s`` [s],
        ``height`` [m or N], ``rpm`` [1/min], ``amplitude`` [m or N] and ``phase_rad`` [rad].

    Returns
    -------
    tuple
        ``(input name, signal)``.

    Raises
    ------
    DescriptionError
        If the kind is unknown or a value breaks its rule.
    """
    if msg.kind == "step":
        return str(msg.name), StepDisturbance(msg.time_s, msg.height)
    if msg.kind == "periodic":
        return str(msg.name), PeriodicDisturbance(msg.rpm, msg.amplitude, msg.phase_rad)
    raise DescriptionError(
        f"disturbance {msg.name!r}: kind must be one of {SIGNAL_KINDS} (got {msg.kind!r})"
    )


def signals_from_msgs(msgs: Iterable[Any]) -> dict[str, DisturbanceSignal]:
    """The signals of a trial from ``sftb_msgs/DisturbanceSignal``-like objects, by input name.

    Raises
    ------
    DescriptionError
        If an input is named twice or a signal breaks its rule (:func:`signal_from_msg`).
    """
    signals: dict[str, DisturbanceSignal] = {}
    for msg in msgs:
        name, signal = signal_from_msg(msg)
        if name in signals:
            raise DescriptionError(f"disturbance {name!r}: given twice")
        signals[name] = signal
    return signals


def fill_signal_msg(name: str, signal: DisturbanceSignal, msg: Any) -> Any:
    """Write ``signal`` of input ``name`` into an ``sftb_msgs/DisturbanceSignal``-like object.

    Returns
    -------
    Any
        ``msg``, filled (the fields of the other kind left as they were).
    """
    msg.name = name
    if isinstance(signal, StepDisturbance):
        msg.kind, msg.time_s, msg.height = "step", signal.time_s, signal.height
    else:
        msg.kind, msg.rpm = "periodic", signal.rpm
        msg.amplitude, msg.phase_rad = signal.amplitude, signal.phase_rad
    return msg
