"""Every custom message, service and action round-trips between two processes."""

from __future__ import annotations

import json

import pytest
from conftest import SUPPORT
from ros_peer import fill, load_type  # tests/ is on sys.path (rootdir conftest)

from sftb_sim.rosutil import dict_to_message, message_to_dict

pytestmark = pytest.mark.sim_time

MESSAGES = [
    "Setpoint",
    "ActuatorCommand",
    "ControllerState",
    "PIGains",
    "PlantParameters",
    "ChirpProfile",
    "TrialResult",
    "OptimizationResult",
    "ChainParameters",
    "DisturbanceSignal",
    "DisturbanceProfile",
    "ChannelDisturbanceResult",
    "DisturbanceTrialResult",
]
#: Parts and configuration, not samples: no header.
HEADERLESS = ("ChirpProfile", "DisturbanceSignal", "DisturbanceProfile", "ChannelDisturbanceResult")
PEER = str(SUPPORT / "ros_peer.py")


def records(proc, timeout: float = 60.0) -> list[dict]:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"peer failed ({proc.returncode}):\n{err[-3000:]}"
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


@pytest.mark.parametrize("name", MESSAGES)
def test_message_round_trip_between_processes(procs, name):
    kind = f"sftb_msgs/msg/{name}"
    topic = f"roundtrip_{name.lower()}"
    sub = procs.python(PEER, "sub", kind, "--name", topic)
    pub = procs.python(PEER, "pub", kind, "--name", topic)
    (got,) = records(sub)
    records(pub)
    assert got["data"] == message_to_dict(fill(load_type(kind)(), 1))


@pytest.mark.parametrize("name", ["RunTrial", "ResetTwin", "SetProfile", "RunDisturbanceTrial"])
def test_service_round_trip_between_processes(procs, name):
    kind = f"sftb_msgs/srv/{name}"
    server = procs.python(PEER, "server", kind, "--name", f"svc_{name.lower()}")
    client = procs.python(PEER, "client", kind, "--name", f"svc_{name.lower()}")
    (response,) = records(client)
    (request,) = records(server)
    iface = load_type(kind)
    assert request["data"] == message_to_dict(fill(iface.Request(), 1))
    assert response["data"] == message_to_dict(fill(iface.Response(), 2))


def test_action_round_trip_between_processes(procs):
    kind = "sftb_msgs/action/Optimize"
    server = procs.python(PEER, "aserver", kind, "--name", "optimize_roundtrip")
    client = procs.python(PEER, "aclient", kind, "--name", "optimize_roundtrip")
    got = {r["tag"]: r["data"] for r in records(client)}
    (goal,) = records(server)
    iface = load_type(kind)
    assert goal["data"] == message_to_dict(fill(iface.Goal(), 1))
    assert got["feedback"] == message_to_dict(fill(iface.Feedback(), 3))
    assert got["result"] == message_to_dict(fill(iface.Result(), 4))


@pytest.mark.parametrize("name", MESSAGES)
def test_dict_conversion_round_trips(name):
    cls = load_type(f"sftb_msgs/msg/{name}")
    data = message_to_dict(fill(cls(), 7))
    assert message_to_dict(dict_to_message(data, cls())) == data
    json.dumps(data)


def test_dict_to_message_rejects_unknown_field():
    cls = load_type("sftb_msgs/msg/PIGains")
    with pytest.raises(KeyError, match="no field 'kd'"):
        dict_to_message({"kd": 1.0}, cls())


def test_every_sample_message_has_a_header():
    for name in MESSAGES:
        fields = load_type(f"sftb_msgs/msg/{name}")().get_fields_and_field_types()
        if name not in HEADERLESS:
            assert fields.get("header") == "std_msgs/Header", name
