"""Figures of trials, sensitivities and optimisation runs, written as PNG files.

Matplotlib's Agg canvas is used directly (no pyplot, no display, no global backend change).
Every axis names its quantity and unit; titles carry what a figure depends on (loop model,
band) through the ``labels`` / ``band`` arguments. Inputs are checked first: an empty,
ragged or non-finite series raises :class:`PlotError` with the name of the offending input.

- :func:`trial_figure`: one chirp trial in the thesis's Fig. 7 layout (reference over
  response, command, cumulative IAE);
- :func:`comparison_figure`: several trials (nominal / controller-only / integrated)
  overlaid panel by panel;
- :func:`sensitivity_figure`: ``|S_p(jw)|`` per parameter, log-log, with the ceilings;
- :func:`convergence_figure`: objective and constraint violation per evaluation;
- :func:`disturbance_figure`: a disturbance-rejection trial, each channel's pressure against
  its reference with the recovery band, the disturbance events and the steady window.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = [
    "PlotError",
    "comparison_figure",
    "convergence_figure",
    "cumulative_iae",
    "disturbance_figure",
    "sensitivity_figure",
    "trial_figure",
]

DPI = 120
_TRIAL_KEYS = ("t_s", "y_pa", "u_v", "e_pa")


class PlotError(ValueError):
    """The data cannot be plotted (empty, ragged, non-finite); the message says which input."""


def _series(name: str, values, length: int | None = None) -> np.ndarray:
    """``values`` as a finite, non-empty 1-D float array (of ``length`` when given)."""
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PlotError(f"{name}: not numeric ({exc})") from None
    if arr.ndim != 1:
        raise PlotError(f"{name}: must be 1-D (got shape {arr.shape})")
    if arr.size == 0:
        raise PlotError(f"{name}: is empty")
    if length is not None and arr.size != length:
        raise PlotError(f"{name}: has {arr.size} samples, expected {length}")
    bad = int(np.count_nonzero(~np.isfinite(arr)))
    if bad:
        raise PlotError(f"{name}: {bad} of {arr.size} values are NaN or infinite")
    return arr


def _time(name: str, values) -> np.ndarray:
    t = _series(name, values)
    if np.any(np.diff(t) < 0.0):
        raise PlotError(f"{name}: must be non-decreasing")
    return t


def cumulative_iae(t_s: np.ndarray, e_pa: np.ndarray) -> np.ndarray:
    """Running trapezoid-rule integral of ``|e|`` [Pa*s] (the last value is the trial's IAE).

    Parameters
    ----------
    t_s
        Sample times [s], non-decreasing.
    e_pa
        Errors [Pa], same length.

    Returns
    -------
    numpy.ndarray
        Same length as ``t_s``, starting at 0.
    """
    a = np.abs(e_pa)
    steps = 0.5 * np.diff(t_s) * (a[1:] + a[:-1])
    return np.concatenate(([0.0], np.cumsum(steps)))


def _subtitle(title: str, labels: Mapping[str, str] | None) -> str:
    if not labels:
        return title
    return title + "\n" + ", ".join(f"{k}: {v}" for k, v in labels.items())


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    if not path.parent.is_dir():
        raise PlotError(f"{path}: folder {path.parent} does not exist")
    FigureCanvasAgg(fig)
    fig.savefig(path, format="png", dpi=DPI)
    return path


def _trial_axes(fig: Figure):
    top, mid, bottom = fig.subplots(3, 1, sharex=True, height_ratios=(2, 1, 1))
    top.set_ylabel("pressure on the sample [Pa]")
    mid.set_ylabel("command u [V]")
    bottom.set_ylabel("cumulative IAE [Pa*s]")
    bottom.set_xlabel("time [s]")
    for ax in (top, mid, bottom):
        ax.grid(True, alpha=0.3)
    return top, mid, bottom


def trial_figure(
    path: str | os.PathLike[str],
    t_s,
    r_pa,
    y_pa,
    u_v,
    e_pa,
    title: str,
    labels: Mapping[str, str] | None = None,
) -> Path:
    """One trial in the thesis's Fig. 7 layout.

    Top: reference and sensed response [Pa]; middle: command [V]; bottom: cumulative
    trapezoid IAE [Pa*s], its final value in the legend.

    Parameters
    ----------
    path
        PNG file to write (its folder must exist).
    t_s
        Sample times [s].
    r_pa, y_pa
        Reference and sensed pressure [Pa].
    u_v
        Saturated command [V].
    e_pa
        Error r - y [Pa] as the loop computed it.
    title
        First title line.
    labels
        Second title line as ``key: value`` pairs, e.g. ``{"loop": "deployed, Ts = 1e-4 s,
        d = 1", "gains": "kp = 1e-7 V/Pa, ki = 1e-6 V/(Pa*s)"}``.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    PlotError
        If a series is empty, non-finite or of another length than ``t_s``.
    """
    t = _time("t_s", t_s)
    r, y, u, e = (_series(n, v, t.size) for n, v in
                  (("r_pa", r_pa), ("y_pa", y_pa), ("u_v", u_v), ("e_pa", e_pa)))  # fmt: skip
    iae = cumulative_iae(t, e)
    fig = Figure(figsize=(9, 8), layout="constrained")
    top, mid, bottom = _trial_axes(fig)
    top.plot(t, r, color="black", lw=1.0, ls="--", label="reference r")
    top.plot(t, y, color="tab:blue", lw=0.8, label="response y (load cell)")
    top.legend(loc="upper right")
    mid.plot(t, u, color="tab:green", lw=0.8)
    bottom.plot(t, iae, color="tab:red", lw=1.2, label=f"IAE = {iae[-1]:.6g} Pa*s")
    bottom.legend(loc="upper left")
    fig.suptitle(_subtitle(title, labels))
    return _save(fig, path)


def comparison_figure(
    path: str | os.PathLike[str],
    trials: Mapping[str, Mapping[str, Sequence[float]]],
    title: str = "Chirp trials compared",
    labels: Mapping[str, str] | None = None,
) -> Path:
    """Several trials overlaid per panel (e.g. nominal / controller-only / integrated).

    Parameters
    ----------
    path
        PNG file to write.
    trials
        Label -> series ``t_s`` [s], ``y_pa`` [Pa], ``u_v`` [V], ``e_pa`` [Pa] and optionally
        ``r_pa`` [Pa]; the first trial with a reference draws it (the trials share it).
    title, labels
        As in :func:`trial_figure`.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    PlotError
        If there is no trial, a series is missing, empty, non-finite or ragged.
    """
    if not trials:
        raise PlotError("trials: no trial to plot")
    checked = {}
    for label, data in trials.items():
        missing = [k for k in _TRIAL_KEYS if k not in data]
        if missing:
            raise PlotError(f"trials[{label!r}]: missing {', '.join(missing)}")
        t = _time(f"trials[{label!r}].t_s", data["t_s"])
        series = {k: _series(f"trials[{label!r}].{k}", data[k], t.size) for k in _TRIAL_KEYS[1:]}
        if "r_pa" in data:
            series["r_pa"] = _series(f"trials[{label!r}].r_pa", data["r_pa"], t.size)
        checked[label] = (t, series)
    fig = Figure(figsize=(9, 8), layout="constrained")
    top, mid, bottom = _trial_axes(fig)
    reference = next(((t, s["r_pa"]) for t, s in checked.values() if "r_pa" in s), None)
    if reference is not None:
        top.plot(*reference, color="black", lw=1.0, ls="--", label="reference r")
    for i, (label, (t, s)) in enumerate(checked.items()):
        color = f"C{i}"
        iae = cumulative_iae(t, s["e_pa"])
        top.plot(t, s["y_pa"], color=color, lw=0.8, label=label)
        mid.plot(t, s["u_v"], color=color, lw=0.8, label=label)
        bottom.plot(t, iae, color=color, lw=1.2, label=f"{label}: IAE = {iae[-1]:.6g} Pa*s")
    top.legend(loc="upper right")
    bottom.legend(loc="upper left")
    fig.suptitle(_subtitle(title, labels))
    return _save(fig, path)


def sensitivity_figure(
    path: str | os.PathLike[str],
    frequency,
    magnitudes: Mapping[str, Sequence[float]],
    ceilings: Mapping[str, float],
    band: str,
    *,
    frequency_unit: str = "rad/s",
    title: str = "Relative parametric sensitivities of the plant",
) -> Path:
    """``|S_p(jw)|`` against frequency, one log-log panel per parameter, with its ceiling.

    Parameters
    ----------
    path
        PNG file to write.
    frequency
        Angular frequency [rad/s] or frequency [Hz] (see ``frequency_unit``), positive.
    magnitudes
        Parameter name -> ``|S_p|`` [1] at each frequency (zeros are not drawn on the log
        axis).
    ceilings
        Parameter name -> allowed maximum of ``|S_p|`` over the band [1], drawn as a dashed
        line (parameters without one have no line).
    band
        Band description for the title, e.g. ``"hz: w = 2*pi*f, f in 1-50 Hz"``.
    frequency_unit
        ``"rad/s"`` or ``"Hz"``.
    title
        First title line.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    PlotError
        If there is nothing to plot, a series is empty, non-finite, negative or ragged, a
        frequency is not positive, or a ceiling is not a positive number.
    """
    if frequency_unit not in ("rad/s", "Hz"):
        raise PlotError(f"frequency_unit: must be 'rad/s' or 'Hz' (got {frequency_unit!r})")
    if not magnitudes:
        raise PlotError("magnitudes: no parameter to plot")
    w = _series("frequency", frequency)
    if np.any(w <= 0.0):
        raise PlotError("frequency: must be > 0 on a log axis")
    mags = {}
    for name, values in magnitudes.items():
        m = _series(f"magnitudes[{name!r}]", values, w.size)
        if np.any(m < 0.0):
            raise PlotError(f"magnitudes[{name!r}]: a magnitude cannot be negative")
        mags[name] = m
    for name, ceiling in ceilings.items():
        if not (isinstance(ceiling, (int, float)) and math.isfinite(ceiling) and ceiling > 0):
            raise PlotError(f"ceilings[{name!r}]: must be a positive number (got {ceiling!r})")
    ncols = 2 if len(mags) > 1 else 1
    nrows = math.ceil(len(mags) / ncols)
    fig = Figure(figsize=(5 * ncols, 2.6 * nrows + 1.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, ncols, sharex=True, squeeze=False)).ravel()
    symbol = "w" if frequency_unit == "rad/s" else "f"
    for ax, (name, m) in zip(axes, mags.items(), strict=False):
        ax.loglog(w, np.where(m > 0.0, m, np.nan), color="tab:blue", lw=1.0)
        k = int(np.argmax(m))
        ax.plot(w[k], m[k], "o", color="tab:blue", ms=4, label=f"max {m[k]:.4g}")
        if name in ceilings:
            ax.axhline(ceilings[name], color="tab:red", ls="--", lw=1.0,
                       label=f"ceiling {ceilings[name]:.4g}")  # fmt: skip
        ax.set_title(f"parameter {name}", fontsize=10)
        ax.set_ylabel(f"|S_{name}| [1]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    for ax in axes[len(mags) :]:
        ax.set_visible(False)
    for ax in axes[-ncols:]:
        ax.set_xlabel(f"{symbol} [{frequency_unit}]")
    fig.suptitle(f"{title}\nband {band}; S_p = (dG/dp)*p/G, plant u [V] -> pressure [Pa]")
    return _save(fig, path)


def convergence_figure(
    path: str | os.PathLike[str],
    history: Sequence[tuple[int, float, float]],
    title: str = "Co-design convergence",
    *,
    objective_label: str = "IAE [Pa*s]",
    labels: Mapping[str, str] | None = None,
) -> Path:
    """Objective and constraint violation of every evaluation of an optimisation run.

    Parameters
    ----------
    path
        PNG file to write.
    history
        ``(evaluation, objective, violation)`` per evaluation: evaluation index [count],
        objective (unit in ``objective_label``; NaN/inf for a design that could not be
        evaluated, left out and counted in the legend), violation >= 0 of the constraints
        (0 = feasible) [1, relative to the ceilings].
    title
        First title line.
    objective_label
        Objective axis label, with unit.
    labels
        Second title line (mode, loop model, band), as in :func:`trial_figure`.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    PlotError
        If the history is empty, malformed, has no finite objective, or a violation is
        negative or NaN.
    """
    if len(history) == 0:
        raise PlotError("history: no evaluation to plot")
    try:
        data = np.asarray(history, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PlotError(
            f"history: expected (evaluation, objective, violation) rows ({exc})"
        ) from None
    if data.ndim != 2 or data.shape[1] != 3:
        raise PlotError(f"history: expected (evaluation, objective, violation) rows, "
                        f"got shape {data.shape}")  # fmt: skip
    n = _series("history evaluations", data[:, 0])
    f = data[:, 1]
    v = _series("history violations", data[:, 2])
    if np.any(v < 0.0):
        raise PlotError("history violations: must be >= 0 (0 = feasible)")
    finite = np.isfinite(f)
    if not finite.any():
        raise PlotError("history objectives: none is finite")
    feasible = finite & (v == 0.0)
    fig = Figure(figsize=(9, 6), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    top.plot(n[finite & ~feasible], f[finite & ~feasible], "x", color="tab:orange", ms=4,
             label="infeasible")  # fmt: skip
    top.plot(n[feasible], f[feasible], ".", color="tab:blue", ms=5, label="feasible")
    if feasible.any():
        best = np.fmin.accumulate(np.where(feasible, f, np.inf))
        shown = np.isfinite(best)
        top.step(n[shown], best[shown], where="post", color="black", lw=1.2,
                 label=f"best feasible ({best[-1]:.6g})")  # fmt: skip
    skipped = int(np.count_nonzero(~finite))
    if skipped:
        top.plot([], [], " ", label=f"{skipped} evaluation(s) without a finite objective")
    top.set_ylabel(objective_label)
    top.legend(loc="upper right", fontsize=8)
    top.grid(True, alpha=0.3)
    bottom.plot(n, v, ".", color="tab:red", ms=4)
    bottom.set_ylabel("constraint violation [1]\n(0 = feasible)")
    bottom.set_xlabel("evaluation [count]")
    bottom.grid(True, alpha=0.3)
    fig.suptitle(_subtitle(title, labels))
    return _save(fig, path)


def disturbance_figure(
    path: str | os.PathLike[str],
    t_s,
    channels: Mapping[str, tuple],
    band_pa: float,
    events: Mapping[str, float],
    window_s: float,
    title: str,
    labels: Mapping[str, str] | None = None,
) -> Path:
    """A disturbance-rejection trial: one panel per channel, pressure against reference.

    One row per channel. Left: the reference and the sensed pressure [Pa] over the trial with
    the recovery band ``r +- band_pa``; right: the error ``r - y`` [Pa] from the first event
    on, against the band. Both mark each event (e.g. the sample entering the nip) with a
    vertical line and shade the steady window (the trial's last ``window_s`` seconds).

    Parameters
    ----------
    path
        PNG file to write (its folder must exist).
    t_s
        Sample times [s], shared by the channels.
    channels
        Channel name -> ``(r_pa, y_pa, note)``: reference and sensed pressure [Pa], and a
        line of text for the panel (e.g. the channel's metrics).
    band_pa
        Half-width of the recovery band [Pa].
    events
        Label -> time [s] of each event to mark.
    window_s
        Length of the steady window [s].
    title
        First title line.
    labels
        Second title line as ``key: value`` pairs (e.g. the loop and the disturbances).

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    PlotError
        If there is no channel, or a series is empty, non-finite or of another length than
        ``t_s``.
    """
    t = _time("t_s", t_s)
    if not channels:
        raise PlotError("channels: no channel to plot")
    start = min(events.values(), default=0.0)
    after = t >= start
    fig = Figure(figsize=(12, 3.2 * len(channels) + 1.0), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(channels), 2, sharex="col", width_ratios=(3, 2)))
    for (ax, zoom), (name, (r_pa, y_pa, note)) in zip(axes, channels.items(), strict=True):
        r = _series(f"{name}: r_pa", r_pa, t.size)
        y = _series(f"{name}: y_pa", y_pa, t.size)
        ax.fill_between(t, r - band_pa, r + band_pa, color="0.85", label=f"band +-{band_pa:g} Pa")
        ax.plot(t, r, color="black", lw=1.0, ls="--", label="reference r")
        ax.plot(t, y, color="tab:blue", lw=0.8, label="response y (load cell)")
        zoom.axhspan(-band_pa, band_pa, color="0.92")
        zoom.plot(t[after], (r - y)[after], color="tab:blue", lw=0.8)
        for target in (ax, zoom):
            for i, (label, time_s) in enumerate(events.items()):
                target.axvline(time_s, color=f"C{3 + i}", lw=1.2, label=label)
            target.axvspan(
                t[-1] - window_s, t[-1], color="tab:green", alpha=0.08, label="steady window"
            )
            target.grid(True, alpha=0.3)
        ax.set_ylabel(f"{name}: pressure [Pa]")
        zoom.set_ylabel(f"{name}: error r - y [Pa]")
        ax.set_title(note, fontsize="small", loc="left")
        zoom.set_title(f"from t = {start:g} s", fontsize="small", loc="left")
        ax.legend(loc="lower right", fontsize="small")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(_subtitle(title, labels))
    return _save(fig, path)
