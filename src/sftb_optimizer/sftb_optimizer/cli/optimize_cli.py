"""``sftb-optimize``: co-design through a running ``sftb-optimizer`` (its ``~/optimize`` action).

Sends one sftb_msgs/Optimize goal: the optimizer co-designs from the live design (the twin's
plant, the controller's gains) on the deployed loop, verifies the result by a live chirp
trial and, with ``--push``, leaves the gains on the controller if the design holds its
margins at the controller's period and delay and the live trial matches the prediction.
Progress from the action's feedback goes to stderr: on a terminal one updating line (phase,
evaluations, best index, elapsed and ETA), otherwise a line per phase; a closing line gives
the totals (also after a cancel). Ctrl-C cancels
the goal (the optimizer reports the best design so far and pushes nothing), a second Ctrl-C
stops waiting. The result goes to stdout (``--json``: the whole
sftb_msgs/OptimizationResult).
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from typing import Any

from sftb_optimizer.cli.codesign_cli import add_codesign_options
from sftb_optimizer.ros.optimizer_client import (
    Parser,
    ServerWatch,
    add_chirp_options,
    add_client_options,
    chirp_profile,
    client_node,
    node_path,
    print_json,
    wait_for_optimizer,
)
from sftb_sim.contracts import OPTIMIZE_ACTION

PROG = "sftb-optimize"
#: Wait for the optimizer to accept a goal or answer a cancel [s]: seconds on a loaded
#: machine; a server that is gone meanwhile is noticed sooner (ServerWatch).
ANSWER_S = 30.0


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-optimize``: the co-design options of ``sftb-codesign
    optimize`` for a goal (:func:`~sftb_optimizer.cli.codesign_cli.add_codesign_options`)."""
    parser = Parser(
        prog=PROG,
        description="Co-design the PI gains (controller) or the gains and the mechanism "
        "(integrated) of the live loop through a running sftb-optimizer's ~/optimize action: "
        "minimise the chirp trial's index under the Table 4 bounds, the sensitivity ceilings "
        "and a margin floor on the deployed loop, verify by a live trial, optionally push. "
        "Progress on stderr, result on stdout; Ctrl-C cancels the goal. Exit 0: converged "
        "(and pushed, with --push); 1: infeasible, failed, canceled, not pushed, or rejected "
        "(another run in progress); 2: bad input, no optimizer, or no result in time. "
        "Example: sftb-optimize --mode controller --starts 2 --push",
    )
    add_codesign_options(parser, goal=True)
    parser.add_argument(
        "--push", action="store_true",
        help="leave the gains on the controller when the design is verified (default: the "
        "controller and the twin get their settings back)",
    )  # fmt: skip
    add_chirp_options(parser)
    add_client_options(parser, timeout_s=1800.0)
    return parser


def progress_line(fb: Any, objective: str, elapsed_s: float) -> str:
    """One line for one sftb_msgs/Optimize feedback.

    Parameters
    ----------
    fb : sftb_msgs.action.Optimize.Feedback
        The feedback.
    objective : str
        Name of the index ``best_iae`` holds.
    elapsed_s : float
        Time since the goal was accepted [s].

    Returns
    -------
    str
        Phase, evaluations, best index, violation, progress and elapsed time.
    """
    best = f"{fb.best_iae:.6g}" if math.isfinite(fb.best_iae) else "-"
    return (
        f"{PROG}: {fb.phase}: {fb.evaluations} evaluations, best {objective.upper()} {best}, "
        f"violation {fb.constraint_violation:.2g}, {fb.progress:.0%}, {elapsed_s:.1f} s"
    )


