"""Bridge logic (validation, counters, watchdogs) and the rig adapters, without ROS."""

from __future__ import annotations

import math
import socket
import struct
import sys
import time
import types

import can
import pytest

from sftb_sim.bridge.codec import Calibration, FrameLayout, Reading, Status
from sftb_sim.bridge.core import COUNTERS, BridgeCore, Fault, Outgoing, SequenceTracker
from sftb_sim.bridge.daq import (
    CanAdapter,
    LabJackAdapter,
    MissingDriverError,
    NidaqmxAdapter,
    PolledAdapter,
    RigError,
    UdpAdapter,
    import_driver,
)

PERIOD_S = 1e-3
CAL = Calibration(pressure_gain=2.0, pressure_offset=10.0, p_min=-100.0, p_max=100.0)


def make_core(**kwargs) -> BridgeCore:
    settings = {"rig_watchdog_periods": 10, "command_watchdog_periods": 20, **kwargs}
    return BridgeCore(CAL, PERIOD_S, start_s=0.0, **settings)


def ok(raw: float, seq: int | None = None) -> Reading:
    return Reading(Status.OK, raw, seq)


# --- samples --------------------------------------------------------------------------------


def test_valid_readings_are_calibrated_and_counted():
    core = make_core()
    assert core.on_reading(ok(3.0), 0.0) == 16.0
    assert core.on_reading(ok(45.0), 0.0) == 100.0  # p_max itself is valid
    assert core.stats()["samples"] == 2


@pytest.mark.parametrize(
    ("reading", "counter"),
    [
        (Reading(Status.FOREIGN), "foreign"),
        (Reading(Status.BAD_LENGTH), "bad_length"),
        (Reading(Status.BAD_MAGIC), "bad_magic"),
        (Reading(Status.BAD_FRAME), "bad_frame"),
        (Reading(Status.DECODE_ERROR), "decode_error"),
        (Reading(Status.ERROR_FRAME), "error_frame"),
        (ok(math.nan), "non_finite"),
        (ok(math.inf), "non_finite"),
        (ok(1e308), "non_finite"),  # finite raw, infinite pressure
        (ok(45.5), "out_of_range"),
        (ok(-55.5), "out_of_range"),
    ],
)
def test_rejected_readings_are_counted_never_returned(reading, counter):
    core = make_core()
    assert core.on_reading(reading, 0.0) is None
    stats = core.stats()
    assert stats[counter] == 1
    assert sum(stats[k] for k in COUNTERS) == 1


def test_sequence_numbers():
    core = make_core()
    assert core.on_reading(ok(1.0, 5), 0.0) is not None
    assert core.on_reading(ok(1.0, 5), 0.0) is None  # duplicate
    assert core.on_reading(ok(1.0, 8), 0.0) is not None  # 6, 7 lost
    assert core.on_reading(ok(1.0, 7), 0.0) is None  # late
    assert core.on_reading(ok(1.0, 9), 0.0) is not None
    stats = core.stats()
    assert (stats["duplicate"], stats["out_of_order"], stats["samples_lost"]) == (1, 1, 2)


def test_sequence_wraps_and_resets():
    tracker = SequenceTracker(reorder_window=10)
    assert tracker.update(2**32 - 1) == ("first", 0)
    assert tracker.update(0) == ("next", 0)
    assert tracker.update(2) == ("next", 1)
    assert tracker.update(2**32 - 5) == ("out_of_order", 0)  # 7 behind: late
    assert tracker.update(3) == ("next", 0)  # the late one did not move the baseline
    assert tracker.update(3_000_000) == ("next", 2_999_996)
    assert tracker.update(1) == ("reset", 0)  # far behind: the sender restarted
    assert tracker.update(2) == ("next", 0)


def test_restarted_sender_is_accepted_after_the_rig_watchdog():
    core = make_core()
    core.on_reading(ok(1.0, 1000), 0.0)
    core.check(1.0)  # rig silent
    assert core.on_reading(ok(1.0, 1), 1.0) is not None  # restarted at 1: a new baseline
    assert core.stats()["sequence_resets"] == 0


# --- commands -------------------------------------------------------------------------------


def stamps_of(core: BridgeCore, arrivals: list[tuple[int | None, int]]) -> list[int]:
    """Feed (sequence, arrival ns) pairs; the stamps of the accepted samples [ns]."""
    out = []
    for seq, arrival_ns in arrivals:
        if core.on_reading(ok(1.0, seq), arrival_ns * 1e-9) is not None:
            out.append(core.sample_stamp_ns(arrival_ns))
    return out


