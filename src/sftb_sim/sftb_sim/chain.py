"""Plant description files: lumped mass-spring-damper chains as YAML, their models and twin.

A description file (``sftb_sim/models/*.yaml``) names the bodies of a mechanism, the springs and
dampers between two bodies or from a body to ground, the actuator, the spring whose force the
load cell reads, the load cell's dynamics and optional disturbance inputs. From it
:class:`ChainModel` builds the state-space model (physical and scaled, with or without the
load cell), the analytic derivatives ``dA/dp, dB/dp, dC/dp`` of every named parameter, and
:class:`ChainTwin` samples it exactly like :class:`sftb_sim.twin_core.DiscreteTwin` samples
the SFTB (zero-order hold, command delay, seeded noise), with the disturbances generated
exactly between samples.

Schema (every key is checked; unknown keys, names and references are errors)::

    model: NAME                         # identifier
    description: TEXT                   # optional
    channels: [NAME, ...]               # optional: identical, independent copies of the chain
                                        # (default [NAME of the model])
    parameters:                         # every quantity below names one of these
      NAME: {value: NUMBER, unit: UNIT, note: TEXT}     # note optional
    bodies:
      - {name: NAME, mass: QTY}                         # kg, > 0
    springs:
      - {name: NAME, rate: QTY, between: [END, END]}    # N/m, > 0
    dampers:                                            # optional
      - {name: NAME, rate: QTY, between: [END, END]}    # N*s/m, >= 0
    actuator:                           # input u [V]
      {name: NAME, kind: displacement, gain: QTY}       # m/V: displaces the actuator END of
                                                        # its springs by gain*u (e.g. a cam)
      {name: NAME, kind: force, body: BODY, gain: QTY}  # N/V: force gain*u on BODY
    load_cell: {spring: SPRING, area: QTY}              # output: spring force / area [Pa], m^2
    sensor:                             # load-cell dynamics, sensed pressure [Pa]
      {kind: capacitive | resistive, gain: QTY, pole: QTY, noise_variance: QTY}
                                        # capacitive K s/(s + p); resistive K p/(s + p);
                                        # K [1] > 0, p [rad/s] > 0, noise variance [Pa^2] >= 0
    disturbances:                                       # optional inputs w
      - {name: NAME, kind: displacement, spring: SPRING, ...}  # w [m] adds to the compression
      - {name: NAME, kind: force, body: BODY, ...}             # w [N] pushes BODY down
        # ... signal: step,     nominal: {time_s: T, height: H}
        # ... signal: periodic, max_rpm: R, nominal: {rpm: N, amplitude: A, phase_rad: PHI}
    controller: {kp: KP, ki: KI}        # optional: the rig's nominal PI gains [V/Pa], [V/(Pa*s)]
    trial: {reference_pa: R, duration_s: T}  # optional: its disturbance-rejection trial

A QTY is a parameter name or a number (a fixed constant, without derivative). An END is a
body, ``ground`` or (springs only) the displacement actuator. Displacements are positive
downwards and the force of a spring ``between: [a, b]`` is ``rate * (x_a - x_b)`` (its
compression when ``a`` lies above ``b``); the load cell reads that force. A parameter plays
one role (it may serve several elements in it) and its unit must be that role's (``kg``,
``N/m``, ``N*s/m``, ``m^2``, ``m/V``, ``N/V``, ``1``, ``rad/s``, ``Pa^2``; :data:`ROLES`).

Rules of a valid description (:class:`DescriptionError` names the element and the rule):
unique identifiers (element names share one namespace; ``ground`` is reserved; duplicate YAML
keys are errors); every reference resolves; every parameter is used; values are physical
(finite; masses, spring rates, areas, gains and poles > 0; dampers and noise variance >= 0);
every body has an element attached, and every body is coupled through springs and dampers to
the actuator and to the load cell; every body has a spring path to ground or to the
displacement actuator (so its static position is defined); the load-cell spring carries a
static force and does not touch the actuator (no feedthrough); disturbances do not act in the
load-cell spring.

State and scaling as in :mod:`sftb_sim.plant`: ``x = [positions [m] of the bodies in file
order, their velocities [m/s]]``, then the load-cell state [Pa*s]. Scaled models use the
similarity ``x = state_scale * z`` with each displacement scaled by its static value at the
output pressure :data:`sftb_sim.plant.REFERENCE_PRESSURE_PA` and each velocity by that times
``sqrt(K_ii/m_i)``, computed as :func:`sftb_sim.plant.plant_scale` does. The shipped SFTB
file reproduces :func:`sftb_sim.plant.physical_state_space`, its derivatives and
:func:`sftb_sim.plant.plant_with_sensor` bit for bit (``tests/unit/test_chain.py``).
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sftb_sim.plant import (
    PLAUSIBLE_FACTOR,
    PLAUSIBLE_RANGES,
    REFERENCE_PRESSURE_PA,
    PlantParameters,
    StateSpace,
    _RosYamlLoader,
    discretize_zoh,
    sensor_state_space,
    series,
)
from sftb_sim.twin_core import (
    SampledTwin,
)

__all__ = [
    "GROUND",
    "MODEL_DIR",
    "ROLES",
    "SENSOR_KINDS",
    "Actuator",
    "Body",
    "ChainDescription",
    "ChainModel",
    "ChainTwin",
    "DescriptionError",
    "Disturbance",
    "DisturbanceSignal",
    "Link",
    "LoadCell",
    "Parameter",
    "PeriodicDisturbance",
    "Sensor",
    "StepDisturbance",
    "builtin_models",
    "channel_noise_seed",
    "description_from_text",
    "fill_signal_msg",
    "load_description",
    "parse_description",
    "read_document",
    "signal_from_msg",
    "signals_from_msgs",
]

MODEL_DIR = Path(__file__).resolve().parent / "models"
"""Folder of the description files shipped with the package (``sftb.yaml``, ``rftb.yaml``)."""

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

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_ACTUATOR_KINDS = ("displacement", "force")
_SIGNALS = ("step", "periodic")
_NOMINAL_KEYS = {"step": ("time_s", "height"), "periodic": ("rpm", "amplitude", "phase_rad")}
_TOP_KEYS = {
    "model": True, "description": False, "channels": False, "parameters": True,
    "bodies": True, "springs": True, "dampers": False, "actuator": True, "load_cell": True,
    "sensor": True, "disturbances": False, "controller": False, "trial": False,
}  # fmt: skip


class DescriptionError(ValueError):
    """A plant description breaks a rule; the message names the file, the element and the rule."""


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


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise DescriptionError(f"{name}: must be a real number (got {value!r})")
    if not math.isfinite(float(value)):
        raise DescriptionError(f"{name}: must be finite (got {value!r})")
    return float(value)


@dataclass(frozen=True)
class StepDisturbance:
    """A step of size ``height`` (m or N) from ``time_s`` [s] on (e.g. a sample entering the nip).

    The step acts from the first sample at or after ``time_s`` (samples ``k`` with
    ``k * period_ns >= round(time_s * 1e9)``), constant over the following holds.
    """

    time_s: float
    height: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "time_s", _finite("time_s", self.time_s))
        object.__setattr__(self, "height", _finite("height", self.height))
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
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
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


# ----------------------------------------------------------------------------------------------
# Reading and validation


class _Loader(_RosYamlLoader):
    """The ROS-style YAML loader (floats such as ``1e9``) that rejects duplicate keys."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise DescriptionError(
                    f"line {key_node.start_mark.line + 1}: duplicate key {key!r} "
                    "(names must be unique)"
                )
            seen.add(key)
        return super().construct_mapping(node, deep)


