"""Co-design of the SFTB: the PI gains alone or with the mechanism, on a loop model (pure).

Problem (thesis Eq. 16-17, with the loop as deployed): minimise a chirp index (IAE by
default; ISE, ITAE, ITSE selectable) of :func:`sftb_optimizer.design.simulate.simulate_batch` over

- ``"controller"``: ``(Kp, Ki)``;
- ``"integrated"``: ``(m1, m2, m3, ks, k12, b1, b2, Kp, Ki)``,

subject to

1. Table 4 bounds (overridable); where Table 4 is open (b1, b2, Kp, Ki above, Ki below at
   0) the search box :data:`SEARCH_LIMITS` closes it, so that every variable can be searched
   on a log scale;
2. per-parameter sensitivity ceilings ``max_w |S_p(jw)| <= ceiling_p`` for the eight
   parameters of Table 5, on band ``"hz"`` (true 1-50 Hz band, default) or ``"thesis"`` (the
   MATLAB grid, in effect DC): ``"relative"`` (default) ceilings are :data:`RELATIVE_FACTORS`
   times the reference (Table 1) design's maxima on the same band, ``"table5"`` the thesis's
   absolute Table 5 ceilings;
3. a stability-margin floor (default GM >= 6 dB, PM >= 45 deg) on the loop model searched
   (default the deployed loop: sampled PI at ``period_s`` with ``delay`` samples); with
   ``robust`` the floor must hold on every member of an uncertainty set.

Numerics.

- Variables are normalised, ``u = (ln x - ln lo) / (ln hi - ln lo)`` in ``[0, 1]``.
- The index's gradient is central differences of step :data:`FD_STEP` in ``ln x``, all
  ``2n`` perturbed designs simulated in ONE :func:`simulate_batch` call. The deployed
  simulation is exact (zero-order hold) and deterministic (fixed noise seed), so these
  differences are smooth (they agree to 1e-5 relative for steps from 1e-2 to 1e-6).
- Margins. GM and PM are discontinuous in the parameters (a resonance poking above
  ``|L| = 1`` creates a crossing), and the peak sensitivity is far too conservative here
  (``Ms <= 1.31``, which implies PM >= 45 deg, costs ~50 % of IAE on the controller-only
  problem). The search uses the continuous surrogate :func:`margin_clearance`: the open-loop
  curve ``L(e^{jwT})`` must stay outside a "horn" that contains the unit-circle arc within
  PM of -1 and the negative real axis beyond ``-10^(-GM/20)``. Its clearance is the
  phase-margin slack [rad] at a gain crossing and at most the gain-margin slack ``g - |L|``
  at a phase crossing; a curve that avoids the horn cannot encircle -1, so the (open-loop
  stable) loop is closed-loop stable. The constraint is the minimum clearance over the grid
  of :func:`sftb_controller.margins.margin_grid`, refined by bounded Brent around every
  near-lowest grid minimum (SciPy's algorithm, compiled on the response's modal form); its
  gradient is central differences of the refined minimum (it often sits at a kink, a
  crossing, so Danskin's rule does not apply). The real floor
  is then verified with :func:`sftb_controller.margins.loop_margins`; if the grid was
  optimistic the local search is repeated with more safety.
- Sensitivity maxima come from :func:`sftb_optimizer.design.sensitivity.max_sensitivities` (the
  figures ``evaluate`` and the verification report) and their gradients by Danskin's rule
  at each maximising frequency (:func:`sftb_optimizer.design.sensitivity.sensitivities_at`);
  they need no simulation.
- Differences: a stencil point that would leave a plant field's plausible range is the
  centre itself (a one-sided difference there).
- Local search: SLSQP (or trust-constr) from ``starts`` points (the given design, then
  scrambled Sobol points of the box moved onto the ceilings by minimising their violation;
  every start's gains are halved until the margin surrogate holds), optionally after a
  global :func:`scipy.optimize.differential_evolution` whose population is simulated in
  one batch per generation. A search also ends when it stalls, joins an optimum an earlier
  one found (the same index, near where that one ended), or stays infeasible
  (:data:`STALL_ITERATIONS`, :data:`JOIN_TOLERANCE`, :data:`JOIN_DISTANCE`,
  :data:`INFEASIBLE_ITERATIONS`). The optima do not hang on the last bit: with 1e-9
  (relative) of noise on the constraint Jacobians every configuration of the tests ends at
  the same index to 1e-6; a final iterate a hair outside the constraints is
  projected back onto them (no simulation needed).
- When no design within the bounds meets the ceilings (e.g. Table 5 on the true band), the
  least-violating plant is found first (minimise the worst ``ln(S_p / ceiling_p)``), the
  index is then minimised with every ceiling relaxed to that worst ratio, and the status is
  ``"infeasible"``.

Robustness. :func:`sftb_optimizer.design.robustness.robustness_report` (seeded Monte Carlo over
the thesis's uncertainty set, and over the tolerances) is reported with every result. With
``robust`` (default: deployed loops with ``period_s >= ROBUST_PERIOD_S``, where FINDINGS
shows the nominal optima are knife-edge; at 1e-4 s +-5 % costs <= 2 deg) the floor is held
on every member of :meth:`UncertaintySet.members` of ``robust_set`` (nominal, axis points,
random corners of the manufacturing tolerances) by exchange: members the current best
design violates join the constraints and the search resumes, until none is violated.
"""

