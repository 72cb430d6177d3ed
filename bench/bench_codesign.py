"""Benchmark of the integrated co-design, with ratios to anchors measured in the same run.

Run from the repository root (after ``. ros_ws/env.sh``)::

    python bench/bench_codesign.py

Run with ``--parts`` to print where the co-design's wall time goes (its main parts wrapped
with counters, each part without the parts it calls), or ``--profile`` for cProfile (process
time, the 25 most expensive calls by cumulative time) after the figures.

Problem: the defaults of :class:`sftb_optimizer.design.codesign.CodesignConfig` (integrated mode,
relative ceilings on the true 1-50 Hz band, deployed loop at Ts = 1e-4 s with one sample of
delay, GM >= 6 dB, PM >= 45 deg, 8 starts), from the thesis's nominal design (its gains
halved until the floor holds). Goal: <= 5 s wall time on 2 cores and <= 1.5 x its
simulation time (Monte Carlo robustness report included; numba compilation excluded by a
warm-up run), at the same optimum.

Floor: the co-design's simulations need ``evaluations x`` the flops of one deployed trial
(``bench_cores.DEPLOYED_SAMPLE_FLOPS`` per sample); divided by the machine's flop rate on 2
cores measured in the same run (:func:`timing.machine_flop_rate`) that is the time no
implementation of this search can beat. The time the co-design spends inside
``simulate_batch`` is measured too (the rest is margins, sensitivities and the search).

Anchors:

1. the thesis's fmincon run: 208 objective evaluations (a count from the thesis, not timed);
2. one chirp simulation (``simulate_trial``, best of several) times our evaluation count:
   the cost of the same evaluations run one by one;
3. SciPy SLSQP from the same start on the same problem, with plain 2-point finite
   differences (``jac=None``: one ``simulate_trial`` per perturbed point, constraint
   Jacobians by SciPy too, grid minimum of the margin clearance): one start, time-capped by
   its iteration limit. Its result shows what the smooth gradients buy.

Where the time went (this machine, 2026-12-18, wall time per part of one integrated run,
measured by wrapping the co-design's methods; cProfile inflates the many small Python calls
of model building several times). Before issue 18's changes: 17.0 s, of which the ceiling
Jacobian 23 %, the simulations 23 %, the margin refinement (SciPy's bounded Brent, a Python
loop over scalar responses) 18 %, the sensitivity maxima 15 %, building the loop responses
13 %, the margin grids 5 %. Changed: the refinement compiled on the response's modal form
(the same algorithm, 1e-14 different, ~20x faster); the loop's modes cached per plant; the
ceiling Jacobian from each parameter's sensitivity at its own maximising frequency by direct
solves; a start joins a known optimum only near where that one ended (the old rule, on the
index alone, made the Table 5 / thesis-band optimum depend on the last bit: 1147 instead of
1136 with 1e-9 of noise on the Jacobians, one start stopping at the first optimum's index
level on its way to the better one). Then (2026-12-24) the plant models were
built once per plant and the band's sensitivities compiled: per call 1.8x (maxima) and 1.7x
(model building) cheaper, but the search's path moved with the last bits (6 239 simulations
instead of 5 179), so the wall time stayed the same; ``--parts`` shows the split, and
``bench/README.md`` has the figures. Then (2026-12-25) the restoring of a start's ceilings
stops once it stalls (it ran 200 iterations on a plateau, a quarter of the run), the ceiling
Jacobian's stencil goes through one compiled call, and the margin grid's clearance is
compiled and its log-spaced part built once: 10.0 s to 4.9 s on a quiet machine.

BLAS threads: small matrix products (7x7 eigen-decompositions, expm) slow down by up to 20x
when OpenBLAS threads compete with numba's threads or other processes; the value of
``OPENBLAS_NUM_THREADS`` is printed. Set it to 1 (before Python starts) for the figures
the project quotes.
"""

from __future__ import annotations

import cProfile
import math
import os
import pstats
import sys
import time
from collections.abc import Callable

import bench_cores
import numpy as np
import scipy.optimize
from timing import best_time, machine_flop_rate

import sftb_controller.analysis.loops as loops
import sftb_optimizer.design.codesign.problem as codesign_problem
import sftb_sim.plant as plant
import sftb_sim.twin_core as twin_core
from sftb_controller.analysis.loops import LoopResponse
from sftb_controller.analysis.margins import loop_margins, margin_grid
from sftb_controller.chirp import thesis_chirp
from sftb_optimizer.design.codesign import (
    DESIGN_VARIABLES,
    CodesignConfig,
    margin_clearance,
    optimize_design,
    sensitivity_ceilings,
    stabilise_gains,
)
from sftb_optimizer.design.sensitivity import max_sensitivities
from sftb_optimizer.design.simulate import simulate_trial
from sftb_sim.plant import PlantParameters

GOAL_S = 5.0
GOAL_RATIO = 1.5
THESIS_EVALUATIONS = 208
NOMINAL = PlantParameters()
THESIS_GAINS = (1.4e-6, 3.3e-5)
PROFILE = thesis_chirp()


