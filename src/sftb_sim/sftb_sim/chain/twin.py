"""The sampled twin of a chain: :class:`ChainTwin`, the chain's counterpart of
:class:`sftb_sim.twin_core.DiscreteTwin`, with its disturbance signals exact between samples."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from sftb_sim.chain.model import ChainModel
from sftb_sim.chain.signals import DisturbanceSignal, PeriodicDisturbance, StepDisturbance
from sftb_sim.contracts import DEFAULT_DELAY, DEFAULT_PERIOD_S
from sftb_sim.plant import StateSpace, discretize_zoh
from sftb_sim.twin_core import SampledTwin

__all__ = ["ChainTwin", "channel_noise_seed"]


def channel_noise_seed(seed: int, index: int) -> int:
    """Noise seed of channel ``index`` of a multi-channel rig: ``(seed + index) mod 2**32``."""
    return (int(seed) + int(index)) % 2**32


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
        period_s: float = DEFAULT_PERIOD_S,
        delay: int = DEFAULT_DELAY,
        noise_seed: int = 0,
        signals: Mapping[str, DisturbanceSignal] | None = None,
    ) -> None:
        super().__init__(period_s, delay, noise_seed)
        self._signals = model.description.check_signals(signals)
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
    def plant(self) -> ChainModel:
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
            self._signals = self._model.description.check_signals(signals)
            self._set_model(self._model)
        self._x = self._x0.copy()
        self._restart(noise_seed)

    def set_plant(self, model: ChainModel) -> None:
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


def _first_sample(time_s: float, period_ns: int) -> int:
    """Index of the first sample at or after ``time_s``: ``ceil(round(time_s*1e9)/period_ns)``."""
    return -(-round(time_s * 1e9) // period_ns)
