"""``sftb-controller``: the PI law as a ROS node (thin adapter over the pure cores).

Subscribes ``load_cell`` (sensor_msgs/FluidPressure), ``reference`` (sftb_msgs/Setpoint)
and the paired twin's model, ``plant_parameters`` (SFTB) or ``chain_parameters`` (one channel
of a chain rig such as the RFTB; both latched, taken only from the node ``twin_node``); on a
rig the model comes from ``model_file`` instead (a params file, or ``nominal``: Table 1).
Publishes ``command`` (sftb_msgs/ActuatorCommand) and ``controller_state``; serves
``~/set_profile`` (sftb_msgs/SetProfile: the chirp of the next lockstep trial, evaluated at
each sample's stamp, so the loop never waits on a stream; it also arms the next stamp-0
sample as an episode start). Gains arrive as the parameters ``kp`` and ``ki`` (set both at
once with ``sftb-gains set``); every change is checked as a pair (envelope, stability and
margin floors on the deployed loop when a model is known) and either applied bumplessly or
rejected with the reason, and logged either way. A new model re-checks the gains in force:
failing ones put the loop on its safe command (``FAULT_GAINS_UNSAFE``) until good ones are
set. A second publisher on ``load_cell``, ``command`` or the model topic also holds the loop
on its safe command (``FAULT_FOREIGN_PUBLISHER``, naming the node) while it exists.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from sftb_controller.analysis.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG
from sftb_controller.pi import ANTI_WINDUP_MODES, PIConfig, PIConfigError
from sftb_controller.supervisor import (
    ENVELOPE_ONLY,
    FAULT_MEASUREMENT_TIMEOUT,
    GainEnvelope,
    GainRejectedError,
    LoopSupervisor,
    Outcome,
    check_command_limits,
    check_gains,
)
from sftb_sim.contracts import (
    ACTUATOR_LIMITS_V,
    CHAIN_PARAMETERS_TOPIC,
    COMMAND_TOPIC,
    CONTROLLER_STATE_TOPIC,
    DEFAULT_DELAY,
    DEFAULT_PERIOD_S,
    EXAMPLE_GAINS,
    LOAD_CELL_TOPIC,
    PLANT_PARAMETERS_TOPIC,
    REFERENCE_TOPIC,
    SAFE_COMMAND_V,
    SET_PROFILE_SERVICE,
    SOURCE_PARAMETER,
)
from sftb_sim.rosutil import (
    UNKNOWN_NODE,
    NodeParameter,
    declare_parameters,
    latched_qos,
    node_parser,
    publisher_nodes,
    publisher_problem,
    reject_unknown_parameters,
    run_node,
    sample_qos,
    sample_writer_qos,
    watchdog_check_period,
)

#: Parameters a user can change while the node runs (the rest are fixed at start).
LIVE_PARAMETERS = ("kp", "ki", "u_min", "u_max", "anti_windup", "tracking_time")
#: Physically meaningful controller periods [s] (inclusive).
PERIOD_RANGE_S = (1e-5, 1.0)
#: Most command delay [samples] (the loop models grow with it).
MAX_DELAY = 1000
#: The twin's default node name: the controller's model comes only from this node.
#: A first model that arrives this soon after start [s] is the start-up model (a running
#: twin's latched model; discovery takes seconds on a loaded machine): launch gains that fail
#: on it end the node (exit 1), as gains failing on ``model_file`` do.
STARTUP_MODEL_WINDOW_S = 10.0
#: How often the graph is checked for foreign publishers on the loop's topics [s].
GRAPH_CHECK_PERIOD_S = 0.5
#: How long a model message whose publisher the graph does not name yet is kept [s], and
#: how often it is judged again.
MODEL_PENDING_S = 5.0
PENDING_RETRY_S = 0.02
#: The name given to an endpoint whose node the graph does not know yet.
_LOOP_TOPICS = (LOAD_CELL_TOPIC, COMMAND_TOPIC, PLANT_PARAMETERS_TOPIC, CHAIN_PARAMETERS_TOPIC)
MODES = ("lockstep", "realtime")
#: Lockstep time is simulated: the watchdog then waits at least this long in wall time [s].
LOCKSTEP_WATCHDOG_FLOOR_S = 0.5


_DOCS: dict[str, tuple[object, str]] = {
    "kp": (0.0, "proportional gain [V/Pa]"),
    "ki": (0.0, "integral gain [V/(Pa s)]"),
    "period": (
        DEFAULT_PERIOD_S, f"sample period [s] ({PERIOD_RANGE_S[0]:g}..{PERIOD_RANGE_S[1]:g})"
    ),
    "delay": (DEFAULT_DELAY, "lockstep: command delay of the loop's model [samples]"),
    "u_min": (ACTUATOR_LIMITS_V[0], "command limit [V] (inside actuator_limits)"),
    "u_max": (ACTUATOR_LIMITS_V[1], "command limit [V] (inside actuator_limits)"),
    "anti_windup": ("none", "|".join(ANTI_WINDUP_MODES)),
    "tracking_time": (0.0, "back-calculation time [s] (0: Kp/Ki)"),
    "watchdog_periods": (20, "no measurement for this long -> safe command [periods]"),
    "gain_envelope": (
        GainEnvelope().as_list(), "accepted gains [kp_min, kp_max, ki_min, ki_max] [V/Pa, V/(Pa s)]"
    ),
    "mode": ("lockstep", "|".join(MODES)),
    "actuator_limits": (list(ACTUATOR_LIMITS_V), "the actuator's envelope [V]"),
    "safe_command_v": (SAFE_COMMAND_V, "the safe command [V]"),
    "min_gain_margin_db": (
        MIN_GAIN_MARGIN_DB, "gain-margin floor [dB] (raised at start, never lowered)"
    ),
    "min_phase_margin_deg": (
        MIN_PHASE_MARGIN_DEG, "phase-margin floor [deg] (raised at start, never lowered)"
    ),
    "twin_node": (
        "",
        "the only model source ('': the node 'twin' of the controller's namespace, or of the "
        "one above for a chain rig's channel namespace)",
    ),
    "model_file": (
        "",
        "a rig's model: a params file as sftb-calibrate writes it, or 'nominal' for Table 1 "
        "('' and no twin: the gain checks are envelope-only)",
    ),
}  # fmt: skip
#: The node's parameters; the gains and limits (:data:`LIVE_PARAMETERS`) can be set while it
#: runs, through the gate; the others are fixed at start.
PARAMETERS = tuple(
    NodeParameter(name, default, doc, read_only=name not in LIVE_PARAMETERS)
    for name, (default, doc) in _DOCS.items()
)
#: The client's declaration of who asks for a change (see :data:`SOURCE_PARAMETER`).
SOURCE = NodeParameter(
    SOURCE_PARAMETER, "", "who asks for the change, set in the same call (quoted in the log)",
    read_only=False,
)  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-controller``."""
    return node_parser(
        "sftb-controller",
        "PI controller node of the SFTB loop. Set the gains at start as ROS parameters, e.g. "
        f"--ros-args -p kp:={EXAMPLE_GAINS[0]:g} -p ki:={EXAMPLE_GAINS[1]:g}, and while it "
        "runs with sftb-gains (checked against the model of the machine it drives).",
        (*PARAMETERS, SOURCE),
        "controller",
    )


