"""Record live topics to MCAP: raw CDR from DDS into an :class:`~.mcap_io.McapWriter`.

:class:`Recorder` works on an existing rclpy node (the optimizer's, a test's, or the one
``sftb-mcap record`` creates). It subscribes with ``raw=True`` (no deserialisation: the bytes
go to the file as DDS delivered them) either to a list of topics or to every topic it
discovers under a namespace, plus ``/clock``. Like ``ros2 bag record``, a topic is subscribed
once a publisher has been discovered, with a QoS compatible with what the publishers offer
(reliable when all are reliable, transient-local when all are, so latched topics such as
``gains`` and ``plant_parameters`` deliver their last sample), and the offered profiles are
stored as the channel's ``offered_qos_profiles``.

Times: log time = the message's leading stamp (``header.stamp`` of every SFTB sample, the
``clock`` of ``rosgraph_msgs/Clock``), so a lockstep trial is logged on its sample time; other
messages are logged at their receive time. Publish time = receive time: the system clock
[ns since the Unix epoch] when the recorder takes the message. (Callbacks take the message
only: rclpy's EventsExecutor fails on callbacks that also ask for the message info, so the
DDS reception stamp and publication sequence number are not used.)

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
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from sftb_optimizer.mcap_io import (
    McapFormatError,
    McapWriter,
    QosProfile,
    channel_metadata,
    full_type_name,
    has_leading_stamp,
    leading_stamp_ns,
    message_definition,
)

__all__ = ["DEFAULT_DEPTH", "Recorder", "TopicStats"]

DEFAULT_DEPTH = 10_000
"""Depth of each subscription's queue [messages] (about 3 s of a lockstep sample topic)."""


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
    ) -> None:
        from rclpy.callback_groups import MutuallyExclusiveCallbackGroup

        if (topics is None) == (namespace is None):
            raise ValueError("Recorder: give either topics or namespace")
        if batch < 1:
            raise ValueError(f"Recorder: batch must be >= 1 (got {batch})")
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
        self.stats: dict[str, TopicStats] = {}
        self._subscriptions: list = []
        self._skipped: set[str] = set()
        self._closed = False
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
        self.writer.add_channel(
            topic,
            type_name,
            channel_metadata(
                [_qos_profile(q) for q in offered], str(publishers[0].topic_type_hash)
            ),
        )
        stats = TopicStats(topic, type_name, publishers=len(publishers))
        self.stats[topic] = stats
        stamped = has_leading_stamp(type_name)
        write = self.writer.write
        holder: list = []

        def record(data: bytes) -> None:
            received = time.time_ns()
            log_ns = leading_stamp_ns(data) if stamped else received
            write(topic, type_name, data, log_ns, received)
            stats.received += 1
            stats.last_log_ns = log_ns

        def on_message(data: bytes) -> None:
            # rclpy's EventsExecutor can still deliver events queued before close().
            if self._closed:
                return
            record(data)
            if self.batch == 1:
                return
            handle, msg_type = holder[0].handle, holder[0].msg_type
            with handle:
                for _ in range(self.batch - 1):
                    taken = handle.take_message(msg_type, True)
                    if taken is None:
                        break
                    record(taken[0])

        def on_lost(event) -> None:
            if stats.received:  # before: samples published before the subscription
                stats.lost += event.total_count_change

        events = SubscriptionEventCallbacks(message_lost=on_lost if self.count_lost else None)

        holder.append(
            self.node.create_subscription(
                msg_class,
                topic,
                on_message,
                qos,
                callback_group=self._group,
                event_callbacks=events,
                raw=True,
            )
        )
        self._subscriptions.append(holder[0])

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
        self.discover()
        if self._wanted is not None and not set(self._wanted) <= set(self.stats) | self._skipped:
            return False
        if not set(required) <= set(self.stats):
            return False
        return bool(self.stats) and all(s.get_publisher_count() > 0 for s in self._subscriptions)

    def behind(self, topics: Iterable[str], log_time_ns: int) -> list[str]:
        """The ``topics`` whose latest recorded message is logged before ``log_time_ns``.

        Parameters
        ----------
        topics
            Topics (absolute names).
        log_time_ns
            Log time [ns] (a lockstep sample's stamp) each topic must have reached.

        Returns
        -------
        list of str
            The topics behind, in the order given (empty when every one has reached it).
        """
        behind = []
        for topic in topics:
            stats = self.stats.get(topic)
            if stats is None or stats.last_log_ns is None or stats.last_log_ns < log_time_ns:
                behind.append(topic)
        return behind

    # --- results ----------------------------------------------------------------------------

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
        self._closed = True
        for sub in self._subscriptions:
            self.node.destroy_subscription(sub)
        self._subscriptions.clear()
        self.node.destroy_timer(self._timer)
