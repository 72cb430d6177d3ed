"""``sftb-disturbance``: run a disturbance-rejection trial through a running ``sftb-optimizer``.

Against a chain twin (``sftb-twin --ros-args -p model:=rftb``) with one ``sftb-controller``
per channel (``--namespace /sftb/<channel>``): calls the optimizer's
``~/run_disturbance_trial`` and prints each channel's figures, the MCAP recording and the
plot (each channel's pressure against the reference, the disturbances marked). Without
``--duration`` it runs the description's nominal trial with the options given replacing its
parts (:meth:`sftb_optimizer.design.disturbance.DisturbanceTrial.from_msg`); a signal the twin's
description does not allow (an unknown input, an rpm above its ``max_rpm``) is refused before
anything runs, exit 2.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time

from sftb_optimizer.ros.optimizer_client import (
    ANSWER_MARGIN_S,
    Parser,
    add_client_options,
    await_answer,
    client_node,
    node_path,
    number,
    print_json,
    wait_for_optimizer,
)
from sftb_sim.contracts import RUN_DISTURBANCE_TRIAL_SERVICE

#: How to start what a disturbance trial needs.
HINT = (
    "start it with `sftb-optimizer` next to `sftb-twin --ros-args -p model:=rftb` and one "
    "`sftb-controller` per channel, or name another one with --optimizer"
)
#: Printed figures: field of sftb_msgs/ChannelDisturbanceResult -> column heading.
COLUMNS = {
    "steady_state_error_pa": "steady-state error [Pa]",
    "peak_deviation_pa": "peak deviation [Pa]",
    "recovery_time_s": "recovery [s]",
    "rotation_amplitude_pa": "at rotation rate [Pa]",
    "steady_std_pa": "steady std [Pa]",
}


#: Signal kind -> the value form of its option and the sftb_msgs/DisturbanceSignal fields
#: its numbers fill (a periodic signal's phase may be left out).
_SIGNAL_FORMS = {
    "step": ("NAME=TIME_S:HEIGHT", ("time_s", "height")),
    "periodic": ("NAME=RPM:AMPLITUDE[:PHASE_RAD]", ("rpm", "amplitude", "phase_rad")),
}
#: Numeric fields of sftb_msgs/DisturbanceSignal (those of every kind).
_SIGNAL_FIELDS = tuple(f for _, fields in _SIGNAL_FORMS.values() for f in fields)


def _signal(text: str, kind: str) -> dict:
    """``NAME=A:B[:C]`` -> the fields of one sftb_msgs/DisturbanceSignal, checked by the rules
    every input has (finite values, rpm >= 0); the twin's inputs are checked by the optimizer."""
    from sftb_sim.chain import DescriptionError, signal_from_msg

    name, sep, values = text.partition("=")
    form, keys = _SIGNAL_FORMS[kind]
    try:
        numbers = [float(v) for v in values.split(":")]
    except ValueError:
        numbers = []
    if not (sep and name and len(keys) - (kind == "periodic") <= len(numbers) <= len(keys)):
        raise argparse.ArgumentTypeError(f"--{kind}: expected {form} (got {text!r})")
    fields = {"name": name, "kind": kind, **dict(zip(keys, numbers, strict=False))}
    try:
        signal_from_msg(argparse.Namespace(**(dict.fromkeys(_SIGNAL_FIELDS, 0.0) | fields)))
    except DescriptionError as exc:
        raise argparse.ArgumentTypeError(f"--{kind} {name}: {exc}") from None
    return fields


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-disturbance``."""
    parser = Parser(
        prog="sftb-disturbance",
        description="Run a disturbance-rejection trial (constant reference, a step when the "
        "sample enters the nip, a periodic disturbance at the roller's rotation rate) on every "
        "channel of a chain twin through a running sftb-optimizer, and print each channel's "
        "steady-state error, peak deviation and recovery time. Every option given is applied; "
        "what is not given comes from the twin's description (its nominal trial). Exit 0: the "
        "trial ran ok; 1: it ran and failed or was aborted; 2: bad input (refused before "
        "anything ran), no optimizer or no result within --timeout. Example (RFTB): "
        "sftb-disturbance --reference-pa 1e5 --duration 2.5 --step sample_entry=1.0:1e-4 "
        "--periodic roller_runout=80:2e-5",
    )
    parser.add_argument(
        "--reference-pa", type=number(0.0, strict=True), default=0.0, metavar="PA",
        help="constant reference [Pa] (default: the description's nominal reference)",
    )  # fmt: skip
    parser.add_argument(
        "--duration", type=number(0.0, strict=True), default=0.0, metavar="S",
        help="trial duration [s]; given, only the --step/--periodic signals act (default: the "
        "description's nominal trial, its signals replaced by the ones given)",
    )  # fmt: skip
    for kind, text in (
        ("step", "a step input [s, m or N], e.g. sample_entry=1.0:1e-4 (the sample enters at "
         "1 s, 0.1 mm)"),
        ("periodic", "a periodic input [1/min, m or N, rad], e.g. roller_runout=80:2e-5 (20 um "
         "at 80 RPM, the RFTB's max_rpm)"),
    ):  # fmt: skip
        parser.add_argument(
            f"--{kind}", action="append", default=[], type=functools.partial(_signal, kind=kind),
            metavar=_SIGNAL_FORMS[kind][0],
            help=f"{text}; NAME an input of the twin's description (repeatable)",
        )  # fmt: skip
    parser.add_argument(
        "--seed", type=int, default=0, help="noise seed (channel i: seed + i; default 0)"
    )
    parser.add_argument(
        "--band-fraction", type=number(0.0, strict=True), default=0.0, metavar="F",
        help="recovery band as a fraction of the reference, < 1 (default 0.02)",
    )  # fmt: skip
    parser.add_argument(
        "--trial-id", default="", help="name of the trial and its files (default: generated)"
    )
    add_client_options(parser, timeout_s=300.0)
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
    lines += [
        f"  recording: {result.mcap_path}",
        f"  plot: {result.plot_path}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-disturbance``.

    Returns
    -------
    int
        0 when the trial ran ok, 1 when it ran and failed or was aborted, 2 on bad input
        (refused by the optimizer before anything ran), without an optimizer or without a
        result within ``--timeout``.
    """
    args = build_parser().parse_args(argv)
    node_name = node_path(args.optimizer)
    from sftb_msgs.msg import DisturbanceSignal
    from sftb_msgs.srv import RunDisturbanceTrial

    request = RunDisturbanceTrial.Request(trial_id=args.trial_id)
    profile = request.profile
    profile.reference_pa, profile.duration_s = args.reference_pa, args.duration
    profile.noise_seed, profile.band_fraction = args.seed, args.band_fraction
    profile.signals = [DisturbanceSignal(**fields) for fields in args.step + args.periodic]
    with client_node("sftb-disturbance") as node:
        client = node.create_client(
            RunDisturbanceTrial, f"{node_name}/{RUN_DISTURBANCE_TRIAL_SERVICE}"
        )
        if not wait_for_optimizer(
            "sftb-disturbance", node, client.wait_for_service, node_name, args.timeout, HINT
        ):
            return 2
        # The optimizer ends the run before we give up (as sftb-trial asks it).
        request.timeout_s = max(args.timeout - ANSWER_MARGIN_S, args.timeout / 2)
        deadline = time.monotonic() + args.timeout
        future = client.call_async(request)
        try:
            answer = await_answer(
                "sftb-disturbance", node, future, node_name, deadline, args.timeout
            )
        except KeyboardInterrupt:
            print(f"sftb-disturbance: interrupted; {node_name} finishes the trial",
                  file=sys.stderr)  # fmt: skip
            return 130
        if answer is None:
            return 2
        result = answer.result
        if not result.mcap_path:  # refused before anything ran: nothing recorded
            print(f"sftb-disturbance: {node_name} refused the trial: {result.message}",
                  file=sys.stderr)  # fmt: skip
            return 2
        if args.json:
            print_json(result)
        else:
            print(_table(result))
        return 0 if result.status == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
