"""``sftb-disturbance``: run a disturbance-rejection trial through a running ``sftb-optimizer``.

Against a chain twin (``sftb-twin --ros-args -p model:=rftb``) with one ``sftb-controller``
per channel (``--namespace /sftb/<channel>``): calls the optimizer's
``~/run_disturbance_trial`` and prints each channel's figures, the MCAP recording and the
plot (each channel's pressure against the reference, the disturbances marked). Without
``--duration`` it runs the description's nominal trial.
"""

from __future__ import annotations

import argparse
import sys

from sftb_optimizer.optimizer_client import (
    DEFAULT_NODE,
    client_node,
    node_path,
    print_json,
    wait_for_optimizer,
)

#: How to start what a disturbance trial needs.
HINT = (
    "start it with `sftb-optimizer` next to `sftb-twin --ros-args -p model:=rftb` and one "
    "`sftb-controller` per channel, or name another one with --node"
)
#: Printed figures: field of sftb_msgs/ChannelDisturbanceResult -> column heading.
COLUMNS = {
    "steady_state_error_pa": "steady-state error [Pa]",
    "peak_deviation_pa": "peak deviation [Pa]",
    "recovery_time_s": "recovery [s]",
    "rotation_amplitude_pa": "at rotation rate [Pa]",
    "steady_std_pa": "steady std [Pa]",
}


def _signal(text: str, kind: str) -> dict:
    """``NAME=A:B[:C]`` -> the fields of one sftb_msgs/DisturbanceSignal."""
    name, sep, values = text.partition("=")
    keys = ("time_s", "height") if kind == "step" else ("rpm", "amplitude", "phase_rad")
    try:
        numbers = [float(v) for v in values.split(":")]
    except ValueError:
        numbers = []
    if not (sep and name and len(keys) - (kind == "periodic") <= len(numbers) <= len(keys)):
        form = "NAME=TIME_S:HEIGHT" if kind == "step" else "NAME=RPM:AMPLITUDE[:PHASE_RAD]"
        raise argparse.ArgumentTypeError(f"--{kind}: expected {form} (got {text!r})")
    return {"name": name, "kind": kind, **dict(zip(keys, numbers, strict=False))}


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-disturbance``."""
    parser = argparse.ArgumentParser(
        prog="sftb-disturbance",
        description="Run a disturbance-rejection trial (constant reference, a step when the "
        "sample enters the nip, a periodic disturbance at the roller's rotation rate) on every "
        "channel of a chain twin through a running sftb-optimizer, and print each channel's "
        "steady-state error, peak deviation and recovery time. Example (RFTB): "
        "sftb-disturbance --reference-pa 1e5 --duration 2.5 --step sample_entry=1.0:1e-4 "
        "--periodic roller_runout=80:2e-5",
    )
    parser.add_argument(
        "--node", default=DEFAULT_NODE, help=f"optimizer node (default {DEFAULT_NODE})"
    )
    parser.add_argument("--reference-pa", type=float, default=0.0, help="constant reference [Pa]")
    parser.add_argument(
        "--duration", type=float, default=0.0,
        help="trial duration [s] (default: the description's nominal trial, signals included)",
    )  # fmt: skip
    parser.add_argument(
        "--step", action="append", default=[], type=lambda t: _signal(t, "step"),
        metavar="NAME=TIME_S:HEIGHT",
        help="a step input, e.g. sample_entry=1.0:1e-4 (the sample enters at 1 s, 0.1 mm)",
    )  # fmt: skip
    parser.add_argument(
        "--periodic", action="append", default=[], type=lambda t: _signal(t, "periodic"),
        metavar="NAME=RPM:AMPLITUDE[:PHASE_RAD]",
        help="a periodic input, e.g. roller_runout=80:2e-5 (80 RPM at most, 20 um)",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="noise seed (channel i: seed + i)")
    parser.add_argument(
        "--band-fraction", type=float, default=0.0,
        help="recovery band as a fraction of the reference (default 0.02)",
    )  # fmt: skip
    parser.add_argument("--trial-id", default="", help="name of the trial and its files")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument(
        "--timeout", type=float, default=300.0, help="seconds to wait for the result"
    )
    return parser


def _table(result) -> str:
    """The result as a text table, one row per channel."""
    lines = [
        f"trial {result.trial_id} ({result.model}): {result.status}"
        + (f": {result.message}" if result.message else ""),
        f"  loop: Ts = {result.period_s:g} s, delay {result.delay_samples}; reference "
        f"{result.profile.reference_pa:g} Pa, band {result.profile.band_fraction:g} of it",
    ]
    header = f"  {'channel':<10}" + "".join(f"{title:>24}" for title in COLUMNS.values())
    lines.append(header)
    for ch in result.channels:
        row = "".join(f"{getattr(ch, name):>24.6g}" for name in COLUMNS)
        lines.append(f"  {ch.channel:<10}{row}")
    lines += [f"  recording: {result.mcap_path}", f"  plot: {result.plot_path}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-disturbance``; exit 0 when the trial ran, 1 when it failed, 2 when
    there is no optimizer."""
    args = build_parser().parse_args(argv)
    node_name = node_path(args.node)
    import rclpy

    from sftb_msgs.msg import DisturbanceSignal
    from sftb_msgs.srv import RunDisturbanceTrial

    request = RunDisturbanceTrial.Request(trial_id=args.trial_id)
    profile = request.profile
    profile.reference_pa, profile.duration_s = args.reference_pa, args.duration
    profile.noise_seed, profile.band_fraction = args.seed, args.band_fraction
    profile.signals = [DisturbanceSignal(**fields) for fields in args.step + args.periodic]
    with client_node("sftb-disturbance") as node:
        client = node.create_client(RunDisturbanceTrial, f"{node_name}/run_disturbance_trial")
        if not wait_for_optimizer(
            "sftb-disturbance", node, client.wait_for_service, node_name, args.timeout, HINT
        ):
            return 2
        future = client.call_async(request)
        rclpy.spin_until_future_complete(node, future, timeout_sec=args.timeout)
        if not future.done():
            print(f"sftb-disturbance: no result within {args.timeout:g} s", file=sys.stderr)
            return 2
        result = future.result().result
        if args.json:
            print_json(result)
        else:
            print(_table(result))
        return 0 if result.status == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
