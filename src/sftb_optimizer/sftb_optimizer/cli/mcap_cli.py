"""``sftb-mcap``: the project's MCAP tools (DESIGN.md, Recording).

- ``sftb-mcap summary FILE``: topics, types, message counts, log-time range and the metadata
  records (the trial's configuration and results);
- ``sftb-mcap recover IN OUT``: rebuild a recording cut short by a crash (all intact chunks;
  at most the last chunk, < 0.1 s of log time, is lost);
- ``sftb-mcap record --namespace /sftb --out FILE [--duration S] [--time-base stamp|wall]``:
  record every topic under the namespace and ``/clock`` until the duration is over or
  SIGINT/SIGTERM arrives (the project's stand-in for ``ros2 bag record``);
- ``sftb-mcap play FILE [--rate X] [--topics ...] [--loop]``: publish it back with its
  ``/clock`` (``ros2 bag play --clock``), :mod:`sftb_optimizer.recording.mcap_play`;
- ``sftb-mcap export FILE --format csv|parquet [--topics ...] [--out DIR]``: one table per
  topic, :mod:`sftb_optimizer.recording.mcap_export`.

Bad input exits with code 2 and a one-line reason on stderr.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import NoReturn

from sftb_optimizer.recording.mcap_format import ROSBAG2_METADATA, McapFormatError
from sftb_optimizer.recording.mcap_read import RecordingSummary, summarize
from sftb_optimizer.recording.mcap_recover import recover
from sftb_sim.contracts import DEFAULT_NAMESPACE
from sftb_sim.rosutil import add_renamed_option

RECORDING_METADATA = "sftb_recording"
"""Metadata record of ``sftb-mcap record``: what was recorded, when, counts and losses."""


class UsageError(Exception):
    """Bad command-line input; the message is the one-line reason."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-mcap``."""
    parser = _Parser(prog="sftb-mcap", description="MCAP tools of the SFTB twin.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    summary = sub.add_parser("summary", help="print topics, counts, time range, metadata")
    summary.add_argument("file", type=Path, help="a complete MCAP file")
    rec = sub.add_parser(
        "recover",
        help="rebuild a file cut short by a crash",
        description="Copy every intact record of IN (schemas, channels, the messages of each "
        "chunk whose CRC checks, metadata) into a new, complete file OUT.",
    )
    rec.add_argument("input", type=Path, metavar="IN")
    rec.add_argument("output", type=Path, metavar="OUT")
    record = sub.add_parser(
        "record",
        help="record a namespace's topics and /clock",
        description="Record every topic under NAMESPACE (hidden topics excluded) and /clock, "
        "raw CDR, log time = the sample stamp.",
    )
    record.add_argument(
        "--namespace", default=DEFAULT_NAMESPACE, help=f"namespace (default {DEFAULT_NAMESPACE})"
    )
    record.add_argument("--out", type=Path, required=True, metavar="FILE", help="MCAP file")
    record.add_argument(
        "--duration", type=float, metavar="S", help="stop after S seconds of wall time"
    )
    record.add_argument(
        "--time-base",
        choices=("stamp", "wall"),
        default="stamp",
        help="log time: the samples' stamps (lockstep, the default) or the receive time "
        "(a rig, real time)",
    )
    play = sub.add_parser(
        "play",
        help="publish a recording back with its /clock",
        description="Publish every message of FILE on its topic (raw CDR, recorded QoS) in "
        "log-time order, paced by log time / RATE, with /clock at each message's log time "
        "(as ros2 bag play --clock).",
    )
    play.add_argument("file", type=Path, help="a complete MCAP file")
    play.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    play.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    play.add_argument("--repeat", action="store_true", help="start over at the end")
    add_renamed_option(play, "--loop", "--repeat", flag=True)  # --loop: the loop model
    play.add_argument(
        "--wait-subscribers",
        type=float,
        default=0.0,
        metavar="S",
        help="wait up to S seconds for a subscriber on every topic first (default 0: do not wait)",
    )
    export = sub.add_parser(
        "export",
        help="one CSV/Parquet table per topic",
        description="Write one table per topic: a row per message, a column per field "
        "(nested fields with dots, array elements indexed), units in the header.",
    )
    export.add_argument("file", type=Path, help="a complete MCAP file")
    export.add_argument(
        "--format", choices=("csv", "parquet"), default="csv", help="table format (default csv)"
    )
    export.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    export.add_argument("--out", type=Path, metavar="DIR", help="folder (default: the file's)")
    return parser


def _seconds(ns: int) -> str:
    return f"{ns / 1e9:.9f}"


def format_summary(s: RecordingSummary) -> str:
    """Text of ``sftb-mcap summary``.

    Parameters
    ----------
    s
        What :func:`~sftb_optimizer.recording.mcap_read.summarize` read.

    Returns
    -------
    str
        Several lines, no trailing newline.
    """
    size = s.path.stat().st_size
    lines = [
        f"file: {s.path} ({size} bytes, profile {s.profile}, written by {s.library})",
        f"messages: {s.message_count} in {s.chunk_count} chunks",
    ]
    if s.message_count:
        lines.append(
            f"log time: {s.start_ns} .. {s.end_ns} ns (span {s.end_ns - s.start_ns} ns = "
            f"{_seconds(s.end_ns - s.start_ns)} s, one time base: see the recording's "
            "metadata)"
        )
    width = max((len(t.topic) for t in s.topics), default=5)
    type_width = max((len(t.type_name) for t in s.topics), default=4)
    lines.append(
        f"topics: {len(s.topics)} (topic, type, messages, samples, log time range [ns]; "
        "samples: distinct stamps of a stamped type)"
    )
    for t in s.topics:
        span = "" if t.first_ns is None else f"  {t.first_ns} .. {t.last_ns}"
        lines.append(
            f"  {t.topic:<{width}}  {t.type_name:<{type_width}}  {t.count:>9}  {t.samples:>9}{span}"
        )
    for name, values in s.metadata.items():
        if name == ROSBAG2_METADATA and set(values) == {"serialized_metadata"}:
            text = values["serialized_metadata"]
            version = text.split("\n", 1)[0].removeprefix("version: ")
            lines.append(f"metadata {name}: rosbag2 bag metadata, version {version}")
            continue
        lines.append(f"metadata {name}:")
        lines.extend(f"  {key} = {value}" for key, value in values.items())
    return "\n".join(lines)


def _ros_node(name: str):
    """rclpy started with the project's network defaults and a node ``name``; SIGINT and
    SIGTERM append to the returned list (the command stops when it is not empty)."""
    from sftb_sim.rosutil import apply_network_defaults

    apply_network_defaults()
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: stop.append(signum))
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    return rclpy.create_node(name), stop


