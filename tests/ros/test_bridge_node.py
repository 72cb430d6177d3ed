"""The bridge node against fake rigs: in-process on a virtual CAN bus, and end to end over
UDP with the real ``sftb-bridge`` entry point, a fake DAQ process and (last test) the real
``sftb-controller``.

The test process is the ROS peer (a private rclpy context in the session's domain): it
subscribes ``load_cell`` and answers every sample with a ``command``, as a controller does.
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator

import can
import pytest
from conftest import ROOT, SUPPORT
from fake_rig import FakeRig, bridge_parameters, pressure_of_count

from sftb_sim.contracts import REALTIME_WRITER_DEPTH
from sftb_sim.rosutil import sample_qos

FAKE_DAQ = str(SUPPORT / "fake_daq.py")
PERIOD_S = 0.002
WATCHDOG_PERIODS = 100  # 0.2 s: long enough not to trip on a loaded test machine
_namespaces = itertools.count()


def namespace() -> str:
    """A namespace of its own for each test (no cross-talk with anything else running)."""
    return f"/bridge_test_{os.getpid()}_{next(_namespaces)}"


def command_for(k: int) -> float:
    """The peer's answer to its k-th sample [V]: never 0 (0 is the safe value)."""
    return 1e-3 * (1.0 + 0.5 * math.sin(k))


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


class Peer:
    """The test's ROS side: load_cell subscriber answering with commands, in its own context.

    Parameters
    ----------
    domain_id : int
        The session's ROS domain.
    ns : str
        Namespace of the topics.
    """

    def __init__(self, domain_id: int, ns: str) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import FluidPressure

        from sftb_msgs.msg import ActuatorCommand, ControllerState

        self.context = Context()
        rclpy.init(
            context=self.context,
            domain_id=domain_id,
            signal_handler_options=SignalHandlerOptions.NO,
        )
        self.node = rclpy.create_node("bridge_test_peer", namespace=ns, context=self.context)
        reliable = sample_qos()  # the loop's own reader depth: KEEP_LAST 100 drops under load
        self._command_type = ActuatorCommand
        self.pub = self.node.create_publisher(ActuatorCommand, "command", reliable)
        self.sub = self.node.create_subscription(
            FluidPressure, "load_cell", self._on_sample, reliable
        )
        self.node.create_subscription(ControllerState, "controller_state", self._on_state, reliable)
        self.lock = threading.Lock()
        self.samples: list = []  # FluidPressure messages
        self.states: list = []  # ControllerState messages
        self.sent: list[float] = []  # commands published [V]
        self.answering = True
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.02)

    def _on_sample(self, msg) -> None:
        with self.lock:
            self.samples.append(msg)
            if not self.answering:
                return
            cmd = self._command_type()
            cmd.header = msg.header
            cmd.command_v = cmd.unsaturated_v = command_for(len(self.sent))
            self.sent.append(cmd.command_v)
            pub = self.pub
        pub.publish(cmd)

    def _on_state(self, msg) -> None:
        with self.lock:
            self.states.append(msg)

    def stop_answering(self) -> None:
        """Leave the commands to a real controller: stop answering and remove the command
        publisher (a controller takes a second publisher on its command topic for a rogue
        one and holds its safe value while it exists)."""
        with self.lock:
            self.answering = False
            pub, self.pub = self.pub, None
        self.node.destroy_publisher(pub)

    def count(self) -> int:
        with self.lock:
            return len(self.samples)

    def add(self, node) -> None:
        """Spin another node (an in-process bridge) in the peer's executor."""
        self.executor.add_node(node)

    def wait_matched(self, subscribers: bool = True) -> None:
        """Wait until a load_cell publisher (and command subscriber) has matched ours."""
        wait_for(lambda: self.sub.get_publisher_count() >= 1, 10.0, "load_cell")
        if subscribers:
            wait_for(lambda: self.pub.get_subscription_count() >= 1, 10.0, "command subscriber")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture
def peer(ros_env, monkeypatch) -> Iterator[Peer]:
    for name in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "RMW_IMPLEMENTATION"):
        monkeypatch.setenv(name, ros_env[name])
    p = Peer(int(ros_env["ROS_DOMAIN_ID"]), namespace())
    try:
        yield p
    finally:
        p.close()