def _mapping(where: str, value: Any, required: Sequence[str], optional: Sequence[str]) -> dict:
    if not isinstance(value, dict):
        raise DescriptionError(f"{where}: must be a mapping (got {type(value).__name__})")
    unknown = sorted(set(map(str, value)) - set(required) - set(optional))
    if unknown:
        raise DescriptionError(
            f"{where}: unknown key {', '.join(unknown)} "
            f"(allowed: {', '.join((*required, *optional))})"
        )
    missing = [key for key in required if key not in value]
    if missing:
        raise DescriptionError(f"{where}: missing {', '.join(missing)}")
    return value


def _identifier(where: str, value: Any) -> str:
    if not isinstance(value, str) or not _NAME.match(value):
        raise DescriptionError(
            f"{where}: must be an identifier [A-Za-z_][A-Za-z0-9_]* (got {value!r})"
        )
    return value


def _list(where: str, value: Any) -> list:
    if not isinstance(value, list):
        raise DescriptionError(f"{where}: must be a list (got {type(value).__name__})")
    return value


class _Parser:
    """Builds a :class:`ChainDescription` from a YAML document, checking every rule."""

    def __init__(self, document: Any) -> None:
        self.doc = _mapping(
            "description",
            document,
            [k for k, req in _TOP_KEYS.items() if req],
            [k for k, req in _TOP_KEYS.items() if not req],
        )
        self.names: dict[str, str] = {}  # element name -> what it is
        self.uses: dict[str, list[tuple[str, str]]] = {}  # parameter -> [(element, role)]
        self.parameters = self._parameters()

    def _declare(self, where: str, name: Any, what: str) -> str:
        name = _identifier(f"{where}: name", name)
        if name == GROUND:
            raise DescriptionError(f"{where}: name {GROUND!r} is reserved for the fixed frame")
        if name in self.names:
            raise DescriptionError(
                f"{what} {name!r}: duplicate name (already used by a {self.names[name]})"
            )
        self.names[name] = what
        return name

    def _parameters(self) -> dict[str, dict]:
        entries = self.doc["parameters"]
        if not isinstance(entries, dict) or not entries:
            raise DescriptionError("parameters: must be a non-empty mapping of NAME: {value, unit}")
        out = {}
        for name, entry in entries.items():
            where = f"parameter {name!r}"
            _identifier(where, name)
            _mapping(where, entry, ("value", "unit"), ("note",))
            if not isinstance(entry["unit"], str):
                raise DescriptionError(f"{where}: unit must be a string (got {entry['unit']!r})")
            out[name] = {
                "value": _finite(f"{where}: value", entry["value"]),
                "unit": entry["unit"],
                "note": str(entry.get("note", "")),
            }
        return out

    def quantity(self, element: str, key: str, value: Any, role: str) -> str | float:
        """A parameter reference (checked later against the role) or a checked constant."""
        where = f"{element}: {key}"
        if isinstance(value, str):
            if value not in self.parameters:
                raise DescriptionError(f"{where}: unknown parameter {value!r}")
            self.uses.setdefault(value, []).append((element, role))
            return value
        number = _finite(where, value)
        _check_role(where, number, role)
        return number

    def parse(self, source: str) -> ChainDescription:
        doc = self.doc
        model = _identifier("model", doc["model"])
        bodies = self._bodies()
        body_names = {b.name for b in bodies}
        actuator_raw = _mapping("actuator", doc["actuator"], ("name", "kind", "gain"), ("body",))
        actuator_name = self._declare("actuator", actuator_raw["name"], "actuator")
        if actuator_raw["kind"] not in _ACTUATOR_KINDS:
            raise DescriptionError(
                f"actuator {actuator_name!r}: kind must be one of {', '.join(_ACTUATOR_KINDS)} "
                f"(got {actuator_raw['kind']!r})"
            )
        springs = self._links("springs", "spring", doc["springs"], body_names, actuator_raw)
        dampers = self._links("dampers", "damper", doc.get("dampers", []), body_names, None)
        actuator = self._actuator(actuator_raw, actuator_name, body_names, springs)
        spring_names = {s.name: s for s in springs}
        load_cell = self._load_cell(spring_names, actuator)
        sensor = self._sensor()
        disturbances = self._disturbances(spring_names, body_names, load_cell)
        channels = self._channels(model)
        parameters = self._resolve_parameters()
        controller = self._settings("controller", {"kp": True, "ki": True})
        trial = self._settings("trial", {"reference_pa": False, "duration_s": False})
        description = ChainDescription(
            name=model,
            description=str(doc.get("description", "")),
            channels=channels,
            parameters=parameters,
            bodies=bodies,
            springs=springs,
            dampers=dampers,
            actuator=actuator,
            load_cell=load_cell,
            sensor=sensor,
            disturbances=disturbances,
            controller=controller,
            trial=trial,
            source=source,
        )
        _check_topology(description)
        description.model().state_scale()  # the load cell carries a static force
        return description

    def _bodies(self) -> tuple[Body, ...]:
        items = _list("bodies", self.doc["bodies"])
        if not items:
            raise DescriptionError("bodies: at least one body is needed")
        out = []
        for i, item in enumerate(items):
            _mapping(f"bodies[{i}]", item, ("name", "mass"), ())
            name = self._declare(f"bodies[{i}]", item["name"], "body")
            out.append(Body(name, self.quantity(f"body {name!r}", "mass", item["mass"], "mass")))
        return tuple(out)

    def _links(
        self,
        section: str,
        kind: str,
        items: Any,
        bodies: set[str],
        actuator: dict | None,
    ) -> tuple[Link, ...]:
        role = "spring rate" if kind == "spring" else "damping"
        drive = (
            actuator["name"]
            if actuator is not None and actuator.get("kind") == "displacement"
            else None
        )
        out = []
        for i, item in enumerate(_list(section, items)):
            _mapping(f"{section}[{i}]", item, ("name", "rate", "between"), ())
            name = self._declare(f"{section}[{i}]", item["name"], kind)
            where = f"{kind} {name!r}"
            ends = item["between"]
            if not isinstance(ends, list) or len(ends) != 2:
                raise DescriptionError(
                    f"{where}: between must be a list of two ends (got {ends!r})"
                )
            allowed = [*sorted(bodies), GROUND, *([drive] if drive else [])]
            for end in ends:
                if end not in allowed:
                    hint = ""
                    if self.names.get(end) == "actuator":
                        hint = (
                            " (a force actuator has no end: it pushes its body)"
                            if actuator is not None
                            else " (a damper cannot attach to the actuator: it would need du/dt)"
                        )
                    raise DescriptionError(
                        f"{where}: between: unknown end {end!r}{hint} "
                        f"(expected one of {', '.join(allowed)})"
                    )
            if ends[0] == ends[1]:
                raise DescriptionError(f"{where}: between: both ends are {ends[0]!r}")
            if not set(ends) & bodies:
                raise DescriptionError(f"{where}: between: must attach to at least one body")
            rate = self.quantity(where, "rate", item["rate"], role)
            out.append(Link(name, kind, rate, (ends[0], ends[1])))
        return tuple(out)

    def _actuator(
        self, raw: dict, name: str, bodies: set[str], springs: tuple[Link, ...]
    ) -> Actuator:
        where = f"actuator {name!r}"
        kind = raw["kind"]
        if kind == "displacement":
            if "body" in raw:
                raise DescriptionError(
                    f"{where}: a displacement actuator has no body: attach springs to {name!r}"
                )
            if not any(name in s.between for s in springs):
                raise DescriptionError(
                    f"{where}: not connected to anything (no spring attaches to {name!r})"
                )
            gain = self.quantity(where, "gain", raw["gain"], "displacement actuator gain")
            return Actuator(name, kind, gain)
        body = raw.get("body")
        if body not in bodies:
            raise DescriptionError(f"{where}: body: unknown body {body!r} (a force needs a body)")
        gain = self.quantity(where, "gain", raw["gain"], "force actuator gain")
        return Actuator(name, kind, gain, body)

    def _load_cell(self, springs: dict[str, Link], actuator: Actuator) -> LoadCell:
        raw = _mapping("load_cell", self.doc["load_cell"], ("spring", "area"), ())
        spring = springs.get(raw["spring"])
        if spring is None:
            raise DescriptionError(f"load_cell: spring: unknown spring {raw['spring']!r}")
        if actuator.name in spring.between:
            raise DescriptionError(
                f"load_cell: spring {spring.name!r} attaches to the actuator {actuator.name!r} "
                "(the output would feed through from the input)"
            )
        return LoadCell(spring.name, self.quantity("load_cell", "area", raw["area"], "area"))

    def _sensor(self) -> Sensor:
        raw = _mapping("sensor", self.doc["sensor"], ("kind", "gain", "pole", "noise_variance"), ())
        if raw["kind"] not in SENSOR_KINDS:
            raise DescriptionError(
                f"sensor: kind must be one of {', '.join(SENSOR_KINDS)} (got {raw['kind']!r})"
            )
        return Sensor(
            raw["kind"],
            self.quantity("sensor", "gain", raw["gain"], "sensor gain"),
            self.quantity("sensor", "pole", raw["pole"], "sensor pole"),
            self.quantity("sensor", "noise_variance", raw["noise_variance"], "noise variance"),
        )

    def _disturbances(
        self, springs: dict[str, Link], bodies: set[str], load_cell: LoadCell
    ) -> tuple[Disturbance, ...]:
        out = []
        for i, item in enumerate(_list("disturbances", self.doc.get("disturbances", []))):
            raw = _mapping(
                f"disturbances[{i}]", item, ("name", "kind", "signal", "nominal"),
                ("spring", "body", "max_rpm"),
            )  # fmt: skip
            name = self._declare(f"disturbances[{i}]", raw["name"], "disturbance")
            where = f"disturbance {name!r}"
            kind = raw["kind"]
            if kind == "displacement":
                target = raw.get("spring")
                if target not in springs or "body" in raw:
                    raise DescriptionError(
                        f"{where}: a displacement disturbance needs 'spring:' naming a spring "
                        f"(got spring {target!r})"
                    )
                if target == load_cell.spring:
                    raise DescriptionError(
                        f"{where}: cannot act in the load-cell spring {target!r} "
                        "(the output would feed through from the disturbance)"
                    )
            elif kind == "force":
                target = raw.get("body")
                if target not in bodies or "spring" in raw:
                    raise DescriptionError(
                        f"{where}: a force disturbance needs 'body:' naming a body "
                        f"(got body {target!r})"
                    )
            else:
                raise DescriptionError(
                    f"{where}: kind must be displacement or force (got {kind!r})"
                )
            signal = raw["signal"]
            if signal not in _SIGNALS:
                raise DescriptionError(
                    f"{where}: signal must be one of {', '.join(_SIGNALS)} (got {signal!r})"
                )
            nominal_raw = _mapping(f"{where}: nominal", raw["nominal"], _NOMINAL_KEYS[signal], ())
            max_rpm = None
            try:
                if signal == "step":
                    if "max_rpm" in raw:
                        raise DescriptionError("max_rpm: only periodic disturbances have one")
                    nominal: DisturbanceSignal = StepDisturbance(**nominal_raw)
                else:
                    max_rpm = _finite("max_rpm", raw.get("max_rpm"))
                    if not max_rpm > 0.0:
                        raise DescriptionError(f"max_rpm: must be > 0 1/min (got {max_rpm!r})")
                    nominal = PeriodicDisturbance(**nominal_raw)
            except DescriptionError as exc:
                raise DescriptionError(f"{where}: {exc}") from None
            disturbance = Disturbance(name, kind, target, signal, nominal, max_rpm)
            _check_signal(disturbance, nominal)
            out.append(disturbance)
        return tuple(out)

    def _channels(self, model: str) -> tuple[str, ...]:
        if "channels" not in self.doc:
            return (model,)
        items = _list("channels", self.doc["channels"])
        if not items:
            raise DescriptionError("channels: at least one channel is needed")
        names = [_identifier(f"channels[{i}]", c) for i, c in enumerate(items)]
        if len(set(names)) != len(names):
            raise DescriptionError(f"channels: duplicate channel name in {names}")
        return tuple(names)

    def _settings(self, section: str, zero_ok: dict[str, bool]) -> dict[str, float]:
        """An optional mapping of finite numbers, each > 0 (>= 0 where ``zero_ok``)."""
        if section not in self.doc:
            return {}
        raw = _mapping(section, self.doc[section], tuple(zero_ok), ())
        out = {}
        for key, zero in zero_ok.items():
            value = _finite(f"{section}: {key}", raw[key])
            if not (value >= 0.0 if zero else value > 0.0):
                rule = ">= 0" if zero else "> 0"
                raise DescriptionError(f"{section}: {key} must be {rule} (got {value!r})")
            out[key] = value
        return out

    def _resolve_parameters(self) -> dict[str, Parameter]:
        out = {}
        for name, entry in self.parameters.items():
            uses = self.uses.get(name)
            if not uses:
                raise DescriptionError(f"parameter {name!r}: not used by any element")
            first_element, role = uses[0]
            for element, other in uses:
                if other != role:
                    raise DescriptionError(
                        f"parameter {name!r}: used as the {role} of {first_element} and as the "
                        f"{other} of {element} (one parameter, one role)"
                    )
            unit = ROLES[role][0]
            if entry["unit"] != unit:
                raise DescriptionError(
                    f"parameter {name!r}: unit {entry['unit']!r} does not fit its use as the "
                    f"{role} of {first_element} (expected {unit!r})"
                )
            _check_role(f"parameter {name!r}", entry["value"], role)
            out[name] = Parameter(name, entry["value"], entry["unit"], role, entry["note"])
        return out


