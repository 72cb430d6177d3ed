"""Loop views of a design, as a controls engineer reads them (pure; PNG files).

One function, :func:`write_loop_views`, draws them for ``sftb-codesign evaluate --plot``,
every optimization run of ``sftb-optimizer`` and the demo, each design beside the others
(the start design next to the final one):

- Bode of the open loop ``L`` (``L(e^{jwTs})`` of the deployed loop, ``L(jw)`` of the
  continuous one) with the gain crossover, GM and PM marked;
- Nyquist of ``L`` with the critical point -1, the unit circle and the ``1/Ms`` circle;
- ``|S| = |1/(1 + L)|`` and ``|T| = |L/(1 + L)|`` with their peaks Ms and Mt;
- the closed-loop step response from the reference to the sensed pressure, with the rise
  time (10-90 % of the final value), the settling time (last exit from a 2 % band of it) and
  the overshoot (above it, in % of it), the definitions of MATLAB's and python-control's
  ``stepinfo``.

The frequency response is :class:`sftb_controller.analysis.loops.LoopResponse` on the margin grid
(:func:`sftb_controller.analysis.margins.margin_grid`) and the margins, crossovers, Ms and stability
are :func:`sftb_controller.analysis.margins.loop_margins`: nothing here is a second analysis. The
step response is the closed loop of :mod:`sftb_controller.analysis.loops` stepped exactly (a
constant
input over each stride), its final value ``T(0) = L(0)/(1 + L(0))`` (the sensor's zero
cancels the integrator, so ``T(0) < 1``: the capacitive load cell does not see DC).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from matplotlib.figure import Figure

from sftb_controller.analysis.loops import (
    DEPLOYED_LOOP,
    LoopModel,
    LoopResponse,
    closed_loop_continuous,
    closed_loop_deployed,
)
from sftb_controller.analysis.margins import Margins, loop_margins, margin_grid
from sftb_optimizer.views.plots import PlotError, _save
from sftb_sim.plant import PlantParameters, discretize_zoh
from sftb_sim.validation import finite_or_none

__all__ = [
    "SETTLING_BAND",
    "STEP_POINTS",
    "LoopDesign",
    "LoopView",
    "StepFigures",
    "bode_figure",
    "codesign_designs",
    "loop_view",
    "nyquist_figure",
    "sensitivity_figure",
    "step_figure",
    "step_figures",
    "views_table",
    "write_loop_views",
]

SETTLING_BAND = 0.02
"""Settling band, a fraction of the final value (MATLAB's and python-control's default)."""

RISE_LIMITS = (0.1, 0.9)
"""Rise time from the first time at 10 % of the final value to the first at 90 %."""

STEP_POINTS = 20000
"""Most samples of a step response; longer horizons are stepped with a stride."""

HORIZON_TIME_CONSTANTS = 8.0
"""The step response lasts this many time constants of the slowest closed-loop pole."""

_MIN_STEP_SAMPLES = 400
_MAX_HORIZON_SAMPLES = 2_000_000
_COLOURS = ("tab:orange", "tab:blue", "tab:green", "tab:red", "tab:purple")


@dataclass(frozen=True)
class LoopDesign:
    """A design to draw: plant parameters and PI gains, with its name in legends and tables."""

    label: str
    params: PlantParameters
    kp: float
    """Proportional gain [V/Pa]."""
    ki: float
    """Integral gain [V/(Pa*s)]."""


@dataclass(frozen=True)
class StepFigures:
    """Figures of a closed-loop step response (None where it never happens)."""

    final_value: float
    """``T(0)``: the sensed pressure per unit reference after the transient [1]."""
    rise_time_s: float | None
    """From the first sample at 10 % of the final value to the first at 90 % [s]."""
    settling_time_s: float | None
    """Time of the first sample after the last one outside the 2 % band [s]."""
    overshoot_pct: float
    """``100 (peak - final)/final`` if the response goes beyond the final value, else 0 [%]."""
    peak: float
    """Largest response [1]."""
    peak_time_s: float
    """Time of the peak [s]."""

    def to_json(self) -> dict[str, Any]:
        """The figures as a dict."""
        return dict(vars(self))


def step_figures(t_s: np.ndarray, y: np.ndarray, final_value: float) -> StepFigures:
    """Rise time, settling time and overshoot of a step response (module docstring).

    Parameters
    ----------
    t_s
        Sample times [s].
    y
        Response at those times [1].
    final_value
        The response's final value (non-zero).

    Returns
    -------
    StepFigures
    """
    t, y = np.asarray(t_s, float), np.asarray(y, float)
    sign = math.copysign(1.0, final_value)

    def first(level: float) -> float | None:
        hits = np.flatnonzero(sign * (y - level * final_value) >= 0.0)
        return float(t[hits[0]]) if hits.size else None

    low, high = first(RISE_LIMITS[0]), first(RISE_LIMITS[1])
    outside = np.flatnonzero(np.abs(y / final_value - 1.0) >= SETTLING_BAND)
    settled = 0 if outside.size == 0 else int(outside[-1]) + 1
    peak = int(np.argmax(np.abs(y)))
    beyond = float((sign * y).max()) - abs(final_value)
    return StepFigures(
        final_value=float(final_value),
        rise_time_s=None if low is None or high is None else high - low,
        settling_time_s=float(t[settled]) if settled < t.size else None,
        overshoot_pct=max(0.0, 100.0 * beyond / abs(final_value)),
        peak=float(abs(y[peak])),
        peak_time_s=float(t[peak]),
    )


@dataclass(frozen=True)
class LoopView:
    """The numbers behind one design's views (see :func:`loop_view`)."""

    design: LoopDesign
    loop: str
    period_s: float | None
    delay: int | None
    omega_rad_s: np.ndarray = field(repr=False)
    """Frequency grid [rad/s] (the margin grid)."""
    open_loop: np.ndarray = field(repr=False)
    """``L`` on the grid [1]."""
    margins: Margins
    peak_complementary: float
    """``Mt = max |T|`` on the grid [1]."""
    peak_complementary_hz: float
    """Frequency of ``Mt`` [Hz]."""
    step_t_s: np.ndarray = field(repr=False)
    """Times of the step response [s]."""
    step_y: np.ndarray = field(repr=False)
    """Sensed pressure per unit reference step [1] (diverging when unstable)."""
    step: StepFigures | None
    """Figures of the step response (None when the loop is unstable)."""

    @property
    def frequency_hz(self) -> np.ndarray:
        """The grid in Hz."""
        return self.omega_rad_s / (2.0 * math.pi)

    @property
    def sensitivity(self) -> np.ndarray:
        """``S = 1/(1 + L)`` on the grid."""
        return 1.0 / (1.0 + self.open_loop)

    @property
    def complementary(self) -> np.ndarray:
        """``T = L/(1 + L)`` on the grid."""
        return self.open_loop / (1.0 + self.open_loop)


