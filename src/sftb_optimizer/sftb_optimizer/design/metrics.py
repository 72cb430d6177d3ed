"""Tracking-error performance indices of a sampled error record (pure).

DESIGN.md: deployed-loop metrics are computed from the samples the loop sees with the
trapezoid rule, offline and live alike.  :func:`trapezoid_metrics` is the one
implementation (a numba kernel, so the optimizer's batch simulations can call it inside
their jitted loops); :func:`error_metrics` wraps it for Python callers, so an IAE computed
from a live recording and one computed offline from the same samples are bit-identical.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit

__all__ = ["ErrorMetrics", "error_metrics", "trapezoid_metrics"]


@dataclass(frozen=True)
class ErrorMetrics:
    """Performance indices of one trial's error ``e(t)`` [Pa]."""

    iae: float
    """Integral of ``|e|`` [Pa*s]."""
    ise: float
    """Integral of ``e**2`` [Pa^2*s]."""
    itae: float
    """Integral of ``t*|e|`` [Pa*s^2]."""
    itse: float
    """Integral of ``t*e**2`` [Pa^2*s^2]."""
    max_abs_error_pa: float
    """Largest ``|e|`` seen [Pa]."""
    samples: int
    """Number of error samples the indices were computed from."""

    def as_dict(self) -> dict[str, float | int]:
        """Return the indices as a plain dict (field name -> value)."""
        return asdict(self)

    def to_json(self) -> str:
        """Return the indices as a JSON object (non-finite values as ``null``)."""
        return json.dumps(
            {
                k: (v if isinstance(v, int) or math.isfinite(v) else None)
                for k, v in self.as_dict().items()
            }
        )


@njit(cache=True)
def trapezoid_metrics(t: np.ndarray, e: np.ndarray) -> tuple[float, float, float, float, float]:
    """Trapezoid-rule IAE, ISE, ITAE, ITSE and max ``|e|`` of samples ``(t_k, e_k)``.

    Parameters
    ----------
    t : numpy.ndarray
        Sample times [s], non-decreasing.
    e : numpy.ndarray
        Errors at those times [Pa], same length.

    Returns
    -------
    tuple of float
        ``(iae [Pa*s], ise [Pa^2*s], itae [Pa*s^2], itse [Pa^2*s^2], max|e| [Pa])``;
        non-finite errors propagate (a NaN error makes every index NaN).  Fewer than two
        samples give zero integrals.
    """
    iae = 0.0
    ise = 0.0
    itae = 0.0
    itse = 0.0
    n = e.shape[0]
    if n == 0:
        return iae, ise, itae, itse, 0.0
    a_prev = abs(e[0])
    s_prev = e[0] * e[0]
    max_abs = a_prev
    for k in range(1, n):
        a = abs(e[k])
        s = e[k] * e[k]
        half_dt = 0.5 * (t[k] - t[k - 1])
        iae += half_dt * (a_prev + a)
        ise += half_dt * (s_prev + s)
        itae += half_dt * (t[k - 1] * a_prev + t[k] * a)
        itse += half_dt * (t[k - 1] * s_prev + t[k] * s)
        if a > max_abs or a != a:  # a NaN sticks
            max_abs = a
        a_prev = a
        s_prev = s
    return iae, ise, itae, itse, max_abs


def error_metrics(t: np.ndarray, e: np.ndarray) -> ErrorMetrics:
    """Compute the trapezoid-rule performance indices of an error record.

    Parameters
    ----------
    t : array_like
        Sample times [s], 1-D, non-decreasing.
    e : array_like
        Error samples ``r - y`` [Pa], same shape as ``t``.

    Returns
    -------
    ErrorMetrics
        IAE, ISE, ITAE, ITSE, max ``|e|`` and the sample count.

    Raises
    ------
    ValueError
        If the arrays are not 1-D of equal length, or ``t`` decreases or is not finite.
    """
    t = np.ascontiguousarray(t, dtype=np.float64)
    e = np.ascontiguousarray(e, dtype=np.float64)
    if t.ndim != 1 or e.shape != t.shape:
        raise ValueError(f"t, e: must be 1-D of equal length (got {t.shape} and {e.shape})")
    if not np.all(np.isfinite(t)):
        raise ValueError("t: must be finite")
    if np.any(np.diff(t) < 0.0):
        raise ValueError("t: must be non-decreasing")
    iae, ise, itae, itse, max_abs = trapezoid_metrics(t, e)
    return ErrorMetrics(iae, ise, itae, itse, max_abs, int(t.size))