def test_sequenced_samples_are_stamped_on_the_rigs_clock_with_gaps_for_lost_ones():
    core = make_core()
    p = 1_000_000  # the period [ns]
    t0 = 5_000_000_000
    # Arrival jitter up to 0.4 periods; sequence 3 never arrives.
    jitter = [300_000, 0, 400_000, None, 100_000, 250_000]
    arrivals = [(k, t0 + k * p + j) for k, j in enumerate(jitter) if j is not None]
    stamps = stamps_of(core, arrivals)
    # Oracle: the grid of the least-delayed sample so far (k=1 arrived exactly on time; the
    # first sample is stamped before a better one is known: at its arrival).
    assert stamps == [t0 + 300_000] + [t0 + k * p for k in (1, 2, 4, 5)]
    assert all(s <= a for s, (_, a) in zip(stamps, arrivals, strict=True))  # never after arrival
    assert core.stats()["samples_lost"] == 1
    assert core.stats()["stamp_lag_max_s"] == pytest.approx(400e-6)


def test_a_queued_burst_at_start_is_not_stamped_after_its_arrival():
    core = make_core()
    p = 1_000_000
    # Samples 0..4 queued in the socket and read at once at 10 ms; then on time.
    arrivals = [(k, 10_000_000 + k * 1000) for k in range(5)]
    arrivals += [(k, 6_000_000 + k * p) for k in range(5, 8)]
    stamps = stamps_of(core, arrivals)
    assert all(s <= a for s, (_, a) in zip(stamps, arrivals, strict=True))
    assert stamps[5:] == [6_000_000 + k * p for k in range(5, 8)]
    assert stamps == sorted(stamps)


def test_stamps_reanchor_at_a_reset_and_far_behind_the_grid_and_not_without_a_sequence():
    core = make_core()  # rig watchdog 10 periods
    p = 1_000_000
    assert stamps_of(core, [(0, 0), (1, p)]) == [0, p]
    # The rig's period is twice the bridge's: samples fall behind their grid time until the
    # lag passes the rig watchdog time, then the stamps are re-anchored at the arrival.
    late = stamps_of(core, [(k, 2 * k * p) for k in range(2, 14)])
    assert core.stats()["stamp_resyncs"] == 1 and late[-1] > 20 * p
    assert stamps_of(core, [(2**32 - 100, 50 * p)]) == [50 * p]  # a restarted sender
    assert stamps_of(core, [(None, 51 * p + 7)]) == [51 * p + 7]  # no sequence: arrival


def test_commands_are_converted_clipped_rejected():
    cal = Calibration(command_gain=2.0, command_offset=1.0, command_raw_min=-5.0)
    core = BridgeCore(cal, PERIOD_S)
    assert core.on_command(1.5, 0.0) == Outgoing(4.0, False)
    assert core.on_command(100.0, 0.0) == Outgoing(10.0, False)
    assert core.on_command(-100.0, 0.0) == Outgoing(-5.0, False)
    assert core.on_command(math.nan, 0.0) is None
    assert core.on_command(-math.inf, 0.0) is None
    stats = core.stats()
    assert stats["commands"] == 5
    assert stats["commands_forwarded"] == 3
    assert stats["commands_clipped"] == 2
    assert stats["commands_rejected"] == 2


def test_commands_outside_the_actuator_envelope_are_clipped_into_it_and_counted():
    # A raw range far wider than the envelope: only the envelope can stop 50 V. Expected
    # values from the documented envelope (the SFTB amplifier's input: +-10 V).
    cal = Calibration(command_raw_min=-1e3, command_raw_max=1e3)
    core = BridgeCore(cal, PERIOD_S)
    assert core.on_command(50.0, 0.0) == Outgoing(10.0, False)
    assert core.on_command(-1e9, 0.0) == Outgoing(-10.0, False)
    assert core.on_command(10.0, 0.0) == Outgoing(10.0, False)  # on the edge: inside
    assert core.on_command(-3.0, 0.0) == Outgoing(-3.0, False)
    stats = core.stats()
    assert stats["commands_outside_envelope"] == 2
    assert stats["commands_clipped"] == 0
    assert stats["commands_forwarded"] == 4


