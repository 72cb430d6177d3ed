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

# --- names (every node and client takes them from here) ----------------------------------

DEFAULT_NAMESPACE = "/sftb"
"""The loop's namespace unless ``--namespace`` says otherwise (one loop per namespace)."""

TWIN_NODE = "twin"
CONTROLLER_NODE = "controller"
OPTIMIZER_NODE = "optimizer"
BRIDGE_NODE = "bridge"
"""The nodes' default names, inside the loop's namespace."""

LOAD_CELL_TOPIC = "load_cell"
"""Samples of the load cell [Pa] (sensor_msgs/FluidPressure), relative to the namespace."""
COMMAND_TOPIC = "command"
"""The controller's actuator command [V] (sftb_msgs/ActuatorCommand)."""
CONTROLLER_STATE_TOPIC = "controller_state"
"""The controller's state per answered sample (sftb_msgs/ControllerState)."""
REFERENCE_TOPIC = "reference"
"""The pressure setpoint [Pa] outside trials (sftb_msgs/Setpoint)."""
PLANT_PARAMETERS_TOPIC = "plant_parameters"
"""The SFTB twin's model, latched (sftb_msgs/PlantParameters)."""
CHAIN_PARAMETERS_TOPIC = "chain_parameters"
"""A chain twin's model per channel, latched (sftb_msgs/ChainParameters)."""
GAINS_TOPIC = "gains"
"""The gains the optimizer pushed, latched (sftb_msgs/PIGains)."""
LATE_COMMAND_TOPIC = "late_command"
"""The bridge's note of a command that reached the rig late (sensor_msgs/TimeReference)."""

RESET_SERVICE = "reset"
"""The twin's reset (sftb_msgs/ResetTwin), relative to the twin node."""
SET_PROFILE_SERVICE = "set_profile"
"""The controller's trial profile and handshake (sftb_msgs/SetProfile)."""
RUN_TRIAL_SERVICE = "run_trial"
"""The optimizer's chirp trial (sftb_msgs/RunTrial)."""
RUN_DISTURBANCE_TRIAL_SERVICE = "run_disturbance_trial"
"""The optimizer's disturbance-rejection trial (sftb_msgs/RunDisturbanceTrial)."""
OPTIMIZE_ACTION = "optimize"
"""The optimizer's co-design action (sftb_msgs/Optimize)."""

SOURCE_PARAMETER = "change_source"
"""The controller's string parameter a client sets in the same atomic call as a gain change
to name itself; the verdict's log line quotes it (DDS has no authentication: it is the
client's declaration, not a proof)."""
EXAMPLE_GAINS = (5e-8, 5e-7)
"""Gains (kp [V/Pa], ki [V/(Pa*s)]) that are safe on the default model, for examples
(GM 21.7 dB, PM 83 deg at 1e-4 s)."""


def qualified_name(namespace: str, node: str) -> str:
    """The fully qualified name of ``node`` in ``namespace`` (``/sftb`` + ``twin``)."""
    return f"{namespace.rstrip('/')}/{node}"


# --- QoS (rosutil builds the rclpy profiles from these) ----------------------------------
# Every loop topic is reliable. Sample streams are volatile keep-last; latched topics (a
# model, the pushed gains, a design) are transient-local with depth 1, so a reader that
# joins later gets the value in force.

#: History depth of the loop's sample streams (load_cell, command, controller_state,
#: /clock) [messages]: one second at the default period. A reliable KEEP_LAST writer drops
#: samples a slow reader has not acknowledged once its history is full, so the depth is
#: what lets a recorder fall behind the lockstep loop for a while and lose nothing.
SAMPLE_DEPTH = 10_000

#: Writer history of the sample streams in real time [messages]. A Fast DDS writer with a
#: history of 1000 or more stalls its process for 2-4 ms every 3 s (at each of its
#: heartbeats, measured here): 0.42 % deadline misses at 1 kHz with 10 000, 0.05 % with 300.
#: Readers keep :data:`SAMPLE_DEPTH`, which is what buffers a reader that falls behind; on
#: the loopback the writer's history only serves retransmissions.
REALTIME_WRITER_DEPTH = 200

LATCHED_DEPTH = 1
"""History of a latched topic [messages]: the value in force."""