def _check_role(where: str, value: float, role: str) -> None:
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


def _check_signal(disturbance: Disturbance, signal: DisturbanceSignal) -> None:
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


def _components(nodes: Iterable[str], edges: Iterable[tuple[str, str]]) -> dict[str, int]:
    """Connected component index of each node (union-find over the edges)."""
    parent = {n: n for n in nodes}

    def root(n: str) -> str:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for a, b in edges:
        parent[root(a)] = root(b)
    roots: dict[str, int] = {}
    return {n: roots.setdefault(root(n), len(roots)) for n in parent}


def _check_topology(d: ChainDescription) -> None:
    """Dangling bodies, coupling to the actuator and to the load cell, static determinacy."""
    links = (*d.springs, *d.dampers)
    bodies = [b.name for b in d.bodies]
    for body in bodies:
        attached = any(body in link.between for link in links) or d.actuator.body == body
        if not attached:
            raise DescriptionError(
                f"{d.source}: body {body!r}: dangling: not connected to anything "
                "(no spring, damper or actuator attaches to it)"
            )
    # Ground is a fixed frame: it couples nothing. The actuator's input enters at its node.
    nodes = [*bodies, d.actuator.name]
    coupled = _components(nodes, [link.between for link in links if GROUND not in link.between])
    if d.actuator.kind == "force":
        coupled[d.actuator.name] = coupled[d.actuator.body]
    cell = next(s for s in d.springs if s.name == d.load_cell.spring)
    cell_body = next(end for end in cell.between if end != GROUND)
    for body in bodies:
        if coupled[body] != coupled[d.actuator.name]:
            raise DescriptionError(
                f"{d.source}: body {body!r}: not coupled to the actuator {d.actuator.name!r} "
                "through springs and dampers (its motion cannot be driven)"
            )
        if coupled[body] != coupled[cell_body]:
            raise DescriptionError(
                f"{d.source}: body {body!r}: not coupled to the load cell {cell.name!r} "
                "(its motion cannot be sensed)"
            )
    anchors = {GROUND, d.actuator.name} if d.actuator.kind == "displacement" else {GROUND}
    static = _components([*bodies, *anchors], [s.between for s in d.springs])
    anchored = {static[a] for a in anchors}
    for body in bodies:
        if static[body] not in anchored:
            raise DescriptionError(
                f"{d.source}: body {body!r}: no spring path to ground or to a displacement "
                "actuator (its static position is undefined)"
            )


