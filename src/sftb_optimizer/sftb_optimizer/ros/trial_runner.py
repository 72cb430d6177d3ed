"""The optimizer's live trials: chirp trials (``~/run_trial``) and disturbance-rejection
trials (``~/run_disturbance_trial``), each set up, run, recorded to one MCAP file, checked
against its recording, scored and published by one skeleton (:meth:`TrialRunner.record`).

The decisions are pure (:mod:`sftb_optimizer.trials.checks`); this module is the ROS side.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sftb_controller.chirp import ChirpError, ChirpProfile, thesis_chirp
from sftb_optimizer.design.metrics import error_metrics
from sftb_optimizer.ros.live import LoopClient
from sftb_optimizer.ros.loop_graph import LoopGraph
from sftb_optimizer.trials.checks import (
    RATE_MIN_RUN_S,
    RATE_PARAMETER,
    TrialRequestError,
    check_duration,
    check_new_trial_id,
    existing_trial_files,
    loop_topics,
    recording_mismatch,
    rig_sample_problem,
    trial_episode,
    trial_timeout_s,
    trial_verdict,
)
from sftb_optimizer.trials.live_trial import LiveLoopError, LiveTrial
from sftb_sim.contracts import (
    CHAIN_PARAMETERS_TOPIC,
    CONTROLLER_STATE_TOPIC,
    PLANT_PARAMETERS_TOPIC,
)
from sftb_sim.plant import PlantParameters
from sftb_sim.rosutil import latched_qos, message_to_dict

#: How long a trial's recording may take to reach the trial's last sample on every loop
#: topic [s]. A reader that missed samples (its shared-memory port overflowed) is sent them
#: again at the writer's next heartbeat (``sftb_sim/fastdds_profiles.xml``: every 100 ms; the
#: Fast DDS default of 3 s held such a recording's tail back for 6 s, measured).
RECORDING_CATCH_UP_S = 5.0


def profile_from_msg(msg) -> ChirpProfile:
    """The trial's profile: the thesis chirp when ``kind`` is empty, else the message's."""
    if not msg.kind:
        return thesis_chirp(noise_seed=int(msg.noise_seed))
    return ChirpProfile.from_msg(msg)


def gains_msg(node, kp: float, ki: float, source: str, reason: str):
    """An ``sftb_msgs/PIGains`` stamped with ``node``'s clock now."""
    from sftb_msgs.msg import PIGains

    msg = PIGains(kp=float(kp), ki=float(ki), source=source, reason=reason)
    msg.header.stamp = node.get_clock().now().to_msg()
    return msg


class _Steps:
    """What one kind of trial does in :meth:`TrialRunner.record` (the skeleton's steps)."""

    def start(self) -> list[str]:
        """Set the trial up (gains, ...); returns the loop topics to record from its start."""
        raise NotImplementedError

    def run(self) -> Any:
        """Run the trial; returns its samples."""
        raise NotImplementedError

    def last_stamp_ns(self, live: Any) -> int:
        """Stamp [ns] of the trial's last sample."""
        raise NotImplementedError

    def problem(self, live: Any) -> str:
        """What is wrong with the samples beyond the recording ("" when nothing)."""
        return ""

    def aborted(self, exc: LiveLoopError) -> str:
        """The message of an aborted trial."""
        return str(exc)

    def closed(self) -> None:
        """After the recorder closed."""

    def score(self, live: Any) -> None:
        """Fill the result's figures from the samples (and judge them)."""
        raise NotImplementedError

    def check(self, live: Any, path: Path) -> None:
        """Fail the result unless the recording (flushed) holds the samples scored."""
        raise NotImplementedError

    def metadata(self, recording: str) -> dict[str, str]:
        """The verdict for the file's metadata (``recording``: the recorder's report, JSON)."""
        raise NotImplementedError

    def after(self, live: Any) -> None:
        """After the recording is closed, for a trial that ran."""


