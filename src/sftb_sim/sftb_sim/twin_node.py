"""``sftb-twin``: the digital twin as a ROS node (thin adapter over :mod:`sftb_sim.twin_core`
and :mod:`sftb_sim.chain`).

The parameter ``model`` (fixed at start) chooses the plant:

``sftb`` (default)
    The SFTB (:class:`sftb_sim.twin_core.DiscreteTwin`). Publishes ``load_cell``
    (sensor_msgs/FluidPressure [Pa], ``variance`` = noise variance [Pa^2]) and the latched
    ``plant_parameters``; subscribes ``command`` (sftb_msgs/ActuatorCommand); the plant
    parameters are node parameters by name, and the parameter service (validated) is the only
    way to change them: it always tells the model in force.
a description: a shipped name (``rftb``) or the path of a YAML file
    A chain description (:func:`sftb_sim.chain.load_description`), one
    :class:`sftb_sim.chain.ChainTwin` per channel of the description, channel ``i`` with the
    noise seed :func:`sftb_sim.chain.channel_noise_seed` ``(seed, i)``. For every channel
    ``<c>``: publishes ``<c>/load_cell`` and the latched ``<c>/chain_parameters``
    (sftb_msgs/ChainParameters), subscribes ``<c>/command``; its parameters are the node
    parameters ``<c>.<name>`` (every parameter of the description, e.g. ``left.k_roller``).
    The read-only parameter ``channels`` lists the channels. A trial's disturbance signals
    come with ``reset`` (none until then).

Both serve ``reset`` (sftb_msgs/ResetTwin; a resent request, same ``request_id``, is
answered again and not applied twice) and, in lockstep, publish ``/clock``.

One loop per namespace, commands from the controller only: a twin that finds another
publisher of its ``load_cell`` at start refuses to start (exit 1, naming it); of two twins
that find each other, the later one (read-only parameter ``start_time_ns``) refuses. It takes
commands only while the sole publisher of ``command`` is its controller (read-only parameter
``controller``, default ``controller``: the node ``<namespace>/controller``, for a chain
twin ``<namespace>/<channel>/controller``; an absolute name is taken as is); while another
node publishes there too, it ignores every command (a message does not say its writer) and
logs the other node's name. Every command is clipped to the actuator envelope
:data:`sftb_sim.contracts.ACTUATOR_LIMITS_V` (counted, logged, and reported by ``reset``).

Lockstep (default, deterministic): the twin publishes sample k stamped ``k * period`` on every
channel; it advances every channel one period (ZOH, command delay d samples) and publishes
sample k + 1 as soon as every channel has the command that acts over that period, ``u_{k-d}``
(the command stamped k - d). With d >= 1 it does not wait for the answer to sample k: up to
``min(d + 1, LOCKSTEP_MAX_IN_FLIGHT)`` samples are out at once, so the loop runs at the
message rate rather than one round trip per step, with the same samples (the arithmetic does
not depend on when a command arrives). Commands are taken in stamp order. Samples that get no
answer within ``retransmit_s`` of wall time are published again on the channels still waiting
(same stamps, same values), so a lost message or a late-starting controller never stalls the
loop. Every episode (the start, each reset) has its own sample frame id,
``load_cell#<episode>`` (:func:`episode_frame_id`), and a command answers a sample by echoing
its header: a command of an earlier episode still in flight at a reset (stamped 0 too) is
ignored, not taken as the answer to the new episode's sample 0.
Real time: a wall-clock timer at the period; the twin advances over the real elapsed time
(whole periods, each channel's latest command held) and counts late steps.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

from sftb_sim.chain import (
    ChainModel,
    ChainTwin,
    DescriptionError,
    channel_noise_seed,
    load_description,
    signals_from_msgs,
)
from sftb_sim.contracts import (
    ACTUATOR_LIMITS_V,
    CHAIN_PARAMETERS_TOPIC,
    COMMAND_TOPIC,
    DEFAULT_DELAY,
    DEFAULT_PERIOD_S,
    LOAD_CELL_TOPIC,
    LOCKSTEP_MAX_IN_FLIGHT,
    PLANT_PARAMETERS_TOPIC,
    RESET_SERVICE,
    SAFE_COMMAND_V,
)
from sftb_sim.plant import (
    PARAMETER_NAMES,
    PARAMETER_UNITS,
    PLAUSIBLE_RANGES,
    ParameterError,
    PlantParameters,
)
from sftb_sim.rosutil import (
    UNKNOWN_NODE,
    NodeParameter,
    declare_parameters,
    latched_qos,
    node_parser,
    process_start_ticks,
    publisher_nodes,
    publisher_processes,
    reject_unknown_parameters,
    run_node,
    sample_qos,
    sample_writer_qos,
)
from sftb_sim.twin_core import DiscreteTwin

MODES = ("lockstep", "realtime")
#: Plant-model parameters of the SFTB twin (the PlantParameters fields other than the model name).
MODEL_PARAMETERS = (*PARAMETER_NAMES, "sensor_gain", "sensor_pole", "noise_variance")
#: The ``model`` value of the built-in SFTB twin.
SFTB_MODEL = "sftb"
_INVALID = (ParameterError, DescriptionError, TypeError, ValueError)
#: How long a starting twin watches the graph for another publisher of its load_cell
#: before it publishes [s] (discovery on the loopback takes well under this).
ONE_LOOP_DISCOVERY_S = 1.0
#: How long a live publisher of our load_cell has to answer the starting twin's probe [s]
#: (a node answers its parameter service from its executor: milliseconds when idle); one
#: whose process runs but does not answer in time still counts as a live loop.
PROBE_S = 2.0
#: How long after its start a twin still exits when another live node publishes its
#: load_cell [s] (later it is the newcomer's job: an established loop is never stopped).
ONE_LOOP_WATCH_S = 10.0
#: How often the twin re-reads who publishes on its command topics [s].
PUBLISHER_CHECK_S = 0.5


#: The twin's parameters, fixed at start (read-only).
PARAMETERS = (
    NodeParameter("model", SFTB_MODEL, "sftb | rftb | the path of a chain description (YAML)"),
    NodeParameter("period", DEFAULT_PERIOD_S, "sample period [s]"),
    NodeParameter("delay", DEFAULT_DELAY, "lockstep: command delay [samples]"),
    NodeParameter("seed", 0, "noise seed [integer] (channel i of a chain twin: seed + i)"),
    NodeParameter("mode", "lockstep", "|".join(MODES)),
    NodeParameter("retransmit_s", 0.05, "lockstep: unanswered samples are sent again after [s]"),
    NodeParameter(
        "run_steps", 0, "lockstep: samples published before the twin holds [samples] (0: freely)"
    ),
    NodeParameter(
        "controller",
        "controller",
        "the only node whose commands are taken (relative: in the twin's namespace, or the "
        "channel's)",
    ),
)
#: The SFTB model's plant parameters (model sftb), settable while the twin runs.
PLANT_PARAMETERS = tuple(
    NodeParameter(
        name,
        float(getattr(PlantParameters(), name)),
        f"plant [{PARAMETER_UNITS[name]}], in [{PLAUSIBLE_RANGES[name][0]:g}, "
        f"{PLAUSIBLE_RANGES[name][1]:g}]",
        read_only=False,
    )
    for name in MODEL_PARAMETERS
)


def episode_frame_id(channel: str, episode: int) -> str:
    """The frame id of an episode's load-cell samples on ``channel`` ("" for the SFTB's),
    e.g. ``left/load_cell#3``; a controller echoes it in its command."""
    return f"{channel}/load_cell#{episode}" if channel else f"load_cell#{episode}"


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-twin``."""
    return node_parser(
        "sftb-twin",
        "Digital twin of the SFTB (model sftb, the default) or of a rig given by a chain "
        "description (model rftb or a YAML path: per-channel topics <channel>/load_cell, "
        "<channel>/command, <channel>/chain_parameters; its parameters <channel>.<name>, "
        "settable while running). The SFTB model's defaults are the nominal plant (Table 1).",
        (*PARAMETERS, *PLANT_PARAMETERS),
        "twin",
    )


class _Channel:
    """One load-cell channel of the twin: its plant, its topics, its answer to the sample."""

    def __init__(self, name: str, twin: Any, sample_msg: Any, pub_sample: Any, pub_params: Any):
        self.name = name
        """Channel name ("" for the SFTB's single channel)."""
        self.twin = twin
        """:class:`DiscreteTwin` (SFTB) or :class:`ChainTwin`."""
        self.msg = sample_msg
        self.pub_sample = pub_sample
        self.pub_params = pub_params
        self.command_v = 0.0
        """Real time: the latest command [V], held."""
        self.unanswered: deque[tuple[int, float]] = deque()
        """Lockstep: (stamp [ns], pressure [Pa]) of the samples published and not answered,
        oldest first (what a retransmission sends again)."""
        self.controller = ""
        """The node whose commands this channel takes (absolute name)."""
        self.command_sub: Any = None
        self.command_topic = ""
        self.foreign: list[str] = []
        """Other nodes publishing on the channel's command topic (commands ignored)."""
        self.publisher_count = -1
        """Matched command publishers when ``foreign`` was last computed."""

    @property
    def noise_variance(self) -> float:
        """Sensor noise variance [Pa^2] of the channel's current model."""
        return self.twin.plant.noise_variance


class TwinNode:
    """The ROS side of the twin."""

    def __init__(self, name: str, namespace: str) -> None:
        import rclpy.node
        from rcl_interfaces.msg import ParameterDescriptor
        from rosgraph_msgs.msg import Clock

        from sftb_msgs.srv import ResetTwin

        self.node = node = rclpy.node.Node(name, namespace=namespace)
        fixed = ParameterDescriptor(read_only=True)
        cfg = declare_parameters(node, PARAMETERS)
        model = cfg["model"]
        self.mode = cfg["mode"]
        if self.mode not in MODES:
            raise SystemExit(f"sftb-twin: mode: must be one of {MODES} (got {self.mode!r})")
        self.retransmit_s = float(cfg["retransmit_s"])
        if not (math.isfinite(self.retransmit_s) and self.retransmit_s > 0.0):
            raise SystemExit(
                f"sftb-twin: retransmit_s: must be finite and > 0 s (got {self.retransmit_s})"
            )
        if int(cfg["run_steps"]) < 0:
            raise SystemExit(f"sftb-twin: run_steps: must be >= 0 (got {cfg['run_steps']})")
        self.remaining = int(cfg["run_steps"]) or -1  # samples still to publish; -1: forever
        self.late_steps = 0
        self.rejected_commands = 0
        self.stale_commands = 0  # answers to an earlier episode's samples (lockstep)
        self.episode = 1  # the samples' episode: the start, then one more per reset
        self.clipped_commands = 0  # outside ACTUATOR_LIMITS_V, clipped (since the last reset)
        self.ignored_commands = 0  # while a foreign node published on a command topic
        self.controller_name = cfg["controller"]
        self._sent_wall = 0.0
        self._qos = {
            "sample": sample_qos(),
            "writer": sample_writer_qos(self.mode == "realtime"),
            "latched": latched_qos(),
        }
        self.chain = None  # the ChainDescription of a chain twin
        try:
            delay = int(cfg["delay"]) if self.mode == "lockstep" else 0
            timing = (float(cfg["period"]), delay, int(cfg["seed"]))
            if model == SFTB_MODEL:
                self.channels = [self._sftb_channel(*timing)]
            else:
                self.channels = self._chain_channels(model, *timing)
        except _INVALID as exc:
            raise SystemExit(f"sftb-twin: {exc}") from None
        self._clock = Clock()
        self.pub_clock = (
            node.create_publisher(Clock, "/clock", self._qos["sample"])
            if self.mode == "lockstep"
            else None
        )
        self._started = time.monotonic()
        # Of two twins that find each other, the later one refuses: each tells its start.
        self.start_time_ns = node.declare_parameter(
            "start_time_ns", time.time_ns(), fixed, ignore_override=True
        ).value
        self._suspects: dict[str, str] = {}  # other node -> the load_cell topic it publishes
        self._process_start = process_start_ticks(os.getpid() & 0xFFFF)
        self._probed: set[str] = set()
        self._last_reset: tuple[int, tuple[bool, str]] = (0, (False, ""))  # id, answer
        self._refuse_second_loop()
        node.create_service(ResetTwin, f"~/{RESET_SERVICE}", self._on_reset)
        node.create_timer(PUBLISHER_CHECK_S, self._check_command_publishers)
        reject_unknown_parameters(node)
        node.add_on_set_parameters_callback(self._on_set_parameters)
        for channel in self.channels:
            self._publish_params(channel)
        twin = self.channels[0].twin
        if self.mode == "lockstep":
            node.create_timer(self.retransmit_s, self._retransmit)
            self._start_lockstep()
        else:
            self._last_step_wall = time.monotonic()
            node.create_timer(twin.period_s, self._realtime_tick)
        node.get_logger().info(
            f"twin up: mode {self.mode}, period {twin.period_s:g} s, delay {twin.delay}, "
            f"seed {twin.noise_seed}, model {model}"
            + (f", channels {', '.join(c.name for c in self.channels)}" if self.chain else "")
        )

    # --- construction -------------------------------------------------------------------------

    def _channel(self, name: str, twin: Any, params_type: Any, params_topic: str) -> _Channel:
        from sensor_msgs.msg import FluidPressure

        from sftb_msgs.msg import ActuatorCommand

        prefix = f"{name}/" if name else ""
        sample = FluidPressure()
        sample.header.frame_id = episode_frame_id(name, self.episode)
        node, qos = self.node, self._qos
        channel = _Channel(
            name,
            twin,
            sample,
            node.create_publisher(FluidPressure, f"{prefix}{LOAD_CELL_TOPIC}", qos["writer"]),
            node.create_publisher(params_type, f"{prefix}{params_topic}", qos["latched"]),
        )
        channel.command_sub = node.create_subscription(
            ActuatorCommand,
            f"{prefix}{COMMAND_TOPIC}",
            lambda msg: self._on_command(channel, msg),
            qos["sample"],
        )
        channel.command_topic = channel.command_sub.topic_name
        ns = node.get_namespace().rstrip("/")
        pinned = self.controller_name
        channel.controller = (
            pinned if pinned.startswith("/") and not name else f"{ns}/{prefix}{pinned.strip('/')}"
        )
        return channel

    def _sftb_channel(self, period_s: float, delay: int, seed: int) -> _Channel:
        from sftb_msgs.msg import PlantParameters as PlantMsg

        params = PlantParameters().replace(**declare_parameters(self.node, PLANT_PARAMETERS))
        twin = DiscreteTwin(params, period_s, delay, seed)
        self._plant_msg_type = PlantMsg
        return self._channel("", twin, PlantMsg, PLANT_PARAMETERS_TOPIC)

    def _chain_channels(self, model: str, period_s: float, delay: int, seed: int) -> list[_Channel]:
        from rcl_interfaces.msg import ParameterDescriptor

        from sftb_msgs.msg import ChainParameters

        self.chain = description = load_description(model)
        self._description_text = Path(description.source).read_text(encoding="utf-8")
        self._plant_msg_type = ChainParameters
        names = list(description.channels)
        declared = self.node.declare_parameter(
            "channels", names, ParameterDescriptor(read_only=True)
        ).value
        if list(declared) != names:
            raise DescriptionError(f"channels: set by the description ({names}), not a parameter")
        nominal = description.nominal_values()
        channels = []
        for index, name in enumerate(names):
            values = {
                p: self.node.declare_parameter(f"{name}.{p}", float(v)).value
                for p, v in nominal.items()
            }
            twin = ChainTwin(
                ChainModel(description, values),
                period_s,
                delay,
                channel_noise_seed(seed, index),
            )
            channels.append(self._channel(name, twin, ChainParameters, CHAIN_PARAMETERS_TOPIC))
        return channels

    # --- model --------------------------------------------------------------------------------

    def _publish_params(self, channel: _Channel) -> None:
        msg = self._plant_msg_type()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        if self.chain is None:
            channel.twin.plant.fill_msg(msg)
        else:
            values = channel.twin.plant.values
            msg.model, msg.channel = self.chain.name, channel.name
            msg.description = self._description_text
            msg.names = list(values)
            msg.values = [float(v) for v in values.values()]
        channel.pub_params.publish(msg)

    def _change_model(self, channel: _Channel, params: Any, source: str) -> None:
        channel.twin.set_plant(params)
        self._publish_params(channel)
        where = f" of channel {channel.name}" if channel.name else ""
        self.node.get_logger().info(f"plant parameters{where} applied ({source})")

    def _models_with(self, updates: dict[str, Any]) -> dict[int, Any]:
        """The new model of every channel ``updates`` change (validated; nothing applied)."""
        if self.chain is None:
            unknown = sorted(set(updates) - set(MODEL_PARAMETERS))
            if unknown:
                raise ParameterError(f"{unknown[0]}: cannot be changed while running")
            return {0: self.channels[0].twin.plant.replace(**updates)}
        index = {c.name: i for i, c in enumerate(self.channels)}
        per_channel: dict[int, dict[str, Any]] = {}
        for full_name, value in updates.items():
            channel, _, pname = full_name.partition(".")
            if channel not in index or not pname:
                raise ParameterError(f"{full_name}: cannot be changed while running")
            per_channel.setdefault(index[channel], {})[pname] = value
        return {
            i: self.channels[i].twin.plant.replace(**values) for i, values in per_channel.items()
        }

    def _on_set_parameters(self, changes):
        from rcl_interfaces.msg import SetParametersResult

        try:
            models = self._models_with({c.name: c.value for c in changes})
        except _INVALID as exc:
            self.node.get_logger().warning(f"plant parameter change rejected: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        for i, model in models.items():
            self._change_model(self.channels[i], model, "parameter service")
        return SetParametersResult(successful=True, reason="applied")

    # --- who is on the loop's topics -----------------------------------------------------

    def _refuse_second_loop(self) -> None:
        """Exit (SystemExit naming it) if another live node publishes a load_cell of this twin.

        DDS lists a killed process for ~20 s: a listed publisher whose process is gone (its
        endpoint's GUID names it) does not count, so a twin restarted after a kill starts; one
        whose process runs counts, whether or not it answers a parameter probe
        (:meth:`_probe`) in time on a loaded machine.
        """
        deadline = time.monotonic() + ONE_LOOP_DISCOVERY_S
        for channel in self.channels:  # while discovery runs: not on the first sample
            channel.twin.load_kernels()
        self._other_load_cell_publishers()  # at least once, however long the loading took
        while time.monotonic() < deadline:
            time.sleep(0.05)
            self._other_load_cell_publishers()
        self._refuse_live_others()

    def _other_load_cell_publishers(self) -> None:
        """Add the other nodes the graph lists on our load_cell topics to ``_suspects``."""
        me = f"{self.node.get_namespace().rstrip('/')}/{self.node.get_name()}"
        for channel in self.channels:
            topic = channel.pub_sample.topic_name
            names = publisher_nodes(self.node, topic)
            if me in names:
                names.remove(me)  # our own publisher (another twin may share our name)
            for name in names:
                if name != UNKNOWN_NODE:  # not yet named by discovery: next time
                    self._suspects.setdefault(name, topic)

    def _refuse_live_others(self) -> None:
        """SystemExit naming the first live suspect that started before this twin (by its
        answer to a probe, else by its process's start; each suspect looked at once): of two
        twins, the newcomer refuses."""
        for other, topic in self._suspects.items():
            if other in self._probed:
                continue
            pids = publisher_processes(self.node, topic).get(other, set())
            if not pids:  # only this process's own publishers (a namesake of ours) so far
                continue
            self._probed.add(other)
            starts = [process_start_ticks(pid) for pid in pids if pid is not None]
            started = min((t for t in starts if t is not None), default=None)
            gone = started is None and None not in pids
            answered, other_start_ns = (False, None) if gone else self._probe(other)
            if not answered and started is not None:
                # Its process runs (a loaded machine, or stopped): a live loop all the same,
                # and of two, the one whose process started later refuses.
                if started <= self._process_start:
                    raise SystemExit(
                        f"sftb-twin: another node publishes {topic}: {other}, whose process "
                        f"is alive but did not answer within {PROBE_S:g} s; one loop per "
                        "namespace (stop it, or start this twin in another namespace with "
                        "--namespace)"
                    )
                self.node.get_logger().warning(
                    f"{other} also publishes {topic} and does not answer; its process started "
                    "after this twin's, so it is the one that refuses"
                )
            elif not answered:
                self.node.get_logger().warning(
                    f"{other} is listed as a publisher of {topic} but "
                    f"{'its process is gone' if gone else 'does not answer'} (a process that "
                    "was killed: DDS lists it for ~20 s); starting"
                )
            elif other_start_ns is not None and other_start_ns > self.start_time_ns:
                self.node.get_logger().warning(
                    f"{other} also publishes {topic}; it started after this twin, so it is "
                    "the one that refuses"
                )
            else:
                raise SystemExit(
                    f"sftb-twin: another node publishes {topic}: {other}; one loop per "
                    "namespace (stop it, or start this twin in another namespace with "
                    "--namespace)"
                )

    def _probe(self, node_name: str) -> tuple[bool, int | None]:
        """Ask ``node_name`` for its ``start_time_ns`` (from a probe node of our own: this
        twin may have the same name and must not answer itself).

        Returns
        -------
        tuple
            Whether it answered within ``PROBE_S``, and its start [ns since the epoch]
            (None when it is not a twin: it has no such parameter).
        """
        import rclpy
        from rcl_interfaces.msg import ParameterType
        from rcl_interfaces.srv import GetParameters
        from rclpy.executors import SingleThreadedExecutor

        probe = rclpy.create_node(f"twin_probe_{os.getpid()}", context=self.node.context)
        executor = SingleThreadedExecutor(context=self.node.context)
        executor.add_node(probe)
        try:
            client = probe.create_client(GetParameters, f"{node_name}/get_parameters")
            deadline = time.monotonic() + PROBE_S
            futures: list = []
            sent = 0.0
            while time.monotonic() < deadline and not any(f.done() for f in futures):
                # Resent every 0.5 s: a first request can precede the match of our replies.
                if client.service_is_ready() and time.monotonic() - sent > 0.5:
                    request = GetParameters.Request(names=["start_time_ns"])
                    futures.append(client.call_async(request))
                    sent = time.monotonic()
                executor.spin_once(timeout_sec=0.05)
            done = [f.result() for f in futures if f.done()]
            if not done:
                return False, None
            values = done[0].values
            if values and values[0].type == ParameterType.PARAMETER_INTEGER:
                return True, values[0].integer_value
            return True, None
        finally:
            executor.remove_node(probe)
            probe.destroy_node()

    def _check_command_publishers(self) -> None:
        """Recompute each channel's foreign command publishers (and log a change); during
        the first :data:`ONE_LOOP_WATCH_S`, refuse a second live load_cell publisher too
        (discovery of an existing one can take longer than the start-up check)."""
        if time.monotonic() - self._started < ONE_LOOP_WATCH_S:
            self._other_load_cell_publishers()
            self._refuse_live_others()
        for channel in self.channels:
            self._update_foreign(channel)

    def _update_foreign(self, channel: _Channel) -> None:
        infos = self.node.get_publishers_info_by_topic(channel.command_topic)
        names = [f"{i.node_namespace.rstrip('/')}/{i.node_name}" for i in infos]
        foreign = sorted({n for n in names if n != channel.controller})
        channel.publisher_count = len(infos)
        if foreign != channel.foreign:
            log = self.node.get_logger()
            if foreign:
                log.error(
                    f"second publisher on {channel.command_topic}: {', '.join(foreign)}; the "
                    f"twin takes commands only from {channel.controller}: every command "
                    "ignored until it leaves"
                )
            else:
                log.info(f"{channel.command_topic}: only {channel.controller} publishes again")
            channel.foreign = foreign

    def _on_reset(self, request, response):
        if request.request_id and request.request_id == self._last_reset[0]:
            # A client that heard no answer sends its reset again: answered, not applied twice
            # (a second reset would restart the trial under way).
            response.success, response.message = self._last_reset[1]
            return response
        self._reset_once(request, response)
        if response.success:
            self._last_reset = (request.request_id, (True, response.message))
        return response

    def _reset_once(self, request, response) -> None:
        try:
            signals = signals_from_msgs(request.disturbances)
            if self.chain is None and signals:
                raise DescriptionError(
                    f"model {SFTB_MODEL} has no disturbance inputs (got {', '.join(signals)})"
                )
            for index, channel in enumerate(self.channels):
                seed = channel_noise_seed(request.noise_seed, index) if request.reseed else None
                channel.twin.reset(seed, signals)  # the first one validates the signals
        except DescriptionError as exc:
            response.success, response.message = False, f"reset refused: {exc}"
            self.node.get_logger().warning(response.message)
            return
        self.remaining = int(request.run_steps) or -1
        for channel in self.channels:
            channel.command_v = SAFE_COMMAND_V
            channel.unanswered.clear()
        response.success = True
        response.message = f"twin at rest, seed {self.channels[0].twin.noise_seed}, " + (
            f"running {request.run_steps} samples" if request.run_steps else "running freely"
        )
        if self.clipped_commands or self.ignored_commands:
            response.message += (
                f"; since the last reset {self.clipped_commands} command(s) clipped to the "
                f"actuator envelope {ACTUATOR_LIMITS_V} V, {self.ignored_commands} ignored "
                "(foreign publisher)"
            )
        self.clipped_commands = self.ignored_commands = 0
        if self.chain is not None:
            response.message += f", disturbances: {', '.join(signals) or 'none'}"
        self.episode += 1
        for channel in self.channels:
            channel.msg.header.frame_id = episode_frame_id(channel.name, self.episode)
        self.node.get_logger().info(response.message)
        if self.mode == "lockstep":
            self._start_lockstep()

    # --- samples ------------------------------------------------------------------------------

    def _publish_sample(self) -> None:
        """Publish the current sample of every channel (lockstep: /clock first)."""
        clock = self._clock  # the messages are refilled each sample (publish serialises at once)
        lockstep = self.mode == "lockstep"
        if lockstep:
            stamp_ns = self.channels[0].twin.stamp_ns
            sec, nanosec = divmod(stamp_ns, 1_000_000_000)
            clock.clock.sec, clock.clock.nanosec = sec, nanosec
            self.pub_clock.publish(clock)
        else:
            now = self.node.get_clock().now().to_msg()
            sec, nanosec = now.sec, now.nanosec
        for channel in self.channels:
            pressure_pa = channel.twin.measure()
            self._send(channel, sec, nanosec, pressure_pa)
            if lockstep:
                channel.unanswered.append((stamp_ns, pressure_pa))
        self._sent_wall = time.monotonic()

    @staticmethod
    def _send(channel: _Channel, sec: int, nanosec: int, pressure_pa: float) -> None:
        """Publish one load-cell sample on ``channel`` (its message refilled)."""
        msg = channel.msg
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
        msg.fluid_pressure = pressure_pa
        msg.variance = channel.noise_variance
        channel.pub_sample.publish(msg)

    def _publish_next(self) -> None:
        """Lockstep: publish the current sample, one fewer to go."""
        self._publish_sample()
        if self.remaining > 0:
            self.remaining -= 1

    def _start_lockstep(self) -> None:
        """Publish sample 0 (and the ones that need no answer yet)."""
        if self.remaining != 0:
            self._publish_next()
            self._run_ahead()

    def _run_ahead(self) -> None:
        """Advance and publish while every channel has the command acting next."""
        while self.remaining != 0 and all(
            c.twin.ready and len(c.unanswered) < LOCKSTEP_MAX_IN_FLIGHT for c in self.channels
        ):
            for c in self.channels:
                c.twin.advance()
            self._publish_next()

    def _on_command(self, channel: _Channel, msg) -> None:
        u = msg.command_v
        if not math.isfinite(u):
            self.rejected_commands += 1
            self.node.get_logger().warning(f"command rejected: not finite ({u})")
            return
        if channel.command_sub.get_publisher_count() != channel.publisher_count:
            self._update_foreign(channel)  # a writer came or went: who is it?
        if channel.foreign:
            self.ignored_commands += 1
            channel.command_v = SAFE_COMMAND_V
            return
        if self.mode == "realtime":
            channel.command_v = self._clip(u)
            return
        if msg.header.frame_id != channel.msg.header.frame_id:
            self.stale_commands += 1  # an answer to an earlier episode's sample
            return
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if not channel.unanswered or stamp_ns != channel.unanswered[0][0]:
            return  # an answer to an older sample (retransmission), a repeat, or out of turn
        channel.unanswered.popleft()
        channel.twin.enqueue(self._clip(u))
        self._run_ahead()

    def _clip(self, u: float) -> float:
        """``u`` [V] inside the actuator envelope (clipped, counted and logged if outside)."""
        lo, hi = ACTUATOR_LIMITS_V
        if lo <= u <= hi:
            return u
        self.clipped_commands += 1
        if self.clipped_commands == 1 or self.clipped_commands % 1000 == 0:
            self.node.get_logger().warning(
                f"command {u:g} V outside the actuator envelope [{lo:g}, {hi:g}] V: clipped "
                f"({self.clipped_commands} since the last reset)"
            )
        return min(max(u, lo), hi)

    def _retransmit(self) -> None:
        # The unanswered samples again, on the channels that wait for them (same stamps and
        # values; /clock is not repeated).
        if time.monotonic() - self._sent_wall <= self.retransmit_s:
            return
        for channel in self.channels:
            for stamp_ns, pressure_pa in channel.unanswered:
                self._send(channel, *divmod(stamp_ns, 1_000_000_000), pressure_pa)
        self._sent_wall = time.monotonic()

    def _realtime_tick(self) -> None:
        now = time.monotonic()
        period_s = self.channels[0].twin.period_s
        steps = max(1, round((now - self._last_step_wall) / period_s))
        if steps > 1:
            self.late_steps += 1
        for _ in range(steps):
            for channel in self.channels:
                channel.twin.apply(channel.command_v)
        self._last_step_wall += steps * period_s
        self._publish_sample()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-twin``."""
    return run_node("sftb-twin", build_parser(), TwinNode, argv)


if __name__ == "__main__":
    sys.exit(main())
