"""The sample clock's arithmetic: integer stamps [ns], periods and sample times, pure.

Sample ``k`` is stamped ``k * period_ns`` nanoseconds after the trial start, with
``period_ns = round(period_s * 1e9)`` (:func:`period_ns_from_s`; the period in seconds is
then ``period_ns / 1e9``, :func:`period_s_from_ns`), and its time in seconds is
``stamp_ns * 1e-9`` (:func:`time_from_stamp_ns`).  Compute times from the integer stamp
this way everywhere (never ``sec + nanosec * 1e-9``) so that the reference evaluated per
sample equals the offline one.

Light on purpose (the standard library and numpy): the command-line clients import it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "header_stamp_ns",
    "last_sample_index",
    "period_ns_from_s",
    "period_s_from_ns",
    "time_from_stamp_ns",
]


def period_ns_from_s(period_s: float) -> int:
    """Controller period as an integer number of nanoseconds (what ROS stamps carry).

    Parameters
    ----------
    period_s : float
        Period [s].

    Returns
    -------
    int
        ``round(period_s * 1e9)`` [ns].

    Raises
    ------
    ValueError
        If the period is not finite or rounds to less than 1 ns.
    """
    period_s = float(period_s)
    if not math.isfinite(period_s) or round(period_s * 1e9) < 1:
        raise ValueError(f"period_s: must be finite and >= 1e-9 s (got {period_s!r})")
    return round(period_s * 1e9)


def period_s_from_ns(period_ns: int) -> float:
    """Controller period [s] of an integer period [ns]: ``period_ns / 1e9``.

    Division (not ``* 1e-9``) makes ``period_s -> ns -> s`` return the value typed, e.g.
    3e-4, so a controller configured with the period in seconds uses the same ``Ki*Ts``.
    """
    return int(period_ns) / 1e9


def header_stamp_ns(msg: Any) -> int:
    """The stamp of a stamped message's header [ns since the epoch] (``header.stamp``)."""
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def time_from_stamp_ns(stamp_ns: int | np.ndarray) -> float | np.ndarray:
    """Sample time [s] of an integer stamp [ns] since the trial start: ``stamp_ns * 1e-9``.

    Parameters
    ----------
    stamp_ns : int or numpy.ndarray
        Stamp(s) [ns]; sample ``k`` has stamp ``k * period_ns``.

    Returns
    -------
    float or numpy.ndarray
        Time(s) [s]; scalar and array calls give identical values.
    """
    if np.ndim(stamp_ns) == 0:
        return float(stamp_ns) * 1e-9
    return np.asarray(stamp_ns, dtype=np.int64).astype(np.float64) * 1e-9


def last_sample_index(duration_s: float, period_ns: int) -> int:
    """Index ``N`` of a trial's last sample: samples ``k = 0..N`` with ``k*period_ns <= T``.

    Parameters
    ----------
    duration_s : float
        Trial duration T [s].
    period_ns : int
        Controller period [ns].

    Returns
    -------
    int
        ``round(T * 1e9) // period_ns``.
    """
    return round(float(duration_s) * 1e9) // int(period_ns)