# --- in-process: CAN on a python-can virtual bus ----------------------------------------------


@pytest.fixture
def can_loop(peer) -> Iterator[tuple]:
    """Bridge (in-process, on a virtual bus) + fake rig + peer, matched and running."""
    from rclpy.parameter import Parameter

    from sftb_sim.bridge.node import BridgeNode

    channel = f"bridge-test-{os.getpid()}-{time.monotonic_ns()}"
    bridge_bus = can.Bus(interface="virtual", channel=channel)
    rig_bus = can.Bus(interface="virtual", channel=channel)
    params = {
        **bridge_parameters(),
        "period": PERIOD_S,
        "watchdog_periods": WATCHDOG_PERIODS,
        "command_watchdog_periods": WATCHDOG_PERIODS,
        "noise_variance": 3.0,
        "stats_period_s": 0.0,
    }
    bridge = BridgeNode(
        "bridge",
        peer.node.get_namespace(),
        can_bus=bridge_bus,
        context=peer.context,
        parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
    )
    rig = FakeRig(rig_bus, period_s=PERIOD_S, garbage_every=3)
    peer.add(bridge.node)
    try:
        peer.wait_matched()
        wait_for(lambda: bridge.pub_sample.get_subscription_count() >= 1, 10.0, "subscriber")
        bridge.start()
        rig.start()
        yield bridge, rig
    finally:
        rig.stop()
        peer.executor.remove_node(bridge.node)
        bridge.close()
        rig_bus.shutdown()


def test_can_bridge_publishes_exactly_the_rigs_samples(peer, can_loop):
    bridge, rig = can_loop
    wait_for(lambda: peer.count() >= 10, 20.0, "the loop running")
    started = bridge.stats()  # a stalled CI machine may trip a watchdog before the first sample
    wait_for(lambda: peer.count() >= 150, 20.0, "150 samples")
    running = bridge.stats()
    rig.silent.set()
    sent, _, garbage = rig.snapshot()
    wait_for(lambda: peer.count() == len(sent), 3.0, f"all {len(sent)} samples")
    with peer.lock:
        samples, answers = list(peer.samples), list(peer.sent)
    wait_for(
        lambda: len([c for c in rig.snapshot()[1] if c]) >= len(answers), 10.0, "every command"
    )
    commands = [c for c in rig.snapshot()[1] if c]  # 0: the bridge's safe value

    assert [m.fluid_pressure for m in samples] == pytest.approx(
        [pressure_of_count(c) for c in sent], rel=1e-12, abs=1e-9
    )
    assert {m.variance for m in samples} == {3.0}
    assert {m.header.frame_id for m in samples} == {"load_cell"}
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in samples]
    assert stamps == sorted(stamps)
    assert abs(stamps[-1] * 1e-9 - time.time()) < 5.0  # receive time on the node clock
    assert commands == [round(v / 1e-7) for v in answers]

    stats = bridge.stats()
    assert stats["samples"] == len(sent)
    assert stats["foreign"] == garbage["foreign"] + garbage["extended"] > 0
    for kind in ("bad_length", "out_of_range", "bad_frame", "error_frame"):
        assert stats[kind] == garbage[kind] > 0, kind
    assert stats["non_finite"] == stats["decode_error"] == 0
    assert stats["commands_forwarded"] == len(answers)
    for kind in ("rig_timeouts", "command_timeouts"):
        assert running[kind] == started[kind], f"{kind} while the loop ran"