class ControllerNode:
    """The ROS side of the controller: parameters, topics, watchdog."""

    def __init__(self, name: str, namespace: str) -> None:
        import rclpy.node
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
        self._started = time.monotonic()
        p = declare_parameters(node, (*PARAMETERS, SOURCE))
        try:
            self._read_fixed(p)
            self.envelope = GainEnvelope.from_list(list(p["gain_envelope"]))
            config = self._config_from(p)
            self.plant, self.model_source = self._model_from_file(str(p["model_file"]))
            verdict = check_gains(config.kp, config.ki, self.envelope, self.plant,
                                  self.period_s, self.delay, *self.floors)  # fmt: skip
        except (PIConfigError, GainRejectedError, ValueError) as exc:
            raise SystemExit(f"sftb-controller: {exc}") from None
        self._launch_gains = (config.kp, config.ki)
        self._chain_text: str | None = None  # YAML text of the chain description parsed last
        self._pending: list = []  # model messages whose publisher the graph does not list yet
        self._doubt = False  # the safe hold is for a pending model
        self._foreign_text = ""
        self.sup = LoopSupervisor(
            config, lockstep=self.mode == "lockstep", safe_command_v=self.safe_v,
            max_gap_s=self.watchdog_s,
        )  # fmt: skip
        self.sup.profile_starts_at_next_sample = self.mode == "realtime"
        self.deadline_misses = 0
        self.last_sample_wall = time.monotonic()
        self.tripped = False
        self._last_header = None
        self._last_profile: tuple[int, tuple[bool, str]] = (0, (False, ""))  # id, answer

        reliable = sample_qos()
        out = sample_writer_qos(self.mode == "realtime")
        latched = latched_qos()
        self._out_msgs = (ActuatorCommand(), ControllerState())
        self.pub_command = node.create_publisher(ActuatorCommand, COMMAND_TOPIC, out)
        self.pub_state = node.create_publisher(ControllerState, CONTROLLER_STATE_TOPIC, out)
        node.create_subscription(FluidPressure, LOAD_CELL_TOPIC, self._on_load_cell, reliable)
        node.create_subscription(Setpoint, REFERENCE_TOPIC, self._on_setpoint, reliable)
        node.create_service(SetProfile, f"~/{SET_PROFILE_SERVICE}", self._on_set_profile)
        self._model_types = (
            (PlantParameters, PLANT_PARAMETERS_TOPIC, self._on_plant),
            (ChainParameters, CHAIN_PARAMETERS_TOPIC, self._on_chain),
        )
        self._latched = latched
        self._reread: set[int] = set()  # model topics to read again once foreign ones left
        self._model_subs = [self._subscribe_model(0), self._subscribe_model(1)]
        reject_unknown_parameters(node)
        node.add_on_set_parameters_callback(self._on_set_parameters)
        node.create_timer(watchdog_check_period(self.watchdog_s), self._watchdog)
        node.create_timer(GRAPH_CHECK_PERIOD_S, self._check_graph)
        node.create_timer(PENDING_RETRY_S, self._retry_pending)
        self.sup.pi.load_kernels()  # while discovery runs: not on the first sample
        log = node.get_logger()
        log.info(
            f"controller up: mode {self.mode}, period {self.period_s:g} s, delay {self.delay}, "
            f"kp {config.kp:g}, ki {config.ki:g}, envelope {self.envelope.as_list()}, "
            f"command limits [{config.u_min_v:g}, {config.u_max_v:g}] V inside "
            f"{list(self.actuator_limits)} V, safe command {self.safe_v:g} V, "
            f"watchdog {self.watchdog_s:g} s, model: {self.model_source}"
        )
        if self.plant is None:
            log.warning(
                f"no model yet (model from {self.twin_node} only; no model_file): gain checks "
                "are envelope-only until the twin's model arrives"
            )
        log.info(f"start-up gains: {verdict}")

    def _subscribe_model(self, which: int):
        msg_type, topic, callback = self._model_types[which]
        return self.node.create_subscription(msg_type, topic, callback, self._latched)

    def _read_fixed(self, p: dict) -> None:
        """Check and keep the read-only parameters; SystemExit names the field and rule."""
        from sftb_sim.validation import finite_float

        self.mode = p["mode"]
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {MODES} (got {self.mode!r})")
        self.period_s = finite_float("period", p["period"])
        low, high = PERIOD_RANGE_S
        if not low <= self.period_s <= high:
            raise ValueError(f"period: must lie in [{low:g}, {high:g}] s (got {self.period_s!r})")
        self.delay = int(p["delay"])
        if not 0 <= self.delay <= MAX_DELAY:
            raise ValueError(f"delay: must lie in [0, {MAX_DELAY}] samples (got {self.delay})")
        if int(p["watchdog_periods"]) < 1:
            raise ValueError(f"watchdog_periods: must be >= 1 (got {p['watchdog_periods']})")
        self.watchdog_s = int(p["watchdog_periods"]) * self.period_s
        if self.mode == "lockstep":
            self.watchdog_s = max(self.watchdog_s, LOCKSTEP_WATCHDOG_FLOOR_S)
        limits = list(p["actuator_limits"])
        if len(limits) != 2:
            raise ValueError(f"actuator_limits: must be [low, high] V (got {limits!r})")
        lo, hi = (finite_float(f"actuator_limits[{i}]", v) for i, v in enumerate(limits))
        env_lo, env_hi = ACTUATOR_LIMITS_V
        if not env_lo <= lo < hi <= env_hi:  # narrower for a weaker amplifier, never wider
            raise ValueError(
                f"actuator_limits: must satisfy {env_lo:g} <= low < high <= {env_hi:g} V, the "
                f"actuator's hardware envelope (got {limits!r})"
            )
        self.actuator_limits = (lo, hi)
        self.safe_v = finite_float("safe_command_v", p["safe_command_v"])
        if not lo <= self.safe_v <= hi:
            raise ValueError(
                f"safe_command_v: {self.safe_v:g} V is outside actuator_limits [{lo:g}, {hi:g}] V"
            )
        gm = finite_float("min_gain_margin_db", p["min_gain_margin_db"])
        pm = finite_float("min_phase_margin_deg", p["min_phase_margin_deg"])
        # A launch may raise the floors (a cautious lab), never lower them below the
        # project's, which the optimizer and the CLIs use too.
        if gm < MIN_GAIN_MARGIN_DB:
            raise ValueError(
                f"min_gain_margin_db: must be >= {MIN_GAIN_MARGIN_DB:g} dB, the project's floor "
                f"(got {gm:g})"
            )
        if not MIN_PHASE_MARGIN_DEG <= pm < 180.0:
            raise ValueError(
                f"min_phase_margin_deg: must lie in [{MIN_PHASE_MARGIN_DEG:g}, 180) deg, from "
                f"the project's floor (got {pm:g})"
            )
        self.floors = (gm, pm)
        self._twin_choices = twin_candidates(self.node.get_namespace(), str(p["twin_node"]))
        self.twin_node = self._twin_choices[0]  # pinned by the first model it sends

    def _model_from_file(self, spec: str):
        """The model of ``model_file``: (None, reason) without one, Table 1 for ``nominal``."""
        from sftb_sim.plant import ParameterError, PlantParameters

        if not spec:
            return None, f"from the twin {self.twin_node} (none yet)"
        if spec == "nominal":
            return PlantParameters(), "model_file nominal (Table 1)"
        try:
            plant = _load_model_file(spec, self.node.get_fully_qualified_name())
        except (ParameterError, OSError) as exc:
            raise ValueError(f"model_file: {exc}") from None
        return plant, f"model_file {spec}"

    # --- parameters -------------------------------------------------------------------------

    def _config_from(self, values: dict) -> PIConfig:
        """The PI configuration of ``values``, limits checked against the actuator envelope."""
        tt = values["tracking_time"]
        if (
            isinstance(tt, bool)
            or not isinstance(tt, (int, float))
            or not math.isfinite(tt)
            or tt < 0
        ):
            raise PIConfigError(f"tracking_time: must be finite and >= 0 s (got {tt!r})")
        tt = float(tt)
        check_command_limits(values["u_min"], values["u_max"], self.actuator_limits, self.safe_v)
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
        # Gains change as a pair: kp or ki alone (also in a non-atomic set_parameters, where
        # rclpy calls this once per parameter) is checked as the pair it leaves in force.
        verdict = ""
        try:
            config = self._config_from(values)
            if "kp" in changed or "ki" in changed or self.sup.unsafe_reason is not None:
                verdict = check_gains(config.kp, config.ki, self.envelope, self.plant,
                                      self.period_s, self.delay, *self.floors)  # fmt: skip
        except (PIConfigError, GainRejectedError, TypeError, ValueError) as exc:
            return self._verdict(False, str(exc), changed, source)
        if self.sup.unsafe_reason is not None and "kp" not in changed and "ki" not in changed:
            verdict += " (the gains in force stay refused: set gains that pass)"
            return self._verdict(False, verdict, changed, source)
        self.sup.reconfigure(config)
        return self._verdict(True, f"applied: {verdict}" if verdict else "applied", changed, source)

    def _verdict(self, ok: bool, reason: str, changed: dict, source: str):
        from rcl_interfaces.msg import SetParametersResult

        text = ", ".join(f"{k}={v!r}" for k, v in changed.items()) or "(none)"
        origin = f"from {source!r}" if source else "from an unnamed parameter client"
        log = self.node.get_logger()
        # rclpy's logger refuses two severities from one call site: one call per severity.
        if ok:
            log.info(f"parameter change {text} {origin}: {reason}")
        else:
            log.warning(f"parameter change {text} {origin}: rejected: {reason}")
        if ENVELOPE_ONLY in reason or (self.plant is None and ("kp" in changed or "ki" in changed)):
            log.warning(f"gain verdict without a model: {ENVELOPE_ONLY}")
        return SetParametersResult(successful=ok, reason=reason)

    # --- inputs -----------------------------------------------------------------------------

    def _on_setpoint(self, msg) -> None:
        if math.isfinite(msg.pressure_pa):
            self.sup.setpoint_pa = float(msg.pressure_pa)
        else:
            self.node.get_logger().warning(f"reference rejected: not finite ({msg.pressure_pa})")

    def _on_set_profile(self, request, response):
        if request.request_id and request.request_id == self._last_profile[0]:
            # A client that heard no answer sends its request again: answered, not applied
            # twice (a second one would put the loop to rest in the trial under way).
            response.success, response.message = self._last_profile[1]
            return response
        self._set_profile(request, response)
        self._last_profile = (request.request_id, (response.success, response.message))
        return response

    def _set_profile(self, request, response) -> None:
        from sftb_controller.chirp import ChirpProfile

        try:
            profile = ChirpProfile.from_msg(request.profile) if request.profile.kind else None
            if profile is not None and self.plant is not None:  # a rig has no model to check
                cfg = self.sup.pi.config
                gain = self.plant.static_gain_pa_per_v()
                profile.check_reach(gain, cfg.u_min_v, cfg.u_max_v)
        except ValueError as exc:
            response.success, response.message = False, f"profile rejected: {exc}"
            self.node.get_logger().warning(response.message)
            return
        self.sup.profile, self.sup.profile_origin_ns = profile, None
        if self.mode == "realtime":
            # Nothing resets a rig with the trial: the law keeps its integral (the command
            # holding the loop's equilibrium, which the DC-blind load cell does not show), so
            # the chirp starts bumplessly from that equilibrium; zeroing it stepped the
            # command by that much (1.25e-4 V, ~1.6 kPa, 13.7 Pa*s of IAE). A twin's reset
            # (its sample stamped 0, armed here) still starts the episode at rest.
            at = "from the loop's state"
        else:
            self.sup.reset()
            at = "loop at rest"
        self.sup.arm()  # the trial's handshake: its sample stamped 0 starts the episode
        response.success = True
        response.message = f"profile {profile.kind if profile else 'cleared'}; {at}"
        self.node.get_logger().info(response.message)

    def _on_plant(self, msg) -> None:
        self._on_model(msg, 0)

    def _on_chain(self, msg) -> None:
        self._on_model(msg, 1)

    def _on_model(self, msg, which: int, first_seen: float | None = None) -> None:
        """A model message: taken only from the paired twin, and only without model_file.

        The message carries no sender (the EventsExecutor gives no message info), so it is
        attributed through the graph: taken only when every publisher of the topic is the
        paired twin; with another one on the topic it is ignored (and reported by
        :meth:`_check_graph`), and the twin's latched model is read again once it is gone.
        """
        log = self.node.get_logger()
        topic = self._model_subs[which].topic_name
        publishers = self._publisher_names(topic)
        if not publishers or UNKNOWN_NODE in publishers:
            # the graph lists an endpoint, and then its node, a little after its data; a model
            # in doubt: the safe command meanwhile (the gains may not suit it)
            self._pending.append((msg, which, first_seen or time.monotonic()))
            if self.sup.unsafe_reason is None:
                self._doubt = True
                self.sup.hold_safe(f"a new model on {topic} awaits its publisher's name")
            return
        if self._doubt and not self._pending:
            self._doubt = False
            if self.sup.unsafe_reason is not None:
                self.sup.unsafe_reason = None  # the doubt is resolved below, either way
        from_file = self.model_source.startswith("model_file")
        if not from_file and len(set(publishers)) == 1 and publishers[0] in self._twin_choices:
            self.twin_node, self._twin_choices = publishers[0], (publishers[0],)  # paired
        if from_file or set(publishers) != {self.twin_node}:
            why = (
                "the controller uses model_file"
                if from_file
                else f"the topic has publishers other than the paired twin {self.twin_node}"
            )
            log.warning(f"model on {topic} (publishers {', '.join(publishers)}) ignored: {why}")
            self._reread.add(which)
            return
        try:
            model = self._model_of(msg, which)
        except ValueError as exc:
            log.warning(f"model on {topic} from {self.twin_node} rejected: {exc}")
            return
        first = self.plant is None
        self.plant = model
        self.model_source = f"from the twin {self.twin_node}"
        self._recheck_gains(topic, first)

    def _model_of(self, msg, which: int):
        from sftb_sim.chain import ChainModel, description_from_text
        from sftb_sim.plant import PlantParameters

        if which == 0:
            return PlantParameters.from_msg(msg)
        if self._chain_text != msg.description:  # parse a description once
            self._chain = description_from_text(msg.description, f"{msg.model} (twin)")
            self._chain_text = msg.description
        return ChainModel(self._chain, dict(zip(msg.names, msg.values, strict=True)))

    def _recheck_gains(self, topic: str, first: bool) -> None:
        """A new model: the gains in force are checked at once; failing ones hold the loop
        on its safe command, or end the node when they are the launch gains and this is the
        first model, arriving at start-up (a running twin's latched model)."""
        cfg, log = self.sup.pi.config, self.node.get_logger()
        try:
            verdict = check_gains(cfg.kp, cfg.ki, self.envelope, self.plant, self.period_s,
                                  self.delay, *self.floors)  # fmt: skip
        except GainRejectedError as exc:
            startup = first and time.monotonic() - self._started < STARTUP_MODEL_WINDOW_S
            if startup and (cfg.kp, cfg.ki) == self._launch_gains:
                raise SystemExit(
                    f"sftb-controller: start-up gains refused on the model {self.model_source}: "
                    f"{exc}"
                ) from None
            self.sup.hold_safe(f"gains in force unsafe on the new model: {exc}")
            log.error(
                f"model {self.model_source} on {topic}: {exc}: the loop answers its safe command "
                f"{self.safe_v:g} V until gains that pass are set"
            )
            return
        if self.sup.unsafe_reason is not None:
            self.sup.reconfigure(cfg)  # the gains in force pass on this model: the hold ends
        log.info(f"model {self.model_source} on {topic}: gains in force pass: {verdict}")

    def _publisher_names(self, topic: str) -> list[str]:
        return publisher_nodes(self.node, topic)

    def _retry_pending(self) -> None:
        """Model messages whose publishers the graph did not name yet: judged again."""
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        for msg, which, seen in pending:
            if time.monotonic() - seen < MODEL_PENDING_S:
                self._on_model(msg, which, seen)
            else:
                self.node.get_logger().warning(
                    "a model message whose publisher the graph never named: ignored"
                )

    def _check_graph(self) -> None:
        """Foreign publishers on the loop's topics; pending model messages."""
        log = self.node.get_logger()
        own = self.node.get_fully_qualified_name()
        names = self._publisher_names
        for which in sorted(self._reread):  # a foreign model publisher gone: read the twin's
            sub = self._model_subs[which]
            if set(names(sub.topic_name)) == {self.twin_node}:
                self._reread.discard(which)
                self._model_subs[which] = self._subscribe_model(which)
                self.node.destroy_subscription(sub)
        if any(UNKNOWN_NODE in names(t) for t in _LOOP_TOPICS):
            return  # an endpoint the graph cannot name yet: judged on the next check
        resolve = self.node.resolve_topic_name
        topics = (LOAD_CELL_TOPIC, PLANT_PARAMETERS_TOPIC, CHAIN_PARAMETERS_TOPIC, COMMAND_TOPIC)
        publishers = {resolve(t): names(t) for t in topics}
        # The twin is the candidate the graph lists (a chain channel's may be in the parent
        # namespace); listed twice, it is its killed predecessor, which DDS keeps listing
        # for ~20 s (a twin refuses to start beside a live namesake), not a second loop.
        twin = next((n for n in publishers[resolve(LOAD_CELL_TOPIC)] if n in self._twin_choices),
                    None)  # fmt: skip
        model_twin = next(
            (n for t in topics[1:3] for n in publishers[resolve(t)] if n in self._twin_choices),
            self.twin_node,
        )
        expected = {
            resolve(LOAD_CELL_TOPIC): twin,  # None on a rig: the bridge, any one node
            resolve(PLANT_PARAMETERS_TOPIC): model_twin,
            resolve(CHAIN_PARAMETERS_TOPIC): model_twin,
            resolve(COMMAND_TOPIC): own,
        }
        text = publisher_problem(publishers, expected)
        if text == self._foreign_text:
            return
        self._foreign_text = text
        self.sup.set_foreign(f"foreign publisher: {text}: safe command" if text else None)
        if text:
            log.error(f"foreign publisher: {text}: the loop answers its safe command "
                      f"{self.safe_v:g} V while it exists")  # fmt: skip
        else:
            log.info("foreign publishers gone: the loop runs again (from rest)")

    def _on_load_cell(self, msg) -> None:
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        out = self.sup.on_sample(stamp_ns, msg.fluid_pressure, msg.header.frame_id)
        if out is None:
            return  # dropped (far from the expected stamp): the next answer reports it
        self.last_sample_wall = time.monotonic()
        if self.tripped:
            self.tripped = False
            self.node.get_logger().info("measurements resumed: watchdog cleared")
        self._last_header = msg.header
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
        last = self._last_header
        last_ns = None if last is None else last.stamp.sec * 1_000_000_000 + last.stamp.nanosec
        routine = self.sup.trip_is_routine(last_ns, self.period_s)
        self._publish(self.sup.fault(stamp_ns, FAULT_MEASUREMENT_TIMEOUT, reason), header)
        self.sup.resync()  # the partner was silent: it may come back from anywhere
        log = self.node.get_logger()  # after the safe command: a log line may block
        if routine and last is None:  # nothing driven yet: its partner is not up
            log.info(f"{reason} (no measurement since start: waiting for the loop's partner)")
        elif routine:  # the lockstep twin holds after a trial (or at rest): not a fault
            log.info(f"{reason} (the lockstep twin holds after sample {stamp_ns * 1e-9:g} s)")
        else:
            log.error(reason)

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
        st.rejected_samples = self.sup.rejected_samples
        self.pub_state.publish(st)


