"""Benchmarks of the pure cores, each figure printed with its ratio to an anchor measured in
the same run.

Run from the repository root::

    PYTHONPATH=src/sftb_sim:src/sftb_controller:src/sftb_optimizer python bench/bench_cores.py

Every timed function is called once before timing, so numba compilation (and the caches of
the reference signals) are excluded; figures are the best of several repeats.

Floors. Beside each figure the bench prints its floor: the flops the figure's arithmetic
needs (counted per step below) divided by the machine's flop rate measured in the same run
on the same arithmetic shape (:func:`timing.machine_flop_rate`: an 8x8 matrix-vector
recurrence over independent streams, one core or ``numba.prange`` over two). A single trial
is one dependent chain, so it cannot reach the throughput floor; the ratio says how far off.

1. One 1-s chirp trial of the thesis's continuous loop (exact to 0.05 % in IAE; the error
   against a DOP853 reference restarted at each noise hold, rtol 1e-10, is printed).
   Goal <= 0.3 ms.  Anchors: scipy ``solve_ivp`` RK45 with per-state
   scaled atol on the same loop, and python-control ``input_output_response``.
2. 1000 perturbed plants (+-5 % on the masses, springs and dampers) in one batch, both
   loop models.  Goal <= 0.05 ms per trial on 2 cores.  Anchors: 1000 calls of
   ``simulate_trial`` and 1000 times a per-sample numpy loop of the deployed trial
   (extrapolated from one).
3. The eight sensitivities on a 30 000-point band (``sensitivity.sensitivity_functions``).
   Goal <= 50 ms.  Anchor: the same quantities by naive batched solves
   (``numpy.linalg.solve`` of ``(jw I - A)`` for ``R B`` and for each ``R dA R B``).
"""

from __future__ import annotations

import math
import time

import control
import numpy as np
from scipy.integrate import solve_ivp
from timing import best_time, machine_flop_rate

from sftb_controller.analysis.loops import LoopModel
from sftb_controller.chirp import thesis_chirp
from sftb_optimizer.design.sensitivity import sensitivity_functions
from sftb_optimizer.design.simulate import simulate_batch, simulate_trial
from sftb_sim.plant import (
    SENSITIVITY_NAMES,
    PlantParameters,
    state_space_derivatives,
)
from sftb_sim.twin_core import discrete_matrices, unit_noise

NOMINAL = PlantParameters()
KP, KI = 1.4e-6, 3.3e-5
PROFILE = thesis_chirp()
HOLD_S = 1e-4


#: Flops per step of the continuous loop (``simulate._continuous_core``, 8 states, three
#: nodes): propagation 8x8 (128) + input terms 8 x 4 multiply-adds (64) + the two middle rows
#: 2 x 12 multiply-adds (48) + output row (16) + errors and commands (12) + the exact
#: quadratic integrals (~45) + accumulation (~15).
CONTINUOUS_STEP_FLOPS = 128 + 64 + 48 + 16 + 12 + 45 + 15
#: Flops per sample of the deployed loop (``twin_core`` kernels + ``pi_step`` + trapezoid):
#: 7x7 propagation (98) + held input (7) + measurement (14) + error and PI (~8) + trapezoid
#: indices (~16).
DEPLOYED_SAMPLE_FLOPS = 98 + 7 + 14 + 8 + 16
#: Flops per frequency of the eight sensitivities (modal form, 6 states): six complex
#: reciprocals (~6 x 10), ``C R`` and ``R B`` (2 x 36 complex multiply-adds, 8 each), ``G``
#: (6 x 8), the derivative terms (~20 complex products, ~14 each) and eight quotients and
#: magnitudes (~8 x 14).
SENSITIVITY_POINT_FLOPS = 60 + 576 + 48 + 280 + 112
RATE: dict[int, float] = {}


def flop_rate(threads: int) -> float:
    """The machine's flop rate [flop/s] on ``threads`` cores, measured once per run."""
    if threads not in RATE:
        RATE[threads] = machine_flop_rate(threads)
    return RATE[threads]