class TrialRunner:
    """Runs, records, scores and publishes the optimizer's live trials.

    Parameters
    ----------
    node
        The optimizer's node (logger, clock, publishers, the rate parameter).
    record_node
        The recorder's node (its subscriptions have their own executor and thread).
    client : LoopClient
        The loop's client.
    graph : LoopGraph
        The loop's guards.
    source : {"twin", "rig"}
        What the loop runs on.
    period_s : float
        The loop's sample period [s].
    delay : int
        The loop's command delay [samples].
    out_dir : Path
        Where recordings and plots go (absolute).
    plant : callable
        The loop's current model (None while unknown).
    busy : threading.Lock
        Held while a trial or a co-design runs.
    """

    def __init__(
        self,
        node: Any,
        record_node: Any,
        client: LoopClient,
        graph: LoopGraph,
        *,
        source: str,
        period_s: float,
        delay: int,
        out_dir: Path,
        plant: Callable[[], PlantParameters | None],
        busy: threading.Lock,
    ) -> None:
        from sftb_msgs.msg import DisturbanceTrialResult, TrialResult

        self.node, self.record_node, self.client, self.graph = node, record_node, client, graph
        self.source, self.period_s, self.delay = source, period_s, delay
        self.out_dir, self.plant, self.busy = out_dir, plant, busy
        self.namespace = node.get_namespace()
        self.pub_trial = node.create_publisher(TrialResult, "trial_result", 10)
        self.pub_disturbance = node.create_publisher(
            DisturbanceTrialResult, "disturbance_result", 10
        )
        self._chain_msgs: dict[str, Any] = {}  # channel -> the twin's latest ChainParameters
        self._trial_count = 0

    # --- the skeleton ---------------------------------------------------------------------

    def record(self, result, meta: dict[str, Any], steps: _Steps) -> Any:
        """Run ``steps`` recorded to ``result.mcap_path``; fills ``result``, returns the
        samples (None if the trial did not run). The file's metadata are ``meta`` and the
        verdict, written after the recording was checked as written (flushed), so that the
        file says what the user is told."""
        from sftb_optimizer.recording.mcap_io import TrialRecording

        live = None
        path = Path(result.mcap_path)
        with TrialRecording(path, {k: json.dumps(v) for k, v in meta.items()}) as rec:
            recorder = self.trial_recorder(rec)
            try:
                loop = steps.start()
                self.client.spin_until(
                    lambda: recorder.matched(loop), 10.0, "the recorder's subscriptions"
                )
                recorder.begin()
                live = steps.run()
                result.message = self._await_recording(
                    recorder, loop, steps.last_stamp_ns(live)
                ) or steps.problem(live)
                result.status = result.STATUS_FAILED if result.message else result.STATUS_OK
            except LiveLoopError as exc:
                result.status = result.STATUS_ABORTED
                result.message = steps.aborted(exc)
                self.node.get_logger().error(f"trial {result.trial_id} aborted: {result.message}")
            finally:
                recorder.close()
                steps.closed()
            if live is not None:
                steps.score(live)
                rec.flush()
                steps.check(live, path)
            rec.add_metadata(rec.metadata_name, steps.metadata(json.dumps(recorder.report())))
        if live is not None:
            steps.after(live)
        result.header.stamp = self.node.get_clock().now().to_msg()
        return live

    def trial_recorder(self, rec):
        """A recorder of the namespace for one trial's file: lockstep trials on their
        samples' stamps, rig trials on the wall clock (one time base per file); on the
        recorder's node, in a thread of its own (publish time = the sender's stamp)."""
        from sftb_optimizer.recording.recorder import RecorderThread

        twin = self.source == "twin"
        return RecorderThread(
            self.record_node,
            rec,
            namespace=self.namespace,
            clock=twin,  # a rig's loop has no /clock
            time_base="stamp" if twin else "wall",
            trial=True,
        )

    def _await_recording(self, recorder, topics: list[str], last_stamp_ns: int) -> str:
        """Spin until ``recorder`` has every one of ``topics`` up to the trial's last sample
        (stamped ``last_stamp_ns`` [ns]), at most :data:`RECORDING_CATCH_UP_S`.

        Returns
        -------
        str
            ``""``, or which topics the recording lacks the end of.
        """
        with contextlib.suppress(LiveLoopError):  # the timeout: reported below
            self.client.spin_until(
                lambda: not recorder.behind(topics, last_stamp_ns),
                RECORDING_CATCH_UP_S,
                "the recording",
            )
        if behind := recorder.behind(topics, last_stamp_ns):
            return (
                f"the recording lacks the trial's last samples on {', '.join(behind)} "
                f"({RECORDING_CATCH_UP_S:g} s after the trial)"
            )
        return ""

    def check_recording(
        self, result, trial: LiveTrial, path: Path, topic: str = CONTROLLER_STATE_TOPIC
    ) -> None:
        """Fail ``result`` unless the recording as written so far (flushed, not closed) holds
        every sample of the lockstep trial (``topic``: the controller's state topic, relative
        to the namespace), in the trial's own episode
        (:func:`~sftb_optimizer.trials.checks.trial_episode`)."""
        from sftb_optimizer.recording.mcap_read import read_messages

        topic = self.graph.topic(topic)
        received = sorted(
            read_messages(path, [topic], written=True), key=lambda m: m.publish_time_ns
        )
        states = [(m.log_time_ns, m.message.header.frame_id, m.message.error_pa) for m in received]
        self._compare(result, trial, trial_episode(states), topic)

    def check_rig_recording(self, result, trial: LiveTrial, path: Path) -> None:
        """Fail ``result`` unless the recording as written so far holds every controller state
        of the rig trial (keyed by its wall-clock stamp: logged when received) with the error the
        indices used."""
        from sftb_optimizer.recording.mcap_read import read_messages

        topic = self.graph.topic(CONTROLLER_STATE_TOPIC)
        recorded: dict[int, float] = {}
        for m in read_messages(path, [topic], written=True):
            stamp = m.message.header.stamp
            recorded.setdefault(stamp.sec * 1_000_000_000 + stamp.nanosec, m.message.error_pa)
        self._compare(result, trial, recorded, topic)

    @staticmethod
    def _compare(result, trial: LiveTrial, recorded: dict[int, float], topic: str) -> None:
        if message := recording_mismatch(trial.stamps_ns, trial.e, recorded, topic):
            result.status, result.message = result.STATUS_FAILED, message

    def next_id(self, prefix: str) -> str:
        """A fresh id whose files do not exist yet (the count grows past any taken one)."""
        while True:
            self._trial_count += 1
            trial_id = f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}-{self._trial_count:03d}"
            if not existing_trial_files(self.out_dir, trial_id):
                return trial_id

    def note_rate(self, steps_per_s: float) -> None:
        """Publish the lockstep rate of the trial that just ran as :data:`RATE_PARAMETER`."""
        from rclpy.parameter import Parameter

        self.node.set_parameters([Parameter(RATE_PARAMETER, value=float(steps_per_s))])

    # --- chirp trials ---------------------------------------------------------------------

    def run_trial(
        self,
        profile: ChirpProfile,
        gains: tuple[float, float] | None,
        trial_id: str,
        context: dict[str, Any] | None = None,
        timeout_s: float = 0.0,
    ):
        """Run, record and score one live trial; returns (TrialResult msg, LiveTrial or None).

        Parameters
        ----------
        profile
            The chirp.
        gains
            ``(kp, ki)`` to set on the controller first, or None to keep its gains.
        trial_id
            Name of the trial (and of its MCAP file).
        context
            Extra configuration written to the recording's metadata.
        timeout_s
            The longest run [s] (the client's wait); 0: the optimizer's own bound from the
            trial's length (:func:`~sftb_optimizer.trials.checks.trial_timeout_s`).
        """
        from sftb_msgs.msg import TrialResult

        result = TrialResult(trial_id=trial_id, source=self.source)
        profile.fill_msg(result.profile)
        result.period_s, result.delay_samples = self.period_s, self.delay
        try:  # refused before anything is written or run
            check_duration(profile.duration_s)
            self.out_dir.mkdir(parents=True, exist_ok=True)
            check_new_trial_id(self.out_dir, trial_id)
            self.graph.require_partners()
        except (TrialRequestError, LiveLoopError, OSError) as exc:
            refused = isinstance(exc, LiveLoopError)
            result.status = TrialResult.STATUS_ABORTED if refused else TrialResult.STATUS_FAILED
            result.message = f"refused: {exc}"
            self.node.get_logger().error(f"trial {trial_id} {result.message}")
            result.header.stamp = self.node.get_clock().now().to_msg()
            self.pub_trial.publish(result)
            return result, None
        result.mcap_path = str(self.out_dir / f"{trial_id}.mcap")
        meta = {
            "trial_id": trial_id,
            "source": self.source,
            "period_s": self.period_s,
            "delay": self.delay,
            "profile": dataclasses.asdict(profile) | {"frequency_fn": None, "phase_fn": None},
            **(context or {}),
        }
        trial = self.record(result, meta, _ChirpSteps(self, result, profile, gains, timeout_s))
        self.pub_trial.publish(result)
        return result, trial

    def on_run_trial(self, request, response):
        """The ``~/run_trial`` service (one run at a time)."""
        from sftb_msgs.msg import TrialResult

        if not self.busy.acquire(blocking=False):
            response.result = TrialResult(
                status=TrialResult.STATUS_FAILED, message="optimizer busy with another run"
            )
            return response
        trial_id = request.trial_id or self.next_id("trial")
        try:
            profile = profile_from_msg(request.profile)
            gains = (request.gains.kp, request.gains.ki) if request.use_gains else None
            wait_s = request.timeout_s if math.isfinite(request.timeout_s) else 0.0
            response.result, _ = self.run_trial(profile, gains, trial_id, None, max(wait_s, 0.0))
        except (ChirpError, ValueError) as exc:
            response.result = TrialResult(
                trial_id=trial_id, status=TrialResult.STATUS_FAILED, message=f"refused: {exc}"
            )
        except Exception as exc:  # no request may end the node: report it as the trial's
            self.node.get_logger().error(f"trial {trial_id} failed: {exc!r}")
            response.result = TrialResult(
                trial_id=trial_id,
                status=TrialResult.STATUS_FAILED,
                message=f"internal error: {type(exc).__name__}: {exc}",
            )
        finally:
            self.busy.release()
        return response

    # --- disturbance-rejection trials (chain twins) ---------------------------------------

    def _chain_twin(self) -> tuple[list[str], Any]:
        """The chain twin's channels and description (from its latched ``chain_parameters``)."""
        from sftb_msgs.msg import ChainParameters
        from sftb_sim.chain import DescriptionError, description_from_text

        twin = self.client.twin_node
        channels = self.client.get_parameters(twin, ["channels"])["channels"]
        if not channels:
            raise LiveLoopError(
                f"{twin} is not a chain twin (no channels; start it with -p model:=rftb): for "
                "the SFTB run sftb-trial (chirp trials) or sftb-optimize (co-design)"
            )
        latched = latched_qos()
        for channel in channels:
            if channel not in self._chain_msgs:
                self._chain_msgs[channel] = None
                self.graph.node.create_subscription(
                    ChainParameters,
                    f"{channel}/{CHAIN_PARAMETERS_TOPIC}",
                    lambda msg, c=channel: self._chain_msgs.__setitem__(c, msg),
                    latched,
                )
        self.client.spin_until(
            lambda: all(self._chain_msgs[c] is not None for c in channels),
            10.0,
            "the twin's chain parameters",
        )
        first = self._chain_msgs[channels[0]]
        try:
            return list(channels), description_from_text(first.description, f"{first.model} (twin)")
        except DescriptionError as exc:
            raise LiveLoopError(f"the twin's description is unusable: {exc}") from None

    def run_disturbance_trial(
        self, profile_msg, gains: list | None, trial_id: str, timeout_s: float = 0.0
    ):
        """Run, record and score one disturbance-rejection trial on every channel.

        Parameters
        ----------
        profile_msg
            The trial (``sftb_msgs/DisturbanceProfile``; ``duration_s`` 0: the nominal trial).
        gains
            ``[(kp, ki), ...]`` per channel to set first, or None to keep the controllers'.
        trial_id
            Name of the trial (and of its MCAP and PNG files).
        timeout_s
            Longest run of the trial's samples [s]; 0: the optimizer's own bound from the
            trial's length (:func:`~sftb_optimizer.trials.checks.trial_timeout_s`).

        Returns
        -------
        sftb_msgs.msg.DisturbanceTrialResult

        Raises
        ------
        LiveLoopError
            If the twin is not a chain twin or does not answer.
        ValueError
            If the profile or the gains are invalid (nothing is run).
        """
        from sftb_msgs.msg import DisturbanceSignal, DisturbanceTrialResult
        from sftb_optimizer.design.disturbance import DisturbanceTrial

        channels, description = self._chain_twin()
        trial = DisturbanceTrial.from_msg(profile_msg, description)
        if gains is not None and len(gains) != len(channels):
            raise ValueError(
                f"gains: one pair per channel ({', '.join(channels)}), got {len(gains)}"
            )
        result = DisturbanceTrialResult(trial_id=trial_id, model=description.name)
        trial.fill_msg(result.profile, DisturbanceSignal)
        result.period_s, result.delay_samples = self.period_s, self.delay
        self.out_dir.mkdir(parents=True, exist_ok=True)
        result.mcap_path = str(self.out_dir / f"{trial_id}.mcap")
        meta = {
            "trial_id": trial_id,
            "kind": "disturbance",
            "model": description.name,
            "channels": channels,
            "source": self.source,
            "period_s": self.period_s,
            "delay": self.delay,
            "trial": trial.to_json(),
        }
        steps = _DisturbanceSteps(self, result, trial, channels, gains, timeout_s)
        self.record(result, meta, steps)
        self.pub_disturbance.publish(result)
        return result

    def on_run_disturbance_trial(self, request, response):
        """The ``~/run_disturbance_trial`` service (one run at a time)."""
        from sftb_msgs.msg import DisturbanceTrialResult

        if not self.busy.acquire(blocking=False):
            response.result = DisturbanceTrialResult(
                status=DisturbanceTrialResult.STATUS_FAILED,
                message="optimizer busy with another run",
            )
            return response
        try:
            gains = [(g.kp, g.ki) for g in request.gains] if request.use_gains else None
            trial_id = request.trial_id or self.next_id("disturbance")
            wait_s = request.timeout_s if math.isfinite(request.timeout_s) else 0.0
            response.result = self.run_disturbance_trial(
                request.profile, gains, trial_id, max(wait_s, 0.0)
            )
        except (LiveLoopError, ValueError) as exc:
            response.result = DisturbanceTrialResult(
                status=DisturbanceTrialResult.STATUS_FAILED, message=str(exc)
            )
            self.node.get_logger().error(f"disturbance trial refused: {exc}")
        finally:
            self.busy.release()
        return response


