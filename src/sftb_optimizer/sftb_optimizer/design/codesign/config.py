"""Options of the co-design (:class:`CodesignConfig`), its choices, bounds and tolerances."""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sftb_controller.analysis.loops import LOOPS, LoopModel, check_timing
from sftb_controller.analysis.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG
from sftb_optimizer.design.robustness import THESIS_UNCERTAINTY, TOLERANCES, UncertaintySet
from sftb_optimizer.design.sensitivity import BANDS
from sftb_sim.contracts import DEFAULT_DELAY, DEFAULT_PERIOD_S
from sftb_sim.plant import PlantParameters

#: Co-design problems.
MODES: tuple[str, ...] = ("controller", "integrated")
#: Indices that can be minimised (fields of
#: :class:`~sftb_optimizer.design.simulate.BatchSimulation`).
OBJECTIVES: tuple[str, ...] = ("iae", "ise", "itae", "itse")
#: Sensitivity ceiling schemes.
CEILING_SCHEMES: tuple[str, ...] = ("relative", "table5")
#: Local solvers.
METHODS: tuple[str, ...] = ("slsqp", "trust-constr")

#: Design variables of each mode (units: kg, N/m, N*s/m, V/Pa, V/(Pa*s)).
DESIGN_VARIABLES: dict[str, tuple[str, ...]] = {
    "controller": ("kp", "ki"),
    "integrated": ("m1", "m2", "m3", "ks", "k12", "b1", "b2", "kp", "ki"),
}

#: Thesis Table 4: (lower, upper) per design variable; ``inf`` is no bound, Kp's lower bound
#: is MATLAB's ``eps``.
TABLE4_BOUNDS: dict[str, tuple[float, float]] = {
    "m1": (0.1, 10.0),
    "m2": (0.1, 10.0),
    "m3": (0.1, 10.0),
    "ks": (70.0, 42e3),
    "k12": (100.0, 1300e3),
    "b1": (100.0, math.inf),
    "b2": (1000.0, math.inf),
    "kp": (float(np.finfo(float).eps), math.inf),
    "ki": (0.0, math.inf),
}

#: Finite search box that closes Table 4 where it is open (log-scaled search needs finite,
#: positive bounds). Gains [V/Pa], [V/(Pa*s)]: the thesis's nominal 1.4e-6, 3.3e-5 are
#: unstable on the deployed loop, the optima lie near 1e-8..1e-7 and 1e-6..1e-4.
SEARCH_LIMITS: dict[str, tuple[float, float]] = {
    "b1": (100.0, 1e5),
    "b2": (1000.0, 1e6),
    "kp": (1e-11, 1e-4),
    "ki": (1e-10, 1e-2),
}

#: Thesis Table 5: absolute ceilings of ``max_w |S_p(jw)|``.
TABLE5_CEILINGS: dict[str, float] = {
    "ks": 1.0,
    "k0": 1.0,
    "k12": 1.0,
    "kc": 1.0,
    "b1": 0.0025,
    "b2": 0.0025,
    "bt": 5e-5,
    "kt": 5e-5,
}

#: ``"relative"`` ceilings: factor times the reference design's maximum on the same band
#: (thesis p. 33: most uncertain parameters held at their nominal sensitivity, springs at
#: twice it).
RELATIVE_FACTORS: dict[str, float] = {
    "ks": 2.0,
    "k0": 2.0,
    "k12": 2.0,
    "kc": 2.0,
    "b1": 1.0,
    "b2": 1.0,
    "kt": 1.0,
    "bt": 1.0,
}

#: Central-difference step in ``ln x`` (0.01 %).
FD_STEP: float = 1e-4
#: Required clearance of the margin surrogate in the search [rad] (~6e-4 deg of PM).
MARGIN_SAFETY: float = 1e-5
#: Required ``ln(ceiling / S)`` in the search.
CEILING_SAFETY: float = 1e-6
#: A local search ends when a (nearly) feasible iterate's index is within this fraction
#: above an optimum an earlier search ended at (at 1e-4 s most starts reach the same one).
JOIN_TOLERANCE: float = 1e-3
#: ... and within this distance (largest normalised coordinate difference) of where it ended:
#: a start on its way to a different, better optimum may pass through the same index level.
JOIN_DISTANCE: float = 0.05
#: A local search is abandoned after this many consecutive iterations whose constraint
#: violation exceeds :data:`ABANDON_VIOLATION`.
INFEASIBLE_ITERATIONS: int = 20
ABANDON_VIOLATION: float = 1e-2
#: A local search ends when :data:`STALL_ITERATIONS` consecutive iterates, all within
#: :data:`STALL_VIOLATION` of the constraints, improve the index by less than
#: :data:`STALL_TOLERANCE` (relative) on the one before them. (SLSQP's own test, on the
#: change over one step, either stops in the flat valleys of the mass variables or polishes
#: the last 1e-5 for dozens of iterations.)
STALL_ITERATIONS: int = 8
STALL_TOLERANCE: float = 1e-5
STALL_VIOLATION: float = 1e-4
#: Deployed loops at or above this period [s] use the robust search by default.
ROBUST_PERIOD_S: float = 5e-4


