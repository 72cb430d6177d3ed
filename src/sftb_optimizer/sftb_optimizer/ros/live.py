"""Drive the live lockstep loop from another node: gains, trial profile, reset, samples.

:class:`LoopClient` is what the optimizer node (and the tests) use to run one chirp trial
through the real twin and controller processes:

1. ``set_gains`` -> the controller's ``set_parameters_atomically`` (validated there);
   ``get_parameters``/``set_parameters`` reach any node's parameters the same way;
2. ``set_profile`` -> the controller evaluates the chirp at each sample's stamp;
3. the twin's ``reset`` (noise re-seeded, ``run_steps = N + 1``) -> sample 0 stamped 0;
4. the controller's ``controller_state`` for stamps ``0 .. N*period`` is collected (one per
   stamp: lockstep retransmissions are answered twice with the same values). The trial is
   the episode (the samples' frame id, which the controller echoes) that starts last;
   states of earlier episodes are dropped (:class:`.live_trial.EpisodeStates`).

A chain twin (``sftb-twin -p model:=rftb``) has one controller per channel ``<c>``, started
in the namespace ``<namespace>/<c>`` (node ``<namespace>/<c>/controller``);
:meth:`LoopClient.run_disturbance_trial` runs a disturbance-rejection trial
(:class:`sftb_optimizer.design.disturbance.DisturbanceTrial`) on all of them at once: each
controller holds the constant reference (a :class:`ChirpProfile` of zero amplitude whose
offset is the reference, evaluated per stamp like any profile), the twin's reset carries the
disturbance signals, and every channel's ``controller_state`` is collected.
"""

from __future__ import annotations

import contextlib
import secrets
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from sftb_controller.chirp import ChirpProfile
from sftb_optimizer.trials.live_trial import (
    EpisodeStates,
    LiveLoopError,
    LiveTrial,
    RigProgress,
    rig_trial_from_states,
)
from sftb_sim.contracts import (
    CONTROLLER_STATE_TOPIC,
    RESET_SERVICE,
    SET_PROFILE_SERVICE,
    SOURCE_PARAMETER,
)
from sftb_sim.rosutil import PUBLISHER_DISCOVERY_S
from sftb_sim.sample_time import (
    header_stamp_ns,
    last_sample_index,
    period_ns_from_s,
    time_from_stamp_ns,
)

if TYPE_CHECKING:  # the design code (numba) loads only when a disturbance trial runs
    from sftb_optimizer.design.disturbance import DisturbanceTrial

#: Queue depth of the controller_state subscription [messages] (a 2-s trial at 1e-4 s).
STATE_QUEUE_DEPTH = 20_000
#: A trial whose controller states stop arriving for this long has stalled [s].
STALL_S = 5.0
#: A request still unanswered after this long is sent again [s]. A server that has just
#: restarted can miss it: until DDS notices that its killed predecessor is gone (about
#: 20 s), the service looks ready and a request can reach only the dead one. Every request
#: of this module may arrive twice (parameters are set again; the twin's reset and the
#: controller's profile carry a request id, so a second copy is answered and not applied).
RESEND_S = 2.0
#: Longest wait for the twin's and the controller's trial services to appear and answer
#: [s]: a partner that is gone is reported within this, not at the trial's timeout.
PARTNER_S = 4.0
#: How often a running trial asks its guard (e.g. "is a second publisher on a loop
#: topic?") [s].
GUARD_PERIOD_S = 0.5
#: Values of ``sftb_msgs/ControllerState.FAULT_GAINS_UNSAFE`` and ``FAULT_FOREIGN_PUBLISHER``
#: (read from the message when it defines them: :func:`abort_fault_codes`).
FAULT_GAINS_UNSAFE = 5
FAULT_FOREIGN_PUBLISHER = 7


def abort_fault_codes() -> dict[int, str]:
    """The controller faults that abort a trial at once: code -> name.

    The controller reports them in ``controller_state`` (``fault_code``, ``fault_text``) when
    its gains are unsafe on the model in force or a foreign node publishes on its loop
    topics; the values come from the message's constants when it has them.
    """
    from sftb_msgs.msg import ControllerState

    names = {"FAULT_GAINS_UNSAFE": FAULT_GAINS_UNSAFE,
             "FAULT_FOREIGN_PUBLISHER": FAULT_FOREIGN_PUBLISHER}  # fmt: skip
    return {int(getattr(ControllerState, n, v)): n for n, v in names.items()}


