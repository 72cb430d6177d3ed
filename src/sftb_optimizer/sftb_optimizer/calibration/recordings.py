"""Recorded trials for the calibration of the SFTB twin: read, cut and checked, pure.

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

Recordings of another model are refused: the SFTB model fits only SFTB trials, so a recording
whose ``sftb_trial`` metadata names another ``model`` (the optimizer writes it for chain
twins, e.g. ``rftb``) or that holds a ``sftb_msgs/msg/ChainParameters`` topic of another model
(a chain twin's latched description) is an error naming the model.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sftb_optimizer.recording.mcap_format import TRIAL_METADATA, McapFormatError
from sftb_optimizer.recording.mcap_read import read_messages, read_metadata, summarize
from sftb_optimizer.trials.checks import MAX_GAP_PERIODS
from sftb_sim.contracts import LOCKSTEP_MAX_IN_FLIGHT
from sftb_sim.sample_time import (
    header_stamp_ns,
    period_ns_from_s,
    period_s_from_ns,
    time_from_stamp_ns,
)

__all__ = ["SFTB_MODEL", "CalibrationError", "RecordedTrial", "read_trial"]

SFTB_MODEL = "sftb"
"""The model the calibration fits (the name chain descriptions and the optimizer's metadata
use)."""

_CHAIN_SCHEMA = "sftb_msgs/msg/ChainParameters"
_JITTER = 0.1  # accepted deviation of a sample spacing from the period [fraction of a period]


class CalibrationError(ValueError):
    """A recording cannot be used, or a fit cannot be set up; the message says why."""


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
    an unknown load-cell state (a rig's trial, see
    :mod:`sftb_optimizer.calibration.calibrate`)."""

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
        stamp = header_stamp_ns(r.message)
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
        k = slot.get(header_stamp_ns(r.message))
        acts_ns = int(r.message.time_ref.sec) * 1_000_000_000 + int(r.message.time_ref.nanosec)
        late = round((acts_ns - header_stamp_ns(r.message)) / period_ns) - 1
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