def test_the_safe_value_defaults_to_the_contract_and_stays_in_the_envelope():
    from sftb_sim.contracts import ACTUATOR_LIMITS_V, SAFE_COMMAND_V

    cal = Calibration(command_raw_min=-1e3, command_raw_max=1e3)
    assert BridgeCore(cal, PERIOD_S).safe == Outgoing(SAFE_COMMAND_V, True)
    for outside in (ACTUATOR_LIMITS_V[1] + 1.0, ACTUATOR_LIMITS_V[0] - 1.0, 50.0):
        with pytest.raises(ValueError, match=r"safe_command_v: .* outside the actuator envelope"):
            BridgeCore(cal, PERIOD_S, safe_command_v=outside)


def test_the_controllers_safe_flag_is_kept():
    core = make_core()
    assert core.on_command(0.0, 0.0, safe=True) == Outgoing(0.0, True)
    assert core.stats()["safe_commands"] == 0  # not one of the bridge's own


def test_latency_is_measured():
    core = make_core()
    core.on_command(0.0, 0.0, latency_s=0.5e-3)
    core.on_command(0.0, 0.0, latency_s=2.5e-3)
    stats = core.stats()
    assert stats["late_commands"] == 1
    assert stats["latency_max_s"] == 2.5e-3
    assert stats["latency_mean_s"] == pytest.approx(1.5e-3)


def test_safe_value_must_be_in_range():
    with pytest.raises(ValueError, match="safe_command_v"):
        BridgeCore(CAL, PERIOD_S, safe_command_v=20.0)
    with pytest.raises(ValueError, match="safe_command_v"):
        BridgeCore(CAL, PERIOD_S, safe_command_v=math.nan)
    assert BridgeCore(CAL, PERIOD_S, safe_command_v=2.0).safe == Outgoing(2.0, True)


@pytest.mark.parametrize(
    "kwargs",
    [{"period_s": 0.0}, {"period_s": math.inf}, {"rig_watchdog_periods": 0}],
)
def test_bad_settings(kwargs):
    settings = {"period_s": PERIOD_S, **kwargs}
    with pytest.raises(ValueError):
        BridgeCore(CAL, **settings)


# --- watchdogs ------------------------------------------------------------------------------


def test_rig_watchdog_trips_holds_and_clears():
    core = make_core(command_watchdog_periods=1000)
    core.on_reading(ok(0.0), 0.0)
    assert core.check(0.0099) is None
    safe = core.check(0.0100)  # 10 periods without a sample
    assert safe == Outgoing(0.0, True)
    (change,) = core.drain_changes()
    assert change.fault is Fault.RIG_SILENT and change.active
    assert "no sample from the rig for 0.01 s" in change.message
    assert core.faults == {Fault.RIG_SILENT}
    assert core.check(0.0150) is None
    assert core.check(0.0200) == safe  # held: re-sent every watchdog time
    assert core.on_command(1.0, 0.02) == safe  # the controller is overridden
    assert core.on_reading(Reading(Status.BAD_LENGTH), 0.021) is None  # garbage is no sample
    assert core.faults == {Fault.RIG_SILENT}
    assert core.on_reading(ok(1.0), 0.022) == 12.0
    (change,) = core.drain_changes()
    assert change.fault is Fault.RIG_SILENT and not change.active
    assert core.on_command(1.0, 0.023) == Outgoing(1.0, False)
    stats = core.stats()
    assert (stats["rig_timeouts"], stats["commands_overridden"], stats["safe_commands"]) == (
        1,
        1,
        3,
    )
    assert stats["faults"] == []


def test_command_watchdog_trips_and_clears():
    core = make_core(rig_watchdog_periods=1000)
    assert core.check(0.019) is None
    assert core.check(0.020) == Outgoing(0.0, True)  # armed from the start
    (change,) = core.drain_changes()
    assert change.fault is Fault.CONTROLLER_SILENT and change.active
    assert "no command from the controller" in change.message
    assert core.on_command(math.nan, 0.021) is None  # garbage does not clear it
    assert core.faults == {Fault.CONTROLLER_SILENT}
    assert core.on_command(0.5, 0.022) == Outgoing(0.5, False)
    (change,) = core.drain_changes()
    assert not change.active
    assert core.check(0.041) is None
    assert core.check(0.042) == Outgoing(0.0, True)
    assert core.stats()["command_timeouts"] == 2


