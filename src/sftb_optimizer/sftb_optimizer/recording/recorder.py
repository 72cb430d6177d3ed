"""Record live topics to MCAP: raw CDR from DDS into an :class:`~.mcap_io.McapWriter`.

:class:`Recorder` works on an existing rclpy node (the optimizer's, a test's, or the one
``sftb-mcap record`` creates). It subscribes with ``raw=True`` (no deserialisation: the bytes
go to the file as DDS delivered them) either to a list of topics or to every topic it
discovers under a namespace, plus ``/clock``. Like ``ros2 bag record``, a topic is subscribed
once a publisher has been discovered, with a QoS compatible with what the publishers offer
(reliable when all are reliable, transient-local when all are, so latched topics such as
``gains`` and ``plant_parameters`` deliver their last sample), and the offered profiles are
stored as the channel's ``offered_qos_profiles``.

One time base per file (``time_base``), as rosbag2 records: ``"stamp"`` (lockstep, simulated
time; rosbag2 with ``--use-sim-time`` logs at the ``/clock`` time of reception): a sample is
logged at its stamp; ``"wall"`` (a rig, real time): every message at its receive time
(system clock, ns since the Unix epoch). A message of another topic (``gains``,
``plant_parameters``: their stamps are wall-clock times) is logged at the loop's current
time (the latest sample's stamp, or its receive time); latched ones in force when the
recording's first sample arrives are logged at that sample's time. With ``trial=True``
nothing is recorded before :meth:`Recorder.begin` (and in lockstep each stamped topic starts
at its episode's stamp-0 sample), so a trial's file spans the trial. Publish time = the send
time (DDS source timestamp, as rosbag2's MCAP storage writes it) when the callbacks take the
message info (``message_info=True``, wait-set executors only: rclpy's EventsExecutor fails on
such callbacks, measured), else the receive time. :class:`RecorderThread` is a recorder on a
node of its own served by a ``SingleThreadedExecutor`` in its own thread, so a process whose
nodes an EventsExecutor spins (the optimizer's trial recordings) still records send times;
``sftb-mcap record`` spins its node with a ``SingleThreadedExecutor`` itself.

Each sample once: a sample stamped before the topic's last recorded one, or again at that
stamp with the same bytes (a retransmission, a held twin's repeated sample), is counted
(:attr:`TopicStats.repeated`), not written; a different message at the last stamp (the
controller's safe answer to a silent twin) is. ``/clock`` is recorded only at the stamps of
recorded ``load_cell`` samples (the loop's clock source, the lockstep twin, publishes it
with each; of a chain twin's channels, the first subscribed), each stamp once: a foreign
``/clock`` publisher's messages are not recorded (rclpy does not say which writer sent a
message, so the content decides).

Throughput, measured on the lab PC (2 cores; bench/bench_recorder.py). With a wait-set
executor (``SingleThreadedExecutor``, ``MultiThreadedExecutor``) rclpy takes one message per
subscription per wait, about 12k msg/s in all, no headroom over the lockstep loop's 4 topics
at 3k samples/s; with ``batch=1000`` each callback also takes up to 999 queued messages
(>= 40k msg/s without loss; ``sftb-mcap record`` does this). rclpy's EventsExecutor (the
project's default, ``sftb_sim.rosutil.make_executor``) queues one event per message and
stalls if a callback takes more, so it needs ``batch=1`` (the default): about 19k msg/s.

Losses: with ``count_lost=True`` (wait-set executors only: under overload rclpy's
EventsExecutor spins forever in the message-lost event handler, measured), the messages
DDS reports lost after a topic's first recorded message are counted per topic (before it,
DDS reports the samples published before the subscription joined). Fast DDS does not report
every loss (not samples a KEEP_LAST queue overwrote), so a complete check compares the
counts with the publishers', or checks that the stamps of a lockstep topic are contiguous.
"""

from __future__ import annotations

