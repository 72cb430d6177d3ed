"""Sampled digital twin of the SFTB: the per-sample plant code shared by node and optimizer.

The twin is the plant with its load cell
(:meth:`sftb_sim.plant.PlantParameters.plant_with_sensor`, scaled states) discretised exactly
for a zero-order-hold command at the controller period, with a command delay of ``d`` samples
and additive sensor noise.  At sample ``k``::

    y_k     = C x_k + n_k                     sensed pressure [Pa]          (measure)
    x_{k+1} = Ad x_k + Bd u_{k-d}             u_{k-d} = 0 for k < d          (apply)

with ``n_k = sqrt(noise_variance) * z_k`` (:func:`noise_std_pa`) and ``z_k`` the k-th draw
of ``numpy.random.Generator(PCG64(noise_seed)).standard_normal`` (:func:`unit_noise`,
:class:`NoiseStream`).

The numba kernels :func:`measure_kernel` and :func:`advance_kernel` are the only
implementation of this arithmetic: :class:`DiscreteTwin` (used by the twin node, once per
sample) and the optimizer's jitted trial loop (``sftb_optimizer.design.simulate``) both call them,
on the matrices of :func:`discrete_matrices` and the same noise draws, so a
lockstep trial through ROS reproduces the offline trial bit for bit.

Sample times and stamps: :mod:`sftb_sim.sample_time`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np
from numba import njit
from numpy.random import PCG64, Generator

from sftb_sim.contracts import DEFAULT_DELAY, DEFAULT_PERIOD_S
from sftb_sim.plant import Plant, PlantParameters, discretize_zoh
from sftb_sim.sample_time import period_ns_from_s, period_s_from_ns, time_from_stamp_ns

__all__ = [
    "N_STATES",
    "CommandQueue",
    "DiscreteTwin",
    "NoiseStream",
    "SampledTwin",
    "advance_kernel",
    "discrete_matrices",
    "measure_kernel",
    "noise_std_pa",
    "unit_noise",
]


#: States of :meth:`sftb_sim.plant.PlantParameters.plant_with_sensor` (six mechanical, one
#: load cell).  The kernels loop over this compile-time constant: fixed trip counts let LLVM
#: unroll the products, which halves the cost of a sample against loops over a run-time size.
N_STATES: int = 7


@njit(cache=True, inline="always")
def measure_kernel(c: np.ndarray, x: np.ndarray, noise: float) -> float:
    """Sensed pressure ``C x + n`` [Pa].

    Parameters
    ----------
    c : numpy.ndarray
        Output row of the scaled model, shape (N_STATES,) [Pa per unit state].
    x : numpy.ndarray
        Scaled state, shape (N_STATES,).
    noise : float
        Noise sample ``n_k`` [Pa].

    Returns
    -------
    float
        ``sum_i c_i x_i + n`` (summed in index order).
    """
    y = 0.0
    for i in range(N_STATES):
        y += c[i] * x[i]
    return y + noise


@njit(cache=True, inline="always")
def advance_kernel(
    ad_t: np.ndarray,
    bd: np.ndarray,
    x: np.ndarray,
    work: np.ndarray,
    delay_line: np.ndarray,
    head: int,
    command: float,
) -> int:
    """Push a command into the delay line and advance the state by one period.

    Parameters
    ----------
    ad_t : numpy.ndarray
        Transposed zero-order-hold state matrix, ``ad_t[j, i] = Ad[i, j]``, shape
        (N_STATES, N_STATES).
    bd : numpy.ndarray
        Zero-order-hold input matrix, shape (N_STATES,).
    x : numpy.ndarray
        Scaled state ``x_k``, replaced in place by ``x_{k+1}``.
    work : numpy.ndarray
        Scratch of shape (N_STATES,).
    delay_line : numpy.ndarray
        Ring buffer of the last ``d`` commands [V], shape (d,); ``d = 0`` means no delay.
    head : int
        Index of the oldest command in ``delay_line``.
    command : float
        Command ``u_k`` [V] computed from sample ``k``.

    Returns
    -------
    int
        The new ``head``.
    """
    d = delay_line.shape[0]
    applied = command if d == 0 else delay_line[head]
    for i in range(N_STATES):
        work[i] = bd[i] * applied
    for j in range(N_STATES):
        xj = x[j]
        for i in range(N_STATES):
            work[i] += ad_t[j, i] * xj
    for i in range(N_STATES):
        x[i] = work[i]
    # Store the new command only after the update: storing it first makes LLVM reload
    # the matrices (possible aliasing), three times slower.
    if d > 0:
        delay_line[head] = command
        head += 1
        if head == d:
            head = 0
    return head


def unit_noise(seed: int, count: int) -> np.ndarray:
    """The first ``count`` unit-variance noise draws ``z_k`` of a trial.

    Parameters
    ----------
    seed : int
        Noise seed.
    count : int
        Number of samples.

    Returns
    -------
    numpy.ndarray
        ``Generator(PCG64(seed)).standard_normal(count)``; :class:`NoiseStream` yields the
        same values block by block.
    """
    return Generator(PCG64(int(seed))).standard_normal(count)


def noise_std_pa(params: PlantParameters) -> float:
    """Standard deviation [Pa] of the sensor noise, ``sqrt(noise_variance)``.

    The noise of sample k is ``noise_std_pa(params) * z_k`` everywhere (one multiply).
    """
    return math.sqrt(params.noise_variance)


def discrete_matrices(
    params: PlantParameters, period_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zero-order-hold matrices of the plant with its load cell, as the kernels take them.

    Parameters
    ----------
    params : PlantParameters
        Plant parameters.
    period_s : float
        Controller period [s] (used as ``period_s_from_ns(period_ns_from_s(period_s))``).

    Returns
    -------
    ad_t, bd, c : numpy.ndarray
        C-contiguous float64 of shapes (7, 7), (7,), (7,): the transposed ``Ad`` (as
        :func:`advance_kernel` takes it), ``Bd`` and ``C`` of the scaled states, input
        u [V], output sensed pressure [Pa].

    Raises
    ------
    ValueError
        If the model has a direct feedthrough (the sample would depend on its own command)
        or not :data:`N_STATES` states.
    """
    ss = params.plant_with_sensor()
    if np.any(ss.D != 0.0) or ss.n_states != N_STATES:
        raise ValueError(
            f"plant_with_sensor: the kernels need D = 0 and {N_STATES} states "
            f"(got {ss.n_states} states)"
        )
    ad, bd = discretize_zoh(ss, period_s_from_ns(period_ns_from_s(period_s)))
    return (
        np.ascontiguousarray(ad.T, dtype=np.float64),
        np.ascontiguousarray(bd[:, 0], dtype=np.float64),
        np.ascontiguousarray(ss.C[0], dtype=np.float64),
    )