from __future__ import annotations

import cmath
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize
from numba import njit
from scipy.stats import qmc

from sftb_controller.chirp import ChirpProfile, thesis_chirp
from sftb_controller.loops import LOOPS, LoopResponse
from sftb_controller.margins import (
    MIN_GAIN_MARGIN_DB,
    MIN_PHASE_MARGIN_DEG,
    loop_margins,
    margin_grid,
)
from sftb_optimizer.design.evaluate import evaluate_design
from sftb_optimizer.design.robustness import (
    THESIS_UNCERTAINTY,
    TOLERANCES,
    UncertaintySet,
    apply_factors,
    robustness_report,
)
from sftb_optimizer.design.sensitivity import BANDS, max_sensitivities, sensitivities_at
from sftb_optimizer.design.simulate import intersample_metrics, simulate_batch, simulate_trial
from sftb_sim.plant import PLAUSIBLE_RANGES, SENSITIVITY_NAMES, PlantParameters

__all__ = [
    "CEILING_SCHEMES",
    "DESIGN_VARIABLES",
    "FD_STEP",
    "METHODS",
    "MODES",
    "OBJECTIVES",
    "RELATIVE_FACTORS",
    "ROBUST_PERIOD_S",
    "SEARCH_LIMITS",
    "TABLE4_BOUNDS",
    "TABLE5_CEILINGS",
    "CodesignConfig",
    "CodesignProgress",
    "CodesignResult",
    "margin_clearance",
    "optimize_design",
    "sensitivity_ceilings",
    "stabilise_gains",
]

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
_GAINS = ("kp", "ki")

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

_DIVERGED = 1e3  # normalised index of a diverged trial
_FEASIBLE_TOL = 1e-7  # constraint violation still counted as feasible
_NEAR_MINIMA = 0.02  # grid minima of the clearance within this of the lowest are refined
_STENCIL_BRACKET = 1e-3  # relative half-width of a perturbed design's refinement bracket
_CACHE_SIZE = 4096
_VIOLATION_STARTS = 4  # starts of the least-violation search
_RETRIES = 3  # verification retries with ten times the margin safety
_EXCHANGE_ROUNDS = 8
_EXCHANGE_ADD = 3  # members added per exchange round
_MARGIN_TOL_DEG = 0.5  # binding tolerances of the final design
_MARGIN_TOL_DB = 0.1
_CEILING_BIND_RATIO = 0.995
_BOUND_BIND = 1e-3
_INTERSAMPLE_LIMIT = 0.05  # DESIGN.md: flag designs whose inter-sample IAE differs > 5 %


# ==============================================================================================
# Configuration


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
    period_s: float = 1e-4
    delay: int = 1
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
        if not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise ValueError(f"period_s: must be finite and > 0 s (got {self.period_s!r})")
        if isinstance(self.delay, bool) or int(self.delay) != self.delay or self.delay < 0:
            raise ValueError(f"delay: must be an integer >= 0 samples (got {self.delay!r})")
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

    @property
    def sim_delay(self) -> int | None:
        """Delay argument of the simulation (None for the continuous loop)."""
        return None if self.loop == "continuous" else int(self.delay)

    @property
    def margin_delay(self) -> int:
        """Delay argument of the margins (0 for the continuous loop)."""
        return 0 if self.loop == "continuous" else int(self.delay)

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
            "loop": {"model": self.loop, "period_s": self.period_s, "delay": self.margin_delay},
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


def sensitivity_ceilings(
    scheme: str, band: str, reference: PlantParameters | None = None
) -> dict[str, float]:
    """Ceilings of ``max_w |S_p(jw)|`` per parameter of Table 5.

    Parameters
    ----------
    scheme : {"relative", "table5"}
        ``"table5"``: :data:`TABLE5_CEILINGS`; ``"relative"``: :data:`RELATIVE_FACTORS`
        times the maxima of ``reference`` on ``band``.
    band : {"hz", "thesis"}
        Band of the maxima (only used by ``"relative"``).
    reference : PlantParameters, optional
        Reference design (default Table 1).

    Returns
    -------
    dict
        Name -> ceiling, in :data:`sftb_sim.plant.SENSITIVITY_NAMES` order.

    Raises
    ------
    ValueError
        On an unknown scheme, or when a ceiling is not finite and > 0 (a ``"relative"``
        reference without damping, ``b1 = 0``, has ``max |S_b1| = 0``: nothing can meet it).
    """
    if scheme not in CEILING_SCHEMES:
        raise ValueError(f"ceilings: must be one of {', '.join(CEILING_SCHEMES)} (got {scheme!r})")
    if scheme == "table5":
        ceilings = {name: TABLE5_CEILINGS[name] for name in SENSITIVITY_NAMES}
    else:
        values = max_sensitivities(reference or PlantParameters(), band=band).values
        ceilings = {name: RELATIVE_FACTORS[name] * values[name] for name in SENSITIVITY_NAMES}
    for name, ceiling in ceilings.items():
        if not (math.isfinite(ceiling) and ceiling > 0.0):
            raise ValueError(
                f"ceilings: {name}: must be finite and > 0 (got {ceiling!r} from the "
                f"{scheme!r} scheme on band {band!r})"
            )
    return ceilings