def test_a_late_command_is_published_with_the_instant_it_acts_from(peer, can_loop):
    """A command sent on more than a period after its sample's stamp: the bridge publishes
    ``late_command`` (its header, and the first sample instant after it was sent)."""
    from sensor_msgs.msg import TimeReference

    from sftb_msgs.msg import ActuatorCommand

    late: list = []
    peer.node.create_subscription(TimeReference, "late_command", late.append, sample_qos())
    wait_for(lambda: peer.count() >= 10, 20.0, "the loop running")
    with peer.lock:
        newest = peer.samples[-1].header.stamp
    period_ns = round(PERIOD_S * 1e9)
    stamp_ns = newest.sec * 10**9 + newest.nanosec - 10 * period_ns  # 10 periods old at least
    cmd = ActuatorCommand(command_v=1e-4, unsaturated_v=1e-4)
    cmd.header.stamp.sec, cmd.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    with peer.lock:
        peer.pub.publish(cmd)
    sent_ns = time.time_ns()

    def ours() -> list:
        return [m for m in list(late) if m.header.stamp == cmd.header.stamp]

    wait_for(lambda: bool(ours()), 10.0, "the late command's TimeReference")
    msg = ours()[0]
    acts_ns = msg.time_ref.sec * 10**9 + msg.time_ref.nanosec
    periods, rest = divmod(acts_ns - stamp_ns, period_ns)
    assert rest == 0 and periods >= 11, (periods, rest)  # after its sample's next instant
    assert acts_ns - period_ns < time.time_ns() and acts_ns > sent_ns - 5e9
    assert msg.source == "sftb-bridge"


def test_can_bridge_watchdogs(peer, can_loop, capfd):
    bridge, rig = can_loop
    wait_for(lambda: peer.count() >= 30, 20.0, "30 samples")

    rig_timeouts = bridge.stats()["rig_timeouts"]  # 0, or 1 if start-up stalled for 0.2 s
    rig.silent.set()  # (a) the rig goes quiet: the bridge commands the safe value itself
    n_commands = len(rig.snapshot()[1])
    wait_for(lambda: bridge.stats()["rig_timeouts"] == rig_timeouts + 1, 10.0, "rig watchdog")
    wait_for(lambda: 0 in rig.snapshot()[1][n_commands:], 10.0, "a safe command at the rig")
    assert "rig_silent" in bridge.stats()["faults"]
    rig.silent.clear()
    wait_for(lambda: not bridge.stats()["faults"], 10.0, "the faults to clear")
    n_samples = peer.count()
    wait_for(lambda: peer.count() > n_samples + 20, 10.0, "samples after the silence")

    peer.answering = False  # (b) the controller goes quiet
    timeouts = bridge.stats()["command_timeouts"]
    wait_for(lambda: bridge.stats()["command_timeouts"] == timeouts + 1, 10.0, "cmd watchdog")
    assert bridge.stats()["faults"] == ["controller_silent"]
    n_commands = len(rig.snapshot()[1])
    wait_for(lambda: 0 in rig.snapshot()[1][n_commands:], 10.0, "a safe command at the rig")
    n_samples = peer.count()
    wait_for(lambda: peer.count() > n_samples + 10, 10.0, "samples while commands are missing")
    peer.answering = True
    wait_for(lambda: not bridge.stats()["faults"], 10.0, "the fault to clear")

    time.sleep(0.1)  # let the log lines reach stderr
    err = capfd.readouterr().err
    assert "rig_silent: no sample from the rig for 0.2 s" in err
    assert "samples from the rig resumed" in err
    assert "controller_silent: no command from the controller for 0.2 s" in err
    assert "commands resumed" in err


# --- end to end: UDP with the real entry point ------------------------------------------------