def parse_description(document: Any, source: str = "<description>") -> ChainDescription:
    """Build and validate a description from a parsed YAML document.

    Parameters
    ----------
    document
        The mapping of the schema in the module docstring.
    source
        Name used in error messages (e.g. the file path).

    Returns
    -------
    ChainDescription
        The validated description.

    Raises
    ------
    DescriptionError
        Naming the element and the rule it breaks.
    """
    try:
        return _Parser(document).parse(source)
    except DescriptionError as exc:
        message = str(exc)
        if message.startswith(source):
            raise
        raise DescriptionError(f"{source}: {message}") from None


def builtin_models() -> tuple[str, ...]:
    """Names of the description files shipped in :data:`MODEL_DIR` (without ``.yaml``)."""
    return tuple(sorted(p.stem for p in MODEL_DIR.glob("*.yaml")))


def read_document(path: str | Path) -> Any:
    """Parse a YAML file as description files are read: YAML 1.2 floats such as ``1e9`` (as
    ROS 2 reads them) and no duplicate keys.

    Parameters
    ----------
    path
        The file.

    Returns
    -------
    Any
        The document.

    Raises
    ------
    DescriptionError
        If the file is missing, is not valid YAML or repeats a key.
    """
    path = Path(path)
    if not path.is_file():
        raise DescriptionError(
            f"{path}: no such description file (shipped: {', '.join(builtin_models())})"
        )
    with open(path, encoding="utf-8") as stream:
        return _load_yaml(stream, str(path))


