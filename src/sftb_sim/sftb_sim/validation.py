"""The one check of a number from outside (a parameter, a file, a message) and its report
counterpart (pure): every package validates with these."""

from __future__ import annotations

import math
from typing import Any


def finite_float(name: str, value: Any, error: type[ValueError] = ValueError) -> float:
    """Return ``value`` as a finite float, or raise ``error`` naming ``name`` and the rule.

    Anything ``float()`` converts is accepted except ``bool`` (``True`` is not a number of
    this domain, e.g. ``kp: true`` in a parameter file).

    Parameters
    ----------
    name
        Field name used in the message.
    value
        The value to check.
    error
        Exception class to raise (a ValueError subclass of the caller's domain).
    """
    if isinstance(value, bool):
        raise error(f"{name}: must be a real number (got {value!r})")
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise error(f"{name}: must be a real number (got {value!r})") from None
    if not math.isfinite(out):
        raise error(f"{name}: must be finite (got {value!r})")
    return out


def finite_or_none(value: float | None) -> float | None:
    """``value`` as a float for a report, or None when it is missing or not finite (JSON
    has no NaN or infinity)."""
    if value is None or not math.isfinite(value):
        return None
    return float(value)