class _ChirpSteps(_Steps):
    """A chirp trial of the SFTB loop (lockstep on the twin, real time on a rig)."""

    def __init__(self, runner: TrialRunner, result, profile, gains, timeout_s: float) -> None:
        self.runner, self.result, self.profile = runner, result, profile
        self.gains, self.timeout_s = gains, timeout_s
        self.rig = runner.source == "rig"  # wall clock: no /clock, no twin to reset

    def start(self) -> list[str]:
        runner, client = self.runner, self.runner.client
        if self.gains is not None:
            ok, reason = client.set_gains(
                *self.gains, source=f"sftb-optimizer: gains of trial {self.result.trial_id}"
            )
            if not ok:
                raise LiveLoopError(f"controller rejected the gains: {reason}")
        values = client.get_parameters(client.controller_node, ["kp", "ki"])
        self.result.gains = gains_msg(
            runner.node, values["kp"], values["ki"], "controller", "gains of the trial"
        )
        plant = runner.plant()
        if plant is not None and (self.rig or runner.graph.publishers(PLANT_PARAMETERS_TOPIC)):
            # the rig's model file, or the twin's model while that twin lives
            plant.fill_msg(self.result.parameters)
        loop = loop_topics(runner.namespace, [""])
        if self.rig:
            loop.remove("/clock")
        return loop

    def run(self) -> LiveTrial:
        runner, client = self.runner, self.runner.client
        run = client.run_rig_trial if self.rig else client.run_trial
        timeout_s = self.timeout_s or trial_timeout_s(
            self.profile.duration_s, runner.period_s, runner.source
        )
        client.guard = lambda: runner.graph.publisher_problem(strict=False)
        started = time.monotonic()
        try:
            trial = run(self.profile, runner.period_s, timeout_s)
        finally:
            client.guard = None
        if not self.rig and (run_s := time.monotonic() - started) >= RATE_MIN_RUN_S:
            runner.note_rate(len(trial.stamps_ns) / run_s)
        return trial

    def last_stamp_ns(self, live: LiveTrial) -> int:
        return int(live.stamps_ns[-1])

    def problem(self, live: LiveTrial) -> str:
        return rig_sample_problem(live.stamps_ns, self.runner.period_s) if self.rig else ""

    def aborted(self, exc: LiveLoopError) -> str:
        # A second publisher explains most aborts (e.g. a reference that differs from the
        # profile): name it rather than the symptom.
        who = self.runner.graph.publisher_problem(strict=False)
        return f"{who} ({exc})" if who else str(exc)

    def closed(self) -> None:
        if self.rig:  # the rig streams on: let the executor drop the recorder's readers
            self.runner.client.destroy_subscriptions([])

    def score(self, live: LiveTrial) -> None:
        """Indices, saturation and divergence of the trial, its verdict (ok only for a loop
        that neither diverged nor saturated persistently) and its plot."""
        result = self.result
        m = error_metrics(live.t, live.e)
        result.iae, result.ise, result.itae, result.itse = m.iae, m.ise, m.itae, m.itse
        result.max_abs_error_pa, result.samples = m.max_abs_error_pa, m.samples
        verdict = trial_verdict(self.profile, live.e, live.saturated, live.faults)
        result.saturated_fraction, result.diverged = verdict.saturated_fraction, verdict.diverged
        if result.status == "ok" and verdict.status != "ok":
            result.status, result.message = verdict.status, verdict.reason
            self.runner.node.get_logger().error(
                f"trial {result.trial_id} {verdict.status}: {verdict.reason}"
            )
        if verdict.status == "failed":
            return  # nothing finite to plot
        try:
            self._plot(live)
        except (ValueError, OSError) as exc:
            if result.status == "ok":
                result.status = "failed"
            result.message = "; ".join(filter(None, [result.message, f"plot not written: {exc}"]))

    def _plot(self, live: LiveTrial) -> None:
        """The trial in the thesis's Fig. 7 layout, next to its MCAP."""
        from sftb_optimizer.views import plots

        runner, result = self.runner, self.result
        how = "rig, real time" if self.rig else "deployed lockstep"
        loop = f"{how}, Ts = {runner.period_s:g} s, delay {runner.delay}"
        plots.trial_figure(
            runner.out_dir / f"{result.trial_id}.png",
            live.t,
            live.r,
            live.y,
            live.u,
            live.e,
            f"Trial {result.trial_id} ({runner.source}): IAE {result.iae:.6g} Pa*s",
            {"loop": loop, "gains": f"kp={result.gains.kp:g}, ki={result.gains.ki:g}"},
        )

    def check(self, live: LiveTrial, path: Path) -> None:
        check = self.runner.check_rig_recording if self.rig else self.runner.check_recording
        check(self.result, live, path)

    def metadata(self, recording: str) -> dict[str, str]:
        result = self.result
        return {
            "status": result.status,
            "message": result.message,
            "iae": str(result.iae),
            "ise": str(result.ise),
            "itae": str(result.itae),
            "itse": str(result.itse),
            "samples": str(result.samples),
            "recording": recording,
            "saturated_fraction": str(result.saturated_fraction),
            "diverged": str(result.diverged),
        }