def floor_text(seconds: float, flops: float, threads: int) -> str:
    """``floor ... (flops / measured rate), ours/floor = ...``."""
    floor = flops / flop_rate(threads)
    return (
        f"floor {floor * 1e3:.3f} ms ({flops / 1e6:.1f} Mflop / {flop_rate(threads) / 1e9:.2f} "
        f"Gflop/s measured on {threads} core{'s' if threads > 1 else ''}), ours/floor = "
        f"{seconds / floor:.1f}"
    )


def verdict(seconds: float, goal_s: float) -> str:
    return "goal met" if seconds <= goal_s else "goal missed"


# ------------------------------------------------------------------------------ the loop


def loop_matrices(params: PlantParameters) -> tuple[np.ndarray, ...]:
    """Continuous loop X = [x, I]: X' = M X + bw (r - n), e = (r - n) - c X (no saturation)."""
    ss = params.plant_with_sensor()
    a, b, c = ss.A, ss.B[:, 0], ss.C[0]
    m = np.zeros((8, 8))
    m[:7, :7] = a - KP * np.outer(b, c)
    m[:7, 7] = b
    m[7, :7] = -KI * c
    bw = np.append(KP * b, KI)
    return m, bw, np.append(c, 0.0)


def ode_iae(method: str, rtol: float, restart: bool) -> float:
    """IAE by solve_ivp with the IAE as an extra state and per-state scaled atol.

    ``restart``: integrate each noise hold separately (no step straddles a noise jump);
    otherwise one call over the trial with ``max_step`` = the hold.
    """
    m, bw, c8 = loop_matrices(NOMINAL)
    holds = round(PROFILE.duration_s / HOLD_S)
    noise = math.sqrt(NOMINAL.noise_variance) * unit_noise(PROFILE.noise_seed, holds + 1)
    # Scaled states are O(1) per 1e4 Pa, the integral O(1e-3 V), the IAE O(1e3 Pa*s).
    atol = rtol * np.array([1.0] * 7 + [1e-6, 1e3])

    def rhs(t: float, z: np.ndarray, n: float | None = None) -> np.ndarray:
        nz = noise[min(int(t / HOLD_S), holds - 1)] if n is None else n
        w = PROFILE.evaluate(t) - nz
        return np.append(m @ z[:8] + bw * w, abs(w - c8 @ z[:8]))

    z = np.zeros(9)
    if not restart:
        sol = solve_ivp(
            rhs, (0.0, PROFILE.duration_s), z, method=method, rtol=rtol, atol=atol, max_step=HOLD_S
        )
        return float(sol.y[8, -1])
    for j in range(holds):
        sol = solve_ivp(
            rhs,
            (j * HOLD_S, (j + 1) * HOLD_S),
            z,
            method=method,
            rtol=rtol,
            atol=atol,
            args=(noise[j],),
        )
        z = sol.y[:, -1]
    return float(z[8])


def control_iae(points_per_hold: int = 4) -> float:
    """IAE by python-control ``input_output_response`` of the same loop (input w = r - n on a
    grid of ``points_per_hold`` points per hold, linearly interpolated by the solver)."""
    m, bw, c8 = loop_matrices(NOMINAL)
    sys = control.ss(m, bw[:, None], -c8[None, :], [[1.0]])
    t = np.linspace(
        0.0, PROFILE.duration_s, points_per_hold * round(PROFILE.duration_s / HOLD_S) + 1
    )
    holds = round(PROFILE.duration_s / HOLD_S)
    noise = math.sqrt(NOMINAL.noise_variance) * unit_noise(PROFILE.noise_seed, holds + 1)
    w = PROFILE.evaluate(t) - noise[np.minimum((t / HOLD_S).astype(int), holds - 1)]
    response = control.input_output_response(sys, t, w)
    return float(np.trapezoid(np.abs(response.outputs), t))