@dataclass(frozen=True)
class CodesignConfig:
    """Options of :func:`optimize_design`.

    Parameters
    ----------
    mode : {"controller", "integrated"}
        Design variables (:data:`DESIGN_VARIABLES`).
    objective : {"iae", "ise", "itae", "itse"}
        Index of the chirp trial to minimise.
    ceilings : {"relative", "table5"}
        Sensitivity ceiling scheme (see the module docstring).
    band : {"hz", "thesis"}
        Band of the sensitivity maxima.
    loop : {"deployed", "continuous"}
        Loop model of the index and of the margins.
    period_s : float
        Controller period [s] (continuous loop: the noise hold).
    delay : int
        Command delay [samples] (deployed loop).
    min_gm_db, min_pm_deg : float
        Margin floor: gain margin [dB] in [0, 40), phase margin [deg] in [0, 90).
    bounds : Mapping[str, tuple[float, float]]
        Overrides of :data:`TABLE4_BOUNDS` per design variable (``inf`` for none); the
        search box is their intersection with :data:`SEARCH_LIMITS`.
    starts : int
        Number of local searches (the given design first).
    global_search : bool
        Run differential evolution before the local searches.
    robust : bool or None
        Hold the margin floor over ``robust_set`` in the search; None: only on deployed
        loops with ``period_s >= ROBUST_PERIOD_S``.
    robust_set : UncertaintySet
        Set of the robust search (default manufacturing tolerances).
    robust_samples : int
        Random corners of ``robust_set`` besides the nominal and axis points.
    report_set : UncertaintySet
        Set of the Monte Carlo robustness report (default the thesis's).
    report_samples : int
        Monte Carlo samples of the report (0: no report).
    seed : int
        Seed of the start points, the global search and the robustness samples.
    method : {"slsqp", "trust-constr"}
        Local solver.
    max_iterations : int
        Iteration limit of each local search.
    global_generations : int
        Generation limit of the global search.
    reference : PlantParameters or None
        Design whose maxima scale the ``"relative"`` ceilings (None: Table 1).

    Raises
    ------
    ValueError
        On an unknown choice or an out-of-range number.
    """

    mode: str = "integrated"
    objective: str = "iae"
    ceilings: str = "relative"
    band: str = "hz"
    loop: str = "deployed"
    period_s: float = DEFAULT_PERIOD_S
    delay: int = DEFAULT_DELAY
    min_gm_db: float = MIN_GAIN_MARGIN_DB
    min_pm_deg: float = MIN_PHASE_MARGIN_DEG
    bounds: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    starts: int = 8
    global_search: bool = False
    robust: bool | None = None
    robust_set: UncertaintySet = TOLERANCES
    robust_samples: int = 8
    report_set: UncertaintySet = THESIS_UNCERTAINTY
    report_samples: int = 64
    seed: int = 0
    method: str = "slsqp"
    max_iterations: int = 100
    global_generations: int = 30
    reference: PlantParameters | None = None

    def __post_init__(self) -> None:
        choices = {
            "mode": MODES,
            "objective": OBJECTIVES,
            "ceilings": CEILING_SCHEMES,
            "band": BANDS,
            "loop": LOOPS,
            "method": METHODS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"{name}: must be one of {', '.join(allowed)} (got {getattr(self, name)!r})"
                )
        check_timing(self.period_s, self.delay)
        if not 0.0 <= self.min_gm_db < 40.0:
            raise ValueError(f"min_gm_db: must be in [0, 40) dB (got {self.min_gm_db!r})")
        if not 0.0 <= self.min_pm_deg < 90.0:
            raise ValueError(f"min_pm_deg: must be in [0, 90) deg (got {self.min_pm_deg!r})")
        for name in ("starts", "robust_samples", "report_samples", "max_iterations"):
            value = getattr(self, name)
            low = 1 if name in ("starts", "max_iterations") else 0
            if isinstance(value, bool) or int(value) != value or value < low:
                raise ValueError(f"{name}: must be an integer >= {low} (got {value!r})")
        if int(self.global_generations) != self.global_generations or self.global_generations < 1:
            raise ValueError(
                f"global_generations: must be an integer >= 1 (got {self.global_generations!r})"
            )
        unknown = sorted(set(self.bounds) - set(TABLE4_BOUNDS))
        if unknown:
            raise ValueError(
                f"bounds: {', '.join(unknown)}: not a design variable "
                f"(allowed: {', '.join(TABLE4_BOUNDS)})"
            )
        self.search_box()  # validates the merged bounds

    @classmethod
    def from_goal(
        cls,
        goal: Any,
        *,
        period_s: float,
        delay: int,
        min_gm_db: float,
        min_pm_deg: float,
    ) -> CodesignConfig:
        """The options of an ``sftb_msgs/Optimize`` goal (duck-typed), on the deployed loop.

        Empty strings, ``starts`` 0 and ``robust`` False take the dataclass's defaults
        (``robust`` False: None, robust on slow loops only); ``mode`` is taken as given.

        Parameters
        ----------
        goal
            Anything with the goal's ``mode``, ``objective``, ``ceilings``, ``band``,
            ``starts``, ``global_search`` and ``robust``.
        period_s : float
            The loop's controller period [s].
        delay : int
            The loop's command delay [samples].
        min_gm_db, min_pm_deg : float
            Margin floor [dB], [deg] (the goal's, raised to the controller's own).

        Returns
        -------
        CodesignConfig
            The validated options.

        Raises
        ------
        ValueError
            On an unknown choice or an out-of-range number.
        """
        chosen = {
            "objective": str(goal.objective),
            "ceilings": str(goal.ceilings),
            "band": str(goal.band),
            "starts": int(goal.starts),
            "robust": True if goal.robust else None,
        }
        return cls(
            mode=str(goal.mode),
            loop="deployed",
            period_s=period_s,
            delay=delay,
            min_gm_db=min_gm_db,
            min_pm_deg=min_pm_deg,
            global_search=bool(goal.global_search),
            **{name: value for name, value in chosen.items() if value},
        )

    @property
    def robust_search(self) -> bool:
        """Whether the search holds the floor over ``robust_set`` (``robust`` resolved)."""
        if self.robust is not None:
            return bool(self.robust)
        return self.loop == "deployed" and self.period_s >= ROBUST_PERIOD_S

    @property
    def variables(self) -> tuple[str, ...]:
        """Design variables of the mode."""
        return DESIGN_VARIABLES[self.mode]

    @functools.cached_property
    def loop_model(self) -> LoopModel:
        """The loop the designs are simulated and analysed on (``delay`` counts on the
        deployed loop only: the continuous loop has none)."""
        delay = None if self.loop == "continuous" else int(self.delay)
        return LoopModel(self.loop, self.period_s, delay)

    def table4(self) -> dict[str, tuple[float, float]]:
        """Table 4 bounds with the overrides applied, per design variable of the mode."""
        merged = {
            **TABLE4_BOUNDS,
            **{k: (float(v[0]), float(v[1])) for k, v in self.bounds.items()},
        }
        return {name: merged[name] for name in self.variables}

    def search_box(self) -> dict[str, tuple[float, float]]:
        """Finite, positive search bounds: :meth:`table4` intersected with :data:`SEARCH_LIMITS`.

        Raises
        ------
        ValueError
            If a variable's box is empty or not finite and positive.
        """
        box = {}
        for name, (lo, hi) in self.table4().items():
            limit_lo, limit_hi = SEARCH_LIMITS.get(name, (lo, hi))
            lo, hi = max(lo, limit_lo), min(hi, limit_hi)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi):
                raise ValueError(
                    f"bounds: {name}: the search box must be finite with 0 < lower < upper "
                    f"(got {lo!r}, {hi!r})"
                )
            box[name] = (lo, hi)
        return box

    def to_json(self) -> dict[str, Any]:
        """The configuration as a JSON-ready dict (bounds with ``None`` for infinity)."""

        def plain(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {
            "mode": self.mode,
            "variables": list(self.variables),
            "objective": self.objective,
            "ceiling_scheme": self.ceilings,
            "band": self.band,
            "loop": self.loop_model.description,
            "margin_floor": {"min_gm_db": self.min_gm_db, "min_pm_deg": self.min_pm_deg},
            "bounds_table4": {k: [plain(lo), plain(hi)] for k, (lo, hi) in self.table4().items()},
            "search_box": {k: list(v) for k, v in self.search_box().items()},
            "starts": self.starts,
            "global_search": self.global_search,
            "robust": self.robust_search,
            "robust_set": self.robust_set.to_json(),
            "robust_samples": self.robust_samples,
            "report_set": self.report_set.to_json(),
            "report_samples": self.report_samples,
            "seed": self.seed,
            "method": self.method,
            "max_iterations": self.max_iterations,
            "fd_step_ln": FD_STEP,
            "margin_surrogate": "horn clearance of L(e^jwT), verified with loop_margins",
        }
