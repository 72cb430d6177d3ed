"""Jitted kernels of the closed-loop trials of :mod:`sftb_optimizer.design.simulate`, pure.

The deployed (lockstep) loop, its inter-sample errors, the continuous loop, and their
parallel batches over plants; :mod:`sftb_optimizer.design.simulate` describes both loop models
and validates the inputs, :mod:`sftb_optimizer.design.continuous_loop` builds the continuous
loop's matrices.

Development note: the kernels are numba functions compiled with ``cache=True`` and inline
the kernels of other modules.  Numba's on-disk cache of a loop does not notice edits to the
kernels it inlines from other modules (``pi.py``, ``twin_core.py``, ``metrics.py``): after such
an edit delete the ``*.nbi``/``*.nbc`` files in the packages' ``__pycache__`` directories (or
under ``NUMBA_CACHE_DIR``), or the loops keep the old kernels (the bit-identity tests then fail).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from sftb_controller.pi import pi_step
from sftb_optimizer.design.metrics import trapezoid_metrics
from sftb_sim.twin_core import N_STATES, advance_kernel, measure_kernel

__all__ = [
    "INF_METRICS",
    "SATURATION_SUBSTEPS",
    "STATUS_DIVERGED",
    "STATUS_OK",
    "STATUS_SATURATES",
    "continuous_batch",
    "continuous_core",
    "deployed_batch",
    "deployed_core",
    "intersample_core",
    "store_trial",
]

#: Sub-steps per step of the continuous loop wherever the command saturates.
SATURATION_SUBSTEPS: int = 32
#: Status of a trial in a batch's results: ran to the end, diverged, or (continuous loop
#: without the saturation pass) stopped where the command clips.
STATUS_OK, STATUS_DIVERGED, STATUS_SATURATES = 0, 1, 2
#: Indices (IAE, ISE, ITAE, ITSE, max |e|) of a diverged trial.
INF_METRICS = (math.inf, math.inf, math.inf, math.inf, math.inf)

_N_CL = N_STATES + 1  # continuous closed loop: plant + sensor states, integral [V]


# ==============================================================================================
# Deployed loop


@njit(cache=True)
def deployed_core(plant, delay, cfg, pi_state, r, noise_unit, noise_std, limit, records):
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
def store_trial(row, metrics, status, saturated):
    """Write one trial of a batch: ``row = (iae, ise, itae, itse, max|e|, status, saturated)``
    (the columns :func:`sftb_optimizer.design.simulate.simulate_batch` reads)."""
    row[0] = metrics[0]
    row[1] = metrics[1]
    row[2] = metrics[2]
    row[3] = metrics[3]
    row[4] = metrics[4]
    row[5] = status
    row[6] = saturated


@njit(cache=True, parallel=True)
def deployed_batch(ad_t, bd, c, delay, cfg, pi_state, t, r, noise_unit, noise_std, limit, out):
    """Run :func:`deployed_core` for each plant; trapezoid metrics into ``out``."""
    for i in prange(c.shape[0]):
        records = (np.empty(r.shape[0]), np.empty(r.shape[0]), np.empty(r.shape[0]))
        _, diverged, saturated_count = deployed_core(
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
            store_trial(out[i], INF_METRICS, STATUS_DIVERGED, saturated_count)
        else:
            store_trial(out[i], trapezoid_metrics(t, records[1]), STATUS_OK, saturated_count)


@njit(cache=True)
def intersample_core(plant, sub_ad_t, sub_bd, applied, r_fine, noise, e_fine):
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


# ==============================================================================================
# Continuous loop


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
def continuous_core(step, sub, scalars, substeps, conditional, r_nodes, noise_unit, records):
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
        coefficient.  Empty arrays: stop with ``STATUS_SATURATES`` where the command clips.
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
            return STATUS_SATURATES, j, iae, ise, itae, itse, max_abs, sat_steps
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
            return STATUS_DIVERGED, j + 1, iae, ise, itae, itse, max_abs, sat_steps
        x[:] = x_next
        y = y1
    if store:
        k = n_steps // substeps
        nz = noise_std * noise_unit[k]
        e_end = r_nodes[2 * n_steps] - (y + nz)
        rec_y[k] = y + nz
        rec_e[k] = e_end
        rec_u[k] = min(max(kp * e_end + x[n - 1], u_min), u_max)
    return STATUS_OK, n_steps, iae, ise, itae, itse, max_abs, sat_steps


@njit(cache=True, parallel=True)
def continuous_batch(
    phi_t, g, fn, mid, c8, kp, noise_std, scalars, substeps, r_nodes, noise_unit, out
):
    """Run :func:`continuous_core` for each plant (no saturation pass, no records)."""
    sub = (np.zeros((0, 1, 1)), np.zeros((0, 1, 3)), np.zeros((0, 1)), np.zeros((0, 1)))
    rec = np.zeros(0)
    u_min, u_max, h, limit = scalars
    for i in prange(c8.shape[0]):
        status, _, iae, ise, itae, itse, max_abs, sat = continuous_core(
            (phi_t[i], g[i], fn[i], mid[i], c8[i]),
            sub,
            (kp[i], u_min, u_max, h, limit, noise_std[i]),
            substeps,
            False,
            r_nodes,
            noise_unit,
            (rec, rec, rec),
        )
        store_trial(out[i], (iae, ise, itae, itse, max_abs), status, sat)


# ==============================================================================================
