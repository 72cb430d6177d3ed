"""Linear PI loops around the SFTB: the thesis's continuous loop and the loop as deployed.

Both loops close ``e = r - (H*y + n)`` through a PI controller, with the plant ``G`` (command u
[V] to pressure y [Pa]) and the capacitive load cell ``H(s) = K s/(s + p)``
(:mod:`sftb_sim.plant`). Saturation (+-10 V) belongs to the simulation; these are the linear
loops.

- ``"continuous"``: ``C(s) = Kp + Ki/s`` (thesis Appendix A; P only when ``Ki <= eps``).
- ``"deployed"``: sampled at ``Ts``, ``u_k = Kp e_k + Ki Ts sum_{j<=k} e_j``; the command computed
  from sample k is applied after ``d`` samples (over ``[t_{k+d}, t_{k+d+1})``) through a
  zero-order hold; the noise is added to the sampled measurement.

The cancelled mode. ``H`` has a zero at s = 0 that cancels the PI integrator exactly:
``(Kp + Ki/s) H(s) = K (Kp s + Ki)/(s + p)``. The closed loop therefore always has one eigenvalue
at exactly 0 (continuous) or 1 (deployed: the hold keeps the zero at z = 1). It is the drift of
``x_I + K x_s`` (integrator plus K times the sensor state), driven by ``r - n`` and untouched by
the feedback. Stability is decided on the remaining poles, computed from a loop realisation
in which the cancellation is carried out exactly: with ``F(s) = K G(s)/(s + p)``
(states of plant and sensor, output K times the sensor state) ``H G = s F`` and

- continuous: ``L(s) = (Kp s + Ki) F(s)``;
- deployed: ``(H G)_zoh(z) = (z - 1) F_imp(z)`` with ``F_imp(z) = C_F (zI - e^{A_F Ts})^{-1} B_F``
  (the z-transform of the sampled impulse response of F), hence
  ``L(z) = ((Kp + Ki Ts) z - Kp) z^{-d} F_imp(z)``.

These forms are also used for the open-loop frequency responses; they are evaluated from the
eigen-decomposition of the (scaled) plant-and-sensor matrix, never from transfer-function
polynomials (with gains of 1e12 Pa/m those are too ill-conditioned).
"""

from __future__ import annotations

import functools
import math
import numbers
from dataclasses import dataclass

import numpy as np

from sftb_sim.contracts import DEFAULT_DELAY, DEFAULT_PERIOD_S
from sftb_sim.plant import Plant, StateSpace, discretize_zoh

LOOPS = ("continuous", "deployed")
"""Loop models: the thesis's continuous-time PI, or the sampled PI with hold and delay."""

INTEGRATOR_THRESHOLD = float(np.finfo(float).eps)
"""``Ki`` at or below this is no integral action (thesis Appendix A: ``Ki > eps``)."""

INTEGRATOR_SCALE_PA_S = 1.0e4
"""Scale of the integrator state [Pa*s] in the closed-loop models."""

EIGENVECTOR_COND_LIMIT = 1.0e8
"""Above this eigenvector condition number, responses use direct solves instead of modes."""

_LOOP_INPUTS = ("r: reference [Pa]", "n: measurement noise [Pa]")
_LOOP_OUTPUTS = ("e: error on the sensed pressure [Pa]", "u: command [V]")


def validated_gains(kp: float, ki: float) -> tuple[float, float]:
    """Validate PI gains.

    Parameters
    ----------
    kp
        Proportional gain [V/Pa], finite and >= 0.
    ki
        Integral gain [V/(Pa*s)], finite and >= 0.

    Returns
    -------
    tuple[float, float]
        The gains as floats.

    Raises
    ------
    ValueError
        Naming the gain that is not a finite, non-negative real number.
    """
    for name, value in (("kp", kp), ("ki", ki)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ValueError(f"{name}: must be a real number (got {type(value).__name__})")
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name}: must be finite and >= 0 (got {value!r})")
    return float(kp), float(ki)


