"""Real-time soak: twin + controller + recorder at 1 kHz for a long run (issue 6, Load).

Run from the repository root after ``ros_ws/bootstrap.sh``::

    . ros_ws/env.sh && python bench/bench_soak.py [--duration 600] [--period 0.001]

Starts the real ``sftb-twin`` and ``sftb-controller`` in real-time mode and
``sftb-mcap record`` on their namespace, lets them run for ``--duration`` seconds of wall
time while sampling each process's resident memory once a second, then stops them (SIGINT,
by PID) and reads the recording back. It reports:

- **deadline misses**: the controller's own count (a sample that reached it later than one
  period after its stamp), first vs last recorded ``controller_state``;
- **message loss**: samples (by stamp, away from the two ends of the run) whose
  ``load_cell``, ``command`` or ``controller_state`` is missing from the recording, and the
  losses DDS reported to the recorder;
- **twin late steps**: gaps of more than 1.5 periods between consecutive sample stamps (the
  twin's timer fired late and integrated over the longer interval);
- **latency**: sample stamp (taken by the twin) to the recorder's receipt of the
  controller's command for that sample, percentiles; this bounds the loop latency from
  above (it includes one extra delivery, to the recorder);
- **RSS growth** per process: last sample vs the baseline after warm-up (the sample at 10 %
  of the run, and not before 10 s in).

Goal over 10 minutes: no loss, <= 0.1 % misses, RSS growth < 5 %. The verdict line names
which goal failed. Exit code 0 when every goal is met, 1 otherwise. Every process runs in
its own ROS domain with loopback discovery.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from sftb_sim.supervise import ProcessGroup

#: Samples at each end of the run left out of the loss count [s], after the last of the
#: recorder's subscriptions started and before the first ended (SIGINT stops them in turn).
EDGE_S = 1.0


#: The loop's streams; the soak's clock starts once the recorder takes all of them.
LOOP_TOPICS = ("/sftb/load_cell", "/sftb/command", "/sftb/controller_state")


def wait_subscribed(recorder: subprocess.Popen, topics: tuple[str, ...], timeout_s: float) -> None:
    """Read ``sftb-mcap record``'s output until it has subscribed to every one of ``topics``.

    Discovery on the loopback can take a few seconds (a participant that misses the first
    announcements waits for the next one); the soak measures the loop from then on. A
    thread goes on draining the recorder's output afterwards.
    """
    lines: queue.Queue[str] = queue.Queue()

    def drain() -> None:
        for line in recorder.stdout:
            lines.put(line)

    threading.Thread(target=drain, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    missing = set(topics)
    while missing:
        try:
            line = lines.get(timeout=max(deadline - time.monotonic(), 0.0))
        except queue.Empty:
            raise SystemExit(
                f"bench_soak: the recorder did not subscribe to {sorted(missing)} in "
                f"{timeout_s:g} s" + ("" if recorder.poll() is None else " (it exited)")
            ) from None
        missing.discard(line.removeprefix("subscribed to ").split(" ")[0])


def rss_kib(pid: int) -> int:
    """Resident set size of process ``pid`` [KiB] (from ``/proc``; 0 once it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def analyse(path: Path, period_s: float) -> dict[str, float]:
    """Loss, misses, late steps and latency percentiles of a soak recording.

    Parameters
    ----------
    path
        The MCAP file ``sftb-mcap record`` wrote.
    period_s
        The loop's period [s].

    Returns
    -------
    dict
        ``samples``, ``lost`` (samples missing one of their three messages), ``missing``
        (per topic), ``lost_at_s`` (their times from the first sample [s]), ``misses``,
        ``late``, ``latency_p50/p99/p999/max_ms``, ``dds_lost``.
    """
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    from sftb_msgs.msg import ControllerState
    from sftb_optimizer.cli.mcap_cli import RECORDING_METADATA
    from sftb_optimizer.recording.mcap_format import leading_stamp_ns
    from sftb_optimizer.recording.mcap_read import read_metadata

    stamps: dict[str, list[int]] = {"load_cell": [], "command": [], "controller_state": []}
    received: dict[int, int] = {}
    first_state = last_state = None
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            name = channel.topic.rsplit("/", 1)[-1]
            if name not in stamps:
                continue
            stamp = leading_stamp_ns(message.data)
            stamps[name].append(stamp)
            if name == "command":
                received[stamp] = message.publish_time
            elif name == "controller_state":
                last_state = message.data
                first_state = first_state or message.data
    sets = {k: np.unique(np.asarray(v, dtype=np.int64)) for k, v in stamps.items()}
    # The recorder subscribes to each topic as it discovers it: count from the last start.
    lo = max(v[0] for v in sets.values()) + int(EDGE_S * 1e9)
    hi = min(v[-1] for v in sets.values()) - int(EDGE_S * 1e9)
    if hi <= lo:
        raise SystemExit(f"bench_soak: {path} holds less than {2 * EDGE_S:g} s of the loop")
    inner = {k: set(v[(v >= lo) & (v <= hi)].tolist()) for k, v in sets.items()}
    every = set.union(*inner.values())
    lost = len(every) - len(set.intersection(*inner.values()))
    missing = {k: len(every - v) for k, v in inner.items()}
    start = sets["load_cell"][0]
    lost_at_s = sorted((s - start) * 1e-9 for s in every - set.intersection(*inner.values()))
    gaps = np.diff(sets["load_cell"])
    latency_ms = np.array([received[s] - s for s in inner["command"]], dtype=float) * 1e-6
    first = deserialize_message(first_state, ControllerState)
    last = deserialize_message(last_state, ControllerState)
    dds_lost = read_metadata(path).get(RECORDING_METADATA, {}).get("lost", "{}")
    return {
        "samples": len(sets["load_cell"]),
        "span_s": float(sets["load_cell"][-1] - sets["load_cell"][0]) * 1e-9,
        "lost": lost,
        "missing": missing,
        "lost_at_s": lost_at_s,
        "dds_lost": sum(json.loads(dds_lost).values()),
        "misses": last.deadline_misses - first.deadline_misses,
        "state_samples": len(sets["controller_state"]),
        "late": int(np.count_nonzero(gaps > 1.5 * period_s * 1e9)),
        **{
            f"latency_{name}_ms": float(np.percentile(latency_ms, q))
            for name, q in (("p50", 50), ("p99", 99), ("p999", 99.9), ("max", 100))
        },
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0, help="soak length [s]")
    parser.add_argument("--period", type=float, default=1e-3, help="loop period [s]")
    parser.add_argument("--out", type=Path, help="keep the recording here (default: temp dir)")
    parser.add_argument(
        "--rt-priority", type=int, default=0, metavar="N",
        help="twin and controller under SCHED_FIFO priority N (0 = normal scheduling)",
    )  # fmt: skip
    args = parser.parse_args()
    if not args.duration > 2 * EDGE_S + 1:
        parser.error(f"--duration {args.duration:g}: must exceed {2 * EDGE_S + 1:g} s")
    if not 0 < args.period <= 0.1:
        parser.error(f"--period {args.period:g}: must be in (0, 0.1] s")

    env = dict(os.environ, ROS_DOMAIN_ID=str(100 + os.getpid() % 50))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.update(ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"])
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "soak.mcap"
        rt = [f"--rt-priority={args.rt_priority}", "--ros-args", "-p", "mode:=realtime"]
        rt += ["-p", f"period:={args.period}"]
        # Gains that pass the controller's margin floors at these periods (GM >= 6 dB, PM >= 45)
        gains = ["-p", "kp:=5e-8", "-p", "ki:=5e-7"] if args.period <= 2e-4 else [
            "-p", "kp:=1e-8", "-p", "ki:=5e-8"
        ]  # fmt: skip
        group, quiet = ProcessGroup(env), Path(os.devnull)
        procs = {
            "twin": group.start("sftb-twin", *rt, log=quiet),
            "controller": group.start("sftb-controller", *rt, *gains, log=quiet),
            "recorder": group.start(
                "sftb-mcap", "record", "--out", str(out), stderr=subprocess.DEVNULL
            ),
        }
        rss: dict[str, list[int]] = {name: [] for name in procs}
        print(
            f"soak: twin + controller + recorder at {1 / args.period:g} Hz for "
            f"{args.duration:g} s (recording {out})"
            + (f", SCHED_FIFO priority {args.rt_priority}" if args.rt_priority else ""),
            flush=True,
        )
        try:
            wait_subscribed(procs["recorder"], LOOP_TOPICS, timeout_s=60.0)
            t0 = time.monotonic()
            next_report = t0 + 60.0
            while (now := time.monotonic()) < t0 + args.duration:
                for name, p in procs.items():
                    if p.poll() is not None:
                        raise SystemExit(f"bench_soak: {name} exited early ({p.returncode})")
                    rss[name].append(rss_kib(p.pid))
                if now >= next_report:
                    print(f"  {now - t0:5.0f} s of {args.duration:g} s", flush=True)
                    next_report += 60.0
                time.sleep(1.0)
        finally:
            # The recorder first, so that it does not log the loop's shutdown as losses.
            group.stop([procs["recorder"]])
            group.stop_all()
        result = analyse(out, args.period)

    base = {name: v[min(max(len(v) // 10, 10), len(v) - 1)] for name, v in rss.items()}
    growth = {name: (v[-1] - base[name]) / base[name] for name, v in rss.items()}
    share = result["misses"] / max(result["state_samples"], 1)
    print(
        f"samples {result['samples']} ({result['samples'] / max(result['span_s'], 1e-9):.0f}/s); "
        f"lost {result['lost']} (DDS-reported {result['dds_lost']}; missing per topic "
        f"{', '.join(f'{k} {v}' for k, v in result['missing'].items())}); "
        f"deadline misses {result['misses']} ({share:.3%}); twin late steps {result['late']} "
        f"({result['late'] / max(result['samples'], 1):.3%})"
    )
    if result["lost"]:
        times = ", ".join(f"{t:.3f}" for t in result["lost_at_s"][:10])
        print(f"lost samples at [s from the first]: {times}")
    print(
        "latency sample -> command seen by the recorder [ms]: "
        f"p50 {result['latency_p50_ms']:.3f}, p99 {result['latency_p99_ms']:.3f}, "
        f"p99.9 {result['latency_p999_ms']:.3f}, max {result['latency_max_ms']:.3f}; "
        f"period {args.period * 1e3:g} ms"
    )
    print(
        "RSS growth after warm-up: "
        + ", ".join(
            f"{name} {growth[name]:+.1%} ({base[name] // 1024} -> {rss[name][-1] // 1024} MiB)"
            for name in rss
        )
    )
    failed = [
        goal
        for goal, ok in (
            ("no loss", result["lost"] == 0 and result["dds_lost"] == 0),
            ("<= 0.1 % misses", share <= 1e-3),
            ("RSS growth < 5 %", all(g < 0.05 for g in growth.values())),
        )
        if not ok
    ]
    print("goals: " + ("all met" if not failed else "missed: " + ", ".join(failed)))
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
