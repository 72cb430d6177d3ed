"""A validated plant chain: its elements, the rules of their values, and
:class:`ChainDescription`, from which :class:`sftb_sim.chain.model.ChainModel` builds models.

:mod:`sftb_sim.chain.schema` reads a description from YAML and checks its structure; the
rules here check the values of the parameters and the signals of a trial.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from sftb_sim.chain.errors import DescriptionError
from sftb_sim.chain.signals import DisturbanceSignal, PeriodicDisturbance, StepDisturbance
from sftb_sim.plant import PLAUSIBLE_FACTOR, PLAUSIBLE_RANGES
from sftb_sim.validation import finite_float

if TYPE_CHECKING:
    from sftb_sim.chain.model import ChainModel

__all__ = [
    "GROUND",
    "ROLES",
    "SENSOR_KINDS",
    "Actuator",
    "Body",
    "ChainDescription",
    "Disturbance",
    "Link",
    "LoadCell",
    "Parameter",
    "Sensor",
    "check_role",
    "check_signal",
    "plausible_range",
]

GROUND = "ground"
"""Reserved end name: the fixed frame."""

SENSOR_KINDS = ("capacitive", "resistive")
"""Load-cell kinds: ``K s/(s + p)`` (no steady state) and ``K p/(s + p)`` (unit DC gain)."""

ROLES: dict[str, tuple[str, bool]] = {
    "mass": ("kg", False),
    "spring rate": ("N/m", False),
    "damping": ("N*s/m", True),
    "area": ("m^2", False),
    "displacement actuator gain": ("m/V", False),
    "force actuator gain": ("N/V", False),
    "sensor gain": ("1", False),
    "sensor pole": ("rad/s", False),
    "noise variance": ("Pa^2", True),
}
"""Role of a quantity -> (unit, zero allowed). Every value must be finite and > 0 (>= 0 where
zero is allowed)."""


# ----------------------------------------------------------------------------------------------
# Elements


@dataclass(frozen=True)
class Parameter:
    """A named parameter: nominal value, unit, note, and the role it plays."""

    name: str
    value: float
    unit: str
    role: str
    """Role (a key of :data:`ROLES`) of every quantity that names it."""
    note: str = ""


@dataclass(frozen=True)
class Body:
    """A rigid body; ``mass`` is a parameter name or a constant [kg]."""

    name: str
    mass: str | float


@dataclass(frozen=True)
class Link:
    """A spring (rate [N/m]) or damper (rate [N*s/m]); its force is ``rate*(x_a - x_b)``."""

    name: str
    kind: str
    """``"spring"`` or ``"damper"``."""
    rate: str | float
    between: tuple[str, str]


@dataclass(frozen=True)
class Actuator:
    """The input: a displacement end (gain [m/V]) or a force on a body (gain [N/V])."""

    name: str
    kind: str
    gain: str | float
    body: str | None = None
    """The body a force actuator pushes (None for a displacement actuator)."""


@dataclass(frozen=True)
class LoadCell:
    """The output: the force in ``spring`` divided by ``area`` [m^2], in Pa."""

    spring: str
    area: str | float


@dataclass(frozen=True)
class Sensor:
    """Load-cell dynamics: kind, gain K [1], pole p [rad/s], noise variance [Pa^2]."""

    kind: str
    gain: str | float
    pole: str | float
    noise_variance: str | float


@dataclass(frozen=True)
class Disturbance:
    """A disturbance input w: a compression [m] added in a spring, or a force [N] on a body."""

    name: str
    kind: str
    """``"displacement"`` (in ``target``, a spring) or ``"force"`` (on ``target``, a body)."""
    target: str
    signal: str
    """``"step"`` or ``"periodic"``: the signal this input takes in a trial."""
    nominal: DisturbanceSignal
    """The signal of the rig's nominal trial."""
    max_rpm: float | None = None
    """Periodic inputs: the largest rotation rate [1/min] the signal may have."""


def check_role(where: str, value: float, role: str) -> None:
    """Check a value against the rule of its role (:data:`ROLES`).

    Raises
    ------
    DescriptionError
        Naming ``where``, if the value is not finite or not > 0 (>= 0 where allowed).
    """
    unit, zero_ok = ROLES[role]
    if not (math.isfinite(value) and (value >= 0.0 if zero_ok else value > 0.0)):
        rule = ">= 0" if zero_ok else "> 0"
        raise DescriptionError(
            f"{where}: a {role} must be finite and {rule} {unit} (got {value!r})"
        )


#: Upper bound of a role whose nominal value is 0 (no factor to scale): the SFTB's widest
#: Table 1 range of that role.
_ZERO_NOMINAL_CAP = {
    "damping": PLAUSIBLE_RANGES["b2"][1],
    "noise variance": PLAUSIBLE_RANGES["noise_variance"][1],
}


def plausible_range(parameter: Parameter) -> tuple[float, float]:
    """Accepted range (inclusive) of a model value, in the parameter's unit.

    Within :data:`sftb_sim.plant.PLAUSIBLE_FACTOR` of the description's nominal value either
    way (as the SFTB's fields around Table 1); 0 is allowed where the role allows it, and a
    role whose nominal value is 0 is capped at the SFTB's widest range of that role.

    Parameters
    ----------
    parameter
        The description's parameter (nominal value and role).
    """
    nominal, zero_ok = parameter.value, ROLES[parameter.role][1]
    if nominal == 0.0:
        return 0.0, _ZERO_NOMINAL_CAP[parameter.role]
    return (0.0 if zero_ok else nominal / PLAUSIBLE_FACTOR), nominal * PLAUSIBLE_FACTOR