class ProgressView:
    """The goal's progress on ``stream``: one updating line on a terminal (tqdm), a line per
    phase otherwise, and a closing line with the totals (what was done, not 100 %, after a
    cancel; the elapsed time up to the result, not to the last feedback).

    Parameters
    ----------
    objective
        Name of the index ``best_iae`` holds.
    stream
        Where the progress goes (stderr).
    terminal
        Whether ``stream`` is a terminal (default: ask it).
    """

    def __init__(self, objective: str, stream: Any = None, terminal: bool | None = None) -> None:
        self.objective = objective
        self.stream = sys.stderr if stream is None else stream
        self.terminal = self.stream.isatty() if terminal is None else terminal
        self.started = time.monotonic()
        self.last: Any = None
        self._phase = ""
        self._bar: Any = None  # drawn from the first feedback on (after the goal's messages)

    def update(self, fb: Any) -> None:
        """Show one sftb_msgs/Optimize feedback."""
        self.last = fb
        if self.terminal:
            if self._bar is None:
                from tqdm import tqdm

                self._bar = tqdm(
                    total=100, file=self.stream, leave=True,
                    bar_format="{desc} {percentage:3.0f}%|{bar:20}| {elapsed}<{remaining} "
                    "{postfix}",
                )  # fmt: skip
            best = f"{fb.best_iae:.6g}" if math.isfinite(fb.best_iae) else "-"
            self._bar.set_description_str(f"{PROG}: {fb.phase}", refresh=False)
            self._bar.set_postfix_str(
                f"{fb.evaluations} evaluations, best {self.objective.upper()} {best}",
                refresh=False,
            )
            self._bar.n = round(100.0 * min(max(fb.progress, 0.0), 1.0))
            self._bar.refresh()
        elif fb.phase != self._phase:
            elapsed = time.monotonic() - self.started
            print(progress_line(fb, self.objective, elapsed), file=self.stream, flush=True)
        self._phase = fb.phase

    def end_line(self) -> None:
        """End the updating line where it stopped (before other messages)."""
        if self._bar is not None:
            self._bar.close()

    def close(self, status: str) -> str:
        """End the view; print and return the closing line for the run's ``status``."""
        self.end_line()
        elapsed = time.monotonic() - self.started
        fb = self.last
        if fb is None:
            line = f"{PROG}: {status} after {elapsed:.1f} s (no progress was reported)"
        else:
            best = f"{fb.best_iae:.6g}" if math.isfinite(fb.best_iae) else "-"
            line = (
                f"{PROG}: {status} after {fb.evaluations} evaluations, best "
                f"{self.objective.upper()} {best}, {fb.progress:.0%} of the planned work done, "
                f"{elapsed:.1f} s"
            )
        print(line, file=self.stream, flush=True)
        return line


def _changes(initial: Any, final: Any) -> str:
    """The plant parameters that differ between two sftb_msgs/PlantParameters."""
    names = [n for n in final.get_fields_and_field_types() if n not in ("header", "model")]
    changed = [
        f"{n} {getattr(initial, n):.6g} -> {getattr(final, n):.6g}"
        for n in names
        if getattr(initial, n) != getattr(final, n)
    ]
    return ", ".join(changed) or "unchanged"


def summary(result: Any, push: bool) -> str:
    """The co-design's outcome as text.

    Parameters
    ----------
    result : sftb_msgs.msg.OptimizationResult
        The optimizer's answer.
    push : bool
        Whether the goal asked for the push.

    Returns
    -------
    str
        Status, index before and after (and live), the design's gains and parameters,
        margins, constraints, whether pushed and why not, the message, the recording.
    """
    head = (
        f"optimize {result.mode or '-'} ({result.loop_model or '-'} loop, Ts = "
        f"{result.period_s:g} s, delay {result.delay_samples}): {result.status}"
    )
    if result.status == "failed" and not result.evaluations and not result.mcap_path:
        return f"{head}: refused before any design: {result.message}"  # no table of zeros
    g0, g1 = result.initial_gains, result.final_gains
    live = (
        f"; live {result.live_iae:.6g} vs predicted {result.final_iae:.6g}"
        if math.isfinite(result.live_iae)
        else "; not verified live"
    )
    improvement = (
        f" (improvement {result.improvement:.1%})" if math.isfinite(result.improvement) else ""
    )
    if "the start violates a constraint" in result.message:
        improvement += " [the start violates a constraint: see the message]"
    if result.pushed:
        pushed = "yes"
    elif not push:
        pushed = "no (not asked: --push)"
    else:
        _, found, reason = result.message.partition("not pushed: ")
        pushed = f"no ({reason if found else result.message})"
    band = ", ".join(
        f"{n} {v:.3g}"
        for n, v in zip(result.sensitivity_names, result.sensitivity_values, strict=True)
    )
    lines = [
        head,
        f"  objective {result.initial_iae:.6g} -> {result.final_iae:.6g}{improvement}{live}",
        f"  gains: kp {g0.kp:.6g} -> {g1.kp:.6g} V/Pa, ki {g0.ki:.6g} -> {g1.ki:.6g} V/(Pa*s)",
        f"  parameters: {_changes(result.initial_parameters, result.final_parameters)}",
        f"  margins: GM {result.gain_margin_db:.4g} dB, PM {result.phase_margin_deg:.4g} deg; "
        f"constraints satisfied: {'yes' if result.constraints_satisfied else 'no'}; binding: "
        f"{', '.join(result.binding) or '-'}",
        f"  max |S_p| on band {result.sensitivity_band or '-'}: {band or '-'}",
        f"  pushed: {pushed}",
        f"  message: {result.message}",
        f"  {result.evaluations} evaluations, {result.wall_time_s:.1f} s; recording: "
        f"{result.mcap_path or '-'}",
    ]
    if result.report_path:  # last: the file a person opens next
        lines.append(f"report: {result.report_path}")
    return "\n".join(lines)