def _load_yaml(stream: Any, source: str) -> Any:
    """``yaml.load`` with :class:`_Loader`; errors become :class:`DescriptionError`s."""
    try:
        return yaml.load(stream, Loader=_Loader)
    except DescriptionError as exc:
        raise DescriptionError(f"{source}: {exc}") from None
    except yaml.YAMLError as exc:
        raise DescriptionError(f"{source}: not valid YAML: {exc}") from None


def description_from_text(text: str, source: str = "<description>") -> ChainDescription:
    """Parse and validate a description from its YAML text (as read by :func:`read_document`).

    Parameters
    ----------
    text
        The YAML text of a description file (e.g. as carried by ``sftb_msgs/ChainParameters``).
    source
        Name used in error messages.

    Returns
    -------
    ChainDescription

    Raises
    ------
    DescriptionError
        If the text is not valid YAML, repeats a key or breaks a rule.
    """
    return parse_description(_load_yaml(text, source), source)


def load_description(path_or_name: str | Path) -> ChainDescription:
    """Read a description file, or a shipped one by name (``"sftb"``, ``"rftb"``).

    Parameters
    ----------
    path_or_name
        A YAML file, or the name of one in :data:`MODEL_DIR`.

    Returns
    -------
    ChainDescription
        The validated description.

    Raises
    ------
    DescriptionError
        If the file is missing, is not valid YAML, or breaks a rule.
    """
    text = str(path_or_name)
    path = MODEL_DIR / f"{text}.yaml" if text in builtin_models() else Path(text)
    return parse_description(read_document(path), str(path))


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
        return ChainModel(self, self.nominal_values()).replace(**dict(values or {}))


