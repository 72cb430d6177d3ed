"""The YAML description of a plant chain: its schema, parsing and validation.

A description file (``sftb_sim/models/*.yaml``) names the bodies of a mechanism, the springs and
dampers between two bodies or from a body to ground, the actuator, the spring whose force the
load cell reads, the load cell's dynamics and optional disturbance inputs;
:func:`load_description` reads and checks one into a :class:`ChainDescription`.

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
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import yaml

from sftb_sim.chain.description import (
    GROUND,
    ROLES,
    SENSOR_KINDS,
    Actuator,
    Body,
    ChainDescription,
    Disturbance,
    Link,
    LoadCell,
    Parameter,
    Sensor,
    check_role,
    check_signal,
)
from sftb_sim.chain.errors import DescriptionError
from sftb_sim.chain.signals import (
    SIGNAL_KINDS,
    DisturbanceSignal,
    PeriodicDisturbance,
    StepDisturbance,
)
from sftb_sim.plant import _RosYamlLoader
from sftb_sim.validation import finite_float

__all__ = [
    "MODEL_DIR",
    "builtin_models",
    "description_from_text",
    "load_description",
    "parse_description",
    "read_document",
]

MODEL_DIR = Path(__file__).resolve().parent.parent / "models"
"""Folder of the description files shipped with the package (``sftb.yaml``, ``rftb.yaml``)."""

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_ACTUATOR_KINDS = ("displacement", "force")
_NOMINAL_KEYS = {"step": ("time_s", "height"), "periodic": ("rpm", "amplitude", "phase_rad")}
_TOP_KEYS = {
    "model": True, "description": False, "channels": False, "parameters": True,
    "bodies": True, "springs": True, "dampers": False, "actuator": True, "load_cell": True,
    "sensor": True, "disturbances": False, "controller": False, "trial": False,
}  # fmt: skip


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
                "value": finite_float(f"{where}: value", entry["value"], DescriptionError),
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
        number = finite_float(where, value, DescriptionError)
        check_role(where, number, role)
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
            if signal not in SIGNAL_KINDS:
                raise DescriptionError(
                    f"{where}: signal must be one of {', '.join(SIGNAL_KINDS)} (got {signal!r})"
                )
            nominal_raw = _mapping(f"{where}: nominal", raw["nominal"], _NOMINAL_KEYS[signal], ())
            max_rpm = None
            try:
                if signal == "step":
                    if "max_rpm" in raw:
                        raise DescriptionError("max_rpm: only periodic disturbances have one")
                    nominal: DisturbanceSignal = StepDisturbance(**nominal_raw)
                else:
                    max_rpm = finite_float("max_rpm", raw.get("max_rpm"), DescriptionError)
                    if not max_rpm > 0.0:
                        raise DescriptionError(f"max_rpm: must be > 0 1/min (got {max_rpm!r})")
                    nominal = PeriodicDisturbance(**nominal_raw)
            except DescriptionError as exc:
                raise DescriptionError(f"{where}: {exc}") from None
            disturbance = Disturbance(name, kind, target, signal, nominal, max_rpm)
            check_signal(disturbance, nominal)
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
            value = finite_float(f"{section}: {key}", raw[key], DescriptionError)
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
            check_role(f"parameter {name!r}", entry["value"], role)
            out[name] = Parameter(name, entry["value"], entry["unit"], role, entry["note"])
        return out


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