class Lines:
    """Collects the lines of a process stream in a thread."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream) -> None:
        for line in stream:
            with self._lock:
                self.lines.append(line.rstrip("\n"))

    def snapshot(self) -> list[str]:
        with self._lock:
            return list(self.lines)

    def records(self) -> list[dict]:
        return [json.loads(s) for s in self.snapshot() if s.startswith("{")]

    def text(self) -> str:
        return "\n".join(self.snapshot())


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bridge_exe() -> str:
    path = shutil.which("sftb-bridge")
    assert path, "sftb-bridge is not on PATH (ros_ws/bootstrap.sh builds it)"
    return path


GAIN_PA, OFFSET_PA = 1.0e4, -50.0  # calibration of the UDP runs: Pa = raw * 1e4 - 50


class UdpLoop:
    """fake_daq.py + sftb-bridge (adapter udp) as processes."""

    def __init__(self, procs, ns: str, start_silent: bool = False, **params) -> None:
        self.procs, self.ns = procs, ns
        bridge_port, daq_port = free_udp_port(), free_udp_port()
        self.daq = procs.python(
            FAKE_DAQ,
            "--port", str(daq_port), "--bridge-port", str(bridge_port),
            "--period", str(PERIOD_S), "--garbage-every", "3",
            "--pressure-gain", str(GAIN_PA), "--pressure-offset", str(OFFSET_PA),
            *(["--start-silent"] if start_silent else []),
            stdin=subprocess.PIPE,
        )  # fmt: skip
        self.daq_out = Lines(self.daq.stdout)
        settings = {
            "adapter": "udp",
            "udp_bind_port": bridge_port,
            "udp_peer_port": daq_port,
            "period": PERIOD_S,
            "watchdog_periods": WATCHDOG_PERIODS,
            "command_watchdog_periods": WATCHDOG_PERIODS,
            "pressure_gain": GAIN_PA,
            "pressure_offset": OFFSET_PA,
            "p_min": -1.0e5,
            "p_max": 1.0e5,
            "command_raw_min": -0.01,
            "command_raw_max": 0.01,
            "stats_period_s": 0.5,
            **params,
        }
        self.ros_args = [a for k, v in settings.items() for a in ("-p", f"{k}:={v}")]
        self.start_bridge()

    def start_bridge(self) -> None:
        """Start ``sftb-bridge`` against the DAQ (again, after a crash: same ports)."""
        self.bridge = self.procs.start(
            bridge_exe(), "--namespace", self.ns, "--ros-args", *self.ros_args
        )
        self.bridge_err = Lines(self.bridge.stderr)

    def control(self, line: str) -> None:
        self.daq.stdin.write(line + "\n")
        self.daq.stdin.flush()

    def commands(self) -> list[dict]:
        return [r for r in self.daq_out.records() if "command" in r]

    def stop_bridge(self) -> dict[str, str]:
        """SIGINT the bridge, wait for it, return its final counters."""
        os.killpg(self.bridge.pid, signal.SIGINT)
        code = self.bridge.wait(timeout=10)
        time.sleep(0.1)  # the reader thread drains the pipe
        assert code == 0, self.bridge_err.text()
        lines = [s for s in self.bridge_err.snapshot() if "bridge stats:" in s]
        assert lines, self.bridge_err.text()
        return dict(re.findall(r"(\w+)=(\S+)", lines[-1].split("bridge stats:")[1]))


def is_subsequence(items: list, sequence: list) -> bool:
    """True when ``items`` appear in ``sequence`` in the same order."""
    it = iter(sequence)
    return all(any(x == y for y in it) for x in items)


def quiet(peer, still_s: float = 0.5, timeout_s: float = 20.0) -> None:
    """Wait until the peer has received no sample for ``still_s`` [s]."""
    deadline = time.monotonic() + timeout_s
    count, since = peer.count(), time.monotonic()
    while time.monotonic() - since < still_s:
        assert time.monotonic() < deadline, "samples keep arriving"
        time.sleep(0.05)
        if peer.count() != count:
            count, since = peer.count(), time.monotonic()


def test_udp_end_to_end_with_garbage(procs, peer):
    # Samples flow only once the peer is matched, so the bridge's count is the peer's.
    loop = UdpLoop(procs, peer.node.get_namespace(), start_silent=True)
    peer.wait_matched()
    loop.control("resume")
    wait_for(lambda: peer.count() >= 200, 20.0, "200 samples")
    loop.control("silent")
    quiet(peer)  # the datagrams in flight (the bridge's socket buffer, under load) are in
    with peer.lock:
        got = [m.fluid_pressure for m in peer.samples]
        answers = list(peer.sent)

    def received() -> list[float]:
        return [r["command"] for r in loop.commands() if r["flags"] == 0]

    wait_for(lambda: len(received()) >= len(answers), 10.0, "every command at the DAQ")
    stats = loop.stop_bridge()
    records = loop.daq_out.records()

    # Every published value is one the DAQ sent, in its order; garbage never is.
    sent = [r["raw"] * GAIN_PA + OFFSET_PA for r in records if "sample" in r]
    assert is_subsequence(got, sent)
    # The peer gets every sample the bridge published once its writer had matched the peer;
    # samples published before that reach the peer from the writer's history, which in
    # real time keeps the last REALTIME_WRITER_DEPTH (under load the writer's side of the
    # match can lag the peer's by a few hundred samples).
    published = int(stats["samples"])
    assert len(got) >= 200 and 0 <= published - len(got) <= max(
        0, published - REALTIME_WRITER_DEPTH
    )
    kinds = {r["garbage"] for r in records if "garbage" in r}
    assert kinds == {
        "bad_magic",
        "bad_length",
        "non_finite",
        "out_of_range",
        "duplicate",
        "foreign",
    }
    for counter in sorted(kinds):
        assert int(stats[counter]) > 0, counter
    # Every command reached the DAQ, unchanged (gain 1, offset 0) and in order.
    assert received() == answers
    assert int(stats["commands_forwarded"]) == len(answers)


def test_udp_watchdogs_end_to_end(procs, peer):
    loop = UdpLoop(procs, peer.node.get_namespace())
    peer.wait_matched()
    wait_for(lambda: peer.count() >= 30, 20.0, "30 samples")

    loop.control("silent")  # (a) the DAQ goes quiet
    n = len(loop.commands())
    wait_for(lambda: any(r["flags"] for r in loop.commands()[n:]), 10.0, "a safe datagram")
    safe = next(r for r in loop.commands()[n:] if r["flags"])
    assert safe["command"] == 0.0
    wait_for(lambda: "rig_silent: no sample from the rig" in loop.bridge_err.text(), 10.0, "log")
    loop.control("resume")
    wait_for(lambda: "samples from the rig resumed" in loop.bridge_err.text(), 10.0, "resumed")
    n = len(loop.commands())
    wait_for(lambda: any(not r["flags"] for r in loop.commands()[n:]), 10.0, "commands again")

    peer.answering = False  # (b) the controller goes quiet
    n = len(loop.commands())
    tripped = "controller_silent: no command from the controller for 0.2 s"
    trips, resumes = loop.bridge_err.text().count(tripped), loop.bridge_err.text().count("resumed")
    wait_for(lambda: any(r["flags"] for r in loop.commands()[n:]), 10.0, "a safe datagram")
    wait_for(lambda: loop.bridge_err.text().count(tripped) > trips, 10.0, "the fault in the log")
    peer.answering = True
    wait_for(lambda: loop.bridge_err.text().count("resumed") > resumes, 10.0, "commands resumed")
    stats = loop.stop_bridge()
    assert int(stats["rig_timeouts"]) >= 1 and int(stats["command_timeouts"]) >= 1
    assert stats["faults"] == "none"


def test_real_controller_cannot_tell_the_rig_from_the_twin(procs, peer):
    """The real controller closes the loop through the bridge; silence -> both watchdogs."""
    from sftb_msgs.msg import ControllerState

    ns = peer.node.get_namespace()
    peer.stop_answering()  # the real controller answers
    loop = UdpLoop(procs, ns)
    controller = procs.start(
        shutil.which("sftb-controller"), "--namespace", ns, "--ros-args",
        "-p", "mode:=realtime", "-p", f"period:={PERIOD_S}", "-p", "ki:=1e-6",
        "-p", f"watchdog_periods:={WATCHDOG_PERIODS}",
    )  # fmt: skip
    controller_err = Lines(controller.stderr)

    def states(code: int) -> list:
        assert controller.poll() is None, f"sftb-controller exited:\n{controller_err.text()}"
        with peer.lock:
            return [s for s in peer.states if s.fault_code == code]

    def stamp_ns(msg) -> int:
        return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec

    def published() -> dict[int, float]:
        with peer.lock:
            return {stamp_ns(m): m.fluid_pressure for m in peer.samples}

    def seen_by_peer() -> list:
        """Healthy states from the peer's first sample on: its own match to the bridge can lag
        the controller's by seconds (discovery under load)."""
        first = min(published(), default=None)
        return [
            s
            for s in states(ControllerState.FAULT_NONE)
            if first is not None and stamp_ns(s) >= first
        ]

    wait_for(lambda: len(seen_by_peer()) >= 50, 20.0, "50 states since the peer's first sample")
    ok = states(ControllerState.FAULT_NONE)
    seen = seen_by_peer()
    wait_for(lambda: all(stamp_ns(s) in published() for s in seen), 10.0, "the samples")
    samples = published()
    assert all(s.measurement_pa == samples[stamp_ns(s)] for s in seen)  # same stamp, same value
    sent_v = {s.command_v for s in ok}
    wait_for(
        lambda: sent_v & {r["command"] for r in loop.commands() if r["flags"] == 0},
        3.0,
        "the controller's commands at the DAQ",
    )

    loop.control("silent")  # the controller's own watchdog reports the fault...
    fault = ControllerState.FAULT_MEASUREMENT_TIMEOUT
    wait_for(lambda: states(fault), 5.0, "the controller's measurement timeout")
    # ... and the bridge puts the actuator to its safe value itself.
    wait_for(lambda: any(r["flags"] for r in loop.commands()), 10.0, "the bridge's safe command")
    wait_for(lambda: "rig_silent" in loop.bridge_err.text(), 10.0, "the bridge's fault log")


