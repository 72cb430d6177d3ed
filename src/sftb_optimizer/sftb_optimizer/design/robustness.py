"""Robustness of an SFTB design over a parameter uncertainty set (pure).

The thesis (Sec. 3, the reasoning behind Table 5) states how well each parameter is known:
spring rates to +-5 %, dampers within a factor of 20, the sample's ``kt`` and ``bt`` within a
factor of 1000; the masses are "well known" (taken here as +-2 %). :class:`UncertaintySet`
holds these spreads; :func:`robustness_report` draws a seeded Monte Carlo sample of plants
from it and reports, for one design (plant + PI gains) on one loop, the distribution of the
chirp indices, the worst gain and phase margins and the fraction of unstable plants.

FINDINGS ("The loop as deployed"): at controller periods >= 5e-4 s the best designs are
knife-edge (+-1 % on m2 costs 11 deg of phase margin), at 1e-4 s +-5 % costs <= 2 deg.
Margins therefore have to be checked over the set, not only the IAE.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sftb_controller.analysis.loops import DEPLOYED_LOOP, LoopModel
from sftb_controller.analysis.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG, loop_margins
from sftb_controller.chirp import ChirpProfile
from sftb_optimizer.design.simulate import simulate_batch
from sftb_sim.plant import PlantParameters
from sftb_sim.validation import finite_or_none

__all__ = [
    "GROUPS",
    "INDEX_NAMES",
    "PERCENTILES",
    "THESIS_UNCERTAINTY",
    "TOLERANCES",
    "RobustnessReport",
    "UncertaintySet",
    "apply_factors",
    "robustness_report",
]

#: Parameters of each uncertainty group.
GROUPS: dict[str, tuple[str, ...]] = {
    "masses": ("m1", "m2", "m3"),
    "springs": ("k0", "k12", "ks", "kc"),
    "dampers": ("b1", "b2"),
    "sample": ("kt", "bt"),
}
#: Groups whose spread is a relative half-width (uniform); the others are factors
#: (log-uniform in ``[1/f, f]``).
_RELATIVE_GROUPS = ("masses", "springs")

#: Indices reported by :func:`robustness_report`.
INDEX_NAMES: tuple[str, ...] = ("iae", "ise", "itae", "itse")
#: Percentiles [%] reported for each index.
PERCENTILES: tuple[float, ...] = (50.0, 90.0, 95.0)


@dataclass(frozen=True)
class UncertaintySet:
    """Spreads of the plant parameters around a design.

    Parameters
    ----------
    masses : float
        Relative half-width of m1, m2, m3: ``m (1 + U(-a, a))``, ``0 <= a < 1``.
    springs : float
        Relative half-width of k0, k12, ks, kc, ``0 <= a < 1``.
    dampers : float
        Factor of b1, b2: ``b f**U(-1, 1)`` (log-uniform in ``[b/f, b f]``), ``f >= 1``.
    sample : float
        Factor of the sample's kt, bt, log-uniform as for the dampers, ``f >= 1``.

    Raises
    ------
    ValueError
        If a spread is out of its range.
    """

    masses: float = 0.02
    springs: float = 0.05
    dampers: float = 20.0
    sample: float = 1000.0

    def __post_init__(self) -> None:
        for group in GROUPS:
            value = getattr(self, group)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{group}: must be a real number (got {value!r})")
            if group in _RELATIVE_GROUPS:
                if not 0.0 <= value < 1.0:
                    raise ValueError(
                        f"{group}: relative half-width must be in [0, 1) (got {value})"
                    )
            elif not (math.isfinite(value) and value >= 1.0):
                raise ValueError(f"{group}: factor must be finite and >= 1 (got {value})")

    def uncertain(self) -> tuple[str, ...]:
        """Names of the parameters with a non-zero spread, in :data:`GROUPS` order."""
        return tuple(
            name
            for group, names in GROUPS.items()
            if getattr(self, group) != (0.0 if group in _RELATIVE_GROUPS else 1.0)
            for name in names
        )

    def factors(self, unit: np.ndarray) -> list[dict[str, float]]:
        """Map points of the unit cube ``[-1, 1]^k`` to multiplicative parameter factors.

        Parameters
        ----------
        unit : numpy.ndarray
            Shape (n, k), ``k = len(self.uncertain())``: -1 and 1 are the set's extremes.

        Returns
        -------
        list of dict
            One ``{name: factor}`` per row.
        """
        names = self.uncertain()
        unit = np.atleast_2d(np.asarray(unit, dtype=float))
        spread = {name: getattr(self, g) for g, group in GROUPS.items() for name in group}
        out = []
        for row in unit:
            factors = {}
            for name, value in zip(names, row, strict=True):
                group = next(g for g, members in GROUPS.items() if name in members)
                if group in _RELATIVE_GROUPS:
                    factors[name] = 1.0 + spread[name] * float(value)
                else:
                    factors[name] = float(spread[name] ** value)
            out.append(factors)
        return out

    def draw(self, count: int, seed: int) -> list[dict[str, float]]:
        """Seeded Monte Carlo factors: uniform (masses, springs) / log-uniform (factors).

        Parameters
        ----------
        count : int
            Number of samples.
        seed : int
            Seed of ``numpy.random.default_rng``.

        Returns
        -------
        list of dict
            ``count`` dicts ``{name: factor}``.
        """
        rng = np.random.default_rng(seed)
        return self.factors(rng.uniform(-1.0, 1.0, size=(count, len(self.uncertain()))))

    def members(self, samples: int, seed: int) -> list[dict[str, float]]:
        """Fixed members for holding a constraint over the set during a search.

        The nominal point, every parameter alone at -1, -1/2, 1/2 and 1 of its spread (the
        worst case of an aliased resonance need not be at an extreme), and ``samples``
        seeded random corners (every parameter at one of its extremes).

        Parameters
        ----------
        samples : int
            Number of random corners.
        seed : int
            Seed of the corners.

        Returns
        -------
        list of dict
            ``{name: factor}`` per member, the nominal ``{}`` first.
        """
        k = len(self.uncertain())
        rows = [np.zeros(k)]
        for i in range(k):
            for level in (-1.0, -0.5, 0.5, 1.0):
                row = np.zeros(k)
                row[i] = level
                rows.append(row)
        rng = np.random.default_rng(seed)
        rows.extend(rng.choice([-1.0, 1.0], size=(samples, k)))
        return [{}, *self.factors(np.array(rows[1:]))] if k else [{}]

    def to_json(self) -> dict[str, Any]:
        """Spreads and how each is applied."""
        return {
            **asdict(self),
            "groups": {g: list(n) for g, n in GROUPS.items()},
            "distribution": {
                g: "uniform relative half-width" if g in _RELATIVE_GROUPS else "log-uniform factor"
                for g in GROUPS
            },
        }


#: The thesis's uncertainty (springs +-5 %, dampers x20, sample x1000; masses +-2 %).
THESIS_UNCERTAINTY = UncertaintySet()
#: Manufacturing tolerances only (masses +-2 %, springs +-5 %; dampers and sample as
#: designed): the set over which the robust co-design holds the margin floor. Over the
#: thesis's full set no useful design can: b1/20 destabilises even the controller-only
#: optimum of the nominal plant.
TOLERANCES = UncertaintySet(dampers=1.0, sample=1.0)


def apply_factors(params: PlantParameters, factors: dict[str, float]) -> PlantParameters:
    """Return ``params`` with each named parameter multiplied by its factor."""
    if not factors:
        return params
    return params.replace(**{name: getattr(params, name) * f for name, f in factors.items()})


@dataclass(frozen=True)
class RobustnessReport:
    """Monte Carlo robustness of one design.

    Attributes
    ----------
    uncertainty : UncertaintySet
        The set sampled.
    samples, seed : int
        Sample count and seed.
    loop : dict
        ``{"model", "period_s", "delay"}``.
    floor : dict
        ``{"min_gm_db", "min_pm_deg"}`` the margins are compared with.
    nominal : dict
        Indices of the design itself (None when it diverges).
    indices : dict
        Per index: ``worst`` and ``p50``/``p90``/``p95`` over all samples (None when a
        diverged sample makes it infinite).
    unstable_fraction : float
        Fraction of samples whose closed loop is unstable (poles).
    gm_worst_db, pm_worst_deg : float or None
        Worst margins over the stable samples (None if none is stable or no crossing).
    floor_held_fraction : float
        Fraction of samples that are stable and meet both margin floors.
    """

    uncertainty: UncertaintySet
    samples: int
    seed: int
    loop: dict[str, Any]
    floor: dict[str, float]
    nominal: dict[str, float | None]
    indices: dict[str, dict[str, float | None]]
    unstable_fraction: float
    gm_worst_db: float | None
    pm_worst_deg: float | None
    floor_held_fraction: float

    def to_json(self) -> dict[str, Any]:
        """Return a JSON-ready dict (infinite values as None)."""
        return {
            "uncertainty": self.uncertainty.to_json(),
            "samples": self.samples,
            "seed": self.seed,
            "loop": dict(self.loop),
            "floor": dict(self.floor),
            "nominal": dict(self.nominal),
            "indices": {k: dict(v) for k, v in self.indices.items()},
            "unstable_fraction": self.unstable_fraction,
            "gm_worst_db": self.gm_worst_db,
            "pm_worst_deg": self.pm_worst_deg,
            "floor_held_fraction": self.floor_held_fraction,
        }


def robustness_report(
    params: PlantParameters,
    kp: float,
    ki: float,
    profile: ChirpProfile,
    loop: LoopModel = DEPLOYED_LOOP,
    *,
    uncertainty: UncertaintySet = THESIS_UNCERTAINTY,
    samples: int = 64,
    seed: int = 0,
    min_gm_db: float = MIN_GAIN_MARGIN_DB,
    min_pm_deg: float = MIN_PHASE_MARGIN_DEG,
) -> RobustnessReport:
    """Seeded Monte Carlo of a design over an uncertainty set.

    Parameters
    ----------
    params : PlantParameters
        The design's plant (the centre of the set).
    kp, ki : float
        PI gains [V/Pa], [V/(Pa*s)].
    profile : ChirpProfile
        The chirp trial.
    loop : LoopModel
        The loop, its period and delay, as in
        :func:`sftb_optimizer.design.simulate.simulate_trial`.
    uncertainty : UncertaintySet
        Spreads to sample.
    samples : int
        Number of Monte Carlo plants (>= 1), simulated in one batch.
    seed : int
        Seed of the draw (the same seed gives the same plants).
    min_gm_db, min_pm_deg : float
        Margin floor [dB], [deg] for ``floor_held_fraction``.

    Returns
    -------
    RobustnessReport
        Index distribution, worst margins, unstable and floor-held fractions.

    Raises
    ------
    ValueError
        If ``samples < 1``.
    """
    if isinstance(samples, bool) or int(samples) != samples or samples < 1:
        raise ValueError(f"samples: must be an integer >= 1 (got {samples!r})")
    plants = [apply_factors(params, f) for f in uncertainty.draw(int(samples), seed)]
    batch = simulate_batch([params, *plants], kp, ki, profile, loop=loop)
    margins = [loop_margins(p, kp, ki, loop) for p in plants]
    stable = np.array([m.stable for m in margins])
    gm = np.array([m.gain_db for m in margins])
    pm = np.array([m.phase_deg for m in margins])
    held = stable & (gm >= min_gm_db) & (pm >= min_pm_deg)
    indices = {}
    for name in INDEX_NAMES:
        values = getattr(batch, name)[1:]
        stats: dict[str, float | None] = {"worst": finite_or_none(float(np.max(values)))}
        for q in PERCENTILES:
            stats[f"p{q:g}"] = finite_or_none(
                float(np.percentile(values, q, method="inverted_cdf"))
            )
        indices[name] = stats
    return RobustnessReport(
        uncertainty=uncertainty,
        samples=int(samples),
        seed=int(seed),
        loop=loop.description,
        floor={"min_gm_db": float(min_gm_db), "min_pm_deg": float(min_pm_deg)},
        nominal={name: finite_or_none(float(getattr(batch, name)[0])) for name in INDEX_NAMES},
        indices=indices,
        unstable_fraction=float(np.mean(~stable)),
        gm_worst_db=finite_or_none(float(np.min(gm[stable]))) if stable.any() else None,
        pm_worst_deg=finite_or_none(float(np.min(pm[stable]))) if stable.any() else None,
        floor_held_fraction=float(np.mean(held)),
    )
