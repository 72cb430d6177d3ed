"""Progress reports and the result of the co-design, and the independent verification of a
final design (pure)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from sftb_controller.analysis.margins import loop_margins
from sftb_optimizer.design.codesign.config import CodesignConfig
from sftb_optimizer.design.codesign.problem import Problem
from sftb_optimizer.design.evaluate import evaluate_design
from sftb_optimizer.design.robustness import apply_factors, robustness_report
from sftb_optimizer.design.sensitivity import max_sensitivities
from sftb_optimizer.design.simulate import intersample_metrics, simulate_trial
from sftb_sim.plant import PlantParameters

_MARGIN_TOL_DEG = 0.5  # binding tolerances of the final design
_MARGIN_TOL_DB = 0.1
_CEILING_BIND_RATIO = 0.995
_BOUND_BIND = 1e-3
_INTERSAMPLE_LIMIT = 0.05  # DESIGN.md: flag designs whose inter-sample IAE differs > 5 %


# ==============================================================================================
# Progress and result


@dataclass(frozen=True)
class CodesignProgress:
    """One progress report of :func:`optimize_design`.

    Attributes
    ----------
    evaluations : int
        Chirp simulations so far.
    best_objective : float or None
        Best index of a design meeting the search constraints so far (in the index's unit).
    max_violation : float
        Largest constraint violation of the current iterate (normalised, 0 when feasible).
    fraction : float
        Estimated fraction of the work done, in [0, 1].
    stage : str
        What is running (``"start 2/8"``, ``"global"``, ``"least violation"``, ...).
    """

    evaluations: int
    best_objective: float | None
    max_violation: float
    fraction: float
    stage: str


@dataclass(frozen=True)
class CodesignResult:
    """Result of :func:`optimize_design`.

    Attributes
    ----------
    status : str
        ``"optimal"`` (every constraint verified), ``"infeasible"`` (the ceilings cannot be
        met: the least-violating design), ``"stopped"`` (``should_stop``: the best design so
        far) or ``"failed"`` (no design meets the margin floor).
    params : PlantParameters
        Final plant.
    kp, ki : float
        Final gains [V/Pa], [V/(Pa*s)].
    initial, final : dict
        :func:`sftb_optimizer.design.evaluate.evaluate_design` of the given and the final design.
    objective_initial, objective_final : float
        The index minimised, at the given and the final design (inf if diverged).
    improvement : float or None
        ``1 - final/initial`` (None if the given design diverges).
    improvement_over_start : float
        ``1 - final/start``, against the first start point.
    start : dict
        The first start point (the given design with its gains halved until the margin
        surrogate held) and its index.
    evaluations : int
        Chirp simulations.
    margin_evaluations : int
        Open-loop frequency-response evaluations (designs and uncertainty members).
    wall_s : float
        Wall time [s].
    constraints_satisfied : bool
        Every constraint holds when recomputed independently from the final design.
    binding : tuple of str
        Constraints active at the final design.
    violated : tuple of str
        Constraints the final design breaks (the ceilings when infeasible).
    checks : list of dict
        The independent verification, one entry per constraint.
    ceilings : dict
        Ceilings applied (``relaxation`` > 1 when infeasible).
    worst_ceiling_ratio : float
        ``max_p S_p / ceiling_p`` of the final design.
    robustness : dict or None
        Monte Carlo report over ``report_set`` (None if ``report_samples == 0``).
    tolerance_robustness : dict or None
        The same over ``robust_set``.
    intersample : dict or None
        Inter-sample check of the final deployed trial.
    starts : list of dict
        One summary per local search.
    config : CodesignConfig
        The configuration.
    message : str
        Human-readable outcome.
    """

    status: str
    params: PlantParameters
    kp: float
    ki: float
    initial: dict[str, Any]
    final: dict[str, Any]
    objective_initial: float
    objective_final: float
    improvement: float | None
    improvement_over_start: float
    start: dict[str, Any]
    evaluations: int
    margin_evaluations: int
    wall_s: float
    constraints_satisfied: bool
    binding: tuple[str, ...]
    violated: tuple[str, ...]
    checks: list[dict[str, Any]]
    ceilings: dict[str, Any]
    worst_ceiling_ratio: float
    robustness: dict[str, Any] | None
    tolerance_robustness: dict[str, Any] | None
    intersample: dict[str, Any] | None
    starts: list[dict[str, Any]]
    config: CodesignConfig
    message: str

    def fill_msg(self, msg: Any) -> Any:
        """Write the design into an ``sftb_msgs/OptimizationResult``-like object, return it.

        Sets the status (``"stopped"`` -> ``STATUS_CANCELED``, ``"optimal"`` ->
        ``STATUS_CONVERGED``, ``"infeasible"``, else ``STATUS_FAILED``), the final gains
        (source ``"optimizer"``, reason :attr:`message`; the header is the caller's), the
        final plant, the indices, the final sensitivities on the configuration's band, the
        margins (inf where there is no crossing), the constraint verdict and the effort.
        The start design (``initial_*``), loop and verification fields are the caller's.

        Parameters
        ----------
        msg
            Object with the attributes and ``STATUS_*`` constants of
            ``sftb_msgs/OptimizationResult``.

        Returns
        -------
        Any
            ``msg``, filled in.
        """
        msg.status = {
            "stopped": msg.STATUS_CANCELED,
            "optimal": msg.STATUS_CONVERGED,
            "infeasible": msg.STATUS_INFEASIBLE,
        }.get(self.status, msg.STATUS_FAILED)
        gains = msg.final_gains
        gains.kp, gains.ki = float(self.kp), float(self.ki)
        gains.source, gains.reason = "optimizer", self.message
        self.params.fill_msg(msg.final_parameters)
        msg.initial_iae = float(self.objective_initial)
        msg.final_iae = float(self.objective_final)
        msg.improvement = math.nan if self.improvement is None else float(self.improvement)
        sens = self.final["max_sensitivity"][self.config.band]
        msg.sensitivity_names = list(sens)
        msg.sensitivity_values = [float(v) for v in sens.values()]
        margins = self.final["margins"]
        msg.gain_margin_db = math.inf if margins["gain_db"] is None else margins["gain_db"]
        msg.phase_margin_deg = math.inf if margins["phase_deg"] is None else margins["phase_deg"]
        msg.constraints_satisfied = bool(self.constraints_satisfied)
        msg.binding = list(self.binding)
        msg.evaluations = int(self.evaluations)
        msg.wall_time_s = float(self.wall_s)
        return msg

    def to_json(self) -> dict[str, Any]:
        """Return a JSON-ready dict (non-finite numbers as None)."""
        out = {
            "status": self.status,
            "message": self.message,
            "mode": self.config.mode,
            "objective": self.config.objective,
            "initial": self.initial,
            "final": self.final,
            "objective_initial": self.objective_initial,
            "objective_final": self.objective_final,
            "improvement": self.improvement,
            "improvement_over_start": self.improvement_over_start,
            "start": self.start,
            "evaluations": self.evaluations,
            "margin_evaluations": self.margin_evaluations,
            "wall_s": self.wall_s,
            "constraints_satisfied": self.constraints_satisfied,
            "binding": list(self.binding),
            "violated": list(self.violated),
            "checks": self.checks,
            "ceilings": self.ceilings,
            "worst_ceiling_ratio": self.worst_ceiling_ratio,
            "robustness": self.robustness,
            "tolerance_robustness": self.tolerance_robustness,
            "intersample": self.intersample,
            "starts": self.starts,
            "configuration": self.config.to_json(),
        }
        return _json_ready(out)


def _json_ready(value: Any) -> Any:
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    return value


# ==============================================================================================
# Verification


def _check(constraint: str, kind: str, value: Any, satisfied: bool, **limits: Any) -> dict:
    return {"constraint": constraint, "kind": kind, "value": value, **limits,
            "satisfied": bool(satisfied)}  # fmt: skip


def verify_constraints(
    config: CodesignConfig,
    params: PlantParameters,
    kp: float,
    ki: float,
    ceilings: dict[str, float],
    relaxation: float,
    members: list[dict[str, float]],
) -> tuple[list[dict[str, Any]], tuple[str, ...], float]:
    """Independent verification of every constraint at a design.

    Bounds against Table 4 (with overrides), ceilings from
    :func:`~sftb_optimizer.design.sensitivity.max_sensitivities`, margins and stability from
    :func:`~sftb_controller.analysis.margins.loop_margins` (and over the robust members if the
    search
    held them). Returns the checks, the binding constraints and the worst ceiling ratio.
    """
    checks: list[dict[str, Any]] = []
    binding: list[str] = []
    values = {**params.as_dict(), "kp": kp, "ki": ki}
    box = config.search_box()
    for name, (lo, hi) in config.table4().items():
        x = float(values[name])
        checks.append(_check(f"bound {name}", "bound", x, lo <= x <= hi, lower=lo, upper=hi))
        if abs(math.log(x / box[name][0])) < _BOUND_BIND:
            binding.append(f"{name} at {'lower bound' if lo == box[name][0] else 'search limit'}")
        elif abs(math.log(x / box[name][1])) < _BOUND_BIND:
            binding.append(f"{name} at {'upper bound' if hi == box[name][1] else 'search limit'}")
    sens = max_sensitivities(params, band=config.band).values
    ratios = {name: sens[name] / ceiling for name, ceiling in ceilings.items()}
    for name, ratio in ratios.items():
        checks.append(
            _check(f"ceiling {name} ({config.band})", "ceiling", sens[name], ratio <= 1.0,
                   upper=ceilings[name], ratio=ratio)
        )  # fmt: skip
        if ratio >= _CEILING_BIND_RATIO * relaxation:
            binding.append(f"ceiling {name}")
    groups = {"": [{}]}
    if config.robust_search:
        groups[f" over the robust set ({len(members)} members)"] = members
    loop = config.loop_model
    for suffix, plants in groups.items():
        results = [loop_margins(apply_factors(params, f), kp, ki, loop) for f in plants]
        stable = all(m.stable for m in results)
        gm = min(m.gain_db for m in results)
        pm = min(m.phase_deg for m in results)
        checks.append(_check(f"stable{suffix}", "margin", stable, stable))
        checks.append(_check(f"gain margin{suffix}", "margin", gm, gm >= config.min_gm_db,
                             lower=config.min_gm_db))  # fmt: skip
        checks.append(_check(f"phase margin{suffix}", "margin", pm, pm >= config.min_pm_deg,
                             lower=config.min_pm_deg))  # fmt: skip
        if gm - config.min_gm_db < _MARGIN_TOL_DB:
            binding.append(f"gain margin{suffix}")
        if pm - config.min_pm_deg < _MARGIN_TOL_DEG:
            binding.append(f"phase margin{suffix}")
    return checks, tuple(binding), max(ratios.values())


def finish_result(
    problem: Problem,
    u: np.ndarray,
    status: str,
    relaxation: float,
    ceilings: dict[str, float],
    initial: dict[str, Any],
    start_info: dict[str, Any],
    summaries: list[dict[str, Any]],
    started: float,
) -> CodesignResult:
    """Independent evaluation, verification and robustness of the final design."""
    cfg = problem.config
    counters = problem.counters
    profile = problem.profile
    floor = {"min_gm_db": cfg.min_gm_db, "min_pm_deg": cfg.min_pm_deg}
    params, kp, ki = problem.design(u)
    final = evaluate_design(params, kp, ki, profile, cfg.loop_model)
    counters.simulations += 1
    checks, binding, worst_ratio = verify_constraints(
        cfg, params, kp, ki, ceilings, relaxation, problem.candidates
    )
    satisfied = all(c["satisfied"] for c in checks)
    if status == "optimal" and not satisfied:
        status = "failed"
    reports: list[dict[str, Any] | None] = [None, None]
    if cfg.report_samples:
        common = {"loop": cfg.loop_model, **floor, "samples": cfg.report_samples, "seed": cfg.seed}
        reports = [
            robustness_report(params, kp, ki, profile, uncertainty=u_set, **common).to_json()
            for u_set in (cfg.report_set, cfg.robust_set)
        ]
        counters.simulations += 2 * (cfg.report_samples + 1)
    values = [initial[cfg.objective], final[cfg.objective]]
    f_initial, f_final = (math.inf if v is None else float(v) for v in values)
    intersample = None
    if cfg.loop == "deployed" and math.isfinite(f_final):
        trial = simulate_trial(params, kp, ki, profile, loop=cfg.loop_model)
        fine = intersample_metrics(trial)
        difference = abs(fine.iae - trial.metrics.iae) / trial.metrics.iae
        intersample = {"iae_samples": trial.metrics.iae, "iae_intersample": fine.iae,
                       "relative_difference": difference,
                       "flagged": bool(difference > _INTERSAMPLE_LIMIT)}  # fmt: skip
        counters.simulations += 1
    messages = {
        "optimal": "every constraint verified on the final design",
        "infeasible": (
            f"no design within the bounds meets the {cfg.ceilings} ceilings on band "
            f"{cfg.band}: least-violating design, worst ceiling ratio {worst_ratio:.4g}"
        ),
        "stopped": "stopped on request: the best design found so far",
        "failed": "no design found that meets every constraint",
    }
    return CodesignResult(
        status=status,
        params=params,
        kp=kp,
        ki=ki,
        initial=initial,
        final=final,
        objective_initial=f_initial,
        objective_final=f_final,
        improvement=1.0 - f_final / f_initial if 0.0 < f_initial < math.inf else None,
        improvement_over_start=1.0 - f_final / start_info["objective"],
        start=start_info,
        evaluations=counters.simulations,
        margin_evaluations=counters.responses,
        wall_s=time.perf_counter() - started,
        constraints_satisfied=satisfied,
        binding=binding,
        violated=tuple(c["constraint"] for c in checks if not c["satisfied"]),
        checks=checks,
        ceilings={
            "scheme": cfg.ceilings,
            "band": cfg.band,
            "values": ceilings,
            "relaxation": relaxation,
        },
        worst_ceiling_ratio=worst_ratio,
        robustness=reports[0],
        tolerance_robustness=reports[1],
        intersample=intersample,
        starts=summaries,
        config=cfg,
        message=messages[status],
    )