def _where(view: LoopView) -> str:
    if view.loop == "deployed":
        return f"deployed loop L(e^jwTs), Ts = {view.period_s:g} s, delay {view.delay} sample(s)"
    return "continuous loop L(jw) (the thesis's PI)"


def _step_response(
    design: LoopDesign, loop: LoopModel, margins: Margins
) -> tuple[np.ndarray, np.ndarray]:
    """Step of the reference to the sensed pressure ``r - e`` (exact at the samples)."""
    dt = loop.period_s
    if loop.kind == "deployed":
        phi, gamma, c_out, d_out = closed_loop_deployed(
            design.params, design.kp, design.ki, dt, loop.delay
        )
    else:
        cl = closed_loop_continuous(design.params, design.kp, design.ki)
        phi, gamma = discretize_zoh(cl, dt)
        c_out, d_out = cl.C, cl.D
    # Horizon: HORIZON_TIME_CONSTANTS of the slowest non-cancelled closed-loop pole.
    if margins.stable:
        if loop.kind == "deployed":
            rate = -math.log(max(margins.spectral_radius, 1e-300)) / dt
        else:
            rate = -margins.max_real_part_rad_s
        samples = HORIZON_TIME_CONSTANTS / max(rate, 1e-300) / dt
        samples = int(min(max(samples, _MIN_STEP_SAMPLES), _MAX_HORIZON_SAMPLES))
    else:
        samples = _MIN_STEP_SAMPLES
    stride = max(1, math.ceil(samples / STEP_POINTS))
    b = gamma[:, 0]  # r = 1, n = 0
    phi_s, b_s = phi, b
    if stride > 1:  # x_{k+s} = Phi^s x_k + (sum_{j<s} Phi^j) b for the constant step
        phi_s, b_s = np.eye(phi.shape[0]), np.zeros_like(b)
        for _ in range(stride):
            phi_s, b_s = phi @ phi_s, phi @ b_s + b
    points = samples // stride + 1
    x = np.zeros(phi.shape[0])
    y = np.empty(points)
    ce, de = c_out[0], d_out[0, 0]
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(points):
            y[k] = 1.0 - (ce @ x + de)
            x = phi_s @ x + b_s
    return np.arange(points) * stride * dt, y