def margin_clearance(
    L: np.ndarray, min_gm_db: float = MIN_GAIN_MARGIN_DB, min_pm_deg: float = MIN_PHASE_MARGIN_DEG
) -> np.ndarray:
    """Clearance of open-loop values from the margin floor's forbidden "horn".

    The horn is ``{r >= g : |arg(-L)| <= PM * min(1, (r - g)/(1 - g))}`` with
    ``g = 10^(-GM/20)``, ``r = |L|``: it contains the unit-circle arc within PM of -1 and the
    negative real axis left of ``-g``. The clearance ``max(g - r, |arg(-L)| - alpha(r))`` is
    continuous, positive outside the horn and negative inside; at ``|L| = 1`` it is the
    phase-margin slack [rad]. Inside, it is further multiplied by ``max(1, |L|)`` so that it
    keeps falling deep inside the horn (instead of saturating at ``-PM``). A frequency
    response whose clearance stays positive meets both floors (and, the open loop being
    stable, is closed-loop stable).

    Parameters
    ----------
    L : numpy.ndarray
        Complex open-loop values.
    min_gm_db, min_pm_deg : float
        Floors [dB] (>= 0), [deg] (in [0, 90)).

    Returns
    -------
    numpy.ndarray
        Clearance per value (mixed units: 1 for magnitude, rad for angle).
    """
    g = 10.0 ** (-min_gm_db / 20.0)
    pm = math.radians(min_pm_deg)
    r = np.abs(L)
    off_axis = math.pi - np.abs(np.angle(L))
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha = (
            pm * np.clip((r - g) / (1.0 - g), 0.0, 1.0) if g < 1.0 else np.where(r >= 1.0, pm, 0.0)
        )
    clearance = np.maximum(g - r, off_axis - alpha)
    return np.where(clearance < 0.0, clearance * (1.0 + np.maximum(r - 1.0, 0.0)), clearance)


