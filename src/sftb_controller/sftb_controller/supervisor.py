"""What the controller node decides per sample and per gain change (pure, no rclpy).

:class:`LoopSupervisor` wraps the PI law (:mod:`sftb_controller.pi`) with the rules the
live loop needs: the reference (a trial's chirp profile evaluated at the sample stamp, or
the latest streamed setpoint), episodes (a sample stamped 0 after later ones starts a new
trial: the PI state returns to rest), lockstep retransmissions (a recent sample again, same
stamp and value, gets the same answer and the law is not stepped twice: the twin has up to
:data:`~sftb_sim.contracts.LOCKSTEP_MAX_IN_FLIGHT` samples out), faults (non-finite
measurement, stamp going backwards, watchdog) answered with the safe command, and gain-change
validation. In
lockstep a sample that skips stamps (k + 2 after k: a lost step) is answered normally, as
the loop must go on, but flagged with :data:`FAULT_STAMP_ORDER` and the count skipped.

Samples are judged in context (nothing on the graph is trusted): a sample stamped more than
``max_gap_s`` (the watchdog time) after the newest one, or stamped 0 while no episode start
is armed, is dropped: no command, the law and the stamps untouched, and the next answer
carries :data:`FAULT_SAMPLE_REJECTED` with the count. An episode start is armed by the
trial's handshake (``SetProfile``: :meth:`LoopSupervisor.arm`) or by a watchdog trip (the
partner was silent: a restarted twin starts again at 0, a real-time stream may resume later).
Gains found unsafe on a new model (:meth:`LoopSupervisor.hold_safe`) make every answer the
safe command with :data:`FAULT_GAINS_UNSAFE` until gains that pass are configured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sftb_controller.analysis.loops import LoopModel
from sftb_controller.analysis.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG, loop_margins
from sftb_controller.pi import PIConfig, PIController
from sftb_sim.contracts import LOCKSTEP_MAX_IN_FLIGHT, SAFE_COMMAND_V
from sftb_sim.plant import Plant
from sftb_sim.sample_time import period_ns_from_s

# The codes of sftb_msgs/ControllerState (FAULT_ACTUATOR = 4 is the bridge's).
FAULT_NONE = 0
FAULT_MEASUREMENT_TIMEOUT = 1
FAULT_NON_FINITE_MEASUREMENT = 2
FAULT_STAMP_ORDER = 3
FAULT_GAINS_UNSAFE = 5
FAULT_SAMPLE_REJECTED = 6
FAULT_FOREIGN_PUBLISHER = 7

ENVELOPE_ONLY = "envelope only: no model known, stability and margins not checked"
"""The verdict of a gain check without a model (a rig without ``model_file``)."""


class GainRejectedError(ValueError):
    """A gain change was refused; the message says which rule and why."""


@dataclass(frozen=True)
class GainEnvelope:
    """Allowed gain ranges (inclusive) [V/Pa] for kp and [V/(Pa*s)] for ki."""

    kp_min: float = 0.0
    kp_max: float = 1e-4
    ki_min: float = 0.0
    ki_max: float = 1e-2

    @classmethod
    def from_list(cls, values: list[float]) -> GainEnvelope:
        """Build from the ROS parameter ``[kp_min, kp_max, ki_min, ki_max]``.

        Raises
        ------
        GainRejectedError
            If the list has the wrong length, non-finite or negative entries, or min > max.
        """
        if len(values) != 4:
            raise GainRejectedError(
                f"gain_envelope: must be [kp_min, kp_max, ki_min, ki_max] (got {values!r})"
            )
        env = cls(*(float(v) for v in values))
        for name, value in zip(("kp_min", "kp_max", "ki_min", "ki_max"), values, strict=True):
            if not math.isfinite(value) or value < 0.0:
                raise GainRejectedError(
                    f"gain_envelope.{name}: must be finite and >= 0 (got {value})"
                )
        if env.kp_min > env.kp_max or env.ki_min > env.ki_max:
            raise GainRejectedError(f"gain_envelope: min must be <= max (got {values!r})")
        return env

    def as_list(self) -> list[float]:
        """The ROS parameter form ``[kp_min, kp_max, ki_min, ki_max]``."""
        return [self.kp_min, self.kp_max, self.ki_min, self.ki_max]


def _db(value: float) -> str:
    return f"{value:.2f}" if math.isfinite(value) else "inf"


def check_gains(
    kp: float,
    ki: float,
    envelope: GainEnvelope,
    plant: Plant | None,
    period_s: float,
    delay: int,
    min_gain_margin_db: float = MIN_GAIN_MARGIN_DB,
    min_phase_margin_deg: float = MIN_PHASE_MARGIN_DEG,
) -> str:
    """Validate a gain pair for the live loop.

    Parameters
    ----------
    kp, ki
        Proposed gains [V/Pa], [V/(Pa*s)].
    envelope
        Allowed ranges.
    plant
        The loop's model when known (:class:`sftb_sim.plant.Plant`: the SFTB's parameters or a
        chain channel's model): the deployed closed loop (this period and delay)
        must then be stable with a gain margin >= ``min_gain_margin_db`` and a phase margin
        >= ``min_phase_margin_deg`` (:func:`sftb_controller.analysis.margins.loop_margins`).
        ``None``
        checks the envelope only (a rig without a model).
    period_s, delay
        The controller's actual period [s] and command delay [samples].
    min_gain_margin_db, min_phase_margin_deg
        The margin floors [dB], [deg].

    Returns
    -------
    str
        The verdict: the margins and the floors, or :data:`ENVELOPE_ONLY`.

    Raises
    ------
    GainRejectedError
        Naming the gain and the rule it breaks, with the figures; nothing is applied.
    """
    for name, value in (("kp", kp), ("ki", ki)):
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise GainRejectedError(f"{name}: must be a number (got {value!r})")
        if not math.isfinite(value):
            raise GainRejectedError(f"{name}: must be finite (got {value})")
        if value < 0.0:
            raise GainRejectedError(f"{name}: must be >= 0 (got {value})")
    if not envelope.kp_min <= kp <= envelope.kp_max:
        raise GainRejectedError(
            f"kp: {kp:g} is outside the gain envelope [{envelope.kp_min:g}, {envelope.kp_max:g}]"
        )
    if not envelope.ki_min <= ki <= envelope.ki_max:
        raise GainRejectedError(
            f"ki: {ki:g} is outside the gain envelope [{envelope.ki_min:g}, {envelope.ki_max:g}]"
        )
    if plant is None:
        return ENVELOPE_ONLY
    m = loop_margins(plant, kp, ki, LoopModel("deployed", period_s, delay))
    figures = (
        f"GM {_db(m.gain_db)} dB (floor {min_gain_margin_db:g} dB), PM {_db(m.phase_deg)} deg "
        f"(floor {min_phase_margin_deg:g} deg)"
    )
    where = f"at period {period_s:g} s with {delay} sample(s) of delay"
    if not m.stable:
        raise GainRejectedError(
            f"kp={kp:g}, ki={ki:g}: closed loop unstable {where} "
            f"(spectral radius {m.spectral_radius:.6f} >= 1; {figures})"
        )
    if m.gain_db < min_gain_margin_db or m.phase_deg < min_phase_margin_deg:
        which = "gain" if m.gain_db < min_gain_margin_db else "phase"
        raise GainRejectedError(
            f"kp={kp:g}, ki={ki:g}: {which} margin below the floor {where} ({figures}, "
            f"spectral radius {m.spectral_radius:.6f})"
        )
    return (
        f"kp={kp:g}, ki={ki:g}: stable {where}, {figures}, spectral radius {m.spectral_radius:.6f}"
    )


def check_command_limits(
    u_min_v: float,
    u_max_v: float,
    actuator_limits_v: tuple[float, float],
    safe_command_v: float,
) -> None:
    """Check command limits against the actuator envelope and the safe value.

    Parameters
    ----------
    u_min_v, u_max_v
        The PI's command limits [V].
    actuator_limits_v
        The hardware envelope ``(low, high)`` [V]; no client can widen it.
    safe_command_v
        The fixed safe command [V]; it must lie within the limits.

    Raises
    ------
    GainRejectedError
        Naming the limit and the rule.
    """
    low, high = actuator_limits_v
    for name, value in (("u_min", u_min_v), ("u_max", u_max_v)):
        if not low <= value <= high:
            raise GainRejectedError(
                f"{name}: {value:g} V is outside the actuator envelope [{low:g}, {high:g}] V "
                "(actuator_limits)"
            )
    if not u_min_v <= safe_command_v <= u_max_v:
        raise GainRejectedError(
            f"u_min/u_max: [{u_min_v:g}, {u_max_v:g}] V must contain the safe command "
            f"{safe_command_v:g} V (safe_command_v)"
        )


@dataclass(frozen=True, slots=True)
class Outcome:
    """The controller's answer to one sample (what the node publishes)."""

    stamp_ns: int
    reference_pa: float
    measurement_pa: float
    error_pa: float
    p_term_v: float
    i_term_v: float
    unsaturated_v: float
    command_v: float
    saturated: bool
    safe: bool
    fault_code: int
    fault_text: str
    kp: float
    """Proportional gain the answer was computed with [V/Pa]."""
    ki: float
    """Integral gain the answer was computed with [V/(Pa*s)]."""