def loop_view(design: LoopDesign, loop: LoopModel = DEPLOYED_LOOP) -> LoopView:
    """Frequency response, margins and step response of one design.

    Parameters
    ----------
    design
        The design.
    loop
        The deployed or the continuous loop (the continuous step response is sampled at the
        model's period).

    Returns
    -------
    LoopView
    """
    p, kp, ki = design.params, design.kp, design.ki
    margins = loop_margins(p, kp, ki, loop)
    response = LoopResponse(p, kp, ki, loop)
    omega = margin_grid(p, loop)
    open_loop = response(omega)
    t_mag = np.abs(open_loop / (1.0 + open_loop))
    peak = int(np.argmax(t_mag))
    t_s, y = _step_response(design, loop, margins)
    step = None
    if margins.stable:
        l0 = complex(response(0.0)).real
        step = step_figures(t_s, y, l0 / (1.0 + l0))
    return LoopView(
        design=design,
        loop=loop.kind,
        period_s=margins.period_s,
        delay=margins.delay,
        omega_rad_s=omega,
        open_loop=open_loop,
        margins=margins,
        peak_complementary=float(t_mag[peak]),
        peak_complementary_hz=float(omega[peak] / (2.0 * math.pi)),
        step_t_s=t_s,
        step_y=y,
        step=step,
    )


def _num(value: float | None, unit: str = "", spec: str = ".4g") -> str:
    if value is None or not math.isfinite(value):
        return "none" if value is None or value > 0 else "-inf"
    return f"{format(value, spec)}{unit}"


def _margin_text(view: LoopView) -> str:
    m = view.margins
    return (
        f"{view.design.label}: GM {_num(m.gain_db, ' dB')} at {_num(m.phase_crossover_hz, ' Hz')}"
        f", PM {_num(m.phase_deg, ' deg')} at {_num(m.gain_crossover_hz, ' Hz')}"
        + ("" if m.stable else " (UNSTABLE)")
    )


def _colour(i: int) -> str:
    return _COLOURS[i % len(_COLOURS)]


def _titled(fig: Figure, heading: str, lines) -> Figure:
    """``fig`` with its title: the heading, then one line per design."""
    fig.suptitle("\n".join([heading, *lines]), fontsize=10)
    return fig


def _check(views: Sequence[LoopView]) -> None:
    if not views:
        raise PlotError("views: no design to draw")


class _MarginMark(NamedTuple):
    """Where :func:`bode_figure` marks a margin: at its crossover ``hz`` [Hz], a marker on
    ``|L|`` at ``mag_db`` [dB] and on ``arg L`` at ``phase_deg`` [deg]; on one panel (the
    phase's if ``on_phase``) a bar between ``bar`` [deg or dB] and the margin's value ``text``
    beside the marker (``offset`` [points])."""

    name: str
    hz: float
    marker: str
    mag_db: float
    phase_deg: float
    on_phase: bool
    bar: tuple[float, float]
    text: str
    offset: tuple[int, int]