class NoiseStream:
    """Sensor noise ``n_k`` drawn in blocks from ``Generator(PCG64(seed))``.

    Parameters
    ----------
    seed : int
        Noise seed, ``0 <= seed < 2**32``.
    block : int
        Samples drawn per refill; the values do not depend on it.
    """

    def __init__(self, seed: int, block: int = 4096) -> None:
        self._seed = int(seed)
        self._block = int(block)
        self.reset()

    @property
    def seed(self) -> int:
        """The seed of the stream."""
        return self._seed

    def reset(self, seed: int | None = None) -> None:
        """Restart the sequence (optionally with a new seed)."""
        if seed is not None:
            self._seed = int(seed)
        self._generator = Generator(PCG64(self._seed))
        self._start = 0
        self._values = self._generator.standard_normal(self._block)

    def unit(self, k: int) -> float:
        """Unit-variance draw ``z_k`` for sample ``k``.

        Parameters
        ----------
        k : int
            Sample index; samples are asked for in order (``k`` may repeat, and may not go
            back before the block of an earlier call).

        Returns
        -------
        float
            ``z_k``.

        Raises
        ------
        ValueError
            If ``k`` precedes the current block.
        """
        if k < self._start:
            raise ValueError(f"k: sample {k} precedes the noise buffer (starts at {self._start})")
        while k >= self._start + self._values.size:
            self._start += self._values.size
            self._values = self._generator.standard_normal(self._block)
        return float(self._values[k - self._start])


