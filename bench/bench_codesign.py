"""Benchmark of the integrated co-design, with ratios to anchors measured in the same run.

Run from the repository root (after ``. ros_ws/env.sh``)::

    python bench/bench_codesign.py

Problem: the defaults of :class:`sftb_optimizer.codesign.CodesignConfig` (integrated mode,
relative ceilings on the true 1-50 Hz band, deployed loop at Ts = 1e-4 s with one sample of
delay, GM >= 6 dB, PM >= 45 deg, 8 starts), from the thesis's nominal design (its gains
halved until the floor holds). Goal: <= 10 s wall time on 2 cores (Monte Carlo robustness
report included; numba compilation excluded by a warm-up run).

Anchors:

1. the thesis's fmincon run: 208 objective evaluations (a count from the thesis, not timed);
2. one chirp simulation (``simulate_trial``, best of several) times our evaluation count:
   the cost of the same evaluations run one by one;
3. SciPy SLSQP from the same start on the same problem, with plain 2-point finite
   differences (``jac=None``: one ``simulate_trial`` per perturbed point, constraint
   Jacobians by SciPy too, grid minimum of the margin clearance): one start, time-capped by
   its iteration limit. Its result shows what the smooth gradients buy.

BLAS threads: small matrix products (7x7 eigen-decompositions, expm) slow down by up to 20x
when OpenBLAS threads compete with numba's threads or other processes; the value of
``OPENBLAS_NUM_THREADS`` is printed. Set it to 1 (before Python starts) for the figures
the project quotes.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import scipy.optimize
from timing import best_time

from sftb_controller.chirp import thesis_chirp
from sftb_controller.loops import LoopResponse
from sftb_controller.margins import loop_margins, margin_grid
from sftb_optimizer.codesign import (
    DESIGN_VARIABLES,
    CodesignConfig,
    margin_clearance,
    optimize_design,
    sensitivity_ceilings,
    stabilise_gains,
)
from sftb_optimizer.sensitivity import max_sensitivities
from sftb_optimizer.simulate import simulate_trial
from sftb_sim.plant import PlantParameters

GOAL_S = 10.0
THESIS_EVALUATIONS = 208
NOMINAL = PlantParameters()
THESIS_GAINS = (1.4e-6, 3.3e-5)
PROFILE = thesis_chirp()


def verdict(seconds: float, goal_s: float) -> str:
    return "goal met" if seconds <= goal_s else "goal missed"


def plain_slsqp(config: CodesignConfig, max_iterations: int) -> dict:
    """Anchor 3: SLSQP with SciPy's 2-point differences on the same problem, one start."""
    names = DESIGN_VARIABLES["integrated"]
    box = config.search_box()
    lo = np.log([box[n][0] for n in names])
    span = np.log([box[n][1] for n in names]) - lo
    ceilings = sensitivity_ceilings(config.ceilings, config.band)
    kp0, ki0, _ = stabilise_gains(NOMINAL, *THESIS_GAINS)
    start = {**NOMINAL.as_dict(), "kp": kp0, "ki": ki0}
    u0 = np.clip((np.log([start[n] for n in names]) - lo) / span, 0.0, 1.0)
    count = {"evaluations": 0}

    def design(u: np.ndarray) -> tuple[PlantParameters, float, float]:
        values = dict(zip(names, np.exp(lo + np.clip(u, 0.0, 1.0) * span), strict=True))
        kp, ki = values.pop("kp"), values.pop("ki")
        return NOMINAL.replace(**values), kp, ki

    def objective(u: np.ndarray) -> float:
        count["evaluations"] += 1
        iae = simulate_trial(*design(u), PROFILE).metrics.iae
        return iae / 1e4 if math.isfinite(iae) else 1e3

    def constraints(u: np.ndarray) -> np.ndarray:
        params, kp, ki = design(u)
        grid = margin_grid(params, "deployed", config.period_s)
        clearance = margin_clearance(LoopResponse(params, kp, ki, "deployed")(grid)).min()
        sens = max_sensitivities(params, band=config.band).values
        return np.array([clearance, *(math.log(c / sens[n]) for n, c in ceilings.items())])

    began = time.perf_counter()
    res = scipy.optimize.minimize(
        objective, u0, method="SLSQP", bounds=[(0.0, 1.0)] * len(names),
        constraints={"type": "ineq", "fun": constraints},
        options={"maxiter": max_iterations, "ftol": 1e-10},
    )  # fmt: skip
    params, kp, ki = design(res.x)
    margins = loop_margins(params, kp, ki, "deployed", config.period_s, config.delay)
    sens = max_sensitivities(params, band=config.band).values
    feasible = bool(
        margins.stable
        and margins.gain_db >= config.min_gm_db
        and margins.phase_deg >= config.min_pm_deg
        and all(sens[n] <= c for n, c in ceilings.items())
    )
    return {
        "gm_db": margins.gain_db,
        "pm_deg": margins.phase_deg,
        "wall_s": time.perf_counter() - began,
        "evaluations": count["evaluations"],
        "iae": simulate_trial(*design(res.x), PROFILE).metrics.iae,
        "feasible": feasible,
        "iterations": int(res.nit),
        "message": str(res.message),
    }


