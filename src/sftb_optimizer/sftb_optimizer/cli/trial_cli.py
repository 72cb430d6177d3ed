"""``sftb-trial``: run one chirp trial through a running ``sftb-optimizer``.

Calls the optimizer's ``~/run_trial`` (sftb_msgs/RunTrial): the optimizer sets the gains on
the controller when ``--kp``/``--ki`` are given, records the namespace to one MCAP file, runs
the chirp through the live loop and scores it. Prints the status, IAE/ISE/ITAE/ITSE, the
largest error, the samples and the recording (``--json``: the whole
sftb_msgs/TrialResult). Exit 0 when the trial ran and its loop was stable (status
``ok``), 1 when it was ``unstable`` (diverged or persistently saturated: the reason is
printed), aborted or failed, 2 on bad input, without an optimizer, or when the optimizer
vanished (noticed within seconds, not at ``--timeout``) or gave no result in time.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from sftb_optimizer.ros.optimizer_client import (
    ANSWER_MARGIN_S,
    Parser,
    add_chirp_options,
    add_client_options,
    await_answer,
    chirp_profile,
    client_node,
    node_path,
    number,
    print_json,
    server_parameters,
    wait_for_optimizer,
)
from sftb_optimizer.trials.checks import (
    LOCKSTEP_EXPECTED_STEPS_PER_S,
    MAX_TRIAL_ID_CHARS,
    RATE_PARAMETER,
    TrialRequestError,
    expected_wall_s,
    validate_trial_id,
)
from sftb_sim.contracts import RUN_TRIAL_SERVICE

PROG = "sftb-trial"
#: A trial expected to run longer than this is announced before it starts [s].
ANNOUNCE_S = 10.0


def wall_time_plan(
    duration_s: float, period_s: float, source: str, timeout_s: float, measured: float = 0.0
) -> str:
    """The expected wall time of a trial as a sentence, a warning or a refusal.

    Refused: ``timeout_s`` is shorter than the trial at the stated rate
    (:data:`~sftb_optimizer.trials.checks.LOCKSTEP_EXPECTED_STEPS_PER_S`; a rig: its
    duration) and at the rate measured on the optimizer's latest trial, when faster: it
    cannot end in time. Shorter than at a slower measured rate (a loaded machine): a
    warning, as the load may pass.

    Parameters
    ----------
    duration_s, period_s
        The trial's duration and the optimizer's loop period [s].
    source
        The optimizer's source: ``twin`` (lockstep) or ``rig`` (wall clock).
    timeout_s
        The time left of the client's ``--timeout`` [s].
    measured
        The lockstep rate of the optimizer's latest trial [samples/s]; 0: not known.

    Returns
    -------
    str
        "" for a short trial within the timeout; else the expected wall time, starting with
        ``refused:`` or ``warning:`` when ``timeout_s`` is shorter than it.
    """
    stated_s = expected_wall_s(duration_s, period_s, source)
    known = measured > 0 and source != "rig"
    rate = measured if known else LOCKSTEP_EXPECTED_STEPS_PER_S
    expected_s = expected_wall_s(duration_s, period_s, source, rate)
    if source == "rig":
        how = f"on the rig's wall clock: about {expected_s:.0f} s"
    else:
        samples = round(expected_s * rate)
        basis = "measured on the latest trial" if known else "expected"
        how = (
            f"{samples} lockstep samples at Ts = {period_s:g} s: about {expected_s:.0f} s at "
            f"{rate:.0f} samples/s ({basis})"
        )
    text = f"a {duration_s:g}-s trial is {how}"
    advice = f"give --timeout {max(stated_s, expected_s) + 2 * ANSWER_MARGIN_S:.0f} or more"
    if timeout_s < min(stated_s, expected_s):
        return (
            f"refused: {text}, longer than --timeout {timeout_s:.0f} s: {advice} (or a "
            "shorter --duration)"
        )
    if timeout_s < expected_s:
        return (
            f"warning: {text}, longer than --timeout {timeout_s:.0f} s: it may end aborted; "
            f"{advice}"
        )
    if expected_s > ANNOUNCE_S:
        return f"{text} (--timeout {timeout_s:.0f} s)"
    return ""


def _trial_id(text: str) -> str:
    """``argparse`` type of ``--trial-id`` (see ``trial_checks.validate_trial_id``)."""
    try:
        return validate_trial_id(text) if text else text
    except TrialRequestError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-trial``."""
    parser = Parser(
        prog=PROG,
        description="Run one chirp trial through the live loop (sftb-twin or a rig, "
        "sftb-controller) by way of a running sftb-optimizer's ~/run_trial, recorded to MCAP "
        "in the optimizer's out_dir, and print its indices. Exit 0: the trial ran, status ok; 1: "
        "unstable (diverged or persistently saturated), aborted or failed; 2: bad input, no "
        "optimizer (or it vanished), or no result in time. Example: "
        "sftb-trial --duration 0.2 --kp 7e-8 --ki 7e-7 --trial-id short",
    )
    add_chirp_options(parser)
    gains = parser.add_argument_group("gains (both or neither; default: keep the controller's)")
    gains.add_argument(
        "--kp", type=number(0.0), metavar="V/PA", help="proportional gain to set first [V/Pa]"
    )
    gains.add_argument(
        "--ki", type=number(0.0), metavar="V/(PA*S)", help="integral gain to set first [V/(Pa*s)]"
    )
    parser.add_argument(
        "--trial-id", default="", type=_trial_id,
        help=f"name of the trial and its files: letters, digits, '.', '_', '-', at most "
        f"{MAX_TRIAL_ID_CHARS} characters; never overwritten (default: generated)",
    )  # fmt: skip
    add_client_options(parser, timeout_s=300.0)
    return parser


