"""Linear model of the stamp-based fuser test bed (SFTB), thesis Eq. 8-13 and Table 1.

Pure numpy/scipy: parameters with validation, ROS-style parameter files, the scaled state-space
model of the mechanism and of the capacitive load cell, exact zero-order-hold discretisation
and analytic derivatives of the physical state-space matrices. :class:`Plant` is what the
controller and the analyses use of a plant; :class:`PlantParameters` (the SFTB) and
:class:`sftb_sim.chain.ChainModel` (a chain channel) both satisfy it.

State of the mechanism (thesis Eq. 9): ``x = [x1, x2, x3, v1, v2, v3]``, downward displacements
[m] and velocities [m/s] of the lever (m1), the stamp (m2) and the load cell (m3). Gravity is
dropped (an offset, thesis p. 27). The input is the cam displacement command u, in volts with a
unit actuator gain (1 V == 1 m), acting as the force ``k0*u``; the output is the pressure on the
sample ``kc*x3/cs`` [Pa].

Scaling. Physical displacements differ by orders of magnitude (x1 ~ 1e-3 m, x2 and x3 ~ 1e-8 m
at a pressure of 1e4 Pa), so every model returned here is expressed in *scaled* states
``z`` with ``x = state_scale * z``. Each displacement is scaled by its static (DC) value at the
output pressure ``REFERENCE_PRESSURE_PA`` and each velocity by that displacement times the
natural frequency ``sqrt(K_ii/m_i)`` of its mass, so every state is O(1) for an O(1e4 Pa) output
and the scaled ``A`` has the mode frequencies [rad/s] as its typical entries. The scaling is a
similarity transformation: inputs, outputs and transfer functions are unchanged.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Self

import numpy as np
import yaml

PARAMETER_NAMES = ("m1", "m2", "m3", "k0", "k12", "ks", "kc", "kt", "b1", "b2", "bt", "cs")
"""The twelve mechanical parameters (kg, N/m, N*s/m, m^2 for cs)."""

SENSITIVITY_NAMES = ("ks", "k0", "k12", "kc", "b1", "b2", "kt", "bt")
"""The parameters whose sensitivities the thesis constrains, in its order (Tables 3, 5, 8)."""

SENSOR_NAMES = ("sensor_gain", "sensor_pole", "noise_variance")
"""Load-cell parameters: gain K [1], pole p [rad/s] of H(s) = K*s/(s+p), noise variance [Pa^2]."""

FIELD_NAMES = (*PARAMETER_NAMES, *SENSOR_NAMES, "model")
"""Every field of :class:`PlantParameters` (and of the ``PlantParameters`` message)."""

MODELS = ("sftb",)
"""Supported model names."""

REFERENCE_PRESSURE_PA = 1.0e4
"""Output pressure [Pa] at which the scaled states are O(1)."""

PARAMETER_UNITS: dict[str, str] = {
    "m1": "kg",
    "m2": "kg",
    "m3": "kg",
    "k0": "N/m",
    "k12": "N/m",
    "ks": "N/m",
    "kc": "N/m",
    "kt": "N/m",
    "b1": "N*s/m",
    "b2": "N*s/m",
    "bt": "N*s/m",
    "cs": "m^2",
    "sensor_gain": "1",
    "sensor_pole": "rad/s",
    "noise_variance": "Pa^2",
}
"""Unit of every numeric plant field."""
_NON_NEGATIVE = frozenset({"b1", "b2", "bt", "noise_variance"})

PLAUSIBLE_FACTOR = 1e3
"""How far a model value may lie from its Table 1 value, either way (a factor): beyond it the
value is not a physical SFTB and would break the computations (``m1 = 1e-300``, ``k0 = 1e300``
give infinite or NaN matrices). The dampers and the noise variance may also be 0."""


class ParameterError(ValueError):
    """A plant parameter (or parameter file entry) is missing, unknown, mistyped or invalid."""


def _check_number(name: str, value: Any) -> float:
    """Return ``value`` as a float if it satisfies the rule of field ``name``."""
    if type(value) is not float and (
        isinstance(value, bool) or not isinstance(value, numbers.Real)
    ):
        raise ParameterError(
            f"{name}: must be a real number [{PARAMETER_UNITS[name]}] "
            f"(got {type(value).__name__} {value!r})"
        )
    x = float(value)
    if name in _NON_NEGATIVE:
        if not (math.isfinite(x) and x >= 0.0):
            raise ParameterError(
                f"{name}: must be finite and >= 0 {PARAMETER_UNITS[name]} (got {x!r})"
            )
    elif not (math.isfinite(x) and x > 0.0):
        raise ParameterError(f"{name}: must be finite and > 0 {PARAMETER_UNITS[name]} (got {x!r})")
    low, high = PLAUSIBLE_RANGES[name]
    if not low <= x <= high:
        raise ParameterError(
            f"{name}: must lie in [{low:g}, {high:g}] {PARAMETER_UNITS[name]}, the plausible range "
            f"around Table 1's {_TABLE1[name]:g} (got {x!r})"
        )
    return x


@dataclass(frozen=True)
class PlantParameters:
    """Parameters of the SFTB model; defaults are the thesis's nominal design (Table 1).

    Rules (checked on construction, :class:`ParameterError` names the field): every numeric
    field is a real number (``bool`` and strings are rejected) and finite; masses [kg], spring
    rates [N/m], ``cs`` [m^2], ``sensor_gain`` [1] and ``sensor_pole`` [rad/s] are > 0; the
    dampers b1, b2, bt [N*s/m] and ``noise_variance`` [Pa^2] are >= 0 (zero damping is a valid,
    if idealised, mechanism); every value lies within :data:`PLAUSIBLE_RANGES` (a factor
    :data:`PLAUSIBLE_FACTOR` of Table 1 either way); ``model`` is one of :data:`MODELS`.
    Values are stored as floats.
    """

    m1: float = 0.280
    m2: float = 1.700
    m3: float = 0.4977
    k0: float = 60577.0
    k12: float = 17512.0
    ks: float = 630.0
    kc: float = 1.05e9
    kt: float = 1e9
    b1: float = 100.0
    b2: float = 1000.0
    bt: float = 1.0
    cs: float = 0.001
    sensor_gain: float = 1.0
    sensor_pole: float = 0.1
    noise_variance: float = 3.0
    model: str = "sftb"

    def __post_init__(self) -> None:
        for name in (*PARAMETER_NAMES, *SENSOR_NAMES):
            object.__setattr__(self, name, _check_number(name, getattr(self, name)))
        if not isinstance(self.model, str) or self.model not in MODELS:
            raise ParameterError(f"model: must be one of {', '.join(MODELS)} (got {self.model!r})")

    def replace(self, **changes: Any) -> PlantParameters:
        """Return a validated copy with some fields changed.

        Parameters
        ----------
        **changes
            New field values, by field name (see :data:`FIELD_NAMES`).

        Returns
        -------
        PlantParameters
            The modified copy.

        Raises
        ------
        ParameterError
            If a name is not a field or a value breaks the field's rule.
        """
        _reject_unknown(changes)
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, float | str]:
        """Return all fields as a plain dict (floats, and the model name)."""
        return {name: getattr(self, name) for name in FIELD_NAMES}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> PlantParameters:
        """Build parameters from a mapping; missing fields take their nominal (Table 1) value.

        Parameters
        ----------
        values
            Field values by name.

        Returns
        -------
        PlantParameters
            The validated parameters.

        Raises
        ------
        ParameterError
            On an unknown key or an invalid value.
        """
        _reject_unknown(values)
        return cls(**dict(values))

    @classmethod
    def from_msg(cls, msg: Any) -> PlantParameters:
        """Read parameters from a ``sftb_msgs/PlantParameters``-like object (duck-typed).

        Parameters
        ----------
        msg
            Any object with the attributes of :data:`FIELD_NAMES`.

        Returns
        -------
        PlantParameters
            The validated parameters.

        Raises
        ------
        ParameterError
            If an attribute is missing or invalid.
        """
        values = {}
        for name in FIELD_NAMES:
            if not hasattr(msg, name):
                raise ParameterError(f"{name}: missing from message {type(msg).__name__}")
            values[name] = getattr(msg, name)
        return cls(**values)

    def fill_msg(self, msg: Any) -> Any:
        """Write every field into the attributes of a message-like object and return it.

        Parameters
        ----------
        msg
            Object with the attributes of :data:`FIELD_NAMES` (e.g. ``sftb_msgs/PlantParameters``).

        Returns
        -------
        Any
            ``msg``, filled in.
        """
        for name, value in self.as_dict().items():
            setattr(msg, name, value)
        return msg

    @property
    def sensor_kind(self) -> str:
        """Kind of the load cell: ``"capacitive"`` (thesis Eq. 13, ``K s/(s + p)``)."""
        return "capacitive"

    def static_gain_pa_per_v(self) -> float:
        """Steady-state pressure on the sample per volt of held command [Pa/V] (DC gain).

        The gain of the mechanism, ``kc*x3/cs`` at rest for ``u = 1 V``; the capacitive load
        cell's own DC gain (0) is not included, as the pressure a command can hold is meant.

        Returns
        -------
        float
            The DC gain, > 0 for every valid parameter set (about 1.36e7 Pa/V nominally).
        """
        return float(self.kc / self.cs * _static_displacements(self)[2])

    def plant_state_space(self) -> StateSpace:
        """Scaled state-space model of the mechanism, input u [V] to pressure [Pa] (Eq. 8-12).

        Returns
        -------
        StateSpace
            Six scaled states (see :func:`plant_scale`), one input, one output. Built once per
            set of parameter values (see :func:`plant_models`): read-only arrays, shared.
        """
        return plant_models(self)[0]

    def sensor_state_space(self) -> StateSpace:
        """Capacitive load cell H(s) = K s/(s + p) (thesis Eq. 13), pressure [Pa] to sensed [Pa].

        Realised as ``dx/dt = -p x + y``, sensed ``K (y - p x)``, with the state x [Pa*s] scaled by
        ``REFERENCE_PRESSURE_PA / p``.

        Returns
        -------
        StateSpace
            One state, one input, one output (no noise); read-only arrays, shared.
        """
        return plant_models(self)[1]

    def plant_with_sensor(self) -> StateSpace:
        """Mechanism followed by the load cell: command u [V] to sensed pressure [Pa], 7 states.

        Returns
        -------
        StateSpace
            Scaled states: the six of :meth:`plant_state_space`, then the sensor's. No noise.
            Read-only arrays, shared.
        """
        return plant_models(self)[2]


@functools.lru_cache(maxsize=4096)  # a co-design meets ~10 000 plants, revisiting its recent ones
def plant_models(p: PlantParameters) -> tuple[StateSpace, StateSpace, StateSpace]:
    """The mechanism, the load cell and both in series, built once per set of parameter values.

    A search meets each plant in its simulation, its margins and its sensitivities, and
    building the models cost as much as a trial; parameters are immutable and compared by
    value, so every caller of the same values gets the same models. The arrays are read-only
    (a caller that needs to change one copies it).

    Parameters
    ----------
    p
        Plant parameters.

    Returns
    -------
    tuple[StateSpace, StateSpace, StateSpace]
        ``(plant_state_space, sensor_state_space, plant_with_sensor)`` of ``p``.
    """
    A, B, C, D = physical_state_space(p)
    T = _scale(p, A, C)
    plant = StateSpace(
        A=A * T[np.newaxis, :] / T[:, np.newaxis],
        B=B / T[:, np.newaxis],
        C=C * T[np.newaxis, :],
        D=D,
        state_scale=T,
        state_names=_PLANT_STATES,
        input_names=_INPUT,
        output_names=_PRESSURE,
    )
    scale = REFERENCE_PRESSURE_PA / p.sensor_pole
    sensor = StateSpace(
        A=np.array([[-p.sensor_pole]]),
        B=np.array([[1.0 / scale]]),
        C=np.array([[-p.sensor_gain * p.sensor_pole * scale]]),
        D=np.array([[p.sensor_gain]]),
        state_scale=np.array([scale]),
        state_names=("sensor state [Pa*s]",),
        input_names=_PRESSURE,
        output_names=("sensed pressure [Pa]",),
    )
    models = (plant, sensor, series(plant, sensor))
    for ss in models:
        for array in (ss.A, ss.B, ss.C, ss.D, ss.state_scale):
            array.flags.writeable = False
    return models


_TABLE1 = {f.name: f.default for f in dataclasses.fields(PlantParameters) if f.name != "model"}

PLAUSIBLE_RANGES: dict[str, tuple[float, float]] = {
    **{
        name: (0.0 if name in _NON_NEGATIVE else nom / PLAUSIBLE_FACTOR, nom * PLAUSIBLE_FACTOR)
        for name, nom in _TABLE1.items()
    },
    "noise_variance": (0.0, 1e12),
}
"""Accepted range (inclusive) of every numeric field, in its unit: Table 1's value divided and
multiplied by :data:`PLAUSIBLE_FACTOR` (lower bound 0 for the dampers), e.g. m1 in
[2.8e-4, 280] kg, k0 in [60.577, 6.0577e7] N/m, sensor_pole in [1e-4, 100] rad/s. The noise
variance enters no loop computation: [0, 1e12] Pa^2 (a standard deviation up to 1e6 Pa, 100
times the working pressure; a calibration's fit passes through large values)."""


def _reject_unknown(names: Iterable[str]) -> None:
    unknown = sorted(set(names) - set(FIELD_NAMES))
    if unknown:
        raise ParameterError(
            f"{', '.join(map(str, unknown))}: unknown plant parameter "
            f"(allowed: {', '.join(FIELD_NAMES)})"
        )


# ----------------------------------------------------------------------------------------------
# Parameter files


class _RosYamlLoader(yaml.SafeLoader):
    """Safe YAML loader that also reads floats such as ``1e9`` (YAML 1.2, as ROS 2 does)."""


_RosYamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.VERBOSE,
    ),
    list("-+0123456789."),
)


