"""Helpers shared by the project's ROS nodes and tools (message <-> dict, process defaults).

Importing this module does not import rclpy; functions that need it import it lazily.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import importlib
import os
import signal
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sftb_sim.contracts import (
    DEFAULT_NAMESPACE,
    LATCHED_DEPTH,
    REALTIME_WRITER_DEPTH,
    SAMPLE_DEPTH,
    qualified_name,
)

#: The project's Fast DDS profiles: user data over UDPv4 on 127.0.0.1 (never shared
#: memory), reliable writers heartbeat every 100 ms (see the file).
FASTDDS_PROFILES = Path(__file__).with_name("fastdds_profiles.xml")

#: Where Fast DDS keeps its shared-memory segments (Linux).
SHM_DIR = Path("/dev/shm")

#: A Fast DDS lock file younger than this may belong to a process that has created it and
#: not yet locked it (the two are separate calls) [s].
SHM_LOCK_GRACE_S = 5.0


def apply_network_defaults(environ: dict[str, str] | None = None) -> None:
    """Keep DDS discovery on the loopback and load the project's Fast DDS profiles, unless
    the user configured otherwise.

    Every process of the project calls this before ``rclpy.init`` (DESIGN.md, Network): it
    sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, ``RMW_IMPLEMENTATION=rmw_fastrtps_cpp``
    and ``FASTRTPS_DEFAULT_PROFILES_FILE`` = :data:`FASTDDS_PROFILES` where they are unset.

    Parameters
    ----------
    environ
        Environment to update; ``os.environ`` by default.
    """
    env = os.environ if environ is None else environ
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILES))
    if environ is None:
        remove_stale_shm_segments()


def remove_stale_shm_segments(directory: Path = SHM_DIR) -> list[str]:
    """Remove the Fast DDS shared-memory files of processes that no longer exist.

    Fast DDS (2.14) still creates a segment per participant (``fastrtps_<id>``, about
    0.5 MB) even though the project's profile sends nothing through it, and other
    processes may use shared-memory ports (``fastrtps_port<N>``). Each has a lock file
    ``<name>_el`` that its live owners hold with ``flock``; a SIGKILLed process leaves all
    of them behind (hundreds after ~100 kills). A file set whose lock this call can take,
    and that is older than :data:`SHM_LOCK_GRACE_S`, has no live owner: it is removed (the
    segment, the lock file, and a port's ``sem.<name>_mutex``). Called at start-up by every
    process of the project (:func:`apply_network_defaults`).

    Parameters
    ----------
    directory
        The shared-memory directory (:data:`SHM_DIR`).

    Returns
    -------
    list of str
        The names of the segments removed (empty where there is no such directory).
    """
    import fcntl
    import time

    removed: list[str] = []
    try:
        locks = sorted(directory.glob("fastrtps_*_el"))
    except OSError:
        return removed
    now = time.time()
    for lock in locks:
        name = lock.name[: -len("_el")]
        try:
            if now - lock.stat().st_mtime < SHM_LOCK_GRACE_S:
                continue
            fd = os.open(lock, os.O_RDONLY)
        except OSError:  # gone meanwhile, or not ours to open
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # held: a live process owns it
            os.close(fd)
            continue
        try:  # removed while locked, so no process can take it over meanwhile
            for path in (directory / name, directory / f"sem.{name}_mutex", lock):
                with contextlib.suppress(FileNotFoundError, PermissionError):
                    path.unlink()
            removed.append(name)
        finally:
            os.close(fd)
    return removed


def message_to_dict(msg: Any) -> Any:
    """Convert a ROS message (nested messages and arrays included) to plain Python data.

    Parameters
    ----------
    msg
        A generated ROS message instance (or a value inside one).

    Returns
    -------
    dict, list or scalar
        JSON-serialisable data; field order follows the message definition.
    """
    if hasattr(msg, "get_fields_and_field_types"):
        return {
            name: message_to_dict(getattr(msg, name)) for name in msg.get_fields_and_field_types()
        }
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, (list, tuple)) or type(msg).__name__ == "array":
        return [message_to_dict(v) for v in msg]
    if isinstance(msg, (bytes, bytearray)):
        return list(msg)
    return msg


def dict_to_message(data: Mapping[str, Any], msg: Any) -> Any:
    """Fill ``msg`` in place from plain data produced by :func:`message_to_dict`.

    Parameters
    ----------
    data
        Field name -> value; nested messages as nested mappings, sequences of messages as
        lists of mappings.
    msg
        The message instance to fill.

    Returns
    -------
    Any
        ``msg`` itself.

    Raises
    ------
    KeyError
        If ``data`` names a field the message does not have.
    """
    fields = msg.get_fields_and_field_types()
    for name, value in data.items():
        if name not in fields:
            raise KeyError(f"{type(msg).__name__} has no field {name!r}")
        current = getattr(msg, name)
        if hasattr(current, "get_fields_and_field_types"):
            dict_to_message(value, current)
        elif fields[name].startswith("sequence<") and "/" in fields[name]:
            element = _message_class(fields[name][len("sequence<") :].split(",")[0].rstrip(">"))
            setattr(msg, name, [dict_to_message(item, element()) for item in value])
        else:
            setattr(msg, name, value)
    return msg


def _message_class(type_name: str) -> Any:
    """The message class of a field type ``pkg/Name`` (as in ``get_fields_and_field_types``)."""
    package, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


def stop_on_signals() -> threading.Event:
    """Make SIGINT and SIGTERM set the returned event, and nothing else.

    For a node whose rclpy context is initialised with ``SignalHandlerOptions.NO``: rclpy's
    own handler shuts the context down at once, so a callback running at that moment fails
    in its publish ("publisher's context is invalid", logged as FATAL), and a raised
    KeyboardInterrupt lands inside whatever callback runs. :func:`spin` with this event
    returns between callbacks (within its 0.2-s timeout) and the caller shuts down.
    """
    stop = threading.Event()

    def request_stop(signum: int, frame: Any) -> None:
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, request_stop)
    stacks_on_sigusr1()
    return stop


def stacks_on_sigusr1() -> None:
    """SIGUSR1 prints every thread's stack to stderr and the process runs on: what a hung
    node is doing (the tests send it to the processes of a test that failed)."""
    faulthandler.register(signal.SIGUSR1, all_threads=True)


def spin(node: Any, stop: threading.Event | None = None) -> None:
    """Spin ``node`` until ``stop`` is set or its context shuts down (``rclpy.shutdown``, or
    rclpy's signal handler when ``stop`` is None).

    Parameters
    ----------
    node
        The rclpy node to serve.
    stop
        Set to return (e.g. :func:`stop_on_signals`); checked between callbacks.
    """
    import rclpy

    executor = make_executor(node.context)
    executor.add_node(node)
    while rclpy.ok(context=node.context) and not (stop is not None and stop.is_set()):
        executor.spin_once(timeout_sec=0.2)


def make_executor(context: Any) -> Any:
    """The executor the project's nodes use.

    rclpy's EventsExecutor roughly doubles the lockstep rate over the
    SingleThreadedExecutor; it is only ever spun with a timeout (without one it spins
    forever and ignores signals). ``SFTB_EXECUTOR=single`` selects the
    SingleThreadedExecutor instead.

    Parameters
    ----------
    context
        The rclpy context the executor serves.
    """
    if os.environ.get("SFTB_EXECUTOR", "events") == "single":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    from rclpy.experimental import EventsExecutor

    return EventsExecutor(context=context)


#: Longest time between two looks of a node's watchdog at its input [s].
WATCHDOG_CHECK_S = 0.01


def watchdog_check_period(watchdog_s: float) -> float:
    """Period of a watchdog's check timer [s]: half the timeout, at most 10 ms.

    A watchdog that trips once ``watchdog_s`` has passed without input then commands the
    safe value at most ``watchdog_s + watchdog_check_period(watchdog_s)`` after the last
    input (plus the time its callback waits for the CPU). Checking at 10 ms costs a
    hundred cheap callbacks a second.

    Parameters
    ----------
    watchdog_s
        The watchdog's timeout [s], > 0.
    """
    return min(watchdog_s / 2.0, WATCHDOG_CHECK_S)


def sample_qos(depth: int = SAMPLE_DEPTH) -> Any:
    """QoS of the loop's sample streams: reliable, volatile, depth
    :data:`~sftb_sim.contracts.SAMPLE_DEPTH`.

    Parameters
    ----------
    depth
        History depth [messages]; publishers take :func:`sample_writer_qos`.
    """
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def latched_qos() -> Any:
    """QoS of a latched topic (a model, gains, a design): reliable, transient-local, depth 1,
    so a reader that joins later gets the value in force."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        depth=LATCHED_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


def sample_writer_qos(realtime: bool) -> Any:
    """QoS of a node's sample-stream publishers: :func:`sample_qos`, with the writer history
    :data:`~sftb_sim.contracts.REALTIME_WRITER_DEPTH` in real time and
    :data:`~sftb_sim.contracts.SAMPLE_DEPTH` in lockstep.

    Parameters
    ----------
    realtime
        True when the node runs in real time (a bridge always does).
    """
    return sample_qos(REALTIME_WRITER_DEPTH if realtime else SAMPLE_DEPTH)


#: How long a node that must be alone on a topic watches discovery before it starts [s]
#: (measured on the loaded 2-core lab machine: a running bridge's publisher appeared to a
#: new participant after 1.5 to 2.5 s, twice that as margin; its node's name can come later
#: than the endpoint).
PUBLISHER_DISCOVERY_S = 5.0
#: Unnamed publisher (node name not yet discovered): wait this much longer for its name [s].
NODE_NAME_DISCOVERY_S = 2.0
#: What :func:`publisher_nodes` lists for an endpoint whose node discovery has not named yet.
UNKNOWN_NODE = "(a node not yet named)"
_RMW_UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"
_FASTDDS_VENDOR = bytes((0x01, 0x0F))


def publisher_nodes(node: Any, topic: str) -> list[str]:
    """Fully qualified names of the nodes publishing ``topic``, one per publisher, sorted.

    The graph's word, the only attribution these wheels give (no DDS security, and the
    EventsExecutor gives no sender per message): an endpoint whose node the graph does not
    name yet is listed as :data:`UNKNOWN_NODE`.

    Parameters
    ----------
    node
        The rclpy node whose graph cache is asked.
    topic
        Topic name, relative to the node's namespace or absolute.
    """
    return sorted(name for name, _ in _publishers(node, topic))


def _publishers(node: Any, topic: str) -> list[tuple[str, bytes]]:
    """``(node name, endpoint GUID)`` per publisher of ``topic`` (name as in
    :func:`publisher_nodes`)."""
    return [
        (
            UNKNOWN_NODE
            if _RMW_UNKNOWN_NODE in i.node_name + i.node_namespace
            else qualified_name(i.node_namespace, i.node_name),
            bytes(i.endpoint_gid),
        )
        for i in node.get_publishers_info_by_topic(node.resolve_topic_name(topic))
    ]


def publisher_processes(node: Any, topic: str) -> dict[str, set[int | None]]:
    """Node name -> the processes of its publishers of ``topic``, from their endpoint GUIDs.

    A Fast DDS GUID (vendor 01.0f) carries its host's id in bytes 2-3 and the low 16 bits of
    its process id in bytes 4-5 (little-endian; Fast DDS 2.x, ``GuidUtils``). A publisher on
    this host gives those 16 bits; one of another vendor or host gives None (unknown). This
    process's own publishers are left out. ``node`` and ``topic`` as for
    :func:`publisher_nodes`.
    """
    publishers = _publishers(node, topic)
    mine = os.getpid() & 0xFFFF
    ours = {g for _, g in publishers if g[:2] == _FASTDDS_VENDOR and _pid16(g) == mine}
    hosts = {g[2:4] for g in ours}
    found: dict[str, set[int | None]] = {}
    for name, gid in publishers:
        if name != UNKNOWN_NODE and gid not in ours:
            same_host = gid[:2] == _FASTDDS_VENDOR and gid[2:4] in hosts
            found.setdefault(name, set()).add(_pid16(gid) if same_host else None)
    return found


def _pid16(gid: bytes) -> int:
    """The low 16 bits of the process id in a Fast DDS GUID (bytes 4-5, little-endian)."""
    return int.from_bytes(gid[4:6], "little")


def process_start_ticks(pid16: int, proc: Path = Path("/proc")) -> int | None:
    """When the live process (not a zombie) of this host whose pid has the low 16 bits
    ``pid16`` started [clock ticks since boot]; the earliest of several, None for none.

    Parameters
    ----------
    pid16
        Low 16 bits of a process id, as :func:`publisher_processes` gives them.
    proc
        The proc file system.
    """
    starts = []
    for entry in proc.iterdir():
        if entry.name.isdigit() and int(entry.name) & 0xFFFF == pid16:
            try:  # fields after "(comm)": state is the 1st, starttime the 20th
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:  # ended meanwhile
                continue
            if fields[0] not in ("Z", "X"):
                starts.append(int(fields[19]))
    return min(starts, default=None)


def publisher_problem(
    publishers: dict[str, list[str]], expected: dict[str, str | None], *, strict: bool = True
) -> str:
    """What is wrong with the publishers of a loop's topics ("" when nothing).

    Parameters
    ----------
    publishers : dict
        Topic -> full names of the nodes publishing it (one entry per publisher).
    expected : dict
        Topic -> the node that must be its only publisher (None: any one node).
    strict : bool
        Also refuse a sole publisher that is not the expected node (False: only a second
        publisher is a problem, e.g. while a node's name is not yet known to the graph).

    Returns
    -------
    str
        E.g. ``"second publisher on /sftb/command: /rogue/node (besides /sftb/controller)"``,
        one clause per topic, joined by ``"; "``.
    """
    problems = []
    for topic, names in publishers.items():
        want = expected.get(topic)
        if want in names:
            # The expected node listed more than once is its killed predecessor, which DDS
            # lists for ~20 s after a restart (the twin and controller refuse to start next to
            # a live namesake), not a second loop.
            names = [want, *(n for n in names if n != want)]
        if len(names) > 1:
            keep = want if want in names else names[0]
            others = list(names)
            others.remove(keep)  # one occurrence: a second node may share its name
            problems.append(
                f"second publisher on {topic}: {', '.join(others)} (besides {keep}); one "
                "loop per namespace"
            )
        elif strict and names and want is not None and names[0] != want:
            problems.append(f"foreign publisher on {topic}: {names[0]} (expected {want})")
    return "; ".join(problems)


def other_publishers(
    node: Any, topic: str, discovery_s: float = PUBLISHER_DISCOVERY_S, own: int = 1
) -> list[str]:
    """Other publishers of ``topic`` than ``node``'s own, watched for ``discovery_s`` [s].

    Returns as soon as one is seen with its node's name (an endpoint can be discovered
    before its node's name: then up to :data:`NODE_NAME_DISCOVERY_S` more for the name);
    the graph cache fills from DDS discovery in the background, so the node need not be
    spun. A second node of the same name counts.

    Parameters
    ----------
    node
        The rclpy node.
    topic
        Topic name, relative to the node's namespace or absolute.
    discovery_s
        Longest time to watch [s].
    own
        Publishers of ``topic`` that ``node`` itself has created [count].

    Returns
    -------
    list of str
        Absolute names of the nodes of the other publishers (sorted), empty when none.
    """
    import time

    me = qualified_name(node.get_namespace(), node.get_name())
    deadline = time.monotonic() + discovery_s
    named_by = None
    while True:
        names = publisher_nodes(node, topic)
        for _ in range(own):
            if me in names:
                names.remove(me)
        now = time.monotonic()
        if names and named_by is None:
            named_by = now + NODE_NAME_DISCOVERY_S
        unnamed = UNKNOWN_NODE in names
        if (names and (not unnamed or now >= named_by)) or (not names and now >= deadline):
            return sorted(set(names))
        time.sleep(0.05)


def parameter_type_reason(exc: Exception) -> str:
    """One-line reason for rclpy's ``InvalidParameterTypeException``, naming the parameter.

    Parameters
    ----------
    exc
        The exception (its text is rclpy's "Trying to set parameter 'NAME' to 'VALUE' of
        type 'GOT', expecting type 'WANT': NAME").

    Returns
    -------
    str
        ``"NAME: must be of type WANT (got GOT 'VALUE')"``, or rclpy's text if it differs.
    """
    import re

    found = re.match(
        r"Trying to set parameter '(.*)' to '(.*)' of type '(\w+)', "
        r"expecting type '(?:Type\.)?(\w+)'",
        str(exc),
    )
    if found is None:
        return str(exc)
    name, value, got, want = found.groups()
    return f"{name}: must be of type {want} (got {got} {value!r})"


@dataclass(frozen=True)
class NodeParameter:
    """One ROS parameter of a node, as its table declares it and ``--help`` prints it."""

    name: str
    default: Any
    doc: str
    """Meaning, with the unit in brackets (``[s]``) or the choices (``a|b``)."""
    read_only: bool = True
    """Fixed at start (the node refuses a change while it runs)."""

    def shown_default(self) -> str:
        """The default as ``--help`` shows it (``''`` for the empty string)."""
        value = self.default
        if isinstance(value, float):
            return f"{value:g}"
        return repr(value) if value == "" else str(value)


def parameters_help(table: Sequence[NodeParameter]) -> str:
    """The ``--help`` text of a node's parameters: one line per parameter with its
    default, meaning and unit, and whether it is fixed at start."""
    import textwrap

    lines = ["parameters (--ros-args -p NAME:=VALUE, or --params-file FILE):"]
    for spec in table:
        fixed = "; read-only" if spec.read_only else "; settable while running"
        line = f"{spec.name} (default {spec.shown_default()}{fixed}): {spec.doc}"
        lines.append(
            textwrap.fill(
                line, 88, initial_indent="  ", subsequent_indent="      ", break_on_hyphens=False
            )
        )
    return "\n".join(lines)


def node_parser(
    prog: str, description: str, table: Sequence[NodeParameter], name: str
) -> argparse.ArgumentParser:
    """The command line of a node: ``description`` (wrapped), then its parameters with
    defaults, units and read-only flags (:func:`parameters_help`), ``--namespace`` (default
    ``/sftb``) and ``--name`` (default ``name``)."""
    import textwrap

    parser = argparse.ArgumentParser(
        prog=prog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.fill(description, 88) + "\n\n" + parameters_help(table),
    )
    parser.add_argument(
        "--namespace",
        default=DEFAULT_NAMESPACE,
        help=f"node namespace (default {DEFAULT_NAMESPACE})",
    )
    parser.add_argument("--name", default=name, help=f"node name (default {name})")
    return parser


def declare_parameters(
    node: Any, table: Sequence[NodeParameter], dynamic_typing: bool = False
) -> dict[str, Any]:
    """Declare every parameter of ``table`` on ``node`` with its description (meaning and
    unit) and read-only flag; their values (a launch override, else the default).

    Parameters
    ----------
    node
        The rclpy node.
    table
        The node's parameters.
    dynamic_typing
        Accept any type from the command line (the node converts and checks them itself).
    """
    from rcl_interfaces.msg import ParameterDescriptor

    return {
        spec.name: node.declare_parameter(
            spec.name,
            spec.default,
            ParameterDescriptor(
                description=spec.doc, read_only=spec.read_only, dynamic_typing=dynamic_typing
            ),
        ).value
        for spec in table
    }


class UnknownParameterError(ValueError):
    """A node was given (by ``-p`` or a params file) a parameter it does not have."""


def reject_unknown_parameters(node: Any) -> None:
    """Refuse parameter overrides the node did not declare (rclpy ignores them silently).

    Call it once the node has declared all its parameters: a typo such as ``-p kpp:=1e-6``
    or a stray name in a params file would otherwise leave the default in force unnoticed.

    Parameters
    ----------
    node
        The rclpy node, after its parameter declarations.

    Raises
    ------
    UnknownParameterError
        Naming each unknown parameter, with the closest declared name when there is one.
    """
    import difflib

    declared = set(node._parameters)  # rclpy has no public accessor for either mapping
    unknown = sorted(set(node._parameter_overrides) - declared)
    if not unknown:
        return
    reasons = []
    for name in unknown:
        close = difflib.get_close_matches(name, declared, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        reasons.append(f"{name}: no such parameter of {node.get_fully_qualified_name()}{hint}")
    raise UnknownParameterError(
        "; ".join(reasons) + ". --help lists the parameters; a params file shared by several "
        "nodes must put each node's parameters under its own name, not /**"
    )


def set_realtime_priority(priority: int) -> None:
    """Put this process under SCHED_FIFO at ``priority`` (Linux real-time scheduling).

    Call it before ``rclpy.init``: the DDS threads created afterwards inherit the policy, so
    the whole sample path (receive thread, executor, publish) preempts ordinary processes.

    Parameters
    ----------
    priority
        SCHED_FIFO priority, 1 (lowest) to 99.

    Raises
    ------
    ValueError
        If ``priority`` is outside 1..99.
    PermissionError
        If the process may not use real-time scheduling (the message says how to allow it).
    """
    if not 1 <= priority <= 99:
        raise ValueError(f"SCHED_FIFO priority must be in 1..99 (got {priority})")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise PermissionError(
            "real-time scheduling not permitted: run as root, grant CAP_SYS_NICE "
            "(setcap cap_sys_nice+ep on the Python binary) or set an rtprio limit in "
            "/etc/security/limits.conf"
        ) from None


def add_rt_priority_argument(parser: Any) -> None:
    """Add ``--rt-priority N`` to a node's ``argparse`` parser (see :func:`apply_rt_priority`)."""
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run under the real-time scheduler, SCHED_FIFO priority N (1-99; needs root or "
        "CAP_SYS_NICE); 0 (default) = normal scheduling",
    )


def add_renamed_option(parser: Any, old: str, new: str, flag: bool = False) -> None:
    """Make ``old`` (a retired option name) an error that names ``new`` (exit 2).

    One name has one meaning in every tool (README "Entry points"): an option renamed for
    that keeps its old spelling only as this error, hidden from ``--help``.

    Parameters
    ----------
    parser
        The ``argparse`` parser (or sub-parser).
    old, new
        The retired and the current option name.
    flag
        Whether the option takes no value.
    """
    import argparse

    class _Renamed(argparse.Action):
        def __call__(self, parser, namespace, values, option_string=None):
            parser.error(f"{old} is now {new}")

    parser.add_argument(old, action=_Renamed, nargs=0 if flag else None, help=argparse.SUPPRESS)


def add_server_option(parser: Any, option: str, default: str, server: str) -> None:
    """Add a client's ``option`` naming the running ``server`` node it talks to.

    The option was ``--node`` in every client before; that spelling is now an error naming
    ``option`` (:func:`add_renamed_option`).

    Parameters
    ----------
    parser
        The client's ``argparse`` parser.
    option
        The option, e.g. ``"--controller"``.
    default
        The node's fully qualified default name, e.g. ``"/sftb/controller"``.
    server
        The executable of the node, for the help text, e.g. ``"sftb-controller"``.
    """
    parser.add_argument(
        option, default=default, metavar="NODE", help=f"the {server} node (default {default})"
    )
    add_renamed_option(parser, "--node", option)


def apply_rt_priority(prog: str, priority: int) -> None:
    """:func:`set_realtime_priority` for a node's ``--rt-priority`` (0: leave it alone).

    Raises
    ------
    SystemExit
        With ``prog``, the option and the reason, when the priority cannot be set.
    """
    if priority:
        try:
            set_realtime_priority(priority)
        except (ValueError, PermissionError) as exc:
            raise SystemExit(f"{prog}: --rt-priority {priority}: {exc}") from None


def freeze_startup_heap() -> None:
    """Take every object that exists now out of the garbage collector's scans (``gc.freeze``).

    Call it once a loop node is built: the modules, the model and the node's objects live as
    long as the process, and a full collection walking them stalled the 1 kHz twin for
    35-57 ms about once a minute (measured here); afterwards a collection sees only what the
    loop allocated since.
    """
    import gc

    gc.freeze()


def run_node(prog: str, parser: Any, factory: Any, argv: list[str] | None = None) -> int:
    """Entry point body shared by the nodes: parse, init rclpy, build, spin, shut down.

    Parameters
    ----------
    prog
        Program name given to rclpy.
    parser
        The node's ``argparse`` parser (``--namespace``, ``--name``); unknown arguments
        (``--ros-args ...``) go to rclpy.
    factory
        ``factory(name, namespace)`` builds the node object; its ``.node`` is spun.
    argv
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code 0 after Ctrl-C, SIGTERM or shutdown.

    Raises
    ------
    SystemExit
        With the reason, when the node refuses its parameters (a parameter of the wrong
        type, e.g. ``-p period:=1`` for a DOUBLE, or one it does not have, included).
    """
    import sys

    add_rt_priority_argument(parser)
    args, ros_args = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    apply_rt_priority(prog, args.rt_priority)
    apply_network_defaults()
    import rclpy
    from rclpy.exceptions import InvalidParameterTypeException
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=[prog, *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    stop = stop_on_signals()
    try:
        node = factory(args.name, args.namespace).node
        freeze_startup_heap()
        spin(node, stop)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except InvalidParameterTypeException as exc:
        raise SystemExit(f"{prog}: {parameter_type_reason(exc)}") from None
    except UnknownParameterError as exc:
        raise SystemExit(f"{prog}: {exc}") from None
    finally:
        rclpy.try_shutdown()
    return 0