class CommandQueue:
    """The commands of a sampled twin that have not acted yet, oldest first: its delay line.

    A twin with a delay of ``d`` samples advances from sample k with ``u_{k-d}`` (0 for
    k < d). The queue starts with the ``d`` zeros; every command ``u_k`` is pushed when it
    arrives and popped when the twin advances with it, so commands may arrive ahead of
    their use (``apply``) or the twin may advance ahead of them (``advance`` while
    :attr:`ready`, the pipelined lockstep).

    Parameters
    ----------
    delay : int
        Command delay d [samples], >= 0.
    """

    def __init__(self, delay: int) -> None:
        if isinstance(delay, bool) or int(delay) != delay or delay < 0:
            raise ValueError(f"delay: must be an integer >= 0 samples (got {delay!r})")
        self._delay = int(delay)
        self._queue: deque[float] = deque()
        self.reset()

    @property
    def delay(self) -> int:
        """Command delay d [samples]."""
        return self._delay

    @property
    def ready(self) -> bool:
        """The command the next advance needs is in."""
        return bool(self._queue)

    def reset(self) -> None:
        """Back to the start of a trial: the ``d`` zeros only."""
        self._queue.clear()
        self._queue.extend([0.0] * self._delay)

    def push(self, command_v: float) -> None:
        """Add the command computed from the oldest sample not yet answered.

        Parameters
        ----------
        command_v : float
            Command [V], finite.

        Raises
        ------
        ValueError
            If it is not finite, or every published sample is answered already (the
            queue would hold a command for a sample not yet taken); nothing is added.
        """
        command_v = float(command_v)
        if not math.isfinite(command_v):
            raise ValueError(f"command_v: must be finite (got {command_v!r})")
        if len(self._queue) > self._delay:
            raise ValueError("command_v: every sample taken so far is answered already")
        self._queue.append(command_v)

    def pop(self) -> float:
        """The command acting over the next period [V], removed.

        Raises
        ------
        RuntimeError
            If it has not arrived (not :attr:`ready`).
        """
        if not self._queue:
            raise RuntimeError("advance: the command acting next has not arrived")
        return self._queue.popleft()


