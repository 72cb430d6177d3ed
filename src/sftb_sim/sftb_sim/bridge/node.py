"""``sftb-bridge``: the controller's ``load_cell`` / ``command`` contract against a real rig.

The bridge stands where the twin stands in the loop: it publishes ``load_cell``
(sensor_msgs/FluidPressure [Pa], ``variance`` [Pa^2]) and subscribes ``command``
(sftb_msgs/ActuatorCommand [V]), both with the twin's sample QoS (``rosutil.sample_qos``), so the
controller cannot tell twin from rig.  It runs in real time: a reader thread publishes
each valid sample from the rig stamped on the rig's sample clock when it carries a sequence
number (see :mod:`sftb_sim.bridge.core`), else with its receive time (node clock); each command is
calibrated, range-checked and sent to the rig from the executor thread.  Malformed frames
and out-of-range or non-finite readings are counted and never published; the counters are
logged every ``stats_period_s`` and at exit.  A command the bridge sends on more than one
period after its sample's stamp (it acts on the rig one or more samples later than the loop's
delay says) is published on ``late_command`` (the stats' ``late_commands`` count those that
arrived that late)
(sensor_msgs/TimeReference: ``header`` the command's, so its stamp is the sample it answers;
``time_ref`` the first sample instant after it was sent, ``stamp + ceil(latency / period) *
period``, from which the rig acts on it), so that a recording tells when each command acted
(``sftb-calibrate`` places them so); on time, nothing is published.  Watchdogs (see
:mod:`sftb_sim.bridge.core`) put the actuator to ``safe_command_v`` when the rig or the
controller goes silent, and the bridge sends the safe value once more when it exits.

Transports: :mod:`sftb_sim.bridge.daq` (CAN, UDP, NI-DAQmx, LabJack); frame layouts and
calibration: :mod:`sftb_sim.bridge.codec`.  A test runs the bridge in-process on a
python-can ``virtual`` bus by passing the bus to :class:`BridgeNode`.

Exit codes: 0 after Ctrl-C / SIGTERM, 1 for a bad configuration or a transport that does
not open, 2 when the selected adapter's Python package is not installed.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from sftb_sim.bridge.codec import (
    Calibration,
    CodecConfigError,
    DbcSignalCodec,
    FrameLayout,
    SignalCodec,
)
from sftb_sim.bridge.core import BridgeCore, FaultChange, Outgoing
from sftb_sim.bridge.daq import (
    ADAPTERS,
    CanAdapter,
    LabJackAdapter,
    MissingDriverError,
    NidaqmxAdapter,
    RigAdapter,
    RigError,
    UdpAdapter,
    can_bus_factory,
)
from sftb_sim.contracts import (
    ACTUATOR_LIMITS_V,
    COMMAND_TOPIC,
    DEFAULT_NAMESPACE,
    DEFAULT_PERIOD_S,
    LATE_COMMAND_TOPIC,
    LOAD_CELL_TOPIC,
    SAFE_COMMAND_V,
)
from sftb_sim.rosutil import (
    PUBLISHER_DISCOVERY_S,
    NodeParameter,
    UnknownParameterError,
    add_rt_priority_argument,
    apply_network_defaults,
    apply_rt_priority,
    declare_parameters,
    freeze_startup_heap,
    node_parser,
    other_publishers,
    parameter_type_reason,
    reject_unknown_parameters,
    sample_qos,
    sample_writer_qos,
    spin,
    stop_on_signals,
    watchdog_check_period,
)

if TYPE_CHECKING:
    import can
    import rclpy.context

#: Longest a reader-thread read blocks [s] (bounds the shutdown time).
READ_TIMEOUT_S = 0.05

#: Every ROS parameter of the bridge, each fixed at start (as ``--help`` prints them).
_TABLE: tuple[tuple[str, Any, str], ...] = (
    ("adapter", "can", f"rig transport: {' | '.join(ADAPTERS)}"),
    ("period", DEFAULT_PERIOD_S, "nominal sample period of the rig = controller period [s]"),
    ("watchdog_periods", 20, "no valid sample for this many periods -> safe command [periods]"),
    ("command_watchdog_periods", 20, "no command for this many periods -> safe command [periods]"),
    (
        "safe_command_v",
        SAFE_COMMAND_V,
        f"safe actuator command, inside the actuator envelope {list(ACTUATOR_LIMITS_V)} [V]",
    ),
    ("noise_variance", 0.0, "variance published with every sample [Pa^2]"),
    ("header_frame_id", "load_cell", "frame_id of the published samples"),
    ("stats_period_s", 10.0, "log the counters every this many seconds, 0 = only at exit [s]"),
    # calibration
    ("pressure_gain", 1.0, "pressure per raw input unit [Pa/raw]"),
    ("pressure_offset", 0.0, "pressure at raw input 0 [Pa]"),
    ("p_min", -1.0e6, "smallest valid pressure; below: counted, not published [Pa]"),
    ("p_max", 1.0e6, "largest valid pressure; above: counted, not published [Pa]"),
    ("command_gain", 1.0, "raw output units per volt of command [raw/V]"),
    ("command_offset", 0.0, "raw output at a 0 V command [raw]"),
    ("command_raw_min", -10.0, "smallest raw output; commands are clipped [raw]"),
    ("command_raw_max", 10.0, "largest raw output; commands are clipped [raw]"),
    # CAN
    ("can_interface", "socketcan", "python-can interface (socketcan, pcan, kvaser, virtual, ...)"),
    ("can_channel", "can0", "python-can channel"),
    ("can_bitrate", 500000, "CAN bit rate, 0 = keep the interface's setting [bit/s]"),
    ("dbc_file", "", "DBC file; empty = built-in frame layouts for both directions"),
    ("load_message", "", "DBC load-cell message: name or frame id; empty = built-in layout"),
    ("load_signal", "", "DBC load-cell signal name"),
    ("command_message", "", "DBC command message: name or frame id; empty = built-in layout"),
    ("command_signal", "", "DBC command signal name"),
    *(
        (f"{d}_frame_{k}", v, f"built-in {d} frame: {doc}")
        for d, fid, bits, scale in (("load", 0x100, 32, 1.0), ("command", 0x200, 16, 1e-3))
        for k, v, doc in (
            ("id", fid, "CAN identifier"),
            ("extended_id", False, "29-bit identifier"),
            ("length", 8, "data length every frame has [bytes]"),
            ("byte_offset", 0, "first byte of the integer field [bytes]"),
            ("bits", bits, "field width: 8, 16, ..., 64 [bits]"),
            ("signed", True, "two's-complement field"),
            ("byte_order", "little", "little | big"),
            ("scale", scale, "raw units per count [raw]"),
            ("offset", 0.0, "raw value of count 0 [raw]"),
        )
    ),
    (
        "load_frame_counter_bits",
        0,
        "built-in load frame: width of its unsigned sample counter (+1 per sample), 0 = none "
        "(samples stamped on arrival), 8 | 16 | 32 [bits]",
    ),
    (
        "load_frame_counter_byte_offset",
        0,
        "built-in load frame: first byte of the counter, in the frame's byte order [bytes]",
    ),
    # UDP
    ("udp_bind_address", "127.0.0.1", "address the bridge receives samples on"),
    ("udp_bind_port", 15800, "port the bridge receives samples on"),
    ("udp_peer_address", "127.0.0.1", "the DAQ box: samples from it, commands to it"),
    ("udp_peer_port", 15801, "port of the DAQ box that takes commands"),
    # NI-DAQmx
    ("nidaqmx_ai", "Dev1/ai0", "NI-DAQmx analog input channel"),
    ("nidaqmx_ao", "Dev1/ao0", "NI-DAQmx analog output channel"),
    ("nidaqmx_ai_range", [-10.0, 10.0], "analog input range [V]"),
    ("nidaqmx_ao_range", [-10.0, 10.0], "analog output range [V]"),
    # LabJack
    ("labjack_device_type", "ANY", "LJM device type (ANY, T4, T7, T8)"),
    ("labjack_connection", "ANY", "LJM connection type (ANY, USB, ETHERNET, WIFI)"),
    ("labjack_identifier", "ANY", "LJM identifier (ANY, serial number, IP, name)"),
    ("labjack_ain", "AIN0", "LabJack analog input register"),
    ("labjack_dac", "DAC0", "LabJack analog output register"),
    ("labjack_dac_range", [0.0, 5.0], "LabJack DAC output range [V]"),
)
PARAMETERS: tuple[NodeParameter, ...] = tuple(NodeParameter(*row) for row in _TABLE)
DEFAULTS: dict[str, Any] = {spec.name: spec.default for spec in PARAMETERS}


class BridgeConfigError(ValueError):
    """A parameter of the bridge is invalid."""


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-bridge``."""
    return node_parser(
        "sftb-bridge",
        "Bridge between the SFTB controller and a real rig: publishes load_cell [Pa] from the "
        "rig's load cell and sends each command [V] to its actuator, over CAN (python-can, "
        "built-in layout or DBC), UDP, NI-DAQmx or LabJack.",
        PARAMETERS,
        "bridge",
    )


