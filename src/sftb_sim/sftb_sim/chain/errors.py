"""The error of an invalid plant description, and the check of a number every part of a
description (parameters, settings, disturbance signals) goes through."""

from __future__ import annotations

import math
import numbers
from typing import Any

__all__ = ["DescriptionError", "finite"]


class DescriptionError(ValueError):
    """A plant description breaks a rule; the message names the file, the element and the rule."""


def finite(name: str, value: Any) -> float:
    """``value`` as a float if it is a finite real number (not a bool).

    Parameters
    ----------
    name
        Name of the value, used in the error message.
    value
        The value to check.

    Raises
    ------
    DescriptionError
        If ``value`` is not a real number or not finite.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise DescriptionError(f"{name}: must be a real number (got {value!r})")
    if not math.isfinite(float(value)):
        raise DescriptionError(f"{name}: must be finite (got {value!r})")
    return float(value)