import importlib
import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from sftb_optimizer.recording.mcap_format import (
    McapFormatError,
    QosProfile,
    channel_metadata,
    full_type_name,
    has_leading_stamp,
    leading_stamp_ns,
    message_definition,
)
from sftb_optimizer.recording.mcap_io import McapWriter
from sftb_sim.contracts import (
    COMMAND_TOPIC,
    CONTROLLER_STATE_TOPIC,
    LOAD_CELL_TOPIC,
    LOCKSTEP_MAX_IN_FLIGHT,
    qualified_name,
)

__all__ = [
    "CLOCK_PENDING",
    "DEFAULT_DEPTH",
    "LOOP_STAMPS",
    "SAMPLE_TOPICS",
    "TIME_BASES",
    "Recorder",
    "RecorderThread",
    "TopicStats",
]

DEFAULT_DEPTH = 10_000
"""Depth of each subscription's queue [messages] (about 3 s of a lockstep sample topic)."""
TIME_BASES = ("stamp", "wall")
"""Log time of a recording: the samples' stamps (lockstep, simulated time) or the system
clock at reception (a rig, real time)."""
LOOP_STAMPS = 65_536
"""Recent loop-sample stamps a ``/clock`` message is matched against [count] (6.5 s of the
lockstep loop at 1e-4 s; a /clock message arrives within milliseconds of its sample)."""
SAMPLE_TOPICS = (LOAD_CELL_TOPIC, COMMAND_TOPIC, CONTROLLER_STATE_TOPIC)
"""Last name parts of the loop's sample topics: their stamps are the loop's time (a lockstep
sample's). Other stamped topics (``gains``, ``plant_parameters`` ...) carry the wall-clock
time they were published and are logged like topics without a stamp."""
RETRANSMIT_WINDOW_NS = 1_000_000_000
"""A sample 0 identical to its episode's and received this soon after it is a retransmission
[ns] (the twin resends an unanswered sample after ``retransmit_s``, 0.05 s by default; a new
episode identical to the last, e.g. the same trial again, comes a trial's length later)."""
PENDING_ZEROS = 16
"""Distinct stamp-0 messages a topic keeps while it waits for its episode's sample 1 [count]."""
CLOCK_PENDING = 4096
"""``/clock`` messages waiting for their loop sample, at most [count]."""


def _node_name(info) -> str:
    return qualified_name(info.node_namespace, info.node_name)


@dataclass
class TopicStats:
    """Counters of one recorded topic."""

    topic: str
    type_name: str
    """``pkg/msg/Name``."""
    received: int = 0
    """Messages received and written [count]."""
    lost: int = 0
    """Messages DDS reported lost for this subscription [count] (with ``count_lost``)."""
    publishers: int = 0
    """Publishers when the topic was subscribed [count]."""
    last_log_ns: int | None = None
    """Log time of the latest message recorded [ns] (None before the first)."""
    last_stamp_ns: int | None = None
    """Stamp of the latest sample recorded [ns] (stamped types; None before the first)."""
    repeated: int = 0
    """Messages not written because their sample was already recorded (retransmissions, a
    held twin's repeats, a latched message replaced before the trial) [count]."""
    outside: int = 0
    """Messages not written because they came before the trial (or an earlier episode's,
    or a foreign ``/clock``'s) [count]."""
    publisher_nodes: list[str] = field(default_factory=list)
    """Nodes publishing the topic when it was subscribed (namespace/name)."""


def _qos_profile(qos) -> QosProfile:
    """rclpy QoSProfile (as discovery reports it) -> :class:`QosProfile`."""
    return QosProfile(
        history=qos.history.name.lower(),
        depth=int(qos.depth),
        reliability=qos.reliability.name.lower(),
        durability=qos.durability.name.lower(),
        deadline_ns=qos.deadline.nanoseconds,
        lifespan_ns=qos.lifespan.nanoseconds,
        liveliness=qos.liveliness.name.lower(),
        liveliness_lease_duration_ns=qos.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions),
    )


def _message_class(type_name: str):
    pkg, kind, name = full_type_name(type_name).split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