def request_id() -> int:
    """A fresh id for a request that :func:`call_until_answered` may send twice (the twin's
    reset and the controller's profile apply one id once): 64 random bits, never 0."""
    return secrets.randbits(64) or 1


def call_until_answered(spin_until, client, request, timeout_s: float):
    """Call a service, sending ``request`` again every :data:`RESEND_S` until it is answered.

    Only for requests that may arrive twice (see :data:`RESEND_S`).

    Parameters
    ----------
    spin_until
        ``spin_until(done, timeout_s, what)`` spins the client's node until ``done()``
        holds and raises after ``timeout_s`` [s] (:meth:`LoopClient.spin_until`).
    client
        The rclpy service client.
    request
        The request.
    timeout_s
        Time to wait for the service and, again, for an answer [s].

    Returns
    -------
    Any
        The first answer.

    Raises
    ------
    LiveLoopError
        When no answer arrives within ``timeout_s``.
    """
    spin_until(client.service_is_ready, timeout_s, f"service {client.srv_name}")
    deadline = time.monotonic() + timeout_s
    futures = []
    try:
        while not any(f.done() for f in futures):
            if time.monotonic() > deadline:
                raise LiveLoopError(
                    f"timed out after {timeout_s:g} s waiting for an answer from {client.srv_name}"
                )
            futures.append(client.call_async(request))
            resend = min(deadline, time.monotonic() + RESEND_S)
            spin_until(
                lambda until=resend: any(f.done() for f in futures) or time.monotonic() > until,
                RESEND_S + 1.0,
                f"an answer from {client.srv_name}",
            )
        return next(f for f in futures if f.done()).result()
    finally:
        for future in futures:
            if not future.done():
                client.remove_pending_request(future)


def wait_known_by(node, spin_until, server_node: str, timeout_s: float) -> None:
    """Wait until ``server_node`` has matched the service and action clients made so far.

    A request can reach a server before the server has matched the client's response
    reader; the answer is then dropped (rclpy warns "failed to send response") and the
    client waits for ever, which happens under load and right after a restart (DDS lists a
    killed process for ~20 s). Endpoints are announced in the order they are created, so a
    server that answers a probe created after the real clients knows them too. The probe
    reads no parameter from the server's parameter service (every node has it; harmless),
    sent again until answered (:func:`call_until_answered`).

    Parameters
    ----------
    node
        The rclpy node that owns the clients (create them before calling this).
    spin_until
        ``spin_until(done, timeout_s, what)`` as for :func:`call_until_answered`.
    server_node
        Absolute name of the server node, e.g. ``/sftb/optimizer``.
    timeout_s
        Time to wait [s].

    Raises
    ------
    LiveLoopError
        When the server does not answer within ``timeout_s``.
    """
    from rcl_interfaces.srv import GetParameters

    probe = node.create_client(GetParameters, f"{server_node}/get_parameters")
    try:
        call_until_answered(spin_until, probe, GetParameters.Request(names=[]), timeout_s)
    finally:
        node.destroy_client(probe)


def _nothing() -> None:
    pass


RIG_START_S = 2.0 * PUBLISHER_DISCOVERY_S
"""How long a rig trial waits for the loop's first controller state [s]: a bridge starts
streaming only after its :data:`~sftb_sim.rosutil.PUBLISHER_DISCOVERY_S` watch."""

RIG_SETTLE_S = 0.5
"""How long a rig trial lets the loop run after its readers matched, before it sets the
profile [s]: the loop's writers answer new readers (the trial's and the recorder's) with a
burst of discovery traffic that made the controller's first chirp commands late (measured
2026-12-18 on a loaded 2-core machine: 6 samples at the chirp's step, 80-900 Pa of misfit
in the calibration)."""


def rig_stall_s(period_s: float) -> float:
    """How long a rig trial waits for the next controller state before it aborts [s].

    The controller's watchdog reports a silent rig after its ``watchdog_periods`` (20 by
    default) periods; a loop that publishes nothing at all for 1 s (or 100 periods) is gone.
    """
    return max(1.0, 100.0 * period_s)