def test_arm_restarts_the_watchdogs():
    core = make_core()
    core.arm(5.0)
    assert core.check(5.009) is None
    assert core.check(5.0101) is not None


def test_format_stats():
    core = make_core()
    core.check(1.0)
    line = BridgeCore.format_stats(core.stats())
    assert "samples=0" in line
    assert "faults=controller_silent,rig_silent" in line
    assert "latency_max_s=0" in line
    with pytest.raises(KeyError):
        core.count("samples")


# --- adapters -------------------------------------------------------------------------------


def test_can_adapter_on_a_virtual_bus():
    load = FrameLayout(0x100, length=4, bits=16, scale=0.5)
    command = FrameLayout(0x200, length=2, bits=16, byte_order="big", scale=0.001)
    channel = f"core-{time.monotonic_ns()}"
    rig = can.Bus(interface="virtual", channel=channel)
    adapter = CanAdapter(load, command, lambda: can.Bus(interface="virtual", channel=channel))
    adapter.open()
    try:
        assert adapter.read(0.0) == []
        rig.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=b"\x0a\x00\x00\x00"))
        rig.send(can.Message(arbitration_id=0x555, is_extended_id=False, data=b"\x00"))
        readings = adapter.read(1.0)
        assert readings == [Reading(Status.OK, 5.0), Reading(Status.FOREIGN)]
        adapter.write_command(1.5, False)
        msg = rig.recv(1.0)
        assert (msg.arbitration_id, bytes(msg.data)) == (0x200, (1500).to_bytes(2, "big"))
        assert adapter.value_range == pytest.approx((-32.768, 32.767))
    finally:
        adapter.close()
        rig.shutdown()


def test_a_can_frames_sample_counter_is_the_readings_sequence_and_wraps_at_its_width():
    from sftb_sim.bridge.node import DEFAULTS, BridgeConfigError, counter_from

    load = FrameLayout(0x100, length=4, bits=16, scale=0.5)
    params = {**DEFAULTS, "load_frame_counter_bits": 16, "load_frame_counter_byte_offset": 2}
    counter = counter_from(params, load)
    command = FrameLayout(0x200, length=2, bits=16)
    channel = f"core-{time.monotonic_ns()}"
    rig = can.Bus(interface="virtual", channel=channel)
    bus = can.Bus(interface="virtual", channel=channel)
    adapter = CanAdapter(load, command, lambda: bus, counter=counter)
    adapter.open()
    try:
        # Oracle: the frame packed by hand (value 10 counts at byte 0, counter at byte 2).
        for seq in (65535, 0):
            data = struct.pack("<hH", 10, seq)
            rig.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=data))
        assert adapter.read(1.0) == [Reading(Status.OK, 5.0, 65535), Reading(Status.OK, 5.0, 0)]
    finally:
        adapter.close()
        rig.shutdown()
    tracker = SequenceTracker(modulus=adapter.sequence_modulus)
    assert [tracker.update(s) for s in (65534, 65535, 1)] == [("first", 0), ("next", 0),
                                                             ("next", 1)]  # fmt: skip
    with pytest.raises(BridgeConfigError, match=r"overlaps the load-cell field"):
        counter_from({**params, "load_frame_counter_byte_offset": 1}, load)
    with pytest.raises(BridgeConfigError, match=r"0, 8, 16 or 32"):
        counter_from({**params, "load_frame_counter_bits": 12}, load)


def test_can_adapter_open_failure_is_a_rig_error():
    def broken():
        raise can.CanInterfaceNotImplementedError("no such interface")

    adapter = CanAdapter(FrameLayout(1), FrameLayout(2), broken, label="CAN foo bar")
    with pytest.raises(RigError, match="CAN foo bar: no such interface"):
        adapter.open()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_udp_adapter_on_loopback():
    daq = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    daq.bind(("127.0.0.1", 0))
    daq.settimeout(2.0)
    port = free_udp_port()
    adapter = UdpAdapter("127.0.0.1", port, "127.0.0.1", daq.getsockname()[1])
    adapter.open()
    try:
        assert adapter.read(0.0) == []
        daq.sendto(struct.pack("<4sId", b"SFS1", 1, 0.25), ("127.0.0.1", port))
        daq.sendto(b"short", ("127.0.0.1", port))
        assert adapter.read(1.0) == [Reading(Status.OK, 0.25, 1), Reading(Status.BAD_LENGTH)]
        adapter.write_command(-1.5, False)
        adapter.write_command(0.0, True)
        assert struct.unpack("<4sIId", daq.recv(64)) == (b"SFC1", 0, 0, -1.5)
        assert struct.unpack("<4sIId", daq.recv(64)) == (b"SFC1", 1, 1, 0.0)
    finally:
        adapter.close()
        daq.close()