def bench_trial() -> None:
    print("1) one 1-s chirp trial, thesis continuous loop (nominal plant, thesis gains)")
    continuous = LoopModel("continuous")
    ours = simulate_trial(NOMINAL, KP, KI, PROFILE, continuous).metrics.iae
    t_ours = best_time(
        lambda: simulate_trial(NOMINAL, KP, KI, PROFILE, continuous), repeats=7, number=50
    )
    start = time.perf_counter()
    reference = ode_iae("DOP853", 1e-10, restart=True)
    t_reference = time.perf_counter() - start
    error = abs(ours / reference - 1.0)
    print(
        f"   simulate_trial: {t_ours * 1e3:.3f} ms, IAE {ours:.4f}, "
        f"error vs DOP853 reference {error:.1e} (requirement 5e-4; reference took "
        f"{t_reference:.1f} s)"
    )
    steps = round(PROFILE.duration_s / HOLD_S)
    print(f"   {floor_text(t_ours, steps * CONTINUOUS_STEP_FLOPS, 1)}")
    start = time.perf_counter()
    rk45 = ode_iae("RK45", 1e-6, restart=False)
    t_rk45 = time.perf_counter() - start
    print(
        f"   anchor solve_ivp RK45 (rtol 1e-6, scaled atol, max_step 1e-4): {t_rk45:.2f} s, "
        f"IAE error {abs(rk45 / reference - 1):.1e}; ratio ours/anchor = "
        f"{t_ours / t_rk45:.2e} ({t_rk45 / t_ours:.0f}x faster)"
    )
    start = time.perf_counter()
    ctl = control_iae()
    t_ctl = time.perf_counter() - start
    print(
        f"   anchor python-control {control.__version__} input_output_response (4 pts/hold): "
        f"{t_ctl:.2f} s, IAE error {abs(ctl / reference - 1):.1e}; ratio ours/anchor = "
        f"{t_ours / t_ctl:.2e} ({t_ctl / t_ours:.0f}x faster)"
    )
    exact = error <= 5e-4
    print(
        f"   -> {t_ours * 1e3:.3f} ms vs goal 0.3 ms: "
        f"{verdict(t_ours, 3e-4) if exact else 'goal missed (not exact)'}"
    )


# ------------------------------------------------------------------------------ batches


def perturbed(count: int, spread: float = 0.05) -> list[PlantParameters]:
    rng = np.random.default_rng(0)
    names = ("m1", "m2", "m3", "k0", "k12", "ks", "b1", "b2")
    return [
        NOMINAL.replace(
            **{n: getattr(NOMINAL, n) * (1 + spread * rng.uniform(-1, 1)) for n in names}
        )
        for _ in range(count)
    ]


def numpy_deployed_trial(params: PlantParameters, kp: float, ki: float) -> float:
    """The deployed trial as a plain per-sample numpy loop (the anchor of figure 2)."""
    ad_t, bd, c = discrete_matrices(params, HOLD_S)
    ad = ad_t.T
    t = np.arange(10001) * HOLD_S
    r = PROFILE.evaluate(t)
    noise = math.sqrt(params.noise_variance) * unit_noise(PROFILE.noise_seed, t.size)
    x = np.zeros(7)
    integral, previous = 0.0, 0.0
    e = np.empty(t.size)
    for k in range(t.size):
        e[k] = r[k] - (c @ x + noise[k])
        integral += ki * HOLD_S * e[k]
        u = min(max(kp * e[k] + integral, -10.0), 10.0)
        x = ad @ x + bd * previous
        previous = u
    return float(np.trapezoid(np.abs(e), t))