class _StateCollector:
    """The ``controller_state`` samples of one controller during a trial."""

    def __init__(self, node, topic: str) -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        from sftb_msgs.msg import ControllerState

        self._episode = EpisodeStates()
        self.until_ns: int | None = None  # collecting stamps up to this one; None: idle
        self.abort_reason = ""  # a fault of abort_fault_codes() seen during the episode
        self._abort_codes = abort_fault_codes()
        self.last_wall = 0.0
        self._count = 0
        self._on_full: Callable[[], None] = _nothing
        self.sub = node.create_subscription(
            ControllerState,
            topic,
            self._on_state,
            # Deep enough for a whole trial: a reader that falls behind must not drop samples.
            QoSProfile(depth=STATE_QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE),
        )

    def start(self, until_ns: int, count: int, on_full: Callable[[], None]) -> None:
        """Collect the ``count`` stamps ``0 .. until_ns`` [ns] of the next episode.

        ``on_full()`` is called (from the executor) when the last of them arrives.
        """
        self._episode = EpisodeStates()
        self.until_ns = until_ns
        self.abort_reason = ""
        self._count, self._on_full = count, on_full
        self.last_wall = time.monotonic()

    @property
    def states(self) -> dict[int, object]:
        """The states of the trial's episode so far, by stamp [ns]."""
        return self._episode.states

    @property
    def full(self) -> bool:
        """Every stamp of the episode has arrived."""
        return len(self.states) == self._count

    def _on_state(self, msg) -> None:
        if self.until_ns is None:
            return
        stamp = header_stamp_ns(msg)
        if msg.fault_code in self._abort_codes and not self.abort_reason:
            name = self._abort_codes[msg.fault_code]
            self.abort_reason = f"controller fault {name}: {msg.fault_text or 'no reason given'}"
        if stamp <= self.until_ns:
            # The controller's states arrive in order from one writer: the trial's episode
            # is the one that starts last.
            self._episode.add(stamp, msg.header.frame_id, msg)
            self.last_wall = time.monotonic()
            if len(self.states) == self._count:
                self._on_full()

    def trial(self, n: int, period_ns: int, profile: ChirpProfile) -> LiveTrial:
        """The samples ``0 .. n`` as a :class:`LiveTrial` (all must have arrived).

        Raises
        ------
        LiveLoopError
            If the controller's reference differs from ``profile`` at a sample it answered
            without a fault: it was not running this trial's profile there (e.g. it was
            restarted during the trial and came back without it).
        """
        msgs = [self.states[k * period_ns] for k in range(n + 1)]
        stamps = np.arange(n + 1, dtype=np.int64) * period_ns
        answered = np.array([m.fault_code == 0 for m in msgs])
        faulted = np.flatnonzero(~answered)
        first = msgs[faulted[0]] if faulted.size else None
        live = LiveTrial(
            stamps_ns=stamps,
            t=time_from_stamp_ns(stamps),
            r=np.array([m.reference_pa for m in msgs]),
            y=np.array([m.measurement_pa for m in msgs]),
            e=np.array([m.error_pa for m in msgs]),
            u=np.array([m.command_v for m in msgs]),
            saturated=np.array([bool(m.saturated) for m in msgs]),
            faults=int(faulted.size),
            first_fault=""
            if first is None
            else f"{stamps[faulted[0]]} ns: code {first.fault_code}: {first.fault_text}",
        )
        # Per-sample and vectorised evaluation are bit-identical: compare exactly.
        wrong = np.flatnonzero(answered & (live.r != profile.evaluate(live.t)))
        if wrong.size:
            raise LiveLoopError(
                f"the controller's reference differs from the trial's profile at {wrong.size} "
                f"of {n + 1} samples (first: sample {wrong[0]}): it was not running this "
                "trial's profile (restarted during the trial?)"
            )
        return live