def test_udp_adapter_bind_failure_is_a_rig_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        adapter = UdpAdapter("127.0.0.1", taken.getsockname()[1], "127.0.0.1", 9)
        with pytest.raises(RigError, match="UDP bind"):
            adapter.open()


class CountingAdapter(PolledAdapter):
    """A polled device reading 1.0, 2.0, ..."""

    value_range = (-1.0, 1.0)

    def __init__(self, period_s: float) -> None:
        super().__init__(period_s)
        self.n = 0

    def _read_once(self) -> float:
        self.n += 1
        return float(self.n)

    def open(self) -> None: ...
    def write_command(self, raw: float, safe: bool) -> None: ...
    def close(self) -> None: ...
    def describe(self) -> str:
        return "counting"


def test_polled_adapter_paces_reads_at_the_period():
    adapter = CountingAdapter(0.02)
    t0 = time.monotonic()
    got = [r.raw for _ in range(4) for r in adapter.read(1.0)]
    assert got == [1.0, 2.0, 3.0, 4.0]
    assert 0.06 <= time.monotonic() - t0 < 0.5
    assert adapter.read(0.0) == []  # the next boundary is not there yet


class FakeDaqError(Exception):
    pass


def fake_nidaqmx(log: list) -> types.ModuleType:
    """A stand-in for the nidaqmx package: records calls, reads 0.75 V."""

    class Channels:
        def __init__(self, kind):
            self.kind = kind

        def add_ai_voltage_chan(self, name, min_val, max_val):
            log.append(("ai", name, min_val, max_val))

        def add_ao_voltage_chan(self, name, min_val, max_val):
            if name == "Missing/ao0":
                raise FakeDaqError("device not found")
            log.append(("ao", name, min_val, max_val))

    class Task:
        def __init__(self):
            self.ai_channels = self.ao_channels = Channels("any")

        def read(self):
            return 0.75

        def write(self, value, auto_start):
            log.append(("write", value, auto_start))

        def close(self):
            log.append(("close",))

    module = types.ModuleType("nidaqmx")
    module.Task = Task
    module.errors = types.SimpleNamespace(Error=FakeDaqError)
    return module


def test_nidaqmx_adapter_with_a_fake_driver(monkeypatch):
    log: list = []
    monkeypatch.setitem(sys.modules, "nidaqmx", fake_nidaqmx(log))
    adapter = NidaqmxAdapter("Dev1/ai0", "Dev1/ao1", (-5.0, 5.0), (0.0, 10.0), 0.001)
    assert adapter.value_range == (0.0, 10.0)
    adapter.open()
    assert adapter.read(1.0) == [Reading(Status.OK, 0.75)]
    adapter.write_command(2.5, False)
    adapter.close()
    assert log == [
        ("ai", "Dev1/ai0", -5.0, 5.0),
        ("ao", "Dev1/ao1", 0.0, 10.0),
        ("write", 2.5, True),
        ("close",),
        ("close",),
    ]
    broken = NidaqmxAdapter("Dev1/ai0", "Missing/ao0", (-5.0, 5.0), (0.0, 10.0), 0.001)
    with pytest.raises(RigError, match="NI-DAQmx: device not found"):
        broken.open()