def twin_candidates(namespace: str, twin_node: str) -> tuple[str, ...]:
    """The nodes whose model a controller in ``namespace`` takes: ``twin_node`` when given,
    else the node ``twin`` of its namespace or of the one above (a chain rig's channel
    controller in ``/sftb/left`` pairs with ``/sftb/twin``), the first to send a model.

    Parameters
    ----------
    namespace
        The controller's namespace (absolute).
    twin_node
        The ``twin_node`` parameter ("" for the default).
    """
    if twin_node.strip("/"):
        return ("/" + twin_node.strip("/"),)
    ns = namespace.rstrip("/")
    parent = ns.rsplit("/", 1)[0]
    return tuple(dict.fromkeys((f"{ns}/twin", f"{parent}/twin")))


def _load_model_file(path: str, node_fqn: str):
    """The plant of a params file as ``sftb-calibrate`` writes it (entry ``/**`` or this node).

    Non-plant entries (the twin's settings) are ignored, except names one edit away from a
    plant field, which are refused (a typo would leave the nominal value in force).
    """
    import difflib

    import yaml

    from sftb_sim.plant import FIELD_NAMES, ParameterError, load_params_file

    with open(path, encoding="utf-8") as stream:
        try:
            document = yaml.safe_load(stream)
        except yaml.YAMLError:
            document = None  # load_params_file names the YAML error
    keys: set[str] = set()
    if isinstance(document, dict):
        for entry in document.values():
            if isinstance(entry, dict) and isinstance(entry.get("ros__parameters"), dict):
                keys |= set(map(str, entry["ros__parameters"]))
    extra = keys - set(FIELD_NAMES)
    for name in sorted(extra):
        close = difflib.get_close_matches(name, FIELD_NAMES, n=1, cutoff=0.75)
        if close:
            raise ParameterError(f"{path}: {name}: not a plant field (did you mean {close[0]!r}?)")
    node = None if isinstance(document, dict) and len(document) == 1 else node_fqn
    plant, _ = load_params_file(path, node=node, allowed_extra=extra)
    return plant


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-controller``."""
    return run_node("sftb-controller", build_parser(), ControllerNode, argv)


if __name__ == "__main__":
    sys.exit(main())