def test_a_second_bridge_in_the_namespace_refuses_to_start_naming_the_first(procs, peer):
    ns = peer.node.get_namespace()
    loop = UdpLoop(procs, ns)
    peer.wait_matched()
    wait_for(lambda: "bridge up" in loop.bridge_err.text(), 20.0, "the first bridge up")
    for name in ("bridge2", "bridge"):  # another node name, or the same
        second = procs.start(
            bridge_exe(), "--namespace", ns, "--name", name, "--ros-args", "-p", "adapter:=udp",
            "-p", f"udp_bind_port:={free_udp_port()}", "-p", f"udp_peer_port:={free_udp_port()}",
        )  # fmt: skip
        _, err = second.communicate(timeout=30)
        assert second.returncode == 1, err
        assert f"load_cell: {ns}/load_cell already has a publisher ({ns}/bridge)" in err
        assert "bridge up" not in err and "Traceback" not in err
    assert loop.bridge.poll() is None  # the first keeps running


@pytest.mark.parametrize(
    ("adapter", "module", "pip_name"),
    [("nidaqmx", "nidaqmx", "nidaqmx"), ("labjack", "labjack", "labjack-ljm")],
)
def test_missing_driver_exits_2_naming_the_pip_package(procs, adapter, module, pip_name):
    if importlib.util.find_spec(module) is not None:
        pytest.skip(f"{module} is installed here")
    proc = procs.start(bridge_exe(), "--namespace", namespace(), "--ros-args", "-p",
                       f"adapter:={adapter}")  # fmt: skip
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2, err
    assert f"pip install {pip_name}" in err
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["-p", "load_frame_bits:=12"], "bits"),
        (["-p", "pressure_gain:=abc"], "pressure_gain"),
        (["-p", "adapter:=serial"], "adapter"),
        (["-p", "dbc_file:=/nonexistent.dbc", "-p", "load_message:=LoadCell", "-p",
          "load_signal:=X"], "cannot load"),
        (["-p", "adapter:=udp", "-p", "udp_bind_address:=256.1.1.1"], "UDP"),
        (["-p", "safe_command_v:=50.0"], "safe_command_v: 50 V is outside the actuator envelope"),
    ],
)  # fmt: skip
def test_bad_configuration_exits_1_with_the_reason(procs, args, message):
    proc = procs.start(bridge_exe(), "--namespace", namespace(), "--ros-args", *args)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 1, err
    assert message in err
    assert "Traceback" not in err


def test_example_parameters_with_the_sample_dbc(procs):
    example = "src/sftb_sim/sftb_sim/bridge/sftb_bridge.example.yaml"
    # Started with SIGINT ignored, as a script's background job is: SIGINT still stops it.
    proc = procs.start(
        bridge_exe(), "--ros-args", "--params-file", example, "-p", "can_interface:=virtual",
        "-p", "can_channel:=example-test", cwd=str(ROOT),
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )  # fmt: skip
    err = Lines(proc.stderr)
    wait_for(lambda: "bridge up" in err.text() or proc.poll() is not None, 20.0, "start-up")
    text = err.text()
    assert "DBC message LoadCell (frame 0x100, 8 bytes), signal LoadCellReading [mV]" in text
    assert "signal DemandVoltage [V]" in text
    assert "pressure = raw * 250 -120 Pa, valid [-5000, 150000] Pa" in text
    assert "clipped to [-5, 5]" in text
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=10) == 0
    wait_for(lambda: "bridge stats:" in err.text(), 10.0, "the final counters")
