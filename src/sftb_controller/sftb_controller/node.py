"""``sftb-controller``: the PI law as a ROS node (thin adapter over the pure cores).

Subscribes ``load_cell`` (sensor_msgs/FluidPressure), ``reference`` (sftb_msgs/Setpoint)
and the twin's model, ``plant_parameters`` (SFTB) or ``chain_parameters`` (one channel of a
chain rig such as the RFTB; both latched); publishes ``command`` (sftb_msgs/ActuatorCommand) and
``controller_state``; serves ``~/set_profile`` (sftb_msgs/SetProfile: the chirp of the
next lockstep trial, evaluated at each sample's stamp, so the loop never waits on a
stream). Gains arrive as the parameters ``kp`` and ``ki`` (set both at once with
``sftb-gains set``); every change is validated and either applied bumplessly or rejected
with the reason, and logged either way.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from sftb_controller.pi import ANTI_WINDUP_MODES, PIConfig, PIConfigError
from sftb_controller.supervisor import (
    FAULT_MEASUREMENT_TIMEOUT,
    GainEnvelope,
    GainRejectedError,
    LoopSupervisor,
    Outcome,
    check_gains,
)
from sftb_sim.rosutil import (
    reject_unknown_parameters,
    run_node,
    sample_qos,
    sample_writer_qos,
    watchdog_check_period,
)

#: Parameters a user can change while the node runs (the rest are fixed at start).
LIVE_PARAMETERS = ("kp", "ki", "u_min", "u_max", "anti_windup", "tracking_time")
#: A client names itself by setting this string parameter in the same atomic call as the
#: change; the log line of the verdict quotes it (DDS has no authentication: it is the
#: client's declaration, not a proof).
SOURCE_PARAMETER = "change_source"
MODES = ("lockstep", "realtime")
#: Lockstep time is simulated: the watchdog then waits at least this long in wall time [s].
LOCKSTEP_WATCHDOG_FLOOR_S = 0.5


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-controller``."""
    parser = argparse.ArgumentParser(
        prog="sftb-controller",
        description="PI controller node of the SFTB loop. Parameters are ROS parameters: "
        "pass them as --ros-args -p kp:=1e-6 -p ki:=1e-5 (or --params-file FILE). "
        "Parameters: kp [V/Pa], ki [V/(Pa s)], period [s], delay [samples], u_min/u_max [V], "
        f"anti_windup {'|'.join(ANTI_WINDUP_MODES)}, tracking_time [s] (0: Kp/Ki), "
        "watchdog_periods, gain_envelope [kp_min, kp_max, ki_min, ki_max], "
        f"mode {'|'.join(MODES)}, check_stability.",
    )
    parser.add_argument("--namespace", default="/sftb", help="node namespace (default /sftb)")
    parser.add_argument("--name", default="controller", help="node name (default controller)")
    return parser