def check_timing(period_s: float, delay: int) -> tuple[float, int]:
    """Validate the controller period and the command delay.

    Parameters
    ----------
    period_s
        Controller period [s], finite and > 0.
    delay
        Samples between a measurement and the application of its command, integer >= 0.

    Returns
    -------
    tuple[float, int]
        The validated values.

    Raises
    ------
    ValueError
        Naming the invalid argument.
    """
    if isinstance(period_s, bool) or not isinstance(period_s, numbers.Real):
        raise ValueError(f"period_s: must be a real number (got {type(period_s).__name__})")
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ValueError(f"period_s: must be finite and > 0 s (got {period_s!r})")
    if isinstance(delay, bool) or not isinstance(delay, numbers.Integral) or delay < 0:
        raise ValueError(f"delay: must be an integer >= 0 samples (got {delay!r})")
    return float(period_s), int(delay)


@dataclass(frozen=True)
class LoopModel:
    """The loop an analysis or a simulation closes: its model, sample period and delay.

    Parameters
    ----------
    kind
        ``"deployed"`` (sampled PI, zero-order hold, ``delay`` samples) or ``"continuous"``
        (the thesis's continuous-time PI).
    period_s
        Sample period [s], finite and > 0 (continuous loop: the simulation's noise hold).
    delay
        Samples between a measurement and the application of its command, integer >= 0;
        None: ``DEFAULT_DELAY`` on the deployed loop, 0 on the continuous one (which has no
        sample delay and refuses any other value).

    Raises
    ------
    ValueError
        Naming the invalid field (``loop`` for the kind, ``period_s``, ``delay``).
    """

    kind: str = "deployed"
    period_s: float = DEFAULT_PERIOD_S
    delay: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in LOOPS:
            raise ValueError(f"loop: must be one of {', '.join(LOOPS)} (got {self.kind!r})")
        delay = DEFAULT_DELAY if self.delay is None else self.delay
        if self.kind == "continuous":
            if self.delay is not None and (isinstance(self.delay, bool) or self.delay != 0):
                raise ValueError(
                    f"delay: the continuous loop has no sample delay (got {self.delay!r})"
                )
            delay = 0
        period_s, delay = check_timing(self.period_s, delay)
        object.__setattr__(self, "period_s", period_s)
        object.__setattr__(self, "delay", delay)

    @property
    def description(self) -> dict[str, str | float | int]:
        """``{"model", "period_s", "delay"}``: the loop as results and reports name it."""
        return {"model": self.kind, "period_s": self.period_s, "delay": self.delay}


DEPLOYED_LOOP = LoopModel()
"""The deployed loop at the default period and delay (the default of every analysis)."""


def checked_loop(loop: LoopModel) -> LoopModel:
    """``loop`` if it is a :class:`LoopModel`, else a TypeError that says what to pass."""
    if not isinstance(loop, LoopModel):
        raise TypeError(f"loop: must be a LoopModel, e.g. LoopModel('continuous') (got {loop!r})")
    return loop


def has_integrator(ki: float) -> bool:
    """Return whether ``ki`` [V/(Pa*s)] gives integral action (``ki > INTEGRATOR_THRESHOLD``)."""
    return ki > INTEGRATOR_THRESHOLD


def _effective_gains(kp: float, ki: float) -> tuple[float, float]:
    """Validated gains, with ``ki`` set to 0 when it gives no integral action."""
    kp, ki = validated_gains(kp, ki)
    return kp, (ki if has_integrator(ki) else 0.0)


# ----------------------------------------------------------------------------------------------
# Closed-loop models


def closed_loop_continuous(p: Plant, kp: float, ki: float) -> StateSpace:
    """Continuous closed loop with the thesis's PI, inputs [r, n], outputs [e, u].

    Parameters
    ----------
    p
        Plant parameters.
    kp, ki
        PI gains [V/Pa], [V/(Pa*s)].

    Returns
    -------
    StateSpace
        States: the seven scaled plant-and-sensor states, then (if ``ki`` gives integral
        action) the integrator of e, scaled by ``INTEGRATOR_SCALE_PA_S``. Inputs r, n [Pa];
        outputs e [Pa], u [V]. One eigenvalue is exactly 0 when there is an integrator.
    """
    kp, ki = validated_gains(kp, ki)
    ps = p.plant_with_sensor()
    n = ps.n_states
    # e = [1, -1] [r, n] - Cps z
    e_state = -ps.C
    e_input = np.array([[1.0, -1.0]])
    if has_integrator(ki):
        scale = INTEGRATOR_SCALE_PA_S
        u_state = np.hstack([kp * e_state, [[ki * scale]]])
        e_state = np.hstack([e_state, [[0.0]]])
        A = np.zeros((n + 1, n + 1))
        A[:n, :n] = ps.A
        A[n, :] = e_state / scale
        A[:n, :] += ps.B @ u_state
        B = np.vstack([ps.B @ (kp * e_input), e_input / scale])
        state_scale = np.append(ps.state_scale, scale)
        state_names = (*ps.state_names, "integral of e [Pa*s]")
    else:
        u_state = kp * e_state
        A = ps.A + ps.B @ u_state
        B = ps.B @ (kp * e_input)
        state_scale = ps.state_scale
        state_names = ps.state_names
    return StateSpace(
        A=A,
        B=B,
        C=np.vstack([e_state, u_state]),
        D=np.vstack([e_input, kp * e_input]),
        state_scale=state_scale,
        state_names=state_names,
        input_names=_LOOP_INPUTS,
        output_names=_LOOP_OUTPUTS,
    )


