"""Stability margins of the continuous and the deployed PI loop, from the frequency response.

The open loop L comes from :class:`sftb_controller.analysis.loops.LoopResponse` (state-space form,
no
transfer-function polynomials). It is sampled on a dense grid, and every crossing found there is
refined with Brent's method:

- grid: ``MARGIN_GRID_POINTS`` log-spaced points from ``1e-3 * sensor_pole`` up to the Nyquist
  frequency ``pi/Ts`` (deployed) or to ``10 x`` the fastest plant mode (continuous), plus
  ``MODE_POINTS`` points clustered (tan spacing, +-50 half-bandwidths) around each open-loop mode
  as the loop sees it (aliased for the deployed loop), so that lightly damped modes (10.59 kHz,
  zeta 3.5e-4) are resolved;
- gain crossings: ``|L| = 1``; phase margin ``PM = 180 deg - |arg L|`` in [0, 180] deg, the
  angle between L and -1 on the unit circle, i.e. the phase change (lag or lead) that makes
  the crossing touch -1. A crossing at positive phase is far from -1, not a negative margin:
  with ``ki`` small the PI is nearly pure P and the sensor's high-pass lifts ``|L|`` through 1
  at a fraction of a hertz with ``arg L`` near +30 deg (PM ~150 deg), where the wrapped
  ``180 + arg L`` would read ~-150 deg and, taken as the worst case, hide the crossover's real
  margin. This is the distance the co-design's margin surrogate keeps, and the crossing
  python-control's ``stability_margins`` reports (smallest ``|PM|``);
- phase crossings: ``Im L = 0`` with ``Re L < 0`` (and the Nyquist point z = -1, where L is
  real); gain margin ``GM = -20 log10 |L|`` [dB], negative when ``|L| > 1`` there.

Conventions: the reported ``gain_db`` is the smallest (most negative) GM over all phase
crossings and ``phase_deg`` the smallest PM over all gain crossings, i.e. the worst case; every
crossing is also listed. Without any crossing the margin is ``math.inf`` (``None`` in
``to_json``). No margin carries the stability verdict (a PM is never negative): stability
comes from the closed-loop poles
(:func:`sftb_controller.analysis.loops.closed_loop_poles`), never from the margins; the pole the
sensor's
zero cancels (exactly 0 or 1) is reported as ``cancelled_modes`` and not counted.
The peak sensitivity ``Ms = max_w |1/(1 + L)|`` is refined around the grid maximum; it is only
meaningful for a stable loop. ``Ms <= 2`` guarantees ``GM >= 6 dB`` and ``PM >= 29 deg``.
"""

from __future__ import annotations

import cmath
import functools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sftb_controller.analysis.loops import (
    DEPLOYED_LOOP,
    LoopModel,
    LoopResponse,
    closed_loop_poles,
    lowest_frequency_rad_s,
    open_loop_modes,
)
from sftb_sim.plant import Plant

MIN_GAIN_MARGIN_DB = 6.0
"""The gain-margin floor [dB] of the deployed loop: the controller refuses gains below it, the
optimizer designs and pushes nothing below it, the CLIs default to it."""

MIN_PHASE_MARGIN_DEG = 45.0
"""The phase-margin floor [deg], with the same role as :data:`MIN_GAIN_MARGIN_DB`."""

MARGIN_GRID_POINTS = 4000
"""Log-spaced base points of the margin grid."""

MODE_POINTS = 401
"""Extra grid points clustered around each open-loop mode."""