class SampledTwin:
    """What every sampled twin shares: the sample clock, the noise stream, the commands.

    Sample ``k`` is stamped ``k * period_ns``; a command delay of ``d`` samples is the
    :class:`CommandQueue`. Subclasses give :meth:`measure`, ``_step(command_v)`` (the
    state over one period under a command), and the same API over their plant
    (a :class:`sftb_sim.plant.Plant`): :attr:`plant`, :meth:`set_plant` (new parameters
    without a restart) and :meth:`reset` (which calls ``_restart``).

    Parameters
    ----------
    period_s : float
        Controller period [s]; held internally as whole nanoseconds.
    delay : int
        Command delay d [samples], >= 0: the command computed from sample k acts from
        sample ``k + d`` (d = 1 as on a real digital controller).
    noise_seed : int
        Seed of the sensor noise; ``reset`` restarts the same sequence.

    Notes
    -----
    Lockstep use: ``y = twin.measure()`` (sample k at :attr:`stamp_ns`), the controller
    answers ``u_k``, ``twin.apply(u_k)`` advances to sample ``k + 1``. Pipelined: ``advance()``
    while :attr:`ready` (it needs only ``u_{k-d}``) and ``enqueue(u_k)`` when ``u_k`` comes;
    the same arithmetic, so both give the same samples.
    """

    def __init__(self, period_s: float, delay: int, noise_seed: int) -> None:
        self._commands = CommandQueue(delay)
        self._period_ns = period_ns_from_s(period_s)
        self._noise = NoiseStream(noise_seed)
        self._k = 0

    @property
    def period_ns(self) -> int:
        """Controller period [ns]."""
        return self._period_ns

    @property
    def period_s(self) -> float:
        """Controller period [s], ``period_s_from_ns(period_ns)``."""
        return period_s_from_ns(self._period_ns)

    @property
    def delay(self) -> int:
        """Command delay [samples]."""
        return self._commands.delay

    @property
    def ready(self) -> bool:
        """:meth:`advance` can go: the command acting over the next period is in."""
        return self._commands.ready

    @property
    def noise_seed(self) -> int:
        """Seed of the sensor noise."""
        return self._noise.seed

    @property
    def sample_index(self) -> int:
        """Index k of the current sample."""
        return self._k

    @property
    def stamp_ns(self) -> int:
        """Stamp of the current sample [ns since the trial start], ``k * period_ns``."""
        return self._k * self._period_ns

    @property
    def time_s(self) -> float:
        """Time of the current sample [s], ``time_from_stamp_ns(stamp_ns)``."""
        return time_from_stamp_ns(self.stamp_ns)

    def measure(self) -> float:
        """Sensed pressure of the current sample [Pa] (the same value within a sample)."""
        raise NotImplementedError

    def load_kernels(self) -> None:
        """Load the compiled kernels a step runs, leaving the twin as it is.

        A process's first call of a compiled kernel takes about a second (numba reads it
        from its cache and sets up its target), which would otherwise fall on the first
        sample. A twin without compiled kernels has nothing to load.
        """

    @property
    def plant(self) -> Plant:
        """The current plant (its parameters and noise variance)."""
        raise NotImplementedError

    def set_plant(self, plant: Plant) -> None:
        """Change the plant's parameters without a restart (the physical state carries over)."""
        raise NotImplementedError

    def reset(
        self,
        noise_seed: int | None = None,
        signals: Mapping[str, Any] | None = None,
    ) -> None:
        """Return to rest at k = 0 and restart the noise (new seed and disturbance signals
        when given)."""
        raise NotImplementedError

    def _step(self, command_v: float) -> None:
        """Advance the state from sample k (:attr:`sample_index`) under ``command_v`` [V]."""
        raise NotImplementedError

    def _restart(self, noise_seed: int | None) -> None:
        """Sample 0, only the delay's zeros queued, the noise from its start."""
        self._commands.reset()
        self._k = 0
        self._noise.reset(noise_seed)

    def apply(self, command_v: float) -> None:
        """Apply the command computed from the current sample and advance one period.

        Parameters
        ----------
        command_v : float
            Command ``u_k`` [V] (already saturated by the controller), finite.

        Raises
        ------
        ValueError
            If the command is not finite, or the current sample is answered already by
            :meth:`enqueue` (the twin is left unchanged).
        """
        self.enqueue(command_v)
        self.advance()

    def enqueue(self, command_v: float) -> None:
        """Take the command computed from the oldest sample not yet answered (pipelined use).

        Raises
        ------
        ValueError
            As :meth:`CommandQueue.push`.
        """
        self._commands.push(command_v)

    def advance(self) -> None:
        """Advance one period with ``u_{k-d}``, the command that acts next.

        Raises
        ------
        RuntimeError
            If that command has not arrived (not :attr:`ready`).
        """
        self._step(self._commands.pop())
        self._k += 1


