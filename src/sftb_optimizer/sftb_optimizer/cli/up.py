"""``sftb-up``: start a loop's nodes in one terminal, wait until they have met, stop them all
on Ctrl-C (the project's stand-in for ``ros2 launch``).

Profiles: ``twin`` (the SFTB twin in lockstep, its controller, the optimizer), ``rftb`` (the
RFTB chain twin, one controller per channel, the optimizer) and ``rig`` (the bridge, a
real-time controller on the rig's model, the optimizer on the wall clock; ``--fake-rig`` adds
the stand-in rig). Each node logs to ``OUT/logs/NAME.log``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from sftb_optimizer.ros.optimizer_client import client_node
from sftb_sim.contracts import (
    CONTROLLER_NODE,
    DEFAULT_NAMESPACE,
    EXAMPLE_GAINS,
    LOAD_CELL_TOPIC,
    OPTIMIZE_ACTION,
    OPTIMIZER_NODE,
    RESET_SERVICE,
    RUN_TRIAL_SERVICE,
    SET_PROFILE_SERVICE,
    TWIN_NODE,
    qualified_name,
)
from sftb_sim.rosutil import apply_network_defaults
from sftb_sim.supervise import ProcessGroup

PROFILES = ("twin", "rftb", "rig")
#: The RFTB's loop: its period [s] and the description's nominal gains [V/Pa], [V/(Pa s)].
RFTB_PERIOD_S = 1e-3
RFTB_GAINS = (5e-6, 4.8e-4)
RFTB_CHANNELS = ("left", "right")
#: The rig loop's period [s] (what a slow two-core lab PC holds in real time with the
#: optimizer recording beside it: at 2e-3 the rig, bridge and controller under SCHED_FIFO
#: took both cores on a slow day and the optimizer answered nothing for 8 s) and safe
#: starting gains. The fake rig's default period is the same.
RIG_PERIOD_S = 5e-3
RIG_GAINS = (1e-8, 1e-7)
#: Longest wait for the nodes to meet [s].
READY_S = 60.0


def gain_args(kp: float, ki: float) -> list[str]:
    """``-p kp:=... -p ki:=...`` with the gains as ROS doubles (``1.0``, not ``1``: a node
    refuses an integer for a double parameter)."""
    return ["-p", f"kp:={float(kp)!r}", "-p", f"ki:={float(ki)!r}"]


def loop_commands(
    profile: str,
    out: Path,
    gains: tuple[float, float] | None = None,
    rt_priority: int = 0,
    fake_rig: bool = False,
    namespace: str = DEFAULT_NAMESPACE,
) -> dict[str, list[str]]:
    """The commands that start ``profile``'s nodes: name -> argv, in start order.

    Parameters
    ----------
    profile
        One of :data:`PROFILES`.
    out
        The optimizer's output folder (recordings, reports).
    gains
        The controllers' start gains ``(kp, ki)``; None: the profile's safe example.
    rt_priority
        SCHED_FIFO priority for the real-time nodes of the rig profile (0: none).
    fake_rig
        Rig profile: start ``sftb-fake-rig`` first (UDP on the bridge's default ports).
    namespace
        The loop's namespace.
    """
    ns = ["--namespace", namespace]
    if profile == "twin":
        kp, ki = gains or EXAMPLE_GAINS
        return {
            "twin": ["sftb-twin", *ns, "--ros-args", "-p", "run_steps:=1"],
            "controller": [
                "sftb-controller", *ns, "--ros-args", *gain_args(kp, ki),
            ],
            "optimizer": ["sftb-optimizer", *ns, "--ros-args", "-p", f"out_dir:={out}"],
        }  # fmt: skip
    period = f"period:={RFTB_PERIOD_S:g}"
    if profile == "rftb":
        kp, ki = gains or RFTB_GAINS
        commands = {
            "twin": ["sftb-twin", *ns, "--ros-args", "-p", "model:=rftb", "-p", period,
                     "-p", "run_steps:=1"],
        }  # fmt: skip
        for channel in RFTB_CHANNELS:
            commands[f"controller-{channel}"] = [
                "sftb-controller", "--namespace", qualified_name(namespace, channel),
                "--ros-args", *gain_args(kp, ki), "-p", period,
            ]  # fmt: skip
        commands["optimizer"] = [
            "sftb-optimizer", *ns, "--ros-args", "-p", period, "-p", f"out_dir:={out}",
        ]  # fmt: skip
        return commands
    if profile != "rig":
        raise ValueError(f"profile: one of {', '.join(PROFILES)} (got {profile!r})")
    kp, ki = gains or RIG_GAINS
    rt = ["--rt-priority", str(rt_priority)] if rt_priority else []
    period = f"period:={RIG_PERIOD_S:g}"
    commands = {"fake-rig": ["sftb-fake-rig", *rt]} if fake_rig else {}
    commands["bridge"] = ["sftb-bridge", *ns, *rt, "--ros-args", "-p", "adapter:=udp",
                          "-p", period]  # fmt: skip
    commands["controller"] = [
        "sftb-controller", *ns, *rt, "--ros-args", "-p", "mode:=realtime", "-p", period,
        *gain_args(kp, ki), "-p", "model_file:=nominal",
        "-p", "watchdog_periods:=50",
    ]  # fmt: skip
    commands["optimizer"] = [
        "sftb-optimizer", *ns, "--ros-args", "-p", "source:=rig", "-p", period,
        "-p", f"out_dir:={out}",
    ]  # fmt: skip
    return commands


def start_loop(
    group: ProcessGroup, commands: dict[str, list[str]], logs: Path, say=print
) -> dict[str, object]:
    """Start ``commands`` in ``group``, each logging to ``logs/NAME.log``; name -> process."""
    procs = {}
    for name, cmd in commands.items():
        log = logs / f"{name}.log"
        procs[name] = group.start(*cmd, log=log)
        say(f"  started {name}: {' '.join(cmd)} (pid {procs[name].pid}, log {log})")
    return procs


def ready_checks(profile: str, namespace: str) -> list[tuple[str, str, str]]:
    """What must be on the graph before the loop is ready: (kind, name, what) with kind
    ``service`` (it answers) or ``loop`` (the topic has a publisher and a subscriber)."""
    optimizer = qualified_name(namespace, OPTIMIZER_NODE)
    checks = [
        ("service", f"{optimizer}/{RUN_TRIAL_SERVICE}", "the optimizer"),
        ("service", f"{optimizer}/{OPTIMIZE_ACTION}/_action/send_goal", "the optimizer's action"),
    ]
    if profile != "rig":  # a rig has no twin
        checks.insert(
            0, ("service", f"{qualified_name(namespace, TWIN_NODE)}/{RESET_SERVICE}", "the twin")
        )
    for channel in RFTB_CHANNELS if profile == "rftb" else ("",):
        loop = qualified_name(namespace, channel) if channel else namespace
        who = f"controller {channel}" if channel else "the controller"
        what = (
            f"the {channel} channel's loop" if channel else "the loop (load_cell to the controller)"
        )
        checks.append(
            ("service", f"{qualified_name(loop, CONTROLLER_NODE)}/{SET_PROFILE_SERVICE}", who)
        )
        checks.append(("loop", qualified_name(loop, LOAD_CELL_TOPIC), what))
    return checks


def wait_ready(
    group: ProcessGroup, node, checks: list[tuple[str, str, str]], timeout_s: float
) -> str:
    """Wait until every check holds, spinning ``node``; "" when ready, else what is missing
    (or who exited)."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    deadline = time.monotonic() + timeout_s
    missing = list(checks)
    while missing:
        if dead := group.exited():
            return "; ".join(group.exit_report(p) for p in dead)
        if time.monotonic() > deadline:
            return "not on the graph after {:g} s: {}".format(
                timeout_s, ", ".join(f"{what} ({name})" for _, name, what in missing)
            )
        executor.spin_once(timeout_sec=0.2)
        services = {name for name, _ in node.get_service_names_and_types()}
        missing = [
            (kind, name, what)
            for kind, name, what in missing
            if not (
                name in services
                if kind == "service"
                else node.count_publishers(name) > 0 and node.count_subscribers(name) > 0
            )
        ]
    executor.remove_node(node)
    return ""


def next_steps(profile: str) -> str:
    """What to run next, for the ready line."""
    if profile == "rftb":
        return "sftb-disturbance"
    if profile == "rig":
        return "sftb-trial --duration 1 --f1 5 --amplitude 1000 --offset 5000"
    return "sftb-trial --duration 0.2, sftb-optimize --mode controller"


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-up``."""
    parser = argparse.ArgumentParser(
        prog="sftb-up",
        description="Start a loop's nodes in this terminal, wait until they have met, print "
        "where their logs are; Ctrl-C stops them all. Exit 0 after Ctrl-C, 1 when a node "
        "exits or the loop does not come up (its log's end is printed), 2 on bad input.",
    )
    parser.add_argument("profile", choices=PROFILES, help="which loop (twin, rftb or rig)")
    parser.add_argument(
        "--out", default="out", help="folder of the recordings and logs (OUT/logs; default out)"
    )
    parser.add_argument(
        "--namespace", default=DEFAULT_NAMESPACE,
        help=f"the loop's namespace (default {DEFAULT_NAMESPACE})",
    )  # fmt: skip
    parser.add_argument(
        "--kp", type=float, help="the controllers' proportional gain at start [V/Pa] (default: "
        "the profile's safe example)",
    )  # fmt: skip
    parser.add_argument(
        "--ki", type=float, help="the controllers' integral gain at start [V/(Pa s)] (default: "
        "the profile's safe example)",
    )  # fmt: skip
    parser.add_argument(
        "--fake-rig", action="store_true", help="rig: start sftb-fake-rig too (default no)"
    )
    parser.add_argument(
        "--rt-priority", type=int, default=0, metavar="N",
        help="rig: SCHED_FIFO priority 1-99 of the real-time nodes (default 0: none)",
    )  # fmt: skip
    parser.add_argument(
        "--ready-timeout", type=float, default=READY_S, metavar="S",
        help=f"longest wait for the nodes to meet [s] (default {READY_S:g})",
    )  # fmt: skip
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-up``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if (args.kp is None) != (args.ki is None):
        parser.error(f"{'--ki' if args.ki is None else '--kp'}: give both gains or neither")
    if not 0 <= args.rt_priority <= 99:
        parser.error(f"--rt-priority: 1-99, or 0 for none (got {args.rt_priority})")
    out = Path(args.out).absolute()
    gains = None if args.kp is None else (args.kp, args.ki)
    commands = loop_commands(
        args.profile, out, gains, args.rt_priority, args.fake_rig, args.namespace
    )
    apply_network_defaults()
    for signum in (signal.SIGINT, signal.SIGTERM):  # Ctrl-C, or stopped by another process
        signal.signal(signum, _interrupt)  # (even where SIGINT came in ignored: a `cmd &`)
    group = ProcessGroup()
    started = time.monotonic()
    print(f"sftb-up {args.profile}: starting {len(commands)} nodes; logs in {out / 'logs'}")
    try:
        start_loop(group, commands, out / "logs")
        checks = ready_checks(args.profile, args.namespace)
        with client_node("sftb-up") as node:  # Ctrl-C stays a KeyboardInterrupt for us
            problem = wait_ready(group, node, checks, args.ready_timeout)
        if problem:
            print(f"sftb-up: the loop did not come up: {problem}", file=sys.stderr)
            return 1
        print(
            f"sftb-up: ready after {time.monotonic() - started:.1f} s; try "
            f"{next_steps(args.profile)}; Ctrl-C stops them all",
            flush=True,
        )
        while not (dead := group.exited()):
            time.sleep(0.2)
        for proc in dead:
            print(f"sftb-up: {group.exit_report(proc)}\nstopping the others", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("sftb-up: stopping them all", file=sys.stderr)
        return 0
    finally:
        for signum in (signal.SIGINT, signal.SIGTERM):  # a second Ctrl-C: stop them all still
            signal.signal(signum, signal.SIG_IGN)
        group.stop_all()


if __name__ == "__main__":
    sys.exit(main())