def _margin_grid(params: PlantParameters, loop: str, period_s: float) -> np.ndarray:
    """:func:`sftb_controller.margins.margin_grid`, quiet about modes too fast to alias.

    A mode with ``|exp(s Ts)|`` below the smallest float (heavily overdamped designs met in
    the search) makes ``open_loop_modes`` take ``log(0)``; its points are dropped anyway.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        return margin_grid(params, loop, period_s)


@njit(cache=True)
def _scalar_clearance(value: complex, g: float, pm: float) -> float:
    """:func:`margin_clearance` of one value, ``g`` the GM floor as a gain, ``pm`` in rad."""
    r = abs(value)
    off_axis = math.pi - abs(cmath.phase(value))
    alpha = pm * min(max((r - g) / (1.0 - g), 0.0), 1.0) if g < 1.0 else (pm if r >= 1.0 else 0.0)
    clearance = max(g - r, off_axis - alpha)
    return clearance * (1.0 + max(r - 1.0, 0.0)) if clearance < 0.0 else clearance


@njit(cache=True)
def _modal_clearance(w, poles, weights, period_s, delay, g, pm):
    """Clearance at ``w`` [rad/s] of ``L`` in :attr:`LoopResponse.modal_form`
    (``period_s`` 0: continuous)."""
    x = cmath.exp(1j * w * period_s) if period_s > 0.0 else 1j * w
    total = 0j
    for k in range(poles.shape[0]):
        total += weights[k] / (x - poles[k])
    if delay:
        total = total / x**delay
    return _scalar_clearance(total, g, pm)


@njit(cache=True)
def _modal_refine(poles, weights, period_s, delay, g, pm, lo, hi, xatol):
    """Minimum clearance over ``[lo, hi]`` and where: SciPy's bounded Brent
    (``minimize_scalar(method="bounded")``, transcribed), then the two ends."""
    sqrt_eps = math.sqrt(2.2e-16)
    golden_mean = 0.5 * (3.0 - math.sqrt(5.0))
    a, b = lo, hi
    fulc = a + golden_mean * (b - a)
    nfc, xf = fulc, fulc
    rat = e = 0.0
    fx = _modal_clearance(xf, poles, weights, period_s, delay, g, pm)
    num = 1
    ffulc = fnfc = fx
    xm = 0.5 * (a + b)
    tol1 = sqrt_eps * abs(xf) + xatol / 3.0
    tol2 = 2.0 * tol1
    while abs(xf - xm) > (tol2 - 0.5 * (b - a)):
        golden = True
        if abs(e) > tol1:  # parabolic fit
            golden = False
            r = (xf - nfc) * (fx - ffulc)
            q = (xf - fulc) * (fx - fnfc)
            p = (xf - fulc) * q - (xf - nfc) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            r = e
            e = rat
            if abs(p) < abs(0.5 * q * r) and p > q * (a - xf) and p < q * (b - xf):
                rat = (p + 0.0) / q
                x = xf + rat
                if (x - a) < tol2 or (b - x) < tol2:
                    rat = tol1 * (1.0 if xm - xf >= 0.0 else -1.0)
            else:
                golden = True
        if golden:
            e = (a - xf) if xf >= xm else (b - xf)
            rat = golden_mean * e
        step = max(abs(rat), tol1)
        x = xf + (step if rat >= 0.0 else -step)
        fu = _modal_clearance(x, poles, weights, period_s, delay, g, pm)
        num += 1
        if fu <= fx:
            if x >= xf:
                a = xf
            else:
                b = xf
            fulc, ffulc = nfc, fnfc
            nfc, fnfc = xf, fx
            xf, fx = x, fu
        else:
            if x < xf:
                a = x
            else:
                b = x
            if fu <= fnfc or nfc == xf:
                fulc, ffulc = nfc, fnfc
                nfc, fnfc = x, fu
            elif fu <= ffulc or fulc in (xf, nfc):
                fulc, ffulc = x, fu
        xm = 0.5 * (a + b)
        tol1 = sqrt_eps * abs(xf) + xatol / 3.0
        tol2 = 2.0 * tol1
        if num >= 500:
            break
    best, where = fx, xf
    for end in (lo, hi):
        value = _modal_clearance(end, poles, weights, period_s, delay, g, pm)
        if value < best or (value == best and end < where):
            best, where = value, end
    return best, where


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


class _StopRequestedError(Exception):
    """``should_stop`` returned True."""


# ==============================================================================================
# The problem on normalised variables


@dataclass
class _Counters:
    simulations: int = 0
    responses: int = 0


@dataclass
class _Point:
    """Cached figures of one normalised point."""

    objective: float | None = None
    gradient: np.ndarray | None = None
    constraints: np.ndarray | None = None
    jacobian: np.ndarray | None = None
    margin_at: list | None = None  # per member (lo, hi, argmin): where its minimum is [rad/s]
    ceiling_at: np.ndarray | None = None  # frequency [rad/s] of each maximum


class _Problem:
    """Index and constraints of one co-design problem as functions of ``u`` in [0, 1]^n."""

    def __init__(
        self,
        config: CodesignConfig,
        base: PlantParameters,
        profile: ChirpProfile,
        ceilings: dict[str, float],
        counters: _Counters,
    ) -> None:
        self.config = config
        self.base = base
        self.profile = profile
        self.ceilings = ceilings
        self.counters = counters
        #: Uncertainty members the floor must finally hold on, and those the search holds
        #: it on now (grown by :func:`_exchange`); factors of the plant parameters.
        self.candidates: list[dict[str, float]] = (
            config.robust_set.members(config.robust_samples, config.seed)
            if config.robust_search
            else [{}]
        )
        self.members: list[dict[str, float]] = [{}]
        self.names = config.variables
        box = config.search_box()
        self.lo = np.array([box[n][0] for n in self.names])
        self.hi = np.array([box[n][1] for n in self.names])
        self.log_lo = np.log(self.lo)
        self.log_span = np.log(self.hi) - self.log_lo
        self.plant_index = [i for i, n in enumerate(self.names) if n not in _GAINS]
        # Where the plant fields leave their plausible ranges (the stencil must stay inside).
        ranges = np.array([PLAUSIBLE_RANGES.get(n, (0.0, math.inf)) for n in self.names])
        with np.errstate(divide="ignore"):
            self.u_range = (np.log(ranges.T) - self.log_lo) / self.log_span
        self.margin_safety = MARGIN_SAFETY
        self.scale = 1.0
        self._cache: dict[bytes, _Point] = {}
        self._designs: dict[bytes, tuple[PlantParameters, float, float]] = {}
        self._sensitivities: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    # ---------------------------------------------------------------------------- mapping
    @property
    def size(self) -> int:
        return len(self.names)

    def to_u(self, params: PlantParameters, kp: float, ki: float) -> np.ndarray:
        """Normalised coordinates of a design, clipped into the box."""
        values = {**params.as_dict(), "kp": kp, "ki": ki}
        x = np.log([max(float(values[n]), 1e-300) for n in self.names])
        return np.clip((x - self.log_lo) / self.log_span, 0.0, 1.0)

    def values(self, u: np.ndarray) -> dict[str, float]:
        """Design-variable values at ``u``."""
        u = np.asarray(u, dtype=float)
        x = np.exp(self.log_lo + u * self.log_span)
        inside = (u >= 0.0) & (u <= 1.0)  # within the box to the last bit (not the stencil)
        x[inside] = np.clip(x[inside], self.lo[inside], self.hi[inside])
        return dict(zip(self.names, map(float, x), strict=True))

    def design(self, u: np.ndarray) -> tuple[PlantParameters, float, float]:
        """Plant and gains at ``u`` (cached)."""
        key = np.asarray(u, dtype=float).tobytes()
        design = self._designs.get(key)
        if design is None:
            values = self.values(u)
            kp = values.pop("kp", None)
            ki = values.pop("ki", None)
            if len(self._designs) > _CACHE_SIZE:
                self._designs.clear()
            design = self._designs[key] = (self.base.replace(**values), kp, ki)
        return design

    def _stencil(
        self, u: np.ndarray, indices: Sequence[int]
    ) -> tuple[list[np.ndarray], np.ndarray]:
        """``u +- h e_i`` for each index (h = FD_STEP in ln x), minus then plus, and the width
        of each pair (``2 h``; ``h`` where a side would leave the plausible range and is
        ``u`` itself, a one-sided difference)."""
        points = []
        widths = np.empty(len(indices))
        for n, i in enumerate(indices):
            h = FD_STEP / self.log_span[i]
            width = 2.0 * h
            for sign in (-1.0, 1.0):
                v = np.array(u, dtype=float)
                v[i] += sign * h
                if not self.u_range[0, i] <= v[i] <= self.u_range[1, i]:
                    v[i], width = u[i], h
                points.append(v)
            widths[n] = width
        return points, widths

    def _point(self, u: np.ndarray) -> _Point:
        key = np.asarray(u, dtype=float).tobytes()
        point = self._cache.get(key)
        if point is None:
            if len(self._cache) > _CACHE_SIZE:
                self._cache.clear()
            point = self._cache[key] = _Point()
        return point

    # ---------------------------------------------------------------------------- index
    def simulate(self, points: Sequence[np.ndarray]) -> np.ndarray:
        """Raw index of each point, one batch (inf where the trial diverged)."""
        designs = [self.design(u) for u in points]
        batch = simulate_batch(
            [d[0] for d in designs],
            np.array([d[1] for d in designs]),
            np.array([d[2] for d in designs]),
            self.profile,
            loop=self.config.loop,
            period_s=self.config.period_s,
            delay=self.config.sim_delay,
        )
        self.counters.simulations += len(designs)
        return getattr(batch, self.config.objective)

    def normalised(self, raw: np.ndarray) -> np.ndarray:
        """Raw indices divided by the reference value (``_DIVERGED`` where diverged)."""
        return np.where(np.isfinite(raw), raw / self.scale, _DIVERGED)

    def objectives(self, points: Sequence[np.ndarray]) -> np.ndarray:
        """:meth:`objective` of many points, the uncached ones simulated in one batch."""
        cells = [self._point(u) for u in points]
        todo = [k for k, cell in enumerate(cells) if cell.objective is None]
        if todo:
            values = self.normalised(self.simulate([points[k] for k in todo]))
            for k, value in zip(todo, values, strict=True):
                cells[k].objective = float(value)
        return np.array([cell.objective for cell in cells])

    def objective(self, u: np.ndarray) -> float:
        """Index at ``u`` divided by the reference value (``_DIVERGED`` when diverged)."""
        point = self._point(u)
        if point.objective is None:
            point.objective = float(self.normalised(self.simulate([u]))[0])
        return point.objective

    def gradient(self, u: np.ndarray) -> np.ndarray:
        """Central-difference gradient of :meth:`objective`, one batch for all points."""
        point = self._point(u)
        if point.gradient is None:
            stencil, widths = self._stencil(u, range(self.size))
            centre = [] if point.objective is not None else [np.asarray(u, dtype=float)]
            values = self.normalised(self.simulate(centre + stencil))
            if centre:
                point.objective = float(values[0])
            f0 = point.objective
            pairs = values[len(centre) :].reshape(self.size, 2)
            grad = np.zeros(self.size)
            h = FD_STEP / self.log_span
            for i, (minus, plus) in enumerate(pairs):
                ok_m, ok_p = minus < _DIVERGED, plus < _DIVERGED
                if ok_m and ok_p:
                    grad[i] = (plus - minus) / widths[i]
                elif ok_p and f0 < _DIVERGED:
                    grad[i] = (plus - f0) / h[i]
                elif ok_m and f0 < _DIVERGED:
                    grad[i] = (f0 - minus) / h[i]
            point.gradient = grad
        return point.gradient

    # ---------------------------------------------------------------------------- constraints
    def _response(self, params: PlantParameters, kp: float, ki: float) -> LoopResponse:
        cfg = self.config
        self.counters.responses += 1
        return LoopResponse(params, kp, ki, cfg.loop, cfg.period_s, cfg.margin_delay)

    def _refine(self, response: LoopResponse, lo: float, hi: float) -> tuple[float, float]:
        """Minimum clearance of ``response`` over ``[lo, hi]`` rad/s (bounded Brent), and where.

        The minimum often sits at a kink (a gain or phase crossing), so the gradient of the
        refined minimum is taken by differences of refined minima, never by Danskin.
        Compiled on the response's modal form when it has one.
        """
        cfg = self.config
        g = 10.0 ** (-cfg.min_gm_db / 20.0)
        pm = math.radians(cfg.min_pm_deg)
        modal = response.modal_form
        if modal is not None:
            period = response.period_s if response.loop == "deployed" else 0.0
            delay = response.delay if response.loop == "deployed" else 0
            return _modal_refine(*modal, period, delay, g, pm, lo, hi, 1e-10 * hi)

        def clearance(w: float) -> float:
            return _scalar_clearance(complex(response(w)), g, pm)

        best = scipy.optimize.minimize_scalar(
            clearance, bounds=(lo, hi), method="bounded", options={"xatol": 1e-10 * hi}
        )
        return min((float(best.fun), float(best.x)), (clearance(lo), lo), (clearance(hi), hi))

    def _candidates(
        self, params: PlantParameters, kp: float, ki: float
    ) -> tuple[LoopResponse, list[tuple[float, float, float]]]:
        """The loop's response and its grid local minima of the clearance.

        Returns ``(value, lo, hi)`` per local minimum of the clearance on the margin grid,
        ``[lo, hi]`` the grid interval around it [rad/s].
        """
        cfg = self.config
        grid = _margin_grid(params, cfg.loop, cfg.period_s)
        response = self._response(params, kp, ki)
        values = margin_clearance(response(grid), cfg.min_gm_db, cfg.min_pm_deg)
        padded = np.concatenate([[np.inf], values, [np.inf]])
        minima = np.flatnonzero((values <= padded[:-2]) & (values <= padded[2:]))
        last = grid.size - 1
        return response, [
            (float(values[k]), float(grid[max(k - 1, 0)]), float(grid[min(k + 1, last)]))
            for k in minima
        ]

    def member_margin(
        self, params: PlantParameters, kp: float, ki: float
    ) -> tuple[float, float, float, float]:
        """Refined minimum clearance of one plant: value, grid bracket and argmin [rad/s].

        Every grid local minimum within ``_NEAR_MINIMA`` of the lowest is refined.
        """
        response, candidates = self._candidates(params, kp, ki)
        lowest = min(c[0] for c in candidates)
        worst = (math.inf, 0.0, 0.0, 0.0)
        for value, lo, hi in candidates:
            if value <= lowest + _NEAR_MINIMA:
                refined, omega = self._refine(response, lo, hi)
                if refined < worst[0]:
                    worst = (refined, lo, hi, omega)
        return worst

    def ceiling_values(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``ln(ceiling / S)`` per ceiling at ``u``, and the frequency of each maximum.

        Cached by the plant variables (the gains do not enter the sensitivities).
        """
        key = np.asarray(u, dtype=float)[self.plant_index].tobytes()
        cached = self._sensitivities.get(key)
        if cached is None:
            names = list(self.ceilings)
            result = max_sensitivities(self.design(u)[0], band=self.config.band, names=names)
            slack = np.array([math.log(self.ceilings[n] / result.values[n]) for n in names])
            at = np.array([result.argmax_omega_rad_s[n] for n in names])
            if len(self._sensitivities) > _CACHE_SIZE:
                self._sensitivities.clear()
            cached = self._sensitivities[key] = (slack, at)
        return cached

    def clear(self) -> None:
        """Forget cached figures (after a change of ceilings or safety)."""
        self._cache.clear()
        self._sensitivities.clear()

    @property
    def searches_ceilings(self) -> bool:
        """The ceilings depend on the variables (integrated mode)."""
        return bool(self.plant_index)

    def constraints(self, u: np.ndarray) -> np.ndarray:
        """Constraint values, feasible when all >= 0.

        The margin clearance of each member (the design itself unless robust), then
        ``ln(ceiling/S)`` per ceiling (integrated mode).
        """
        point = self._point(u)
        if point.constraints is None:
            params, kp, ki = self.design(u)
            found = [self.member_margin(apply_factors(params, f), kp, ki) for f in self.members]
            point.margin_at = [m[1:] for m in found]
            parts = [np.array([m[0] for m in found]) - self.margin_safety]
            if self.searches_ceilings:
                slack, point.ceiling_at = self.ceiling_values(u)
                parts.append(slack - CEILING_SAFETY)
            point.constraints = np.concatenate(parts)
        return point.constraints

    def ceiling_jacobian(self, u: np.ndarray, at: np.ndarray) -> np.ndarray:
        """Danskin Jacobian of ``ln(ceiling/S)`` with respect to ``u`` (plant variables)."""
        names = list(self.ceilings)
        jac = np.zeros((len(names), self.size))
        stencil, widths = self._stencil(u, self.plant_index)
        values = [-np.log(np.abs(sensitivities_at(self.design(v)[0], at, names))) for v in stencil]
        for n, i in enumerate(self.plant_index):
            jac[:, i] = (values[2 * n + 1] - values[2 * n]) / widths[n]
        return jac

    def jacobian(self, u: np.ndarray) -> np.ndarray:
        """Jacobian of :meth:`constraints`.

        Margin rows: central differences of each member's refined minimum within a bracket
        around the centre's minimiser (which moves, and often sits at a kink, so Danskin
        does not apply). Ceiling rows: Danskin at each maximising frequency.
        """
        point = self._point(u)
        if point.jacobian is None:
            self.constraints(u)
            points, widths = self._stencil(u, range(self.size))
            stencil = [self.design(v) for v in points]
            rows = np.zeros((len(self.members), self.size))
            for j, (lo, hi, omega) in enumerate(point.margin_at):
                lo = max(lo, omega * (1.0 - _STENCIL_BRACKET))
                hi = min(hi, omega * (1.0 + _STENCIL_BRACKET))
                values = [
                    self._refine(self._response(apply_factors(p, self.members[j]), kp, ki),
                                 lo, hi)[0]
                    for p, kp, ki in stencil
                ]  # fmt: skip
                rows[j] = (np.array(values[1::2]) - np.array(values[0::2])) / widths
            parts = [rows]
            if self.searches_ceilings:
                parts.append(self.ceiling_jacobian(u, point.ceiling_at))
            point.jacobian = np.vstack(parts)
        return point.jacobian

    def violation(self, u: np.ndarray) -> float:
        """Largest normalised constraint violation at ``u`` (0 when feasible)."""
        return float(max(0.0, -float(np.min(self.constraints(u)))))

    def feasible(self, u: np.ndarray) -> bool:
        """All search constraints hold at ``u`` (to a small tolerance)."""
        return self.violation(u) <= _FEASIBLE_TOL