_MODE_SPAN = 50.0  # half-bandwidths on each side of a mode
_MODE_OFFSETS = np.tan(np.linspace(-1.0, 1.0, MODE_POINTS) * math.atan(_MODE_SPAN))
_MODE_OFFSETS.flags.writeable = False
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class Margins:
    """Stability margins and closed-loop stability of one loop.

    Attributes
    ----------
    loop
        ``"continuous"`` or ``"deployed"``.
    period_s, delay
        Controller period [s] and command delay [samples] (None for the continuous loop).
    gain_db
        Worst gain margin [dB] over all phase crossings; ``math.inf`` if L never crosses the
        negative real axis.
    phase_deg
        Worst phase margin [deg] over all gain crossings, the smallest angle in [0, 180] between
        L and -1 there; ``math.inf`` if ``|L|`` never crosses 1.
    phase_crossover_hz
        Frequency [Hz] of the phase crossing that sets ``gain_db`` (None without one).
    gain_crossover_hz
        Frequency [Hz] of the gain crossing that sets ``phase_deg`` (None without one).
    gain_margins_db, phase_crossings_hz
        Every phase crossing, ascending in frequency, and its gain margin.
    phase_margins_deg, gain_crossings_hz
        Every gain crossing, ascending in frequency, and its phase margin.
    stable
        Closed-loop stability from the poles, the cancelled mode excluded.
    spectral_radius
        Largest |z| of the non-cancelled closed-loop poles (deployed; None for continuous).
    max_real_part_rad_s
        Largest real part [rad/s] of the non-cancelled poles (continuous; None for deployed).
    cancelled_modes
        Closed-loop poles cancelled by the sensor's zero (1 with integral action, else 0).
    peak_sensitivity
        ``Ms = max_w |1/(1 + L)|`` over the grid, refined.
    peak_sensitivity_hz
        Frequency [Hz] of ``Ms``.
    """

    loop: str
    period_s: float | None
    delay: int | None
    gain_db: float
    phase_deg: float
    phase_crossover_hz: float | None
    gain_crossover_hz: float | None
    gain_margins_db: tuple[float, ...]
    phase_crossings_hz: tuple[float, ...]
    phase_margins_deg: tuple[float, ...]
    gain_crossings_hz: tuple[float, ...]
    stable: bool
    spectral_radius: float | None
    max_real_part_rad_s: float | None
    cancelled_modes: int
    peak_sensitivity: float
    peak_sensitivity_hz: float

    def to_json(self) -> dict[str, Any]:
        """Return a JSON-ready dict; infinite margins become None, tuples become lists."""
        out: dict[str, Any] = {}
        for key, value in asdict(self).items():
            if isinstance(value, tuple):
                out[key] = list(value)
            elif isinstance(value, float) and math.isinf(value):
                out[key] = None
            else:
                out[key] = value
        return out


def margin_grid(
    p: Plant, loop: LoopModel = DEPLOYED_LOOP, points: int = MARGIN_GRID_POINTS
) -> np.ndarray:
    """Angular-frequency grid [rad/s] on which the margins are searched.

    Parameters
    ----------
    p
        Plant parameters.
    loop
        The loop model and period (deployed: the grid ends at pi/Ts).
    points
        Log-spaced base points.

    Returns
    -------
    numpy.ndarray
        Sorted, unique frequencies in ``(0, w_max]``.
    """
    centres, half_widths = open_loop_modes(p, loop)
    top = (
        math.pi / loop.period_s
        if loop.kind == "deployed"
        else 10.0 * float(np.max(np.hypot(centres, half_widths)))
    )
    bottom = lowest_frequency_rad_s(p)
    parts = [_base_grid(bottom, top, points)]
    for centre, width in zip(centres, half_widths, strict=True):
        if centre > 0.0:
            parts.append(centre + max(width, 1e-9 * centre) * _MODE_OFFSETS)
    grid = np.unique(np.concatenate(parts))
    return grid[(grid >= bottom) & (grid <= top)]


@functools.lru_cache(maxsize=16)
def _base_grid(bottom: float, top: float, points: int) -> np.ndarray:
    """The grid's log-spaced part, read-only: a search asks for the same one per plant, and
    it costs a third of the grid."""
    grid = np.geomspace(bottom, top, points)
    grid.flags.writeable = False
    return grid


def _refine(function: Callable[[float], float], a: float, b: float) -> float:
    """Root of ``function`` in the bracket [a, b] (Brent), to ~1e-12 relative."""
    import scipy.optimize  # here, not at the top: clients import this module for its floors

    return scipy.optimize.brentq(function, a, b, xtol=1e-12 * b, rtol=1e-14, maxiter=200)


