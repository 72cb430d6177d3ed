"""The co-design's searches: starts, local and global searches, least violation, the
robust exchange, and the entry point :func:`optimize_design` (pure)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.optimize
from scipy.stats import qmc

from sftb_controller.chirp import ChirpProfile, thesis_chirp
from sftb_optimizer.design.codesign.config import (
    ABANDON_VIOLATION,
    CEILING_SAFETY,
    INFEASIBLE_ITERATIONS,
    JOIN_DISTANCE,
    JOIN_TOLERANCE,
    STALL_ITERATIONS,
    STALL_TOLERANCE,
    STALL_VIOLATION,
    CodesignConfig,
)
from sftb_optimizer.design.codesign.problem import (
    DIVERGED,
    FEASIBLE_TOL,
    GAINS,
    Counters,
    Problem,
    sensitivity_ceilings,
    stabilise_gains,
)
from sftb_optimizer.design.codesign.result import (
    CodesignProgress,
    CodesignResult,
    finish_result,
    verify_constraints,
)
from sftb_optimizer.design.evaluate import evaluate_design
from sftb_optimizer.design.robustness import apply_factors
from sftb_optimizer.design.sensitivity import max_sensitivities
from sftb_sim.plant import PlantParameters

_VIOLATION_STARTS = 4  # starts of the least-violation search
_RETRIES = 3  # verification retries with ten times the margin safety
_EXCHANGE_ROUNDS = 8
_EXCHANGE_ADD = 3  # members added per exchange round


class _StopRequestedError(Exception):
    """``should_stop`` returned True."""


# ==============================================================================================
# Searches


class _Run:
    """State shared by the stages of one :func:`optimize_design` call."""

    def __init__(
        self,
        problem: Problem,
        progress: Callable[[CodesignProgress], None] | None,
        should_stop: Callable[[], bool] | None,
        stages: int,
    ) -> None:
        self.problem = problem
        self.progress = progress
        self.should_stop = should_stop
        self.stages = max(stages, 1)
        self.stage_index = 0
        self.stage = ""
        self.best_u: np.ndarray | None = None
        self.best_f = math.inf
        self.optima: list[tuple[float, np.ndarray]] = []  # (index, where) of ended searches
        self.status = "optimal"  # or "infeasible" (set by the feasibility stage)
        self.relaxation = 1.0  # factor applied to every ceiling

    def offer(self, u: np.ndarray) -> None:
        """Keep ``u`` if it is feasible and better than the best so far."""
        u = np.asarray(u, dtype=float)
        f = self.problem.objective(u)
        if f < self.best_f and f < DIVERGED and self.problem.feasible(u):
            self.best_f, self.best_u = f, u.copy()

    def report(self, u: np.ndarray | None, done: float) -> None:
        """Report progress and raise :class:`_StopRequestedError` if asked to stop."""
        if self.progress is not None:
            best = None if self.best_u is None else self.best_f * self.problem.scale
            violation = 0.0 if u is None else self.problem.violation(u)
            fraction = min(1.0, (self.stage_index + min(max(done, 0.0), 1.0)) / self.stages)
            self.progress(
                CodesignProgress(
                    evaluations=self.problem.counters.simulations,
                    best_objective=best,
                    max_violation=violation,
                    fraction=fraction,
                    stage=self.stage,
                )
            )
        if self.should_stop is not None and self.should_stop():
            raise _StopRequestedError


def _stalled(history: list[float], relative: bool) -> bool:
    """The last :data:`STALL_ITERATIONS` values of ``history`` (one per iteration, to be
    lowered) all stay within :data:`STALL_TOLERANCE` (relative or absolute) below the value
    before them; never while one of them is :data:`DIVERGED` or more."""
    recent = history[-STALL_ITERATIONS - 1 :]
    if len(recent) <= STALL_ITERATIONS or max(recent) >= DIVERGED:
        return False
    floor = recent[0] * (1.0 - STALL_TOLERANCE) if relative else recent[0] - STALL_TOLERANCE
    return min(recent[1:]) >= floor


def _local(run: _Run, u0: np.ndarray, stage: str) -> dict[str, Any]:
    """One local search from ``u0``; every iterate is offered to ``run``."""
    problem = run.problem
    cfg = problem.config
    run.stage = stage
    iterations = 0

    outcome = ""
    infeasible_streak = 0
    history: list[float] = []  # index per iteration (inf unless nearly feasible)

    def callback(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        nonlocal iterations, outcome, infeasible_streak
        iterations += 1
        x = intermediate_result.x
        run.offer(x)
        run.report(x, iterations / cfg.max_iterations)
        violation = problem.violation(x)
        infeasible_streak = 0 if violation <= ABANDON_VIOLATION else infeasible_streak + 1
        history.append(problem.objective(x) if violation <= STALL_VIOLATION else math.inf)
        if _stalled(history, relative=True):
            outcome = f"stalled: < {STALL_TOLERANCE:g} gain in {STALL_ITERATIONS} iterations"
            raise StopIteration
        if violation <= JOIN_TOLERANCE:
            f = problem.objective(x)
            for known, where in run.optima:
                if (
                    known * (1.0 - 0.1 * JOIN_TOLERANCE) <= f <= known * (1.0 + JOIN_TOLERANCE)
                    and np.max(np.abs(x - where)) <= JOIN_DISTANCE
                ):
                    outcome = f"joined a known optimum ({known * problem.scale:.6g})"
                    raise StopIteration
        if infeasible_streak >= INFEASIBLE_ITERATIONS:
            outcome = f"abandoned: infeasible for {INFEASIBLE_ITERATIONS} iterations"
            raise StopIteration

    u0 = np.clip(np.asarray(u0, dtype=float), 0.0, 1.0)
    run.offer(u0)
    bounds = scipy.optimize.Bounds(np.zeros(problem.size), np.ones(problem.size))
    if cfg.method == "slsqp":
        constraints: Any = {"type": "ineq", "fun": problem.constraints, "jac": problem.jacobian}
        options = {"maxiter": cfg.max_iterations, "ftol": 1e-10}
    else:
        constraints = scipy.optimize.NonlinearConstraint(
            problem.constraints, 0.0, np.inf, jac=problem.jacobian
        )
        options = {
            "maxiter": cfg.max_iterations * 3,
            "gtol": 1e-6,
            "xtol": 1e-7,
            "initial_tr_radius": 0.05,
        }
    res = scipy.optimize.minimize(
        problem.objective,
        u0,
        jac=problem.gradient,
        bounds=bounds,
        constraints=constraints,
        method="SLSQP" if cfg.method == "slsqp" else "trust-constr",
        options=options,
        callback=callback,
    )
    x = res.x
    if not problem.feasible(x) and problem.violation(x) <= ABANDON_VIOLATION:
        x = _project(problem, x)
    run.offer(x)
    f = problem.objective(x)
    if problem.feasible(x) and f < DIVERGED:
        run.optima.append((f, np.array(x, dtype=float)))
    return {
        "stage": stage,
        "objective": f * problem.scale if f < DIVERGED else math.inf,
        "feasible": problem.feasible(x),
        "iterations": int(getattr(res, "nit", iterations)),
        "success": bool(res.success),
        "message": outcome or str(res.message),
        "design": problem.values(x),
    }


def _project(problem: Problem, u: np.ndarray) -> np.ndarray:
    """The nearest point to ``u`` (in normalised variables) that meets the constraints.

    A local search that stops (stalled, joined, iteration limit) usually ends a hair
    outside the active constraints; no simulation is needed to step back inside.
    """
    u = np.asarray(u, dtype=float)
    res = scipy.optimize.minimize(
        lambda v: 0.5 * float(np.sum((v - u) ** 2)),
        u,
        jac=lambda v: v - u,
        bounds=scipy.optimize.Bounds(np.zeros(problem.size), np.ones(problem.size)),
        constraints={"type": "ineq", "fun": problem.constraints, "jac": problem.jacobian},
        method="SLSQP",
        options={"maxiter": 20, "ftol": 1e-14},
    )
    return res.x if problem.feasible(res.x) else u


def _min_violation(
    run: _Run, u: np.ndarray, stop_at: float | None = None
) -> tuple[float, np.ndarray]:
    """Minimise ``t = max_p ln(S_p / ceiling_p)`` over the plant variables from ``u``.

    No chirp simulation is needed (the gains do not enter the sensitivities). With
    ``stop_at`` the search ends as soon as ``t <= stop_at``; it also ends when ``t`` gains
    less than ``STALL_TOLERANCE`` in ``STALL_ITERATIONS`` iterations. Returns the smallest
    ``t`` reached and the full ``u`` (gains unchanged) that reaches it.
    """
    problem = run.problem
    idx = problem.plant_index

    def lift(z: np.ndarray) -> np.ndarray:
        v = np.array(u, dtype=float)
        v[idx] = z[:-1]
        return v

    def cons(z: np.ndarray) -> np.ndarray:
        return z[-1] + problem.ceiling_values(lift(z))[0]

    def cons_jac(z: np.ndarray) -> np.ndarray:
        v = lift(z)
        at = problem.ceiling_values(v)[1]
        jac = problem.ceiling_jacobian(v, at)[:, idx]
        return np.hstack([jac, np.ones((jac.shape[0], 1))])

    def worst(v: np.ndarray) -> float:
        return float(np.max(-problem.ceiling_values(v)[0]))

    history: list[float] = []  # t per iteration

    def callback(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        history.append(worst(lift(intermediate_result.x)))
        if stop_at is not None and history[-1] <= stop_at:
            raise StopIteration
        # t is a log ratio: an absolute gain is a relative one of the ratio. On a plateau of
        # max |S| SLSQP otherwise runs to its iteration limit, ~10 ms an iteration.
        if _stalled(history, relative=False):
            raise StopIteration
        run.report(None, 0.0)

    lower = np.append(np.zeros(len(idx)), -50.0)  # t = ln(ratio) within +-50
    upper = np.append(np.ones(len(idx)), 50.0)
    res = scipy.optimize.minimize(
        lambda z: z[-1],
        np.append(u[idx], worst(u)),
        jac=lambda z: np.append(np.zeros(len(idx)), 1.0),
        bounds=scipy.optimize.Bounds(lower, upper),
        constraints={"type": "ineq", "fun": cons, "jac": cons_jac},
        method="SLSQP",
        options={"maxiter": 200, "ftol": 1e-10},
        callback=callback,
    )
    v = lift(np.clip(res.x, lower, upper))
    t = worst(v)
    return (t, v) if t <= worst(u) else (worst(u), np.array(u, dtype=float))


def _global(run: _Run, first: np.ndarray, seed: int) -> np.ndarray:
    """Differential evolution on a penalised index; the population is one batch.

    The population is a scrambled Sobol set with ``first`` in it; a member that breaks a
    constraint scores ``10 + 100 x`` its violation. Feasible members are offered to ``run``
    as they are met; the best member (penalised) is returned for a local search.
    """
    problem = run.problem
    cfg = problem.config
    run.stage = "global"
    generation = 0

    def penalised(population: np.ndarray) -> np.ndarray:
        points = [np.array(population[:, k]) for k in range(population.shape[1])]
        values = problem.objectives(points)
        out = np.empty(len(points))
        for k, u in enumerate(points):
            violation = problem.violation(u)
            run.offer(u)
            out[k] = values[k] if violation <= FEASIBLE_TOL else 10.0 + 100.0 * violation
            out[k] += DIVERGED if values[k] >= DIVERGED else 0.0
        return out

    def callback(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        nonlocal generation
        generation += 1
        run.report(intermediate_result.x, generation / cfg.global_generations)

    res = scipy.optimize.differential_evolution(
        penalised,
        [(0.0, 1.0)] * problem.size,
        maxiter=cfg.global_generations,
        popsize=10,
        init="sobol",
        x0=first,
        rng=np.random.default_rng(seed),
        polish=False,
        updating="deferred",
        vectorized=True,
        callback=callback,
    )
    return np.asarray(res.x, dtype=float)


# ==============================================================================================
# Entry point


def _stabilised(problem: Problem, u: np.ndarray) -> np.ndarray | None:
    """``u`` with its gains halved until the margin surrogate holds (None if never)."""
    cfg = problem.config
    plant, kp, ki = problem.design(u)
    try:
        kp, ki, _ = stabilise_gains(
            plant, kp, ki, cfg.loop_model, min_gm_db=cfg.min_gm_db, min_pm_deg=cfg.min_pm_deg,
            members=problem.members,
        )  # fmt: skip
    except ValueError:
        return None
    v = np.array(u, dtype=float)
    gains = [problem.names.index(name) for name in GAINS]
    v[gains] = problem.to_u(plant, kp, ki)[gains]
    return v


def _ceilings_met(problem: Problem, u: np.ndarray) -> bool:
    return bool(np.min(problem.ceiling_values(u)[0]) >= -CEILING_SAFETY)


def _feasibility(
    run: _Run, first: np.ndarray, starts: list[np.ndarray], ceilings: dict[str, float]
) -> tuple[str, float, np.ndarray | None]:
    """Whether any design can meet the ceilings; if none can, relax them.

    Returns the status (``"optimal"`` or ``"infeasible"``), the relaxation factor applied
    to every ceiling (the least worst ratio found, or 1) and the least-violating design
    when one was searched for (else None).
    """
    problem = run.problem
    cfg = problem.config
    if not problem.searches_ceilings:  # controller mode: the gains cannot change them
        sens = max_sensitivities(problem.design(first)[0], band=cfg.band).values
        worst = max(sens[n] / c for n, c in ceilings.items())
        return ("infeasible", worst, None) if worst > 1.0 else ("optimal", 1.0, None)
    if any(_ceilings_met(problem, u) for u in (first, *starts)):
        return "optimal", 1.0, None
    found = []
    for n, u in enumerate((first, *starts[: _VIOLATION_STARTS - 1])):
        run.stage = f"least violation {n + 1}/{_VIOLATION_STARTS}"
        t, v = _min_violation(run, u, stop_at=0.0)
        if t <= 0.0:
            return "optimal", 1.0, v
        found.append((t, v))
    t, least = min(found, key=lambda item: item[0])
    relaxation = math.exp(t) * (1.0 + 1e-3)
    problem.ceilings = {n: c * relaxation for n, c in ceilings.items()}
    problem.clear()
    return "infeasible", relaxation, least


def _exchange(run: _Run, summaries: list[dict[str, Any]]) -> None:
    """Robust search by exchange (outer approximation of the semi-infinite problem).

    Holding the floor on all :attr:`Problem.candidates` at every step is ~40 margin
    evaluations per point; instead, the candidates that the current best design violates
    (at most ``_EXCHANGE_ADD`` per round, the worst first) join the members the search
    holds it on, and the local search restarts from that design with stabilised gains,
    until no candidate is violated.
    """
    problem = run.problem
    for round_ in range(_EXCHANGE_ROUNDS):
        if run.best_u is None:
            return
        params, kp, ki = problem.design(run.best_u)
        values = [
            problem.member_margin(apply_factors(params, f), kp, ki)[0] if f not in problem.members
            else math.inf
            for f in problem.candidates
        ]  # fmt: skip
        worst = [j for j in np.argsort(values) if values[j] < problem.margin_safety]
        if not worst:
            return
        problem.members = problem.members + [problem.candidates[j] for j in worst[:_EXCHANGE_ADD]]
        problem.clear()
        restart = _stabilised(problem, run.best_u)
        run.best_u, run.best_f, run.optima = None, math.inf, []
        if restart is None:
            return
        stage = f"robust round {round_ + 1}: floor held on {len(problem.members)} members"
        summaries.append(_local(run, restart, stage))


def _search(
    run: _Run,
    first: np.ndarray,
    starts: list[np.ndarray],
    ceilings: dict[str, float],
    summaries: list[dict[str, Any]],
) -> None:
    """Global (optional) and multi-start local searches, the robust exchange, then the
    verification of the real margin floor (repeated with more safety if the grid was
    optimistic). Sets ``run.status`` and ``run.relaxation``; appends to ``summaries``."""
    problem = run.problem
    cfg = problem.config
    run.status, run.relaxation, least = _feasibility(run, first, starts, ceilings)
    run.offer(first)
    if cfg.global_search:
        u_global = _global(run, first, cfg.seed)
        run.stage_index += 1
        summaries.append(_local(run, u_global, "global + local"))
    points = [first, *starts] if least is None else [first, least, *starts]
    for n, u in enumerate(points[: cfg.starts]):
        stage = f"start {n + 1}/{cfg.starts}"
        if problem.searches_ceilings and not _ceilings_met(problem, u):
            run.stage = f"{stage}: restoring the ceilings"
            u = _min_violation(run, u, stop_at=0.0)[1]
        u = _stabilised(problem, u)
        if u is None:
            summaries.append({"stage": stage, "skipped": "no gains meet the margin floor"})
        else:
            summaries.append(_local(run, u, stage))
        run.stage_index += 1
    if cfg.robust_search:
        _exchange(run, summaries)
    for _ in range(_RETRIES):
        if run.best_u is None:
            break
        plant, kp, ki = problem.design(run.best_u)
        checks = verify_constraints(
            cfg, plant, kp, ki, ceilings, run.relaxation, problem.candidates
        )[0]
        if all(c["satisfied"] for c in checks if c["kind"] == "margin"):
            break
        problem.margin_safety *= 10.0
        problem.clear()
        u_retry, run.best_u, run.best_f, run.optima = run.best_u, None, math.inf, []
        summaries.append(_local(run, u_retry, "verification retry"))


def optimize_design(
    params: PlantParameters,
    kp: float,
    ki: float,
    profile: ChirpProfile | None = None,
    config: CodesignConfig | None = None,
    *,
    progress: Callable[[CodesignProgress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> CodesignResult:
    """Co-design from a start design; see the module docstring for the problem.

    Parameters
    ----------
    params : PlantParameters
        Start plant; its non-design fields (k0, kc, kt, bt, cs, load cell, noise) are kept.
    kp, ki : float
        Start gains [V/Pa], [V/(Pa*s)]; halved until the margin floor holds if needed (the
        thesis's nominal gains are unstable on the deployed loop).
    profile : ChirpProfile, optional
        Chirp trial (default :func:`~sftb_controller.chirp.thesis_chirp`).
    config : CodesignConfig, optional
        Options (default :class:`CodesignConfig`).
    progress : callable, optional
        Called with a :class:`CodesignProgress` after every iteration.
    should_stop : callable, optional
        Checked after every iteration; when it returns True the search ends and the best
        design so far is returned with status ``"stopped"``.

    Returns
    -------
    CodesignResult
        Initial and final designs, verification, robustness and the search's record.

    Raises
    ------
    ValueError
        On invalid gains or options, or if no gains meet the margin floor on the start plant.
    """
    started = time.perf_counter()
    cfg = config or CodesignConfig()
    profile = profile or thesis_chirp()
    counters = Counters()
    ceilings = sensitivity_ceilings(cfg.ceilings, cfg.band, cfg.reference)
    problem = Problem(cfg, params, profile, ceilings, counters)

    initial = evaluate_design(params, kp, ki, profile, cfg.loop_model)
    counters.simulations += 1
    first = _stabilised(problem, problem.to_u(params, kp, ki))
    if first is None:
        raise ValueError("kp, ki: no gains meet the margin floor on the start plant")
    start_kp, start_ki = problem.design(first)[1:]
    f_first = float(problem.simulate([first])[0])
    problem.scale = f_first if math.isfinite(f_first) and f_first > 0.0 else 1.0
    start_info = {"kp": start_kp, "ki": start_ki, "objective": f_first,
                  "gain_scale": start_kp / kp if kp > 0.0 else None}  # fmt: skip
    # Further starts: scrambled Sobol points of the box (first point of a power-of-two set).
    count = max(cfg.starts - 1, 1)
    sobol = qmc.Sobol(problem.size, rng=np.random.default_rng(cfg.seed))
    starts = list(sobol.random_base2(math.ceil(math.log2(count)))[: cfg.starts - 1])

    run = _Run(problem, progress, should_stop, cfg.starts + (1 if cfg.global_search else 0))
    summaries: list[dict[str, Any]] = []
    try:
        _search(run, first, starts, ceilings, summaries)
        status = run.status if run.best_u is not None else "failed"
    except _StopRequestedError:
        summaries.append({"stage": run.stage, "stopped": True})
        status = "stopped"
    if progress is not None:
        best = None if run.best_u is None else run.best_f * problem.scale
        progress(CodesignProgress(counters.simulations, best, 0.0, 1.0, "verifying the result"))
    u_final = first if run.best_u is None else run.best_u
    return finish_result(
        problem, u_final, status, run.relaxation, ceilings, initial, start_info, summaries, started
    )