def _margin_marks(m: Margins, f_hz: np.ndarray, phase_deg: np.ndarray) -> list[_MarginMark]:
    """The marks of PM and GM, one per crossover that exists.

    PM: at 0 dB and at the phase there, its bar from the nearest -180 deg line up to it. GM:
    at ``-GM`` dB, its bar up to 0 dB, and on that -180 deg line.
    """
    marks = []
    for name, hz in (("PM", m.gain_crossover_hz), ("GM", m.phase_crossover_hz)):
        if hz is None:
            continue
        at = float(np.interp(math.log(hz), np.log(f_hz), phase_deg))
        minus_180 = -180.0 + 360.0 * round((at + 180.0) / 360.0)
        if name == "PM":
            mark = _MarginMark(name, hz, "o", 0.0, at, True, (minus_180, at),
                               f"PM {m.phase_deg:.3g} deg", (6, 6))  # fmt: skip
        else:
            mark = _MarginMark(name, hz, "s", -m.gain_db, minus_180, False, (-m.gain_db, 0.0),
                               f"GM {m.gain_db:.3g} dB", (6, -12))  # fmt: skip
        marks.append(mark)
    return marks


def bode_figure(views: Sequence[LoopView]) -> Figure:
    """Bode of each design's open loop with its crossover, GM and PM marked.

    Markers (legend labels ``"<label>: PM"`` and ``"<label>: GM"``) sit at the gain crossover
    (0 dB, and the phase there) and at the phase crossover (``-GM`` dB, and -180 deg).

    Parameters
    ----------
    views
        One :class:`LoopView` per design.

    Returns
    -------
    matplotlib.figure.Figure
    """
    _check(views)
    fig = Figure(figsize=(10, 7.5), layout="constrained")
    mag_ax, phase_ax = fig.subplots(2, 1, sharex=True)
    for i, view in enumerate(views):
        colour, f, m = _colour(i), view.frequency_hz, view.margins
        mag_ax.semilogx(f, 20.0 * np.log10(np.abs(view.open_loop)), color=colour, lw=1.0,
                        label=view.design.label)  # fmt: skip
        phase = np.degrees(np.unwrap(np.angle(view.open_loop)))
        phase_ax.semilogx(f, phase, color=colour, lw=1.0, label=view.design.label)
        for mark in _margin_marks(m, f, phase):
            label = f"{view.design.label}: {mark.name}"
            mag_ax.plot([mark.hz], [mark.mag_db], mark.marker, color=colour, ms=6, label=label)
            phase_ax.plot([mark.hz], [mark.phase_deg], mark.marker, color=colour, ms=6,
                          label=label)  # fmt: skip
            ax, y = (phase_ax, mark.phase_deg) if mark.on_phase else (mag_ax, mark.mag_db)
            ax.vlines(mark.hz, *mark.bar, color=colour, lw=2.0)
            ax.annotate(mark.text, (mark.hz, y), xytext=mark.offset, textcoords="offset points",
                        color=colour, fontsize=8)  # fmt: skip
    mag_ax.axhline(0.0, color="0.4", lw=0.8, ls="--")
    low, high = phase_ax.get_ylim()
    for level in np.arange(-180.0 + 360.0 * math.ceil((low + 180.0) / 360.0), high, 360.0):
        phase_ax.axhline(level, color="0.4", lw=0.8, ls="--")
    phase_ax.set_ylim(low, high)
    mag_ax.set_ylabel("|L| [dB]")
    phase_ax.set_ylabel("arg L [deg]")
    phase_ax.set_xlabel("frequency [Hz]")
    for ax in (mag_ax, phase_ax):
        ax.grid(True, which="both", alpha=0.3)
    mag_ax.legend(loc="lower left", fontsize=8)
    return _titled(fig, f"Bode of the {_where(views[0])}", map(_margin_text, views))


