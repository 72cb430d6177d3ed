"""The state-space model of a chain description at given parameter values, a
:class:`sftb_sim.plant.Plant` as the SFTB's :class:`sftb_sim.plant.PlantParameters` is.

State and scaling as in :mod:`sftb_sim.plant`: ``x = [positions [m] of the bodies in file
order, their velocities [m/s]]``, then the load-cell state [Pa*s]. Scaled models use the
similarity ``x = state_scale * z`` with each displacement scaled by its static value at the
output pressure :data:`sftb_sim.plant.REFERENCE_PRESSURE_PA` and each velocity by that times
``sqrt(K_ii/m_i)``, computed as :func:`sftb_sim.plant.plant_scale` does. The shipped SFTB
file reproduces :func:`sftb_sim.plant.physical_state_space`, its derivatives and
:meth:`sftb_sim.plant.PlantParameters.plant_with_sensor` bit for bit
(``tests/unit/test_chain.py``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from sftb_sim.chain.errors import DescriptionError
from sftb_sim.chain.schema import ChainDescription, Link
from sftb_sim.plant import (
    REFERENCE_PRESSURE_PA,
    PlantParameters,
    StateSpace,
    series,
)

__all__ = ["ChainModel"]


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
        checked = description.checked_values(values)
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

    @property
    def sensor_gain(self) -> float:
        """Load-cell gain K [1]."""
        return self.value(self.description.sensor.gain)

    @property
    def sensor_pole(self) -> float:
        """Load-cell pole p [rad/s]."""
        return self.value(self.description.sensor.pole)

    @property
    def sensor_kind(self) -> str:
        """Load-cell kind (:data:`sftb_sim.chain.SENSOR_KINDS`)."""
        return self.description.sensor.kind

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
        gain, pole = self.sensor_gain, self.sensor_pole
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
        gain, pole = self.sensor_gain, self.sensor_pole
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
        """Steady-state pressure per volt of held command [Pa/V], the mechanism's DC gain (the
        load cell's own excluded, as :meth:`sftb_sim.plant.PlantParameters.static_gain_pa_per_v`).
        """
        A, B, C, _ = self.physical_state_space()
        return float((-C @ np.linalg.solve(A, B))[0, 0])

    def plant_state_space(self) -> StateSpace:
        """Scaled mechanism, command u [V] to pressure [Pa] (as
        :meth:`sftb_sim.plant.PlantParameters.plant_state_space`)."""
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
        ``REFERENCE_PRESSURE_PA / p`` (capacitive:
        :meth:`sftb_sim.plant.PlantParameters.sensor_state_space`)."""
        gain, pole = self.sensor_gain, self.sensor_pole
        if self.description.sensor.kind == "capacitive":
            return PlantParameters(sensor_gain=gain, sensor_pole=pole).sensor_state_space()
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