class DiscreteTwin(SampledTwin):
    """The sampled plant + load cell + noise, advanced one controller period at a time.

    Parameters
    ----------
    params : PlantParameters
        Plant parameters (including ``noise_variance`` [Pa^2]).
    period_s : float
        Controller period [s]; held internally as whole nanoseconds.
    delay : int
        Command delay d [samples], >= 0: the command computed from sample k acts from
        sample ``k + d`` (d = 1 as on a real digital controller).
    noise_seed : int
        Seed of the sensor noise; :meth:`reset` restarts the same sequence.

    Notes
    -----
    Used as every :class:`SampledTwin` (``measure``, then ``apply`` or ``advance`` and
    ``enqueue``).
    """

    def __init__(
        self,
        params: PlantParameters,
        period_s: float = DEFAULT_PERIOD_S,
        delay: int = DEFAULT_DELAY,
        noise_seed: int = 0,
    ) -> None:
        super().__init__(period_s, delay, noise_seed)
        self._no_delay = np.zeros(0)  # advance_kernel's delay line: the queue is the delay
        self._set_model(params)
        self._x = np.zeros(self._c.size)
        self._work = np.zeros(self._c.size)
        self.reset()

    def _set_model(self, params: PlantParameters) -> None:
        self._params = params
        self._ad_t, self._bd, self._c = discrete_matrices(params, self.period_s)
        self._scale = params.plant_with_sensor().state_scale
        self._noise_std = noise_std_pa(params)

    @property
    def plant(self) -> PlantParameters:
        """Current plant parameters."""
        return self._params

    @property
    def physical_state(self) -> np.ndarray:
        """Physical state ``[x1 x2 x3 [m], v1 v2 v3 [m/s], sensor [Pa*s]]`` (a copy)."""
        return self._x * self._scale

    def measure(self) -> float:
        """Sensed pressure of the current sample, ``C x_k + n_k`` [Pa].

        Returns
        -------
        float
            Repeated calls within a sample return the same value.
        """
        noise = self._noise_std * self._noise.unit(self._k)
        return measure_kernel(self._c, self._x, noise)

    def _step(self, command_v: float) -> None:
        advance_kernel(self._ad_t, self._bd, self._x, self._work, self._no_delay, 0, command_v)

    def load_kernels(self) -> None:
        """Load :func:`measure_kernel` and :func:`advance_kernel` for this twin's array
        types (a step on scratch copies: the state is unchanged)."""
        measure_kernel(self._c, self._x, 0.0)
        x, work = np.zeros_like(self._x), np.zeros_like(self._work)
        advance_kernel(self._ad_t, self._bd, x, work, self._no_delay, 0, 0.0)

    def reset(
        self,
        noise_seed: int | None = None,
        signals: Mapping[str, Any] | None = None,
    ) -> None:
        """Return to rest (zero state, empty delay line, k = 0) and restart the noise.

        Parameters
        ----------
        noise_seed : int, optional
            New seed for the following trials; by default the current seed, so every
            trial starts identically.
        signals : Mapping, optional
            Disturbance signals by input name, as :meth:`sftb_sim.chain.ChainTwin.reset`:
            the SFTB has no disturbance inputs, so only None or an empty mapping.

        Raises
        ------
        ValueError
            If ``signals`` names an input (the twin is left unchanged).
        """
        if signals:
            raise ValueError(f"the SFTB has no disturbance inputs (got {', '.join(signals)})")
        self._x[:] = 0.0
        self._restart(noise_seed)

    def set_plant(self, params: PlantParameters) -> None:
        """Change the plant parameters without a restart.

        The physical state (displacements, velocities, sensor state), the commands not yet
        acting, the sample index and the noise sequence carry over; the state is re-expressed
        in the new scaling and the new matrices and noise variance act from the next
        :meth:`advance` / :meth:`measure`.  Call :meth:`reset` for a fresh trial.

        Parameters
        ----------
        params : PlantParameters
            The new parameters.
        """
        physical = self.physical_state
        self._set_model(params)
        self._x[:] = physical / self._scale