class LoopClient:
    """Clients for the twin and controller(s) of one namespace, on an existing rclpy node.

    Parameters
    ----------
    node
        An rclpy node this object spins with its own executor (so the node must not be spun
        elsewhere at the same time).
    namespace
        Namespace of the loop's nodes (default ``/sftb``).
    twin, controller
        Node names inside the namespace (a chain twin's channel ``<c>``: the controller
        ``<namespace>/<c>/<controller>``).
    """

    def __init__(
        self, node, namespace: str = "/sftb", twin: str = "twin", controller: str = "controller"
    ) -> None:
        from sftb_msgs.srv import ResetTwin, SetProfile
        from sftb_sim.rosutil import make_executor

        self.node = node
        self._executor = make_executor(node.context)
        self._executor.add_node(node)
        self._ns = ns = namespace.rstrip("/")
        self._controller_name = controller
        self.twin_node = f"{ns}/{twin}"
        self.controller_node = f"{ns}/{controller}"
        self._reset = node.create_client(ResetTwin, f"{self.twin_node}/{RESET_SERVICE}")
        self._profile = node.create_client(
            SetProfile, f"{self.controller_node}/{SET_PROFILE_SERVICE}"
        )
        self._param_clients: dict[tuple[str, type], object] = {}
        self._collector = _StateCollector(node, f"{ns}/{CONTROLLER_STATE_TOPIC}")
        self.state_sub = self._collector.sub
        self._channels: dict[str, tuple[object, _StateCollector]] = {}
        self.guard: Callable[[], str] | None = None
        """Asked every :data:`GUARD_PERIOD_S` during a trial: a non-empty answer aborts it
        with that reason (e.g. a second publisher on a loop topic)."""

    def spin_until(self, done, timeout_s: float, what: str, future=None) -> None:
        """Spin the node until ``done()`` holds (checked at least every 50 ms, and after
        every callback unless a ``future`` whose completion makes it hold is given).

        Raises
        ------
        LiveLoopError
            After ``timeout_s`` [s], naming ``what`` was awaited.
        """
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                raise LiveLoopError(f"timed out after {timeout_s:g} s waiting for {what}")
            if future is None:
                self._executor.spin_once(timeout_sec=0.05)
            else:  # no return to Python between callbacks: cheaper per message
                self._executor.spin_until_future_complete(future, timeout_sec=0.05)

    def _call(self, client, request, timeout_s: float):
        return call_until_answered(self.spin_until, client, request, timeout_s)

    def drain(self, seconds: float) -> None:
        """Keep spinning for ``seconds`` [s] (lets in-flight messages arrive)."""
        end = time.monotonic() + seconds
        self.spin_until(lambda: time.monotonic() >= end, seconds + 1.0, "the drain")

    def _param_client(self, node_name: str, srv_type, suffix: str):
        key = (node_name, srv_type)
        if key not in self._param_clients:
            self._param_clients[key] = self.node.create_client(srv_type, f"{node_name}/{suffix}")
        return self._param_clients[key]

    def get_parameters(self, node_name: str, names: list[str], timeout_s: float = 10.0) -> dict:
        """Read parameters of a node (absolute name) through its parameter service."""
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        client = self._param_client(node_name, GetParameters, "get_parameters")
        answer = self._call(client, GetParameters.Request(names=names), timeout_s)
        return {n: parameter_value_to_python(v) for n, v in zip(names, answer.values, strict=True)}

    def set_parameters(
        self, node_name: str, values: dict, timeout_s: float = 10.0
    ) -> tuple[bool, str]:
        """Set parameters of a node atomically; returns its verdict and reason."""
        from rcl_interfaces.srv import SetParametersAtomically
        from rclpy.parameter import Parameter

        client = self._param_client(node_name, SetParametersAtomically, "set_parameters_atomically")
        req = SetParametersAtomically.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        )
        result = self._call(client, req, timeout_s).result
        return bool(result.successful), str(result.reason)

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Wait until the twin, the controller and their state topic are all matched."""
        for client in (self._reset, self._profile):
            self.spin_until(client.service_is_ready, timeout_s, f"service {client.srv_name}")
        self.spin_until(
            lambda: self.state_sub.get_publisher_count() > 0, timeout_s, "controller_state"
        )

    def set_gains(
        self, kp: float, ki: float, timeout_s: float = 10.0, source: str = "sftb-optimizer"
    ) -> tuple[bool, str]:
        """Set both gains on the controller atomically; returns its verdict and reason.

        ``source`` goes in the same call as the controller's ``change_source``, which its log
        line of the verdict quotes.
        """

        values = {"kp": float(kp), "ki": float(ki), SOURCE_PARAMETER: source}
        return self.set_parameters(self.controller_node, values, timeout_s)

    def channel_controller(self, channel: str) -> str:
        """Absolute name of the controller node of a chain twin's ``channel``."""
        return f"{self._ns}/{channel}/{self._controller_name}"

    def _channel(self, channel: str) -> tuple[object, _StateCollector]:
        """The set_profile client and state collector of ``channel`` (created on first use)."""
        from sftb_msgs.srv import SetProfile

        if channel not in self._channels:
            self._channels[channel] = (
                self.node.create_client(
                    SetProfile, f"{self.channel_controller(channel)}/{SET_PROFILE_SERVICE}"
                ),
                _StateCollector(self.node, f"{self._ns}/{channel}/controller_state"),
            )
        return self._channels[channel]

    def wait_channels(self, channels: list[str], timeout_s: float = 30.0) -> None:
        """Wait until the twin, every channel's controller and its state topic are matched."""
        self.spin_until(self._reset.service_is_ready, timeout_s, f"service {self._reset.srv_name}")
        for channel in channels:
            client, collector = self._channel(channel)
            self.spin_until(
                client.service_is_ready, timeout_s, f"the controller of channel {channel}"
            )
            self.spin_until(
                lambda c=collector: c.sub.get_publisher_count() > 0,
                timeout_s,
                f"{channel}/controller_state",
            )

    def run_trial(
        self, profile: ChirpProfile, period_s: float, timeout_s: float = 120.0
    ) -> LiveTrial:
        """Run one lockstep trial of ``profile`` and return its samples.

        Parameters
        ----------
        profile
            The chirp (its ``noise_seed`` re-seeds the twin's noise).
        period_s
            The loop's period [s] (twin and controller must use it too).
        timeout_s
            Wall-time limit for the whole trial [s].

        Raises
        ------
        LiveLoopError
            If a node is missing, a request is refused, or the samples do not all arrive.
        """
        loops = {"": (self._profile, self._collector, profile)}
        trials = self._run(loops, profile.duration_s, profile.noise_seed, [], period_s, timeout_s)
        return trials[""]

    def drop_state_stream(self) -> None:
        """Destroy the controller_state subscription that lockstep trials share.

        For a rig: its controller publishes without pause, and an unread reliable reader
        whose history has filled makes Fast DDS's event thread scan that history at every
        heartbeat (measured: the optimizer stopped answering its services 40 s after a rig
        trial). Rig trials subscribe for their own duration instead.
        """
        self.destroy_subscriptions([self._collector.sub])

    def destroy_subscriptions(self, subs: list) -> None:
        """Destroy subscriptions of the node and spin it briefly: the EventsExecutor keeps a
        destroyed subscription's reader (and its history) alive until it is spun again,
        which between rig trials can be never."""
        for sub in subs:
            self.node.destroy_subscription(sub)
        self.drain(0.1)

    def _rig_state_subscription(self, callback):
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        from sftb_msgs.msg import ControllerState

        qos = QoSProfile(depth=STATE_QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
        return self.node.create_subscription(
            ControllerState, f"{self._ns}/{CONTROLLER_STATE_TOPIC}", callback, qos
        )

    def run_rig_trial(
        self, profile: ChirpProfile, period_s: float, timeout_s: float = 120.0
    ) -> LiveTrial:
        """Run one chirp trial on a rig (real time, wall-clock stamps) and return its samples.

        No twin to reset: the controller's ``set_profile`` starts the chirp at its next
        sample (its t = 0) and ends it after ``profile.duration_s``. The trial is every
        controller state from that sample to the last one within the duration, found by
        :func:`rig_trial_from_states`. A fault state in the trial (the controller's watchdog:
        the rig went silent) or a silence of :func:`rig_stall_s` aborts it.

        Parameters
        ----------
        profile
            The chirp.
        period_s
            The rig loop's period [s].
        timeout_s
            Wall-time limit for the whole trial [s].

        Raises
        ------
        LiveLoopError
            If the controller refuses the profile, faults or goes silent during the trial,
            or the trial does not end within ``timeout_s``.
        """
        from sftb_msgs.msg import ChirpProfile as ProfileMsg
        from sftb_msgs.srv import SetProfile

        states: list = []
        sub = self._rig_state_subscription(states.append)
        stall_s = rig_stall_s(period_s)
        try:
            self.spin_until(
                lambda: sub.get_publisher_count() > 0, timeout_s, "the controller's state"
            )
            # A bridge watches discovery before it opens the rig: the loop may not run yet.
            self.spin_until(
                lambda: bool(states),
                RIG_START_S,
                "the rig loop to run (a controller state; are the bridge and the rig up?)",
            )
            settled = time.monotonic() + RIG_SETTLE_S
            self.spin_until(lambda: time.monotonic() >= settled, RIG_SETTLE_S + 1.0, "settling")
            req = SetProfile.Request(
                profile=profile.fill_msg(ProfileMsg()), request_id=request_id()
            )
            answer = self._call(self._profile, req, timeout_s)
            if not answer.success:
                raise LiveLoopError(f"controller refused the profile: {answer.message}")
            progress = RigProgress(profile)
            last = [time.monotonic()]

            def done() -> bool:
                if progress.update(states):
                    last[0] = time.monotonic()
                elif time.monotonic() - last[0] > stall_s:
                    raise LiveLoopError(
                        f"the rig loop stalled: no controller state for {stall_s:g} s "
                        f"({len(states)} states since the profile was set)"
                    )
                return progress.complete

            self.spin_until(done, timeout_s, "the end of the rig trial")
        finally:
            self.destroy_subscriptions([sub])
        return rig_trial_from_states(states, profile)

    def run_disturbance_trial(
        self,
        trial: DisturbanceTrial,
        channels: list[str],
        period_s: float,
        timeout_s: float = 120.0,
    ) -> dict[str, LiveTrial]:
        """Run a disturbance-rejection trial on every channel of a chain twin in lockstep.

        Parameters
        ----------
        trial
            Reference, signals and noise seed (channel ``i`` gets
            ``channel_noise_seed(trial.noise_seed, i)`` from the twin).
        channels
            The twin's channels, in its order.
        period_s
            The loop's period [s] (twin and controllers must use it too).
        timeout_s
            Wall-time limit for the whole trial [s].

        Returns
        -------
        dict
            Channel name -> its samples.

        Raises
        ------
        LiveLoopError
            If a node is missing, a request is refused, or the samples do not all arrive.
        """
        from sftb_msgs.msg import DisturbanceSignal
        from sftb_sim.chain import fill_signal_msg

        hold = ChirpProfile(
            kind="linear",
            f0_hz=1.0,
            f1_hz=2.0,
            duration_s=trial.duration_s,
            amplitude_pa=0.0,
            offset_pa=trial.reference_pa,
            noise_seed=trial.noise_seed,
        )  # r(t) = offset + 0 * sin(...): exactly the reference at every stamp
        loops = {c: (*self._channel(c), hold) for c in channels}
        signals = [fill_signal_msg(n, s, DisturbanceSignal()) for n, s in trial.signals.items()]
        return self._run(loops, trial.duration_s, trial.noise_seed, signals, period_s, timeout_s)

    def require_service(self, client, what: str, program: str) -> None:
        """Wait at most :data:`PARTNER_S` for ``client``'s service.

        Raises
        ------
        LiveLoopError
            Naming ``what`` is missing and how to start it (``program``).
        """
        try:
            self.spin_until(client.service_is_ready, PARTNER_S, f"service {client.srv_name}")
        except LiveLoopError:
            raise LiveLoopError(
                f"no {what}: {client.srv_name} is not on the graph after {PARTNER_S:g} s "
                f"(start {program} in {self._ns or '/'})"
            ) from None

    def require_partners(self, twin: bool = True) -> None:
        """The twin's reset (``twin``: a rig has none) and the controller's profile service,
        each within :data:`PARTNER_S` (:meth:`require_service`)."""
        if twin:
            self.require_service(self._reset, "twin", "sftb-twin")
        self.require_service(self._profile, "controller", "sftb-controller")

    def rest(self, loops: list[tuple[object, _StateCollector, ChirpProfile]]) -> None:
        """Put the loop to rest after an aborted trial: every controller's profile cleared
        (reference and integrator at rest), the twin reset to sample 0 and held there.

        Best effort (each request at most :data:`RESEND_S`): the loop may be what failed.
        """
        from sftb_msgs.msg import ChirpProfile as ProfileMsg
        from sftb_msgs.srv import ResetTwin, SetProfile

        requests = [
            (client, SetProfile.Request(profile=ProfileMsg(), request_id=request_id()))
            for client, *_ in loops
        ]
        requests.append(
            (self._reset, ResetTwin.Request(reseed=False, run_steps=1, request_id=request_id()))
        )
        for client, request in requests:
            with contextlib.suppress(LiveLoopError):
                if client.service_is_ready():
                    self._call(client, request, RESEND_S)

    def _run(
        self,
        loops: dict[str, tuple[object, _StateCollector, ChirpProfile]],
        duration_s: float,
        noise_seed: int,
        disturbances: list,
        period_s: float,
        timeout_s: float,
    ) -> dict[str, LiveTrial]:
        """Set each controller's profile, reset the twin, collect every loop's states."""
        from rclpy.task import Future

        from sftb_msgs.msg import ChirpProfile as ProfileMsg
        from sftb_msgs.srv import ResetTwin, SetProfile

        self.require_service(self._reset, "twin", "sftb-twin")
        for name, (client, _, profile) in loops.items():
            where = f" of channel {name}" if name else ""
            self.require_service(client, f"controller{where}", "sftb-controller")
            req = SetProfile.Request(
                profile=profile.fill_msg(ProfileMsg()), request_id=request_id()
            )
            answer = self._call(client, req, PARTNER_S)
            if not answer.success:
                where = f" of channel {name}" if name else ""
                raise LiveLoopError(f"controller{where} refused the profile: {answer.message}")
        period_ns = period_ns_from_s(period_s)
        n = last_sample_index(duration_s, period_ns)
        collectors = {name: loop[1] for name, loop in loops.items()}
        finished = Future()

        def on_full() -> None:
            if not finished.done() and all(c.full for c in collectors.values()):
                finished.set_result(True)

        for collector in collectors.values():
            collector.start(n * period_ns, n + 1, on_full)
        next_guard = [time.monotonic()]
        try:
            reset = ResetTwin.Request(
                reseed=True, noise_seed=noise_seed, run_steps=n + 1, disturbances=disturbances,
                request_id=request_id(),
            )  # fmt: skip
            answer = self._call(self._reset, reset, PARTNER_S)
            if not answer.success:
                raise LiveLoopError(f"twin refused the reset: {answer.message}")
            for collector in collectors.values():
                collector.last_wall = time.monotonic()

            def complete() -> bool:
                for name, collector in collectors.items():
                    if collector.abort_reason:
                        where = f" (channel {name})" if name else ""
                        raise LiveLoopError(f"{collector.abort_reason}{where}")
                    if time.monotonic() - collector.last_wall > STALL_S:
                        have = set(collector.states)
                        gap = next(k for k in range(n + 1) if k * period_ns not in have)
                        where = f" (channel {name})" if name else ""
                        raise LiveLoopError(
                            f"the loop stalled{where}: {len(have)} of {n + 1} controller "
                            f"states arrived (first missing: sample {gap}), none for "
                            f"{STALL_S:g} s"
                        )
                if self.guard is not None and time.monotonic() >= next_guard[0]:
                    next_guard[0] = time.monotonic() + GUARD_PERIOD_S
                    if reason := self.guard():
                        raise LiveLoopError(reason)
                return finished.done()

            self.spin_until(
                complete, timeout_s, f"{n + 1} controller states per loop", future=finished
            )
        except LiveLoopError:
            self.rest(list(loops.values()))
            raise
        finally:
            for collector in collectors.values():
                collector.until_ns = None
        return {name: c.trial(n, period_ns, loops[name][2]) for name, c in collectors.items()}