def load_params_file(
    path: str | Path, node: str | None = None, allowed_extra: Iterable[str] = ()
) -> tuple[PlantParameters, dict[str, Any]]:
    """Read plant parameters from a ROS 2 parameter file.

    The file has the form ``node_name: {ros__parameters: {...}}``; the wildcard ``/**`` is
    accepted as node name. Plant fields that are absent take their nominal value. Floats in
    exponent form without a dot (``1e9``) are read as numbers, as ROS 2 reads them.

    Parameters
    ----------
    path
        YAML file.
    node
        Node whose entry to read (a leading ``/`` is optional); falls back to ``/**``. If None,
        the file must hold exactly one node entry.
    allowed_extra
        Names of the non-plant parameters the caller accepts (e.g. ``kp``, ``ki``, ``period``).

    Returns
    -------
    tuple[PlantParameters, dict]
        The parameters and the non-plant entries.

    Raises
    ------
    ParameterError
        If the file is not YAML, its structure is wrong, the node is missing, a key is
        neither a plant field nor in ``allowed_extra``, or a plant value is invalid.
    """
    with open(path, encoding="utf-8") as stream:
        try:
            document = yaml.load(stream, Loader=_RosYamlLoader)
        except yaml.YAMLError as exc:
            reason = " ".join(str(exc).split())  # one line
            raise ParameterError(f"{path}: not valid YAML: {reason}") from None
    if not isinstance(document, dict) or not document:
        raise ParameterError(f"{path}: expected 'node_name: {{ros__parameters: {{...}}}}'")
    if node is None:
        if len(document) != 1:
            raise ParameterError(
                f"{path}: holds several nodes ({', '.join(map(str, document))}); name one"
            )
        key = next(iter(document))
    else:
        candidates = (node, "/" + node.lstrip("/"), node.lstrip("/"), "/**")
        key = next((name for name in candidates if name in document), None)
        if key is None:
            raise ParameterError(f"{path}: no entry for node {node!r} (nor '/**')")
    entry = document[key]
    if not isinstance(entry, dict) or not isinstance(entry.get("ros__parameters"), dict):
        raise ParameterError(f"{path}: {key}: expected a 'ros__parameters' mapping")
    values = entry["ros__parameters"]
    allowed = set(allowed_extra)
    unknown = sorted(set(map(str, values)) - set(FIELD_NAMES) - allowed)
    if unknown:
        raise ParameterError(
            f"{', '.join(unknown)}: unknown parameter in {path} "
            f"(allowed: {', '.join((*FIELD_NAMES, *sorted(allowed)))})"
        )
    plant = {name: value for name, value in values.items() if name in FIELD_NAMES}
    extra = {name: value for name, value in values.items() if name not in FIELD_NAMES}
    return PlantParameters.from_dict(plant), extra