class Recorder:
    """Subscribe raw to topics of a running graph and write every message to ``writer``.

    Parameters
    ----------
    node
        The rclpy node that owns the subscriptions and the discovery timer; whoever spins it
        drives the recording. Callbacks share one mutually exclusive callback group, so the
        writer is never entered concurrently (any executor may spin the node).
    writer
        Where messages go; the recorder never closes it.
    topics
        ``(topic, type)`` pairs to record (absolute names; types ``pkg/msg/Name``), or None
        to record every topic under ``namespace``.
    namespace
        With ``topics=None``: record each topic whose name is under this namespace (hidden
        topics, with a name part starting with ``_``, excluded, as ``ros2 bag record``).
    clock
        Also record ``/clock`` (namespace mode).
    depth
        Subscription queue depth [messages].
    discovery_period_s
        Period of the graph polls that subscribe to new topics [s].
    batch
        Most messages taken from one subscription per callback [count]. Keep 1 (the
        default) when an EventsExecutor spins the node; with a wait-set executor a batch of
        1000 lifts the recorder's ceiling from ~12k to >= 40k msg/s.
    count_lost
        Count the messages DDS reports lost (wait-set executors only, see above).
    time_base
        ``"stamp"`` or ``"wall"`` (:data:`TIME_BASES`, see above).
    trial
        Record nothing before :meth:`begin` (a trial's recording).
    message_info
        Take each message's info (send and receive time); wait-set executors only.
    clock_follows
        Record ``/clock`` only at the stamps of the samples of the first topic subscribed
        with this last name part (None: ``/clock`` like a sample topic). One topic: a chain
        twin's channels share its clock, and each channel's reset would start the clock's
        episode again (a retransmitted ``/clock`` then recorded twice).
    sample_topics
        Last name parts of the sample topics (:data:`SAMPLE_TOPICS`).

    Raises
    ------
    ValueError
        If neither or both of ``topics`` and ``namespace`` are given, or a name is relative.
    """

    def __init__(
        self,
        node,
        writer: McapWriter,
        topics: Sequence[tuple[str, str]] | None = None,
        *,
        namespace: str | None = None,
        clock: bool = True,
        depth: int = DEFAULT_DEPTH,
        discovery_period_s: float = 0.25,
        batch: int = 1,
        count_lost: bool = False,
        time_base: str = "stamp",
        trial: bool = False,
        message_info: bool = False,
        clock_follows: str | None = LOAD_CELL_TOPIC,
        sample_topics: Sequence[str] = SAMPLE_TOPICS,
    ) -> None:
        from rclpy.callback_groups import MutuallyExclusiveCallbackGroup

        if (topics is None) == (namespace is None):
            raise ValueError("Recorder: give either topics or namespace")
        if batch < 1:
            raise ValueError(f"Recorder: batch must be >= 1 (got {batch})")
        if time_base not in TIME_BASES:
            raise ValueError(f"Recorder: time_base must be one of {TIME_BASES} (got {time_base!r})")
        self.node = node
        self.writer = writer
        self.depth = int(depth)
        self.batch = int(batch)
        self.count_lost = count_lost
        self._wanted: dict[str, str] | None = None
        self._prefix = ""
        if topics is not None:
            self._wanted = {}
            for name, type_name in topics:
                if not name.startswith("/"):
                    raise ValueError(f"Recorder: topic {name!r} must be an absolute name")
                self._wanted[name] = full_type_name(type_name)
        else:
            if not namespace.startswith("/"):
                raise ValueError(f"Recorder: namespace {namespace!r} must start with '/'")
            self._prefix = namespace.rstrip("/") + "/"
        self._clock = clock
        self.time_base = time_base
        self._stamp_base = time_base == "stamp"
        self.message_info = bool(message_info)
        self._clock_follows = clock_follows
        self._clock_source: str | None = None  # the sample topic /clock follows
        self._sample_names = frozenset(sample_topics)
        self._write = writer.write
        self._armed = bool(trial)  # a trial's recording: wait for begin()
        self._open = not trial
        self._started = not trial and not self._stamp_base
        self._now_ns = 0  # the loop's current time [ns] (stamp base: the latest stamp)
        self._pending: dict[str, tuple] = {}  # topic -> (stats, cdr, publish time), latest
        self._latched: dict[str, bool] = {}
        self._flushers: list = []
        self._loop_stamps: set[int] = set()
        self._loop_order: deque[int] = deque(maxlen=LOOP_STAMPS)
        self._clock_done: set[int] = set()
        self._clock_pending: dict[int, tuple[bytes, int, int]] = {}
        self.stats: dict[str, TopicStats] = {}
        self._subscriptions: list = []
        self._skipped: set[str] = set()
        self._closed = False
        # Callbacks, discovery and the public methods may run in different threads
        # (:class:`RecorderThread`): one lock, re-entrant (matched() discovers).
        self._lock = threading.RLock()
        self._group = MutuallyExclusiveCallbackGroup()
        self._timer = node.create_timer(
            discovery_period_s, self.discover, callback_group=self._group
        )
        self.discover()

    # --- discovery --------------------------------------------------------------------------

    def _selected(self, topic: str) -> bool:
        if self._wanted is not None:
            return topic in self._wanted
        if topic == "/clock":
            return self._clock
        hidden = any(part.startswith("_") for part in topic.split("/"))
        return topic.startswith(self._prefix) and not hidden

    def _skip(self, topic: str, reason: str) -> None:
        if topic not in self._skipped:
            self._skipped.add(topic)
            self.node.get_logger().warning(f"recorder: not recording {topic}: {reason}")

    def discover(self) -> list[str]:
        """Subscribe to every selected topic that has publishers and is not recorded yet.

        Returns
        -------
        list of str
            Topics subscribed by this call.
        """
        with self._lock:
            return self._discover()

    def _discover(self) -> list[str]:
        new = []
        if self._closed:
            return new
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.stats or topic in self._skipped or not self._selected(topic):
                continue
            if len(types) != 1:
                self._skip(topic, f"more than one type on the graph: {types}")
                continue
            publishers = self.node.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # a subscriber only so far: wait for a publisher and its QoS
            try:
                type_name = full_type_name(types[0])
                message_definition(type_name)
                msg_class = _message_class(type_name)
            except (McapFormatError, ImportError, AttributeError) as exc:
                self._skip(topic, str(exc))
                continue
            if self._wanted is not None and self._wanted[topic] != type_name:
                self._skip(topic, f"type {type_name}, not {self._wanted[topic]} as asked")
                continue
            self._subscribe(topic, type_name, msg_class, publishers)
            new.append(topic)
        return new

    def _subscribe(self, topic: str, type_name: str, msg_class, publishers) -> None:
        from rclpy.event_handler import SubscriptionEventCallbacks
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        offered = [p.qos_profile for p in publishers]
        reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
        latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=self.depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )
        self._latched[topic] = latched
        self.writer.add_channel(
            topic,
            type_name,
            channel_metadata(
                [_qos_profile(q) for q in offered], str(publishers[0].topic_type_hash)
            ),
        )
        stats = TopicStats(
            topic, type_name, publishers=len(publishers),
            publisher_nodes=sorted({_node_name(p) for p in publishers}),
        )  # fmt: skip
        self.stats[topic] = stats
        stamped = has_leading_stamp(type_name)
        if topic == "/clock" and self._clock_follows is not None:
            take = self._clock_taker(stats)
        elif stamped and (topic == "/clock" or topic.rsplit("/", 1)[-1] in self._sample_names):
            follows = self._clock_source is None and topic.endswith(f"/{self._clock_follows}")
            if follows:
                self._clock_source = topic
            take = self._sample_taker(stats, follows)
        else:
            take = self._unstamped_taker(stats, latched)
        holder: list = []
        with_info = self.message_info

        def on_message(data: bytes, info: dict | None = None) -> None:
            with self._lock:
                # rclpy's EventsExecutor can still deliver events queued before close().
                if self._closed:
                    return
                take(data, info)
                if self.batch == 1:
                    return
                handle, msg_type = holder[0].handle, holder[0].msg_type
                with handle:
                    for _ in range(self.batch - 1):
                        taken = handle.take_message(msg_type, True)
                        if taken is None:
                            break
                        take(taken[0], taken[1] if with_info else None)

        def on_message_with_info(data: bytes, info: dict) -> None:
            on_message(data, info)

        def on_lost(event) -> None:
            if stats.received:  # before: samples published before the subscription
                stats.lost += event.total_count_change

        events = SubscriptionEventCallbacks(message_lost=on_lost if self.count_lost else None)

        holder.append(
            self.node.create_subscription(
                msg_class,
                topic,
                on_message_with_info if with_info else on_message,
                qos,
                callback_group=self._group,
                event_callbacks=events,
                raw=True,
            )
        )
        self._subscriptions.append(holder[0])

    # --- what is written, and when ----------------------------------------------------------

    def _times(self, info: dict | None) -> tuple[int, int]:
        """(receive, send) time [ns, system clock] of a message: its message info's when the
        callbacks take it, else the time it is taken now (both)."""
        if info is None:
            now = time.time_ns()
            return now, now
        return info["received_timestamp"], info["source_timestamp"]

    def _emit(self, stats: TopicStats, data: bytes, log_ns: int, publish_ns: int) -> None:
        self._write(stats.topic, stats.type_name, data, log_ns, publish_ns)
        stats.received += 1
        stats.last_log_ns = log_ns

    def _start_at(self, log_ns: int) -> None:
        """The recording's first sample, logged at ``log_ns``: latched messages in force
        are logged there, before it."""
        self._started = True
        self._now_ns = log_ns
        pending, self._pending = self._pending, {}
        for stats, data, publish_ns in pending.values():
            self._emit(stats, data, log_ns, publish_ns)

    def _write_sample(
        self, stats: TopicStats, data: bytes, stamp: int, recv: int, publish_ns: int
    ) -> None:
        log_ns = stamp if self._stamp_base else recv
        if not self._started:
            self._start_at(log_ns)
        self._emit(stats, data, log_ns, publish_ns)
        stats.last_stamp_ns = stamp
        if log_ns > self._now_ns:
            self._now_ns = log_ns

    def _sample_taker(self, stats: TopicStats, clock_follows: bool):
        """Callback body of a stamped topic: each sample once, from the trial's start.

        A sample stamped before the topic's latest recorded one (an earlier episode's), or
        at its stamp with the same bytes (a retransmission), is counted in
        ``stats.repeated``, not written; another message at the latest stamp is (the
        controller's safe answer to a silent twin carries the last sample's stamp). In
        lockstep (``time_base="stamp"``) a stamp-0 sample starts an episode (unless it is
        the episode's sample 0 again, see :data:`RETRANSMIT_WINDOW_NS`); a trial's recording
        after :meth:`begin` holds each episode's start back (:meth:`_trial_start_taker`).
        """
        last_data = [b""]  # the latest message written: a retransmission repeats it
        zero_data = [b"", 0]  # the episode's sample 0 as written, and when it came [ns]
        start = self._trial_start_taker(stats, clock_follows, last_data, zero_data)

        def take(data: bytes, info: dict | None) -> None:
            stamp = leading_stamp_ns(data)
            recv, publish_ns = self._times(info)
            if not self._open:
                stats.outside += 1
                return
            last = stats.last_stamp_ns
            if stamp == 0 and data == zero_data[0] and recv - zero_data[1] < RETRANSMIT_WINDOW_NS:
                stats.repeated += 1  # the episode's sample 0 again (a late retransmission)
                return
            if self._armed and self._stamp_base and (last is None or stamp == 0):
                start(data, stamp, recv, publish_ns)
                return
            if self._stamp_base and stamp == 0 and (last is None or last > 0):
                last = None  # a new episode: record it
                if clock_follows:
                    self._new_episode()
            elif last is not None and (stamp < last or (stamp == last and data == last_data[0])):
                stats.repeated += 1
                return
            self._write_sample(stats, data, stamp, recv, publish_ns)
            last_data[0] = data
            if stamp == 0:
                zero_data[:] = [data, recv]
            if clock_follows:
                self._sample_seen(stamp)

        return take

    def _trial_start_taker(
        self, stats: TopicStats, clock_follows: bool, last_data: list, zero_data: list
    ):
        """The start of a lockstep trial's episode on one topic, held back until it is sure.

        Before the trial's reset the twin may still resend the unanswered samples of the
        episode it was in (a controller that joined late leaves it waiting at its first
        samples), and with the trial's noise seed that episode's sample 0 has the trial's
        bytes. So an episode's first samples are kept, not written; a stamp-0 sample after
        later ones starts the kept episode again (the earlier one's are counted in
        ``stats.outside``); once more distinct stamps are kept than a waiting twin can have
        out (:data:`~sftb_sim.contracts.LOCKSTEP_MAX_IN_FLIGHT`), the loop has moved on and
        the kept samples are written. Distinct stamp-0 messages before sample 1 (a twin held
        at sample 0, then the trial's) are all written, at most :data:`PENDING_ZEROS`: which
        is the trial's is for the reader to tell (the last before sample 1).
        """
        kept: list[tuple[bytes, int, int, int]] = []  # (data, stamp, receive, publish time)

        def write_kept() -> None:
            if clock_follows:
                self._new_episode()
            for data, stamp, recv, publish_ns in kept:
                self._write_sample(stats, data, stamp, recv, publish_ns)
                if stamp == 0:
                    zero_data[:] = [data, recv]
                if clock_follows:
                    self._sample_seen(stamp)
            last_data[0] = kept[-1][0]
            kept.clear()

        def take(data: bytes, stamp: int, recv: int, publish_ns: int) -> None:
            if stamp == 0 and (stats.last_stamp_ns is not None or (kept and kept[-1][1] > 0)):
                stats.outside += len(kept)  # an earlier episode's start (or its restart)
                kept.clear()
                stats.last_stamp_ns = None
            if not kept and stamp > 0:
                stats.outside += 1  # the previous episode's
                return
            if kept and (stamp < kept[-1][1] or any(data == k[0] for k in kept)):
                stats.repeated += 1
                return
            if stamp == 0 and len(kept) == PENDING_ZEROS:
                kept.pop(0)
                stats.outside += 1
            kept.append((data, stamp, recv, publish_ns))
            if len({k[1] for k in kept}) > LOCKSTEP_MAX_IN_FLIGHT:
                write_kept()

        def flush() -> None:  # at close: an episode too short to pass the window
            if kept and self._open:
                write_kept()

        self._flushers.append(flush)
        return take

    def _new_episode(self) -> None:
        self._loop_stamps.clear()
        self._loop_order.clear()
        self._clock_done.clear()

    def _sample_seen(self, stamp: int) -> None:
        """A loop sample stamped ``stamp`` was recorded: so may ``/clock`` at that time."""
        if stamp not in self._loop_stamps:
            if len(self._loop_order) == self._loop_order.maxlen:
                self._loop_stamps.discard(self._loop_order[0])
            self._loop_order.append(stamp)
            self._loop_stamps.add(stamp)
        waiting = self._clock_pending.pop(stamp, None)
        if waiting is not None:
            self._write_clock(stamp, *waiting)

    def _write_clock(self, stamp: int, data: bytes, recv: int, publish_ns: int) -> None:
        self._clock_done.add(stamp)
        stats = self.stats["/clock"]
        log_ns = stamp if self._stamp_base else recv
        self._emit(stats, data, log_ns, publish_ns)
        stats.last_stamp_ns = (
            stamp if stats.last_stamp_ns is None else max(stats.last_stamp_ns, stamp)
        )

    def _clock_taker(self, stats: TopicStats):
        """Callback body of ``/clock``: only the loop's own clock is recorded.

        Any participant may publish ``/clock``, and discovery does not tell which writer sent
        a message (rclpy's message info carries no publisher id). The loop's clock source (the
        lockstep twin) publishes ``/clock`` at the stamp of each sample it sends on
        ``load_cell``; so a ``/clock`` message is recorded once a loop sample with its stamp
        has been recorded, each stamp once. A foreign clock's messages at other times are
        never recorded (those waiting are bounded: the oldest are dropped and counted).
        """

        def take(data: bytes, info: dict | None) -> None:
            stamp = leading_stamp_ns(data)
            recv, publish_ns = self._times(info)
            if not self._open:
                stats.outside += 1
            elif stamp in self._clock_done:
                stats.repeated += 1
            elif stamp in self._loop_stamps:
                self._write_clock(stamp, data, recv, publish_ns)
            else:
                if stamp in self._clock_pending:
                    stats.repeated += 1
                elif len(self._clock_pending) >= CLOCK_PENDING:
                    self._clock_pending.pop(next(iter(self._clock_pending)))
                    stats.outside += 1
                self._clock_pending[stamp] = (data, recv, publish_ns)

        return take

    def _unstamped_taker(self, stats: TopicStats, latched: bool):
        """Callback body of a topic that is not a sample topic (``gains``, ``plant_parameters``).

        Logged at the loop's current time: the latest sample's stamp (lockstep) or the
        receive time (wall clock). Before the recording's first sample, a latched topic's
        latest message (the one in force) waits and is logged at that first sample;
        after :meth:`begin`, a volatile one is outside the trial and dropped.
        """

        def take(data: bytes, info: dict | None) -> None:
            recv, publish_ns = self._times(info)
            if not self._started:
                if latched or not self._armed:  # the one in force, or no trial
                    if stats.topic in self._pending:
                        stats.repeated += 1
                    self._pending[stats.topic] = (stats, data, publish_ns)
                else:
                    stats.outside += 1
                return
            self._emit(stats, data, self._now_ns if self._stamp_base else recv, publish_ns)

        return take

    def begin(self) -> None:
        """The trial starts now: record from its first sample on.

        Call it once the subscriptions are matched (:meth:`matched`) and before the loop is
        started. Samples received before are dropped; in lockstep each stamped topic starts
        at its episode's stamp-0 sample. Latched messages in force at that moment are
        logged at the first sample's log time, so the file spans the trial only.
        """
        with self._lock:
            self._armed = True
            self._open = True
            self._started = False
            self._pending = {t: v for t, v in self._pending.items() if self._latched.get(t, False)}
            for stats in self.stats.values():
                stats.last_stamp_ns = None
            self._new_episode()
            self._clock_pending.clear()

    def matched(self, required: Iterable[str] = ()) -> bool:
        """Whether recording has caught up with the graph (a predicate to spin on).

        Subscribes to what the graph shows now (:meth:`discover`), then checks that some
        topic is recorded and each subscription is matched to a publisher; in ``topics``
        mode, also that every listed topic is subscribed (or skipped with a warning).

        Parameters
        ----------
        required
            Topics (absolute names) that must be among them: in namespace mode a topic is
            subscribed once the graph shows it, and its publisher's announcement may come
            after the others' of the same node.

        Returns
        -------
        bool
            True when messages published from now on will be recorded.
        """
        with self._lock:
            self._discover()
            if self._wanted is not None and not set(self._wanted) <= set(self.stats) | set(
                self._skipped
            ):
                return False
            if not set(required) <= set(self.stats):
                return False
            subs = list(self._subscriptions)
        return bool(subs) and all(s.get_publisher_count() > 0 for s in subs)

    def behind(self, topics: Iterable[str], log_time_ns: int) -> list[str]:
        """The ``topics`` whose latest recorded message is logged before ``log_time_ns``.

        Parameters
        ----------
        topics
            Topics (absolute names).
        log_time_ns
            Stamp [ns] (a sample's) each topic must have reached (a topic without stamps:
            its log time).

        Returns
        -------
        list of str
            The topics behind, in the order given (empty when every one has reached it).
        """
        behind = []
        with self._lock:
            for topic in topics:
                stats = self.stats.get(topic)
                reached = stats and (
                    stats.last_stamp_ns if stats.last_stamp_ns is not None else stats.last_log_ns
                )
                if reached is None or reached is False or reached < log_time_ns:
                    behind.append(topic)
        return behind

    # --- results ----------------------------------------------------------------------------

    def report(self) -> dict:
        """What was recorded, for the file's metadata: time base, and per topic the samples
        written, repeats and out-of-trial messages not written, and its publishers."""
        return {
            "time_base": self.time_base,
            "topics": {
                t: {
                    "written": s.received, "repeated": s.repeated, "outside": s.outside,
                    "publishers": s.publisher_nodes,
                }
                for t, s in self.stats.items()
            },
        }  # fmt: skip

    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded per topic [count]."""
        return {t: s.received for t, s in self.stats.items()}

    @property
    def lost(self) -> int:
        """Messages DDS reported lost, all topics [count]."""
        return sum(s.lost for s in self.stats.values())

    def close(self) -> None:
        """Stop recording: destroy the subscriptions and the discovery timer.

        Messages an executor delivers afterwards (events queued before) are dropped, so the
        writer may be closed right after.
        """
        with self._lock:
            for flush in self._flushers:
                flush()
            if not self._started and not self._armed and self._pending:
                self._start_at(0)  # no sample at all: the loop's time before its first
            self._closed = True
        for sub in self._subscriptions:
            self.node.destroy_subscription(sub)
        self._subscriptions.clear()
        self.node.destroy_timer(self._timer)


class RecorderThread(Recorder):
    """A :class:`Recorder` on a node of its own, spun in a thread of its own.

    A ``SingleThreadedExecutor`` (a wait-set executor) serves the node, so the callbacks take
    each message's info: publish time = the DDS source timestamp (the sender's clock when it
    published), log time as :class:`Recorder` says; and each callback takes up to ``batch``
    queued messages. The process's own executor (rclpy's EventsExecutor, whose callbacks get
    no message info) keeps serving the loop meanwhile. The public methods may be called from
    any thread.

    Parameters
    ----------
    node
        A node no other executor spins (e.g. ``<optimizer>_recorder``).
    writer
        Where messages go; never closed here.
    batch
        Most messages one callback takes [count] (see :class:`Recorder`).
    spin_period_s
        Longest wait of one spin [s] (how soon :meth:`close` stops the thread).
    **kwargs
        The other arguments of :class:`Recorder` (``message_info`` is always on).
    """

    def __init__(
        self,
        node,
        writer: McapWriter,
        topics: Sequence[tuple[str, str]] | None = None,
        *,
        batch: int = 1000,
        spin_period_s: float = 0.05,
        **kwargs,
    ) -> None:
        from rclpy.executors import SingleThreadedExecutor

        kwargs["message_info"] = True
        self._executor = SingleThreadedExecutor(context=node.context)
        self._executor.add_node(node)
        try:
            super().__init__(node, writer, topics, batch=batch, **kwargs)
        except BaseException:
            self._executor.remove_node(node)
            self._executor.shutdown()
            raise
        self._spin_period_s = spin_period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="sftb-recorder", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            while not self._stop.is_set():
                self._executor.spin_once(timeout_sec=self._spin_period_s)
        except Exception as exc:  # the recording stops here: a trial then reports it short
            self.node.get_logger().error(f"recorder: stopped recording: {exc!r}")

    def close(self) -> None:
        """Stop the thread, then the recording (:meth:`Recorder.close`): messages not taken
        by then are not recorded (wait with :meth:`behind` first)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join()
        super().close()
        self._executor.remove_node(self.node)
        self._executor.shutdown()
