"""Peer process for the interface round-trip tests.

Sends deterministically filled messages (publisher, service server/client, action
server/client) or receives them and prints what arrived as one JSON line per message.
Run by tests/ros/test_interfaces.py in separate processes; not part of the product.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time

from sftb_sim.rosutil import apply_network_defaults, message_to_dict

TIMEOUT_S = 30.0


def load_type(name: str):
    """Import ``pkg/kind/Name`` (e.g. ``sftb_msgs/msg/Setpoint``)."""
    pkg, kind, cls = name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), cls)


def fill(msg, seed: int):
    """Give every field of ``msg`` a non-default value derived from ``seed``."""
    for i, (name, kind) in enumerate(msg.get_fields_and_field_types().items()):
        v = seed * 100 + i + 1
        current = getattr(msg, name)
        if hasattr(current, "get_fields_and_field_types"):
            fill(current, v)
        elif kind.startswith("sequence<") and "/" in kind:  # a sequence of messages
            pkg, cls = kind[len("sequence<") :].rstrip(">").split(",")[0].split("/")
            setattr(msg, name, [fill(load_type(f"{pkg}/msg/{cls}")(), v)])
        elif kind.startswith("sequence<double") or kind.startswith("sequence<float"):
            setattr(msg, name, [v + 0.25, v + 0.5])
        elif kind.startswith("sequence<string"):
            setattr(msg, name, [f"a{v}", f"b{v}"])
        elif kind in ("double", "float"):
            setattr(msg, name, v + 0.125)
        elif kind == "boolean":
            setattr(msg, name, True)
        elif kind == "string":
            setattr(msg, name, f"s{v}")
        elif kind.startswith(("int", "uint")):
            setattr(msg, name, v % 200)
        else:
            raise TypeError(f"ros_peer.fill: field {name} of type {kind} not handled")
    return msg


def emit(tag: str, msg) -> None:
    print(json.dumps({"tag": tag, "data": message_to_dict(msg)}), flush=True)


def until(node, predicate, what: str) -> None:
    import rclpy

    deadline = time.monotonic() + TIMEOUT_S
    while not predicate():
        if time.monotonic() > deadline:
            sys.exit(f"ros_peer: timed out waiting for {what}")
        rclpy.spin_once(node, timeout_sec=0.05)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("role", choices=["pub", "sub", "server", "client", "aserver", "aclient"])
    parser.add_argument("type", help="e.g. sftb_msgs/msg/Setpoint")
    parser.add_argument("--name", default="roundtrip")
    args = parser.parse_args()
    apply_network_defaults()

    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    rclpy.init()
    node = rclpy.create_node(f"ros_peer_{args.role}")
    iface = load_type(args.type)
    qos = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    done = []
    if args.role == "pub":
        pub = node.create_publisher(iface, args.name, qos)
        until(node, lambda: pub.get_subscription_count() > 0, "a subscriber")
        pub.publish(fill(iface(), 1))
        until(node, lambda: pub.get_subscription_count() == 0, "the subscriber to leave")
    elif args.role == "sub":
        node.create_subscription(iface, args.name, lambda m: (emit("msg", m), done.append(1)), qos)
        until(node, lambda: done, "a message")
    elif args.role == "server":

        def serve(request, response):
            emit("request", request)
            done.append(1)
            return fill(response, 2)

        node.create_service(iface, args.name, serve)
        until(node, lambda: done, "a request")
        end = time.monotonic() + 0.5  # keep spinning so the response leaves before exit
        until(node, lambda: time.monotonic() > end, "the response to leave")
    elif args.role == "client":
        client = node.create_client(iface, args.name)
        until(node, lambda: client.service_is_ready(), "the service")
        future = client.call_async(fill(iface.Request(), 1))
        until(node, future.done, "the response")
        emit("response", future.result())
    elif args.role == "aserver":
        from rclpy.action import ActionServer

        def execute(handle):
            emit("goal", handle.request)
            handle.publish_feedback(fill(iface.Feedback(), 3))
            handle.succeed()
            done.append(1)
            return fill(iface.Result(), 4)

        ActionServer(node, iface, args.name, execute)
        until(node, lambda: done, "a goal")
        status = f"{args.name}/_action/status"  # every action client subscribes to it
        until(node, lambda: node.count_subscribers(status) == 0, "the client to leave")
    else:
        from rclpy.action import ActionClient

        client = ActionClient(node, iface, args.name)
        until(node, client.server_is_ready, "the action server")
        sent = client.send_goal_async(
            fill(iface.Goal(), 1), feedback_callback=lambda fb: emit("feedback", fb.feedback)
        )
        until(node, sent.done, "the goal acceptance")
        result = sent.result().get_result_async()
        until(node, result.done, "the result")
        emit("result", result.result().result)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
