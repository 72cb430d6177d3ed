"""``sftb-calibrate``: fit parameters of the SFTB twin to recorded trials (pure core and CLI).

Usage::

    sftb-calibrate TRIAL.mcap [TRIAL.mcap ...] --fit sensor_gain,b1,k12 \\
        [--params START.yaml] [--out PARAMS.yaml] [--plot FIT.png]

Data. Each MCAP file (as :mod:`sftb_optimizer.recording.mcap_io` writes them) holds one trial of the
lockstep loop: ``load_cell`` (``sensor_msgs/FluidPressure``, the sensed pressure [Pa] of the
sample stamped in its header), ``command`` (``sftb_msgs/ActuatorCommand``, the command [V]
answering the sample of its stamp) and ``controller_state`` (the reference [Pa]), under the
namespace ``/sftb``. A recording may hold earlier episodes: the trial is the last one. Each
topic is cut on its own (receive times of different topics are not comparable: a recorder
takes each topic in bursts): in receive order, its episode starts at the last message whose
stamp went back (a twin reset) to one that is not a retransmission, or that repeats the
episode's only stamp with other content (an episode that never passed its first sample).
Retransmissions (the same content at one of the last ``LOCKSTEP_MAX_IN_FLIGHT`` stamps: the
pipelined twin repeats every unanswered sample) count once. The samples must lie on the
period's grid: each spacing a whole number of periods (within 10 % of the period); the period
is the recording's ``sftb_trial`` metadata ``period_s`` (else the median spacing) and the
command delay its ``delay`` (else ``--delay``, default 1).

Gaps. A spacing of several periods is a gap: samples the rig skipped or a datagram lost on
the way (the bridge stamps sequenced samples on the rig's sample clock, so a lost sample
leaves a hole, never a shifted sample). The controller answered nothing there, so the rig
held the last command: the model holds it over a gap of at most 10 samples
(``MAX_GAP_PERIODS``; a longer one is refused) (or uses a command recorded at a
missing sample's grid time) and the residual skips the missing samples; a rig's sample that
no recorded command answers holds the command before it too. A command that acted late (the bridge's
``late_command`` topic, sensor_msgs/TimeReference: the stamp of the sample it answers and the
sample instant it acted from, recorded with the trial) is placed when it acted: the rig
applies the newest command that has arrived, so the one before stays in force until then,
and a command overtaken by the next one never acts (measured on a loaded machine: trials
with 54-725 late commands of ~800 fitted with a residual 7-76 x the noise as recorded, 1.0 x
placed). A command stamped
inside the trial but off the grid (e.g. the controller's safe answer to a silent rig) is a
command the model cannot place: such a recording is refused, naming the stamp.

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
data then constrain a combination of the two better than each alone). The report warns, rather
than print an interval as if it meant something, when the data do not determine a parameter
(``sigma > 1``: the interval spans a factor of more than 50; a singular Jacobian: unbounded),
when one sits on its bound, and when the fit stopped before converging (``--max-evaluations``).

Verdict. A fit is not usable, writes no parameter file and exits with status 1 when it did not
converge, when any fitted parameter is not determined (above), or when its residual stays far
above the noise: residual RMS > ``RESIDUAL_RATIO`` (3, ``--max-residual-ratio``) x the noise
level ``sigma_n``. ``sigma_n`` is the larger of the noise the recording declares (the
``variance`` of its ``load_cell`` messages, the twin's or the bridge's ``noise_variance``) and
the noise the data show, ``median|D4 y| / (0.6745 sqrt(70))`` with ``D4`` the fourth difference
of the recorded load cell (white noise of std ``sigma`` gives ``D4`` a std of ``sqrt(70)
sigma``; the loop's response is smooth at the sample rate and adds little). With the right
model the residual is the noise itself (ratio 1); a model that does not explain the recording
leaves a multiple of it.

Recordings of another model are refused: the SFTB model fits only SFTB trials, so a recording
whose ``sftb_trial`` metadata names another ``model`` (the optimizer writes it for chain
twins, e.g. ``rftb``) or that holds a ``sftb_msgs/msg/ChainParameters`` topic of another model
(a chain twin's latched description) is an error naming the model.

Output. A ROS 2 parameter file the twin loads (``sftb-twin --ros-args --params-file FILE``):
every plant field under node ``/**`` (``--out-node`` to choose), plus the twin settings of the
``--params`` file (period, delay, ...). The plot overlays, per trial, the measured load cell,
the twin at the start parameters and the fitted twin, with the residual below.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize
from numba import njit

from sftb_optimizer.recording.mcap_io import (
    TRIAL_METADATA,
    McapFormatError,
    read_messages,
    read_metadata,
    summarize,
)
from sftb_optimizer.trials.checks import MAX_GAP_PERIODS
from sftb_sim.contracts import LOCKSTEP_MAX_IN_FLIGHT
from sftb_sim.plant import (
    PARAMETER_NAMES,
    ParameterError,
    PlantParameters,
    load_params_file,
    write_params_file,
)
from sftb_sim.rosutil import add_renamed_option
from sftb_sim.twin_core import (
    N_STATES,
    advance_kernel,
    discrete_matrices,
    measure_kernel,
    period_ns_from_s,
    period_s_from_ns,
    time_from_stamp_ns,
)

__all__ = [
    "BOUND_FACTOR",
    "CONFIDENCE_Z",
    "CORRELATION_FLAG",
    "FITTABLE",
    "MAX_GAP_PERIODS",
    "RESIDUAL_RATIO",
    "REST_PREROLL_S",
    "SINGULAR_RATIO",
    "TWIN_SETTINGS",
    "UNDETERMINED_STD",
    "CalibrationError",
    "CalibrationResult",
    "FittedParameter",
    "RecordedTrial",
    "build_parser",
    "calibrate",
    "calibration_figure",
    "main",
    "noise_level",
    "predict_load_cell",
    "read_trial",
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

SFTB_MODEL = "sftb"
"""The model this tool fits (the name chain descriptions and the optimizer's metadata use)."""

_CHAIN_SCHEMA = "sftb_msgs/msg/ChainParameters"
_D4 = np.array([1.0, -4.0, 6.0, -4.0, 1.0])  # fourth difference: white noise var x 70
_MAD_NORMAL = 0.6744897501960817  # median |x| of a standard normal x

REST_PREROLL_S = 0.5
"""A rig trial's first command is held this long before its first sample [s] (see above)."""

_JITTER = 0.1  # accepted deviation of a sample spacing from the period [fraction of a period]


class CalibrationError(ValueError):
    """A recording cannot be used, or a fit cannot be set up; the message says why."""


# ----------------------------------------------------------------------------------------------
# Recordings


@dataclass(frozen=True)
class RecordedTrial:
    """The samples of one recorded trial, aligned by stamp (sample ``k`` at ``t_s[k]``)."""

    path: str
    t_s: np.ndarray = field(repr=False)
    """Sample times [s] since the trial's first sample."""
    load_cell_pa: np.ndarray = field(repr=False)
    """Recorded sensed pressure [Pa]."""
    command_v: np.ndarray = field(repr=False)
    """Command answering each sample [V]."""
    reference_pa: np.ndarray = field(repr=False)
    """Reference the controller used [Pa] (NaN where no controller state was recorded)."""
    period_s: float
    """Controller period [s]."""
    delay: int
    """Command delay [samples]."""
    declared_noise_variance_pa2: float = 0.0
    """Noise variance the load-cell messages declare (their ``variance``, largest) [Pa^2]."""
    grid_index: np.ndarray | None = field(default=None, repr=False)
    """Each sample's place on the period grid from the first sample (None: 0, 1, 2, ...)."""
    grid_command_v: np.ndarray | None = field(default=None, repr=False)
    """The command acting over every grid period (held over gaps, late ones placed when they
    acted) [V] (None: ``command_v``)."""
    unanswered: int = 0
    """A rig trial's samples no recorded command answers (the last command held) [count]."""
    late_commands: int = 0
    """A rig trial's commands that acted one or more samples late (the bridge's
    ``late_command``; the model applies each when it acted) [count]."""
    at_rest: bool = True
    """Started at rest (a twin's trial); else in equilibrium under its first command with
    an unknown load-cell state (a rig's trial, see the module docstring)."""

    @property
    def samples(self) -> int:
        """Number of samples."""
        return int(self.t_s.size)

    @property
    def missing(self) -> int:
        """Samples missing in gaps between the first and the last [count]."""
        return 0 if self.grid_index is None else int(self.grid_index[-1]) + 1 - self.samples

    @property
    def gaps(self) -> int:
        """Gaps (runs of missing samples) [count]."""
        return 0 if self.grid_index is None else int(np.count_nonzero(np.diff(self.grid_index) > 1))


def _stamp_ns(message: Any) -> int:
    stamp = message.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _last_episode(records: list) -> dict[int, Any]:
    """The messages of one topic's last episode by stamp (the first of a repeated stamp).

    In receive order: a message at one of the last ``LOCKSTEP_MAX_IN_FLIGHT`` distinct stamps
    with the same content is a retransmission (the twin repeats every unanswered sample, the
    controller its answers), and so is another message at the newest stamp once the episode has
    passed its first (the lockstep watchdog's safe answer carries the last sample's stamp).
    Any other message whose stamp does not go forward starts an episode: a stamp going back (a
    twin reset), or another message at the episode's only stamp (an episode that never passed
    its first sample).
    """
    out: dict[int, Any] = {}
    recent: deque[int] = deque(maxlen=LOCKSTEP_MAX_IN_FLIGHT)
    for r in sorted(records, key=lambda r: r.publish_time_ns):  # stable: file order on ties
        stamp = _stamp_ns(r.message)
        if recent and stamp <= recent[-1]:
            if stamp in recent and (out[stamp] == r.message or stamp == recent[-1] != recent[0]):
                continue
            out.clear()
            recent.clear()
        out[stamp] = r.message
        recent.append(stamp)
    return out


def _topics_hint(path: str | Path, name: str) -> str:
    """What the recording holds instead: its ``.../name`` topics, else all its topics."""
    try:
        recorded = [t.topic for t in summarize(path).topics if t.count]
    except McapFormatError:
        return ""
    matching = sorted(t for t in recorded if t.rsplit("/", 1)[-1] == name)
    if matching:
        return f" (it has {', '.join(matching)}: choose the namespace with --namespace)"
    return f" (it records {', '.join(sorted(recorded)) or 'no messages'}: not a loop trial)"


def read_trial(
    path: str | Path,
    namespace: str = "/sftb",
    delay: int | None = None,
) -> RecordedTrial:
    """Read the last trial of a recording (see the module docstring for the rules).

    Parameters
    ----------
    path
        MCAP file.
    namespace
        Namespace of the loop's topics.
    delay
        Command delay [samples] when the recording's metadata has none (default 1).

    Returns
    -------
    RecordedTrial

    Raises
    ------
    CalibrationError
        If the file cannot be read, lacks a topic, or its samples are uneven or unanswered.
    """
    ns = "/" + namespace.strip("/")
    topics = {
        name: f"{ns}/{name}"
        for name in ("load_cell", "command", "controller_state", "late_command")
    }
    try:
        messages = read_messages(path, topics.values())
        metadata = read_metadata(path).get(TRIAL_METADATA, {})
    except McapFormatError as exc:
        raise CalibrationError(str(exc)) from None
    _check_model(path, metadata)
    grouped: dict[str, list] = {name: [] for name in topics}
    for m in messages:
        grouped[next(n for n, t in topics.items() if t == m.topic)].append(m)
    if not grouped["load_cell"]:
        raise CalibrationError(
            f"{path}: no {topics['load_cell']} messages{_topics_hint(path, 'load_cell')}"
        )
    samples = _last_episode(grouped["load_cell"])
    states = _last_episode(grouped["controller_state"])
    # The commands; a recording without the command topic has them in the controller states.
    commands = _last_episode(grouped["command"]) or states
    if not commands:
        raise CalibrationError(
            f"{path}: no {topics['command']} (nor {topics['controller_state']}) messages"
        )
    stamps = np.array(sorted(samples), dtype=np.int64)
    answered = np.array([int(s) in commands for s in stamps])
    rig = metadata.get("source") == '"rig"'
    if rig and answered.any():  # a rig's recording starts mid-stream: from its first answer
        first = int(np.argmax(answered))
        stamps, answered = stamps[first:], answered[first:]
    if not answered[0]:
        raise CalibrationError(f"{path}: no command answers the first sample ({stamps[0]} ns)")
    last = int(np.flatnonzero(answered)[-1])  # unanswered samples at the end are dropped
    missing = np.flatnonzero(~answered[: last + 1])
    if missing.size and not rig:
        raise CalibrationError(
            f"{path}: no command answers the sample stamped {stamps[missing[0]]} ns "
            f"({missing.size} such samples)"
        )
    stamps = stamps[: last + 1]
    if stamps.size < 2:
        raise CalibrationError(f"{path}: fewer than two answered samples")
    spacing = np.diff(stamps)
    period_ns = (
        period_ns_from_s(float(json.loads(metadata["period_s"])))
        if "period_s" in metadata
        else int(np.median(spacing))
    )
    periods = np.maximum(np.rint(spacing / period_ns).astype(np.int64), 1)
    uneven = np.flatnonzero(np.abs(spacing - periods * period_ns) > _JITTER * period_ns)
    if uneven.size:
        k = int(uneven[0])
        raise CalibrationError(
            f"{path}: samples not on a grid of {period_ns} ns: {spacing[k]} ns between the "
            f"samples stamped {stamps[k]} and {stamps[k + 1]} ns"
        )
    if (long := np.flatnonzero(periods > MAX_GAP_PERIODS)).size:
        k = int(long[0])
        raise CalibrationError(
            f"{path}: a gap of {int(periods[k]) - 1} samples after the sample stamped "
            f"{stamps[k]} ns (at most {MAX_GAP_PERIODS - 1}): the loop stalled there, and a "
            "watchdog's safe value, which the recording does not hold, may have acted; "
            "record the trial again"
        )
    grid_index = np.concatenate([[0], np.cumsum(periods)])
    grid_command = _grid_commands(path, stamps, grid_index, commands, period_ns)
    late = _late_slots(grouped["late_command"], stamps, grid_index, period_ns)
    unanswered = int(missing.size)  # a rig's: the controller did not answer, the rig held
    on_grid = bool(grid_index[-1] + 1 > stamps.size or unanswered or late)
    if delay is None:
        delay = int(json.loads(metadata["delay"])) if "delay" in metadata else 1
    if delay < 0:
        raise CalibrationError(f"delay: must be >= 0 samples (got {delay})")
    nan = float("nan")
    return RecordedTrial(
        path=str(path),
        t_s=np.asarray(time_from_stamp_ns(stamps - stamps[0]), dtype=np.float64),
        load_cell_pa=np.array([samples[int(s)].fluid_pressure for s in stamps]),
        command_v=grid_command[grid_index],
        reference_pa=np.array(
            [states[int(s)].reference_pa if int(s) in states else nan for s in stamps]
        ),
        period_s=period_s_from_ns(period_ns),
        delay=int(delay),
        declared_noise_variance_pa2=max(
            (float(samples[int(s)].variance) for s in stamps), default=0.0
        ),
        at_rest=not rig,
        grid_index=grid_index if on_grid else None,
        grid_command_v=_as_acted(grid_command, late) if on_grid else None,
        unanswered=unanswered,
        late_commands=len(late),
    )


def _grid_commands(
    path: str | Path,
    stamps: np.ndarray,
    grid_index: np.ndarray,
    commands: dict[int, Any],
    period_ns: int,
) -> np.ndarray:
    """The command over every grid period [V]: the one answering each sample, in a gap the one
    recorded at a missing sample's grid time, else the last one held (see the module
    docstring); refuses a command stamped inside the trial off the grid."""
    out = np.full(int(grid_index[-1]) + 1, np.nan)
    out[grid_index] = [commands[int(s)].command_v if int(s) in commands else np.nan for s in stamps]
    gaps = np.flatnonzero(np.diff(grid_index) > 1)
    inside = np.array(sorted(c for c in commands if stamps[0] < c < stamps[-1]), dtype=np.int64)
    known = np.isin(inside, stamps)
    for c in inside[~known]:
        k = int(np.searchsorted(stamps, c)) - 1  # the sample before it
        slot = round((int(c) - int(stamps[k])) / period_ns)
        if k not in gaps or abs(int(c) - int(stamps[k]) - slot * period_ns) > _JITTER * period_ns:
            raise CalibrationError(
                f"{path}: a command stamped {int(c)} ns is at no sample's grid time (between "
                f"the samples stamped {int(stamps[k])} and {int(stamps[k + 1])} ns): the "
                "controller answered something the recording does not hold (its safe answer "
                "to a silent rig?); calibrate on trials that ran without faults"
            )
        out[int(grid_index[k]) + slot] = commands[int(c)].command_v
    for i in range(1, out.size):  # the rig holds the last command over a gap
        if math.isnan(out[i]):
            out[i] = out[i - 1]
    return out


def _late_slots(
    records: list, stamps: np.ndarray, grid_index: np.ndarray, period_ns: int
) -> dict[int, int]:
    """Grid slot of each late command's sample -> how many periods late it acted [count]
    (the bridge's ``late_command``: ``time_ref`` the sample instant it acted from, one
    period after its sample's stamp when on time)."""
    slot = {int(s): int(g) for s, g in zip(stamps, grid_index, strict=True)}
    out = {}
    for r in records:
        k = slot.get(_stamp_ns(r.message))
        acts_ns = int(r.message.time_ref.sec) * 1_000_000_000 + int(r.message.time_ref.nanosec)
        late = round((acts_ns - _stamp_ns(r.message)) / period_ns) - 1
        if k is not None and late > 0:
            out[k] = max(late, out.get(k, 0))
    return out


def _as_acted(grid_command: np.ndarray, late: dict[int, int]) -> np.ndarray:
    """The command acting over each grid period when some arrived late [V]: the rig applies
    the newest command that has arrived (slot ``m``'s from ``m + late[m]`` on), so a late
    command leaves the one before in force, and one overtaken by the next never acts."""
    if not late:
        return grid_command
    arrives = np.arange(grid_command.size)
    for k, n in late.items():
        arrives[k] += n
    out = np.empty_like(grid_command)
    newest = -1
    by_arrival = sorted(range(grid_command.size), key=lambda m: (arrives[m], m))
    i = 0
    for j in range(grid_command.size):
        while i < len(by_arrival) and arrives[by_arrival[i]] <= j:
            newest = max(newest, by_arrival[i])
            i += 1
        # before any command arrived the rig held the one before the recording: the first
        out[j] = grid_command[max(newest, 0)]
    return out


def _check_model(path: str | Path, metadata: dict[str, str]) -> None:
    """Refuse a recording of another model than the SFTB (see the module docstring)."""
    try:
        model = json.loads(metadata.get("model", "null"))
    except ValueError:
        model = metadata["model"]
    what = f"{json.loads(metadata['kind'])} trial" if "kind" in metadata else "trial"
    if model is None:
        try:
            chains = [t.topic for t in summarize(path).topics if t.type_name == _CHAIN_SCHEMA]
            models = sorted({m.message.model for m in read_messages(path, chains)})
        except McapFormatError:
            models = []
        model = next((m for m in models if m != SFTB_MODEL), None)
        what = f"trial of a chain twin ({', '.join(chains)})" if model else what
    if model is not None and model != SFTB_MODEL:
        raise CalibrationError(
            f"{path}: a {what} of the {model} model; sftb-calibrate fits the SFTB twin's model "
            "only (PlantParameters), not this recording's"
        )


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
                "a combination of them better than each alone"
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


def _check_names(names: Sequence[str], start: PlantParameters) -> tuple[str, ...]:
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
    names = _check_names(names, start)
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


# ----------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-calibrate``."""
    parser = argparse.ArgumentParser(
        prog="sftb-calibrate",
        description="Fit parameters of the SFTB twin to recorded trials (MCAP) by least squares "
        "on the twin's sampled plant driven by the recorded commands; report the fit with ~95 % "
        "confidence intervals and write a parameter file the twin loads. Exit 1, nothing "
        "written, when a recording cannot be used (or is of another model, e.g. an RFTB "
        "trial), or the fit is not usable: not converged, a parameter not determined, or the "
        "residual RMS above --max-residual-ratio x the noise level.",
    )
    parser.add_argument("trials", nargs="+", type=Path, help="MCAP recordings of trials")
    parser.add_argument(
        "--fit",
        action="append",
        required=True,
        metavar="NAMES",
        help=f"comma-separated parameters to fit (repeatable), among {', '.join(FITTABLE)}",
    )
    parser.add_argument(
        "--params", type=Path, help="start parameters: a ROS 2 parameter file (default nominal)"
    )
    parser.add_argument(
        "--params-node", help="node entry to read from --params (if it holds several)"
    )
    parser.add_argument("--out", type=Path, help="write the fitted parameters here (ROS 2 YAML)")
    parser.add_argument(
        "--out-node", default="/**", metavar="NODE",
        help="node name of the --out entry (default /**: every node)",
    )  # fmt: skip
    add_renamed_option(parser, "--node", "--out-node")
    parser.add_argument("--plot", type=Path, help="write measured vs twin to this PNG")
    parser.add_argument("--namespace", default="/sftb", help="topics' namespace (default /sftb)")
    parser.add_argument(
        "--delay", type=int, help="command delay [samples] if a recording does not say (default 1)"
    )
    parser.add_argument(
        "--keep-noise", action="store_true",
        help="keep the start's noise_variance (default: the residual variance)",
    )  # fmt: skip
    parser.add_argument(
        "--max-evaluations", type=int, metavar="N",
        help="most residual evaluations of the fit (default: scipy's, 100 per parameter)",
    )  # fmt: skip
    parser.add_argument(
        "--max-residual-ratio", type=float, default=RESIDUAL_RATIO, metavar="K",
        help="largest residual RMS of a usable fit, in multiples of the noise level (default "
        f"{RESIDUAL_RATIO:g}; 1 is the noise itself)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-calibrate``; returns the exit status (1 on a data or fit error,
    or a fit that is not usable, :attr:`CalibrationResult.problems`: then no parameter file is
    written)."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    names = [n.strip() for item in args.fit for n in item.split(",") if n.strip()]
    try:
        start, extra = PlantParameters(), {}
        if args.params is not None:
            start, extra = load_params_file(
                args.params, node=args.params_node, allowed_extra=TWIN_SETTINGS
            )
        _check_names(names, start)  # before the (slow) reading
        trials = [read_trial(p, args.namespace, args.delay) for p in args.trials]
        for trial in trials:
            if trial.unanswered:
                print(
                    f"sftb-calibrate: note: {trial.path}: {trial.unanswered} sample(s) with no "
                    "recorded answer: the command before is held over them",
                    file=sys.stderr,
                )
            if trial.late_commands:
                print(
                    f"sftb-calibrate: note: {trial.path}: {trial.late_commands} command(s) "
                    "reached the rig late (the bridge's late_command): the model applies each "
                    "from the sample it acted at",
                    file=sys.stderr,
                )
            if trial.missing:
                print(
                    f"sftb-calibrate: note: {trial.path}: {trial.missing} of "
                    f"{trial.samples + trial.missing} samples missing in {trial.gaps} gap(s) (lost "
                    "on the way or skipped by the rig): the command is held over them, the "
                    "residual skips them",
                    file=sys.stderr,
                )
        if args.plot is not None and not args.plot.parent.is_dir():
            raise CalibrationError(f"--plot: folder {args.plot.parent} does not exist")
        result = calibrate(
            trials, names, start, keep_noise=args.keep_noise,
            max_evaluations=args.max_evaluations, max_residual_ratio=args.max_residual_ratio,
        )  # fmt: skip
        if args.out is not None and not result.problems:
            write_params_file(args.out, result.params, node=args.out_node, extra=extra)
        if args.plot is not None:
            calibration_figure(args.plot, trials, result)
    except (CalibrationError, ParameterError, OSError) as exc:
        print(f"sftb-calibrate: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(result.to_json()) if args.json else result.report())
    if args.plot is not None and not args.json:
        print(f"plot: {args.plot.resolve()}")
    if result.problems:
        written = f": {args.out.resolve()} not written" if args.out is not None else ""
        print(f"sftb-calibrate: {'; '.join(result.problems)}{written}", file=sys.stderr)
        return 1
    if args.out is not None and not args.json:
        out = args.out.resolve()
        print(f"wrote {out} (load with: sftb-twin --ros-args --params-file {out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