def bench_batch_case(plants: list[PlantParameters], loop: LoopModel, kp: float, ki: float) -> None:
    """Time one loop model's batch against 1000 single trials (and the numpy loop)."""
    simulate_batch(plants[:8], kp, ki, PROFILE, loop)  # compile
    t_batch = best_time(lambda: simulate_batch(plants, kp, ki, PROFILE, loop), repeats=3)
    t_single = best_time(
        lambda: [simulate_trial(p, kp, ki, PROFILE, loop) for p in plants], repeats=1
    )
    print(
        f"   {loop.kind}: simulate_batch {t_batch:.3f} s; anchor 1000 x simulate_trial "
        f"{t_single:.3f} s, ratio {t_batch / t_single:.2f}"
    )
    steps = round(PROFILE.duration_s / HOLD_S)
    per_step = CONTINUOUS_STEP_FLOPS if loop.kind == "continuous" else DEPLOYED_SAMPLE_FLOPS
    print(f"   {loop.kind}: {floor_text(t_batch, len(plants) * steps * per_step, 2)}")
    if loop.kind == "deployed":
        t_numpy = best_time(lambda: numpy_deployed_trial(NOMINAL, kp, ki), repeats=2) * 1000
        print(
            f"   deployed: anchor 1000 x per-sample numpy loop (extrapolated from one) "
            f"{t_numpy:.1f} s, ratio {t_batch / t_numpy:.1e}"
        )
    goal = 5e-5 * len(plants)
    print(
        f"   -> {loop.kind}: {t_batch / len(plants) * 1e3:.3f} ms per trial vs goal 0.05 ms: "
        f"{verdict(t_batch, goal)}"
    )


def bench_batch() -> None:
    print("2) batch of 1000 perturbed plants (+-5 %), 1-s trial each, 2 cores")
    plants = perturbed(1000)
    bench_batch_case(plants, LoopModel("continuous"), KP, KI)
    # The thesis gains are unstable in the deployed loop: use gains it can take.
    bench_batch_case(plants, LoopModel("deployed", delay=1), 2e-7, 2e-6)


# ------------------------------------------------------------------------------ sensitivities


def naive_sensitivities(params: PlantParameters, omega: np.ndarray) -> np.ndarray:
    """S_p = (dG/dp) p / G by batched linear solves, one pair per parameter."""
    ss = params.plant_state_space()
    scale = ss.state_scale
    shifted = 1j * omega[:, None, None] * np.eye(6) - ss.A
    rb = np.linalg.solve(shifted, np.broadcast_to(ss.B.astype(complex), (omega.size, 6, 1)))
    g = (ss.C @ rb)[:, 0, 0]
    out = np.empty((len(SENSITIVITY_NAMES), omega.size), dtype=complex)
    for row, name in enumerate(SENSITIVITY_NAMES):
        da, db, dc = state_space_derivatives(params, name)
        da = da * scale[None, :] / scale[:, None]
        db = db / scale[:, None]
        dc = dc * scale[None, :]
        second = np.linalg.solve(shifted, da @ rb + db)
        dg = (ss.C @ second)[:, 0, 0] + (dc @ rb)[:, 0, 0]
        out[row] = dg * getattr(params, name) / g
    return out


def bench_sensitivities() -> None:
    print("3) eight sensitivities on a 30 000-point band (1-50 Hz, w = 2 pi f)")
    omega = 2 * math.pi * np.linspace(1.0, 50.0, 30_000)
    t_ours = best_time(lambda: sensitivity_functions(NOMINAL, omega), repeats=7)
    t_naive = best_time(lambda: naive_sensitivities(NOMINAL, omega), repeats=3)
    ours, naive = sensitivity_functions(NOMINAL, omega), naive_sensitivities(NOMINAL, omega)
    deviation = float(np.max(np.abs(ours - naive) / np.maximum(np.abs(naive), 1e-300)))
    print(
        f"   sensitivity_functions: {t_ours * 1e3:.2f} ms; anchor naive batched solves "
        f"{t_naive * 1e3:.1f} ms, ratio {t_ours / t_naive:.3f}; max relative deviation "
        f"{deviation:.1e}"
    )
    print(f"   {floor_text(t_ours, omega.size * SENSITIVITY_POINT_FLOPS, 1)}")
    print(f"   -> {t_ours * 1e3:.2f} ms vs goal 50 ms: {verdict(t_ours, 0.05)}")


def main() -> None:
    print(
        "Timings exclude numba compilation (every function is warmed up first); best of "
        "several repeats; wall clock on this machine."
    )
    bench_trial()
    bench_batch()
    bench_sensitivities()


if __name__ == "__main__":
    main()
