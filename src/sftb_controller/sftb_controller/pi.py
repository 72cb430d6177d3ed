"""Discrete PI control law with saturation, anti-windup and bumpless gain changes (pure).

The law at period ``Ts`` (FINDINGS, "the loop as deployed")::

    p_k = Kp * e_k
    I_k = I_{k-1} + Ki * Ts * e_k            (the integral includes the current error)
    v_k = p_k + I_k                           unsaturated command [V]
    u_k = clip(v_k, u_min, u_max)             command sent to the actuator [V]

so that ``u_k = Kp*e_k + Ki*Ts*sum_{j<=k} e_j`` while nothing saturates.

Anti-windup modes:

``"none"``
    The integral always integrates (the thesis's Simulink loop).
``"conditional"``
    Clamping: the increment ``Ki*Ts*e_k`` is skipped when ``v_k`` would lie outside
    ``[u_min, u_max]`` and the increment pushes it further out.
``"back_calculation"``
    After the output is computed the integral is corrected by
    ``I_k += (Ts/Tt) * (u_k - v_k)`` with tracking time ``Tt`` (default ``Kp/Ki``).

The per-sample arithmetic lives in the numba kernel :func:`pi_step`, which the controller
node (through :class:`PIController`) and the optimizer's jitted loop simulation
(``sftb_optimizer.design.simulate``) both call, so live and offline trials run the same code.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from sftb_sim.validation import finite_float

__all__ = [
    "ANTI_WINDUP_MODES",
    "PIConfig",
    "PIConfigError",
    "PIController",
    "StepResult",
    "initial_state",
    "pi_step",
]

#: Anti-windup mode names, in the order of their kernel codes.
ANTI_WINDUP_MODES: tuple[str, ...] = ("none", "conditional", "back_calculation")

# Layout of the kernel's configuration array.
_CFG_KP, _CFG_KI_TS, _CFG_U_MIN, _CFG_U_MAX, _CFG_MODE, _CFG_AW = range(6)
_CFG_SIZE = 6
# Layout of the kernel's state array.
_ST_INTEGRAL, _ST_LAST_ERROR = range(2)
_ST_SIZE = 2

_MODE_CONDITIONAL = 1
_MODE_BACK_CALCULATION = 2


class PIConfigError(ValueError):
    """A PI configuration value breaks a rule; the message names the field and the rule."""


@njit(cache=True, inline="always")
def pi_step(
    cfg: np.ndarray, state: np.ndarray, error: float
) -> tuple[float, float, float, float, bool]:
    """Advance the PI law by one sample.

    Parameters
    ----------
    cfg : numpy.ndarray
        Kernel configuration from :meth:`PIConfig.kernel_array`:
        ``[Kp [V/Pa], Ki*Ts [V/Pa], u_min [V], u_max [V], mode code, Ts/Tt [1]]``.
    state : numpy.ndarray
        ``[integral I [V], last error [Pa]]``, updated in place.
    error : float
        Error ``e_k = r_k - y_k`` [Pa].

    Returns
    -------
    tuple
        ``(p_term [V], i_term [V], unsaturated [V], command [V], saturated)``, where
        ``i_term`` is the integral used in this sample's output.
    """
    kp = cfg[_CFG_KP]
    u_min = cfg[_CFG_U_MIN]
    u_max = cfg[_CFG_U_MAX]
    mode = int(cfg[_CFG_MODE])
    p_term = kp * error
    increment = cfg[_CFG_KI_TS] * error
    integral = state[_ST_INTEGRAL] + increment
    unsaturated = p_term + integral
    if mode == _MODE_CONDITIONAL and (
        (unsaturated > u_max and increment > 0.0) or (unsaturated < u_min and increment < 0.0)
    ):
        integral = state[_ST_INTEGRAL]
        unsaturated = p_term + integral
    command = unsaturated
    saturated = False
    if unsaturated > u_max:
        command = u_max
        saturated = True
    elif unsaturated < u_min:
        command = u_min
        saturated = True
    if mode == _MODE_BACK_CALCULATION:
        state[_ST_INTEGRAL] = integral + cfg[_CFG_AW] * (command - unsaturated)
    else:
        state[_ST_INTEGRAL] = integral
    state[_ST_LAST_ERROR] = error
    return p_term, integral, unsaturated, command, saturated


def initial_state() -> np.ndarray:
    """Return the kernel state at rest.

    Returns
    -------
    numpy.ndarray
        ``[integral I = 0 V, last error = 0 Pa]`` for :func:`pi_step`.
    """
    return np.zeros(_ST_SIZE)


def _finite(name: str, value: float) -> float:
    """Return ``value`` as float, or raise :class:`PIConfigError` if it is not finite."""
    return finite_float(name, value, PIConfigError)


@dataclass(frozen=True)
class PIConfig:
    """Validated configuration of the discrete PI law.

    Parameters
    ----------
    kp : float
        Proportional gain [V/Pa], finite and >= 0.
    ki : float
        Integral gain [V/(Pa*s)], finite and >= 0; 0 gives a P-only law.
    period_s : float
        Controller period Ts [s], finite and > 0.
    u_min_v, u_max_v : float
        Command limits [V], finite, ``u_min_v < u_max_v``.
    anti_windup : str
        One of :data:`ANTI_WINDUP_MODES`.
    tracking_time_s : float or None
        Back-calculation tracking time Tt [s], finite and >= ``period_s`` when given.
        ``None`` means ``Kp/Ki`` floored at ``period_s`` (so ``Ts/Tt <= 1``); with
        ``Ki == 0`` there is no integral action and no tracking.

    Raises
    ------
    PIConfigError
        Naming the offending field and the rule it breaks.
    """

    kp: float
    ki: float
    period_s: float
    u_min_v: float = -10.0
    u_max_v: float = 10.0
    anti_windup: str = "none"
    tracking_time_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "period_s", "u_min_v", "u_max_v"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        if self.kp < 0.0:
            raise PIConfigError(f"kp: must be >= 0 (got {self.kp!r})")
        if self.ki < 0.0:
            raise PIConfigError(f"ki: must be >= 0 (got {self.ki!r})")
        if self.period_s <= 0.0:
            raise PIConfigError(f"period_s: must be > 0 (got {self.period_s!r})")
        if not self.u_min_v < self.u_max_v:
            raise PIConfigError(
                f"u_min_v: must be < u_max_v (got {self.u_min_v!r} >= {self.u_max_v!r})"
            )
        if self.anti_windup not in ANTI_WINDUP_MODES:
            raise PIConfigError(
                f"anti_windup: must be one of {ANTI_WINDUP_MODES} (got {self.anti_windup!r})"
            )
        if self.tracking_time_s is not None:
            tt = _finite("tracking_time_s", self.tracking_time_s)
            if tt < self.period_s:
                raise PIConfigError(
                    f"tracking_time_s: must be >= period_s = {self.period_s!r} (got {tt!r})"
                )
            object.__setattr__(self, "tracking_time_s", tt)

    @property
    def tracking_gain(self) -> float:
        """Back-calculation correction gain ``Ts/Tt`` [1], in ``[0, 1]``."""
        if self.tracking_time_s is not None:
            return self.period_s / self.tracking_time_s
        if self.ki == 0.0:
            return 0.0
        return min(1.0, self.period_s * self.ki / self.kp) if self.kp > 0.0 else 1.0

    def kernel_array(self) -> np.ndarray:
        """Return the configuration array that :func:`pi_step` reads.

        Returns
        -------
        numpy.ndarray
            float64 array ``[Kp, Ki*Ts, u_min, u_max, mode code, Ts/Tt]``.
        """
        cfg = np.empty(_CFG_SIZE)
        cfg[_CFG_KP] = self.kp
        cfg[_CFG_KI_TS] = self.ki * self.period_s
        cfg[_CFG_U_MIN] = self.u_min_v
        cfg[_CFG_U_MAX] = self.u_max_v
        cfg[_CFG_MODE] = ANTI_WINDUP_MODES.index(self.anti_windup)
        cfg[_CFG_AW] = self.tracking_gain
        return cfg


@dataclass(frozen=True, slots=True)
class StepResult:
    """Outcome of one PI sample (all in volts)."""

    p_term: float
    """Proportional term ``Kp*e_k`` [V]."""
    i_term: float
    """Integral term used in this sample's output [V]."""
    unsaturated: float
    """``p_term + i_term`` before saturation [V]."""
    command: float
    """Saturated command sent to the actuator [V]."""
    saturated: bool
    """True when ``command`` was clipped to the limits."""