class _DisturbanceSteps(_Steps):
    """A disturbance-rejection trial on every channel of a chain twin, in lockstep."""

    def __init__(
        self, runner: TrialRunner, result, trial, channels: list[str], gains, timeout_s: float
    ) -> None:
        self.runner, self.result, self.trial = runner, result, trial
        self.channels, self.gains, self.timeout_s = channels, gains, timeout_s
        self.used: dict[str, dict] = {}

    def start(self) -> list[str]:
        client = self.runner.client
        for channel, pair in zip(self.channels, self.gains or [], strict=False):
            ok, reason = client.set_parameters(
                client.channel_controller(channel), {"kp": float(pair[0]), "ki": float(pair[1])}
            )
            if not ok:
                raise LiveLoopError(f"controller of {channel} rejected the gains: {reason}")
        client.wait_channels(self.channels)
        self.used = {
            c: client.get_parameters(client.channel_controller(c), ["kp", "ki"])
            for c in self.channels
        }
        return loop_topics(self.runner.namespace, self.channels)

    def run(self) -> dict[str, LiveTrial]:
        runner = self.runner
        timeout_s = self.timeout_s or (
            trial_timeout_s(self.trial.duration_s, runner.period_s) * len(self.channels)
        )
        return runner.client.run_disturbance_trial(
            self.trial, self.channels, runner.period_s, timeout_s
        )

    def last_stamp_ns(self, live: dict[str, LiveTrial]) -> int:
        return max(int(t.stamps_ns[-1]) for t in live.values())

    def score(self, live: dict[str, LiveTrial]) -> None:
        self.result.channels = [
            _channel_result(c, live[c], self.trial, self.used[c]) for c in self.channels
        ]

    def check(self, live: dict[str, LiveTrial], path: Path) -> None:
        for channel in self.channels:
            self.runner.check_recording(
                self.result, live[channel], path, f"{channel}/controller_state"
            )

    def metadata(self, recording: str) -> dict[str, str]:
        return {
            "status": self.result.status,
            "message": self.result.message,
            "channels": json.dumps([message_to_dict(m) for m in self.result.channels]),
            "recording": recording,
        }

    def after(self, live: dict[str, LiveTrial]) -> None:
        self.result.plot_path = str(self._plot(live))

    def _plot(self, live: dict[str, LiveTrial]) -> Path:
        """Each channel's pressure against the reference, the disturbances marked."""
        from sftb_optimizer.views import plots
        from sftb_sim.chain import StepDisturbance

        runner, result, trial = self.runner, self.result, self.trial
        events = {
            f"{name}: step of {s.height:g} at {s.time_s:g} s": s.time_s
            for name, s in trial.signals.items()
            if isinstance(s, StepDisturbance)
        }
        turning = [
            f"{name}: {s.amplitude:g} at {s.rpm:g} rpm"
            for name, s in trial.signals.items()
            if not isinstance(s, StepDisturbance)
        ]
        panels = {
            m.channel: (
                live[m.channel].r,
                live[m.channel].y,
                f"kp={m.kp:g}, ki={m.ki:g}: steady-state error {m.steady_state_error_pa:.4g} Pa, "
                f"peak deviation {m.peak_deviation_pa:.4g} Pa, recovery {m.recovery_time_s:.4g} s",
            )
            for m in result.channels
        }
        first = next(iter(live.values()))
        return plots.disturbance_figure(
            runner.out_dir / f"{result.trial_id}.png",
            first.t,
            panels,
            result.channels[0].band_pa,
            events,
            trial.window_s,
            f"Disturbance rejection {result.trial_id} ({result.model}, {runner.source})",
            {
                "loop": f"deployed lockstep, Ts = {runner.period_s:g} s, delay {runner.delay}",
                "periodic": ", ".join(turning) or "none",
            },
        )


def _channel_result(channel: str, samples: LiveTrial, trial, gains: dict):
    """One channel's figures (:func:`sftb_optimizer.design.disturbance.disturbance_metrics`)."""
    from sftb_msgs.msg import ChannelDisturbanceResult
    from sftb_optimizer.design.disturbance import disturbance_metrics

    figures = disturbance_metrics(
        samples.t,
        samples.e,
        trial.reference_pa,
        trial.event_time_s,
        trial.window_s,
        trial.band_fraction,
        trial.rotation_rad_s,
    )
    errors = error_metrics(samples.t, samples.e)
    msg = ChannelDisturbanceResult(
        channel=channel,
        kp=float(gains["kp"]),
        ki=float(gains["ki"]),
        iae=errors.iae,
        ise=errors.ise,
        samples=samples.t.size,
        faults=samples.faults,
    )
    for name, value in dataclasses.asdict(figures).items():
        setattr(msg, name, math.nan if value is None else float(value))
    return msg