def closed_loop_deployed(
    p: Plant, kp: float, ki: float, period_s: float = DEFAULT_PERIOD_S, delay: int = DEFAULT_DELAY
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Discrete closed loop as deployed, inputs [r_k, n_k], outputs [e_k, u_k].

    Parameters
    ----------
    p
        Plant parameters.
    kp, ki
        PI gains [V/Pa], [V/(Pa*s)]: ``u_k = kp e_k + ki Ts sum_{j<=k} e_j``.
    period_s
        Controller period Ts [s].
    delay
        Samples d after which ``u_k`` is applied: over ``[t_{k+d}, t_{k+d+1})``.

    Returns
    -------
    Phi, Gamma, Cout, Dout
        ``s_{k+1} = Phi s_k + Gamma [r_k, n_k]``, ``[e_k, u_k] = Cout s_k + Dout [r_k, n_k]``.
        State: the seven scaled plant-and-sensor states at ``t_k`` (exact zero-order hold), the
        integrator ``Ts sum_{j<k} e_j`` scaled by ``INTEGRATOR_SCALE_PA_S`` (if ``ki`` gives
        integral action), then ``u_{k-1}, ..., u_{k-d}`` [V]. One eigenvalue is exactly 1 when
        there is an integrator.
    """
    kp, ki = validated_gains(kp, ki)
    period_s, delay = check_timing(period_s, delay)
    return _deployed_loop(p.plant_with_sensor(), kp, ki, period_s, delay)


def _deployed_loop(
    ps: StateSpace, kp: float, ki: float, period_s: float, delay: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`closed_loop_deployed` around a plant-and-sensor model ``ps`` (checked inputs)."""
    Ad, Bd = discretize_zoh(ps, period_s)
    n = ps.n_states
    integrator = has_integrator(ki)
    n_i = 1 if integrator else 0
    size = n + n_i + delay
    # e_k = Ce s_k + De w_k ; u_k = Cu s_k + Du w_k
    Ce = np.zeros((1, size))
    Ce[0, :n] = -ps.C[0]
    De = np.array([[1.0, -1.0]])
    if integrator:
        scale = INTEGRATOR_SCALE_PA_S
        Cu = (kp + ki * period_s) * Ce
        Cu[0, n] = ki * scale
        Du = (kp + ki * period_s) * De
    else:
        Cu = kp * Ce
        Du = kp * De
    Phi = np.zeros((size, size))
    Gamma = np.zeros((size, 2))
    Phi[:n, :n] = Ad
    if delay == 0:
        Phi[:n] += Bd @ Cu
        Gamma[:n] = Bd @ Du
    else:
        Phi[:n, size - 1] = Bd[:, 0]  # v_k = u_{k-d}
        first = n + n_i
        Phi[first] = Cu[0]
        Gamma[first] = Du[0]
        for i in range(first + 1, size):
            Phi[i, i - 1] = 1.0
    if integrator:
        Phi[n] += Ce[0] * period_s / scale
        Phi[n, n] += 1.0
        Gamma[n] = De[0] * period_s / scale
    return Phi, Gamma, np.vstack([Ce, Cu]), np.vstack([De, Du])


# ----------------------------------------------------------------------------------------------
# Open-loop frequency responses, from the cancellation-free realisation described above


@dataclass(frozen=True)
class _LoopRealisation:
    """``F(s) = K G(s)/(s + p) = C_F (sI - A)^{-1} B`` on the scaled plant-and-sensor states."""

    A: np.ndarray  # (7, 7), as plant_with_sensor
    B: np.ndarray  # (7, 1), as plant_with_sensor
    C_F: np.ndarray  # (1, 7): K times the (unscaled) sensor state


def _realisation(p: Plant) -> _LoopRealisation:
    """The cancellation-free realisation of the SFTB or of a chain channel (capacitive cell)."""
    ps = p.plant_with_sensor()
    C_F = np.zeros((1, ps.n_states))
    C_F[0, -1] = p.sensor_gain * p.sensor_state_space().state_scale[0]
    return _LoopRealisation(A=ps.A, B=ps.B, C_F=C_F)


def _loop_modes(p: Plant) -> tuple:
    """``(realisation, eig, C_F V, V^{-1} B)`` of :class:`LoopResponse`'s modal form (the last
    three None without safe modes), once per plant and conditioning limit (the tests vary
    it): a search evaluates each plant with many gain pairs. Same arrays, read-only. The SFTB's
    parameters are cached by value, a chain model (immutable, no ``__eq__``) by identity."""
    return _cached_loop_modes(p, EIGENVECTOR_COND_LIMIT)


def _compute_loop_modes(p: Plant) -> tuple:
    real = _realisation(p)
    eig = eigendecomposition(real.A)
    if eig is None:
        return real, None, None, None
    _, V, W = eig
    return real, eig, (real.C_F @ V)[0], (W @ real.B)[:, 0]


@functools.lru_cache(maxsize=256)
def _cached_loop_modes(p: Plant, _limit: float) -> tuple:
    out = _compute_loop_modes(p)
    real, eig = out[0], out[1] or ()
    for array in (real.A, real.B, real.C_F, *eig, *(a for a in out[2:] if a is not None)):
        array.flags.writeable = False
    return out


def _resistive(p: Plant) -> bool:
    """Whether the load cell is resistive (``K p/(s + p)``: no zero to cancel the integrator)."""
    return p.sensor_kind != "capacitive"


def _check_loop_of(p: Plant, loop: LoopModel) -> None:
    """The cancellation-free forms need the capacitive cell's zero: a resistive cell (nothing
    cancelled) has the deployed loop only."""
    checked_loop(loop)
    if _resistive(p) and loop.kind != "deployed":
        raise ValueError(
            f"loop: a resistive load cell has the deployed loop only (got {loop.kind!r})"
        )


def eigendecomposition(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Eigen-decomposition ``A = V diag(values) V^{-1}``, if it is safe to evaluate with.

    Parameters
    ----------
    A
        Square matrix (scaled states).

    Returns
    -------
    tuple or None
        ``(values, V, V^{-1})``, or None when the 1-norm condition number
        ``|V|_1 |V^{-1}|_1`` exceeds :data:`EIGENVECTOR_COND_LIMIT` or V is singular (nearly
        defective A), in which case callers fall back to direct solves. (The 1-norm figure
        lies within a factor n of the 2-norm one and needs no singular values: a search
        decomposes thousands of plants.)
    """
    values, vectors = np.linalg.eig(A)
    try:
        inverse = np.linalg.inv(vectors)
    except np.linalg.LinAlgError:
        return None
    cond = np.abs(vectors).sum(axis=0).max() * np.abs(inverse).sum(axis=0).max()
    if not cond <= EIGENVECTOR_COND_LIMIT:
        return None
    return values, vectors, inverse


def transition_matrix(A: np.ndarray, period_s: float) -> np.ndarray:
    """State transition matrix ``exp(A Ts)``.

    From the eigen-decomposition (``V diag(exp(lambda Ts)) V^{-1}``, several times faster than
    a Pade approximation for these stiff matrices) when it is well conditioned, else
    :func:`scipy.linalg.expm`.

    Parameters
    ----------
    A
        Real square matrix [1/s].
    period_s
        Time step Ts [s].

    Returns
    -------
    numpy.ndarray
        Real matrix ``exp(A Ts)``.
    """
    eig = eigendecomposition(A)
    if eig is None:
        import scipy.linalg  # here: clients import this module without computing

        return scipy.linalg.expm(A * period_s)
    values, V, W = eig
    return ((V * np.exp(values * period_s)) @ W).real


def _resolvent_rows(
    M: np.ndarray, B: np.ndarray, rows: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """``rows (xI - M)^{-1} B`` at every point x by batched solves; shape (len(points), q)."""
    shifted = points[:, np.newaxis, np.newaxis] * np.eye(M.shape[0]) - M
    solution = np.linalg.solve(shifted, np.broadcast_to(B.astype(complex), (len(points), *B.shape)))
    return (rows @ solution)[..., 0]


class LoopResponse:
    """Open-loop frequency response L of one loop, prepared once, evaluated many times.

    ``"continuous"``: ``L(jw) = C(jw) H(jw) G(jw)``; ``"deployed"``:
    ``L = C(z) z^{-d} (H G)_zoh(z)`` at ``z = exp(j w Ts)``. Both are evaluated in the
    cancellation-free form of the module docstring, from the eigen-decomposition of the scaled
    plant-and-sensor matrix (batched solves if its eigenvectors are ill-conditioned).

    A resistive load cell (a chain channel's; no zero at s = 0, nothing cancelled) has the
    deployed loop only, and L is evaluated directly,
    ``C(z) z^{-d} (H G)_zoh(z)`` with ``C(z) = ((Kp + Ki Ts) z - Kp)/(z - 1)``, by batched
    solves.

    Parameters
    ----------
    p
        Plant parameters, or a chain channel's model.
    kp, ki
        PI gains [V/Pa], [V/(Pa*s)].
    loop
        The loop model, period and delay (the period and delay count on the deployed loop only).
    """

    def __init__(self, p: Plant, kp: float, ki: float, loop: LoopModel = DEPLOYED_LOOP) -> None:
        kp, ki = _effective_gains(kp, ki)
        _check_loop_of(p, loop)
        self.loop = loop.kind
        if loop.kind == "continuous":
            self.period_s, self.delay = None, None
        else:
            self.period_s, self.delay = loop.period_s, loop.delay
        self._integrating = None
        if _resistive(p):
            ps = p.plant_with_sensor()
            self._poles = None
            self._matrix, self._B = discretize_zoh(ps, self.period_s)
            self._rows = ps.C
            self._integrating = (kp + ki * self.period_s, kp) if has_integrator(ki) else None
            if self._integrating is None:
                self._rows = kp * ps.C
            return
        real, eig, left, right = _loop_modes(p)
        self._B = real.B
        # Continuous: (kp s + ki) F(s) = C_F (kp A + ki I)(sI - A)^{-1} B, as C_F B = 0.
        # Deployed: c(z) F_imp(z) = C_F (c1 Phi - kp I)(zI - Phi)^{-1} B, c(z) = c1 z - kp,
        # c1 = kp + ki Ts (the direct term c1 C_F B vanishes too).
        if eig is not None:
            values = eig[0]
            if self.loop == "continuous":
                self._poles = values
                factor = kp * values + ki
            else:
                self._poles = np.exp(values * self.period_s)
                factor = (kp + ki * self.period_s) * self._poles - kp
            self._weights = left * factor * right
            return
        self._poles = None
        if self.loop == "continuous":
            self._matrix = real.A
            self._rows = real.C_F @ (kp * real.A + ki * np.eye(real.A.shape[0]))
        else:
            import scipy.linalg  # (see above)

            self._matrix = scipy.linalg.expm(real.A * self.period_s)
            self._rows = real.C_F @ (
                (kp + ki * self.period_s) * self._matrix - kp * np.eye(real.A.shape[0])
            )

    @property
    def modal_form(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(poles, weights)`` of ``L = x^{-d} sum_k weights_k / (x - poles_k)``, or None.

        ``x = j w`` (continuous, ``d = 0``) or ``exp(j w Ts)`` (deployed, ``d`` = delay); None
        when L is evaluated by direct solves (ill-conditioned modes, resistive load cell).
        Read-only arrays, for compiled evaluations of the same formula as :meth:`__call__`.
        """
        if self._poles is None:
            return None
        for array in (self._poles, self._weights):
            array.flags.writeable = False
        return self._poles, self._weights

    def __call__(self, omega_rad_s: np.ndarray | float) -> np.ndarray:
        """Evaluate L at angular frequencies [rad/s] (any shape; finite at w = 0)."""
        omega = np.asarray(omega_rad_s, dtype=float)
        flat = omega.ravel()
        points = 1j * flat if self.loop == "continuous" else np.exp(1j * flat * self.period_s)
        if self._poles is not None:
            response = (1.0 / (points[:, np.newaxis] - self._poles)) @ self._weights
        else:
            response = _resolvent_rows(self._matrix, self._B, self._rows, points)[:, 0]
        if self._integrating is not None:  # resistive cell: the PI's own C(z), pole at z = 1
            c1, c0 = self._integrating
            response = response * (c1 * points - c0) / (points - 1.0)
        if self.loop == "deployed":
            response = response * points ** (-self.delay)
        return response.reshape(omega.shape)


def loop_frequency_response(
    p: Plant,
    kp: float,
    ki: float,
    omega_rad_s: np.ndarray,
    loop: LoopModel = DEPLOYED_LOOP,
) -> np.ndarray:
    """Open-loop frequency response L of the continuous or the deployed loop.

    Parameters
    ----------
    p
        Plant parameters.
    kp, ki
        PI gains [V/Pa], [V/(Pa*s)].
    omega_rad_s
        Angular frequencies [rad/s] (>= 0; for the deployed loop meaningful up to pi/Ts).
    loop
        ``"continuous"``: ``L = C(jw) H(jw) G(jw)``; ``"deployed"``:
        ``L = C(z) z^{-d} (H G)_zoh(z)`` at ``z = exp(j w Ts)``, with the model's period Ts and
        delay d.

    Returns
    -------
    numpy.ndarray
        Complex L, same shape as ``omega_rad_s`` (finite at w = 0: the cancellation is exact).
    """
    return LoopResponse(p, kp, ki, loop)(omega_rad_s)


def sensed_plant_response_zoh(p: Plant, omega_rad_s: np.ndarray, period_s: float) -> np.ndarray:
    """Frequency response of the held, sampled plant and sensor ``(H G)_zoh(exp(j w Ts))``.

    Computed directly from :func:`sftb_sim.plant.discretize_zoh` by batched solves; used to
    check the cancellation-free form ``(z - 1) F_imp(z)``.

    Parameters
    ----------
    p
        Plant parameters.
    omega_rad_s
        Angular frequencies [rad/s].
    period_s
        Sample period [s].

    Returns
    -------
    numpy.ndarray
        Complex response [Pa/V], same shape as ``omega_rad_s``.
    """
    omega = np.asarray(omega_rad_s, dtype=float)
    ps = p.plant_with_sensor()
    Ad, Bd = discretize_zoh(ps, period_s)
    z = np.exp(1j * omega.ravel() * period_s)
    return _resolvent_rows(Ad, Bd, ps.C, z)[:, 0].reshape(omega.shape)


def open_loop_modes(p: Plant, loop: LoopModel = DEPLOYED_LOOP) -> tuple[np.ndarray, np.ndarray]:
    """Frequencies and half-bandwidths of the plant-and-sensor modes as the loop sees them.

    Parameters
    ----------
    p
        Plant parameters.
    loop
        ``"continuous"`` (w = |Im s|, half-bandwidth |Re s|) or ``"deployed"`` (aliased:
        w = |arg z|/Ts, half-bandwidth |ln|z||/Ts, with z = exp(s Ts) at the model's period).

    Returns
    -------
    omega_rad_s, half_bandwidth_rad_s
        One entry per mode (complex pairs counted once).
    """
    period_s = checked_loop(loop).period_s
    A = p.plant_with_sensor().A
    values = np.linalg.eigvals(A)
    values = values[values.imag >= 0.0]
    if loop.kind == "continuous":
        return np.abs(values.imag), np.abs(values.real)
    z = np.exp(values * period_s)
    return np.abs(np.angle(z)) / period_s, np.abs(np.log(np.abs(z))) / period_s


# ----------------------------------------------------------------------------------------------
# Closed-loop poles and stability


@dataclass(frozen=True, eq=False)
class ClosedLoopPoles:
    """Closed-loop poles and the stability verdict.

    Attributes
    ----------
    loop
        ``"continuous"`` or ``"deployed"``.
    poles
        The poles that decide stability (rad/s for continuous, z for deployed), excluding the
        cancelled mode.
    cancelled_modes
        1 if there is an integrator (its pole, exactly 0 / exactly 1, is cancelled by the
        sensor's zero and excluded from ``poles``), else 0.
    stable
        All of ``poles`` strictly in the left half-plane / strictly inside the unit circle.
    max_real_part_rad_s
        Largest real part of ``poles`` [rad/s] (continuous; None for deployed).
    spectral_radius
        Largest modulus of ``poles`` (deployed; None for continuous).
    period_s, delay
        Controller period [s] and command delay [samples] (deployed; None for continuous).
    """

    loop: str
    poles: np.ndarray
    cancelled_modes: int
    stable: bool
    max_real_part_rad_s: float | None
    spectral_radius: float | None
    period_s: float | None
    delay: int | None


def closed_loop_poles(
    p: Plant,
    kp: float,
    ki: float,
    loop: LoopModel = DEPLOYED_LOOP,
) -> ClosedLoopPoles:
    """Closed-loop poles without the cancelled integrator mode, and the stability verdict.

    Parameters
    ----------
    p
        Plant parameters, or a chain channel's model.
    kp, ki
        PI gains [V/Pa], [V/(Pa*s)].
    loop
        The loop model, period and delay (a resistive load cell: the deployed loop only).

    Returns
    -------
    ClosedLoopPoles
        Capacitive load cell: the remaining poles (plant and sensor states, plus d deployed),
        the cancelled-mode count and the verdict. Resistive load cell (no zero at s = 0,
        nothing cancelled): every eigenvalue of the sampled loop of
        :func:`closed_loop_deployed` (plant and sensor states, integrator, delay line).
    """
    kp, ki = _effective_gains(kp, ki)
    _check_loop_of(p, loop)
    period_s, delay = loop.period_s, loop.delay
    if _resistive(p):
        poles = np.linalg.eigvals(_deployed_loop(p.plant_with_sensor(), kp, ki, period_s, delay)[0])
        radius = float(np.max(np.abs(poles)))
        return ClosedLoopPoles(
            loop="deployed",
            poles=poles,
            cancelled_modes=0,
            stable=radius < 1.0,
            max_real_part_rad_s=None,
            spectral_radius=radius,
            period_s=period_s,
            delay=delay,
        )
    real = _realisation(p)
    cancelled = 1 if ki > 0.0 else 0
    if loop.kind == "continuous":
        # Remaining loop: L = (kp s + ki) F(s), unity negative feedback.
        rows = kp * real.C_F @ real.A + ki * real.C_F
        poles = np.linalg.eigvals(real.A - real.B @ rows)
        max_real = float(np.max(poles.real))
        return ClosedLoopPoles(
            loop=loop.kind,
            poles=poles,
            cancelled_modes=cancelled,
            stable=max_real < 0.0,
            max_real_part_rad_s=max_real,
            spectral_radius=None,
            period_s=None,
            delay=None,
        )
    return _deployed_poles(real, kp, ki, period_s, delay, cancelled)


def _deployed_poles(
    real: _LoopRealisation, kp: float, ki: float, period_s: float, delay: int, cancelled: int
) -> ClosedLoopPoles:
    """Deployed-loop poles of the cancellation-free realisation (checked inputs)."""
    Phi = transition_matrix(real.A, period_s)
    # Remaining loop: L = z^{-d} (rows (zI - Phi)^{-1} B), rows from c(z) = (kp + ki Ts) z - kp.
    rows = (kp + ki * period_s) * real.C_F @ Phi - kp * real.C_F
    n = Phi.shape[0]
    M = np.zeros((n + delay, n + delay))
    M[:n, :n] = Phi
    if delay == 0:
        M -= real.B @ rows
    else:
        M[:n, n + delay - 1] = real.B[:, 0]
        M[n, :n] = -rows[0]
        for i in range(n + 1, n + delay):
            M[i, i - 1] = 1.0
    poles = np.linalg.eigvals(M)
    radius = float(np.max(np.abs(poles)))
    return ClosedLoopPoles(
        loop="deployed",
        poles=poles,
        cancelled_modes=cancelled,
        stable=radius < 1.0,
        max_real_part_rad_s=None,
        spectral_radius=radius,
        period_s=period_s,
        delay=delay,
    )


def lowest_frequency_rad_s(p: Plant) -> float:
    """Bottom [rad/s] of the margin grid: 1e-3 times the load cell's pole, and 1e-6 times for a
    resistive cell (nothing cancels the PI integrator there: ``|L|`` crosses 1 again at a low
    frequency, about ``Ki`` times the loop's DC gain)."""
    return (1e-6 if _resistive(p) else 1e-3) * p.sensor_pole
