"""The error of an invalid plant description (every number in one is checked with
:func:`sftb_sim.validation.finite_float`)."""

from __future__ import annotations

__all__ = ["DescriptionError"]


class DescriptionError(ValueError):
    """A plant description breaks a rule; the message names the file, the element and the rule."""
