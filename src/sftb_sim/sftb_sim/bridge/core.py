"""Pure logic of the rig bridge: validation, counters and watchdogs (no rclpy, no I/O).

The node feeds :class:`BridgeCore` with what the transport received (:class:`Reading`) and
with the controller's commands, and passes the wall time [s] of a monotonic clock with
every call; the core answers what to publish and what to send, and keeps the counters.
It is not thread-safe: the node serialises calls with a lock.

Stamps.  A sample that carries the rig's sequence number (the UDP datagram's counter, a CAN
frame's counter field) is stamped on the rig's sample clock, not on its arrival:
``stamp = anchor + n * period`` with ``n`` the sequence numbers since the anchor (lost ones
included, so a lost sample is a gap of whole periods in the stamps, never a shifted
sample).  The anchor is the first sample's arrival [ns, the node clock], moved earlier
whenever a sample arrives before its grid time (a sample is never stamped after it
arrived: the first ones may have queued in the socket while the bridge started), and
re-taken at a sequence reset, after the rig was silent, and when a sample arrives more than
the rig watchdog time after its grid time (the rig's clock or period is not the bridge's
``period``: counted in ``stamp_resyncs``).  Samples without a sequence number are stamped
on arrival.

Watchdogs.  A *sample* is a reading that passed every check (well-formed, in sequence,
finite, within ``[p_min, p_max]``); garbage does not feed the rig watchdog.  With no sample
for ``rig_watchdog_periods`` periods the fault :attr:`Fault.RIG_SILENT` becomes active;
with no finite command for ``command_watchdog_periods`` periods (the controller is dead or
sends garbage) :attr:`Fault.CONTROLLER_SILENT`.  Both are armed from the start.  While a
fault is active the actuator is held at the safe value: :meth:`BridgeCore.check` returns
the safe command when the fault trips and again every watchdog time, and every command of
the controller is replaced by it while the rig is silent.  The next sample (or command)
clears the fault and normal operation resumes.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from sftb_sim.bridge.codec import Calibration, Reading, Status
from sftb_sim.contracts import ACTUATOR_LIMITS_V, SAFE_COMMAND_V

__all__ = ["COUNTERS", "BridgeCore", "Fault", "FaultChange", "Outgoing", "SequenceTracker"]

#: Every counter of :meth:`BridgeCore.stats`, in log order [count].
COUNTERS = (
    "samples",  # valid samples returned for publication
    *(s.value for s in Status if s is not Status.OK),  # transport-level rejects
    "non_finite",  # NaN/inf reading (or its pressure)
    "out_of_range",  # pressure outside [p_min, p_max]
    "duplicate",  # sequence number repeated
    "out_of_order",  # sequence number behind the latest (late datagram)
    "samples_lost",  # gaps in the sequence numbers
    "sequence_resets",  # sender restarted its sequence
    "stamp_resyncs",  # sample far behind its grid time: stamps re-anchored at its arrival
    "read_errors",  # the transport failed to read
    "commands",  # commands received from the controller
    "commands_rejected",  # non-finite command
    "commands_outside_envelope",  # command outside ACTUATOR_LIMITS_V, clipped into it
    "commands_clipped",  # command clipped to the raw range
    "commands_forwarded",  # controller commands sent to the rig
    "commands_overridden",  # replaced by the safe value (rig silent)
    "safe_commands",  # safe values sent by the bridge itself
    "late_commands",  # answered more than one period after their sample's stamp
    "send_errors",  # the transport failed to send
    "rig_timeouts",  # times the rig watchdog tripped
    "command_timeouts",  # times the command watchdog tripped
)


class Fault(enum.StrEnum):
    """Faults the bridge detects itself."""

    RIG_SILENT = "rig_silent"
    CONTROLLER_SILENT = "controller_silent"


@dataclass(frozen=True)
class Outgoing:
    """A command to send to the rig.

    Parameters
    ----------
    raw : float
        Value [raw units], within the calibration's raw range.
    safe : bool
        True for a safe value: the bridge's own (watchdog, shutdown) or a command the
        controller marked safe.
    """

    raw: float
    safe: bool


@dataclass(frozen=True)
class FaultChange:
    """A fault becoming active or clearing, with the text to log; ``routine`` when it is
    not a fault of the loop (no command yet since start: the controller is not up yet),
    logged at INFO instead of ERROR."""

    fault: Fault
    active: bool
    message: str
    routine: bool = False


class SequenceTracker:
    """Classifies a sender's 32-bit sample counter (wraps around at 2**32).

    Parameters
    ----------
    reorder_window : int
        A number at most this far behind the latest is a late datagram (dropped); further
        behind, the sender restarted and the number becomes the new baseline (at most a
        quarter of ``modulus``).
    modulus : int
        The counter wraps here: ``2**32`` (UDP), ``2**bits`` for a CAN frame's counter.
    """

    def __init__(self, reorder_window: int = 64, modulus: int = 1 << 32) -> None:
        self.MODULUS = int(modulus)
        self.reorder_window = min(int(reorder_window), self.MODULUS // 4)
        self.last: int | None = None

    def reset(self) -> None:
        """Accept the next number, whatever it is, as the new baseline."""
        self.last = None

    def update(self, sequence: int) -> tuple[str, int]:
        """Classify ``sequence``.

        Returns
        -------
        verdict : str
            ``"first"`` (accept: the first number, or the first after :meth:`reset`),
            ``"next"`` (accept), ``"duplicate"`` or ``"out_of_order"`` (drop), ``"reset"``
            (accept: the sender restarted).
        lost : int
            Numbers skipped since the previous accepted one (``"next"`` only) [count].
        """
        sequence %= self.MODULUS
        last, self.last = self.last, sequence
        if last is None:
            return "first", 0
        ahead = (sequence - last) % self.MODULUS
        if ahead == 0:
            return "duplicate", 0
        if ahead < self.MODULUS // 2:
            return "next", ahead - 1
        if self.MODULUS - ahead <= self.reorder_window:
            self.last = last  # a late datagram does not move the baseline back
            return "out_of_order", 0
        return "reset", 0


class BridgeCore:
    """Validation, counters and watchdogs of the bridge.

    Parameters
    ----------
    calibration : Calibration
        Raw <-> SI conversion and ranges (command range already narrowed to the wire).
    period_s : float
        Nominal sample period of the rig [s] (the controller period).
    rig_watchdog_periods, command_watchdog_periods : int
        Watchdog times [periods], >= 1.
    safe_command_v : float
        The actuator's safe value [V]: inside :data:`~sftb_sim.contracts.ACTUATOR_LIMITS_V`
        and mapping into the raw range without clipping.
    start_s : float
        Monotonic time at start [s]: both watchdogs count from here.
    sequence_modulus : int
        Where the rig's sample counter wraps (see :class:`SequenceTracker`).

    Raises
    ------
    ValueError
        If a setting is out of its domain.
    """

    def __init__(
        self,
        calibration: Calibration,
        period_s: float,
        rig_watchdog_periods: int = 20,
        command_watchdog_periods: int = 20,
        safe_command_v: float = SAFE_COMMAND_V,
        start_s: float = 0.0,
        sequence_modulus: int = 1 << 32,
    ) -> None:
        period_s = float(period_s)
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period: must be finite and > 0 s (got {period_s!r})")
        for name, n in (
            ("watchdog_periods", rig_watchdog_periods),
            ("command_watchdog_periods", command_watchdog_periods),
        ):
            if isinstance(n, bool) or int(n) != n or n < 1:
                raise ValueError(f"{name}: must be an integer >= 1 (got {n!r})")
        if not math.isfinite(safe_command_v):
            raise ValueError(f"safe_command_v: must be finite (got {safe_command_v!r})")
        lo_v, hi_v = ACTUATOR_LIMITS_V
        if not lo_v <= safe_command_v <= hi_v:
            raise ValueError(
                f"safe_command_v: {safe_command_v:g} V is outside the actuator envelope "
                f"[{lo_v:g}, {hi_v:g}] V"
            )
        safe_raw, clipped = calibration.command_raw(float(safe_command_v))
        if clipped:
            raise ValueError(
                f"safe_command_v: {safe_command_v:g} V maps outside the command range "
                f"[{calibration.command_raw_min:g}, {calibration.command_raw_max:g}] raw"
            )
        self.calibration = calibration
        self.period_s = period_s
        self.rig_watchdog_s = int(rig_watchdog_periods) * period_s
        self.command_watchdog_s = int(command_watchdog_periods) * period_s
        self.safe = Outgoing(safe_raw, True)
        self.sequence = SequenceTracker(modulus=sequence_modulus)
        self._counts = dict.fromkeys(COUNTERS, 0)
        self._active: set[Fault] = set()
        self._changes: list[FaultChange] = []
        self._last_sample_s = self._last_command_s = float(start_s)
        self._last_safe_s = -math.inf
        self._command_seen = False  # a law's command ever arrived (else silence is routine)
        self._sample_seen = False  # a valid sample ever arrived (else the rig is not up yet)
        self._latency_sum_s = 0.0
        self._latency_n = 0
        self._latency_max_s = 0.0
        self.period_ns = max(1, round(period_s * 1e9))
        self._index: int | None = None  # sequence numbers since the anchor (None: on arrival)
        self._anchor_ns: int | None = None  # node-clock time of index 0 (None: take the next)
        self._stamp_lag_max_s = 0.0

    # --- state ------------------------------------------------------------------------------

    def arm(self, now_s: float) -> None:
        """Restart both watchdog times from monotonic time ``now_s`` [s] (the rig opened)."""
        self._last_sample_s = self._last_command_s = float(now_s)

    @property
    def faults(self) -> frozenset[Fault]:
        """The active faults."""
        return frozenset(self._active)

    def _set(self, fault: Fault, active: bool, message: str, routine: bool = False) -> None:
        if (fault in self._active) == active:
            return
        if active:
            self._active.add(fault)
        else:
            self._active.discard(fault)
        self._changes.append(FaultChange(fault, active, message, routine))

    def drain_changes(self) -> list[FaultChange]:
        """Fault changes since the previous call, oldest first (for the log)."""
        changes, self._changes = self._changes, []
        return changes

    def stats(self) -> dict[str, int | float | list[str]]:
        """Every counter of :data:`COUNTERS` [count], the active faults and the latency.

        ``latency_mean_s`` and ``latency_max_s`` [s] are the delays between a sample's
        stamp and the arrival of the controller's command answering it; ``stamp_lag_max_s``
        [s] the largest delay from a sequenced sample's stamp to its arrival.
        """
        out: dict[str, int | float | list[str]] = dict(self._counts)
        out["faults"] = sorted(f.value for f in self._active)
        out["latency_mean_s"] = self._latency_sum_s / self._latency_n if self._latency_n else 0.0
        out["latency_max_s"] = self._latency_max_s
        out["stamp_lag_max_s"] = self._stamp_lag_max_s
        return out

    @staticmethod
    def format_stats(stats: dict[str, int | float | list[str]]) -> str:
        """One log line ``name=value ...`` of :meth:`stats` (faults comma-separated)."""
        parts = []
        for name, value in stats.items():
            if isinstance(value, list):
                value = ",".join(value) or "none"
            elif isinstance(value, float):
                value = f"{value:.3g}"
            parts.append(f"{name}={value}")
        return " ".join(parts)

    def count(self, counter: str) -> None:
        """Add one to ``counter`` (``read_errors`` or ``send_errors``, reported by the node)."""
        if counter not in ("read_errors", "send_errors"):
            raise KeyError(f"{counter}: not a transport error counter")
        self._counts[counter] += 1

    # --- samples ----------------------------------------------------------------------------

    def on_reading(self, reading: Reading, now_s: float) -> float | None:
        """Validate one reading from the transport.

        Parameters
        ----------
        reading : Reading
            What the transport made of a frame or datagram.
        now_s : float
            Monotonic time of its arrival [s].

        Returns
        -------
        float or None
            The pressure to publish [Pa] (finite, within ``[p_min, p_max]``), or None when
            the reading was rejected (and counted).
        """
        if reading.status is not Status.OK:
            self._counts[reading.status.value] += 1
            return None
        if reading.sequence is None:
            self._index = None
        else:
            if Fault.RIG_SILENT in self._active:
                self.sequence.reset()
            verdict, lost = self.sequence.update(reading.sequence)
            if verdict in ("duplicate", "out_of_order"):
                self._counts[verdict] += 1
                return None
            if verdict == "reset":
                self._counts["sequence_resets"] += 1
            self._counts["samples_lost"] += lost
            if verdict == "next" and self._index is not None:
                self._index += lost + 1
            else:  # the first number, a restarted sender, or after silence: a new anchor
                self._index, self._anchor_ns = 0, None
        pressure = self.calibration.pressure_pa(reading.raw)
        if not (math.isfinite(reading.raw) and math.isfinite(pressure)):
            self._counts["non_finite"] += 1
            return None
        if not self.calibration.pressure_valid(pressure):
            self._counts["out_of_range"] += 1
            return None
        self._counts["samples"] += 1
        self._last_sample_s = now_s
        self._sample_seen = True
        self._set(Fault.RIG_SILENT, False, "samples from the rig resumed: watchdog cleared")
        return pressure

    def sample_stamp_ns(self, arrival_ns: int) -> int:
        """The stamp of the sample :meth:`on_reading` just accepted (see the module docstring).

        Parameters
        ----------
        arrival_ns : int
            Its arrival on the node's clock [ns].

        Returns
        -------
        int
            ``anchor + n * period`` [ns] for a sequenced sample, else ``arrival_ns``.
        """
        arrival_ns = int(arrival_ns)
        if self._index is None:
            return arrival_ns
        grid_ns = arrival_ns - self._index * self.period_ns  # index 0's time, were it on time
        if self._anchor_ns is not None and grid_ns - self._anchor_ns > self.rig_watchdog_s * 1e9:
            self._counts["stamp_resyncs"] += 1
            self._anchor_ns = None
        if self._anchor_ns is None or grid_ns < self._anchor_ns:
            self._anchor_ns = grid_ns
        stamp_ns = self._anchor_ns + self._index * self.period_ns
        self._stamp_lag_max_s = max(self._stamp_lag_max_s, (arrival_ns - stamp_ns) * 1e-9)
        return stamp_ns

    # --- commands ---------------------------------------------------------------------------

    def on_command(
        self,
        command_v: float,
        now_s: float,
        latency_s: float | None = None,
        safe: bool = False,
    ) -> Outgoing | None:
        """Validate and convert one command of the controller.

        Parameters
        ----------
        command_v : float
            The controller's command [V].
        now_s : float
            Monotonic time of its arrival [s].
        latency_s : float, optional
            Arrival time minus the stamp of the sample it answers [s] (node clock).
        safe : bool
            The controller marked it as its safe value (its own fault handling).

        Returns
        -------
        Outgoing or None
            What to send to the rig (the safe value while the rig is silent), or None
            when the command is not finite (counted, not sent). A command outside the
            actuator envelope (:data:`~sftb_sim.contracts.ACTUATOR_LIMITS_V`) is clipped into
            it and counted, whatever limits the controller was given.
        """
        self._counts["commands"] += 1
        if latency_s is not None and math.isfinite(latency_s):
            self._latency_sum_s += latency_s
            self._latency_n += 1
            self._latency_max_s = max(self._latency_max_s, latency_s)
            if latency_s > self.period_s:
                self._counts["late_commands"] += 1
        if not math.isfinite(command_v):
            self._counts["commands_rejected"] += 1
            return None
        self._last_command_s = now_s
        # A controller that only ever sent its safe value has not run its law on this rig
        # yet (its watchdog tripped before the rig's samples came): its silence is routine.
        self._command_seen = self._command_seen or not safe
        self._set(Fault.CONTROLLER_SILENT, False, "commands resumed: watchdog cleared")
        if Fault.RIG_SILENT in self._active:
            self._counts["commands_overridden"] += 1
            return self.safe_command(now_s)
        lo_v, hi_v = ACTUATOR_LIMITS_V
        if not lo_v <= command_v <= hi_v:
            self._counts["commands_outside_envelope"] += 1
            command_v = min(max(float(command_v), lo_v), hi_v)
        raw, clipped = self.calibration.command_raw(float(command_v))
        if clipped:
            self._counts["commands_clipped"] += 1
        self._counts["commands_forwarded"] += 1
        return Outgoing(raw, bool(safe))

    def safe_command(self, now_s: float) -> Outgoing:
        """The safe value, counted as sent by the bridge (watchdog or shutdown)."""
        self._counts["safe_commands"] += 1
        self._last_safe_s = now_s
        return self.safe

    # --- watchdogs --------------------------------------------------------------------------

    def check(self, now_s: float) -> Outgoing | None:
        """Run both watchdogs at monotonic time ``now_s`` [s].

        Returns
        -------
        Outgoing or None
            The safe command when a watchdog trips, and again every watchdog time while a
            fault is active; else None.
        """
        rig = self._watch(
            Fault.RIG_SILENT, "rig_timeouts", "sample", "the rig",
            now_s - self._last_sample_s, self.rig_watchdog_s, self._sample_seen,
        )  # fmt: skip
        law = self._watch(
            Fault.CONTROLLER_SILENT, "command_timeouts", "command", "the controller",
            now_s - self._last_command_s, self.command_watchdog_s, self._command_seen,
        )  # fmt: skip
        tripped = rig or law
        repeat_s = min(self.rig_watchdog_s, self.command_watchdog_s)
        if tripped or (self._active and now_s - self._last_safe_s >= repeat_s):
            return self.safe_command(now_s)
        return None

    def _watch(
        self,
        fault: Fault,
        count: str,
        what: str,
        source: str,
        silent_s: float,
        watchdog_s: float,
        seen: bool,
    ) -> bool:
        """Trip one watchdog: ``fault`` when ``source`` sent no ``what`` for ``watchdog_s``.

        Parameters
        ----------
        fault
            The watchdog's fault (not raised again while active).
        count
            Its counter in the counts.
        what, source
            What is awaited and from whom, for the message (e.g. ``"sample"``, ``"the rig"``).
        silent_s
            Time since the last one arrived [s].
        watchdog_s
            The watchdog time [s].
        seen
            Whether one ever arrived; if not, the silence is routine (start-up).

        Returns
        -------
        bool
            Whether the watchdog tripped now.
        """
        if fault in self._active or not silent_s >= watchdog_s:  # (as written, NaN: no trip)
            return False
        self._counts[count] += 1
        self._set(
            fault,
            True,
            f"no {what} from {source} for {watchdog_s:g} s: actuator commanded to its safe "
            f"value ({self.safe.raw:g} raw)"
            + ("" if seen else f"; no {what} received yet since start"),
            routine=not seen,
        )
        return True
