"""What the command-line clients of a running ``sftb-optimizer`` share (``sftb-trial``,
``sftb-optimize``, ``sftb-disturbance``).

A one-line-error argument parser, the node and chirp options, the client's rclpy node
(loopback discovery unless configured otherwise, ``SIGINT`` left to the command), the wait
for the optimizer with a message that names what is missing, and JSON output of a result
message.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, NoReturn

from sftb_controller.chirp import CHIRP_KINDS, ChirpError, ChirpProfile, thesis_chirp
from sftb_optimizer.trials.checks import MAX_TRIAL_DURATION_S
from sftb_sim.contracts import DEFAULT_NAMESPACE, OPTIMIZER_NODE, qualified_name
from sftb_sim.rosutil import add_server_option, apply_network_defaults, message_to_dict

DEFAULT_NODE = qualified_name(DEFAULT_NAMESPACE, OPTIMIZER_NODE)
#: Longest wait for the optimizer's service or action to appear [s].
DISCOVERY_S = 10.0
#: After this long without the optimizer asked for, one found elsewhere on the graph ends
#: the wait (its name is the answer) [s]: discovery of a process on the loopback takes
#: about a second.
ELSEWHERE_S = 3.0
#: How to start what is missing, for the SFTB's chirp trials and co-design.
SFTB_HINT = (
    "start it with `sftb-optimizer` next to `sftb-twin` and `sftb-controller` "
    "(same ROS_DOMAIN_ID), or name another one with --optimizer"
)
#: Field of :class:`~sftb_controller.chirp.ChirpProfile` -> the option that sets it.
CHIRP_OPTIONS = {
    "kind": "--kind",
    "f0_hz": "--f0",
    "f1_hz": "--f1",
    "duration_s": "--duration",
    "amplitude_pa": "--amplitude",
    "offset_pa": "--offset",
    "noise_seed": "--seed",
    "custom_time_s": "--breakpoint",
    "custom_frequency_hz": "--breakpoint",
}


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, ``PROG: error: REASON``, exit code 2."""

    def error(self, message: str) -> NoReturn:
        """Print ``message`` on one line and exit with code 2."""
        self.exit(2, f"{self.prog}: error: {message}\n")