def _record(args: argparse.Namespace) -> int:
    if not args.namespace.startswith("/"):
        raise UsageError(f"--namespace {args.namespace!r}: must start with '/'")
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration {args.duration:g}: must be > 0")
    if not args.out.parent.is_dir():
        raise UsageError(f"--out {args.out}: folder {args.out.parent} does not exist")

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from sftb_optimizer.recording.mcap_io import McapWriter
    from sftb_optimizer.recording.recorder import Recorder

    node, stop = _ros_node("sftb_mcap_record")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        with McapWriter(args.out) as writer:
            writer.add_metadata(
                RECORDING_METADATA,
                {
                    "command": "sftb-mcap record",
                    "namespace": args.namespace,
                    "clock": "/clock",
                    "time_base": args.time_base,
                    "started_unix_ns": time.time_ns(),
                },
            )
            recorder = Recorder(
                node, writer, namespace=args.namespace, batch=1000, count_lost=True,
                time_base=args.time_base, message_info=True,
            )  # fmt: skip
            print(
                f"recording {args.namespace} and /clock to {Path(args.out).absolute()}", flush=True
            )
            end = None if args.duration is None else time.monotonic() + args.duration
            shown = 0
            while not stop and (end is None or time.monotonic() < end):
                executor.spin_once(timeout_sec=0.1)
                for stats in list(recorder.stats.values())[shown:]:
                    print(f"subscribed to {stats.topic} ({stats.type_name})", flush=True)
                shown = len(recorder.stats)
            recorder.close()
            writer.add_metadata(
                RECORDING_METADATA,
                {
                    "stopped_unix_ns": time.time_ns(),
                    "counts": recorder.counts,
                    "lost": {t: s.lost for t, s in recorder.stats.items()},
                    "recording": recorder.report(),
                },
            )
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    total = sum(recorder.counts.values())
    print(
        f"recorded {total} messages on {len(recorder.stats)} topics to {args.out} "
        f"({recorder.lost} lost)"
    )
    return 0


def _play(args: argparse.Namespace) -> int:
    if not args.rate > 0:
        raise UsageError(f"--rate {args.rate:g}: must be > 0")
    summarize(args.file)  # a complete, readable file before any ROS work

    import rclpy

    from sftb_optimizer.recording.mcap_play import play

    node, stop = _ros_node("sftb_mcap_play")
    try:
        sent = play(
            node, args.file, rate=args.rate, topics=args.topics, loop=args.repeat,
            stop=lambda: bool(stop), wait_subscribers_s=args.wait_subscribers,
            progress=lambda line: print(line, flush=True),
        )  # fmt: skip
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    print(f"published {sent} messages from {Path(args.file).absolute()}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-mcap``; exit 0 on success, 2 on bad input."""
    try:
        args = build_parser().parse_args(argv)
        if args.command == "summary":
            print(format_summary(summarize(args.file)))
        elif args.command == "recover":
            report = recover(args.input, args.output)
            state = "complete file" if report.complete else f"cut short ({report.reason})"
            last = report.last_log_time_ns
            ids = "ids kept" if report.ids_kept else "ids renumbered: the source's had gaps"
            print(
                f"recovered {report.messages} messages, {report.schemas} schemas and "
                f"{report.channels} channels ({ids}) from {report.chunks} intact chunks of "
                f"{args.input} ({state}; {report.discarded_bytes} bytes discarded) into "
                f"{Path(args.output).absolute()}; last log time "
                + ("-" if last is None else f"{last} ns")
            )
        elif args.command == "export":
            from sftb_optimizer.recording.mcap_export import export

            for target in export(args.file, args.format, args.topics, args.out):
                print(f"wrote {Path(target).absolute()}")
        elif args.command == "play":
            return _play(args)
        else:
            return _record(args)
    except (UsageError, McapFormatError, OSError) as exc:
        print(f"sftb-mcap: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