def loop_margins(
    p: Plant,
    kp: float,
    ki: float,
    loop: LoopModel = DEPLOYED_LOOP,
) -> Margins:
    """Gain and phase margins, peak sensitivity and closed-loop stability of a PI loop.

    Parameters
    ----------
    p
        Plant parameters, or a chain channel's :class:`sftb_sim.chain.ChainModel` (deployed
        loop only).
    kp, ki
        PI gains [V/Pa], [V/(Pa*s)].
    loop
        The deployed loop (sampled PI, hold, the model's delay) or the continuous one (thesis).

    Returns
    -------
    Margins
        See the module docstring for the conventions.
    """
    response = LoopResponse(p, kp, ki, loop)
    poles = closed_loop_poles(p, kp, ki, loop)
    grid = margin_grid(p, loop)
    L = response(grid)

    def log_gain(w: float) -> float:
        return math.log(abs(complex(response(w))))

    def imag(w: float) -> float:
        return complex(response(w)).imag

    gain_crossings = []
    above = np.abs(L) > 1.0
    for i in np.flatnonzero(above[:-1] != above[1:]):
        w = _refine(log_gain, grid[i], grid[i + 1])
        gain_crossings.append((w, 180.0 - abs(math.degrees(cmath.phase(complex(response(w)))))))
    # Phase crossings: Im L changes sign on the negative real axis. At the Nyquist frequency of
    # the deployed loop (z = -1) L is real: a crossing there if Re L < 0.
    scan = L[:-1] if loop.kind == "deployed" else L
    negative = np.signbit(scan.imag)
    phase_crossings = []
    for i in np.flatnonzero(negative[:-1] != negative[1:]):
        if scan[i].real >= 0.0 and scan[i + 1].real >= 0.0:
            continue
        w = _refine(imag, grid[i], grid[i + 1])
        value = complex(response(w))
        if value.real < 0.0:
            phase_crossings.append((w, -20.0 * math.log10(abs(value))))
    if loop.kind == "deployed" and L[-1].real < 0.0:
        phase_crossings.append((grid[-1], -20.0 * math.log10(abs(L[-1]))))
    sensitivity = np.abs(1.0 / (1.0 + L))
    peak = int(np.argmax(sensitivity))
    lo, hi = grid[max(peak - 1, 0)], grid[min(peak + 1, len(grid) - 1)]
    import scipy.optimize  # (see _refine)

    best = scipy.optimize.minimize_scalar(
        lambda w: -abs(1.0 / (1.0 + complex(response(w)))),
        bounds=(lo, hi),
        method="bounded",
        options={"xatol": 1e-10 * hi},
    )
    if -best.fun > sensitivity[peak]:
        ms, ms_w = float(-best.fun), float(best.x)
    else:
        ms, ms_w = float(sensitivity[peak]), float(grid[peak])
    gm_w, gm = min(phase_crossings, key=lambda c: c[1], default=(None, math.inf))
    pm_w, pm = min(gain_crossings, key=lambda c: c[1], default=(None, math.inf))
    return Margins(
        loop=loop.kind,
        period_s=poles.period_s,
        delay=poles.delay,
        gain_db=float(gm),
        phase_deg=float(pm),
        phase_crossover_hz=None if gm_w is None else gm_w / _TWO_PI,
        gain_crossover_hz=None if pm_w is None else pm_w / _TWO_PI,
        gain_margins_db=tuple(float(c[1]) for c in phase_crossings),
        phase_crossings_hz=tuple(c[0] / _TWO_PI for c in phase_crossings),
        phase_margins_deg=tuple(float(c[1]) for c in gain_crossings),
        gain_crossings_hz=tuple(c[0] / _TWO_PI for c in gain_crossings),
        stable=poles.stable,
        spectral_radius=poles.spectral_radius,
        max_real_part_rad_s=poles.max_real_part_rad_s,
        cancelled_modes=poles.cancelled_modes,
        peak_sensitivity=ms,
        peak_sensitivity_hz=ms_w / _TWO_PI,
    )