def stabilise_gains(
    params: PlantParameters,
    kp: float,
    ki: float,
    *,
    loop: str = "deployed",
    period_s: float = 1e-4,
    delay: int = 1,
    min_gm_db: float = MIN_GAIN_MARGIN_DB,
    min_pm_deg: float = MIN_PHASE_MARGIN_DEG,
    members: Sequence[Mapping[str, float]] = ({},),
    safety: float = MARGIN_SAFETY,
    max_halvings: int = 60,
) -> tuple[float, float, int]:
    """Halve both gains until the margin surrogate holds (on every member).

    Parameters
    ----------
    params : PlantParameters
        Plant.
    kp, ki : float
        Gains to start from [V/Pa], [V/(Pa*s)].
    loop, period_s, delay
        Loop model.
    min_gm_db, min_pm_deg : float
        Margin floor.
    members : sequence of dict
        Multiplicative parameter factors of the plants that must all meet the floor.
    safety : float
        Required clearance (see :func:`margin_clearance`).
    max_halvings : int
        Give up after this many halvings.

    Returns
    -------
    kp, ki, halvings
        The scaled gains and how many halvings were needed.

    Raises
    ------
    ValueError
        If the floor still fails after ``max_halvings``.
    """
    delay = 0 if loop == "continuous" else delay
    for halvings in range(max_halvings + 1):
        scale = 0.5**halvings
        worst = math.inf
        for factors in members:
            plant = apply_factors(params, dict(factors))
            grid = _margin_grid(plant, loop, period_s)
            L = LoopResponse(plant, kp * scale, ki * scale, loop, period_s, delay)(grid)
            worst = min(worst, float(np.min(margin_clearance(L, min_gm_db, min_pm_deg))))
            if worst < safety:
                break
        if worst >= safety:
            return kp * scale, ki * scale, halvings
    raise ValueError(
        f"kp, ki: the margin floor (GM >= {min_gm_db} dB, PM >= {min_pm_deg} deg) still fails "
        f"after {max_halvings} halvings of the gains"
    )


