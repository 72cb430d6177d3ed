"""Fit parameters of the SFTB twin to recorded trials, pure.

The recordings are read by :mod:`sftb_optimizer.calibration.recordings`; the command line
``sftb-calibrate`` is :mod:`sftb_optimizer.cli.calibrate_cli`.

Model. The twin's sampled plant (:func:`sftb_sim.twin_core.discrete_matrices`: the plant with
its load cell, zero-order hold at the period), started at rest at the trial's first sample
and driven by the RECORDED commands with the recorded delay (the command stamped k acts over
``[t_{k+d}, t_{k+d+1})``), predicts the sensed pressure without noise, with the kernels of
the twin itself. With the true parameters the residual ``measured - predicted`` is exactly
the sensor noise, so the residual floor is the noise standard deviation.

A rig trial (metadata ``source`` ``rig``) does not start at rest: there is no twin to reset,
and the loop's integrator holds whatever command leaves the load cell, blind to DC, reading
nothing. So the model starts it in the mechanism's equilibrium under the first recorded
command (held for ``REST_PREROLL_S`` before the first sample: more than ten times the
slowest mechanical time constant of Table 1, 43 ms), and adds the load cell's unknown state as
``c exp(-sensor_pole t)``, ``c`` [Pa] fitted by linear least squares at every evaluation
(one more fitted value per trial).

Fit. ``scipy.optimize.least_squares`` (trust region, forward-difference Jacobian) on the
natural logarithms of the chosen parameters (so they stay positive), bounded to a factor 1000
either side of the start, minimises the sum of squared residuals over every trial. Reported:
the residual RMS [Pa] before and after, the noise estimate ``s^2 = RSS/(N - p)`` [Pa^2]
(written as ``noise_variance`` unless ``--keep-noise``), and for each parameter the estimate
with an approximate 95 % confidence interval ``exp(log p +- 1.96 sigma)``, ``sigma^2`` the
diagonal of ``s^2 (J^T J)^{-1}`` (``J`` the Jacobian in log-parameters at the solution), and
the parameter correlations; strongly correlated pairs (``|rho| > 0.99``) are pointed out (the
data then constrain a combination of the two better than each alone, and a model error the
noise-based intervals do not include moves both along it: on a fake-rig trial whose residual
was 1.03 x the noise, ``sensor_gain`` and ``k12`` (rho -1.0000) were 2.7 % and 3.3 % off,
3.4 standard errors). The report warns, rather
than print an interval as if it meant something, when the data do not determine a parameter
(``sigma > 1``: the interval spans a factor of more than 50; a singular Jacobian: unbounded),
when one sits on its bound, and when the fit stopped before converging (``--max-evaluations``).

Verdict. A fit is not usable, writes no parameter file and exits with status 1 when it did not
converge, when any fitted parameter is not determined (above), or when its residual stays far
above the noise: residual RMS > ``RESIDUAL_RATIO`` (3, ``--max-residual-ratio``) x the
noise level ``sigma_n``. ``sigma_n`` is the larger of the noise the recording declares (the
``variance`` of its ``load_cell`` messages, the twin's or the bridge's ``noise_variance``) and
the noise the data show, ``median|D4 y| / (0.6745 sqrt(70))`` with ``D4`` the fourth difference
of the recorded load cell (white noise of std ``sigma`` gives ``D4`` a std of ``sqrt(70)
sigma``; the loop's response is smooth at the sample rate and adds little). With the right
model the residual is the noise itself (ratio 1); a model that does not explain the recording
leaves a multiple of it. The residual does not tell every wrong interval: measured offline
(two 1-s rig chirps at 2e-3 s, ``sensor_gain``, ``b1``, ``k12`` fitted, three noise seeds),
with up to 20 of the ~1000 commands acting a period later than recorded the residual was
0.93-1.21 x the noise and every interval held the truth, with 40-60 it was 1.26-1.49 x and
three ``sensor_gain`` intervals of six excluded it; on a fake-rig run a fit at 1.73 x had
every estimate within 0.5 % of the truth, and one at 1.03 x had the correlated pair 3 % off
(see the note on correlated pairs above).

"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize
from numba import njit

from sftb_optimizer.calibration.recordings import CalibrationError, RecordedTrial
from sftb_sim.plant import PARAMETER_NAMES, PlantParameters
from sftb_sim.twin_core import N_STATES, advance_kernel, discrete_matrices, measure_kernel

__all__ = [
    "BOUND_FACTOR",
    "CONFIDENCE_Z",
    "CORRELATION_FLAG",
    "FITTABLE",
    "RESIDUAL_RATIO",
    "REST_PREROLL_S",
    "SINGULAR_RATIO",
    "TWIN_SETTINGS",
    "UNDETERMINED_STD",
    "CalibrationResult",
    "FittedParameter",
    "calibrate",
    "calibration_figure",
    "check_names",
    "noise_level",
    "predict_load_cell",
]

FITTABLE: tuple[str, ...] = (*PARAMETER_NAMES, "sensor_gain", "sensor_pole")
"""Parameters ``--fit`` accepts (the noise variance is estimated from the residual)."""

TWIN_SETTINGS: tuple[str, ...] = ("period", "delay", "seed", "mode", "retransmit_s", "run_steps")
"""Non-plant parameters of the twin node that a ``--params`` file may hold (carried over)."""

BOUND_FACTOR = 1000.0
"""Each fitted parameter stays within this factor of its start value."""

CONFIDENCE_Z = 1.959963984540054
"""Two-sided 95 % quantile of the normal distribution (the intervals are approximate)."""

SINGULAR_RATIO = 1e-6
"""Jacobians whose singular values span more than 1/this are treated as singular."""

CORRELATION_FLAG = 0.99
"""Pairs of fitted parameters correlated beyond this are pointed out in the report."""

UNDETERMINED_STD = 1.0
"""A log-parameter standard deviation beyond this (a 95 % interval wider than a factor of
``exp(2 * 1.96)``, about 50) means the data do not determine the parameter."""

RESIDUAL_RATIO = 3.0
"""A fit whose residual RMS exceeds this many times the noise level is not usable."""

_D4 = np.array([1.0, -4.0, 6.0, -4.0, 1.0])  # fourth difference: white noise var x 70
_MAD_NORMAL = 0.6744897501960817  # median |x| of a standard normal x

REST_PREROLL_S = 0.5
"""A rig trial's first command is held this long before its first sample [s] (see the module
docstring)."""


# ----------------------------------------------------------------------------------------------
# Prediction and fit


@njit(cache=True)
def _predict(ad_t, bd, c, delay, commands, out):
    """The twin from rest driven by ``commands`` (delay line as the twin's), without noise."""
    x = np.zeros(N_STATES)
    work = np.zeros(N_STATES)
    delay_line = np.zeros(delay)
    head = 0
    for k in range(commands.shape[0]):
        out[k] = measure_kernel(c, x, 0.0)
        head = advance_kernel(ad_t, bd, x, work, delay_line, head, commands[k])


def _simulate(
    matrices: tuple[np.ndarray, ...], trial: RecordedTrial, sensor_pole: float
) -> np.ndarray:
    commands = trial.command_v if trial.grid_command_v is None else trial.grid_command_v
    preroll = 0 if trial.at_rest else math.ceil(REST_PREROLL_S / trial.period_s)
    commands = np.concatenate([np.full(preroll, commands[0]), commands])
    out = np.empty(commands.size)
    _predict(*matrices, trial.delay, commands, out)
    out = out[preroll:] if trial.grid_index is None else out[preroll + trial.grid_index]
    if not trial.at_rest:  # the load cell's unknown state: least squares for its offset c
        g = np.exp(-sensor_pole * trial.t_s)
        out += g * (float(g @ (trial.load_cell_pa - out)) / float(g @ g))
    return out


def predict_load_cell(params: PlantParameters, trial: RecordedTrial) -> np.ndarray:
    """The twin's noise-free sensed pressure [Pa] for the trial's recorded commands (a rig
    trial's: from equilibrium under its first command, with the load cell's offset fitted to
    the recording, see the module docstring).

    Parameters
    ----------
    params
        Plant parameters of the twin.
    trial
        The recording (commands, period, delay).

    Returns
    -------
    numpy.ndarray
        Predicted sensed pressure per sample [Pa].
    """
    return _simulate(discrete_matrices(params, trial.period_s), trial, params.sensor_pole)


@dataclass(frozen=True)
class FittedParameter:
    """One fitted parameter, in its unit (see :class:`sftb_sim.plant.PlantParameters`)."""

    name: str
    start: float
    value: float
    ci_low: float
    """Lower end of the ~95 % confidence interval."""
    ci_high: float
    """Upper end of the ~95 % confidence interval."""
    relative_std: float
    """Standard deviation of ``log(value)`` (about the relative standard error) [1]."""
    at_bound: bool
    """The estimate sits on the bound ``start * BOUND_FACTOR**(+-1)``: not trustworthy."""

    @property
    def determined(self) -> bool:
        """Whether the data determine the parameter (``relative_std <= UNDETERMINED_STD``)."""
        return self.relative_std <= UNDETERMINED_STD


@dataclass(frozen=True)
class CalibrationResult:
    """Outcome of :func:`calibrate`."""

    params: PlantParameters
    """The fitted parameters (``noise_variance`` = residual variance unless kept)."""
    start: PlantParameters
    fitted: tuple[FittedParameter, ...]
    start_rms_pa: float
    """Residual RMS at the start [Pa]."""
    residual_rms_pa: float
    """Residual RMS at the estimate [Pa]."""
    noise_variance_pa2: float
    """Residual variance ``RSS/(N - p)`` [Pa^2]: the noise estimate."""
    samples: int
    trials: tuple[str, ...]
    correlation: np.ndarray = field(repr=False)
    """Correlations of the log-parameter estimates, shape (p, p)."""
    success: bool
    message: str
    evaluations: int
    """Residual evaluations of the optimiser [count]."""
    noise_level_pa: float = 0.0
    """The noise level ``sigma_n`` the residual is judged against [Pa] (:func:`noise_level`)."""
    max_residual_ratio: float = RESIDUAL_RATIO
    """Largest accepted ``residual_rms_pa / noise_level_pa``."""

    @property
    def problems(self) -> list[str]:
        """Why the fit is not usable (empty when it is): see the module docstring."""
        out = []
        if not self.success:
            out.append("the fit did not converge")
        undetermined = [f.name for f in self.fitted if not f.determined]
        if undetermined:
            out.append(f"the data do not determine {', '.join(undetermined)}")
        if not self.residual_rms_pa <= self.max_residual_ratio * self.noise_level_pa:
            out.append(
                f"the residual RMS {self.residual_rms_pa:.4g} Pa is "
                f"{self.residual_rms_pa / self.noise_level_pa:.3g} x the noise level "
                f"{self.noise_level_pa:.4g} Pa (at most {self.max_residual_ratio:g} x): the "
                "model does not explain the recording"
                if self.noise_level_pa > 0.0
                else f"the residual RMS {self.residual_rms_pa:.4g} Pa on noise-free data"
            )
        return out

    @property
    def correlated_pairs(self) -> list[tuple[str, str, float]]:
        """Pairs of fitted parameters correlated beyond :data:`CORRELATION_FLAG`."""
        names = [f.name for f in self.fitted]
        return [
            (names[i], names[j], float(self.correlation[i, j]))
            for i in range(len(names))
            for j in range(i + 1, len(names))
            if abs(self.correlation[i, j]) > CORRELATION_FLAG
        ]

    def to_json(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "success": self.success,
            "usable": not self.problems,
            "problems": self.problems,
            "noise_level_pa": self.noise_level_pa,
            "max_residual_ratio": self.max_residual_ratio,
            "message": self.message,
            "evaluations": self.evaluations,
            "trials": list(self.trials),
            "samples": self.samples,
            "start_rms_pa": self.start_rms_pa,
            "residual_rms_pa": self.residual_rms_pa,
            "noise_variance_pa2": self.noise_variance_pa2,
            "fitted": [vars(f) | {"determined": f.determined} for f in self.fitted],
            "correlation": self.correlation.tolist(),
            "correlated_pairs": self.correlated_pairs,
            "params": self.params.as_dict(),
        }

    def report(self) -> str:
        """A human-readable table of the fit."""
        lines = [
            f"fit of {', '.join(f.name for f in self.fitted)} to {len(self.trials)} trial(s), "
            f"{self.samples} samples: {'converged' if self.success else 'NOT converged'} "
            f"({self.message}; {self.evaluations} evaluations)",
            f"residual RMS {self.start_rms_pa:.6g} Pa at the start -> "
            f"{self.residual_rms_pa:.6g} Pa fitted; noise estimate "
            f"{math.sqrt(self.noise_variance_pa2):.6g} Pa std ({self.noise_variance_pa2:.6g} "
            f"Pa^2); noise level of the data {self.noise_level_pa:.4g} Pa",
            f"{'parameter':<14}{'start':>14}{'fitted':>14}{'95% CI low':>14}{'95% CI high':>14}"
            f"{'rel. std':>10}",
        ]
        for f in self.fitted:
            flag = ("  AT BOUND" if f.at_bound else "") + (
                "  NOT DETERMINED" if not f.determined else ""
            )
            lines.append(
                f"{f.name:<14}{f.start:>14.6g}{f.value:>14.6g}{f.ci_low:>14.6g}{f.ci_high:>14.6g}"
                f"{f.relative_std:>10.3g}{flag}"
            )
        if not self.success:
            lines.append(
                f"warning: the fit did not converge ({self.message}): the values and intervals "
                "are not those of a best fit; allow more evaluations (--max-evaluations) or "
                "start nearer the rig (--params)"
            )
        if not all(math.isfinite(f.relative_std) for f in self.fitted):
            lines.append(
                "warning: the data do not determine these parameters together (singular "
                "Jacobian): fit fewer of them"
            )
        else:
            for f in self.fitted:
                if not f.determined:
                    lines.append(
                        f"warning: the data do not determine {f.name} (95% interval "
                        f"{f.ci_low:.3g} .. {f.ci_high:.3g}): leave it out of --fit, or record "
                        "trials that excite it"
                    )
        for f in self.fitted:
            if f.at_bound:
                lines.append(
                    f"warning: {f.name} sits on its bound (a factor {BOUND_FACTOR:g} from the "
                    "start): start nearer the rig (--params), or leave it out of --fit"
                )
        for a, b, rho in self.correlated_pairs:
            lines.append(
                f"note: {a} and {b} are strongly correlated (rho = {rho:+.4f}): the data constrain "
                "a combination of them better than each alone; their separate intervals assume a "
                "perfect model, and any error of it (a command that acted at another time than "
                "recorded) moves both along that combination, beyond their intervals"
            )
        problems = self.problems
        lines.append(
            f"verdict: NOT USABLE ({'; '.join(problems)})" if problems else "verdict: usable"
        )
        return "\n".join(lines)


def noise_level(trials: Sequence[RecordedTrial]) -> float:
    """The noise level ``sigma_n`` [Pa] a fit is judged against (see the module docstring).

    Parameters
    ----------
    trials
        The recordings.

    Returns
    -------
    float
        The larger of the declared noise std and the fourth-difference estimate [Pa].
    """
    declared = max((t.declared_noise_variance_pa2 for t in trials), default=0.0)
    d4 = np.concatenate([_fourth_differences(t) for t in trials] or [np.zeros(1)])
    shown = float(np.median(np.abs(d4))) / (_MAD_NORMAL * math.sqrt(float(_D4 @ _D4)))
    return max(math.sqrt(max(declared, 0.0)), shown)


def _fourth_differences(trial: RecordedTrial) -> np.ndarray:
    """Fourth differences of the recorded load cell [Pa], none across a gap."""
    if trial.grid_index is None:
        return np.convolve(trial.load_cell_pa, _D4, mode="valid")
    full = np.full(int(trial.grid_index[-1]) + 1, np.nan)
    full[trial.grid_index] = trial.load_cell_pa
    d4 = np.convolve(full, _D4, mode="valid")
    return d4[np.isfinite(d4)]


def check_names(names: Sequence[str], start: PlantParameters) -> tuple[str, ...]:
    names = tuple(dict.fromkeys(names))
    if not names:
        raise CalibrationError(f"--fit: name at least one parameter ({', '.join(FITTABLE)})")
    for name in names:
        if name not in FITTABLE:
            raise CalibrationError(
                f"--fit: {name}: cannot be fitted (choose among {', '.join(FITTABLE)}; the noise "
                "variance is estimated from the residual)"
            )
        if getattr(start, name) <= 0.0:
            raise CalibrationError(
                f"--fit: {name}: the start value is {getattr(start, name)!r}; the fit works on "
                "log(value) and needs a start > 0"
            )
    return names


def calibrate(
    trials: Sequence[RecordedTrial],
    names: Sequence[str],
    start: PlantParameters | None = None,
    keep_noise: bool = False,
    max_evaluations: int | None = None,
    max_residual_ratio: float = RESIDUAL_RATIO,
) -> CalibrationResult:
    """Fit parameters of the twin to recorded trials (see the module docstring).

    Parameters
    ----------
    trials
        One or more recordings.
    names
        Parameters to fit (among :data:`FITTABLE`).
    start
        Start values and the fixed parameters (default nominal, Table 1).
    keep_noise
        Keep the start's ``noise_variance`` instead of writing the residual variance.
    max_evaluations
        Most residual evaluations of the optimiser (None: scipy's default, 100 per parameter
        and the Jacobian's); a fit stopped there is reported as not converged.
    max_residual_ratio
        Largest residual RMS, in multiples of the noise level, of a usable fit (> 0).

    Returns
    -------
    CalibrationResult

    Raises
    ------
    CalibrationError
        On no trial, an unknown name, a start value <= 0, fewer samples than parameters, or
        ``max_evaluations < 1`` or ``max_residual_ratio <= 0``.
    """
    start = PlantParameters() if start is None else start
    if not (math.isfinite(max_residual_ratio) and max_residual_ratio > 0.0):
        raise CalibrationError(
            f"max_residual_ratio: must be finite and > 0 (got {max_residual_ratio!r})"
        )
    names = check_names(names, start)
    if max_evaluations is not None and max_evaluations < 1:
        raise CalibrationError(f"max_evaluations: must be >= 1 (got {max_evaluations})")
    if not trials:
        raise CalibrationError("trials: give at least one recording")
    measured = np.concatenate([t.load_cell_pa for t in trials])
    if measured.size <= len(names):
        raise CalibrationError(f"trials: {measured.size} samples for {len(names)} parameters")
    x0 = np.log([getattr(start, n) for n in names])
    span = math.log(BOUND_FACTOR)

    def plant(x: np.ndarray) -> PlantParameters:
        return start.replace(**{n: float(v) for n, v in zip(names, np.exp(x), strict=True)})

    periods = sorted({t.period_s for t in trials})

    def residual(x: np.ndarray) -> np.ndarray:
        params = plant(x)
        matrices = {period: discrete_matrices(params, period) for period in periods}
        predicted = [_simulate(matrices[t.period_s], t, params.sensor_pole) for t in trials]
        return np.concatenate(predicted) - measured

    r0 = residual(x0)
    fit = scipy.optimize.least_squares(
        residual,
        x0,
        jac="2-point",
        bounds=(x0 - span, x0 + span),
        method="trf",
        max_nfev=max_evaluations,
    )
    dof = measured.size - len(names) - sum(not t.at_rest for t in trials)  # offsets c too
    variance = float(fit.fun @ fit.fun) / dof
    # Covariance of the log-parameters, s^2 (J^T J)^-1, through the SVD of J; a singular value
    # at the level of the forward differences' error means a direction the data do not see.
    _, sv, vt = np.linalg.svd(fit.jac, full_matrices=False)
    if sv[-1] > sv[0] * SINGULAR_RATIO:
        covariance = (vt.T / sv**2) @ vt * variance
        sigma = np.sqrt(np.diag(covariance))
        correlation = covariance / np.outer(sigma, sigma)
    else:  # the data do not determine every parameter: unbounded intervals
        sigma = np.full(len(names), math.inf)
        correlation = np.full((len(names), len(names)), math.nan)
    with np.errstate(over="ignore"):  # an undetermined parameter's interval may overflow
        ci_low = np.exp(fit.x - CONFIDENCE_Z * sigma)
        ci_high = np.exp(fit.x + CONFIDENCE_Z * sigma)
    fitted = tuple(
        FittedParameter(
            name=n,
            start=float(math.exp(x0[i])),
            value=float(math.exp(fit.x[i])),
            ci_low=float(ci_low[i]),
            ci_high=float(ci_high[i]),
            relative_std=float(sigma[i]),
            at_bound=bool(fit.active_mask[i] != 0),
        )
        for i, n in enumerate(names)
    )
    params = plant(fit.x)
    if not keep_noise:
        params = params.replace(noise_variance=variance)
    return CalibrationResult(
        params=params,
        start=start,
        fitted=fitted,
        start_rms_pa=float(np.sqrt(np.mean(r0**2))),
        residual_rms_pa=float(np.sqrt(np.mean(fit.fun**2))),
        noise_variance_pa2=variance,
        samples=int(measured.size),
        trials=tuple(t.path for t in trials),
        correlation=correlation,
        success=bool(fit.success),
        message=str(fit.message),
        evaluations=int(fit.nfev),
        noise_level_pa=noise_level(trials),
        max_residual_ratio=float(max_residual_ratio),
    )


# ----------------------------------------------------------------------------------------------
# Plot


def calibration_figure(
    path: str | Path, trials: Sequence[RecordedTrial], result: CalibrationResult
) -> Path:
    """Measured load cell vs the twin (start and fitted), with the residual, per trial.

    Parameters
    ----------
    path
        PNG file to write (its folder must exist).
    trials
        The recordings the fit used.
    result
        The fit.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path = Path(path)
    fig = Figure(figsize=(10, 4.5 * len(trials)), layout="constrained")
    axes = fig.subplots(2 * len(trials), 1, height_ratios=[3, 1] * len(trials), squeeze=False)
    for i, trial in enumerate(trials):
        top, bottom = axes[2 * i, 0], axes[2 * i + 1, 0]
        fitted = predict_load_cell(result.params, trial)
        top.plot(trial.t_s, trial.load_cell_pa, color="0.7", lw=2.5, label="measured load cell")
        top.plot(
            trial.t_s, predict_load_cell(result.start, trial), color="tab:orange", lw=0.9,
            ls="--", label="twin, start parameters",
        )  # fmt: skip
        top.plot(trial.t_s, fitted, color="tab:blue", lw=0.7, label="twin, fitted")
        top.set_ylabel("sensed pressure [Pa]")
        top.set_title(Path(trial.path).name, fontsize=9)
        top.legend(loc="upper right", fontsize=8)
        residual = trial.load_cell_pa - fitted
        bottom.plot(trial.t_s, residual, color="tab:red", lw=0.5)
        bottom.set_ylabel("measured - twin [Pa]")
        bottom.set_xlabel("time since the first sample [s]")
        for ax in (top, bottom):
            ax.grid(True, alpha=0.3)
    values = ", ".join(f"{f.name} = {f.value:.5g}" for f in result.fitted)
    fig.suptitle(
        f"Calibration: {values}\nresidual RMS: {result.start_rms_pa:.4g} Pa at the start, "
        f"{result.residual_rms_pa:.4g} Pa fitted"
    )
    FigureCanvasAgg(fig)
    fig.savefig(path, format="png", dpi=120)
    return path