def number(minimum: float, *, strict: bool = False) -> Callable[[str], float]:
    """An ``argparse`` type: a finite number ``>= minimum`` (``> minimum`` when ``strict``).

    Parameters
    ----------
    minimum : float
        The lower bound.
    strict : bool
        Whether ``minimum`` itself is refused.

    Returns
    -------
    callable
        ``str -> float``, raising :class:`argparse.ArgumentTypeError` with the rule.
    """
    rule = f"{'>' if strict else '>='} {minimum:g}"

    def convert(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (math.isfinite(value) and (value > minimum if strict else value >= minimum)):
            raise argparse.ArgumentTypeError(f"must be finite and {rule} (got {text!r})")
        return value

    return convert


#: What a client keeps of its ``--timeout`` for the answer after the run (the recording
#: closed and checked, the result sent) [s]; the optimizer ends the run before.
ANSWER_MARGIN_S = 10.0


def add_client_options(parser: argparse.ArgumentParser, timeout_s: float) -> None:
    """Add ``--optimizer``, ``--timeout`` and ``--json`` (``--node`` an error naming
    ``--optimizer``).

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser.
    timeout_s : float
        Default of ``--timeout`` [s].
    """
    add_server_option(parser, "--optimizer", DEFAULT_NODE, "sftb-optimizer")
    parser.add_argument(
        "--timeout", type=number(0.0, strict=True), default=timeout_s, metavar="S",
        help=f"seconds to wait for the result (default {timeout_s:g}); at most "
        f"{DISCOVERY_S:g} s of it for the optimizer to appear",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")


def _breakpoint(text: str) -> tuple[float, float]:
    """``T_S:F_HZ`` -> ``(time [s], frequency [Hz])`` of a custom sweep's breakpoint."""
    time_s, _, freq_hz = text.partition(":")
    try:
        return float(time_s), float(freq_hz)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected T_S:F_HZ, e.g. 0.5:20 (got {text!r})") from None


def add_chirp_options(parser: argparse.ArgumentParser) -> None:
    """Add the chirp profile's options; their defaults are the thesis chirp.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser; :func:`chirp_profile` reads the options back.
    """
    base = thesis_chirp()
    group = parser.add_argument_group(
        "chirp (r(t) = offset + amplitude*sin(phase(t)); default: the thesis chirp, "
        f"{base.kind} {base.f0_hz:g} -> {base.f1_hz:g} Hz over {base.duration_s:g} s, amplitude "
        f"{base.amplitude_pa:g} Pa)"
    )
    group.add_argument(
        "--kind", choices=CHIRP_KINDS, default=base.kind,
        help="sweep: linear or log in frequency, or custom (piecewise linear, --breakpoint; "
        f"default {base.kind})",
    )  # fmt: skip
    floats = (
        ("--f0", "HZ", base.f0_hz, "start frequency [Hz]"),
        ("--f1", "HZ", base.f1_hz, "end frequency [Hz], > --f0"),
        ("--duration", "S", base.duration_s, "trial duration [s]"),
        ("--amplitude", "PA", base.amplitude_pa, "sine amplitude [Pa]"),
        ("--offset", "PA", base.offset_pa, "constant pressure offset [Pa]"),
    )
    for option, metavar, default, text in floats:
        group.add_argument(
            option,
            type=float,
            default=default,
            metavar=metavar,
            help=f"{text} (default {default:g})",
        )
    group.add_argument(
        "--seed", type=int, default=base.noise_seed, metavar="N",
        help=f"the twin's sensor-noise seed for the trial (default {base.noise_seed})",
    )  # fmt: skip
    group.add_argument(
        "--breakpoint", action="append", default=[], type=_breakpoint, metavar="T_S:F_HZ",
        help="--kind custom: instantaneous frequency F_HZ [Hz] at time T_S [s]; repeat, "
        "times increasing from 0 to --duration",
    )  # fmt: skip


def chirp_profile(parser: argparse.ArgumentParser, args: argparse.Namespace) -> ChirpProfile:
    """The validated profile of :func:`add_chirp_options`' options, no longer than the
    optimizer runs a trial (:data:`~sftb_optimizer.trials.checks.MAX_TRIAL_DURATION_S`).

    Parameters
    ----------
    parser : argparse.ArgumentParser
        Reports an invalid value (exit code 2, naming the option and the field).
    args : argparse.Namespace
        The parsed command line.

    Returns
    -------
    ChirpProfile
        The profile.
    """
    try:
        profile = ChirpProfile(
            kind=args.kind,
            f0_hz=args.f0,
            f1_hz=args.f1,
            duration_s=args.duration,
            amplitude_pa=args.amplitude,
            offset_pa=args.offset,
            noise_seed=args.seed,
            custom_time_s=tuple(t for t, _ in args.breakpoint),
            custom_frequency_hz=tuple(f for _, f in args.breakpoint),
        )
    except ChirpError as exc:
        field, _, rule = str(exc).partition(": ")
        parser.error(f"{CHIRP_OPTIONS.get(field, field)}: {field} {rule}")
    if profile.duration_s > MAX_TRIAL_DURATION_S:
        parser.error(f"--duration: at most {MAX_TRIAL_DURATION_S:g} s (got {args.duration:g})")
    return profile


def node_path(name: str) -> str:
    """``name`` as an absolute node name (``sftb/optimizer`` -> ``/sftb/optimizer``)."""
    return name if name.startswith("/") else "/" + name


@contextmanager
def client_node(prog: str) -> Iterator[Any]:
    """An rclpy node for the command ``prog``, shut down on exit.

    Discovery stays on the loopback unless configured otherwise
    (:func:`~sftb_sim.rosutil.apply_network_defaults`). rclpy installs no ``SIGINT``
    handler: Ctrl-C is Python's ``KeyboardInterrupt`` unless the command installs its own.

    Parameters
    ----------
    prog : str
        The command's name; the node is ``<prog>_cli`` with ``_`` for ``-``.

    Yields
    ------
    rclpy.node.Node
        The node.
    """
    apply_network_defaults()
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=[prog], signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f"{prog.replace('-', '_')}_cli")
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def wait_for_optimizer(
    prog: str,
    node: Any,
    wait: Callable[..., bool],
    node_name: str,
    timeout_s: float,
    hint: str = SFTB_HINT,
) -> bool:
    """Wait until the optimizer's service or action is there and knows our client.

    Then also waits until the optimizer has matched the node's clients
    (:func:`~sftb_optimizer.ros.live.wait_known_by`), so that its answer is not dropped. An
    optimizer found elsewhere on the graph ends the wait after :data:`ELSEWHERE_S`; the
    message names what the graph has (:func:`graph_hint`).

    Parameters
    ----------
    prog : str
        The command's name, for the message.
    node : rclpy.node.Node
        The node owning the client (created before this call).
    wait : callable
        ``wait_for_service`` of a service client or ``wait_for_server`` of an action client.
    node_name : str
        The optimizer node (absolute name), for the message and the probe.
    timeout_s : float
        The command's timeout [s]; the wait is at most :data:`DISCOVERY_S` of it.
    hint : str
        How to start what is missing.

    Returns
    -------
    bool
        True when it is there; otherwise the message is on stderr.
    """
    from sftb_optimizer.ros.live import wait_known_by
    from sftb_optimizer.trials.live_trial import LiveLoopError

    limit_s = min(DISCOVERY_S, timeout_s)
    started = time.monotonic()
    found = False
    while not found:
        waited = time.monotonic() - started
        found = wait(timeout_sec=min(0.5, max(limit_s - waited, 0.0)))
        waited = time.monotonic() - started
        if not found and (
            waited >= limit_s or (waited >= ELSEWHERE_S and elsewhere(node, node_name))
        ):
            break
    if found:
        try:
            wait_known_by(node, spin_until_raising(node), node_name, limit_s)
            return True
        except LiveLoopError as exc:
            print(f"{prog}: {node_name} does not answer: {exc}", file=sys.stderr)
            return False
    seen = graph_hint(node, node_name)
    print(
        f"{prog}: no sftb-optimizer at {node_name} (waited {min(waited, limit_s):.2g} s): "
        + (f"{seen}; else {hint}" if seen else hint),
        file=sys.stderr,
    )
    return False


def _graph_nodes(node: Any) -> list[str]:
    """Full names of the nodes on the graph (sorted)."""
    return sorted(qualified_name(ns, name) for name, ns in node.get_node_names_and_namespaces())


def elsewhere(node: Any, node_name: str) -> list[str]:
    """Optimizer nodes on the graph other than ``node_name`` (an ``sftb-optimizer`` is the
    node ``optimizer`` of its namespace unless renamed): where the user may have meant."""
    return [n for n in _graph_nodes(node) if n.endswith("/optimizer") and n != node_name]


def graph_hint(node: Any, node_name: str) -> str:
    """What the graph has instead of the optimizer ``node_name``, as advice ("" if nothing):
    optimizers elsewhere (use ``--optimizer``), or the controllers there are (a chain rig's
    channel controllers: its trial is ``sftb-disturbance``'s)."""
    if others := elsewhere(node, node_name):
        return f"the graph has {', '.join(others)}: use --optimizer {others[0]}"
    loops = [n.rsplit("/", 1)[0] or "/" for n in _graph_nodes(node) if n.endswith("/controller")]
    if not loops:
        return ""
    text = f"the graph has controllers in {', '.join(loops)} but no sftb-optimizer"
    if len(loops) > 1 and len({n.rsplit("/", 1)[0] for n in loops}) == 1:
        text += (
            " (one per channel of a chain rig: start sftb-optimizer in "
            f"{loops[0].rsplit('/', 1)[0] or '/'} and run sftb-disturbance)"
        )
    return text


def server_parameters(node: Any, node_name: str, names: list[str], timeout_s: float) -> dict:
    """Read parameters of the server node ``node_name`` (absolute) through its parameter
    service; a parameter it does not declare is missing from the answer.

    Raises
    ------
    sftb_optimizer.trials.live_trial.LiveLoopError
        When no answer arrives within ``timeout_s`` [s].
    """
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python

    from sftb_optimizer.ros.live import call_until_answered

    client = node.create_client(GetParameters, f"{node_name}/get_parameters")
    try:
        request = GetParameters.Request(names=names)
        answer = call_until_answered(spin_until_raising(node), client, request, timeout_s)
    finally:
        node.destroy_client(client)
    return {n: parameter_value_to_python(v) for n, v in zip(names, answer.values, strict=False)}


def spin_until_raising(node: Any) -> Callable[[Callable[[], bool], float, str], None]:
    """``spin_until(done, timeout_s, what)`` on ``node`` that raises ``LiveLoopError``."""
    from rclpy.executors import SingleThreadedExecutor

    from sftb_optimizer.trials.live_trial import LiveLoopError

    def spin_until(done: Callable[[], bool], timeout_s: float, what: str) -> None:
        executor = SingleThreadedExecutor(context=node.context)
        executor.add_node(node)
        try:
            deadline = time.monotonic() + timeout_s
            while not done():
                if time.monotonic() > deadline:
                    raise LiveLoopError(f"timed out after {timeout_s:g} s waiting for {what}")
                executor.spin_once(timeout_sec=0.05)
        finally:
            executor.remove_node(node)

    return spin_until


def json_ready(value: Any) -> Any:
    """Non-finite floats as None (strict JSON), in nested dicts and lists too."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list):
        return [json_ready(v) for v in value]
    return value


def print_json(msg: Any) -> None:
    """Print a ROS message as one line of strict JSON."""
    print(json.dumps(json_ready(message_to_dict(msg))))


#: A server that answers no probe for this long has stopped (killed, suspended) [s]. It
#: answers its parameter service from its own executor thread while it works; the slack is
#: for a loaded machine (the probe waits behind the GIL of a running co-design).
SERVER_SILENCE_S = 8.0
#: How often :class:`ServerWatch` probes [s].
PROBE_PERIOD_S = 1.0


class ServerWatch:
    """Notices within seconds that the server a command waits on is gone.

    Gone: the graph no longer lists the node (it exited), or it has answered none of the
    probes (a ``get_parameters`` of nothing, every :data:`PROBE_PERIOD_S`) for
    :data:`SERVER_SILENCE_S` (killed: DDS lists a killed process for ~20 s; or suspended).

    Parameters
    ----------
    node : rclpy.node.Node
        The command's node (spun by the caller; the probes' answers arrive through it).
    node_name : str
        The server node's absolute name.
    """

    def __init__(self, node: Any, node_name: str) -> None:
        from rcl_interfaces.srv import GetParameters

        self.node, self.node_name = node, node_name
        self._request = GetParameters.Request(names=[])
        self._client = node.create_client(GetParameters, f"{node_name}/get_parameters")
        self._pending: list[Any] = []
        self._last_answer = self._last_probe = self._listed_at = time.monotonic()

    def _listed(self) -> bool:
        ns, _, name = self.node_name.rpartition("/")
        return (name, ns or "/") in {
            (n, s or "/") for n, s in self.node.get_node_names_and_namespaces()
        }

    def gone(self) -> str:
        """Why the server is gone ("" while it is there); call it between spins."""
        now = time.monotonic()
        if any(f.done() for f in self._pending):
            self._last_answer = now
            for f in self._pending:
                if not f.done():
                    self._client.remove_pending_request(f)
            self._pending = []
        if self._listed():
            self._listed_at = now
        elif now - self._listed_at > PROBE_PERIOD_S:  # not a moment's gap in the graph
            return f"{self.node_name} left the graph (it exited)"
        if now - self._last_answer > SERVER_SILENCE_S:
            return (
                f"{self.node_name} has answered nothing for {SERVER_SILENCE_S:g} s (killed or "
                "suspended)"
            )
        if now - self._last_probe >= PROBE_PERIOD_S:
            self._last_probe = now
            self._pending.append(self._client.call_async(self._request))
        return ""


def await_answer(
    prog: str, node: Any, future: Any, node_name: str, deadline: float, timeout_s: float
) -> Any:
    """Spin ``node`` until ``future`` (a call to the server ``node_name``) is done.

    Ends early when the server is gone (:class:`ServerWatch`). Ctrl-C is left to the
    caller (the server finishes the run on its own).

    Parameters
    ----------
    prog : str
        The command's name, for the message.
    node : rclpy.node.Node
        The command's node (it owns the client of ``future``).
    future : rclpy.task.Future
        The pending call.
    node_name : str
        The server node's absolute name.
    deadline : float
        ``time.monotonic()`` to give up at [s].
    timeout_s : float
        The command's ``--timeout`` [s], for the message.

    Returns
    -------
    Any or None
        The answer; None when there is none (the reason is on stderr).
    """
    from rclpy.executors import SingleThreadedExecutor

    watch = ServerWatch(node, node_name)
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        while not future.done() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
            if not future.done() and (why := watch.gone()):
                print(f"{prog}: no result: {why}", file=sys.stderr)
                return None
    finally:
        executor.remove_node(node)
    if not future.done():
        print(f"{prog}: no result from {node_name} within {timeout_s:g} s", file=sys.stderr)
        return None
    return future.result()