class ControllerNode:
    """The ROS side of the controller: parameters, topics, watchdog."""

    def __init__(self, name: str, namespace: str) -> None:
        import rclpy.node
        from rcl_interfaces.msg import ParameterDescriptor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import FluidPressure

        from sftb_msgs.msg import (
            ActuatorCommand,
            ChainParameters,
            ControllerState,
            PlantParameters,
            Setpoint,
        )
        from sftb_msgs.srv import SetProfile

        self.node = node = rclpy.node.Node(name, namespace=namespace)
        fixed = ParameterDescriptor(read_only=True)
        defaults = {
            "kp": 0.0, "ki": 0.0, "period": 1e-4, "delay": 1, "u_min": -10.0, "u_max": 10.0,
            "anti_windup": "none", "tracking_time": 0.0, "watchdog_periods": 20,
            "gain_envelope": GainEnvelope().as_list(), "mode": "lockstep", "check_stability": True,
            SOURCE_PARAMETER: "",
        }  # fmt: skip
        p = {
            name: node.declare_parameter(
                name, value, None if name in (*LIVE_PARAMETERS, SOURCE_PARAMETER) else fixed
            ).value
            for name, value in defaults.items()
        }
        self.mode = p["mode"]
        if self.mode not in MODES:
            raise SystemExit(f"sftb-controller: mode: must be one of {MODES} (got {self.mode!r})")
        self.period_s = float(p["period"])
        self.delay = int(p["delay"])
        if self.delay < 0:
            raise SystemExit(f"sftb-controller: delay: must be >= 0 (got {self.delay})")
        try:
            self.envelope = GainEnvelope.from_list(list(p["gain_envelope"]))
            config = self._config_from(p)
            check_gains(config.kp, config.ki, self.envelope, None, self.period_s, self.delay)
        except (PIConfigError, GainRejectedError) as exc:
            raise SystemExit(f"sftb-controller: {exc}") from None
        self.check_stability = bool(p["check_stability"])
        self.plant = None  # the twin's model: PlantParameters or a chain channel's ChainModel
        self._chain_text: str | None = None  # YAML text of the chain description parsed last
        self.sup = LoopSupervisor(config, lockstep=self.mode == "lockstep")
        self.sup.profile_starts_at_next_sample = self.mode == "realtime"
        self.deadline_misses = 0
        self.last_sample_wall = time.monotonic()
        if int(p["watchdog_periods"]) < 1:
            raise SystemExit(
                f"sftb-controller: watchdog_periods: must be >= 1 (got {p['watchdog_periods']})"
            )
        self.watchdog_s = int(p["watchdog_periods"]) * self.period_s
        if self.mode == "lockstep":
            self.watchdog_s = max(self.watchdog_s, LOCKSTEP_WATCHDOG_FLOOR_S)
        self.tripped = False
        self._last_header = None

        reliable = sample_qos()
        out = sample_writer_qos(self.mode == "realtime")
        latched = QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        self._out_msgs = (ActuatorCommand(), ControllerState())
        self.pub_command = node.create_publisher(ActuatorCommand, "command", out)
        self.pub_state = node.create_publisher(ControllerState, "controller_state", out)
        node.create_subscription(FluidPressure, "load_cell", self._on_load_cell, reliable)
        node.create_subscription(Setpoint, "reference", self._on_setpoint, reliable)
        node.create_service(SetProfile, "~/set_profile", self._on_set_profile)
        node.create_subscription(PlantParameters, "plant_parameters", self._on_plant, latched)
        node.create_subscription(ChainParameters, "chain_parameters", self._on_chain, latched)
        reject_unknown_parameters(node)
        node.add_on_set_parameters_callback(self._on_set_parameters)
        node.create_timer(watchdog_check_period(self.watchdog_s), self._watchdog)
        node.get_logger().info(
            f"controller up: mode {self.mode}, period {self.period_s:g} s, delay {self.delay}, "
            f"kp {config.kp:g}, ki {config.ki:g}, envelope {self.envelope.as_list()}, "
            f"watchdog {self.watchdog_s:g} s"
        )

    # --- parameters -------------------------------------------------------------------------

    def _config_from(self, values: dict) -> PIConfig:
        tt = float(values["tracking_time"])
        return PIConfig(
            kp=values["kp"],
            ki=values["ki"],
            period_s=self.period_s,
            u_min_v=values["u_min"],
            u_max_v=values["u_max"],
            anti_windup=values["anti_windup"],
            tracking_time_s=tt if tt > 0.0 else None,
        )

    def _on_set_parameters(self, params):
        cfg = self.sup.pi.config
        values = {
            "kp": cfg.kp, "ki": cfg.ki, "u_min": cfg.u_min_v, "u_max": cfg.u_max_v,
            "anti_windup": cfg.anti_windup, "tracking_time": cfg.tracking_time_s or 0.0,
        }  # fmt: skip
        changed = {}
        source = next((str(p.value) for p in params if p.name == SOURCE_PARAMETER), "")
        for prm in params:
            if prm.name == SOURCE_PARAMETER:
                continue
            if prm.name not in LIVE_PARAMETERS:
                reason = f"{prm.name}: cannot be changed while running"
                return self._verdict(False, reason, {prm.name: prm.value}, source)
            changed[prm.name] = prm.value
        values.update(changed)
        try:
            config = self._config_from(values)
            if "kp" in changed or "ki" in changed:
                plant = self.plant if self.check_stability else None
                check_gains(config.kp, config.ki, self.envelope, plant, self.period_s, self.delay)
        except (PIConfigError, GainRejectedError, TypeError, ValueError) as exc:
            return self._verdict(False, str(exc), changed, source)
        self.sup.reconfigure(config)
        return self._verdict(True, "applied", changed, source)

    def _verdict(self, ok: bool, reason: str, changed: dict, source: str):
        from rcl_interfaces.msg import SetParametersResult

        text = ", ".join(f"{k}={v!r}" for k, v in changed.items()) or "(none)"
        origin = f"from {source!r}" if source else "from an unnamed parameter client"
        log = self.node.get_logger()
        # rclpy's logger refuses two severities from one call site: one call per severity.
        if ok:
            log.info(f"parameter change {text} {origin}: applied")
        else:
            log.warning(f"parameter change {text} {origin}: rejected: {reason}")
        return SetParametersResult(successful=ok, reason=reason)

    # --- inputs -----------------------------------------------------------------------------

    def _on_setpoint(self, msg) -> None:
        if math.isfinite(msg.pressure_pa):
            self.sup.setpoint_pa = float(msg.pressure_pa)
        else:
            self.node.get_logger().warning(f"reference rejected: not finite ({msg.pressure_pa})")

    def _on_set_profile(self, request, response):
        from sftb_controller.chirp import ChirpProfile
        from sftb_sim.plant import PlantParameters, static_gain_pa_per_v

        try:
            profile = ChirpProfile.from_msg(request.profile) if request.profile.kind else None
            if profile is not None and self.plant is not None:  # a rig has no model to check
                cfg = self.sup.pi.config
                gain = (
                    static_gain_pa_per_v(self.plant)
                    if isinstance(self.plant, PlantParameters)
                    else self.plant.static_gain_pa_per_v()
                )
                profile.check_reach(gain, cfg.u_min_v, cfg.u_max_v)
        except ValueError as exc:
            response.success, response.message = False, f"profile rejected: {exc}"
            self.node.get_logger().warning(response.message)
            return response
        self.sup.profile, self.sup.profile_origin_ns = profile, None
        self.sup.reset()
        response.success = True
        response.message = f"profile {profile.kind if profile else 'cleared'}; loop at rest"
        self.node.get_logger().info(response.message)
        return response

    def _on_plant(self, msg) -> None:
        from sftb_sim.plant import ParameterError, PlantParameters

        try:
            self.plant = PlantParameters.from_msg(msg)
        except ParameterError as exc:
            self.node.get_logger().warning(f"plant parameters rejected: {exc}")

    def _on_chain(self, msg) -> None:
        from sftb_sim.chain import ChainModel, DescriptionError, description_from_text

        try:
            if self._chain_text != msg.description:  # parse a description once
                self._chain = description_from_text(msg.description, f"{msg.model} (twin)")
                self._chain_text = msg.description
            self.plant = ChainModel(self._chain, dict(zip(msg.names, msg.values, strict=True)))
        except (DescriptionError, ValueError) as exc:
            self.node.get_logger().warning(f"chain parameters rejected: {exc}")

    def _on_load_cell(self, msg) -> None:
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        now = time.monotonic()
        self.last_sample_wall = now
        if self.tripped:
            self.tripped = False
            self.node.get_logger().info("measurements resumed: watchdog cleared")
        self._last_header = msg.header
        out = self.sup.on_sample(stamp_ns, msg.fluid_pressure)
        if self.mode == "realtime":
            latency_s = self.node.get_clock().now().nanoseconds * 1e-9 - stamp_ns * 1e-9
            if latency_s > self.period_s:
                self.deadline_misses += 1
        self._publish(out, msg.header)

    def _watchdog(self) -> None:
        lockstep = self.mode == "lockstep"
        if lockstep and self._last_header is None:
            return  # no loop yet: a lockstep twin drives no actuator until its first sample
        if self.tripped or time.monotonic() - self.last_sample_wall < self.watchdog_s:
            return
        from std_msgs.msg import Header

        self.tripped = True
        reason = f"no measurement for {self.watchdog_s:g} s: actuator commanded to its safe value"
        # Lockstep time is the samples' time: the safe answer carries the last sample's
        # stamp (the twin, waiting for a later one, ignores it; recordings keep one time
        # base). In real time it carries the wall time of the trip.
        if lockstep:
            header = self._last_header
        else:
            header = Header()
            header.stamp = self.node.get_clock().now().to_msg()
        stamp_ns = header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
        self._publish(self.sup.fault(stamp_ns, FAULT_MEASUREMENT_TIMEOUT, reason), header)
        self.node.get_logger().error(reason)  # after the safe command: a log line may block

    # --- outputs ----------------------------------------------------------------------------

    def _publish(self, out: Outcome, header) -> None:
        # One message object per topic, refilled each sample (publish serialises at once).
        cmd, st = self._out_msgs
        cmd.header = header
        cmd.command_v = out.command_v
        cmd.unsaturated_v = out.unsaturated_v
        cmd.saturated = out.saturated
        cmd.safe = out.safe
        self.pub_command.publish(cmd)
        st.header = header
        st.reference_pa = out.reference_pa
        st.measurement_pa = out.measurement_pa
        st.error_pa = out.error_pa
        st.p_term_v = out.p_term_v
        st.i_term_v = out.i_term_v
        st.unsaturated_v = out.unsaturated_v
        st.command_v = out.command_v
        st.kp = out.kp  # a retransmission's answer keeps the gains it was computed with
        st.ki = out.ki
        st.period_s = self.period_s
        st.saturated = out.saturated
        st.deadline_misses = self.deadline_misses
        st.fault_code = out.fault_code
        st.fault_text = out.fault_text
        self.pub_state.publish(st)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-controller``."""
    return run_node("sftb-controller", build_parser(), ControllerNode, argv)


if __name__ == "__main__":
    sys.exit(main())
