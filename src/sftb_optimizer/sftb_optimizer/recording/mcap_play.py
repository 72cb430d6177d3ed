"""``sftb-mcap play``: publish a recording back, with its ``/clock``, as ``ros2 bag play --clock``.

Every message goes out on its topic and type as recorded (the CDR bytes unchanged), in
log-time order, paced by log time divided by ``rate``; the QoS is the first recorded
publisher's (``offered_qos_profiles``: reliability and durability; latched topics stay
latched). ``/clock`` carries the playback time: before each message whose log time is new, a
``rosgraph_msgs/Clock`` at that log time (a recorded ``/clock`` topic is not played twice:
in a lockstep trial both are the sample stamps). So a recorded trial can drive a viewer or a
controller under test with ``use_sim_time``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from pathlib import Path

import yaml

from sftb_optimizer.recording.mcap_format import McapFormatError
from sftb_optimizer.recording.mcap_read import check_file

__all__ = ["ACK_TIMEOUT_S", "play"]

ACK_TIMEOUT_S = 30.0
"""How long the end of playback waits for each topic's readers to acknowledge it [s]."""


def _qos(metadata: dict[str, str]):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from sftb_sim.contracts import SAMPLE_DEPTH

    try:
        offered = yaml.safe_load(metadata.get("offered_qos_profiles", "[]")) or []
    except yaml.YAMLError:
        offered = []
    first = offered[0] if offered and isinstance(offered[0], dict) else {}
    latched = first.get("durability") == "transient_local"
    best_effort = first.get("reliability") == "best_effort"
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        # Deep enough for a reader that falls behind a trial's burst (the loop's own depth).
        depth=max(int(first.get("depth") or 0), SAMPLE_DEPTH),
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def play(
    node,
    path: str | Path,
    *,
    rate: float = 1.0,
    topics: Iterable[str] | None = None,
    loop: bool = False,
    stop: Callable[[], bool] = lambda: False,
    wait_subscribers_s: float = 0.0,
    progress: Callable[[str], None] = lambda line: None,
) -> int:
    """Publish a recording on ``node``'s graph.

    Parameters
    ----------
    node
        rclpy node that owns the publishers.
    path
        A complete MCAP file.
    rate
        Playback speed [1] (2: twice as fast); > 0.
    topics
        Only these topics (all when None).
    loop
        Start over at the end, until ``stop()``.
    stop
        Polled between messages; True ends playback.
    wait_subscribers_s
        Wait up to this long [s] until every publisher has a subscriber before playing.
    progress
        Called with a line of text at each start and end of a pass.

    Returns
    -------
    int
        Messages published [count] (``/clock`` not counted).

    Raises
    ------
    McapFormatError
        If the file is unreadable, ``rate`` is not > 0, or a topic is not in the file.
    """
    from mcap.reader import make_reader
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    from sftb_optimizer.recording.recorder import _message_class
    from sftb_sim.contracts import SAMPLE_DEPTH

    if not rate > 0:
        raise McapFormatError(f"--rate {rate:g}: must be > 0")
    path = Path(path)
    check_file(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None:
        raise McapFormatError(f"{path}: no summary section; use sftb-mcap recover")
    by_topic = {ch.topic: ch for ch in summary.channels.values()}
    wanted = set(by_topic) if topics is None else set(topics)
    if missing := sorted(wanted - set(by_topic)):
        raise McapFormatError(f"{path}: no topic {', '.join(missing)}")
    wanted.discard("/clock")  # the player's own clock replaces it
    publishers = {}
    for cid, ch in summary.channels.items():
        if ch.topic in wanted:
            schema = summary.schemas[ch.schema_id]
            try:
                msg_class = _message_class(schema.name)
            except (ImportError, AttributeError) as exc:
                raise McapFormatError(f"{ch.topic}: type {schema.name} not installed") from exc
            publishers[cid] = node.create_publisher(msg_class, ch.topic, _qos(ch.metadata))
    clock_pub = node.create_publisher(
        Clock, "/clock", QoSProfile(depth=SAMPLE_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
    )
    deadline = time.monotonic() + wait_subscribers_s
    while (
        time.monotonic() < deadline
        and not stop()
        and not all(p.get_subscription_count() > 0 for p in publishers.values())
    ):
        time.sleep(0.05)
    clock = Clock()
    sent = 0
    while True:
        progress(f"playing {path} at rate {rate:g}")
        with open(path, "rb") as f:
            reader = make_reader(f)
            start_wall = time.monotonic()
            start_log = last_log = None
            for _, channel, message in reader.iter_messages(log_time_order=True):
                if stop():
                    break
                pub = publishers.get(channel.id)
                if pub is None:
                    continue
                if start_log is None:
                    start_log = message.log_time
                due = start_wall + (message.log_time - start_log) / 1e9 / rate
                pause = due - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
                if message.log_time != last_log:
                    last_log = message.log_time
                    clock.clock.sec, clock.clock.nanosec = divmod(message.log_time, 1_000_000_000)
                    clock_pub.publish(clock)
                pub.publish(message.data)
                sent += 1
        progress(f"played {sent} messages")
        if not loop or stop():
            break
    # As ros2 bag play --wait-for-all-acked: a reliable reader that fell behind gets the rest
    # from the writers' history, which ends with this process.
    from rclpy.duration import Duration

    for pub in (*publishers.values(), clock_pub):
        if not stop():
            pub.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S))
    return sent
