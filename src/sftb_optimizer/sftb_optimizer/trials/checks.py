"""Pure decisions about live trials: the verdict on a trial's samples, trial names, bounds.

No rclpy: the optimizer node and the command-line clients call these, the unit tests check
them against the offline simulation. Every bound a request can name is stated here.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sftb_controller.chirp import ChirpProfile
from sftb_optimizer.trials.live_trial import EpisodeStates
from sftb_sim.sample_time import last_sample_index, period_ns_from_s

#: Longest trial a request may ask for [s]: a trial's samples are held in memory and in
#: one MCAP file (60 s at 1e-4 s: 600 001 states, ~0.5 GB of recording).
MAX_TRIAL_DURATION_S = 60.0
#: Most local searches an Optimize goal may ask for [count] (each one is a full local
#: search of the co-design; the default is 8).
MAX_STARTS = 256
#: Longest trial id [characters] (the id names files: ``<id>.mcap``, ``<id>.png``, ...).
MAX_TRIAL_ID_CHARS = 100
#: A trial whose command is saturated on more than this fraction of its samples is not the
#: linear loop its gains and margins were designed for: it ends ``unstable`` [1].
MAX_SATURATED_FRACTION = 0.05
MAX_GAP_PERIODS = 11
"""Longest spacing of two samples in a usable rig recording or trial [periods]: a gap of at
most 10 samples. A longer one may hide a watchdog's safe value the recording does not hold
(the bridge's after ``command_watchdog_periods``, 20 by default); 10 leaves that margin."""
#: A rig trial that lacks more than this share of its samples (its loop did not keep the
#: period) has no figure worth reporting [1].
MAX_MISSING_FRACTION = 0.05
#: Suffixes of the files a trial writes next to each other in ``out_dir``.
TRIAL_FILE_SUFFIXES = (".mcap", ".png")

#: The lockstep rate a client states a trial's expected wall time at [samples/s]: the
#: two-core machine's slow days (README "Lockstep speed": 2 146-3 676 steps/s measured).
LOCKSTEP_EXPECTED_STEPS_PER_S = 2000.0
#: The optimizer's parameter that holds the lockstep rate of its latest trial [samples/s]
#: (0 before the first): the rate a client states a trial's wall time at, when known.
RATE_PARAMETER = "lockstep_steps_per_s"
#: Shortest run that sets it [s]: a trial's fixed cost (profile, reset: a few round trips of
#: ~10 ms) would make a shorter one understate the rate.
RATE_MIN_RUN_S = 2.0
#: The rate below which the optimizer gives up on a lockstep trial that no client bounded
#: [samples/s]: a twentieth of the expected rate. A lockstep trial's figures do not depend
#: on its speed, so only a loop that has stopped (its stall watch) or crawls below any
#: day's speed is cut; a quarter (500) cut 1-s verification trials on a slow day
#: (250-440 samples/s with a recorder and an observer, 2026-12-24).
LOCKSTEP_SLOWEST_STEPS_PER_S = LOCKSTEP_EXPECTED_STEPS_PER_S / 20.0
#: What a trial costs besides its samples [s]: partners found, gains set, the recording
#: closed and checked (a rig trial also waits for the bridge's discovery watch).
TRIAL_OVERHEAD_S = 30.0

_TRIAL_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


class TrialRequestError(ValueError):
    """A trial or co-design request outside its rules (the message names field and rule)."""


def validate_trial_id(trial_id: str) -> str:
    """Check that ``trial_id`` is a safe file name and return it.

    Parameters
    ----------
    trial_id : str
        The requested id.

    Returns
    -------
    str
        ``trial_id`` unchanged.

    Raises
    ------
    TrialRequestError
        Unless it is 1 to :data:`MAX_TRIAL_ID_CHARS` characters of letters, digits, ``.``,
        ``_`` and ``-``, starting with a letter or digit (no path separators, no ``..``).
    """
    if len(trial_id) > MAX_TRIAL_ID_CHARS:
        raise TrialRequestError(
            f"trial_id: at most {MAX_TRIAL_ID_CHARS} characters (got {len(trial_id)})"
        )
    if not _TRIAL_ID.fullmatch(trial_id) or ".." in trial_id:
        raise TrialRequestError(
            "trial_id: letters, digits, '.', '_' and '-' only, starting with a letter or digit, "
            f"no '..' (a file name in out_dir, not a path; got {trial_id!r})"
        )
    return trial_id


def trial_paths(out_dir: Path, trial_id: str) -> dict[str, Path]:
    """The files a trial ``trial_id`` writes, by suffix (:data:`TRIAL_FILE_SUFFIXES`)."""
    return {s: out_dir / f"{trial_id}{s}" for s in TRIAL_FILE_SUFFIXES}


def existing_trial_files(out_dir: Path, trial_id: str) -> list[Path]:
    """The files of a trial ``trial_id`` that already exist in ``out_dir`` (never overwritten)."""
    return [p for p in trial_paths(out_dir, trial_id).values() if p.exists()]


def check_new_trial_id(out_dir: Path, trial_id: str) -> str:
    """:func:`validate_trial_id`, and refuse an id whose files exist in ``out_dir``.

    Raises
    ------
    TrialRequestError
        For an unsafe name or one that would overwrite an earlier trial's files.
    """
    validate_trial_id(trial_id)
    if taken := existing_trial_files(out_dir, trial_id):
        raise TrialRequestError(
            f"trial_id: {trial_id!r} is taken ({', '.join(str(p) for p in taken)} exists; "
            "files are never overwritten): choose another id"
        )
    return trial_id


def check_duration(duration_s: float) -> float:
    """Refuse a trial longer than :data:`MAX_TRIAL_DURATION_S` [s]; returns ``duration_s``."""
    if not (math.isfinite(duration_s) and duration_s <= MAX_TRIAL_DURATION_S):
        raise TrialRequestError(
            f"duration: at most {MAX_TRIAL_DURATION_S:g} s per trial (got {duration_s:g} s)"
        )
    return duration_s


def expected_wall_s(
    duration_s: float,
    period_s: float,
    source: str = "twin",
    steps_per_s: float = LOCKSTEP_EXPECTED_STEPS_PER_S,
) -> float:
    """Expected wall time of a trial's run [s] (without :data:`TRIAL_OVERHEAD_S`).

    Parameters
    ----------
    duration_s
        The trial's duration [s].
    period_s
        The loop's period [s].
    source
        ``twin`` (lockstep: as fast as the loop exchanges samples, ``steps_per_s``) or
        ``rig`` (wall clock: the duration itself).
    steps_per_s
        The lockstep rate assumed [samples/s].
    """
    if source == "rig":
        return float(duration_s)
    return (last_sample_index(duration_s, period_ns_from_s(period_s)) + 1) / steps_per_s


def trial_timeout_s(duration_s: float, period_s: float, source: str = "twin") -> float:
    """The optimizer's own bound on a trial's run when no client gave one [s]: the samples
    at :data:`LOCKSTEP_SLOWEST_STEPS_PER_S` (a rig: the duration) plus
    :data:`TRIAL_OVERHEAD_S`. A trial that follows its length is never cut by it."""
    rate = LOCKSTEP_SLOWEST_STEPS_PER_S
    return expected_wall_s(duration_s, period_s, source, rate) + TRIAL_OVERHEAD_S


def check_starts(starts: int) -> int:
    """Refuse a multi-start count outside ``0 .. MAX_STARTS`` (0: the default)."""
    if not 0 <= starts <= MAX_STARTS:
        raise TrialRequestError(f"starts: must be 1 to {MAX_STARTS} (got {starts})")
    return starts


def floors_at_least(
    requested_gm_db: float,
    requested_pm_deg: float,
    controller_gm_db: float,
    controller_pm_deg: float,
) -> tuple[float, float, list[str]]:
    """The margin floors a push must meet: the goal's, never below the controller's.

    Parameters
    ----------
    requested_gm_db, requested_pm_deg
        The goal's floors [dB], [deg] (0: not given).
    controller_gm_db, controller_pm_deg
        The controller's floors [dB], [deg].

    Returns
    -------
    tuple
        ``(gain-margin floor [dB], phase-margin floor [deg], notes)``, ``notes`` saying which
        requested floor was raised to the controller's.
    """
    notes = []
    gm, pm = requested_gm_db or controller_gm_db, requested_pm_deg or controller_pm_deg
    if gm < controller_gm_db:
        notes.append(f"gain-margin floor {gm:g} dB raised to the controller's {controller_gm_db:g}")
        gm = controller_gm_db
    if pm < controller_pm_deg:
        notes.append(
            f"phase-margin floor {pm:g} deg raised to the controller's {controller_pm_deg:g}"
        )
        pm = controller_pm_deg
    return gm, pm, notes


@dataclass(frozen=True)
class TrialVerdict:
    """What a trial's samples say about the loop that produced them."""

    status: str
    """``"ok"``, ``"unstable"`` (diverged or persistently saturated) or ``"failed"``
    (non-finite samples)."""
    reason: str
    """Why, when not ok (empty otherwise)."""
    saturated_fraction: float
    """Fraction of samples with the command saturated [1]."""
    diverged: bool
    """The error envelope grew beyond the divergence limit."""
    divergence_limit_pa: float
    """The limit [Pa]: :func:`sftb_optimizer.design.simulate.default_divergence_limit_pa` of the
    profile (an error a hundred times the reference), the offline simulation's own."""


def trial_verdict(
    profile: ChirpProfile, e_pa: np.ndarray, saturated: np.ndarray, faults: int = 0
) -> TrialVerdict:
    """Judge a trial from its samples.

    A trial *diverged* when its error envelope (max ``|e|``) grew beyond
    :func:`~sftb_optimizer.design.simulate.default_divergence_limit_pa`: 100 times the reference's
    size, the limit at which the offline simulation calls a run diverged (a stable loop's
    error stays within a few times the reference: ``|e| <= M_s |r|``). It is *persistently
    saturated* when more than :data:`MAX_SATURATED_FRACTION` of its samples have the command
    clipped. Either makes it ``unstable``; a non-finite error makes it ``failed``.

    Parameters
    ----------
    profile : ChirpProfile
        The trial's reference.
    e_pa : numpy.ndarray
        The error per sample [Pa].
    saturated : numpy.ndarray
        Per sample, whether the command was clipped (bool).
    faults : int
        Samples answered with a fault [count] (reported with a non-finite error).

    Returns
    -------
    TrialVerdict
    """
    from sftb_optimizer.design.simulate import (
        default_divergence_limit_pa,
    )  # numba: not for the CLIs

    e = np.asarray(e_pa, dtype=float)
    sat = np.asarray(saturated, dtype=bool)
    fraction = float(np.mean(sat)) if sat.size else 0.0
    limit = default_divergence_limit_pa(profile)
    finite = np.isfinite(e)
    envelope = float(np.max(np.abs(e[finite]))) if finite.any() else math.inf
    diverged = bool(envelope > limit)
    reasons = []
    if not finite.all():
        bad = int(e.size - np.count_nonzero(finite))
        why = f"{bad} of {e.size} samples have a non-finite error"
        if faults:
            why += f" ({faults} answered with a fault)"
        return TrialVerdict("failed", why, fraction, diverged, limit)
    if diverged:
        reasons.append(
            f"diverged: max |e| {envelope:.3g} Pa exceeds {limit:.3g} Pa (100 x the reference)"
        )
    if fraction > MAX_SATURATED_FRACTION:
        reasons.append(
            f"command saturated on {fraction:.1%} of the samples (more than "
            f"{MAX_SATURATED_FRACTION:.0%})"
        )
    status = "unstable" if reasons else "ok"
    if reasons:
        reasons.append("the gains are not safe on this loop")
    return TrialVerdict(status, "; ".join(reasons), fraction, diverged, limit)


def start_violations(
    initial: dict, min_gm_db: float, min_pm_deg: float, ceilings: dict[str, float], band: str
) -> list[str]:
    """The constraints the co-design's start violates, each with by how much.

    Parameters
    ----------
    initial : dict
        :func:`sftb_optimizer.design.evaluate.evaluate_design` of the start.
    min_gm_db, min_pm_deg : float
        The margin floors [dB], [deg].
    ceilings : dict
        Parameter -> ceiling of ``max |S_p|`` on ``band``.
    band : str
        The sensitivity band of the ceilings.

    Returns
    -------
    list of str
        E.g. ``"gain margin -4.4 dB below the floor 6 dB (by 10.4 dB)"``; empty when the
        start meets every one of them.
    """
    out = []
    if not initial.get("stable", True):
        out.append("the start's loop is unstable (closed-loop poles outside the unit circle)")
    margins = initial.get("margins", {})
    gm, pm = margins.get("gain_db"), margins.get("phase_deg")
    if gm is not None and gm < min_gm_db:
        out.append(
            f"gain margin {gm:.3g} dB below the floor {min_gm_db:g} dB (by {min_gm_db - gm:.3g} dB)"
        )
    if pm is not None and pm < min_pm_deg:
        out.append(
            f"phase margin {pm:.3g} deg below the floor {min_pm_deg:g} deg "
            f"(by {min_pm_deg - pm:.3g} deg)"
        )
    sens = initial.get("max_sensitivity", {}).get(band, {})
    for name, ceiling in ceilings.items():
        value = sens.get(name)
        if value is not None and value > ceiling:
            out.append(
                f"max |S_{name}| {value:.4g} above its ceiling {ceiling:.4g} on band {band} "
                f"(by {value / ceiling - 1.0:.1%})"
            )
    return out


def rig_sample_problem(stamps_ns: np.ndarray, period_s: float) -> str:
    """What makes a rig trial's samples unfit for its figures ("" when nothing).

    A rig's samples are stamped on its sample clock (whole periods apart; a lost or skipped
    sample is a gap), so the spacing of the trial's controller states says what is missing.

    Parameters
    ----------
    stamps_ns
        The trial's sample stamps [ns], increasing.
    period_s
        The rig loop's period [s].

    Returns
    -------
    str
        E.g. ``"the rig trial lacks 301 of 501 samples (60.1 %; at most 5 %) ..."``.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    if stamps.size < 2:
        return f"the rig trial has {stamps.size} sample(s)"
    period_ns = period_s * 1e9
    periods = np.rint(np.diff(stamps) / period_ns).astype(np.int64)
    # Counted over the span, not per spacing: stamps taken on arrival (a transport without
    # a sample counter) jitter, and a late sample followed by an early one is no loss.
    expected = round((stamps[-1] - stamps[0]) / period_ns) + 1
    missing = max(expected - stamps.size, 0)
    k = int(np.argmax(periods))
    if periods[k] > MAX_GAP_PERIODS:
        return (
            f"the rig trial has a gap of {int(periods[k]) - 1} samples after "
            f"{(stamps[k] - stamps[0]) * 1e-9:.3f} s (at most {MAX_GAP_PERIODS - 1}): the loop "
            "stalled there, so its figures are not the loop's"
        )
    if missing > MAX_MISSING_FRACTION * expected:
        return (
            f"the rig trial lacks {missing} of {expected} samples ({missing / expected:.1%}; at "
            f"most {MAX_MISSING_FRACTION:.0%}): the loop did not keep its period"
        )
    return ""


def late_command_note(mcap_path: str, namespace: str) -> str:
    """What a rig trial's recording says about commands that acted late ("" when none).

    The bridge publishes each command it sent on more than a period after its sample
    (``late_command``, see :mod:`sftb_sim.bridge.node`); a prediction assumes every command
    acts one sample after its sample, so a live result with many is not the model's loop.

    Parameters
    ----------
    mcap_path
        The trial's recording.
    namespace
        The loop's namespace.

    Returns
    -------
    str
        E.g. ``"37 command(s) acted late on the rig in its recording"``, or "".
    """
    from sftb_optimizer.recording.mcap_format import McapFormatError
    from sftb_optimizer.recording.mcap_read import summarize

    topic = f"/{namespace.strip('/')}/late_command".replace("//", "/")
    try:
        counts = {t.topic: t.count for t in summarize(mcap_path).topics}
    except (McapFormatError, OSError):
        return ""
    late = counts.get(topic, 0)
    return f"{late} command(s) acted late on the rig in its recording" if late else ""


def loop_topics(namespace: str, channels: list[str]) -> list[str]:
    """The topics a trial's recording must have from its first sample: each channel's
    (``""``: the SFTB's) load_cell, command and controller_state in ``namespace``, and /clock."""
    ns = namespace.rstrip("/")
    prefixes = [f"{ns}/{c}/" if c else f"{ns}/" for c in channels]
    names = ("load_cell", "command", "controller_state")
    return ["/clock", *(p + n for p in prefixes for n in names)]


def trial_episode(received: list[tuple[int, str, float]]) -> dict[int, float]:
    """The lockstep trial's own controller states among a recording's, by stamp: those of
    the episode that starts last (:class:`~sftb_optimizer.trials.live_trial.EpisodeStates`,
    the rule by which the live trial took them). Before it the recording may hold earlier
    episodes with the same stamps (e.g. a twin held at sample 0, answered again and again),
    after its samples the watchdog's safe answer to the last one (both seen in CI).

    Parameters
    ----------
    received
        ``(stamp [ns], frame id, error [Pa])`` of the recorded states, in the order
        published.

    Returns
    -------
    dict
        Stamp [ns] -> error [Pa].
    """
    episode = EpisodeStates()
    for stamp, frame_id, error in received:
        episode.add(stamp, frame_id, error)
    return episode.states


def recording_mismatch(
    stamps_ns: np.ndarray, errors: np.ndarray, recorded: dict[int, float], topic: str
) -> str:
    """Why a recording is not the trial's ("" when it is): the states of ``topic`` it lacks
    or holds with another error than the trial's samples (``stamps_ns`` [ns], ``errors``
    [Pa]); ``recorded`` maps a stamp [ns] to the recorded error [Pa]."""
    missing = [int(s) for s in stamps_ns if int(s) not in recorded]
    differ = [int(s) for s, e in zip(stamps_ns, errors, strict=True)
              if int(s) in recorded and recorded[int(s)] != e]  # fmt: skip
    if missing or differ:
        return (
            f"the recording lacks {len(missing)} and differs in {len(differ)} of "
            f"{stamps_ns.size} controller states on {topic}"
        )
    return ""