# ==============================================================================================
# Searches


class _Run:
    """State shared by the stages of one :func:`optimize_design` call."""

    def __init__(
        self,
        problem: _Problem,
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
        if f < self.best_f and f < _DIVERGED and self.problem.feasible(u):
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
        recent = history[-STALL_ITERATIONS - 1 :]
        if (
            len(recent) > STALL_ITERATIONS
            and max(recent) < _DIVERGED
            and min(recent[1:]) >= recent[0] * (1.0 - STALL_TOLERANCE)
        ):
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
    if problem.feasible(x) and f < _DIVERGED:
        run.optima.append((f, np.array(x, dtype=float)))
    return {
        "stage": stage,
        "objective": f * problem.scale if f < _DIVERGED else math.inf,
        "feasible": problem.feasible(x),
        "iterations": int(getattr(res, "nit", iterations)),
        "success": bool(res.success),
        "message": outcome or str(res.message),
        "design": problem.values(x),
    }


def _project(problem: _Problem, u: np.ndarray) -> np.ndarray:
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
    ``stop_at`` the search ends as soon as ``t <= stop_at``. Returns the smallest ``t``
    reached and the full ``u`` (gains unchanged) that reaches it.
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

    def callback(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        if stop_at is not None and worst(lift(intermediate_result.x)) <= stop_at:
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
            out[k] = values[k] if violation <= _FEASIBLE_TOL else 10.0 + 100.0 * violation
            out[k] += _DIVERGED if values[k] >= _DIVERGED else 0.0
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
# Verification


def _check(constraint: str, kind: str, value: Any, satisfied: bool, **limits: Any) -> dict:
    return {"constraint": constraint, "kind": kind, "value": value, **limits,
            "satisfied": bool(satisfied)}  # fmt: skip


def _checks(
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
    :func:`~sftb_controller.margins.loop_margins` (and over the robust members if the search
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
    loop = (config.loop, config.period_s, config.margin_delay)
    groups = {"": [{}]}
    if config.robust_search:
        groups[f" over the robust set ({len(members)} members)"] = members
    for suffix, plants in groups.items():
        results = [loop_margins(apply_factors(params, f), kp, ki, *loop) for f in plants]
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


# ==============================================================================================
# Entry point


def _stabilised(problem: _Problem, u: np.ndarray) -> np.ndarray | None:
    """``u`` with its gains halved until the margin surrogate holds (None if never)."""
    cfg = problem.config
    plant, kp, ki = problem.design(u)
    try:
        kp, ki, _ = stabilise_gains(
            plant, kp, ki, loop=cfg.loop, period_s=cfg.period_s, delay=cfg.margin_delay,
            min_gm_db=cfg.min_gm_db, min_pm_deg=cfg.min_pm_deg, members=problem.members,
        )  # fmt: skip
    except ValueError:
        return None
    v = np.array(u, dtype=float)
    gains = [problem.names.index(name) for name in _GAINS]
    v[gains] = problem.to_u(plant, kp, ki)[gains]
    return v


def _ceilings_met(problem: _Problem, u: np.ndarray) -> bool:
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

    Holding the floor on all :attr:`_Problem.candidates` at every step is ~40 margin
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
        checks = _checks(cfg, plant, kp, ki, ceilings, run.relaxation, problem.candidates)[0]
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
    counters = _Counters()
    loop_args = {"loop": cfg.loop, "period_s": cfg.period_s, "delay": cfg.margin_delay}
    ceilings = sensitivity_ceilings(cfg.ceilings, cfg.band, cfg.reference)
    problem = _Problem(cfg, params, profile, ceilings, counters)

    initial = evaluate_design(params, kp, ki, profile, **loop_args)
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
    return _finish(
        problem, u_final, status, run.relaxation, ceilings, initial, start_info, summaries, started
    )


def _finish(
    problem: _Problem,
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
    loop_args = {"loop": cfg.loop, "period_s": cfg.period_s, "delay": cfg.margin_delay}
    floor = {"min_gm_db": cfg.min_gm_db, "min_pm_deg": cfg.min_pm_deg}
    params, kp, ki = problem.design(u)
    final = evaluate_design(params, kp, ki, profile, **loop_args)
    counters.simulations += 1
    checks, binding, worst_ratio = _checks(cfg, params, kp, ki, ceilings, relaxation,
                                           problem.candidates)  # fmt: skip
    satisfied = all(c["satisfied"] for c in checks)
    if status == "optimal" and not satisfied:
        status = "failed"
    reports: list[dict[str, Any] | None] = [None, None]
    if cfg.report_samples:
        common = {**loop_args, **floor, "samples": cfg.report_samples, "seed": cfg.seed}
        reports = [
            robustness_report(params, kp, ki, profile, uncertainty=u_set, **common).to_json()
            for u_set in (cfg.report_set, cfg.robust_set)
        ]
        counters.simulations += 2 * (cfg.report_samples + 1)
    values = [initial[cfg.objective], final[cfg.objective]]
    f_initial, f_final = (math.inf if v is None else float(v) for v in values)
    intersample = None
    if cfg.loop == "deployed" and math.isfinite(f_final):
        trial = simulate_trial(params, kp, ki, profile, loop="deployed", period_s=cfg.period_s,
                               delay=cfg.sim_delay)  # fmt: skip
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
