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
  of :func:`sftb_controller.analysis.margins.margin_grid`, refined by bounded Brent around every
  near-lowest grid minimum (SciPy's algorithm, compiled on the response's modal form); its
  gradient is central differences of the refined minimum (it often sits at a kink, a
  crossing, so Danskin's rule does not apply). The real floor
  is then verified with :func:`sftb_controller.analysis.margins.loop_margins`; if the grid was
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
  :data:`INFEASIBLE_ITERATIONS`). With the default starts the optimum does not hang on the
  last bit: with 1e-9 (relative) of noise on the constraint Jacobians every configuration of
  the tests ends at the same index to 1e-6. Fewer starts may: controller-only, the gains
  have two local optima on the phase-margin floor (IAE 14 476 and 14 692 on the deployed
  loop), and which one two starts reach turns on the last bits of the margins. A final
  iterate a hair outside the constraints is projected back onto them (no simulation needed).
- A start that breaks a ceiling is first moved to meet them (minimise the worst
  ``ln(S_p / ceiling_p)`` over the plant variables); that search also ends when it stalls
  (the worst ratio gains less than :data:`STALL_TOLERANCE` in :data:`STALL_ITERATIONS`
  iterations: on a plateau of the maxima no step lowers it). When no design within the
  bounds meets the ceilings (e.g. Table 5 on the true band), the least-violating plant is
  found first the same way, the index is then minimised with every ceiling relaxed to that
  worst ratio, and the status is ``"infeasible"``.

Robustness. :func:`sftb_optimizer.design.robustness.robustness_report` (seeded Monte Carlo over
the thesis's uncertainty set, and over the tolerances) is reported with every result. With
``robust`` (default: deployed loops with ``period_s >= ROBUST_PERIOD_S``, where FINDINGS
shows the nominal optima are knife-edge; at 1e-4 s +-5 % costs <= 2 deg) the floor is held
on every member of :meth:`UncertaintySet.members` of ``robust_set`` (nominal, axis points,
random corners of the manufacturing tolerances) by exchange: members the current best
design violates join the constraints and the search resumes, until none is violated.

The package: :mod:`.config` (options), :mod:`.problem` (index and constraints),
:mod:`.search` (the searches), :mod:`.result` (verification and the result).
"""

from sftb_optimizer.design.codesign.config import (
    CEILING_SCHEMES,
    DESIGN_VARIABLES,
    FD_STEP,
    METHODS,
    MODES,
    OBJECTIVES,
    RELATIVE_FACTORS,
    ROBUST_PERIOD_S,
    SEARCH_LIMITS,
    TABLE4_BOUNDS,
    TABLE5_CEILINGS,
    CodesignConfig,
)
from sftb_optimizer.design.codesign.problem import (
    margin_clearance,
    sensitivity_ceilings,
    stabilise_gains,
)
from sftb_optimizer.design.codesign.result import CodesignProgress, CodesignResult
from sftb_optimizer.design.codesign.search import optimize_design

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
