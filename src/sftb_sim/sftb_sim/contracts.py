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


def qualified_name(namespace: str, node: str) -> str:
    """The fully qualified name of ``node`` in ``namespace`` (``/sftb`` + ``twin``)."""
    return f"{namespace.rstrip('/')}/{node}"