def _spin_until(executor: Any, done: Any, timeout_s: float) -> bool:
    """Spin until ``done()`` or ``timeout_s`` [s] have passed; whether ``done()`` holds."""
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
    return bool(done())


def _run(node: Any, client: Any, goal: Any, args: argparse.Namespace, node_name: str) -> int:
    """Send the goal, show its progress, cancel it on Ctrl-C, print the result."""
    from rclpy.executors import SingleThreadedExecutor

    from sftb_msgs.msg import OptimizationResult

    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    deadline = time.monotonic() + args.timeout
    view = ProgressView(args.objective)

    def feedback(msg: Any) -> None:
        view.update(msg.feedback)

    interrupts: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda *_: interrupts.append(1))
    try:
        sent = client.send_goal_async(goal, feedback_callback=feedback)
        watch = ServerWatch(node, node_name)
        answer_by = time.monotonic() + ANSWER_S
        while not sent.done():
            if why := watch.gone():
                print(f"{PROG}: no answer to the goal: {why}", file=sys.stderr)
                return 2
            if time.monotonic() >= answer_by or interrupts:
                print(
                    f"{PROG}: {node_name} did not answer the goal within {ANSWER_S:g} s, though "
                    "it answers other requests: the goal or its answer was lost; run again",
                    file=sys.stderr,
                )
                return 2
            executor.spin_once(timeout_sec=0.1)
        handle = sent.result()
        if not handle.accepted:
            print(
                f"{PROG}: goal rejected by {node_name}: it is busy with another run (an "
                "optimization or a trial; it takes one at a time)",
                file=sys.stderr,
            )
            return 1
        print(f"{PROG}: goal accepted by {node_name}; Ctrl-C cancels it", file=sys.stderr)
        result = handle.get_result_async()
        cancel_sent = False
        while not result.done():
            if why := watch.gone():
                print(f"{PROG}: no result: {why}", file=sys.stderr)
                return 2
            if len(interrupts) > 1 or time.monotonic() >= deadline:
                why = "interrupted again" if interrupts else f"no result within {args.timeout:g} s"
                print(f"{PROG}: {why}; canceling the goal and leaving", file=sys.stderr)
                _spin_until(executor, handle.cancel_goal_async().done, ANSWER_S)
                return 130 if interrupts else 2
            if interrupts and not cancel_sent:
                print(
                    f"{PROG}: Ctrl-C: canceling the goal (the best design so far is reported, "
                    "nothing pushed); Ctrl-C again to stop waiting",
                    file=sys.stderr,
                    flush=True,
                )
                handle.cancel_goal_async()
                cancel_sent = True
            executor.spin_once(timeout_sec=0.1)
    finally:
        signal.signal(signal.SIGINT, previous)
        view.end_line()
    res = result.result().result.result
    view.close(res.status)
    if res.status == OptimizationResult.STATUS_CANCELED:
        print(f"{PROG}: goal canceled", file=sys.stderr)
    elif cancel_sent:
        print(f"{PROG}: the goal ended before the cancel took effect", file=sys.stderr)
    if args.json:
        print_json(res)
    else:
        print(summary(res, goal.push))
    ok = res.status == OptimizationResult.STATUS_CONVERGED and (res.pushed or not goal.push)
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-optimize``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default: the command line).

    Returns
    -------
    int
        0 when converged (and pushed, with ``--push``); 1 when infeasible, failed, canceled,
        not pushed or rejected; 2 on bad input, without an optimizer or without a result
        within ``--timeout``; 130 when a second Ctrl-C stopped the wait.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    profile = chirp_profile(parser, args)
    node_name = node_path(args.optimizer)
    from rclpy.action import ActionClient

    from sftb_msgs.action import Optimize

    goal = Optimize.Goal(
        mode=args.mode,
        objective=args.objective,
        ceilings=args.ceilings,
        band=args.band,
        starts=args.starts,
        global_search=args.global_search,
        robust=args.robust,
        min_gain_margin_db=args.min_gm,
        min_phase_margin_deg=args.min_pm,
        push=args.push,
    )
    profile.fill_msg(goal.profile)
    with client_node(PROG) as node:
        client = ActionClient(node, Optimize, f"{node_name}/{OPTIMIZE_ACTION}")
        if not wait_for_optimizer(PROG, node, client.wait_for_server, node_name, args.timeout):
            return 2
        return _run(node, client, goal, args, node_name)


if __name__ == "__main__":
    sys.exit(main())
