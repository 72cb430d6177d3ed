"""The co-design problem on normalised variables: index, constraints and their gradients,
the margin surrogate (:func:`margin_clearance`) and the sensitivity ceilings (pure)."""

from __future__ import annotations

import cmath
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.optimize
from numba import njit

from sftb_controller.analysis.loops import DEPLOYED_LOOP, LoopModel, LoopResponse
from sftb_controller.analysis.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG, margin_grid
from sftb_controller.chirp import ChirpProfile
from sftb_optimizer.design.codesign.config import (
    CEILING_SAFETY,
    CEILING_SCHEMES,
    FD_STEP,
    MARGIN_SAFETY,
    RELATIVE_FACTORS,
    TABLE5_CEILINGS,
    CodesignConfig,
)
from sftb_optimizer.design.robustness import apply_factors
from sftb_optimizer.design.sensitivity import max_sensitivities, sensitivities_at
from sftb_optimizer.design.simulate import simulate_batch
from sftb_sim.plant import PLAUSIBLE_RANGES, SENSITIVITY_NAMES, PlantParameters

DIVERGED = 1e3  # normalised index of a diverged trial
FEASIBLE_TOL = 1e-7  # constraint violation still counted as feasible
_NEAR_MINIMA = 0.02  # grid minima of the clearance within this of the lowest are refined
_STENCIL_BRACKET = 1e-3  # relative half-width of a perturbed design's refinement bracket
_CACHE_SIZE = 4096
GAINS = ("kp", "ki")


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


def _margin_grid(params: PlantParameters, loop: LoopModel) -> np.ndarray:
    """:func:`sftb_controller.analysis.margins.margin_grid`, quiet about modes too fast to alias.

    A mode with ``|exp(s Ts)|`` below the smallest float (heavily overdamped designs met in
    the search) makes ``open_loop_modes`` take ``log(0)``; its points are dropped anyway.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        return margin_grid(params, loop)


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
    (``period_s`` 0: continuous, no delay). In real arithmetic: the complex division and
    power took two thirds of a margin grid's time."""
    if period_s > 0.0:
        xr, xi = math.cos(w * period_s), math.sin(w * period_s)
    else:
        xr, xi = 0.0, w
    tr = ti = 0.0
    for k in range(poles.shape[0]):
        dr, di = xr - poles[k].real, xi - poles[k].imag
        inverse = 1.0 / (dr * dr + di * di)
        wr, wi = weights[k].real, weights[k].imag
        tr += (wr * dr + wi * di) * inverse
        ti += (wi * dr - wr * di) * inverse
    total = complex(tr, ti)
    for _ in range(delay):  # x^-1 = conj(x) on the unit circle
        total *= complex(xr, -xi)
    return _scalar_clearance(total, g, pm)


@njit(cache=True)
def _modal_grid_clearance(grid, poles, weights, period_s, delay, g, pm):
    """:func:`_modal_clearance` at every point of ``grid`` [rad/s]."""
    out = np.empty(grid.shape[0])
    for q in range(grid.shape[0]):
        out[q] = _modal_clearance(grid[q], poles, weights, period_s, delay, g, pm)
    return out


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
# The problem on normalised variables


@dataclass
class Counters:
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


class Problem:
    """Index and constraints of one co-design problem as functions of ``u`` in [0, 1]^n."""

    def __init__(
        self,
        config: CodesignConfig,
        base: PlantParameters,
        profile: ChirpProfile,
        ceilings: dict[str, float],
        counters: Counters,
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
        self.plant_index = [i for i, n in enumerate(self.names) if n not in GAINS]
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
            loop=self.config.loop_model,
        )
        self.counters.simulations += len(designs)
        return getattr(batch, self.config.objective)

    def normalised(self, raw: np.ndarray) -> np.ndarray:
        """Raw indices divided by the reference value (``DIVERGED`` where diverged)."""
        return np.where(np.isfinite(raw), raw / self.scale, DIVERGED)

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
        """Index at ``u`` divided by the reference value (``DIVERGED`` when diverged)."""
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
                ok_m, ok_p = minus < DIVERGED, plus < DIVERGED
                if ok_m and ok_p:
                    grad[i] = (plus - minus) / widths[i]
                elif ok_p and f0 < DIVERGED:
                    grad[i] = (plus - f0) / h[i]
                elif ok_m and f0 < DIVERGED:
                    grad[i] = (f0 - minus) / h[i]
            point.gradient = grad
        return point.gradient

    # ---------------------------------------------------------------------------- constraints
    def _response(self, params: PlantParameters, kp: float, ki: float) -> LoopResponse:
        cfg = self.config
        self.counters.responses += 1
        return LoopResponse(params, kp, ki, cfg.loop_model)

    @property
    def _floor(self) -> tuple[float, float]:
        """The margin floor as :func:`_scalar_clearance` takes it: GM as a gain, PM [rad]."""
        return 10.0 ** (-self.config.min_gm_db / 20.0), math.radians(self.config.min_pm_deg)

    @staticmethod
    def _modal(response: LoopResponse) -> tuple | None:
        """``(poles, weights, period_s, delay)`` of the compiled clearance (None: no modal
        form; period 0: continuous)."""
        if response.modal_form is None:
            return None
        if response.loop == "deployed":
            return (*response.modal_form, response.period_s, response.delay)
        return (*response.modal_form, 0.0, 0)

    def _refine(self, response: LoopResponse, lo: float, hi: float) -> tuple[float, float]:
        """Minimum clearance of ``response`` over ``[lo, hi]`` rad/s (bounded Brent), and where.

        The minimum often sits at a kink (a gain or phase crossing), so the gradient of the
        refined minimum is taken by differences of refined minima, never by Danskin.
        Compiled on the response's modal form when it has one.
        """
        g, pm = self._floor
        modal = self._modal(response)
        if modal is not None:
            return _modal_refine(*modal, g, pm, lo, hi, 1e-10 * hi)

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
        grid = _margin_grid(params, cfg.loop_model)
        response = self._response(params, kp, ki)
        modal = self._modal(response)
        if modal is not None:
            values = _modal_grid_clearance(grid, *modal, *self._floor)
        else:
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
        values = -np.log(np.abs(sensitivities_at([self.design(v)[0] for v in stencil], at, names)))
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
        return self.violation(u) <= FEASIBLE_TOL


def stabilise_gains(
    params: PlantParameters,
    kp: float,
    ki: float,
    loop: LoopModel = DEPLOYED_LOOP,
    *,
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
    loop : LoopModel
        The loop, its period and delay.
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
    for halvings in range(max_halvings + 1):
        scale = 0.5**halvings
        worst = math.inf
        for factors in members:
            plant = apply_factors(params, dict(factors))
            grid = _margin_grid(plant, loop)
            L = LoopResponse(plant, kp * scale, ki * scale, loop)(grid)
            worst = min(worst, float(np.min(margin_clearance(L, min_gm_db, min_pm_deg))))
            if worst < safety:
                break
        if worst >= safety:
            return kp * scale, ki * scale, halvings
    raise ValueError(
        f"kp, ki: the margin floor (GM >= {min_gm_db} dB, PM >= {min_pm_deg} deg) still fails "
        f"after {max_halvings} halvings of the gains"
    )
