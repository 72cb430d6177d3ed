"""Contracts shared by every node and client: actuator limits, the safe value, loop timing.

Pure constants, no rclpy. A value defined here is defined nowhere else; nodes expose the
actuator ones as read-only parameters and refuse anything outside them.
"""

from __future__ import annotations

ACTUATOR_LIMITS_V: tuple[float, float] = (-10.0, 10.0)
"""The actuator's hardware envelope [V] (the SFTB's amplifier input): no client can widen it.

Every command limit (``u_min``/``u_max``) must lie inside it; the twin and the bridge clip and
count commands outside it."""

SAFE_COMMAND_V = 0.0
"""The safe actuator command [V] that every watchdog and fault path sends (inside the
envelope)."""

DEFAULT_PERIOD_S = 1e-4
"""The loop's default sample period [s] (the thesis's Ts)."""

DEFAULT_DELAY = 1
"""The loop's default command delay [samples] (the deployed loop: one sample)."""

LOCKSTEP_MAX_IN_FLIGHT = 8
"""Lockstep: at most this many samples out without their command [count] (the twin publishes
sample k + 1 as soon as ``u_{k-d}`` is in, so up to ``min(d + 1, this)`` samples are in flight
and resent while unanswered); the controller answers retransmissions of that many recent
samples."""