def nyquist_figure(views: Sequence[LoopView]) -> Figure:
    """Nyquist of each design's open loop: the whole curve, and the region of -1.

    Parameters
    ----------
    views
        One :class:`LoopView` per design.

    Returns
    -------
    matplotlib.figure.Figure
        Right panel: the critical point (legend ``"critical point -1"``), the unit circle and
        each design's ``1/Ms`` circle around -1 (legend ``"<label>: 1/Ms"``).
    """
    _check(views)
    fig = Figure(figsize=(12, 5.5), layout="constrained")
    whole, near = fig.subplots(1, 2)
    circle = np.exp(1j * np.linspace(0.0, 2.0 * math.pi, 361))
    for i, view in enumerate(views):
        colour, L = _colour(i), view.open_loop
        for ax in (whole, near):
            ax.plot(L.real, L.imag, color=colour, lw=1.0, label=f"{view.design.label}: w > 0")
            ax.plot(L.real, -L.imag, color=colour, lw=0.7, ls="--")
        radius = 1.0 / view.margins.peak_sensitivity
        ring = -1.0 + radius * circle
        near.plot(ring.real, ring.imag, color=colour, lw=0.8, ls=":",
                  label=f"{view.design.label}: 1/Ms = {radius:.3g}")  # fmt: skip
    for ax in (whole, near):
        ax.plot([-1.0], [0.0], "x", color="red", ms=10, mew=2, label="critical point -1")
        ax.set_xlabel("Re L [1]")
        ax.set_ylabel("Im L [1]")
        ax.grid(True, alpha=0.3)
    near.plot(circle.real, circle.imag, color="0.5", lw=0.8, label="unit circle")
    near.set_xlim(-2.5, 1.5)
    near.set_ylim(-2.0, 2.0)
    near.set_aspect("equal")
    near.set_title("near the critical point", fontsize=9)
    whole.set_title("whole curve (dashed: w < 0)", fontsize=9)
    near.legend(loc="upper right", fontsize=7)
    return _titled(fig, f"Nyquist of the {_where(views[0])}", map(_margin_text, views))