class PIController:
    """Stateful discrete PI controller driving the :func:`pi_step` kernel.

    Parameters
    ----------
    config : PIConfig
        Validated law configuration.

    Notes
    -----
    Gain changes are bumpless: :meth:`set_gains` re-bases the integral so that the new
    gains applied to the last error give the same unsaturated output as the old ones,
    ``Kp'*e_last + I' = Kp*e_last + I``.  With a constant error ``e`` the first output
    after the change therefore differs from the last one only by the new integral
    increment ``Ki'*Ts*e`` (exactly zero when ``Ki' = 0``), as in a sample without a change.
    """

    def __init__(self, config: PIConfig) -> None:
        self._config = config
        self._cfg = config.kernel_array()
        self._state = initial_state()

    @property
    def config(self) -> PIConfig:
        """The current configuration."""
        return self._config

    @property
    def integral_v(self) -> float:
        """The integral state ``I`` [V] carried to the next sample."""
        return float(self._state[_ST_INTEGRAL])

    def step(self, error: float) -> StepResult:
        """Run one sample of the law.

        Parameters
        ----------
        error : float
            Error ``e_k = r_k - y_k`` [Pa]; must be finite.

        Returns
        -------
        StepResult
            The terms and the (saturated) command of this sample.

        Raises
        ------
        ValueError
            If ``error`` is not finite (the state is left unchanged).
        """
        error = float(error)
        if not math.isfinite(error):
            raise ValueError(f"error: must be finite (got {error!r})")
        return StepResult(*pi_step(self._cfg, self._state, error))

    def set_gains(self, kp: float, ki: float) -> None:
        """Change both gains at once, bumplessly.

        Parameters
        ----------
        kp : float
            New proportional gain [V/Pa].
        ki : float
            New integral gain [V/(Pa*s)].

        Raises
        ------
        PIConfigError
            If the new gains are invalid; the controller is then left unchanged.
        """
        self.reconfigure(dataclasses.replace(self._config, kp=kp, ki=ki))

    def reconfigure(self, config: PIConfig) -> None:
        """Replace the whole configuration; gain changes are bumpless as in :meth:`set_gains`.

        Parameters
        ----------
        config : PIConfig
            The new configuration.
        """
        self._state[_ST_INTEGRAL] += (self._config.kp - config.kp) * self._state[_ST_LAST_ERROR]
        self._config = config
        self._cfg = config.kernel_array()

    def load_kernels(self) -> None:
        """Load the compiled :func:`pi_step` now (a sample on scratch state: this law is
        unchanged), so that a process's first sample does not wait about a second for
        numba to read it from its cache."""
        pi_step(self._cfg, initial_state(), 0.0)

    def reset(self) -> None:
        """Return to rest: zero integral, no last error."""
        self._state[:] = 0.0