def test_labjack_adapter_with_a_fake_driver(monkeypatch):
    log: list = []

    class LJMError(Exception):
        pass

    def open_s(device, connection, identifier):
        if identifier == "404":
            raise LJMError("LJME_DEVICE_NOT_FOUND")
        log.append(("open", device, connection, identifier))
        return 7

    ljm = types.ModuleType("labjack.ljm")
    ljm.LJMError = LJMError
    ljm.openS = open_s
    ljm.eReadName = lambda handle, name: log.append(("read", handle, name)) or 1.25
    ljm.eWriteName = lambda handle, name, value: log.append(("write", handle, name, value))
    ljm.close = lambda handle: log.append(("close", handle))
    package = types.ModuleType("labjack")
    package.ljm = ljm
    monkeypatch.setitem(sys.modules, "labjack", package)
    monkeypatch.setitem(sys.modules, "labjack.ljm", ljm)
    adapter = LabJackAdapter("T7", "USB", "ANY", "AIN2", "DAC1", (0.0, 5.0), 0.001)
    adapter.open()
    assert adapter.read(1.0) == [Reading(Status.OK, 1.25)]
    adapter.write_command(3.0, True)
    adapter.close()
    assert log == [
        ("open", "T7", "USB", "ANY"),
        ("read", 7, "AIN2"),
        ("write", 7, "DAC1", 3.0),
        ("close", 7),
    ]
    with pytest.raises(RigError, match="LJME_DEVICE_NOT_FOUND"):
        LabJackAdapter("T7", "USB", "404", "AIN2", "DAC1", (0.0, 5.0), 0.001).open()


def test_missing_driver_names_the_pip_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "nidaqmx", None)  # None in sys.modules: import fails
    monkeypatch.setitem(sys.modules, "labjack", None)
    with pytest.raises(MissingDriverError, match="pip install nidaqmx"):
        NidaqmxAdapter("Dev1/ai0", "Dev1/ao0", (-10.0, 10.0), (-10.0, 10.0), 1e-3)
    with pytest.raises(MissingDriverError, match="pip install labjack-ljm"):
        LabJackAdapter("ANY", "ANY", "ANY", "AIN0", "DAC0", (0.0, 5.0), 1e-3)


def test_driver_whose_vendor_library_fails_to_load(monkeypatch):
    def fail(name):
        raise OSError("libLabJackM.so: cannot open shared object file")

    monkeypatch.setattr("importlib.import_module", fail)
    with pytest.raises(MissingDriverError, match="failed to load its vendor driver"):
        import_driver("labjack.ljm", "labjack-ljm", "labjack")


def assert_silence_is_then_a_fault(core: BridgeCore, trip_s: float, before_any: str) -> None:
    """After the first input (which cleared the routine trip), silence until ``trip_s`` [s]
    trips the watchdog again as a fault, its message without the ``before_any`` note."""
    (change,) = core.drain_changes()
    assert not change.active
    assert core.check(trip_s) == Outgoing(0.0, True)
    (change,) = core.drain_changes()
    assert change.active and not change.routine
    assert before_any not in change.message


def test_command_silence_before_any_command_is_routine_after_one_a_fault():
    """At start the controller is not up yet: the command watchdog trips (safe value sent
    all the same) but the change is routine (logged at INFO); once a command arrived, the
    controller's silence is a fault (ERROR)."""
    core = make_core(rig_watchdog_periods=1000)
    assert core.check(0.020) == Outgoing(0.0, True)  # the safe value, routine or not
    (change,) = core.drain_changes()
    assert change.fault is Fault.CONTROLLER_SILENT and change.active and change.routine
    assert change.message.startswith("no command from the controller for 0.02 s")
    assert "no command received yet" in change.message
    assert core.on_command(0.5, 0.021) == Outgoing(0.5, False)
    assert_silence_is_then_a_fault(core, 0.041, "no command received yet")


def test_command_silence_after_only_safe_commands_is_routine():
    """A controller started before the rig trips its own watchdog and sends its safe value
    once, then waits for samples: it has not run its law on this rig, so the bridge's
    command watchdog on its silence is routine (INFO), not a fault."""
    core = make_core(rig_watchdog_periods=1000)
    assert core.on_command(0.0, 0.001, safe=True) == Outgoing(0.0, True)
    assert core.check(0.030) == Outgoing(0.0, True)
    (change,) = core.drain_changes()
    assert change.fault is Fault.CONTROLLER_SILENT and change.active and change.routine


def test_rig_silence_before_any_sample_is_routine_after_one_a_fault():
    """A bridge started before the rig (or its DAQ) trips the rig watchdog (safe value sent
    all the same): routine, as nothing was driven; once a sample arrived, silence is a
    fault."""
    core = make_core(command_watchdog_periods=1000)
    assert core.check(0.030) == Outgoing(0.0, True)
    (change,) = core.drain_changes()
    assert change.fault is Fault.RIG_SILENT and change.active and change.routine
    assert "no sample received yet since start" in change.message
    assert core.on_reading(ok(3.0), 0.031) == 16.0
    assert_silence_is_then_a_fault(core, 0.062, "no sample received yet")