class LoopSupervisor:
    """Per-sample logic of the controller node around a :class:`PIController`.

    Parameters
    ----------
    config
        The PI law's configuration.
    lockstep
        Samples are stamped ``k * period`` (lockstep): flag samples that skip stamps.
    safe_command_v
        The fixed safe command [V] of every fault answer (inside the command limits).
    max_gap_s
        A sample stamped more than this after the newest one is dropped [s] (the node passes
        its watchdog time: a longer silence trips the watchdog, which arms a resynchronisation).
    """

    def __init__(
        self,
        config: PIConfig,
        lockstep: bool = False,
        safe_command_v: float = SAFE_COMMAND_V,
        max_gap_s: float = math.inf,
    ) -> None:
        self.pi = PIController(config)
        self.lockstep = lockstep
        self._safe_v = float(safe_command_v)
        self._max_gap_ns = max_gap_s * 1e9
        self._armed = False  # the trial's handshake: the next stamp-0 sample starts an episode
        self._arm_used = False  # a stamp-0 sample has started an episode under the handshake
        self._arm_grace_ns = 0  # a used handshake holds while the episode is this young [ns]
        self._episode = ""  # the episode (frame id) of the newest sample answered
        self._in_flight_ns = LOCKSTEP_MAX_IN_FLIGHT * period_ns_from_s(config.period_s)
        self._resync = False  # the partner was silent: the next sample may start anywhere
        self.unsafe_reason: str | None = None  # gains found unsafe: answer safe until set
        self.foreign_reason: str | None = None  # a foreign publisher on a loop topic
        self.rejected_samples = 0  # samples dropped since start [count]
        self._pending_rejection = ""  # reported with the next answer
        self._newest_ns: int | None = None  # newest stamp answered in order (faults included)
        self.profile = None  # a ChirpProfile (sftb_controller.chirp) or None
        # Real time (the node sets it; stamps are wall times): a profile's t = 0 is the first
        # sample after it was set (its stamp [ns] in profile_origin_ns), and it ends after
        # its duration.
        self.profile_starts_at_next_sample = False
        self.profile_origin_ns: int | None = None
        self.setpoint_pa = 0.0
        # The answers to the latest stamps (retransmissions; cleared when the law is reset).
        self._recent: dict[int, Outcome] = {}

    @property
    def safe_command_v(self) -> float:
        """The fixed safe actuator command [V]."""
        return self._safe_v

    def arm(self) -> None:
        """Let the next sample stamped 0 start an episode (the trial's handshake). It holds
        until that episode moves past stamp 0: a twin that has just come up can send its own
        sample 0 just before the trial's, which then starts the episode again. When that
        sample 0 is the first this controller ever answers, it holds until the episode moves
        past the samples a twin has in flight at once (:data:`LOCKSTEP_MAX_IN_FLIGHT`): such a
        twin's samples 0 and 1 (two in flight at one sample of delay) both came after the
        handshake, and the trial's sample 0 was then dropped at every resend for 70 s."""
        self._armed, self._arm_used = True, False

    def _use_arm(self, stamp_ns: int, first_contact: bool) -> None:
        """The handshake after an answered sample: used by a stamp-0 one, spent once the
        episode it started moves on (past the in-flight samples when that stamp 0 was the
        first sample answered; an earlier episode's late samples leave it as it is)."""
        if stamp_ns == 0:
            self._arm_used = self._armed
            self._arm_grace_ns = self._in_flight_ns if first_contact else 0
        elif self._arm_used and stamp_ns > self._arm_grace_ns:
            self._armed = self._arm_used = False

    def resync(self) -> None:
        """Let the next sample start anywhere, stamp 0 or far ahead (the partner was silent
        for the watchdog time: a restarted twin, a resumed real-time stream)."""
        self._resync = True

    def set_foreign(self, reason: str | None) -> None:
        """Answer every sample with the safe command and :data:`FAULT_FOREIGN_PUBLISHER`
        while ``reason`` is set (a foreign publisher on a loop topic: the loop cannot tell
        which participant is its partner); None ends the hold, the law restarting at rest."""
        if reason is None and self.foreign_reason is not None:
            self.pi.reset()
            self._recent.clear()
            self._newest_ns = None
        self.foreign_reason = reason

    def hold_safe(self, reason: str) -> None:
        """Answer every sample with the safe command and :data:`FAULT_GAINS_UNSAFE` (the
        gains in force failed on a new model) until :meth:`reconfigure` sets checked gains."""
        self.unsafe_reason = reason

    def reference_at(self, stamp_ns: int) -> float:
        """Reference [Pa] for a sample: the trial profile at the stamp, else the setpoint.

        In lockstep the stamp is the trial time. With ``profile_starts_at_next_sample`` (real
        time: stamps are wall times) the profile's t = 0 is the first sample after it was
        set (:attr:`profile_origin_ns`) and it ends after its duration: later samples get
        the setpoint again.
        """
        if self.profile is None:
            return self.setpoint_pa
        if not self.profile_starts_at_next_sample:
            return float(self.profile.evaluate(stamp_ns * 1e-9))
        if self.profile_origin_ns is None:
            self.profile_origin_ns = stamp_ns
        t_s = (stamp_ns - self.profile_origin_ns) * 1e-9
        if t_s > self.profile.duration_s:
            self.profile, self.profile_origin_ns = None, None
            return self.setpoint_pa
        return float(self.profile.evaluate(t_s))

    def trip_is_routine(self, last_stamp_ns: int | None, period_s: float) -> bool:
        """Whether a watchdog trip after the sample stamped ``last_stamp_ns`` is the lockstep
        twin holding, not a fault (the node logs it at INFO instead of ERROR).

        In lockstep the twin publishes a trial's samples and then holds (its ``run_steps``):
        the silence after the last sample of the controller's trial profile, or after a
        sample stamped 0 (a twin reset and held at its first sample: at rest between trials,
        or before any trial), is routine. Any other silence (mid-trial, a freely running
        twin, a rig that went silent) is a fault. Before the first sample since start nothing
        was driven (the twin, the bridge or the rig is not up yet): routine in either mode.
        The safe command is the same either way.

        Parameters
        ----------
        last_stamp_ns
            Stamp of the last sample answered [ns] (None: none yet).
        period_s
            The loop's period [s].
        """
        if last_stamp_ns is None:
            return True
        if not self.lockstep:
            return False
        if last_stamp_ns == 0:
            return True
        if self.profile is None:
            return False
        end_ns = round(self.profile.duration_s * 1e9)
        return last_stamp_ns >= end_ns - period_ns_from_s(period_s) // 2

    def reconfigure(self, config: PIConfig) -> None:
        """Apply a validated configuration (gain changes bumpless).

        A retransmitted sample still gets the answer it had (with the gains it was computed
        with): the twin may already run on the answers after it. A sample stamped 0 now
        always starts an episode, under the new gains.
        """
        self.pi.reconfigure(config)
        self._recent.pop(0, None)
        if self.unsafe_reason is not None:  # leaving the safe hold: the law starts at rest
            self.unsafe_reason = None
            self.pi.reset()
            self._recent.clear()
            self._newest_ns = None

    def fault(self, stamp_ns: int, code: int, text: str, measurement: float = math.nan) -> Outcome:
        """The safe answer with a fault; the PI state is left untouched.

        Parameters
        ----------
        stamp_ns
            Stamp to answer with [ns].
        code, text
            Fault code (``FAULT_*``) and reason.
        measurement
            The offending measurement [Pa], if any.
        """
        u, cfg = self.safe_command_v, self.pi.config
        return Outcome(
            stamp_ns, self.reference_at(stamp_ns), measurement, math.nan, 0.0,
            self.pi.integral_v, u, u, False, True, code, text, cfg.kp, cfg.ki,
        )  # fmt: skip

    def on_sample(self, stamp_ns: int, pressure_pa: float, episode: str = "") -> Outcome | None:
        """Answer one measurement sample.

        Parameters
        ----------
        stamp_ns
            The sample's stamp [ns] (lockstep: k * period).
        pressure_pa
            The sensed pressure [Pa].
        episode
            The sample's episode (the twin's frame id, ``load_cell#<n>``): a sample is a
            retransmission only within the episode of the one answered (a trial reseeded
            with the twin's start-up seed repeats that episode's first samples exactly).

        Returns
        -------
        Outcome or None
            The command and everything the controller state reports; None when the sample
            is dropped (no answer; the next answer reports it).
        """
        answered = self._recent.get(stamp_ns)
        held = self.unsafe_reason is not None or self.foreign_reason is not None
        same = episode == self._episode
        if answered is not None and answered.measurement_pa == pressure_pa and same and not held:
            return answered  # lockstep retransmission: answer again, don't step twice
        newest = self._newest_ns
        restart = newest is not None and (stamp_ns == 0 or stamp_ns - newest > self._max_gap_ns)
        # Stamp 0 again after an answer that was not stepped (a safe hold's, a fault's, one
        # forgotten at a gain change): the partner may not have taken it and sends it again,
        # so it starts the episode as a first stamp 0 does (dropping it stalled the loop).
        again = stamp_ns == 0 and newest == 0 and answered is None
        if restart and not (self._resync or again or (self._armed and stamp_ns == 0)):
            self.rejected_samples += 1
            why = (
                "stamped 0 without a trial's handshake (not an episode start)"
                if stamp_ns == 0
                else f"{(stamp_ns - newest) * 1e-9:g} s after the newest sample ({newest} ns)"
            )
            self._pending_rejection = (
                f"dropped a sample stamped {stamp_ns} ns, {why}; "
                f"{self.rejected_samples} dropped since start"
            )
            return None
        self._episode = episode
        if held:  # retransmissions included: the answers given before are not safe now
            self._newest_ns = stamp_ns if restart else max(stamp_ns, newest or 0)
            self._use_arm(stamp_ns, newest is None)
            self._resync = False
            if self.foreign_reason is not None:
                return self.fault(
                    stamp_ns, FAULT_FOREIGN_PUBLISHER, self.foreign_reason, pressure_pa
                )
            return self.fault(stamp_ns, FAULT_GAINS_UNSAFE, self.unsafe_reason, pressure_pa)
        gap = self._skipped(stamp_ns)
        if not math.isfinite(pressure_pa):
            self._newest_ns = stamp_ns
            return self.fault(
                stamp_ns, FAULT_NON_FINITE_MEASUREMENT,
                f"measurement at {stamp_ns} ns is not finite ({pressure_pa})", pressure_pa,
            )  # fmt: skip
        if restart:
            armed, used = self._armed, self._arm_used
            self.reset()  # a new episode (stamp 0, handshake) or a resynchronised stream
            self._armed, self._arm_used = armed, used
            gap = ""
        elif newest is not None and (stamp_ns < newest or answered is not None):
            what = "went backwards" if stamp_ns < newest else "repeated with another value"
            return self.fault(
                stamp_ns, FAULT_STAMP_ORDER,
                f"measurement stamp {what} ({stamp_ns} ns after {newest} ns)", pressure_pa,
            )  # fmt: skip
        self._newest_ns = stamp_ns
        self._use_arm(stamp_ns, newest is None)
        self._resync = False
        code, text = (FAULT_STAMP_ORDER, gap) if gap else (FAULT_NONE, "")
        if self._pending_rejection:
            code, text = (
                FAULT_SAMPLE_REJECTED,
                "; ".join(filter(None, (self._pending_rejection, gap))),
            )
            self._pending_rejection = ""
        ref = self.reference_at(stamp_ns)
        err = ref - pressure_pa
        s, cfg = self.pi.step(err), self.pi.config
        out = Outcome(
            stamp_ns, ref, pressure_pa, err, s.p_term, s.i_term, s.unsaturated, s.command,
            s.saturated, False, code, text, cfg.kp, cfg.ki,
        )  # fmt: skip
        self._recent[stamp_ns] = out
        if len(self._recent) > LOCKSTEP_MAX_IN_FLIGHT:
            del self._recent[min(self._recent)]
        return out

    def _skipped(self, stamp_ns: int) -> str:
        """Lockstep: the reason when ``stamp_ns`` skips samples after the newest one, else ""."""
        newest = self._newest_ns
        if not self.lockstep or newest is None or stamp_ns <= newest:
            return ""
        period_ns = period_ns_from_s(self.pi.config.period_s)
        skipped = -(-(stamp_ns - newest) // period_ns) - 1  # whole periods missed
        if skipped <= 0:
            return ""
        return (
            f"measurement stamp skipped {skipped} sample(s) ({stamp_ns} ns after {newest} ns "
            f"at period {period_ns} ns)"
        )

    def reset(self) -> None:
        """Return the law to rest and forget the answers given."""
        self.pi.reset()
        self._recent.clear()
        self._newest_ns = None
        self._armed = self._resync = self._arm_used = False


__all__ = [
    "ENVELOPE_ONLY",
    "FAULT_FOREIGN_PUBLISHER",
    "FAULT_GAINS_UNSAFE",
    "FAULT_MEASUREMENT_TIMEOUT",
    "FAULT_NONE",
    "FAULT_NON_FINITE_MEASUREMENT",
    "FAULT_SAMPLE_REJECTED",
    "FAULT_STAMP_ORDER",
    "GainEnvelope",
    "GainRejectedError",
    "LoopSupervisor",
    "Outcome",
    "check_command_limits",
    "check_gains",
]