def write_params_file(
    path: str | Path,
    params: PlantParameters,
    node: str = "sftb_twin",
    extra: Mapping[str, Any] | None = None,
) -> None:
    """Write plant parameters (and extra entries) as a ROS 2 parameter file.

    Parameters
    ----------
    path
        Output YAML file.
    params
        Plant parameters, all fields written.
    node
        Node name of the entry (``/**`` for every node).
    extra
        Further parameters (e.g. ``kp``, ``ki``); they must not repeat plant fields.

    Raises
    ------
    ParameterError
        If ``extra`` repeats a plant field.
    """
    extra = dict(extra or {})
    clash = sorted(set(extra) & set(FIELD_NAMES))
    if clash:
        raise ParameterError(f"{', '.join(clash)}: plant fields cannot be passed in 'extra'")
    values = {**params.as_dict(), **{name: _plain(value) for name, value in extra.items()}}
    with open(path, "w", encoding="utf-8") as stream:
        yaml.safe_dump({node: {"ros__parameters": values}}, stream, sort_keys=False)


def _plain(value: Any) -> Any:
    """Convert numpy scalars and arrays to plain Python values for YAML."""
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    return value


# ----------------------------------------------------------------------------------------------
# State-space models


@dataclass(frozen=True, eq=False)
class StateSpace:
    """A continuous-time state-space model in scaled states.

    ``dz/dt = A z + B u``, ``y = C z + D u``, physical state ``x = state_scale * z``.

    Attributes
    ----------
    A, B, C, D
        Float arrays of shapes (n, n), (n, m), (q, n), (q, m).
    state_scale
        Shape (n,): physical unit of each scaled state.
    state_names, input_names, output_names
        Names of the signals, with their physical unit in brackets.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    state_scale: np.ndarray
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]

    @property
    def n_states(self) -> int:
        """Number of states."""
        return self.A.shape[0]


class Plant(Protocol):
    """What the controller and the analyses need of a plant, the SFTB or a chain channel.

    Satisfied by :class:`PlantParameters` (the SFTB) and :class:`sftb_sim.chain.ChainModel`
    (one channel of a chain description); every model is in scaled states.
    """

    @property
    def noise_variance(self) -> float:
        """Variance of the sensor noise [Pa^2]."""

    @property
    def sensor_gain(self) -> float:
        """Load-cell gain K [1]."""

    @property
    def sensor_pole(self) -> float:
        """Load-cell pole p [rad/s]."""

    @property
    def sensor_kind(self) -> str:
        """``"capacitive"`` (``K s/(s + p)``) or ``"resistive"`` (``K p/(s + p)``)."""

    def static_gain_pa_per_v(self) -> float:
        """Steady-state pressure per volt of held command [Pa/V] (the load cell's excluded)."""

    def plant_state_space(self) -> StateSpace:
        """The mechanism, command u [V] to pressure [Pa]."""

    def sensor_state_space(self) -> StateSpace:
        """The load cell, pressure [Pa] to sensed pressure [Pa]."""

    def plant_with_sensor(self) -> StateSpace:
        """Mechanism followed by the load cell, u [V] to sensed pressure [Pa] (no noise)."""

    def replace(self, **changes: Any) -> Self:
        """A validated copy with some parameters changed, by name."""


_PLANT_STATES = ("x1 [m]", "x2 [m]", "x3 [m]", "v1 [m/s]", "v2 [m/s]", "v3 [m/s]")
_INPUT = ("u: cam displacement command [V]",)
_PRESSURE = ("pressure on the sample [Pa]",)


def physical_state_space(
    p: PlantParameters,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return the unscaled matrices of thesis Eq. 10-12 (gravity dropped).

    Parameters
    ----------
    p
        Plant parameters.

    Returns
    -------
    A, B, C, D
        Shapes (6, 6), (6, 1), (1, 6), (1, 1): state [x1 x2 x3 [m], v1 v2 v3 [m/s]], input u [V]
        (= cam displacement [m]), output pressure kc*x3/cs [Pa].
    """
    A = np.zeros((6, 6))
    A[0, 3] = A[1, 4] = A[2, 5] = 1.0
    A[3, :] = [-(p.k0 + p.k12), p.k12, 0.0, -p.b1, 0.0, 0.0]
    A[4, :] = [p.k12, -(p.k12 + p.ks + p.kt), p.kt, 0.0, -(p.bt + p.b2), p.bt]
    A[5, :] = [0.0, p.kt, -(p.kt + p.kc), 0.0, p.bt, -p.bt]
    A[3] /= p.m1
    A[4] /= p.m2
    A[5] /= p.m3
    B = np.zeros((6, 1))
    B[3, 0] = p.k0 / p.m1
    C = np.zeros((1, 6))
    C[0, 2] = p.kc / p.cs
    return A, B, C, np.zeros((1, 1))


def state_space_derivatives(
    p: PlantParameters, name: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Analytic derivatives of the physical A, B, C (:func:`physical_state_space`).

    Parameters
    ----------
    p
        Plant parameters at which to differentiate.
    name
        One of :data:`PARAMETER_NAMES`.

    Returns
    -------
    dA, dB, dC
        Partial derivatives with respect to ``name`` (per unit of the parameter).

    Raises
    ------
    ParameterError
        If ``name`` is not a mechanical parameter.
    """
    dA = np.zeros((6, 6))
    dB = np.zeros((6, 1))
    dC = np.zeros((1, 6))
    rows = {"1": 3, "2": 4, "3": 5}
    if name in ("m1", "m2", "m3"):
        A, B, _, _ = physical_state_space(p)
        mass = getattr(p, name)
        row = rows[name[1]]
        dA[row] = -A[row] / mass
        dB[row] = -B[row] / mass
    elif name == "k0":
        dA[3, 0] = -1.0 / p.m1
        dB[3, 0] = 1.0 / p.m1
    elif name == "k12":
        dA[3, :2] = [-1.0 / p.m1, 1.0 / p.m1]
        dA[4, :2] = [1.0 / p.m2, -1.0 / p.m2]
    elif name == "ks":
        dA[4, 1] = -1.0 / p.m2
    elif name == "kt":
        dA[4, 1:3] = [-1.0 / p.m2, 1.0 / p.m2]
        dA[5, 1:3] = [1.0 / p.m3, -1.0 / p.m3]
    elif name == "kc":
        dA[5, 2] = -1.0 / p.m3
        dC[0, 2] = 1.0 / p.cs
    elif name == "b1":
        dA[3, 3] = -1.0 / p.m1
    elif name == "b2":
        dA[4, 4] = -1.0 / p.m2
    elif name == "bt":
        dA[4, 4:] = [-1.0 / p.m2, 1.0 / p.m2]
        dA[5, 4:] = [1.0 / p.m3, -1.0 / p.m3]
    elif name == "cs":
        dC[0, 2] = -p.kc / p.cs**2
    else:
        raise ParameterError(
            f"{name}: not a mechanical parameter (allowed: {', '.join(PARAMETER_NAMES)})"
        )
    return dA, dB, dC


def plant_scale(p: PlantParameters) -> np.ndarray:
    """Return the state scale T of the mechanism (physical x = T * scaled z).

    Displacements are scaled by their static value at the output ``REFERENCE_PRESSURE_PA``,
    velocities by that displacement times ``sqrt(K_ii/m_i)`` [rad/s] of their mass.

    Parameters
    ----------
    p
        Plant parameters.

    Returns
    -------
    numpy.ndarray
        Shape (6,): [m, m, m, m/s, m/s, m/s] per unit scaled state.
    """
    A, _, C, _ = physical_state_space(p)
    return _scale(p, A, C)


def _scale(p: PlantParameters, A: np.ndarray, C: np.ndarray) -> np.ndarray:
    """:func:`plant_scale` from the physical ``A`` and ``C`` of ``p``."""
    x_static = _static_displacements(p, A)
    x_static *= REFERENCE_PRESSURE_PA / (C[0, 2] * x_static[2])
    displacement = np.abs(x_static)
    omega = np.sqrt(-np.diag(A[3:, :3]))
    return np.concatenate([displacement, displacement * omega])


def _static_displacements(p: PlantParameters, A: np.ndarray | None = None) -> np.ndarray:
    """Static displacements x1, x2, x3 [m] for a held command u = 1 V (velocities vanish);
    ``A``: the physical matrix of ``p`` if already built."""
    A = physical_state_space(p)[0] if A is None else A
    stiffness = -A[3:, :3] * np.array([[p.m1], [p.m2], [p.m3]])  # K x = k0 u
    return np.linalg.solve(stiffness, np.array([p.k0, 0.0, 0.0]))


def series(first: StateSpace, second: StateSpace) -> StateSpace:
    """Connect two single-input single-output models in series (first feeds second).

    Parameters
    ----------
    first, second
        Models; the output of ``first`` is the input of ``second``.

    Returns
    -------
    StateSpace
        States of ``first`` then of ``second``; input of ``first``, output of ``second``.
    """
    n1 = first.n_states
    n = n1 + second.n_states
    A = np.zeros((n, n))  # assembled in place: np.block costs more than the whole model
    A[:n1, :n1] = first.A
    A[n1:, :n1] = second.B @ first.C
    A[n1:, n1:] = second.A
    B = np.concatenate([first.B, second.B @ first.D])
    C = np.concatenate([second.D @ first.C, second.C], axis=1)
    return StateSpace(
        A=A,
        B=B,
        C=C,
        D=second.D @ first.D,
        state_scale=np.concatenate([first.state_scale, second.state_scale]),
        state_names=first.state_names + second.state_names,
        input_names=first.input_names,
        output_names=second.output_names,
    )


def discretize_zoh(ss: StateSpace, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation.

    Parameters
    ----------
    ss
        Continuous model (scaled states).
    period_s
        Sample period [s], finite and > 0.

    Returns
    -------
    Ad, Bd
        ``z[k+1] = Ad z[k] + Bd u[k]`` for an input held constant over each period; ``C`` and
        ``D`` are unchanged. Computed as the exponential of the augmented matrix [[A, B], [0, 0]].

    Raises
    ------
    ValueError
        If ``period_s`` is not finite and > 0.
    """
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ValueError(f"period_s: must be finite and > 0 s (got {period_s!r})")
    n, m = ss.B.shape
    augmented = np.zeros((n + m, n + m))
    augmented[:n, :n] = ss.A * period_s
    augmented[:n, n:] = ss.B * period_s
    import scipy.linalg  # here: ~0.5 s to import, and the clients only read parameters

    exponential = scipy.linalg.expm(augmented)
    return exponential[:n, :n], exponential[:n, n:]