def sensitivity_figure(views: Sequence[LoopView]) -> Figure:
    """``|S|`` and ``|T|`` of each design, their peaks Ms and Mt marked.

    Parameters
    ----------
    views
        One :class:`LoopView` per design.

    Returns
    -------
    matplotlib.figure.Figure
        Markers with legend labels ``"<label>: Ms ..."`` and ``"<label>: Mt ..."``.
    """
    _check(views)
    fig = Figure(figsize=(10, 5.5), layout="constrained")
    ax = fig.subplots()
    lines = []
    for i, view in enumerate(views):
        colour, f, m = _colour(i), view.frequency_hz, view.margins
        ax.semilogx(f, 20 * np.log10(np.abs(view.sensitivity)), color=colour, lw=1.0,
                    label=f"{view.design.label}: |S|")  # fmt: skip
        ax.semilogx(f, 20 * np.log10(np.abs(view.complementary)), color=colour, lw=1.0, ls="--",
                    label=f"{view.design.label}: |T|")  # fmt: skip
        ms_db = 20 * math.log10(m.peak_sensitivity)
        mt_db = 20 * math.log10(view.peak_complementary)
        ax.plot([m.peak_sensitivity_hz], [ms_db], "o", color=colour, ms=6,
                label=f"{view.design.label}: Ms {m.peak_sensitivity:.3g}")  # fmt: skip
        ax.plot([view.peak_complementary_hz], [mt_db], "^", color=colour, ms=6,
                label=f"{view.design.label}: Mt {view.peak_complementary:.3g}")  # fmt: skip
        lines.append(
            f"{view.design.label}: Ms {m.peak_sensitivity:.4g} ({ms_db:.3g} dB) at "
            f"{m.peak_sensitivity_hz:.4g} Hz, Mt {view.peak_complementary:.4g} at "
            f"{view.peak_complementary_hz:.4g} Hz"
        )
    ax.axhline(20 * math.log10(2.0), color="0.4", lw=0.8, ls=":", label="Ms = 2 (6 dB)")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("magnitude [dB]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    heading = f"Sensitivity |S| = |1/(1+L)| and complementary |T| = |L/(1+L)|, {_where(views[0])}"
    return _titled(fig, heading, lines)


def step_figure(views: Sequence[LoopView]) -> Figure:
    """Closed-loop step responses (reference to sensed pressure), whole and first part.

    Parameters
    ----------
    views
        One :class:`LoopView` per design.

    Returns
    -------
    matplotlib.figure.Figure
        Markers with legend labels ``"<label>: rise ..."``, ``"<label>: settling ..."`` and
        ``"<label>: peak ..."``; an unstable design is drawn until it leaves the axes.
    """
    _check(views)
    fig = Figure(figsize=(12, 5.5), layout="constrained")
    whole, first = fig.subplots(1, 2)
    lines, zoom = [], 0.0
    for i, view in enumerate(views):
        colour, t, y, s = _colour(i), view.step_t_s, view.step_y, view.step
        shown = np.where(np.abs(y) < 10.0, y, np.nan)
        for ax in (whole, first):
            ax.plot(t, shown, color=colour, lw=1.0, label=view.design.label)
        if s is None:
            lines.append(f"{view.design.label}: UNSTABLE (no step figures)")
            zoom = max(zoom, float(t[-1]))
            continue
        band = SETTLING_BAND * abs(s.final_value)
        whole.axhspan(s.final_value - band, s.final_value + band, color=colour, alpha=0.12)
        whole.axhline(s.final_value, color=colour, lw=0.7, ls="--")
        if s.rise_time_s is not None:
            t10 = float(t[np.flatnonzero(y >= RISE_LIMITS[0] * s.final_value)[0]])
            t90 = t10 + s.rise_time_s
            first.plot([t10, t90], [RISE_LIMITS[0] * s.final_value, RISE_LIMITS[1] * s.final_value],
                       "D", color=colour, ms=5,
                       label=f"{view.design.label}: rise {s.rise_time_s:.3g} s")  # fmt: skip
            zoom = max(zoom, 20.0 * t90)
        if s.settling_time_s is not None:
            whole.axvline(s.settling_time_s, color=colour, lw=1.0, ls=":")
            settled = f"{view.design.label}: settling {s.settling_time_s:.3g} s"
            whole.plot([s.settling_time_s], [float(np.interp(s.settling_time_s, t, y))], "v",
                       color=colour, ms=6, label=settled)  # fmt: skip
        peaked = f"{view.design.label}: peak, overshoot {s.overshoot_pct:.3g} %"
        first.plot([s.peak_time_s], [s.peak], "^", color=colour, ms=6, label=peaked)
        lines.append(
            f"{view.design.label}: rise {_num(s.rise_time_s, ' s')}, settling "
            f"{_num(s.settling_time_s, ' s')} (2 %), overshoot {s.overshoot_pct:.3g} %, final "
            f"{s.final_value:.4g}"
        )
    first.set_xlim(0.0, zoom or float(views[0].step_t_s[-1]))
    peaks = [v.step.peak for v in views if v.step is not None]
    if peaks:  # the stable responses set the scale; an unstable one leaves the axes
        top = 1.15 * max(peaks)
        for ax in (whole, first):
            ax.set_ylim(-0.25 * top, top)
    for ax in (whole, first):
        ax.set_xlabel("time [s]")
        ax.set_ylabel("sensed pressure / reference step [1]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=7)
    whole.set_title("whole response (2 % band of the final value shaded)", fontsize=9)
    first.set_title("first part: rise and peak", fontsize=9)
    heading = f"Closed-loop step response, reference -> sensed pressure, {_where(views[0])}"
    return _titled(fig, heading, lines)


def views_table(views: Sequence[LoopView]) -> list[dict[str, Any]]:
    """One row of figures per design (JSON-ready; None for what does not exist).

    Parameters
    ----------
    views
        One :class:`LoopView` per design.

    Returns
    -------
    list of dict
        ``design, kp, ki, stable, gain_margin_db, phase_crossover_hz, phase_margin_deg,
        gain_crossover_hz, peak_sensitivity, peak_complementary, rise_time_s,
        settling_time_s, overshoot_pct, final_value``.
    """

    rows = []
    for view in views:
        m, s = view.margins, view.step
        rows.append(
            {
                "design": view.design.label,
                "kp": view.design.kp,
                "ki": view.design.ki,
                "stable": m.stable,
                "gain_margin_db": finite_or_none(m.gain_db),
                "phase_crossover_hz": m.phase_crossover_hz,
                "phase_margin_deg": finite_or_none(m.phase_deg),
                "gain_crossover_hz": m.gain_crossover_hz,
                "peak_sensitivity": m.peak_sensitivity if m.stable else None,
                "peak_complementary": view.peak_complementary if m.stable else None,
                "rise_time_s": None if s is None else s.rise_time_s,
                "settling_time_s": None if s is None else s.settling_time_s,
                "overshoot_pct": None if s is None else s.overshoot_pct,
                "final_value": None if s is None else s.final_value,
            }
        )
    return rows


def codesign_designs(result: Any) -> list[Any]:
    """The designs of a co-design to draw side by side: where it started and where it ended.

    Parameters
    ----------
    result : sftb_optimizer.design.codesign.CodesignResult
        The co-design.

    Returns
    -------
    list of sftb_optimizer.views.loop_views.LoopDesign
        ``given`` (the design the run was given), ``start`` (its first point, the given
        gains scaled until the margin floor held; only when they differ) and ``final``.
    """
    given = dict(result.initial["parameters"])
    kp, ki = given.pop("kp"), given.pop("ki")
    plant = PlantParameters.from_dict(given)
    designs = [LoopDesign("given", plant, kp, ki)]
    first = result.start
    if (first.get("kp"), first.get("ki")) != (kp, ki) and first.get("kp") is not None:
        scale = first.get("gain_scale")
        label = "start" + (f" (gains x{scale:.3g})" if scale is not None else "")
        designs.append(LoopDesign(label, plant, first["kp"], first["ki"]))
    designs.append(LoopDesign("final", result.params, result.kp, result.ki))
    return designs


VIEWS = {
    "bode": bode_figure,
    "nyquist": nyquist_figure,
    "sensitivity-st": sensitivity_figure,
    "step": step_figure,
}
"""File stem -> figure of :func:`write_loop_views`."""


def write_loop_views(
    out_dir: str | os.PathLike[str],
    designs: Sequence[LoopDesign],
    loop: LoopModel = DEPLOYED_LOOP,
    prefix: str = "",
) -> tuple[dict[str, Path], list[LoopView]]:
    """Draw every loop view of the designs, side by side, into ``out_dir``.

    Parameters
    ----------
    out_dir
        Existing folder.
    designs
        The designs (e.g. the start design then the final one).
    loop
        The deployed or the continuous loop, with its period and delay.
    prefix
        Put before each file name (e.g. ``"run-3-"``).

    Returns
    -------
    paths, views
        View name (``bode``, ``nyquist``, ``sensitivity-st``, ``step``) -> absolute PNG path,
        and the :class:`LoopView` of each design (for tables).

    Raises
    ------
    PlotError
        If there is no design or ``out_dir`` is not a folder.
    """
    if not designs:
        raise PlotError("designs: no design to draw")
    folder = Path(out_dir).resolve()
    if not folder.is_dir():
        raise PlotError(f"{folder}: not a folder")
    views = [loop_view(d, loop) for d in designs]
    paths = {
        name: _save(figure(views), folder / f"{prefix}{name}.png") for name, figure in VIEWS.items()
    }
    return paths, views
