"""``sftb-gains``: read or set the controller's PI gains (the stand-in for ``ros2 param``).

``set`` sends kp and ki in one atomic parameter request, so the controller applies both or
neither, and prints the controller's verdict; it exits 1 when the change was rejected. The
request also carries ``change_source`` (this tool, user, host and PID), which the
controller's log line of the verdict quotes.
"""

from __future__ import annotations

import argparse
import getpass
import os
import socket
import sys

from sftb_sim.contracts import CONTROLLER_NODE, DEFAULT_NAMESPACE, SOURCE_PARAMETER, qualified_name
from sftb_sim.rosutil import add_server_option, apply_network_defaults

DEFAULT_NODE = qualified_name(DEFAULT_NAMESPACE, CONTROLLER_NODE)


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-gains``."""
    parser = argparse.ArgumentParser(
        prog="sftb-gains", description="Read or set the PI gains of a running sftb-controller."
    )
    add_server_option(parser, "--controller", DEFAULT_NODE, "sftb-controller")
    parser.add_argument(
        "--timeout", type=float, default=10.0, metavar="S",
        help="seconds to wait for the node (default 10)",
    )  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("get", help="print kp [V/Pa] and ki [V/(Pa s)]")
    put = sub.add_parser("set", help="set kp and ki together (atomically)")
    put.add_argument("--kp", type=float, required=True, help="proportional gain [V/Pa]")
    put.add_argument(
        "--ki", type=float, required=True,
        help="integral gain [V/(Pa s)] (negative numbers as --ki=-1e-6)",
    )  # fmt: skip
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-gains``; exit 0 on success, 1 when rejected, 2 on bad use."""
    args = build_parser().parse_args(argv)
    node_name = args.controller if args.controller.startswith("/") else "/" + args.controller
    apply_network_defaults()
    import rclpy
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import GetParameters, SetParametersAtomically

    rclpy.init(args=["sftb-gains"])
    node = rclpy.create_node("sftb_gains_cli")

    def call(srv_type, suffix, request):
        client = node.create_client(srv_type, f"{node_name}/{suffix}")
        if not client.wait_for_service(timeout_sec=args.timeout):
            raise TimeoutError(f"no controller at {node_name} (waited {args.timeout:g} s)")
        future = client.call_async(request)
        rclpy.spin_until_future_complete(node, future, timeout_sec=args.timeout)
        if not future.done():
            raise TimeoutError(f"{node_name} did not answer within {args.timeout:g} s")
        return future.result()

    try:
        if args.command == "set":
            request = SetParametersAtomically.Request()
            for name, value in (("kp", args.kp), ("ki", args.ki)):
                request.parameters.append(
                    Parameter(
                        name=name,
                        value=ParameterValue(
                            type=ParameterType.PARAMETER_DOUBLE, double_value=value
                        ),
                    )
                )
            # Names this client in the controller's log line of the verdict.
            source = f"sftb-gains ({getpass.getuser()}@{socket.gethostname()}, pid {os.getpid()})"
            request.parameters.append(
                Parameter(
                    name=SOURCE_PARAMETER,
                    value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=source),
                )
            )
            result = call(SetParametersAtomically, "set_parameters_atomically", request).result
            verdict = "applied" if result.successful else "rejected"
            print(f"{node_name}: kp={args.kp:g} ki={args.ki:g} {verdict}: {result.reason}")
            return 0 if result.successful else 1
        response = call(GetParameters, "get_parameters", GetParameters.Request(names=["kp", "ki"]))
        kp, ki = (v.double_value for v in response.values)
        print(f"{node_name}: kp={kp:g} V/Pa ki={ki:g} V/(Pa s)")
        return 0
    except TimeoutError as exc:
        print(f"sftb-gains: {exc}", file=sys.stderr)
        return 2
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