def _typed(name: str, value: Any) -> Any:
    """``value`` of parameter ``name`` coerced to the type of its default."""
    default = DEFAULTS[name]
    ok = True
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    else:  # a [lo, hi] range
        ok = (
            isinstance(value, Sequence)
            and len(value) == 2
            and all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)
            and value[0] < value[1]
        )
        value = [float(v) for v in value] if ok else value
    if not ok:
        raise BridgeConfigError(f"{name}: expected a value like {default!r} (got {value!r})")
    return value


def calibration_from(p: dict[str, Any]) -> Calibration:
    """The calibration given by the parameters ``p``."""
    return Calibration(
        pressure_gain=p["pressure_gain"],
        pressure_offset=p["pressure_offset"],
        p_min=p["p_min"],
        p_max=p["p_max"],
        command_gain=p["command_gain"],
        command_offset=p["command_offset"],
        command_raw_min=p["command_raw_min"],
        command_raw_max=p["command_raw_max"],
    )


def codec_from(p: dict[str, Any], direction: str) -> SignalCodec:
    """The ``"load"`` or ``"command"`` signal: the DBC one when ``dbc_file`` and the
    direction's message are set, else the built-in layout ``{direction}_frame_*``."""
    message = p[f"{direction}_message"].strip()
    if p["dbc_file"] and message:
        signal_name = p[f"{direction}_signal"].strip()
        if not signal_name:
            raise BridgeConfigError(f"{direction}_signal: required with {direction}_message")
        return DbcSignalCodec(p["dbc_file"], message, signal_name)
    if message:
        raise BridgeConfigError(f"{direction}_message: needs dbc_file")
    fields = ("id", "extended_id", "length", "byte_offset", "bits", "signed", "byte_order")
    kwargs = {k: p[f"{direction}_frame_{k}"] for k in (*fields, "scale", "offset")}
    return FrameLayout(frame_id=kwargs.pop("id"), **kwargs)