def main() -> None:
    print(f"OPENBLAS_NUM_THREADS = {os.environ.get('OPENBLAS_NUM_THREADS', '(unset)')}, "
          f"{os.cpu_count()} CPUs")  # fmt: skip
    config = CodesignConfig()
    print(
        f"integrated co-design: {config.ceilings} ceilings on band {config.band}, deployed loop "
        f"Ts = {config.period_s:g} s, delay {config.delay}, GM >= {config.min_gm_db:g} dB, "
        f"PM >= {config.min_pm_deg:g} deg, {config.starts} starts"
    )
    warm_up = CodesignConfig(mode="controller", starts=1, report_samples=1)
    optimize_design(NOMINAL, *THESIS_GAINS, PROFILE, warm_up)  # numba compilation, caches
    result = optimize_design(NOMINAL, *THESIS_GAINS, PROFILE, config)
    controller = optimize_design(NOMINAL, *THESIS_GAINS, PROFILE,
                                 CodesignConfig(mode="controller"))  # fmt: skip
    m = result.final["margins"]
    print(
        f"   ours: {result.wall_s:.2f} s, {result.evaluations} simulations "
        f"({result.margin_evaluations} frequency responses), status {result.status}; "
        f"IAE {result.objective_final:.1f} (controller-only {controller.objective_final:.1f}, "
        f"{100 * (1 - result.objective_final / controller.objective_final):.1f} % lower; "
        f"controller-only took {controller.wall_s:.2f} s, {controller.evaluations} simulations)"
    )
    print(f"   final GM {m['gain_db']:.2f} dB, PM {m['phase_deg']:.2f} deg; binding: "
          f"{', '.join(result.binding)}")  # fmt: skip
    print(
        f"   anchor 1, thesis fmincon: {THESIS_EVALUATIONS} evaluations; ratio ours/anchor = "
        f"{result.evaluations / THESIS_EVALUATIONS:.1f} (8 converged starts vs 8 stalled "
        "iterations of one)"
    )
    one = best_time(lambda: simulate_trial(NOMINAL, 5e-8, 1.4e-5, PROFILE), repeats=7)
    sequential = one * result.evaluations
    print(
        f"   anchor 2, one simulate_trial: {one * 1e3:.2f} ms x {result.evaluations} = "
        f"{sequential:.2f} s; ratio ours/anchor = {result.wall_s / sequential:.2f}"
    )
    plain = plain_slsqp(config, max_iterations=40)
    per_start = result.wall_s / config.starts
    print(
        f"   anchor 3, SLSQP + SciPy 2-point differences, 1 start, <= 40 iterations: "
        f"{plain['wall_s']:.2f} s, {plain['evaluations']} simulations, IAE {plain['iae']:.1f} "
        f"(GM {plain['gm_db']:.2f} dB, PM {plain['pm_deg']:.2f} deg: "
        f"{'meets' if plain['feasible'] else 'breaks'} the constraints, {plain['iterations']} "
        f"iterations: {plain['message']}); ratio ours per start / anchor = "
        f"{per_start / plain['wall_s']:.2f}, IAE ratio ours/anchor = "
        f"{result.objective_final / plain['iae']:.2f}"
    )
    print(f"   -> {result.wall_s:.2f} s vs goal {GOAL_S:g} s: {verdict(result.wall_s, GOAL_S)}")


if __name__ == "__main__":
    main()
