"""What the controller node decides per sample and per gain change (pure, no rclpy).

:class:`LoopSupervisor` wraps the PI law (:mod:`sftb_controller.pi`) with the rules the
live loop needs: the reference (a trial's chirp profile evaluated at the sample stamp, or
the latest streamed setpoint), episodes (a sample stamped 0 after later ones starts a new
trial: the PI state returns to rest), lockstep retransmissions (a recent sample again, same
stamp and value, gets the same answer and the law is not stepped twice: the twin has up to
:data:`~sftb_sim.twin_core.LOCKSTEP_MAX_IN_FLIGHT` samples out), faults (non-finite
measurement, stamp going backwards, watchdog) answered with the safe command, and gain-change
validation. In
lockstep a sample that skips stamps (k + 2 after k: a lost step) is answered normally, as
the loop must go on, but flagged with :data:`FAULT_STAMP_ORDER` and the count skipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sftb_controller.loops import chain_closed_loop_poles, closed_loop_poles
from sftb_controller.pi import PIConfig, PIController
from sftb_sim.chain import ChainModel
from sftb_sim.plant import PlantParameters
from sftb_sim.twin_core import LOCKSTEP_MAX_IN_FLIGHT, period_ns_from_s

FAULT_NONE = 0
FAULT_MEASUREMENT_TIMEOUT = 1
FAULT_NON_FINITE_MEASUREMENT = 2
FAULT_STAMP_ORDER = 3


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


def check_gains(
    kp: float,
    ki: float,
    envelope: GainEnvelope,
    plant: PlantParameters | ChainModel | None,
    period_s: float,
    delay: int,
) -> None:
    """Validate a gain pair for the live loop.

    Parameters
    ----------
    kp, ki
        Proposed gains [V/Pa], [V/(Pa*s)].
    envelope
        Allowed ranges.
    plant
        The twin's model when known, the SFTB's parameters or a channel's
        :class:`sftb_sim.chain.ChainModel`: the deployed closed loop (this period and delay)
        must then be stable. ``None`` skips that check (a rig without a model).
    period_s, delay
        The controller's actual period [s] and command delay [samples].

    Raises
    ------
    GainRejectedError
        Naming the gain and the rule it breaks; nothing is applied.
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
    if plant is not None:
        poles = (
            closed_loop_poles(plant, kp, ki, "deployed", period_s, delay)
            if isinstance(plant, PlantParameters)
            else chain_closed_loop_poles(plant, kp, ki, period_s, delay)
        )
        if not poles.stable:
            raise GainRejectedError(
                f"kp={kp:g}, ki={ki:g}: closed loop unstable at period {period_s:g} s with "
                f"{delay} sample(s) of delay (spectral radius {poles.spectral_radius:.6f} >= 1)"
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
    """

    def __init__(self, config: PIConfig, lockstep: bool = False) -> None:
        self.pi = PIController(config)
        self.lockstep = lockstep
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
        """The safe actuator value: 0 V, clipped into the command limits [V]."""
        cfg = self.pi.config
        return min(max(0.0, cfg.u_min_v), cfg.u_max_v)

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

    def reconfigure(self, config: PIConfig) -> None:
        """Apply a validated configuration (gain changes bumpless).

        A retransmitted sample still gets the answer it had (with the gains it was computed
        with): the twin may already run on the answers after it. A sample stamped 0 now
        always starts an episode, under the new gains.
        """
        self.pi.reconfigure(config)
        self._recent.pop(0, None)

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

    def on_sample(self, stamp_ns: int, pressure_pa: float) -> Outcome:
        """Answer one measurement sample.

        Parameters
        ----------
        stamp_ns
            The sample's stamp [ns] (lockstep: k * period).
        pressure_pa
            The sensed pressure [Pa].

        Returns
        -------
        Outcome
            The command and everything the controller state reports.
        """
        answered = self._recent.get(stamp_ns)
        if answered is not None and answered.measurement_pa == pressure_pa:
            return answered  # lockstep retransmission: answer again, don't step twice
        gap = self._skipped(stamp_ns)
        if not math.isfinite(pressure_pa):
            self._newest_ns = stamp_ns
            return self.fault(
                stamp_ns, FAULT_NON_FINITE_MEASUREMENT,
                f"measurement at {stamp_ns} ns is not finite ({pressure_pa})", pressure_pa,
            )  # fmt: skip
        newest = self._newest_ns
        if stamp_ns == 0 and newest is not None:
            self.reset()  # a sample stamped 0 (not a retransmission) starts a new episode
        elif newest is not None and (stamp_ns < newest or answered is not None):
            what = "went backwards" if stamp_ns < newest else "repeated with another value"
            return self.fault(
                stamp_ns, FAULT_STAMP_ORDER,
                f"measurement stamp {what} ({stamp_ns} ns after {newest} ns)", pressure_pa,
            )  # fmt: skip
        self._newest_ns = stamp_ns
        code, text = (FAULT_STAMP_ORDER, gap) if gap else (FAULT_NONE, "")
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


__all__ = [
    "FAULT_MEASUREMENT_TIMEOUT",
    "FAULT_NONE",
    "FAULT_NON_FINITE_MEASUREMENT",
    "FAULT_STAMP_ORDER",
    "GainEnvelope",
    "GainRejectedError",
    "LoopSupervisor",
    "Outcome",
    "check_gains",
]