def _check_plausible(where: str, value: float, parameter: Parameter) -> None:
    low, high = plausible_range(parameter)
    if not low <= value <= high:
        raise DescriptionError(
            f"{where}: must lie in [{low:g}, {high:g}] {parameter.unit}, within a factor "
            f"{PLAUSIBLE_FACTOR:g} of the nominal {parameter.value:g} (got {value!r})"
        )


def check_signal(disturbance: Disturbance, signal: DisturbanceSignal) -> None:
    """Check that a disturbance input takes ``signal``: its kind, and ``rpm <= max_rpm``.

    Raises
    ------
    DescriptionError
        Naming the input, if the signal does not fit it.
    """
    where = f"disturbance {disturbance.name!r}"
    expected = StepDisturbance if disturbance.signal == "step" else PeriodicDisturbance
    if not isinstance(signal, expected):
        raise DescriptionError(
            f"{where}: takes a {disturbance.signal} signal ({expected.__name__}), "
            f"got {type(signal).__name__}"
        )
    if isinstance(signal, PeriodicDisturbance) and signal.rpm > disturbance.max_rpm:
        raise DescriptionError(
            f"{where}: rpm must be <= max_rpm = {disturbance.max_rpm:g} 1/min (got {signal.rpm!r})"
        )


# ----------------------------------------------------------------------------------------------
# Descriptions and models


@dataclass(frozen=True)
class ChainDescription:
    """A validated plant description (see the module docstring); build models with :meth:`model`."""

    name: str
    description: str
    channels: tuple[str, ...]
    parameters: dict[str, Parameter]
    bodies: tuple[Body, ...]
    springs: tuple[Link, ...]
    dampers: tuple[Link, ...]
    actuator: Actuator
    load_cell: LoadCell
    sensor: Sensor
    disturbances: tuple[Disturbance, ...]
    controller: dict[str, float] = field(default_factory=dict)
    """Nominal PI gains ``{"kp" [V/Pa], "ki" [V/(Pa*s)]}`` (empty when the file has none)."""
    trial: dict[str, float] = field(default_factory=dict)
    """Nominal trial ``{"reference_pa" [Pa], "duration_s" [s]}`` (empty when none)."""
    source: str = field(default="<description>", compare=False)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """Names of the parameters, in file order."""
        return tuple(self.parameters)

    def nominal_values(self) -> dict[str, float]:
        """The nominal value of every parameter (parameter name -> value in its unit)."""
        return {name: p.value for name, p in self.parameters.items()}

    def nominal_disturbances(self) -> dict[str, DisturbanceSignal]:
        """The signal of each disturbance input in the rig's nominal trial (name -> signal)."""
        return {d.name: d.nominal for d in self.disturbances}

    def model(self, values: Mapping[str, float] | None = None) -> ChainModel:
        """A model with the nominal values, some of them replaced by ``values``.

        Parameters
        ----------
        values
            Parameter name -> value (in the parameter's unit).

        Returns
        -------
        ChainModel
            The validated model.

        Raises
        ------
        DescriptionError
            On an unknown name or a value that breaks its role's rule.
        """
        from sftb_sim.chain.model import ChainModel  # the model is built on the description

        return ChainModel(self, self.nominal_values()).replace(**dict(values or {}))

    def checked_values(self, values: Mapping[str, float]) -> dict[str, float]:
        """A value for every parameter, each checked against its role and plausible range.

        Parameters
        ----------
        values
            Parameter name -> value (in the parameter's unit), one for every parameter.

        Returns
        -------
        dict
            Parameter name -> value as a float, in file order.

        Raises
        ------
        DescriptionError
            If a parameter is missing or unknown, or a value breaks its role's rule.
        """
        known = self.parameters
        unknown = sorted(set(values) - set(known))
        missing = [name for name in known if name not in values]
        if unknown or missing:
            raise DescriptionError(
                f"{self.name}: "
                + (f"unknown parameter {', '.join(unknown)}; " if unknown else "")
                + (f"missing {', '.join(missing)}; " if missing else "")
                + f"(parameters: {', '.join(known)})"
            )
        checked = {}
        for name, parameter in known.items():
            value = finite_float(f"{self.name}: {name}", values[name], DescriptionError)
            check_role(f"{self.name}: {name}", value, parameter.role)
            _check_plausible(f"{self.name}: {name}", value, parameter)
            checked[name] = value
        return checked

    def check_signals(
        self, signals: Mapping[str, DisturbanceSignal] | None
    ) -> dict[str, DisturbanceSignal]:
        """The signals of a trial, checked against the disturbance inputs, by input name
        (absent inputs stay at zero).

        Raises
        ------
        DescriptionError
            On an unknown input, or a signal of the wrong kind or beyond its ``max_rpm``.
        """
        signals = dict(signals or {})
        inputs = {d.name: d for d in self.disturbances}
        unknown = sorted(set(signals) - set(inputs))
        if unknown:
            raise DescriptionError(
                f"{self.name}: unknown disturbance {', '.join(unknown)} "
                f"(inputs: {', '.join(inputs) or 'none'})"
            )
        for name, signal in signals.items():
            check_signal(inputs[name], signal)
        return signals