def summary(result: Any) -> str:
    """The trial's outcome as text.

    Parameters
    ----------
    result : sftb_msgs.msg.TrialResult
        The optimizer's answer.

    Returns
    -------
    str
        Status and message; for a trial that ran, its chirp, loop, gains, indices and
        recording.
    """
    lines = [
        f"trial {result.trial_id or '-'} ({result.source or '-'}): {result.status}"
        + (f": {result.message}" if result.message else "")
    ]
    if result.samples:
        p, g = result.profile, result.gains
        lines += [
            f"  chirp: {p.kind} {p.f0:g} -> {p.f1:g} Hz over {p.duration:g} s, amplitude "
            f"{p.amplitude:g} Pa, offset {p.offset:g} Pa, noise seed {p.noise_seed}",
            f"  loop: Ts = {result.period_s:g} s, delay {result.delay_samples} sample(s); gains "
            f"kp={g.kp:g} V/Pa, ki={g.ki:g} V/(Pa*s)",
            f"  IAE {result.iae:.6g} Pa*s   ISE {result.ise:.6g} Pa^2*s   "
            f"ITAE {result.itae:.6g} Pa*s^2   ITSE {result.itse:.6g} Pa^2*s^2",
            f"  max |e| {result.max_abs_error_pa:.6g} Pa over {result.samples} samples",
        ]
    if result.mcap_path:
        lines.append(f"  recording: {result.mcap_path}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-trial``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default: the command line).

    Returns
    -------
    int
        0 when the trial ran with status ok, 1 when it was unstable, aborted or failed, 2 on
        bad input, without an optimizer (or when it vanished), or without a result within
        ``--timeout``.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    profile = chirp_profile(parser, args)
    if (args.kp is None) != (args.ki is None):
        parser.error(f"{'--ki' if args.ki is None else '--kp'}: give both gains or neither")
    node_name = node_path(args.optimizer)
    from sftb_msgs.srv import RunTrial
    from sftb_optimizer.trials.live_trial import LiveLoopError

    request = RunTrial.Request(trial_id=args.trial_id, use_gains=args.kp is not None)
    profile.fill_msg(request.profile)
    if request.use_gains:
        request.gains.kp, request.gains.ki = args.kp, args.ki
    deadline = time.monotonic() + args.timeout
    with client_node(PROG) as node:
        client = node.create_client(RunTrial, f"{node_name}/{RUN_TRIAL_SERVICE}")
        if not wait_for_optimizer(PROG, node, client.wait_for_service, node_name, args.timeout):
            return 2
        try:
            loop = server_parameters(node, node_name, ["period", "source", RATE_PARAMETER], 5.0)
        except LiveLoopError as exc:
            print(f"{PROG}: {node_name} does not answer: {exc}", file=sys.stderr)
            return 2
        left_s = deadline - time.monotonic()
        rate = loop.get(RATE_PARAMETER) or 0.0
        if plan := wall_time_plan(
            profile.duration_s, loop["period"], loop["source"], left_s, float(rate)
        ):
            print(f"{PROG}: {plan}", file=sys.stderr, flush=True)
            if plan.startswith("refused:"):
                return 2
        # The optimizer ends the run before we give up: its answer (aborted, the reason)
        # arrives within our --timeout.
        request.timeout_s = max(left_s - ANSWER_MARGIN_S, left_s / 2)
        future = client.call_async(request)
        try:
            answer = await_answer(PROG, node, future, node_name, deadline, args.timeout)
        except KeyboardInterrupt:
            print(f"{PROG}: interrupted; {node_name} finishes the trial", file=sys.stderr)
            return 130
        if answer is None:
            return 2
        result = answer.result
        if args.json:
            print_json(result)
        else:
            print(summary(result))
        if result.status != "ok":
            print(f"{PROG}: trial {result.trial_id or '-'} {result.status}: {result.message}"
                  + (f" (recording {result.mcap_path})" if result.mcap_path else ""),
                  file=sys.stderr)  # fmt: skip
        return 0 if result.status == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