#: The co-design's parts ``--parts`` times: (module or class, attribute), each one's own wall
#: time (without the parts it calls) and its calls.
PARTS = (
    (codesign_problem, "simulate_batch"),
    (codesign_problem, "max_sensitivities"),
    (codesign_problem, "sensitivities_at"),
    (codesign_problem, "_margin_grid"),
    (codesign_problem, "margin_clearance"),
    (codesign_problem, "_modal_refine"),
    (codesign_problem, "_modal_grid_clearance"),
    (LoopResponse, "__init__"),
    (LoopResponse, "__call__"),
    (loops, "_cached_loop_modes"),
    (plant, "plant_models"),
    (twin_core, "discretize_zoh"),
    (PlantParameters, "replace"),
)


def time_parts(parts: tuple = PARTS) -> tuple[dict[str, list[float]], Callable[[], None]]:
    """Wrap ``parts`` with wall-time counters; returns the counters (name -> [own seconds,
    seconds with the parts it calls, calls]) and the function that unwraps them. A part's own
    time excludes the wrapped parts it calls (cProfile inflates the many small calls of model
    building several times; this does not)."""
    totals: dict[str, list[float]] = {}
    stack: list[float] = []
    originals = []

    def wrap(owner: object, name: str) -> None:
        function = getattr(owner, name)
        label = ".".join(f"{owner.__name__}.{name}".rsplit(".", 2)[-2:])  # e.g. problem.x
        totals[label] = [0.0, 0.0, 0]

        def timed(*args, **kwargs):
            start = time.perf_counter()
            stack.append(0.0)
            try:
                return function(*args, **kwargs)
            finally:
                spent = time.perf_counter() - start
                entry = totals[label]
                entry[0] += spent - stack.pop()
                entry[1] += spent
                entry[2] += 1
                if stack:
                    stack[-1] += spent

        originals.append((owner, name, function))
        setattr(owner, name, timed)

    for owner, name in parts:
        wrap(owner, name)

    def unwrap() -> None:
        for owner, name, function in originals:
            setattr(owner, name, function)

    return totals, unwrap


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
        grid = margin_grid(params, config.loop_model)
        clearance = margin_clearance(LoopResponse(params, kp, ki, config.loop_model)(grid)).min()
        sens = max_sensitivities(params, band=config.band).values
        return np.array([clearance, *(math.log(c / sens[n]) for n, c in ceilings.items())])

    began = time.perf_counter()
    res = scipy.optimize.minimize(
        objective, u0, method="SLSQP", bounds=[(0.0, 1.0)] * len(names),
        constraints={"type": "ineq", "fun": constraints},
        options={"maxiter": max_iterations, "ftol": 1e-10},
    )  # fmt: skip
    params, kp, ki = design(res.x)
    margins = loop_margins(params, kp, ki, config.loop_model)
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
    profiler = cProfile.Profile(time.process_time) if "--profile" in sys.argv else None
    parts, unwrap = time_parts(PARTS if "--parts" in sys.argv else PARTS[:1])
    if profiler is not None:
        profiler.enable()
    result = optimize_design(NOMINAL, *THESIS_GAINS, PROFILE, config)
    if profiler is not None:
        profiler.disable()
    unwrap()
    inside_s = parts["problem.simulate_batch"][1]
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
    print(
        f"   per simulation: {result.wall_s / result.evaluations * 1e3:.2f} ms of the co-design's "
        f"wall time (the evaluation count follows the search's path, which last-bit differences "
        f"move; compare this figure between versions)"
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
    print(
        f"   inside simulate_batch during the co-design: {inside_s:.2f} s; ratio "
        f"ours/that = {result.wall_s / inside_s:.2f} (goal {GOAL_RATIO:g})"
    )
    samples = round(PROFILE.duration_s / config.period_s) + 1
    flops = result.evaluations * samples * bench_cores.DEPLOYED_SAMPLE_FLOPS
    rate = machine_flop_rate(2)
    print(
        f"   floor of the simulations: {flops / 1e9:.2f} Gflop / {rate / 1e9:.2f} Gflop/s "
        f"measured on 2 cores = {flops / rate:.2f} s; ratio ours/floor = "
        f"{result.wall_s / (flops / rate):.1f}"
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
    ratio = result.wall_s / sequential
    print(
        f"   -> {result.wall_s:.2f} s vs goal {GOAL_S:g} s: {verdict(result.wall_s, GOAL_S)}; "
        f"{ratio:.2f} x the simulations one by one vs goal {GOAL_RATIO:g}: "
        f"{'goal met' if ratio <= GOAL_RATIO else 'goal missed'}"
    )
    if "--parts" in sys.argv:
        print("\nwall time of the co-design's parts (each without the parts it calls):")
        for label, (seconds, _, calls) in sorted(parts.items(), key=lambda kv: -kv[1][0]):
            print(
                f"   {label:32s} {seconds:6.2f} s {100 * seconds / result.wall_s:5.1f} % "
                f"{calls:7d} calls {seconds / max(calls, 1) * 1e3:.3f} ms each"
            )
        rest = result.wall_s - sum(v[0] for v in parts.values())
        print(f"   {'the rest (search, bookkeeping)':32s} {rest:6.2f} s")
    if profiler is not None:
        print("\nprofile of the integrated co-design (process time):")
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(25)


if __name__ == "__main__":
    main()