class ChainModel:
    """The state-space model of a description at given parameter values.

    Parameters
    ----------
    description
        The plant description.
    values
        A value for every parameter of the description.

    Raises
    ------
    DescriptionError
        If a parameter is missing or unknown, or a value breaks its role's rule.
    """

    def __init__(self, description: ChainDescription, values: Mapping[str, float]) -> None:
        known = description.parameters
        unknown = sorted(set(values) - set(known))
        missing = [name for name in known if name not in values]
        if unknown or missing:
            raise DescriptionError(
                f"{description.name}: "
                + (f"unknown parameter {', '.join(unknown)}; " if unknown else "")
                + (f"missing {', '.join(missing)}; " if missing else "")
                + f"(parameters: {', '.join(known)})"
            )
        checked = {}
        for name, parameter in known.items():
            value = _finite(f"{description.name}: {name}", values[name])
            _check_role(f"{description.name}: {name}", value, parameter.role)
            _check_plausible(f"{description.name}: {name}", value, parameter)
            checked[name] = value
        self.description = description
        self.values: dict[str, float] = checked
        """Parameter name -> value (read only)."""
        self._physical: tuple[np.ndarray, ...] | None = None

    def __repr__(self) -> str:
        return f"ChainModel({self.description.name!r}, {self.values!r})"

    def replace(self, **values: float) -> ChainModel:
        """A validated copy with some parameter values changed (by parameter name)."""
        return ChainModel(self.description, {**self.values, **values})

    def value(self, quantity: str | float) -> float:
        """Value of a quantity: a parameter's value, or the constant itself."""
        return self.values[quantity] if isinstance(quantity, str) else float(quantity)

    # --- structure ------------------------------------------------------------------------

    @property
    def n_bodies(self) -> int:
        """Number of bodies (the mechanism has twice as many states)."""
        return len(self.description.bodies)

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the mechanism's states, with units."""
        names = [b.name for b in self.description.bodies]
        return (*(f"x_{n} [m]" for n in names), *(f"v_{n} [m/s]" for n in names))

    @property
    def noise_variance(self) -> float:
        """Variance of the sensor noise [Pa^2]."""
        return self.value(self.description.sensor.noise_variance)

    def _index(self) -> dict[str, int]:
        return {b.name: i for i, b in enumerate(self.description.bodies)}

    def _masses(self) -> np.ndarray:
        return np.array([self.value(b.mass) for b in self.description.bodies])

    def _pattern(self, ends: tuple[str, str]) -> np.ndarray:
        """``dK`` of a unit spring between ``ends`` (bodies only; other ends are fixed)."""
        index = self._index()
        n = self.n_bodies
        e = np.zeros(n)
        for end, sign in zip(ends, (1.0, -1.0), strict=True):
            if end in index:
                e[index[end]] = sign
        return np.outer(e, e)

    def _input_force(self, wrt: str | None = None) -> np.ndarray:
        """Force per volt on each body [N/V] or, with ``wrt``, its derivative by that parameter."""
        act = self.description.actuator
        index = self._index()
        f = np.zeros(self.n_bodies)
        if act.kind == "force":
            if wrt is None:
                f[index[act.body]] = self.value(act.gain)
            elif act.gain == wrt:
                f[index[act.body]] = 1.0
            return f
        gain = self.value(act.gain)
        for spring in self.description.springs:
            if act.name not in spring.between:
                continue
            body = index[next(end for end in spring.between if end != act.name)]
            rate = self.value(spring.rate)
            if wrt is None:
                f[body] += rate * gain
            else:
                f[body] += (gain if spring.rate == wrt else 0.0) + (
                    rate if act.gain == wrt else 0.0
                )
        return f

    def _cell(self) -> Link:
        return next(
            s for s in self.description.springs if s.name == self.description.load_cell.spring
        )

    def _output_pattern(self) -> np.ndarray:
        """Load-cell spring's compression per position: +1 at its first end, -1 at its second."""
        index = self._index()
        e = np.zeros(self.n_bodies)
        for end, sign in zip(self._cell().between, (1.0, -1.0), strict=True):
            if end in index:
                e[index[end]] = sign
        return e

    # --- models ---------------------------------------------------------------------------

    def physical_state_space(
        self, with_sensor: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Unscaled matrices, command u [V] to pressure [Pa] (or to sensed pressure).

        Parameters
        ----------
        with_sensor
            Append the load cell's state [Pa*s] and output the sensed pressure.

        Returns
        -------
        A, B, C, D
            Shapes (n, n), (n, 1), (1, n), (1, 1); ``n = 2 * n_bodies`` (+ 1 with the sensor).
        """
        if self._physical is None:
            d = self.description
            n = self.n_bodies
            stiffness = np.zeros((n, n))
            damping = np.zeros((n, n))
            for spring in d.springs:
                stiffness += self.value(spring.rate) * self._pattern(spring.between)
            for damper in d.dampers:
                damping += self.value(damper.rate) * self._pattern(damper.between)
            masses = self._masses()
            A = np.zeros((2 * n, 2 * n))
            A[:n, n:] = np.eye(n)
            A[n:, :n] = -stiffness
            A[n:, n:] = -damping
            A[n:] /= masses[:, np.newaxis]
            B = np.zeros((2 * n, 1))
            B[n:, 0] = self._input_force() / masses
            C = np.zeros((1, 2 * n))
            rate = self.value(self._cell().rate)
            C[0, :n] = self._output_pattern() * (rate / self.value(d.load_cell.area))
            self._physical = (A, B, C, np.zeros((1, 1)))
        A, B, C, D = (m.copy() for m in self._physical)
        if not with_sensor:
            return A, B, C, D
        gain, pole = self._sensor_values()
        n = A.shape[0]
        A_s = np.zeros((n + 1, n + 1))
        A_s[:n, :n] = A
        A_s[n, :n] = C[0]
        A_s[n, n] = -pole
        B_s = np.vstack([B, np.zeros((1, 1))])
        C_s = np.zeros((1, n + 1))
        if self.description.sensor.kind == "capacitive":
            C_s[0, :n] = gain * C[0]
            C_s[0, n] = -gain * pole
        else:
            C_s[0, n] = gain * pole
        return A_s, B_s, C_s, np.zeros((1, 1))

    def _sensor_values(self) -> tuple[float, float]:
        s = self.description.sensor
        return self.value(s.gain), self.value(s.pole)

    def derivatives(
        self, name: str, with_sensor: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Analytic derivatives of :meth:`physical_state_space` with respect to a parameter.

        Parameters
        ----------
        name
            A parameter of the description. A parameter used by several elements gets the
            sum of their contributions; one that does not enter the matrices (the noise
            variance; sensor parameters without the sensor) gets zeros.
        with_sensor
            Differentiate the model with the load cell.

        Returns
        -------
        dA, dB, dC
            Per unit of the parameter, shaped like A, B, C.

        Raises
        ------
        DescriptionError
            If ``name`` is not a parameter of the description.
        """
        if name not in self.values:
            raise DescriptionError(
                f"{self.description.name}: {name}: not a parameter "
                f"(parameters: {', '.join(self.values)})"
            )
        d = self.description
        n = self.n_bodies
        A, B, C, _ = self.physical_state_space()
        masses = self._masses()
        dA = np.zeros_like(A)
        dB = np.zeros_like(B)
        dC = np.zeros_like(C)
        for i, body in enumerate(d.bodies):
            if body.mass == name:
                dA[n + i] -= A[n + i] / masses[i]
                dB[n + i] -= B[n + i] / masses[i]
        for link in (*d.springs, *d.dampers):
            if link.rate == name:
                block = slice(0, n) if link.kind == "spring" else slice(n, 2 * n)
                dA[n:, block] -= self._pattern(link.between) / masses[:, np.newaxis]
        dB[n:, 0] += self._input_force(name) / masses
        rate = self.value(self._cell().rate)
        area = self.value(d.load_cell.area)
        if self._cell().rate == name:
            dC[0, :n] += self._output_pattern() * (1.0 / area)
        if d.load_cell.area == name:
            dC[0, :n] += self._output_pattern() * (-rate / area**2)
        if not with_sensor:
            return dA, dB, dC
        gain, pole = self._sensor_values()
        capacitive = d.sensor.kind == "capacitive"
        m = 2 * n
        dA_s = np.zeros((m + 1, m + 1))
        dA_s[:m, :m] = dA
        dA_s[m, :m] = dC[0]
        dB_s = np.vstack([dB, np.zeros((1, 1))])
        dC_s = np.zeros((1, m + 1))
        if capacitive:
            dC_s[0, :m] = gain * dC[0]
        if d.sensor.gain == name:
            dC_s[0, :m] += C[0] if capacitive else 0.0
            dC_s[0, m] += -pole if capacitive else pole
        if d.sensor.pole == name:
            dA_s[m, m] -= 1.0
            dC_s[0, m] += -gain if capacitive else gain
        return dA_s, dB_s, dC_s

    def state_scale(self) -> np.ndarray:
        """State scale T of the mechanism (physical x = T * scaled z), as :func:`plant_scale`.

        Returns
        -------
        numpy.ndarray
            Shape (2 n_bodies,): [m] per unit of each position, [m/s] of each velocity.

        Raises
        ------
        DescriptionError
            If the load-cell spring carries no static force from the actuator.
        """
        A, _, C, _ = self.physical_state_space()
        n = self.n_bodies
        stiffness = -A[n:, :n] * self._masses()[:, np.newaxis]
        x_static = np.linalg.solve(stiffness, self._input_force())
        pressure = C[0, :n] @ x_static
        if not (math.isfinite(pressure) and pressure != 0.0):
            raise DescriptionError(
                f"{self.description.source}: load_cell: spring {self._cell().name!r} carries "
                "no static force from the actuator"
            )
        x_static *= REFERENCE_PRESSURE_PA / pressure
        displacement = np.abs(x_static)
        # A body the actuator does not move statically keeps the largest scale.
        displacement[displacement == 0.0] = displacement.max()
        omega = np.sqrt(-np.diag(A[n:, :n]))
        return np.concatenate([displacement, displacement * omega])

    def static_gain_pa_per_v(self) -> float:
        """Steady-state pressure per volt of held command [Pa/V], the mechanism's DC gain
        (the load cell's own excluded, as :func:`sftb_sim.plant.static_gain_pa_per_v`)."""
        A, B, C, _ = self.physical_state_space()
        return float((-C @ np.linalg.solve(A, B))[0, 0])

    def plant_state_space(self) -> StateSpace:
        """Scaled mechanism, command u [V] to pressure [Pa] (as :func:`plant.plant_state_space`)."""
        A, B, C, D = self.physical_state_space()
        T = self.state_scale()
        return StateSpace(
            A=A * T[np.newaxis, :] / T[:, np.newaxis],
            B=B / T[:, np.newaxis],
            C=C * T[np.newaxis, :],
            D=D,
            state_scale=T,
            state_names=self.state_names,
            input_names=(f"u: {self.description.actuator.name} command [V]",),
            output_names=("pressure on the sample [Pa]",),
        )

    def sensor_state_space(self) -> StateSpace:
        """The load cell, pressure [Pa] to sensed pressure [Pa], one state [Pa*s] scaled by
        ``REFERENCE_PRESSURE_PA / p`` (capacitive: :func:`plant.sensor_state_space`)."""
        gain, pole = self._sensor_values()
        if self.description.sensor.kind == "capacitive":
            return sensor_state_space(PlantParameters(sensor_gain=gain, sensor_pole=pole))
        scale = REFERENCE_PRESSURE_PA / pole
        return StateSpace(
            A=np.array([[-pole]]),
            B=np.array([[1.0 / scale]]),
            C=np.array([[gain * pole * scale]]),
            D=np.array([[0.0]]),
            state_scale=np.array([scale]),
            state_names=("sensor state [Pa*s]",),
            input_names=("pressure on the sample [Pa]",),
            output_names=("sensed pressure [Pa]",),
        )

    def plant_with_sensor(self) -> StateSpace:
        """Scaled mechanism followed by the load cell: u [V] to sensed pressure [Pa]."""
        return series(self.plant_state_space(), self.sensor_state_space())

    def disturbance_matrix(self) -> np.ndarray:
        """Physical input matrix of the disturbances, shape (2 n_bodies, n_disturbances).

        Column j is ``dx/dt`` per unit of disturbance j: a compression ``w`` [m] added in a
        spring ``between: [a, b]`` pushes ``a`` by ``-rate*w`` and ``b`` by ``+rate*w``; a force
        ``w`` [N] pushes its body by ``+w``.
        """
        d = self.description
        n = self.n_bodies
        masses = self._masses()
        index = self._index()
        springs = {s.name: s for s in d.springs}
        Bw = np.zeros((2 * n, len(d.disturbances)))
        for j, w in enumerate(d.disturbances):
            if w.kind == "force":
                Bw[n + index[w.target], j] = 1.0 / masses[index[w.target]]
                continue
            spring = springs[w.target]
            rate = self.value(spring.rate)
            for end, sign in zip(spring.between, (-1.0, 1.0), strict=True):
                if end in index:
                    Bw[n + index[end], j] = sign * rate / masses[index[end]]
        return Bw


# ----------------------------------------------------------------------------------------------
# Sampled twin of a chain


def channel_noise_seed(seed: int, index: int) -> int:
    """Noise seed of channel ``index`` of a multi-channel rig: ``(seed + index) mod 2**32``."""
    return (int(seed) + int(index)) % 2**32


def _signals_for(
    description: ChainDescription, signals: Mapping[str, DisturbanceSignal] | None
) -> dict[str, DisturbanceSignal]:
    """The signals of a trial: validated, by disturbance name (absent inputs stay at zero)."""
    signals = dict(signals or {})
    inputs = {d.name: d for d in description.disturbances}
    unknown = sorted(set(signals) - set(inputs))
    if unknown:
        raise DescriptionError(
            f"{description.name}: unknown disturbance {', '.join(unknown)} "
            f"(inputs: {', '.join(inputs) or 'none'})"
        )
    for name, signal in signals.items():
        _check_signal(inputs[name], signal)
    return signals


class ChainTwin(SampledTwin):
    """A chain with its load cell, sampled like :class:`sftb_sim.twin_core.DiscreteTwin`.

    At sample ``k`` (stamp ``k * period_ns``)::

        y_k     = C z_k + n_k                          sensed pressure [Pa]   (measure)
        z_{k+1} = Ad z_k + Bd u_{k-d}                  u_{k-d} = 0 for k < d  (apply)

    with ``n_k = sqrt(noise_variance) * (k-th draw of Generator(PCG64(noise_seed)))`` as in
    the SFTB twin, and ``Ad, Bd`` the exact zero-order hold (:func:`plant.discretize_zoh`)
    of the scaled model augmented with the generators of the disturbance signals, so the
    disturbances are exact between samples: a periodic signal ``A sin(w t + phi)`` is the
    first state of ``[[0, w], [-w, 0]]`` started at ``[sin phi, cos phi]`` (in units of
    ``A``); a step is a constant state set to 1 (in units of its height) at its first sample.

    Parameters
    ----------
    model
        The chain model (parameters, noise variance).
    period_s
        Controller period [s]; held as whole nanoseconds.
    delay
        Command delay d [samples], >= 0.
    noise_seed
        Seed of the sensor noise.
    signals
        Disturbance signals by input name (absent inputs stay at zero).

    Notes
    -----
    Used as every :class:`sftb_sim.twin_core.SampledTwin`, as the SFTB twin.
    """

    def __init__(
        self,
        model: ChainModel,
        period_s: float = 1e-4,
        delay: int = 1,
        noise_seed: int = 0,
        signals: Mapping[str, DisturbanceSignal] | None = None,
    ) -> None:
        super().__init__(period_s, delay, noise_seed)
        self._signals = _signals_for(model.description, signals)
        self._set_model(model)
        self.reset()

    def _set_model(self, model: ChainModel) -> None:
        plant = model.plant_with_sensor()
        n, mechanism = plant.n_states, 2 * model.n_bodies
        Bw = model.disturbance_matrix()
        # Signal generators: (column of Bw, size of the signal, dynamics, start, step time).
        generators = []
        for j, w in enumerate(model.description.disturbances):
            signal = self._signals.get(w.name)
            if isinstance(signal, StepDisturbance):
                generators.append((j, signal.height, np.zeros((1, 1)), np.zeros(1), signal.time_s))
            elif isinstance(signal, PeriodicDisturbance):
                omega, phase = signal.omega_rad_s, signal.phase_rad
                dynamics = np.array([[0.0, omega], [-omega, 0.0]])
                start = np.array([math.sin(phase), math.cos(phase)])
                generators.append((j, signal.amplitude, dynamics, start, None))
        m = sum(g[3].size for g in generators)
        A = np.zeros((n + m, n + m))
        A[:n, :n] = plant.A
        x0 = np.zeros(n + m)
        steps: list[tuple[int, int]] = []
        row = n
        for j, size, dynamics, start, step_time in generators:
            width = start.size
            # The input column in the scaled states, per unit of the generator's state.
            A[:mechanism, row] = Bw[:, j] * size / plant.state_scale[:mechanism]
            A[row : row + width, row : row + width] = dynamics
            x0[row : row + width] = start
            if step_time is not None:
                steps.append((_first_sample(step_time, self._period_ns), row))
            row += width
        augmented = StateSpace(
            A=A,
            B=np.vstack([plant.B, np.zeros((m, 1))]),
            C=np.hstack([plant.C, np.zeros((1, m))]),
            D=plant.D,
            state_scale=np.concatenate([plant.state_scale, np.ones(m)]),
            state_names=plant.state_names + tuple(f"signal generator {i}" for i in range(m)),
            input_names=plant.input_names,
            output_names=plant.output_names,
        )
        ad, bd = discretize_zoh(augmented, self.period_s)
        self._model = model
        self._n_plant = n
        self._ad = ad
        self._bd = bd[:, 0].copy()
        self._c = augmented.C[0].copy()
        self._x0 = x0
        self._steps = steps
        self._scale = plant.state_scale
        self._noise_std = math.sqrt(model.noise_variance)

    @property
    def model(self) -> ChainModel:
        """The current chain model."""
        return self._model

    @property
    def signals(self) -> dict[str, DisturbanceSignal]:
        """The disturbance signals (a copy)."""
        return dict(self._signals)

    @property
    def physical_state(self) -> np.ndarray:
        """Positions [m], velocities [m/s] and load-cell state [Pa*s] (a copy)."""
        return self._x[: self._n_plant] * self._scale

    def measure(self) -> float:
        """Sensed pressure of the current sample, ``C z_k + n_k`` [Pa]."""
        return float(self._c @ self._x) + self._noise_std * self._noise.unit(self._k)

    def _step(self, command_v: float) -> None:
        for k, row in self._steps:
            if k == self._k:
                self._x[row] = 1.0
        self._x = self._ad @ self._x + self._bd * command_v

    def reset(
        self,
        noise_seed: int | None = None,
        signals: Mapping[str, DisturbanceSignal] | None = None,
    ) -> None:
        """Return to rest (disturbance generators at their start), k = 0; restart the noise.

        Parameters
        ----------
        noise_seed
            New seed for the following trials (default: the current one).
        signals
            New disturbance signals for the following trials (default: the current ones;
            ``{}`` for none).

        Raises
        ------
        DescriptionError
            If a signal does not fit the description's inputs (the twin is left unchanged).
        """
        if signals is not None:
            self._signals = _signals_for(self._model.description, signals)
            self._set_model(self._model)
        self._x = self._x0.copy()
        self._restart(noise_seed)

    def set_model(self, model: ChainModel) -> None:
        """Change the parameters of the same description without a restart.

        The physical state, the disturbance generators, the commands not yet acting, the
        sample index and
        the noise sequence carry over; the new matrices act from the next :meth:`apply`.
        """
        if model.description != self._model.description:
            raise ValueError("model: must have the description of the twin's model")
        physical = self.physical_state
        self._set_model(model)
        self._x[: self._n_plant] = physical / self._scale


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
        f"disturbance {msg.name!r}: kind must be one of {_SIGNALS} (got {msg.kind!r})"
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


def _first_sample(time_s: float, period_ns: int) -> int:
    """Index of the first sample at or after ``time_s``: ``ceil(round(time_s*1e9)/period_ns)``."""
    return -(-round(time_s * 1e9) // period_ns)
