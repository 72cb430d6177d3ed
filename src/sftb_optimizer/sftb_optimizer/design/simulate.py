"""Closed-loop chirp trials of the SFTB, deployed (sampled) and continuous (thesis), pure.

Two loop models:

``"deployed"`` (DESIGN.md, "Time: lockstep and real time")
    The lockstep loop exactly as the ROS nodes run it.  At each sample ``k = 0..N``
    (``t_k = k*period_ns*1e-9``, ``N = last_sample_index(T, period_ns)``, endpoint
    included)::

        y_k = twin.measure();  e_k = r(t_k) - y_k;  u_k = PI step(e_k);  twin.apply(u_k)

    with the kernels of :mod:`sftb_sim.twin_core` and :func:`sftb_controller.pi.pi_step`
    called inline in a numba loop, so the result is bit-identical to driving
    :class:`~sftb_sim.twin_core.DiscreteTwin` and :class:`~sftb_controller.pi.PIController`
    sample by sample.  Metrics are the trapezoid rule on ``(t_k, e_k)``
    (:func:`sftb_optimizer.design.metrics.trapezoid_metrics`), as live.

``"continuous"`` (the thesis's Simulink loop)
    Continuous PI ``Kp + Ki/s``, saturation between controller and plant, error on the
    sensed signal ``e = r - (H*y + n)`` with ``n`` held over each ``period_s`` step
    (``n_k`` is the k-th draw of the same noise sequence the deployed loop uses).  The
    closed loop ``X = [plant + sensor states, integral I [V]]`` is linear in
    ``w = r - n``; over each step (``period_s / substeps``) the reference is replaced by
    its quadratic interpolant through the step's start, middle and end, and the state is
    propagated exactly with the exponential of the closed loop augmented by the quadratic's
    generator (Van Loan).  The error is known exactly at the three nodes, and the indices
    are the exact integrals of the quadratic through them (roots located, so ``|e|`` kinks
    cost nothing); every step uses its own noise value.  If the command would leave
    ``[u_min, u_max]`` anywhere the trial is re-run with such steps split into
    ``SATURATION_SUBSTEPS`` sub-steps, each integrated exactly with the dynamics of its
    mode (linear, or saturated with the chosen anti-windup), picked at its start.

Divergence is detected without exceptions: a trial whose error is non-finite or exceeds
``divergence_limit_pa`` stops there, reports ``stable_run = False`` and infinite metrics.

Development note: the kernels are numba functions compiled with ``cache=True`` and inlined
into the loops here.  Numba's on-disk cache of a loop does not notice edits to the kernels
it inlines from other modules (``pi.py``, ``twin_core.py``, ``metrics.py``): after such an
edit delete the ``*.nbi``/``*.nbc`` files in the packages' ``__pycache__`` directories, or
the loops keep the old kernels (the bit-identity tests then fail).
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
from numba import njit, prange

from sftb_controller.chirp import ChirpProfile, thesis_chirp
from sftb_controller.pi import PIConfig, initial_state, pi_step
from sftb_optimizer.design.metrics import ErrorMetrics, trapezoid_metrics
from sftb_sim.plant import PARAMETER_NAMES, PlantParameters, discretize_zoh, plant_with_sensor
from sftb_sim.twin_core import (
    N_STATES,
    advance_kernel,
    discrete_matrices,
    last_sample_index,
    measure_kernel,
    noise_std_pa,
    period_ns_from_s,
    period_s_from_ns,
    time_from_stamp_ns,
    unit_noise,
)

__all__ = [
    "LOOP_MODELS",
    "SATURATION_SUBSTEPS",
    "BatchSimulation",
    "DivergenceError",
    "TrialSimulation",
    "default_divergence_limit_pa",
    "intersample_metrics",
    "simulate_batch",
    "simulate_trial",
]

#: Loop models of :func:`simulate_trial`.
LOOP_MODELS: tuple[str, ...] = ("deployed", "continuous")
#: Sub-steps per step of the continuous loop wherever the command saturates.
SATURATION_SUBSTEPS: int = 32

_N_CL = N_STATES + 1  # continuous closed loop: plant + sensor states, integral [V]
_STATUS_OK, _STATUS_DIVERGED, _STATUS_SATURATES = 0, 1, 2
_INF_METRICS = (math.inf, math.inf, math.inf, math.inf, math.inf)


class DivergenceError(RuntimeError):
    """A trial diverged and the caller asked for an exception (``on_divergence="raise"``)."""


# ==============================================================================================
# Results


@dataclass(frozen=True)
class TrialSimulation:
    """One simulated chirp trial.

    Arrays are per sample ``k = 0..N`` (truncated at the divergence sample if the run
    diverged).
    """

    t_s: np.ndarray
    """Sample times ``k*period_ns*1e-9`` [s]."""
    r_pa: np.ndarray
    """Reference ``r(t_k)`` [Pa]."""
    y_measured_pa: np.ndarray
    """Sensed pressure the controller sees, load cell + noise [Pa]."""
    e_pa: np.ndarray
    """Error ``r - y_measured`` [Pa]."""
    u_v: np.ndarray
    """Saturated command [V]."""
    metrics: ErrorMetrics
    """Indices of the error (infinite when the run diverged)."""
    loop: dict[str, Any]
    """``{"model", "period_s", "delay"}`` (delay [samples], 0 for the continuous loop)."""
    stable_run: bool
    """False when the error became non-finite or exceeded the divergence limit."""
    diverged_at_s: float | None
    """Time [s] of the sample (continuous: the step start) where divergence was detected,
    None for a stable run."""
    saturated_samples: int
    """Samples whose command was clipped (continuous: steps during which it was)."""
    kp: float
    """Proportional gain [V/Pa]."""
    ki: float
    """Integral gain [V/(Pa*s)]."""
    profile: ChirpProfile = field(repr=False)
    """The reference profile."""
    params: PlantParameters = field(repr=False)
    """The plant parameters."""

    def summary(self) -> dict[str, Any]:
        """Return the scalar results (no arrays) as a JSON-ready dict."""
        return {
            "loop": self.loop,
            "kp": self.kp,
            "ki": self.ki,
            "stable_run": self.stable_run,
            "diverged_at_s": self.diverged_at_s,
            "saturated_samples": self.saturated_samples,
            "samples": int(self.t_s.size),
            "metrics": json.loads(self.metrics.to_json()),
            "profile": {
                "kind": self.profile.kind,
                "f0_hz": self.profile.f0_hz,
                "f1_hz": self.profile.f1_hz,
                "duration_s": self.profile.duration_s,
                "amplitude_pa": self.profile.amplitude_pa,
                "offset_pa": self.profile.offset_pa,
                "noise_seed": self.profile.noise_seed,
            },
            "params": self.params.as_dict(),
        }

    def to_json(self) -> str:
        """Return :meth:`summary` as a JSON string."""
        return json.dumps(self.summary())


@dataclass(frozen=True)
class BatchSimulation:
    """Indices of many trials (one per plant / gain pair), arrays of shape (n,)."""

    iae: np.ndarray
    """Integral of ``|e|`` [Pa*s] (inf for diverged runs)."""
    ise: np.ndarray
    """Integral of ``e**2`` [Pa^2*s]."""
    itae: np.ndarray
    """Integral of ``t*|e|`` [Pa*s^2]."""
    itse: np.ndarray
    """Integral of ``t*e**2`` [Pa^2*s^2]."""
    max_abs_error_pa: np.ndarray
    """Largest ``|e|`` [Pa]."""
    stable_run: np.ndarray
    """Boolean: the run did not diverge."""
    saturated_samples: np.ndarray
    """Samples (continuous: steps) with a clipped command."""
    samples: int
    """Samples per trial (``N + 1``)."""
    loop: dict[str, Any]
    """``{"model", "period_s", "delay"}``."""

    def __len__(self) -> int:
        return int(self.iae.size)

    def metrics(self, i: int) -> ErrorMetrics:
        """Indices of trial ``i`` as :class:`~sftb_optimizer.design.metrics.ErrorMetrics`."""
        return ErrorMetrics(
            float(self.iae[i]),
            float(self.ise[i]),
            float(self.itae[i]),
            float(self.itse[i]),
            float(self.max_abs_error_pa[i]),
            self.samples,
        )


# ==============================================================================================
# Deployed loop kernels


@njit(cache=True)
def _deployed_core(plant, delay, cfg, pi_state, r, noise_unit, noise_std, limit, records):
    """Run the lockstep loop from rest.

    ``plant = (ad_t, bd, c)`` as from :func:`sftb_sim.twin_core.discrete_matrices`;
    ``cfg`` the PI kernel configuration, ``pi_state`` its rest state; ``r`` the reference
    per sample [Pa]; the noise of sample k is ``noise_std * noise_unit[k]`` [Pa], as in the
    twin; ``records = (y, e, u)`` filled per sample.  Returns
    ``(samples run, diverged, saturated samples)``.
    """
    ad_t, bd, c = plant
    y_out, e_out, u_out = records
    x = np.zeros(N_STATES)
    work = np.zeros(N_STATES)
    delay_line = np.zeros(delay)
    head = 0
    state = pi_state.copy()
    saturated_count = 0
    for k in range(r.shape[0]):
        y = measure_kernel(c, x, noise_std * noise_unit[k])
        e = r[k] - y
        _, _, _, u, saturated = pi_step(cfg, state, e)
        y_out[k] = y
        e_out[k] = e
        u_out[k] = u
        if saturated:
            saturated_count += 1
        if not abs(e) <= limit:
            return k + 1, True, saturated_count
        head = advance_kernel(ad_t, bd, x, work, delay_line, head, u)
    return r.shape[0], False, saturated_count


@njit(cache=True, inline="always")
def _store_trial(row, metrics, status, saturated):
    """Write one trial of a batch: ``row = (iae, ise, itae, itse, max|e|, status, saturated)``
    (the columns :func:`simulate_batch` reads)."""
    row[0] = metrics[0]
    row[1] = metrics[1]
    row[2] = metrics[2]
    row[3] = metrics[3]
    row[4] = metrics[4]
    row[5] = status
    row[6] = saturated


@njit(cache=True, parallel=True)
def _deployed_batch(ad_t, bd, c, delay, cfg, pi_state, t, r, noise_unit, noise_std, limit, out):
    """Run :func:`_deployed_core` for each plant; trapezoid metrics into ``out``."""
    for i in prange(c.shape[0]):
        records = (np.empty(r.shape[0]), np.empty(r.shape[0]), np.empty(r.shape[0]))
        _, diverged, saturated_count = _deployed_core(
            (ad_t[i], bd[i], c[i]),
            delay,
            cfg[i],
            pi_state,
            r,
            noise_unit,
            noise_std[i],
            limit,
            records,
        )
        if diverged:
            _store_trial(out[i], _INF_METRICS, _STATUS_DIVERGED, saturated_count)
        else:
            _store_trial(out[i], trapezoid_metrics(t, records[1]), _STATUS_OK, saturated_count)


@njit(cache=True)
def _intersample_core(plant, sub_ad_t, sub_bd, applied, r_fine, noise, e_fine):
    """Errors on a grid of ``m`` points per sample of a deployed trial.

    The states at the samples are recomputed from the applied commands with the loop's own
    kernel (so they equal the loop's bit for bit); between samples they are propagated by
    the sub-period hold matrices ``sub_*[s - 1]`` (period ``s*Ts/m``), with the sample's
    noise held.
    """
    ad_t, bd, c = plant
    m = sub_ad_t.shape[0] + 1
    x = np.zeros(N_STATES)
    xs = np.zeros(N_STATES)
    work = np.zeros(N_STATES)
    no_delay = np.zeros(0)
    for k in range(applied.shape[0]):
        e_fine[k * m] = r_fine[k * m] - measure_kernel(c, x, noise[k])
        if k * m + 1 >= e_fine.shape[0]:
            break
        for s in range(1, m):
            xs[:] = x
            advance_kernel(sub_ad_t[s - 1], sub_bd[s - 1], xs, work, no_delay, 0, applied[k])
            e_fine[k * m + s] = r_fine[k * m + s] - measure_kernel(c, xs, noise[k])
        advance_kernel(ad_t, bd, x, work, no_delay, 0, applied[k])


# ==============================================================================================
# Continuous loop kernels


_THIRD = 1.0 / 3.0
_SIXTH = 1.0 / 6.0


@njit(cache=True, inline="always")
def _primitives(a, b, c, theta):
    """Primitives of ``q = a + b*s + c*s**2`` and of ``s*q`` at ``s = theta``."""
    t2 = theta * theta
    return (
        theta * (a + theta * (0.5 * b + _THIRD * theta * c)),
        t2 * (0.5 * a + theta * (_THIRD * b + 0.25 * theta * c)),
    )


@njit(cache=True, inline="always")
def _quadratic_integrals(e0, em, e1):
    """Exact integrals over s in [0, 1] of the quadratic q through (0, e0), (1/2, em), (1, e1).

    Returns (int |q|, int s|q|, int q^2, int s q^2).
    """
    a = e0
    b = 4.0 * em - 3.0 * e0 - e1
    c = 2.0 * (e0 + e1) - 4.0 * em
    bb_2ac = b * b + 2.0 * a * c
    sq0 = a * a + a * b + _THIRD * bb_2ac + 0.5 * b * c + 0.2 * c * c
    sq1 = 0.5 * a * a + 2.0 * _THIRD * a * b + 0.25 * bb_2ac + 0.4 * b * c + _SIXTH * c * c
    # q deviates from the chord between e0 and e1 by at most |c|/4: no root if both ends
    # clear it on the same side.
    bow = 0.25 * abs(c)
    if min(e0, e1) > bow or max(e0, e1) < -bow:
        int0, int1 = _primitives(a, b, c, 1.0)
        return abs(int0), abs(int1), sq0, sq1
    root1 = 2.0
    root2 = 2.0
    if c != 0.0:
        disc = b * b - 4.0 * a * c
        if disc > 0.0:
            q = -0.5 * (b + math.copysign(math.sqrt(disc), b))
            root1 = q / c
            if q != 0.0:
                root2 = a / q
    elif b != 0.0:
        root1 = -a / b
    if root2 < root1:
        root1, root2 = root2, root1
    abs0 = 0.0
    abs1 = 0.0
    lo0, lo1 = 0.0, 0.0
    for root in (root1, root2, 1.0):
        if 0.0 < root <= 1.0:
            hi0, hi1 = _primitives(a, b, c, root)
            abs0 += abs(hi0 - lo0)
            abs1 += abs(hi1 - lo1)
            lo0, lo1 = hi0, hi1
    return abs0, abs1, sq0, sq1


@njit(cache=True, fastmath={"contract"})  # FMA allowed: no bit-identity needed here
def _continuous_core(step, sub, scalars, substeps, conditional, r_nodes, noise_unit, records):
    """Run the continuous loop from rest.

    Parameters (all arrays C-contiguous float64)
    ----------
    step : tuple
        ``(phi_t, g, fn, mid, c8)``: one step ``X' = phi X + g [r0 rm r1] + fn n`` with
        ``phi_t = phi.T`` (so the update vectorises); ``mid`` (2, n + 4): rows (output,
        integral) of the propagation to the step's middle as ``[phi row, g row, fn]``;
        ``c8``: output row.
    sub : tuple
        ``(phi_t, g, fn, fl)`` stacked over the modes (linear, saturated, saturated with a
        frozen integral) for one of ``SATURATION_SUBSTEPS`` sub-steps, ``fl`` the limit's
        coefficient.  Empty arrays: stop with ``_STATUS_SATURATES`` where the command clips.
    scalars : tuple
        ``(kp [V/Pa], u_min [V], u_max [V], h [s], divergence limit [Pa], noise std [Pa])``.
    substeps : int
        Steps per noise hold.
    conditional : bool
        Conditional anti-windup (freeze the integral while it pushes into saturation).
    r_nodes : numpy.ndarray
        Reference at ``i*h/2`` [Pa].
    noise_unit : numpy.ndarray
        Unit noise per hold; the hold's noise is ``noise std * noise_unit[k]`` [Pa].
    records : tuple
        ``(y, e, u)`` per hold boundary, or empty arrays for no records.

    Returns
    -------
    tuple
        ``(status, steps run, iae, ise, itae, itse, max|e|, saturated steps)``.
    """
    phi_t, g, fn, mid, c8 = step
    sub_phi_t, sub_g, sub_fn, sub_fl = sub
    kp, u_min, u_max, h, limit, noise_std = scalars
    rec_y, rec_e, rec_u = records
    n = _N_CL  # a compile-time constant: the loops below unroll
    x = np.zeros(n)
    x_next = np.zeros(n)
    xs = np.zeros(n)
    store = rec_y.shape[0] > 0
    n_steps = (r_nodes.shape[0] - 1) // 2
    n_sub = SATURATION_SUBSTEPS if sub_phi_t.shape[0] > 0 else 0
    iae = 0.0
    ise = 0.0
    itae = 0.0
    itse = 0.0
    max_abs = 0.0
    sat_steps = 0
    y = 0.0
    for j in range(n_steps):
        hold, first = divmod(j, substeps) if substeps > 1 else (j, 0)
        nz = noise_std * noise_unit[hold]
        r0 = r_nodes[2 * j]
        rm = r_nodes[2 * j + 1]
        r1 = r_nodes[2 * j + 2]
        e0 = r0 - (y + nz)
        ym = mid[0, n] * r0 + mid[0, n + 1] * rm + mid[0, n + 2] * r1 + mid[0, n + 3] * nz
        im = mid[1, n] * r0 + mid[1, n + 1] * rm + mid[1, n + 2] * r1 + mid[1, n + 3] * nz
        for i in range(n):
            ym += mid[0, i] * x[i]
            im += mid[1, i] * x[i]
            x_next[i] = g[i, 0] * r0 + g[i, 1] * rm + g[i, 2] * r1 + fn[i] * nz
        for m in range(n):
            xm = x[m]
            for i in range(n):
                x_next[i] += phi_t[m, i] * xm
        y1 = 0.0
        for i in range(n):
            y1 += c8[i] * x_next[i]
        em = rm - (ym + nz)
        e1 = r1 - (y1 + nz)
        u0 = kp * e0 + x[n - 1]
        um = kp * em + im
        u1 = kp * e1 + x_next[n - 1]
        if store and first == 0:  # the hold's first step: record its sample
            rec_y[hold] = y + nz
            rec_e[hold] = e0
            rec_u[hold] = min(max(u0, u_min), u_max)
        t0 = j * h
        if max(u0, um, u1) <= u_max and min(u0, um, u1) >= u_min:
            a0, a1, s0, s1 = _quadratic_integrals(e0, em, e1)
            iae += h * a0
            itae += h * (t0 * a0 + h * a1)
            ise += h * s0
            itse += h * (t0 * s0 + h * s1)
            max_abs = max(max_abs, abs(e0), abs(em), abs(e1))
            diverged = not (abs(e0) <= limit and abs(em) <= limit and abs(e1) <= limit)
        elif n_sub == 0:
            return _STATUS_SATURATES, j, iae, ise, itae, itse, max_abs, sat_steps
        else:
            # Sub-steps on the step's quadratic reference r0 + b s + c s^2, s in [0, 1].
            sat_steps += 1
            b = 4.0 * rm - 3.0 * r0 - r1
            c = 2.0 * (r0 + r1) - 4.0 * rm
            hs = h / n_sub
            x_next[:] = x
            ea = e0
            max_abs = max(max_abs, abs(e0))
            diverged = not abs(e0) <= limit
            for q in range(n_sub):
                sa = q / n_sub
                sm = (q + 0.5) / n_sub
                sb = (q + 1.0) / n_sub
                ra = r0 + sa * (b + sa * c)
                rs = r0 + sm * (b + sm * c)
                rb = r0 + sb * (b + sb * c)
                ua = kp * ea + x_next[n - 1]
                mode = 0
                limit_v = 0.0
                if ua > u_max:
                    limit_v = u_max
                    mode = 2 if conditional and ea > 0.0 else 1
                elif ua < u_min:
                    limit_v = u_min
                    mode = 2 if conditional and ea < 0.0 else 1
                for i in range(n):
                    xs[i] = (
                        sub_g[mode, i, 0] * ra
                        + sub_g[mode, i, 1] * rs
                        + sub_g[mode, i, 2] * rb
                        + sub_fn[mode, i] * nz
                        + sub_fl[mode, i] * limit_v
                    )
                for m in range(n):
                    xm = x_next[m]
                    for i in range(n):
                        xs[i] += sub_phi_t[mode, m, i] * xm
                x_next[:] = xs
                y1 = 0.0
                for i in range(n):
                    y1 += c8[i] * x_next[i]
                eb = rb - (y1 + nz)
                a0, a1, s0, s1 = _quadratic_integrals(ea, 0.5 * (ea + eb), eb)
                ta = t0 + sa * h
                iae += hs * a0
                itae += hs * (ta * a0 + hs * a1)
                ise += hs * s0
                itse += hs * (ta * s0 + hs * s1)
                max_abs = max(max_abs, abs(eb))
                diverged = diverged or not abs(eb) <= limit
                ea = eb
        if diverged:
            return _STATUS_DIVERGED, j + 1, iae, ise, itae, itse, max_abs, sat_steps
        x[:] = x_next
        y = y1
    if store:
        k = n_steps // substeps
        nz = noise_std * noise_unit[k]
        e_end = r_nodes[2 * n_steps] - (y + nz)
        rec_y[k] = y + nz
        rec_e[k] = e_end
        rec_u[k] = min(max(kp * e_end + x[n - 1], u_min), u_max)
    return _STATUS_OK, n_steps, iae, ise, itae, itse, max_abs, sat_steps


@njit(cache=True, parallel=True)
def _continuous_batch(
    phi_t, g, fn, mid, c8, kp, noise_std, scalars, substeps, r_nodes, noise_unit, out
):
    """Run :func:`_continuous_core` for each plant (no saturation pass, no records)."""
    sub = (np.zeros((0, 1, 1)), np.zeros((0, 1, 3)), np.zeros((0, 1)), np.zeros((0, 1)))
    rec = np.zeros(0)
    u_min, u_max, h, limit = scalars
    for i in prange(c8.shape[0]):
        status, _, iae, ise, itae, itse, max_abs, sat = _continuous_core(
            (phi_t[i], g[i], fn[i], mid[i], c8[i]),
            sub,
            (kp[i], u_min, u_max, h, limit, noise_std[i]),
            substeps,
            False,
            r_nodes,
            noise_unit,
            (rec, rec, rec),
        )
        _store_trial(out[i], (iae, ise, itae, itse, max_abs), status, sat)


# ==============================================================================================
# Continuous loop matrices (batched over plants)


def _node_to_generator(h: float) -> np.ndarray:
    """Map values of a quadratic at s = 0, h/2, h to its value, slope and curvature at 0."""
    return np.array(
        [[1.0, 0.0, 0.0], [-3.0 / h, 4.0 / h, -1.0 / h], [4.0 / h**2, -8.0 / h**2, 4.0 / h**2]]
    )


def _propagators(
    m: np.ndarray, bw: np.ndarray, bl: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact propagation of ``X' = m X + bw w + bl L`` over ``h`` for quadratic ``w``.

    The system is augmented with the generator of the quadratic (``w, w', w''``) and the
    constant ``L`` and exponentiated (Van Loan), batched over the leading axis.  Returns
    ``E(h/2)`` and ``E(h)`` of the augmented system, shape (n, 12, 12).
    """
    n, k = bw.shape
    aug = np.zeros((n, k + 4, k + 4))
    aug[:, :k, :k] = m
    aug[:, :k, k] = bw
    aug[:, k, k + 1] = 1.0
    aug[:, k + 1, k + 2] = 1.0
    aug[:, :k, k + 3] = bl
    half = scipy.linalg.expm(aug * (0.5 * h))
    return half, half @ half


def _linear_closed_loop(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, kp: np.ndarray, ki: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous PI loop ``X = [x, I]``: ``X' = M X + bw (r - n)``, batched over plants."""
    n, k = b.shape
    m = np.zeros((n, k + 1, k + 1))
    m[:, :k, :k] = a - kp[:, None, None] * b[:, :, None] * c[:, None, :]
    m[:, :k, k] = b
    m[:, k, :k] = -ki[:, None] * c
    bw = np.concatenate([kp[:, None] * b, ki[:, None]], axis=1)
    return m, bw


def _step_arrays(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, kp: np.ndarray, ki: np.ndarray, h: float
) -> tuple[np.ndarray, ...]:
    """Kernel arrays ``phi_t, g, fn, mid, c8`` of the unsaturated continuous loop."""
    m, bw = _linear_closed_loop(a, b, c, kp, ki)
    n, k = bw.shape
    half, full = _propagators(m, bw, np.zeros_like(bw), h)
    to_gen = _node_to_generator(h)
    c8 = np.concatenate([c, np.zeros((n, 1))], axis=1)
    phi_t = np.ascontiguousarray(full[:, :k, :k].transpose(0, 2, 1))
    g = np.ascontiguousarray(full[:, :k, k : k + 3] @ to_gen)
    fn = np.ascontiguousarray(-full[:, :k, k])
    # Rows (output, integral) of the propagation to the step's middle.
    rows = np.zeros((n, 2, k))
    rows[:, 0] = c8
    rows[:, 1, k - 1] = 1.0
    mid = np.empty((n, 2, k + 4))
    mid[:, :, :k] = rows @ half[:, :k, :k]
    mid[:, :, k : k + 3] = rows @ (half[:, :k, k : k + 3] @ to_gen)
    mid[:, :, k + 3] = -(rows @ half[:, :k, k : k + 1])[:, :, 0]
    return phi_t, g, fn, mid, c8


def _saturation_arrays(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, cfg: PIConfig, h: float
) -> tuple[np.ndarray, ...]:
    """Sub-step arrays of one plant for the modes linear, saturated, saturated and frozen."""
    k = b.size
    kp, ki = cfg.kp, cfg.ki
    lin_m, lin_bw = _linear_closed_loop(a[None], b[None], c[None], np.array([kp]), np.array([ki]))
    sat_m = np.zeros((k + 1, k + 1))
    sat_m[:k, :k] = a
    sat_bw = np.zeros(k + 1)
    sat_bl = np.concatenate([b, [0.0]])
    frozen_m, frozen_bw, frozen_bl = sat_m.copy(), sat_bw.copy(), sat_bl.copy()
    if cfg.anti_windup == "back_calculation":
        gain = cfg.tracking_gain / cfg.period_s  # 1/Tt [1/s]
        sat_m[k, :k] = (gain * kp - ki) * c
        sat_m[k, k] = -gain
        sat_bw[k] = ki - gain * kp
        sat_bl[k] = gain
    else:
        sat_m[k, :k] = -ki * c
        sat_bw[k] = ki
    m = np.stack([lin_m[0], sat_m, frozen_m])
    bw = np.stack([lin_bw[0], sat_bw, frozen_bw])
    bl = np.stack([np.zeros(k + 1), sat_bl, frozen_bl])
    hs = h / SATURATION_SUBSTEPS
    _, full = _propagators(m, bw, bl, hs)
    n = k + 1
    return (
        np.ascontiguousarray(full[:, :n, :n].transpose(0, 2, 1)),
        np.ascontiguousarray(full[:, :n, n : n + 3] @ _node_to_generator(hs)),
        np.ascontiguousarray(-full[:, :n, n]),
        np.ascontiguousarray(full[:, :n, n + 3]),
    )


# ==============================================================================================
# Public API


def default_divergence_limit_pa(profile: ChirpProfile) -> float:
    """Error magnitude [Pa] above which a trial counts as diverged.

    Parameters
    ----------
    profile : ChirpProfile
        The trial's reference.

    Returns
    -------
    float
        ``100 * (|offset| + |amplitude|)``, at least 1e4 Pa: an error a hundred times the
        reference is a failed loop.  Unstable loops reach it even when the command
        saturates (the thesis gains in the deployed loop settle into a saturated
        oscillation of ~450 times the amplitude); float overflow is far above.
    """
    return max(1e4, 100.0 * (abs(profile.offset_pa) + abs(profile.amplitude_pa)))


def _signals(
    profile: ChirpProfile, period_ns: int, substeps: int, continuous: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample times [s], unit noise and reference nodes [Pa] of a trial (read-only arrays).

    The reference nodes are the samples (deployed) or the points ``i*h/2`` with
    ``h = period / substeps`` (continuous).  Profiles without callables are cached, since
    optimisers repeat the same trial.
    """
    if profile.frequency_fn is None and profile.phase_fn is None:
        return _cached_signals(profile, period_ns, substeps, continuous)
    return _compute_signals(profile, period_ns, substeps, continuous)


def _compute_signals(
    profile: ChirpProfile, period_ns: int, substeps: int, continuous: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    last = last_sample_index(profile.duration_s, period_ns)
    t = time_from_stamp_ns(np.arange(last + 1, dtype=np.int64) * period_ns)
    noise_unit = unit_noise(profile.noise_seed, last + 1)
    if continuous:
        stamps = np.arange(2 * substeps * last + 1, dtype=np.int64) * period_ns
        r_nodes = profile.evaluate(stamps / (2 * substeps) * 1e-9)
    else:
        r_nodes = profile.evaluate(t)
    for v in (t, noise_unit, r_nodes):
        v.flags.writeable = False
    return t, noise_unit, r_nodes


_cached_signals = functools.lru_cache(maxsize=16)(_compute_signals)

#: :func:`~sftb_sim.twin_core.discrete_matrices` per (plant, period): an optimiser's
#: gradient stencil simulates each plant with several gain pairs, and the matrices (model
#: and expm) cost about as much as the trial itself. The kernels never write them.
_discrete_matrices = functools.lru_cache(maxsize=256)(discrete_matrices)


@dataclass(frozen=True)
class _Setup:
    """Validated options and signals shared by :func:`simulate_trial` and
    :func:`simulate_batch`."""

    loop: str
    profile: ChirpProfile
    period_ns: int
    delay: int
    substeps: int
    limit: float
    t: np.ndarray
    noise_unit: np.ndarray
    r_nodes: np.ndarray

    @property
    def period_s(self) -> float:
        """Period [s] of the samples (deployed: controller; continuous: noise hold)."""
        return period_s_from_ns(self.period_ns)

    @property
    def step_s(self) -> float:
        """Propagation step of the continuous loop [s]."""
        return self.period_s / self.substeps

    @property
    def r(self) -> np.ndarray:
        """Reference at the samples [Pa]."""
        return self.r_nodes[:: 2 * self.substeps] if self.loop == "continuous" else self.r_nodes

    @property
    def description(self) -> dict[str, Any]:
        """The loop description of the results."""
        return {"model": self.loop, "period_s": self.period_s, "delay": self.delay}


def _setup(
    loop: str,
    profile: ChirpProfile | None,
    period_s: float,
    delay: int | None,
    substeps: int,
    divergence_limit_pa: float | None,
) -> _Setup:
    if loop not in LOOP_MODELS:
        raise ValueError(f"loop: must be one of {LOOP_MODELS} (got {loop!r})")
    profile = thesis_chirp() if profile is None else profile
    period_ns = period_ns_from_s(period_s)
    if loop == "continuous":
        if delay not in (None, 0):
            raise ValueError(f"delay: the continuous loop has no sample delay (got {delay!r})")
        delay = 0
    elif delay is None:
        delay = 1
    if isinstance(delay, bool) or int(delay) != delay or delay < 0:
        raise ValueError(f"delay: must be an integer >= 0 samples (got {delay!r})")
    if isinstance(substeps, bool) or int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps: must be an integer >= 1 (got {substeps!r})")
    if last_sample_index(profile.duration_s, period_ns) < 1:
        raise ValueError(
            f"period_s: must be at most duration_s = {profile.duration_s!r} (got {period_s!r})"
        )
    limit = (
        default_divergence_limit_pa(profile) if divergence_limit_pa is None else divergence_limit_pa
    )
    if not 0.0 < limit < math.inf:
        raise ValueError(f"divergence_limit_pa: must be finite and > 0 (got {limit!r})")
    substeps = int(substeps) if loop == "continuous" else 1
    signals = _signals(profile, period_ns, substeps, loop == "continuous")
    return _Setup(loop, profile, period_ns, int(delay), substeps, float(limit), *signals)


def _pi_configs(
    kp: np.ndarray, ki: np.ndarray, setup: _Setup, options: dict[str, Any]
) -> list[PIConfig]:
    """Validated PI configurations (the continuous loop reads the same fields)."""
    return [
        PIConfig(kp=float(p), ki=float(i), period_s=setup.period_s, **options)
        for p, i in zip(kp, ki, strict=True)
    ]


def _plant_arrays(params: Sequence[PlantParameters]) -> tuple[np.ndarray, ...]:
    """Stacked scaled A (n, 7, 7), B (n, 7), C (n, 7) of the plants with their load cell."""
    models = [plant_with_sensor(p) for p in params]
    return (
        np.stack([m.A for m in models]),
        np.stack([m.B[:, 0] for m in models]),
        np.stack([m.C[0] for m in models]),
    )


def _run_continuous(
    params: PlantParameters,
    cfg: PIConfig,
    setup: _Setup,
    records: tuple[np.ndarray, np.ndarray, np.ndarray],
    step: tuple[np.ndarray, ...] | None = None,
) -> tuple:
    """One continuous trial: the linear pass, then the saturation pass if the command clips."""
    a, b, c = _plant_arrays([params])
    h = setup.step_s
    if step is None:
        arrays = _step_arrays(a, b, c, np.array([cfg.kp]), np.array([cfg.ki]), h)
        step = tuple(v[0] for v in arrays)
    scalars = (cfg.kp, cfg.u_min_v, cfg.u_max_v, h, setup.limit, noise_std_pa(params))
    args = (scalars, setup.substeps, cfg.anti_windup == "conditional", setup.r_nodes)
    empty = (np.zeros((0, 1, 1)), np.zeros((0, 1, 3)), np.zeros((0, 1)), np.zeros((0, 1)))
    result = _continuous_core(step, empty, *args, setup.noise_unit, records)
    if result[0] == _STATUS_SATURATES:
        sub = _saturation_arrays(a[0], b[0], c[0], cfg, h)
        result = _continuous_core(step, sub, *args, setup.noise_unit, records)
    return result


def simulate_trial(
    params: PlantParameters,
    kp: float,
    ki: float,
    profile: ChirpProfile | None = None,
    *,
    loop: str = "deployed",
    period_s: float = 1e-4,
    delay: int | None = None,
    u_min: float = -10.0,
    u_max: float = 10.0,
    anti_windup: str = "none",
    tracking_time_s: float | None = None,
    substeps: int = 1,
    divergence_limit_pa: float | None = None,
    on_divergence: str = "flag",
) -> TrialSimulation:
    """Simulate one chirp trial of the closed loop.

    Parameters
    ----------
    params : PlantParameters
        Plant, load cell and noise variance.
    kp : float
        Proportional gain [V/Pa].
    ki : float
        Integral gain [V/(Pa*s)].
    profile : ChirpProfile, optional
        Reference and noise seed; default :func:`~sftb_controller.chirp.thesis_chirp`.
    loop : {"deployed", "continuous"}
        Loop model (see the module docstring).
    period_s : float
        Deployed: controller period [s].  Continuous: noise hold and record period [s].
    delay : int, optional
        Deployed: command delay [samples], default 1.  Continuous: must be None or 0.
    u_min, u_max : float
        Command limits [V].
    anti_windup : str
        ``"none"``, ``"conditional"`` or ``"back_calculation"`` (see
        :mod:`sftb_controller.pi`); the continuous loop uses the continuous analogue.
    tracking_time_s : float, optional
        Back-calculation tracking time [s] (default ``Kp/Ki``).
    substeps : int
        Continuous: propagation steps per noise hold (1 is exact to < 0.05 % in IAE).
    divergence_limit_pa : float, optional
        Error magnitude [Pa] treated as divergence; default
        :func:`default_divergence_limit_pa`.
    on_divergence : {"flag", "raise"}
        Report a diverged run with ``stable_run = False``, or raise
        :class:`DivergenceError`.

    Returns
    -------
    TrialSimulation
        Samples, metrics and loop description.

    Raises
    ------
    ValueError, sftb_controller.pi.PIConfigError
        On invalid options.
    DivergenceError
        If the run diverges and ``on_divergence == "raise"``.
    """
    if on_divergence not in ("flag", "raise"):
        raise ValueError(f"on_divergence: must be 'flag' or 'raise' (got {on_divergence!r})")
    setup = _setup(loop, profile, period_s, delay, substeps, divergence_limit_pa)
    options = {"u_min_v": u_min, "u_max_v": u_max, "anti_windup": anti_windup}
    (cfg,) = _pi_configs([kp], [ki], setup, {**options, "tracking_time_s": tracking_time_s})
    size = setup.t.size
    records = (np.empty(size), np.empty(size), np.empty(size))  # filled up to `done`
    if setup.loop == "deployed":
        done, diverged, saturated = _deployed_core(
            _discrete_matrices(params, setup.period_s),
            setup.delay,
            cfg.kernel_array(),
            initial_state(),
            setup.r_nodes,
            setup.noise_unit,
            noise_std_pa(params),
            setup.limit,
            records,
        )
        values = _INF_METRICS if diverged else trapezoid_metrics(setup.t, records[1])
    else:
        status, steps, *integrals, saturated = _run_continuous(params, cfg, setup, records)
        diverged = status == _STATUS_DIVERGED
        done = (steps - 1) // setup.substeps + 1 if diverged else size
        values = _INF_METRICS if diverged else tuple(integrals)
    result = TrialSimulation(
        t_s=setup.t[:done],
        r_pa=setup.r[:done],
        y_measured_pa=records[0][:done],
        e_pa=records[1][:done],
        u_v=records[2][:done],
        metrics=ErrorMetrics(*values, samples=int(done)),
        loop=setup.description,
        stable_run=not diverged,
        diverged_at_s=float(setup.t[done - 1]) if diverged else None,
        saturated_samples=int(saturated),
        kp=cfg.kp,
        ki=cfg.ki,
        profile=setup.profile,
        params=params,
    )
    if diverged and on_divergence == "raise":
        raise DivergenceError(
            f"trial diverged at t = {result.diverged_at_s} s ({setup.loop} loop, "
            f"kp = {cfg.kp!r}, ki = {cfg.ki!r})"
        )
    return result


def intersample_metrics(trial: TrialSimulation, points_per_sample: int = 10) -> ErrorMetrics:
    """Indices of a deployed trial's error evaluated between the samples.

    DESIGN.md: a design whose inter-sample IAE differs from the sampled IAE by more than
    5 % exploits aliasing and is flagged.  The plant is propagated exactly between samples
    under the held command; the reference is evaluated on the fine grid and the sample's
    noise is held, so the fine grid reproduces every sample's error exactly; indices by the
    trapezoid rule on the fine grid.

    Parameters
    ----------
    trial : TrialSimulation
        A deployed trial from :func:`simulate_trial`.
    points_per_sample : int
        Grid points per controller period (>= 2).

    Returns
    -------
    ErrorMetrics
        Fine-grid indices (infinite if the trial diverged).

    Raises
    ------
    ValueError
        For a continuous trial or ``points_per_sample < 2``.
    """
    if trial.loop["model"] != "deployed":
        raise ValueError("trial: inter-sample metrics are for deployed trials")
    if isinstance(points_per_sample, bool) or int(points_per_sample) != points_per_sample:
        raise ValueError(f"points_per_sample: must be an integer (got {points_per_sample!r})")
    m = int(points_per_sample)
    if m < 2:
        raise ValueError(f"points_per_sample: must be >= 2 (got {m})")
    samples = trial.t_s.size
    if not trial.stable_run:
        return ErrorMetrics(*_INF_METRICS, samples=(samples - 1) * m + 1)
    period_ns = period_ns_from_s(trial.loop["period_s"])
    delay = trial.loop["delay"]
    applied = np.concatenate([np.zeros(delay), trial.u_v])[:samples]
    model = plant_with_sensor(trial.params)
    subs = [discretize_zoh(model, period_s_from_ns(period_ns) * s / m) for s in range(1, m)]
    sub_ad_t = np.ascontiguousarray(np.stack([ad.T for ad, _ in subs]))
    sub_bd = np.ascontiguousarray(np.stack([bd[:, 0] for _, bd in subs]))
    t_fine = np.arange((samples - 1) * m + 1, dtype=np.int64) * period_ns / m * 1e-9
    r_fine = trial.profile.evaluate(t_fine)
    noise = noise_std_pa(trial.params) * unit_noise(trial.profile.noise_seed, samples)
    e_fine = np.empty(t_fine.size)
    plant = discrete_matrices(trial.params, trial.loop["period_s"])
    _intersample_core(plant, sub_ad_t, sub_bd, applied, r_fine, noise, e_fine)
    return ErrorMetrics(*trapezoid_metrics(t_fine, e_fine), samples=int(t_fine.size))


def _as_parameter_list(
    params: Sequence[PlantParameters] | np.ndarray, base: PlantParameters | None
) -> list[PlantParameters]:
    if isinstance(params, np.ndarray):
        values = np.atleast_2d(np.asarray(params, dtype=np.float64))
        if values.ndim != 2 or values.shape[1] != len(PARAMETER_NAMES):
            raise ValueError(
                f"params: an array must have shape (n, {len(PARAMETER_NAMES)}) with columns "
                f"{PARAMETER_NAMES} (got {values.shape})"
            )
        base = PlantParameters() if base is None else base
        return [
            base.replace(**dict(zip(PARAMETER_NAMES, map(float, row), strict=True)))
            for row in values
        ]
    out = [params] if isinstance(params, PlantParameters) else list(params)
    if not out or not all(isinstance(p, PlantParameters) for p in out):
        raise ValueError(
            "params: must be PlantParameters, a non-empty sequence of them or an (n, 12) array"
        )
    return out


def _broadcast_gains(
    plants: list[PlantParameters], kp: float | np.ndarray, ki: float | np.ndarray
) -> tuple[list[PlantParameters], np.ndarray, np.ndarray]:
    kp_arr = np.atleast_1d(np.asarray(kp, dtype=np.float64)).ravel()
    ki_arr = np.atleast_1d(np.asarray(ki, dtype=np.float64)).ravel()
    count = max(len(plants), kp_arr.size, ki_arr.size)
    if len(plants) == 1:
        plants = plants * count
    try:
        kp_arr, ki_arr = (np.broadcast_to(v, (count,)).copy() for v in (kp_arr, ki_arr))
    except ValueError:
        raise ValueError(
            f"kp, ki: must be scalars or have one value per trial ({count}); got "
            f"{kp_arr.size} and {ki_arr.size}"
        ) from None
    if len(plants) != count:
        raise ValueError(f"params: {len(plants)} plants for {count} gain pairs")
    return plants, kp_arr, ki_arr


def simulate_batch(
    params: PlantParameters | Sequence[PlantParameters] | np.ndarray,
    kp: float | np.ndarray,
    ki: float | np.ndarray,
    profile: ChirpProfile | None = None,
    *,
    loop: str = "deployed",
    period_s: float = 1e-4,
    delay: int | None = None,
    u_min: float = -10.0,
    u_max: float = 10.0,
    anti_windup: str = "none",
    tracking_time_s: float | None = None,
    substeps: int = 1,
    divergence_limit_pa: float | None = None,
    base: PlantParameters | None = None,
) -> BatchSimulation:
    """Simulate the same trial for many plants and/or gain pairs, in parallel.

    Each trial's metrics equal those of :func:`simulate_trial` for it (the same kernels);
    all trials share the reference and the noise draws (scaled by each plant's noise
    standard deviation).

    Parameters
    ----------
    params : PlantParameters, sequence of PlantParameters or numpy.ndarray
        The plants, or an array of shape (n, 12) of the mechanical parameters in the order
        of :data:`sftb_sim.plant.PARAMETER_NAMES` (other fields from ``base``).  A single
        plant is paired with every gain pair.
    kp, ki : float or numpy.ndarray
        Gains [V/Pa], [V/(Pa*s)]: scalars or one value per trial.
    profile, loop, period_s, delay, u_min, u_max, anti_windup, tracking_time_s, substeps, \
divergence_limit_pa
        As in :func:`simulate_trial`.
    base : PlantParameters, optional
        Source of the fields not in an array ``params`` (default nominal).

    Returns
    -------
    BatchSimulation
        Metrics, stability and saturation counts per trial.

    Raises
    ------
    ValueError, sftb_controller.pi.PIConfigError
        On invalid options or mismatched sizes.
    """
    setup = _setup(loop, profile, period_s, delay, substeps, divergence_limit_pa)
    plants, kp_arr, ki_arr = _broadcast_gains(_as_parameter_list(params, base), kp, ki)
    options = {"u_min_v": u_min, "u_max_v": u_max, "anti_windup": anti_windup}
    cfgs = _pi_configs(kp_arr, ki_arr, setup, {**options, "tracking_time_s": tracking_time_s})
    noise_std = np.array([noise_std_pa(p) for p in plants])
    out = np.zeros((len(plants), 7))
    if setup.loop == "deployed":
        mats = [_discrete_matrices(p, setup.period_s) for p in plants]
        ad_t, bd, c = (np.stack([m[i] for m in mats]) for i in range(3))
        cfg_arr = np.stack([cfg.kernel_array() for cfg in cfgs])
        _deployed_batch(
            ad_t,
            bd,
            c,
            setup.delay,
            cfg_arr,
            initial_state(),
            setup.t,
            setup.r_nodes,
            setup.noise_unit,
            noise_std,
            setup.limit,
            out,
        )
    else:
        a, b, c = _plant_arrays(plants)
        arrays = _step_arrays(a, b, c, kp_arr, ki_arr, setup.step_s)
        scalars = (u_min, u_max, setup.step_s, setup.limit)
        _continuous_batch(
            *arrays,
            kp_arr,
            noise_std,
            scalars,
            setup.substeps,
            setup.r_nodes,
            setup.noise_unit,
            out,
        )
        no_records = (np.zeros(0),) * 3
        for i in np.flatnonzero(out[:, 5] == _STATUS_SATURATES):
            step = tuple(v[i] for v in arrays)
            status, _, *integrals, saturated = _run_continuous(
                plants[i], cfgs[i], setup, no_records, step
            )
            out[i] = (*integrals, status, saturated)
    stable = out[:, 5] == _STATUS_OK
    out[~stable, :5] = math.inf
    return BatchSimulation(
        iae=out[:, 0].copy(),
        ise=out[:, 1].copy(),
        itae=out[:, 2].copy(),
        itse=out[:, 3].copy(),
        max_abs_error_pa=out[:, 4].copy(),
        stable_run=stable,
        saturated_samples=out[:, 6].astype(np.int64),
        samples=int(setup.t.size),
        loop=setup.description,
    )
