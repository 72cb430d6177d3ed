"""An observer of the loop, as a lab user's own tool would be (not part of the product).

Subscribes to the loop's streams under a namespace (``load_cell``, ``command``,
``controller_state``, and ``/clock``) with a plain reliable depth-10 QoS, the ROS default
(a user's plotting script, rqt). Prints ``ready`` once its load_cell and command
subscriptions are matched (a held lockstep loop sends nothing until a trial), then
``receiving`` at its first message.
Used by tests/ros/test_faults.py: SIGKILLed or SIGSTOPped, it must not delay the loop.
"""

from __future__ import annotations

import argparse
import sys
import time

from sftb_sim.rosutil import apply_network_defaults, stop_on_signals

TIMEOUT_S = 60.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--namespace", default="/sftb")
    args = parser.parse_args()
    apply_network_defaults()

    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import FluidPressure

    from sftb_msgs.msg import ActuatorCommand, ControllerState

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    stop = stop_on_signals()
    node = rclpy.create_node("sftb_test_observer")
    got = {"n": 0}

    def count(msg) -> None:
        got["n"] += 1

    ns = args.namespace.rstrip("/")
    subs = [
        node.create_subscription(FluidPressure, f"{ns}/load_cell", count, 10),
        node.create_subscription(ActuatorCommand, f"{ns}/command", count, 10),
        node.create_subscription(ControllerState, f"{ns}/controller_state", count, 10),
        node.create_subscription(Clock, "/clock", count, 10),
    ]
    deadline = time.monotonic() + TIMEOUT_S
    while not all(s.get_publisher_count() > 0 for s in subs[:2]):
        if stop.is_set():
            return 0
        if time.monotonic() > deadline:
            sys.exit("observer: no loop to observe")
        rclpy.spin_once(node, timeout_sec=0.05)
    print("ready", flush=True)
    while got["n"] == 0 and not stop.is_set():
        rclpy.spin_once(node, timeout_sec=0.05)
    print("receiving", flush=True)
    try:
        while not stop.is_set():
            rclpy.spin_once(node, timeout_sec=0.2)
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
