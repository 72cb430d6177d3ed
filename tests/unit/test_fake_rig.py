"""The fake rig's physics and the real-time profile clock, without ROS."""

from __future__ import annotations

import math
import socket
import struct
import time

import numpy as np
import pytest

from sftb_controller.chirp import ChirpProfile
from sftb_controller.pi import PIConfig
from sftb_controller.supervisor import LoopSupervisor
from sftb_sim.fake_rig import (
    FAKE_RIG_DEFAULTS,
    CanLayout,
    CanTransport,
    RigPhysics,
    UdpTransport,
    parameters_from,
)
from sftb_sim.plant import PARAMETER_NAMES, ParameterError, PlantParameters
from sftb_sim.twin_core import DiscreteTwin

PERIOD_S = 0.002


@pytest.mark.parametrize("params", [PlantParameters(), FAKE_RIG_DEFAULTS])
def test_the_rig_physics_matches_the_twins_model_of_the_same_parameters(params):
    # Two implementations of thesis Eq. 8-13 (the twin's scaled ZOH kernels and the rig's
    # balanced expm), driven by the same commands, noise-free.
    quiet = params.replace(noise_variance=0.0)
    rig = RigPhysics(quiet, PERIOD_S)
    twin = DiscreteTwin(quiet, PERIOD_S, delay=0, noise_seed=0)
    u = 1e-3 * np.sin(np.arange(300) * 0.3) + 1e-3
    for k, command in enumerate(u):
        assert rig.sensed_pa() == pytest.approx(twin.measure(), rel=1e-9, abs=1e-6), k
        rig.step(command)
        twin.apply(command)


def test_the_defaults_differ_from_table_1_and_the_noise_has_its_variance():
    nominal = PlantParameters()
    changed = {n for n in (*PARAMETER_NAMES, "sensor_gain", "noise_variance")
               if getattr(FAKE_RIG_DEFAULTS, n) != getattr(nominal, n)}  # fmt: skip
    assert changed == {"sensor_gain", "b1", "k12", "noise_variance"}
    rig = RigPhysics(FAKE_RIG_DEFAULTS, PERIOD_S, seed=3)
    noise = np.array([rig.sensed_pa() for _ in range(20000)])  # at rest: noise only
    assert np.var(noise) == pytest.approx(FAKE_RIG_DEFAULTS.noise_variance, rel=0.05)


def test_the_actuator_saturates_at_its_envelope():
    a, b = RigPhysics(FAKE_RIG_DEFAULTS, PERIOD_S), RigPhysics(FAKE_RIG_DEFAULTS, PERIOD_S)
    a.step(50.0)
    b.step(10.0)
    assert a.pressure_pa() == b.pressure_pa()


def test_parameters_from_options_and_bad_ones_name_the_field():
    assert parameters_from(None, ["k12=2e4"]).k12 == 2e4
    assert parameters_from(None, []).b1 == FAKE_RIG_DEFAULTS.b1
    with pytest.raises(ParameterError, match="k12"):
        parameters_from(None, ["k12=-1"])
    with pytest.raises(ParameterError, match="NAME=NUMBER"):
        parameters_from(None, ["k12"])


def test_a_real_time_profile_starts_at_the_next_sample_and_ends_after_its_duration():
    sup = LoopSupervisor(PIConfig(kp=1e-8, ki=1e-7, period_s=PERIOD_S), lockstep=False)
    sup.profile_starts_at_next_sample = True  # as the node sets it in mode realtime
    sup.setpoint_pa = 123.0
    profile = ChirpProfile(kind="linear", f0_hz=1.0, f1_hz=5.0, duration_s=0.01,
                           amplitude_pa=1000.0, offset_pa=5000.0)  # fmt: skip
    wall0 = 1_797_000_000_000_000_000  # a wall-clock stamp [ns]
    assert sup.on_sample(wall0 - 2_000_000, 0.0).reference_pa == 123.0
    sup.profile = profile
    for k in range(5):  # t = 0 .. 8.4 ms
        stamp = wall0 + k * 2_100_000  # jittered wall-clock stamps
        t = k * 2.1e-3
        expected = 5000.0 + 1000.0 * math.sin(2 * math.pi * (t + 0.5 * 4.0 / 0.01 * t * t))
        assert sup.on_sample(stamp, 0.0).reference_pa == pytest.approx(expected, abs=1e-6)
    assert sup.on_sample(wall0 + 12_000_000, 0.0).reference_pa == 123.0  # t > duration
    assert sup.profile is None


def test_a_command_read_late_keeps_the_time_it_reached_the_rig():
    """A DAQ latches a command when it arrives; the fake rig's thread may read it later."""
    import can

    udp = UdpTransport("127.0.0.1", 0, 9, command_gain=2.0)
    channel = f"fake-rig-test-{time.monotonic_ns()}"
    rig_bus, bridge_bus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    can_rig = CanTransport(rig_bus)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as bridge:
            before = time.monotonic()
            bridge.sendto(struct.pack("<4sIId", b"SFC1", 0, 0, 3.0), ("127.0.0.1", udp.port))
            layout = CanLayout()
            bridge_bus.send(can.Message(arbitration_id=layout.command_id, is_extended_id=False,
                                        data=(7).to_bytes(4, "big", signed=True)))  # fmt: skip
            sent = time.monotonic()
            time.sleep(0.2)  # the rig's thread is late
            ((udp_at, udp_v),) = udp.recv(0.5)
            ((can_at, can_v),) = can_rig.recv(0.5)
        assert udp_v == 1.5 and can_v == 7 * layout.command_v_per_count
        for arrived in (udp_at, can_at):
            assert before - 0.002 <= arrived <= sent + 0.002  # not the read, 0.2 s later
    finally:
        udp.close()
        rig_bus.shutdown()
        bridge_bus.shutdown()