def counter_from(p: dict[str, Any], load: SignalCodec) -> FrameLayout | None:
    """The built-in load frame's sample counter (None when ``load_frame_counter_bits`` is 0).

    Raises
    ------
    BridgeConfigError
        For a width other than 0, 8, 16, 32, a counter with a DBC signal, or one that
        overlaps the load-cell field.
    """
    bits = p["load_frame_counter_bits"]
    if bits == 0:
        return None
    if bits not in (8, 16, 32):
        raise BridgeConfigError(f"load_frame_counter_bits: 0, 8, 16 or 32 (got {bits!r})")
    if not isinstance(load, FrameLayout):
        raise BridgeConfigError("load_frame_counter_bits: only with the built-in load frame")
    offset = p["load_frame_counter_byte_offset"]
    counter = FrameLayout(
        frame_id=load.frame_id, length=load.length, byte_offset=offset, bits=bits,
        signed=False, byte_order=load.byte_order, extended_id=load.extended_id,
    )  # fmt: skip
    field = range(load.byte_offset, load.byte_offset + load.bits // 8)
    if any(b in field for b in range(offset, offset + bits // 8)):
        raise BridgeConfigError(
            f"load_frame_counter_byte_offset: a {bits}-bit counter at byte {offset} overlaps "
            f"the load-cell field (bytes {field.start}..{field.stop - 1})"
        )
    return counter


def adapter_from(p: dict[str, Any], can_bus: can.BusABC | None = None) -> RigAdapter:
    """The rig adapter selected by the parameters ``p``.

    Parameters
    ----------
    p : dict
        Parameter values.
    can_bus : can.BusABC, optional
        An already-built bus for the ``can`` adapter (tests: a ``virtual`` bus).

    Raises
    ------
    BridgeConfigError, CodecConfigError
        For a bad parameter.
    MissingDriverError
        When the adapter's Python package is not installed.
    """
    kind = p["adapter"]
    if kind == "can":
        load, command = codec_from(p, "load"), codec_from(p, "command")
        counter = counter_from(p, load)
        if can_bus is not None:
            return CanAdapter(load, command, lambda: can_bus, counter=counter)
        fd = max(load.length, command.length) > 8
        bus = can_bus_factory(p["can_interface"], p["can_channel"], p["can_bitrate"], fd)
        rate = f" at {p['can_bitrate']} bit/s" if p["can_bitrate"] else ""
        label = f"CAN {p['can_interface']} {p['can_channel']}{rate}"
        return CanAdapter(load, command, bus, label, counter=counter)
    if kind == "udp":
        return UdpAdapter(
            p["udp_bind_address"], p["udp_bind_port"], p["udp_peer_address"], p["udp_peer_port"]
        )
    if kind == "nidaqmx":
        return NidaqmxAdapter(
            p["nidaqmx_ai"], p["nidaqmx_ao"], p["nidaqmx_ai_range"], p["nidaqmx_ao_range"],
            p["period"],
        )  # fmt: skip
    if kind == "labjack":
        return LabJackAdapter(
            p["labjack_device_type"], p["labjack_connection"], p["labjack_identifier"],
            p["labjack_ain"], p["labjack_dac"], p["labjack_dac_range"], p["period"],
        )  # fmt: skip
    raise BridgeConfigError(f"adapter: must be one of {ADAPTERS} (got {kind!r})")


class BridgeNode:
    """The ROS side of the bridge: parameters, topics, reader thread, timers.

    Parameters
    ----------
    name, namespace : str
        Node name and namespace.
    can_bus : can.BusABC, optional
        Use this bus for the ``can`` adapter instead of opening one from the parameters.
    context : rclpy.context.Context, optional
        The ROS context (default: the global one).
    parameter_overrides : list of rclpy.parameter.Parameter, optional
        Parameter values, as ``--ros-args -p`` would give them.

    Raises
    ------
    BridgeConfigError
        For a bad parameter.
    MissingDriverError
        When the selected adapter's Python package is not installed.

    Notes
    -----
    Call :meth:`start` to open the rig and start the reader thread, :meth:`close` at the
    end (sends the safe value, logs the counters, closes the rig, destroys the node).
    """

    def __init__(
        self,
        name: str = "bridge",
        namespace: str = DEFAULT_NAMESPACE,
        can_bus: can.BusABC | None = None,
        context: rclpy.context.Context | None = None,
        parameter_overrides: list | None = None,
    ) -> None:
        import rclpy.node
        from sensor_msgs.msg import FluidPressure, TimeReference

        from sftb_msgs.msg import ActuatorCommand

        self.node = node = rclpy.node.Node(
            name, namespace=namespace, context=context, parameter_overrides=parameter_overrides
        )
        try:
            declared = declare_parameters(node, PARAMETERS, dynamic_typing=True)
            p = {pname: _typed(pname, value) for pname, value in declared.items()}
            self.adapter = adapter_from(p, can_bus)
            calibration = calibration_from(p).within(self.adapter.value_range)
            self.core = BridgeCore(
                calibration,
                p["period"],
                p["watchdog_periods"],
                p["command_watchdog_periods"],
                p["safe_command_v"],
                time.monotonic(),
                getattr(self.adapter, "sequence_modulus", 1 << 32),
            )
        except (CodecConfigError, ValueError) as exc:
            node.destroy_node()
            raise BridgeConfigError(str(exc)) from None
        except MissingDriverError:
            node.destroy_node()
            raise
        self.params = p
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._running = False
        self._msg_type = FluidPressure

        reliable = sample_qos()
        self.pub_sample = node.create_publisher(
            FluidPressure, LOAD_CELL_TOPIC, sample_writer_qos(True)
        )
        self.pub_late = node.create_publisher(
            TimeReference, LATE_COMMAND_TOPIC, sample_writer_qos(True)
        )
        self._late_msg = TimeReference(source="sftb-bridge")
        node.create_subscription(ActuatorCommand, COMMAND_TOPIC, self._on_command, reliable)

    # --- life cycle -------------------------------------------------------------------------

    def check_alone(self, discovery_s: float) -> None:
        """Refuse to run next to another publisher of ``load_cell`` (one loop per namespace).

        Raises
        ------
        BridgeConfigError
            Naming the other publishing node(s).
        """
        if others := other_publishers(self.node, LOAD_CELL_TOPIC, discovery_s):
            raise BridgeConfigError(
                f"load_cell: {self.node.resolve_topic_name('load_cell')} already has a "
                f"publisher ({', '.join(others)}); one loop per namespace: stop it or start "
                "the bridge in another namespace (--namespace)"
            )

    def start(self) -> None:
        """Open the rig, arm the watchdogs and start the reader thread.

        Raises
        ------
        RigError
            If the transport does not open.
        """
        self.adapter.open()
        check_s = watchdog_check_period(min(self.core.rig_watchdog_s, self.core.command_watchdog_s))
        self.node.create_timer(check_s, self._watchdog)
        if self.params["stats_period_s"] > 0.0:
            self.node.create_timer(self.params["stats_period_s"], self.log_stats)
        self._reader = threading.Thread(target=self._read_loop, name="sftb-bridge-rx", daemon=True)
        self._reader.start()
        with self._lock:  # armed last: the setup above does not count against the rig
            self.core.arm(time.monotonic())
        self._running = True
        core, p = self.core, self.params
        cal = core.calibration
        self.node.get_logger().info(
            f"bridge up: {self.adapter.describe()}; pressure = raw * {cal.pressure_gain:g} "
            f"{cal.pressure_offset:+g} Pa, valid [{cal.p_min:g}, {cal.p_max:g}] Pa; command raw = "
            f"V * {cal.command_gain:g} {cal.command_offset:+g}, clipped to "
            f"[{cal.command_raw_min:g}, {cal.command_raw_max:g}]; period {p['period']:g} s, "
            f"watchdogs rig {core.rig_watchdog_s:g} s / controller {core.command_watchdog_s:g} s,"
            f" safe {p['safe_command_v']:g} V ({core.safe.raw:g} raw)"
        )

    def close(self) -> None:
        """Stop the reader, send the safe value, log the counters, close rig and node."""
        was_running, self._running = self._running, False
        self._stop.set()
        if self._reader is not None:
            self._reader.join(timeout=2.0)
        if was_running:
            with self._lock:
                out = self.core.safe_command(time.monotonic())
            self._send(out)
        self.log_stats()
        self.adapter.close()
        self.node.destroy_node()

    # --- rig -> ROS -------------------------------------------------------------------------

    def _read_loop(self) -> None:
        try:
            self._read_until_stopped()
        except Exception as exc:  # a bug: say so; the rig watchdog then holds the actuator safe
            self.node.get_logger().fatal(f"reader thread stopped: {exc!r}")
            raise

    def _read_until_stopped(self) -> None:
        log = self.node.get_logger()
        clock = self.node.get_clock()
        while not self._stop.is_set():
            try:
                readings = self.adapter.read(READ_TIMEOUT_S)
            except RigError as exc:
                with self._lock:
                    self.core.count("read_errors")
                log.error(f"rig read failed: {exc}", throttle_duration_sec=1.0)
                self._stop.wait(READ_TIMEOUT_S)
                continue
            for reading in readings:
                arrival_ns = clock.now().nanoseconds
                with self._lock:
                    pressure = self.core.on_reading(reading, time.monotonic())
                    # On the rig's sample clock when the reading carries its sequence number.
                    stamp_ns = self.core.sample_stamp_ns(arrival_ns) if pressure is not None else 0
                    changes = self.core.drain_changes()
                self._log_changes(changes)
                if pressure is not None:
                    msg = self._msg_type()
                    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
                    msg.header.frame_id = self.params["header_frame_id"]
                    msg.fluid_pressure = pressure
                    msg.variance = self.params["noise_variance"]
                    self.pub_sample.publish(msg)

    # --- ROS -> rig -------------------------------------------------------------------------

    def _on_command(self, msg) -> None:
        if not self._running:
            return  # not started, or closing: the rig is not open
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        now_ns = self.node.get_clock().now().nanoseconds
        latency_s = (now_ns - stamp_ns) * 1e-9 if stamp_ns else None
        with self._lock:
            out = self.core.on_command(msg.command_v, time.monotonic(), latency_s, msg.safe)
            changes = self.core.drain_changes()
        self._log_changes(changes)
        if out is None:
            self.node.get_logger().warning(
                f"command rejected: not finite ({msg.command_v})", throttle_duration_sec=1.0
            )
            return
        self._send(out)
        # Late: sent more than a period after its sample (the rig first, then this check).
        sent_ns = self.node.get_clock().now().nanoseconds
        period_ns = round(self.params["period"] * 1e9)
        if stamp_ns and not msg.safe and sent_ns - stamp_ns > period_ns:
            late = self._late_msg
            late.header = msg.header
            acts_ns = stamp_ns - (-(sent_ns - stamp_ns) // period_ns) * period_ns
            late.time_ref.sec, late.time_ref.nanosec = divmod(acts_ns, 1_000_000_000)
            self.pub_late.publish(late)

    def _watchdog(self) -> None:
        if not self._running:
            return
        with self._lock:
            out = self.core.check(time.monotonic())
            changes = self.core.drain_changes()
        if out is not None:  # the rig first: a log line is a DDS publish (/rosout), may block
            self._send(out)
        self._log_changes(changes)

    def _send(self, out: Outgoing) -> None:
        try:
            self.adapter.write_command(out.raw, out.safe)
        except RigError as exc:
            with self._lock:
                self.core.count("send_errors")
            self.node.get_logger().error(f"rig send failed: {exc}", throttle_duration_sec=1.0)

    # --- log --------------------------------------------------------------------------------

    def _log_changes(self, changes: list[FaultChange]) -> None:
        log = self.node.get_logger()
        for change in changes:
            text = f"{change.fault.value}: {change.message}"
            if change.active and not change.routine:
                log.error(text)
            else:
                log.info(text)

    def stats(self) -> dict[str, int | float | list[str]]:
        """The core's counters (see :meth:`BridgeCore.stats`)."""
        with self._lock:
            return self.core.stats()

    def log_stats(self) -> None:
        """Log the counters as one line ``bridge stats: name=value ...``."""
        self.node.get_logger().info("bridge stats: " + BridgeCore.format_stats(self.stats()))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-bridge``."""
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    add_rt_priority_argument(parser)
    args, ros_args = parser.parse_known_args(argv)
    apply_rt_priority("sftb-bridge", args.rt_priority)
    apply_network_defaults()
    import rclpy
    from rclpy.exceptions import InvalidParameterTypeException
    from rclpy.signals import SignalHandlerOptions

    # Our own SIGINT/SIGTERM handling: the context stays up until the bridge has sent the
    # safe value and logged its counters, and the signal only sets an event the spin loop
    # checks between callbacks (a KeyboardInterrupt raised from a handler lands wherever the
    # main thread is; CI saw the bridge exit 1 on SIGINT). Installed for SIGINT too: Python
    # installs no handler when it starts with SIGINT ignored (a script's background job).
    rclpy.init(args=["sftb-bridge", *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    stop = stop_on_signals()
    bridge = None
    try:
        bridge = BridgeNode(args.name, args.namespace)
        reject_unknown_parameters(bridge.node)
        bridge.check_alone(PUBLISHER_DISCOVERY_S)
        bridge.start()
        freeze_startup_heap()
        spin(bridge.node, stop)
    except MissingDriverError as exc:
        print(f"sftb-bridge: {exc}", file=sys.stderr)
        return 2
    except (BridgeConfigError, RigError, UnknownParameterError) as exc:
        print(f"sftb-bridge: {exc}", file=sys.stderr)
        return 1
    except InvalidParameterTypeException as exc:
        print(f"sftb-bridge: {parameter_type_reason(exc)}", file=sys.stderr)
        return 1
    finally:
        if bridge is not None:
            bridge.close()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
