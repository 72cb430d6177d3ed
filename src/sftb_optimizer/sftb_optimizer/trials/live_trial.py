"""A live trial's samples as the controller saw them, and how a rig trial is found in the
controller's states (pure: the live-loop client collects the states, this judges them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sftb_controller.chirp import ChirpProfile
from sftb_sim.sample_time import header_stamp_ns, time_from_stamp_ns


class LiveLoopError(RuntimeError):
    """The live loop did not answer as expected (missing node, rejected request, timeout)."""


@dataclass(frozen=True)
class LiveTrial:
    """Samples of one live trial, as the controller saw them (SI units)."""

    stamps_ns: np.ndarray
    """Sample stamps [ns] (int64), ``k * period_ns``."""
    t: np.ndarray
    """Sample times [s] (stamp * 1e-9)."""
    r: np.ndarray
    """Reference [Pa]."""
    y: np.ndarray
    """Sensed pressure [Pa]."""
    e: np.ndarray
    """Error r - y [Pa]."""
    u: np.ndarray
    """Saturated command [V]."""
    saturated: np.ndarray
    """Per sample, whether the controller clipped the command (bool)."""
    faults: int
    """Samples answered with a fault (safe command)."""
    first_fault: str = ""
    """The first of them: its stamp [ns], fault code and text ("" when none)."""


class EpisodeStates:
    """The controller states of the newest lockstep episode, by stamp [ns], fed in the order
    the controller published them.

    A state's episode is its header's frame id (the twin's ``load_cell#<episode>``, which the
    controller echoes). A state stamped 0 of another episode than the one held, or stamped 0
    after later stamps of it, starts the collection over: the trial is the episode that
    starts last (an earlier episode's states come first, e.g. the controller's routine
    watchdog answer to a held twin's last sample). States of other episodes are dropped, and
    the first state per stamp is kept (a lockstep retransmission is answered again).
    """

    def __init__(self) -> None:
        self.states: dict[int, object] = {}
        self.frame_id: str | None = None

    def add(self, stamp_ns: int, frame_id: str, state: object) -> None:
        """Take one state (stamp [ns], its header's frame id, the state or its value)."""
        if stamp_ns == 0 and (frame_id != self.frame_id or self.states.keys() - {0}):
            self.states, self.frame_id = {}, frame_id
        elif frame_id != self.frame_id:
            return
        self.states.setdefault(stamp_ns, state)


def _origins(states: list, profile: ChirpProfile) -> list[int]:
    """Indices of the states that can be a rig trial's first sample: answered without a
    fault, with the profile's reference at t = 0."""
    r0 = float(profile.evaluate(0.0))
    return [i for i, m in enumerate(states) if m.fault_code == 0 and m.reference_pa == r0]


class RigProgress:
    """Whether a rig trial has ended, looking at each new controller state once: a state
    after ``duration_s`` past the first possible first sample, or a fault after it."""

    def __init__(self, profile: ChirpProfile) -> None:
        self.r0 = float(profile.evaluate(0.0))
        self.duration_ns = round(profile.duration_s * 1e9)
        self.end_ns: int | None = None
        self.seen = 0
        self.complete = False

    def update(self, states: list) -> bool:
        """Look at the states not seen yet; True if there were any."""
        new = states[self.seen :]
        self.seen = len(states)
        for m in new:
            if self.end_ns is None:
                if m.fault_code == 0 and m.reference_pa == self.r0:
                    self.end_ns = header_stamp_ns(m) + self.duration_ns
            elif m.fault_code or header_stamp_ns(m) > self.end_ns:
                self.complete = True
        return bool(new)


def rig_trial_from_states(states: list, profile: ChirpProfile) -> LiveTrial:
    """The rig trial in the controller states received since ``set_profile`` was called.

    The trial starts at the controller's first sample after the profile was set (its
    profile origin ``t0``); states that arrive after the answer but were published before
    it (another DDS writer) are skipped: the origin is the first state from which every
    state answered without a fault has exactly the profile's reference at ``stamp - t0``
    (the controller evaluates the same expression). The trial holds every state with
    ``0 <= stamp - t0 <= duration_s``; times are ``(stamp - t0) * 1e-9`` [s] and
    :attr:`LiveTrial.stamps_ns` the wall stamps.

    Raises
    ------
    LiveLoopError
        If no origin fits, or the controller reported a fault within the trial (the reason
        is its ``fault_text``).
    """
    duration_ns = round(profile.duration_s * 1e9)
    for i in _origins(states, profile):
        t0 = header_stamp_ns(states[i])
        window = [m for m in states[i:] if 0 <= header_stamp_ns(m) - t0 <= duration_ns]
        stamps = np.array([header_stamp_ns(m) for m in window], dtype=np.int64)
        if np.any(np.diff(stamps) <= 0):
            continue
        t = time_from_stamp_ns(stamps - t0)
        r = np.array([m.reference_pa for m in window])
        answered = np.array([m.fault_code == 0 for m in window])
        if np.any(answered & (r != profile.evaluate(t))):
            continue
        if not answered.all():
            bad = window[int(np.flatnonzero(~answered)[0])]
            raise LiveLoopError(
                f"the controller reported a fault {(header_stamp_ns(bad) - t0) * 1e-9:.3f} s into "
                f"the rig trial (code {bad.fault_code}): {bad.fault_text}"
            )
        return LiveTrial(
            stamps_ns=stamps,
            t=t,
            r=r,
            y=np.array([m.measurement_pa for m in window]),
            e=np.array([m.error_pa for m in window]),
            u=np.array([m.command_v for m in window]),
            saturated=np.array([bool(m.saturated) for m in window]),
            faults=0,
        )
    raise LiveLoopError(
        f"none of the {len(states)} controller states since the profile was set starts this "
        "trial's profile (is the controller in mode realtime, and was it restarted?)"
    )
