"""``sftb-optimizer``: chirp trials through the live loop, co-design, verification, gain push.

Serves, in its namespace (default ``/sftb``):

``~/run_trial`` (sftb_msgs/RunTrial)
    Sets the gains on the controller (when asked), records every topic of the namespace and
    ``/clock`` to one MCAP file, runs the chirp through the live loop in lockstep (twin
    reset, controller profile), computes the indices from the recorded ``controller_state``
    and publishes ``trial_result``.
``~/optimize`` (sftb_msgs/Optimize action)
    Runs a co-design (:func:`sftb_optimizer.design.codesign.optimize_design`) from the live design
    (the twin's plant, the controller's gains) with progress feedback; verifies the result
    by a live trial; publishes the latched ``gains`` and ``recommended_parameters``; with
    ``push``, leaves the gains on the controller only if the design meets its margins at the
    controller's actual period and delay and the live trial matches the predicted index.
    Otherwise the controller (and the twin) get their previous settings back and the result
    says why. A second goal while one runs is rejected.
``~/run_disturbance_trial`` (sftb_msgs/RunDisturbanceTrial)
    Against a chain twin (``sftb-twin -p model:=rftb``, one ``sftb-controller`` per channel in
    the namespace ``<namespace>/<channel>``): sets the channels' gains (when asked), records
    the namespace to one MCAP file, runs the disturbance-rejection trial
    (:mod:`sftb_optimizer.design.disturbance`) on every channel at once in lockstep, scores each
    channel (steady-state error, peak deviation, recovery time, ...) from its recorded
    ``controller_state``, plots each channel's pressure against the reference with the
    disturbances marked, and publishes ``disturbance_result``.

The recommended mechanical design goes on ``recommended_parameters``, not on
``plant_parameters``: the controller validates gains against ``plant_parameters`` (the
twin's model of the machine it drives), which a recommendation must not replace.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sftb_controller.chirp import ChirpError, ChirpProfile, thesis_chirp
from sftb_controller.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG
from sftb_optimizer.design.metrics import error_metrics
from sftb_optimizer.ros.live import LiveLoopError, LiveTrial, LoopClient
from sftb_optimizer.trials.checks import (
    RATE_MIN_RUN_S,
    RATE_PARAMETER,
    TrialRequestError,
    check_duration,
    check_new_trial_id,
    check_starts,
    floors_at_least,
    late_command_note,
    rig_sample_problem,
    start_violations,
    trial_timeout_s,
    trial_verdict,
)
from sftb_sim.contracts import DEFAULT_DELAY, DEFAULT_PERIOD_S
from sftb_sim.plant import ParameterError, PlantParameters
from sftb_sim.rosutil import (
    NodeParameter,
    UnknownParameterError,
    apply_network_defaults,
    declare_parameters,
    latched_qos,
    message_to_dict,
    node_parser,
    parameter_type_reason,
    publisher_nodes,
    publisher_problem,
    reject_unknown_parameters,
    stacks_on_sigusr1,
)

#: Relative difference allowed between a live lockstep trial and the prediction [1]. The
#: lockstep loop runs the offline arithmetic, so anything above rounding is a fault.
TWIN_TOLERANCE = 1e-6
#: The same on a rig, where the model is only a model [1] (without a model file's noise).
RIG_TOLERANCE = 0.10
#: On a rig with a fitted model, a live IAE may differ from the predicted one by
#: ``RIG_IAE_NOISE_FACTOR * sqrt(2 * noise_variance) * duration`` [Pa*s]:
#: ``|IAE_live - IAE_model| <= int |y_live - y_model| dt <= T * rms(y_live - y_model)``
#: (Cauchy-Schwarz), and with the model right ``y_live - y_model`` is two independent noise
#: records of the fit's residual variance (rms ``sqrt(2) s``); the factor 3 covers the
#: closed loop's answer to that noise and what the fit left unexplained.
RIG_IAE_NOISE_FACTOR = 3.0
#: How long a trial's recording may take to reach the trial's last sample on every loop
#: topic [s]. A reader that missed samples (its shared-memory port overflowed) is sent them
#: again at the writer's next heartbeat (``sftb_sim/fastdds_profiles.xml``: every 20 ms; the
#: Fast DDS default of 3 s held such a recording's tail back for 6 s, measured).
RECORDING_CATCH_UP_S = 5.0
#: How long a trial waits for the graph to name every publisher of the loop's topics
#: before it refuses to start on a second (or foreign) one [s]: a node that has just started
#: is listed under its name only after its discovery information arrives.
GRAPH_SETTLE_S = 2.0


def _compare_recorded(result, trial: LiveTrial, recorded: dict[int, float], topic: str) -> None:
    """Fail ``result`` unless ``recorded`` (log time [ns] -> error [Pa] of the recording's
    states on ``topic``) has every sample of ``trial`` with the same error."""
    from sftb_msgs.msg import TrialResult

    missing = [int(s) for s in trial.stamps_ns if int(s) not in recorded]
    differ = [int(s) for s, e in zip(trial.stamps_ns, trial.e, strict=True)
              if int(s) in recorded and recorded[int(s)] != e]  # fmt: skip
    if missing or differ:
        result.status = TrialResult.STATUS_FAILED
        result.message = (
            f"the recording lacks {len(missing)} and differs in {len(differ)} of "
            f"{trial.stamps_ns.size} controller states on {topic}"
        )


#: The node's parameters (fixed at start), and the rate it publishes for its clients.
PARAMETERS = (
    NodeParameter("period", DEFAULT_PERIOD_S, "the loop's sample period [s] (as the twin's)"),
    NodeParameter("delay", DEFAULT_DELAY, "the loop's command delay [samples] (as the twin's)"),
    NodeParameter(
        "out_dir", "out", "recordings and reports (relative: to the working directory; printed "
        "absolute)",
    ),
    NodeParameter("source", "twin", "twin|rig (rig: the wall clock, no twin to reset)"),
    NodeParameter("twin", "twin", "the twin's node name (in the optimizer's namespace)"),
    NodeParameter(
        "controller", "controller", "the controller's node name (in the optimizer's namespace)"
    ),
    NodeParameter(
        "tolerance", 0.0, f"live vs predicted, relative [1] (0: {TWIN_TOLERANCE:g} on the twin;"
        f" on a rig {RIG_TOLERANCE:g}, or for the IAE with a model_file the bound from the "
        "fit's noise)",
    ),
    NodeParameter(
        "model_file", "", "a rig's model (source rig): a params file as sftb-calibrate writes it"
    ),
    NodeParameter(
        RATE_PARAMETER, 0.0, "set by the node: the latest lockstep trial's rate [samples/s]",
        read_only=False,
    ),
)  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-optimizer``."""
    return node_parser(
        "sftb-optimizer",
        "Optimizer node: chirp trials (~/run_trial), disturbance trials "
        "(~/run_disturbance_trial) and co-design (the Optimize action ~/optimize) against the "
        "live loop, each recorded to MCAP; tuned gains are pushed only when their margins hold "
        "and the live trial matches the prediction.",
        PARAMETERS,
        "optimizer",
    )


def profile_from_msg(msg) -> ChirpProfile:
    """The trial's profile: the thesis chirp when ``kind`` is empty, else the message's."""
    if not msg.kind:
        return thesis_chirp(noise_seed=int(msg.noise_seed))
    return ChirpProfile.from_msg(msg)


class OptimizerNode:
    """The ROS side of the optimizer."""

    def __init__(self, name: str, namespace: str) -> None:
        import rclpy.node
        from rclpy.action import ActionServer, CancelResponse
        from rclpy.callback_groups import ReentrantCallbackGroup

        from sftb_msgs.action import Optimize
        from sftb_msgs.msg import DisturbanceTrialResult, PIGains, PlantParameters, TrialResult
        from sftb_msgs.srv import RunDisturbanceTrial, RunTrial

        self.node = node = rclpy.node.Node(name, namespace=namespace)
        # RATE_PARAMETER: the clients' expected wall time of a trial (sftb-trial).
        cfg = declare_parameters(node, PARAMETERS)
        if cfg["source"] not in ("twin", "rig"):
            raise SystemExit(f"sftb-optimizer: source: must be twin or rig (got {cfg['source']!r})")
        self.period_s = float(cfg["period"])
        self.delay = int(cfg["delay"])
        self.source = cfg["source"]
        self.tolerance = float(cfg["tolerance"]) or (
            TWIN_TOLERANCE if self.source == "twin" else RIG_TOLERANCE
        )
        self.out_dir = Path(cfg["out_dir"]).absolute()  # paths in answers and logs: absolute
        self.model_file = cfg["model_file"]
        if self.model_file and self.source != "rig":
            raise SystemExit(
                "sftb-optimizer: model_file: only with source:=rig (a twin publishes its own "
                "model on plant_parameters)"
            )
        self.user_tolerance = float(cfg["tolerance"]) > 0.0
        self.namespace = node.get_namespace()
        # A second node for the loop: its clients and the recorder are spun by the thread
        # that runs a trial, while this node keeps serving goals, cancels and feedback.
        self.loop_node = rclpy.node.Node(f"{name}_loop", namespace=namespace)
        # The trial recorder's subscriptions: served by their own executor and thread.
        self.record_node = rclpy.node.Node(f"{name}_recorder", namespace=namespace)
        self.client = LoopClient(self.loop_node, namespace, cfg["twin"], cfg["controller"])
        if self.source == "rig":
            self.client.drop_state_stream()  # rig trials subscribe for their duration
        self.busy = threading.Lock()
        self.plant: PlantParameters | None = self._load_model(self.model_file)
        self._trial_count = 0

        latched = latched_qos()
        self._msgs = (PIGains, PlantParameters, TrialResult)
        self.pub_gains = node.create_publisher(PIGains, "gains", latched)
        self.pub_design = node.create_publisher(PlantParameters, "recommended_parameters", latched)
        self.pub_trial = node.create_publisher(TrialResult, "trial_result", 10)
        self.pub_disturbance = node.create_publisher(
            DisturbanceTrialResult, "disturbance_result", 10
        )
        self._chain_msgs: dict[str, Any] = {}  # channel -> the twin's latest ChainParameters
        self.loop_node.create_subscription(
            PlantParameters, "plant_parameters", self._on_plant, latched
        )
        group = ReentrantCallbackGroup()
        node.create_service(RunTrial, "~/run_trial", self._on_run_trial, callback_group=group)
        node.create_service(
            RunDisturbanceTrial,
            "~/run_disturbance_trial",
            self._on_run_disturbance_trial,
            callback_group=group,
        )
        self._action = ActionServer(
            node,
            Optimize,
            "~/optimize",
            execute_callback=self._execute,
            goal_callback=self._on_goal,
            cancel_callback=lambda handle: CancelResponse.ACCEPT,
            callback_group=group,
        )
        reject_unknown_parameters(node)
        node.get_logger().info(
            f"optimizer up: source {self.source}, period {self.period_s:g} s, delay "
            f"{self.delay}, recordings in {self.out_dir}"
        )

    # --- plumbing ---------------------------------------------------------------------------

    @staticmethod
    def _load_model(path: str) -> PlantParameters | None:
        """The model of a params file (as ``sftb-calibrate`` writes it), or None for ""."""
        if not path:
            return None
        from sftb_optimizer.calibration.calibrate import TWIN_SETTINGS
        from sftb_sim.plant import load_params_file

        try:
            return load_params_file(path, allowed_extra=TWIN_SETTINGS)[0]
        except (ParameterError, OSError) as exc:
            raise SystemExit(f"sftb-optimizer: model_file: {exc}") from None

    def verification_tolerance(self, objective: str, predicted: float, duration_s: float) -> float:
        """How far a live index may be from the predicted one [the index's unit].

        The ``tolerance`` parameter (relative) when set; on a rig with a ``model_file`` and
        the IAE, :data:`RIG_IAE_NOISE_FACTOR` times the noise bound from the model's
        ``noise_variance`` (the fit's residual variance) over ``duration_s`` [s]; else the
        source's default relative tolerance.
        """
        if (
            self.source == "rig"
            and self.model_file
            and objective == "iae"
            and not (self.user_tolerance)
        ):
            return RIG_IAE_NOISE_FACTOR * math.sqrt(2.0 * self.plant.noise_variance) * duration_s
        return self.tolerance * abs(predicted)

    def _on_plant(self, msg) -> None:
        if self.model_file:
            return  # the model file is the model
        try:
            self.plant = PlantParameters.from_msg(msg)
        except ParameterError as exc:
            self.node.get_logger().warning(f"twin's plant parameters unusable: {exc}")

    def _gains_msg(self, kp: float, ki: float, source: str, reason: str):
        msg = self._msgs[0](kp=float(kp), ki=float(ki), source=source, reason=reason)
        msg.header.stamp = self.node.get_clock().now().to_msg()
        return msg

    def _plant_msg(self, params: PlantParameters):
        msg = self._msgs[1]()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        return params.fill_msg(msg)

    def _controller_gains(self) -> tuple[float, float]:
        values = self.client.get_parameters(self.client.controller_node, ["kp", "ki"])
        return float(values["kp"]), float(values["ki"])

    def _live_plant(self) -> PlantParameters:
        if self.source == "rig" and self.plant is None:
            raise LiveLoopError(
                "no model of the rig: start sftb-optimizer with -p model_file:=FILE"
            )
        self.client.spin_until(lambda: self.plant is not None, 10.0, "the twin's plant model")
        if self.source == "twin" and not self._publishers("plant_parameters"):
            raise LiveLoopError(
                f"the twin's model is stale: no node publishes {self._topic('plant_parameters')} "
                "any more (the twin that latched it is gone); start sftb-twin"
            )
        return self.plant

    # --- who is on the loop's topics (issue 12 item 6, issue 13 item 1) -------------------

    def _topic(self, name: str) -> str:
        return f"{self.namespace.rstrip('/')}/{name}"

    def _chain_rig_hint(self) -> str:
        """Why a chirp trial or a co-design cannot run on this namespace's twin ("" when it
        can): it is a chain rig (an RFTB twin publishes ``<channel>/chain_parameters``, one
        controller per channel), and what to use instead. Read from the graph: at once."""
        prefix = self.namespace.rstrip("/") + "/"
        channels = sorted(
            name[len(prefix) : -len("/chain_parameters")]
            for name, _ in self.loop_node.get_topic_names_and_types()
            if name.startswith(prefix)
            and name.endswith("/chain_parameters")
            and name.count("/") == prefix.count("/") + 1
            and self.loop_node.count_publishers(name) > 0
        )
        if not channels:
            return ""
        controllers = ", ".join(f"{prefix}{c}/controller" for c in channels)
        return (
            f"{self.client.twin_node} is a chain rig with channels {', '.join(channels)} "
            f"(controllers {controllers}): chirp trials and co-design are for the SFTB only; "
            "for this rig run sftb-disturbance (its disturbance-rejection trial), and set one "
            f"channel's gains with sftb-gains --controller {prefix}{channels[0]}/controller"
        )

    def _require_sftb_loop(self, lookup: Callable[[], Any]) -> Any:
        """``lookup()`` of the SFTB loop's partners, refused at once on a chain rig; when
        the lookup fails (a partner missing), the chain rig's advice instead if the graph
        shows one by then (a twin that has just started is discovered within seconds)."""
        twin = self.source == "twin"
        if twin and (hint := self._chain_rig_hint()):
            raise LiveLoopError(hint)
        try:
            return lookup()
        except LiveLoopError as exc:
            raise LiveLoopError((twin and self._chain_rig_hint()) or str(exc)) from None

    def _publishers(self, name: str) -> list[str]:
        """Full names of the nodes publishing the namespace's topic ``name``."""
        return publisher_nodes(self.loop_node, self._topic(name))

    def _loop_publisher_problem(self, strict: bool = True) -> str:
        """A second (or, ``strict``, foreign) publisher on load_cell, command or the model
        topic, named ("" when the loop is one loop)."""
        twin = self.client.twin_node if self.source == "twin" else None
        expected = {
            self._topic("load_cell"): twin,
            self._topic("command"): self.client.controller_node,
            self._topic("plant_parameters"): twin,
        }
        publishers = {t: self._publishers(t.rsplit("/", 1)[1]) for t in expected}
        return publisher_problem(publishers, expected, strict=strict)

    def _require_one_loop(self) -> None:
        """Refuse (LiveLoopError naming them) while the loop's topics have a second or
        foreign publisher, after :data:`GRAPH_SETTLE_S` for the graph to name them."""
        deadline = time.monotonic() + GRAPH_SETTLE_S
        while problem := self._loop_publisher_problem():
            if time.monotonic() > deadline:
                raise LiveLoopError(problem)
            self.client.drain(0.1)

    def _controller_floors(self) -> tuple[float, float]:
        """The controller's margin floors [dB], [deg]: its read-only parameters
        ``min_gain_margin_db``, ``min_phase_margin_deg``, or the shared defaults of
        :mod:`sftb_controller.margins` when it does not declare them."""
        names = ["min_gain_margin_db", "min_phase_margin_deg"]
        try:
            values = self.client.get_parameters(self.client.controller_node, names)
        except ValueError:  # undeclared: the service answers no value at all
            values = {}
        gm, pm = (values.get(n) for n in names)
        return (
            float(gm) if isinstance(gm, float | int) else MIN_GAIN_MARGIN_DB,
            float(pm) if isinstance(pm, float | int) else MIN_PHASE_MARGIN_DEG,
        )

    # --- trials -----------------------------------------------------------------------------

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
        from sftb_optimizer.recording.mcap_io import TrialRecording

        result = TrialResult(trial_id=trial_id, source=self.source)
        profile.fill_msg(result.profile)
        result.period_s, result.delay_samples = self.period_s, self.delay
        try:  # refused before anything is written or run
            check_duration(profile.duration_s)
            self.out_dir.mkdir(parents=True, exist_ok=True)
            check_new_trial_id(self.out_dir, trial_id)
            self._require_sftb_loop(
                lambda: self.client.require_partners(twin=self.source == "twin")
            )
            self._require_one_loop()
        except (TrialRequestError, LiveLoopError, OSError) as exc:
            result.status = (
                TrialResult.STATUS_ABORTED
                if isinstance(exc, LiveLoopError)
                else TrialResult.STATUS_FAILED
            )
            result.message = f"refused: {exc}"
            self.node.get_logger().error(f"trial {trial_id} {result.message}")
            result.header.stamp = self.node.get_clock().now().to_msg()
            self.pub_trial.publish(result)
            return result, None
        path = self.out_dir / f"{trial_id}.mcap"
        result.mcap_path = str(path)
        trial: LiveTrial | None = None
        meta = {
            "trial_id": trial_id,
            "source": self.source,
            "period_s": self.period_s,
            "delay": self.delay,
            "profile": dataclasses.asdict(profile) | {"frequency_fn": None, "phase_fn": None},
            **(context or {}),
        }
        with TrialRecording(path, {k: json.dumps(v) for k, v in meta.items()}) as rec:
            rig = self.source == "rig"  # wall clock: no /clock, no twin to reset
            recorder = self._trial_recorder(rec)
            try:
                if gains is not None:
                    ok, reason = self.client.set_gains(
                        *gains, source=f"sftb-optimizer: gains of trial {path.stem}"
                    )
                    if not ok:
                        raise LiveLoopError(f"controller rejected the gains: {reason}")
                kp, ki = self._controller_gains()
                result.gains = self._gains_msg(kp, ki, "controller", "gains of the trial")
                if self.plant is not None and (rig or self._publishers("plant_parameters")):
                    # the rig's model file, or the twin's model while that twin lives
                    self.plant.fill_msg(result.parameters)
                loop = self._loop_topics([""])
                if rig:
                    loop.remove("/clock")
                self.client.spin_until(
                    lambda: recorder.matched(loop), 10.0, "the recorder's subscriptions"
                )
                recorder.begin()
                run = self.client.run_rig_trial if rig else self.client.run_trial
                self.client.guard = lambda: self._loop_publisher_problem(strict=False)
                started = time.monotonic()
                try:
                    trial = run(profile, self.period_s, timeout_s or trial_timeout_s(
                        profile.duration_s, self.period_s, self.source))  # fmt: skip
                finally:
                    self.client.guard = None
                if not rig and (run_s := time.monotonic() - started) >= RATE_MIN_RUN_S:
                    self._note_rate(len(trial.stamps_ns) / run_s)
                result.message = self._await_recording(recorder, loop, int(trial.stamps_ns[-1]))
                if rig and not result.message:
                    result.message = rig_sample_problem(trial.stamps_ns, self.period_s)
                result.status = (
                    TrialResult.STATUS_FAILED if result.message else TrialResult.STATUS_OK
                )
            except LiveLoopError as exc:
                # A second publisher explains most aborts (e.g. a reference that differs from
                # the profile): name it rather than the symptom.
                who = self._loop_publisher_problem(strict=False)
                result.status = TrialResult.STATUS_ABORTED
                result.message = f"{who} ({exc})" if who else str(exc)
                self.node.get_logger().error(f"trial {trial_id} aborted: {result.message}")
            finally:
                recorder.close()
                if rig:  # the rig streams on: let the executor drop the recorder's readers
                    self.client.destroy_subscriptions([])
            if trial is not None:
                self._judge(result, trial, profile)
                # The recording is checked as written (flushed) before the verdict goes into
                # its metadata, so the file says what the user is told.
                rec.flush()
                check = self._check_rig_recording if rig else self._check_recording
                check(result, trial, path)
            rec.add_metadata(
                rec.metadata_name,
                {
                    "status": result.status,
                    "message": result.message,
                    "iae": str(result.iae),
                    "ise": str(result.ise),
                    "itae": str(result.itae),
                    "itse": str(result.itse),
                    "samples": str(result.samples),
                    "recording": json.dumps(recorder.report()),
                    "saturated_fraction": str(result.saturated_fraction),
                    "diverged": str(result.diverged),
                },
            )
        result.header.stamp = self.node.get_clock().now().to_msg()
        self.pub_trial.publish(result)
        return result, trial

    def _note_rate(self, steps_per_s: float) -> None:
        """Publish the lockstep rate of the trial that just ran as :data:`RATE_PARAMETER`."""
        from rclpy.parameter import Parameter

        self.node.set_parameters([Parameter(RATE_PARAMETER, value=float(steps_per_s))])

    def _trial_recorder(self, rec):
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

    def _judge(self, result, trial: LiveTrial, profile: ChirpProfile) -> None:
        """Indices, saturation and divergence of a trial that ran, its verdict (ok only
        for a loop that neither diverged nor saturated persistently) and its plot."""
        m = error_metrics(trial.t, trial.e)
        result.iae, result.ise, result.itae, result.itse = m.iae, m.ise, m.itae, m.itse
        result.max_abs_error_pa, result.samples = m.max_abs_error_pa, m.samples
        verdict = trial_verdict(profile, trial.e, trial.saturated, trial.faults)
        result.saturated_fraction, result.diverged = verdict.saturated_fraction, verdict.diverged
        if result.status == "ok" and verdict.status != "ok":
            result.status, result.message = verdict.status, verdict.reason
            self.node.get_logger().error(
                f"trial {result.trial_id} {verdict.status}: {verdict.reason}"
            )
        if verdict.status == "failed":
            return  # nothing finite to plot
        try:
            self._plot_trial(result.trial_id, trial, result)
        except (ValueError, OSError) as exc:
            if result.status == "ok":
                result.status = "failed"
            result.message = "; ".join(filter(None, [result.message, f"plot not written: {exc}"]))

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

    def _loop_topics(self, channels: list[str]) -> list[str]:
        """The topics a trial's recording must have from its first sample: each channel's
        (``""``: the SFTB's) load_cell, command and controller_state, and /clock."""
        ns = self.namespace.rstrip("/")
        prefixes = [f"{ns}/{c}/" if c else f"{ns}/" for c in channels]
        names = ("load_cell", "command", "controller_state")
        return ["/clock", *(p + n for p in prefixes for n in names)]

    def _check_recording(
        self, result, trial: LiveTrial, path: Path, topic: str = "controller_state"
    ) -> None:
        """Fail ``result`` unless the recording as written so far (flushed, not closed) holds
        every sample the indices used (``topic``: the controller's state topic, relative to
        the namespace)."""
        from sftb_optimizer.recording.mcap_read import read_messages

        topic = f"{self.namespace.rstrip('/')}/{topic}"
        # The trial's episode starts at the last state stamped 0 that is the trial's own
        # (same error): before it the recording may hold earlier episodes with the same stamps
        # and a twin held at sample 0 answered again and again, after it the watchdog's safe
        # answer to sample 0 when the loop stalls there (both seen in CI). In the episode, the
        # first state per stamp, as the trial took it.
        received = sorted(
            read_messages(path, [topic], written=True), key=lambda m: m.publish_time_ns
        )
        first = float(trial.e[0])

        def trials_own(e: float) -> bool:
            return e == first or (math.isnan(e) and math.isnan(first))

        starts = [
            i
            for i, m in enumerate(received)
            if m.log_time_ns == 0 and trials_own(m.message.error_pa)
        ]
        recorded: dict[int, float] = {}
        for m in received[starts[-1] if starts else 0 :]:
            recorded.setdefault(m.log_time_ns, m.message.error_pa)
        _compare_recorded(result, trial, recorded, topic)

    def _check_rig_recording(self, result, trial: LiveTrial, path: Path) -> None:
        """Fail ``result`` unless the recording as written so far holds every controller state
        of the rig trial (keyed by its wall-clock stamp: logged when received) with the error the
        indices used."""
        from sftb_optimizer.recording.mcap_read import read_messages

        topic = f"{self.namespace.rstrip('/')}/controller_state"
        recorded: dict[int, float] = {}
        for m in read_messages(path, [topic], written=True):
            stamp = m.message.header.stamp
            recorded.setdefault(stamp.sec * 1_000_000_000 + stamp.nanosec, m.message.error_pa)
        _compare_recorded(result, trial, recorded, topic)

    def _plot_trial(self, trial_id: str, trial: LiveTrial, result) -> None:
        """The trial in the thesis's Fig. 7 layout, next to its MCAP."""
        from sftb_optimizer.views import plots

        how = "rig, real time" if self.source == "rig" else "deployed lockstep"
        loop = f"{how}, Ts = {self.period_s:g} s, delay {self.delay}"
        plots.trial_figure(
            self.out_dir / f"{trial_id}.png",
            trial.t,
            trial.r,
            trial.y,
            trial.u,
            trial.e,
            f"Trial {trial_id} ({self.source}): IAE {result.iae:.6g} Pa*s",
            {"loop": loop, "gains": f"kp={result.gains.kp:g}, ki={result.gains.ki:g}"},
        )

    def _next_id(self, prefix: str) -> str:
        """A fresh id whose files do not exist yet (the count grows past any taken one)."""
        from sftb_optimizer.trials.checks import existing_trial_files

        while True:
            self._trial_count += 1
            trial_id = f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}-{self._trial_count:03d}"
            if not existing_trial_files(self.out_dir, trial_id):
                return trial_id

    def _on_run_trial(self, request, response):
        from sftb_msgs.msg import TrialResult

        if not self.busy.acquire(blocking=False):
            response.result = TrialResult(
                status=TrialResult.STATUS_FAILED, message="optimizer busy with another run"
            )
            return response
        trial_id = request.trial_id or self._next_id("trial")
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

    # --- disturbance-rejection trials (chain twins) -------------------------------------------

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
                self.loop_node.create_subscription(
                    ChainParameters,
                    f"{channel}/chain_parameters",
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
        from sftb_optimizer.recording.mcap_io import TrialRecording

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
        path = self.out_dir / f"{trial_id}.mcap"
        result.mcap_path = str(path)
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
        live = None
        with TrialRecording(path, {k: json.dumps(v) for k, v in meta.items()}) as rec:
            recorder = self._trial_recorder(rec)
            try:
                for channel, pair in zip(channels, gains or [], strict=False):
                    ok, reason = self.client.set_parameters(
                        self.client.channel_controller(channel),
                        {"kp": float(pair[0]), "ki": float(pair[1])},
                    )
                    if not ok:
                        raise LiveLoopError(f"controller of {channel} rejected the gains: {reason}")
                self.client.wait_channels(channels)
                used = {
                    c: self.client.get_parameters(self.client.channel_controller(c), ["kp", "ki"])
                    for c in channels
                }
                loop = self._loop_topics(channels)
                self.client.spin_until(
                    lambda: recorder.matched(loop), 10.0, "the recorder's subscriptions"
                )
                recorder.begin()
                live = self.client.run_disturbance_trial(
                    trial, channels, self.period_s,
                    timeout_s or trial_timeout_s(trial.duration_s, self.period_s) * len(channels),
                )  # fmt: skip
                last_ns = max(int(t.stamps_ns[-1]) for t in live.values())
                result.message = self._await_recording(recorder, loop, last_ns)
                result.status = (
                    DisturbanceTrialResult.STATUS_FAILED
                    if result.message
                    else DisturbanceTrialResult.STATUS_OK
                )
            except LiveLoopError as exc:
                result.status = DisturbanceTrialResult.STATUS_ABORTED
                result.message = str(exc)
                self.node.get_logger().error(f"trial {trial_id} aborted: {exc}")
            finally:
                recorder.close()
            if live is not None:
                result.channels = [
                    self._channel_result(c, live[c], trial, used[c]) for c in channels
                ]
                rec.flush()  # checked as written, before the verdict goes into its metadata
                for channel in channels:
                    self._check_recording(
                        result, live[channel], path, f"{channel}/controller_state"
                    )
            rec.add_metadata(
                rec.metadata_name,
                {
                    "status": result.status,
                    "message": result.message,
                    "channels": json.dumps([message_to_dict(m) for m in result.channels]),
                    "recording": json.dumps(recorder.report()),
                },
            )
        if live is not None:
            result.plot_path = str(self._plot_disturbance(trial_id, trial, live, result))
        result.header.stamp = self.node.get_clock().now().to_msg()
        self.pub_disturbance.publish(result)
        return result

    @staticmethod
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

    def _plot_disturbance(self, trial_id: str, trial, live: dict[str, LiveTrial], result) -> Path:
        """Each channel's pressure against the reference, the disturbances marked."""
        from sftb_optimizer.views import plots
        from sftb_sim.chain import StepDisturbance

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
            self.out_dir / f"{trial_id}.png",
            first.t,
            panels,
            result.channels[0].band_pa,
            events,
            trial.window_s,
            f"Disturbance rejection {trial_id} ({result.model}, {self.source})",
            {
                "loop": f"deployed lockstep, Ts = {self.period_s:g} s, delay {self.delay}",
                "periodic": ", ".join(turning) or "none",
            },
        )

    def _on_run_disturbance_trial(self, request, response):
        from sftb_msgs.msg import DisturbanceTrialResult

        if not self.busy.acquire(blocking=False):
            response.result = DisturbanceTrialResult(
                status=DisturbanceTrialResult.STATUS_FAILED,
                message="optimizer busy with another run",
            )
            return response
        try:
            gains = [(g.kp, g.ki) for g in request.gains] if request.use_gains else None
            trial_id = request.trial_id or self._next_id("disturbance")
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

    # --- co-design --------------------------------------------------------------------------

    def _set_twin_plant(self, params: PlantParameters) -> None:
        """Load ``params`` into the twin and wait until its model is published back."""
        current = self._live_plant()
        changes = {
            k: float(v)
            for k, v in params.as_dict().items()
            if k != "model" and v != getattr(current, k)
        }
        if not changes:
            return
        ok, reason = self.client.set_parameters(self.client.twin_node, changes)
        if not ok:
            raise LiveLoopError(f"twin rejected the design: {reason}")
        self.client.spin_until(lambda: self.plant == params, 10.0, "the twin's new model")
        # The controller receives the same latched message; give it the same short time
        # before gains are validated against it.
        self.client.drain(0.2)

    def _on_goal(self, goal):
        """Accept a goal only when idle, taking the busy lock for it at once.

        Taken here, not when the goal starts executing: a second goal arriving in between
        would otherwise be accepted too (and then only fail). ``_execute`` releases it.
        """
        from rclpy.action import GoalResponse

        return GoalResponse.ACCEPT if self.busy.acquire(blocking=False) else GoalResponse.REJECT

    def _execute(self, handle):
        from sftb_msgs.action import Optimize
        from sftb_msgs.msg import OptimizationResult

        try:  # the busy lock was taken for this goal by _on_goal
            result = self._optimize(handle)
        except Exception as exc:  # no goal may end the node: report it as the goal's result
            self.node.get_logger().error(f"optimize goal failed: {exc!r}")
            result = OptimizationResult(
                status=OptimizationResult.STATUS_FAILED,
                message=f"internal error: {type(exc).__name__}: {exc}",
            )
        finally:
            self.busy.release()
        if result.status == OptimizationResult.STATUS_CANCELED:
            handle.canceled()
        elif result.status == OptimizationResult.STATUS_FAILED:
            handle.abort()
        else:
            handle.succeed()
        return Optimize.Result(result=result)

    def _optimize(self, handle):
        """Co-design, verify, decide the push; returns an OptimizationResult message."""
        from sftb_controller.margins import loop_margins
        from sftb_msgs.action import Optimize
        from sftb_msgs.msg import OptimizationResult
        from sftb_optimizer.design.codesign import CodesignConfig, optimize_design

        goal = handle.request
        out = OptimizationResult(mode=goal.mode, loop_model="deployed", live_iae=math.nan)
        out.period_s, out.delay_samples = self.period_s, self.delay
        log = self.node.get_logger()
        try:
            check_starts(int(goal.starts))
            check_duration(profile_from_msg(goal.profile).duration_s)
            self._require_sftb_loop(
                lambda: self.client.require_partners(twin=self.source == "twin")
            )
            self._require_one_loop()
            floor_gm, floor_pm, floor_notes = floors_at_least(
                goal.min_gain_margin_db, goal.min_phase_margin_deg, *self._controller_floors()
            )
            config = CodesignConfig(
                mode=goal.mode,
                objective=goal.objective or "iae",
                ceilings=goal.ceilings or "relative",
                band=goal.band or "hz",
                loop="deployed",
                period_s=self.period_s,
                delay=self.delay,
                min_gm_db=floor_gm,
                min_pm_deg=floor_pm,
                global_search=goal.global_search,
                robust=True if goal.robust else None,
                **({"starts": int(goal.starts)} if goal.starts else {}),
            )
            profile = profile_from_msg(goal.profile)
            plant = self._live_plant()
            if self.source == "rig":  # relative ceilings: this rig's maxima, not Table 1's
                config = dataclasses.replace(config, reference=plant)
            kp0, ki0 = self._controller_gains()
        except (ValueError, ChirpError, LiveLoopError) as exc:
            out.status, out.message = OptimizationResult.STATUS_FAILED, str(exc)
            log.error(f"optimize goal refused: {exc}")
            return out
        out.sensitivity_band = config.band
        log.info(
            f"co-design {config.mode} from kp={kp0:g} ki={ki0:g} ({config.ceilings} on "
            f"{config.band}, deployed loop Ts={self.period_s:g} s, delay {self.delay})"
        )
        history: list[tuple[int, float, float]] = []

        def feedback(p) -> None:
            best = math.nan if p.best_objective is None else float(p.best_objective)
            history.append((p.evaluations, best, p.max_violation))
            handle.publish_feedback(
                Optimize.Feedback(
                    evaluations=p.evaluations,
                    best_iae=best,
                    constraint_violation=float(p.max_violation),
                    phase="searching",
                    progress=float(p.fraction),
                )
            )

        run_id = self._next_id(f"optimize-{config.mode}")
        try:
            design = optimize_design(
                plant,
                kp0,
                ki0,
                profile,
                config,
                progress=feedback,
                should_stop=lambda: handle.is_cancel_requested,
            )
        except ValueError as exc:
            out.status, out.message = OptimizationResult.STATUS_FAILED, str(exc)
            return out
        self._fill_design(out, design, plant, kp0, ki0)
        messages = [design.message, *floor_notes]
        if violated := start_violations(
            design.initial, config.min_gm_db, config.min_pm_deg, design.ceilings["values"],
            config.band,
        ):  # fmt: skip
            messages.append(
                "the start violates a constraint, so the objective is compared with an "
                f"infeasible start: {'; '.join(violated)}"
            )
        if design.status == "stopped":
            out.status = OptimizationResult.STATUS_CANCELED
            out.message = "canceled; best design so far reported, nothing pushed"
            return out
        out.status = (
            OptimizationResult.STATUS_INFEASIBLE
            if design.status == "infeasible"
            else OptimizationResult.STATUS_CONVERGED
            if design.status == "optimal"
            else OptimizationResult.STATUS_FAILED
        )
        self.pub_gains.publish(
            self._gains_msg(design.kp, design.ki, f"optimizer:{config.mode}", design.message)
        )
        self.pub_design.publish(self._plant_msg(design.params))
        if out.status == OptimizationResult.STATUS_FAILED:
            out.message = f"{design.message}; not verified, nothing pushed"
            return out

        # Verification through the live loop, then the push decision.
        handle.publish_feedback(
            Optimize.Feedback(
                evaluations=design.evaluations,
                best_iae=float(design.objective_final),
                phase="verifying",
                progress=1.0,
            )
        )
        predicted = design.final.get(config.objective)
        live_value = None
        try:
            if config.mode == "integrated" and self.source == "rig":
                raise LiveLoopError(
                    "integrated gains belong to the redesigned machine: not run on this rig "
                    "(the design is reported as recommended parameters)"
                )
            if config.mode == "integrated":
                self._set_twin_plant(design.params)
            trial, _ = self.run_trial(
                profile,
                (design.kp, design.ki),
                f"{run_id}-verify",
                {"optimization": {"mode": config.mode, "predicted": predicted}},
            )
            out.mcap_path = trial.mcap_path
            live_value = getattr(trial, config.objective) if trial.status == "ok" else None
            if trial.status != "ok":
                messages.append(f"verification trial {trial.status}: {trial.message}")
        except LiveLoopError as exc:
            messages.append(f"verification failed: {exc}")
        tolerance = (
            self.verification_tolerance(config.objective, predicted, profile.duration_s)
            if predicted is not None
            else math.nan
        )
        matches = (
            live_value is not None
            and predicted is not None
            and abs(live_value - predicted) <= tolerance
        )
        if live_value is not None:
            out.live_iae = float(live_value)
            late = late_command_note(out.mcap_path, self.namespace) if self.source == "rig" else ""
            messages.append(
                f"live {config.objective} {live_value:.6g} vs predicted {predicted:.6g} "
                f"({'within' if matches else 'outside'} the tolerance {tolerance:.3g}"
                + (f"; {late}, which the prediction does not have)" if late else ")")
            )
        reasons = []
        if goal.push:
            ctl = self.client.get_parameters(self.client.controller_node, ["period", "delay"])
            margins = loop_margins(
                design.params,
                design.kp,
                design.ki,
                "deployed",
                float(ctl["period"]),
                int(ctl["delay"]),
            )
            if not (
                margins.stable
                and margins.gain_db >= config.min_gm_db
                and margins.phase_deg >= config.min_pm_deg
            ):
                reasons.append(
                    f"margins at the controller's period {ctl['period']:g} s and delay "
                    f"{ctl['delay']}: GM {margins.gain_db:.3g} dB, PM {margins.phase_deg:.3g} "
                    f"deg below the floor {config.min_gm_db:g} dB / {config.min_pm_deg:g} deg"
                )
            if not matches:
                reasons.append("the live trial does not match the prediction")
            if not design.constraints_satisfied:
                reasons.append("the design does not meet every constraint")
            if config.mode == "integrated" and self.source == "rig":
                reasons.append("integrated gains belong to the redesigned machine, not this rig")
        out.pushed = bool(goal.push and not reasons)
        if out.pushed:
            messages.append(
                f"pushed kp={design.kp:g} ki={design.ki:g} to {self.client.controller_node}"
                + (
                    " (the twin now models the recommended design)"
                    if config.mode == "integrated"
                    else ""
                )
            )
        else:
            if goal.push:
                messages.append("not pushed: " + "; ".join(reasons))
            self._restore(plant, kp0, ki0, config.mode, messages)
        out.message = "; ".join(messages)
        log.info(f"optimize {config.mode}: {out.status}: {out.message}")
        self._write_run(run_id, config, design, out, history)
        return out

    def _restore(self, plant, kp0: float, ki0: float, mode: str, messages: list[str]) -> None:
        """Give the twin (integrated) and the controller their settings from before."""
        try:
            if mode == "integrated":
                self._set_twin_plant(plant)
            ok, reason = self.client.set_gains(
                kp0, ki0, source="sftb-optimizer: restoring the gains from before the run"
            )
            if not ok:
                messages.append(f"could not restore the previous gains: {reason}")
        except LiveLoopError as exc:
            messages.append(f"could not restore the previous settings: {exc}")

    def _fill_design(self, out, design, plant, kp0: float, ki0: float) -> None:
        out.initial_gains = self._gains_msg(kp0, ki0, "controller", "start of the co-design")
        out.final_gains = self._gains_msg(design.kp, design.ki, "optimizer", design.message)
        plant.fill_msg(out.initial_parameters)
        design.params.fill_msg(out.final_parameters)
        out.initial_iae = float(design.objective_initial)
        out.final_iae = float(design.objective_final)
        out.improvement = math.nan if design.improvement is None else float(design.improvement)
        sens = design.final["max_sensitivity"][design.config.band]
        out.sensitivity_names = list(sens)
        out.sensitivity_values = [float(v) for v in sens.values()]
        margins = design.final["margins"]
        out.gain_margin_db = math.inf if margins["gain_db"] is None else margins["gain_db"]
        out.phase_margin_deg = math.inf if margins["phase_deg"] is None else margins["phase_deg"]
        out.constraints_satisfied = bool(design.constraints_satisfied)
        out.binding = list(design.binding)
        out.evaluations = int(design.evaluations)
        out.wall_time_s = float(design.wall_s)

    def _write_run(self, run_id: str, config, design, out, history) -> None:
        """The run's MCAP (metadata: configuration, result, history) and its plots."""
        from sftb_optimizer.design.sensitivity import band_omega, sensitivity_magnitudes
        from sftb_optimizer.recording.mcap_io import TrialRecording
        from sftb_optimizer.views import plots

        path = self.out_dir / f"{run_id}.mcap"
        summary = {
            "configuration": config.to_json(),
            "result": design.to_json(),
            "verification_mcap": out.mcap_path,
            "pushed": out.pushed,
            "message": out.message,
            "history": history,
        }
        with TrialRecording(
            path, {k: json.dumps(v) for k, v in summary.items()}, name="sftb_optimization"
        ) as rec:
            _write_run_messages(rec, history, out)
        plots.convergence_figure(self.out_dir / f"{run_id}-convergence.png", history)
        band = config.band
        omega = band_omega(band)
        names = list(design.ceilings["values"])
        plots.sensitivity_figure(
            self.out_dir / f"{run_id}-sensitivity.png",
            omega,
            dict(zip(names, sensitivity_magnitudes(design.params, omega, names), strict=True)),
            design.ceilings["values"],
            band,
            title=f"Final design's sensitivities ({config.ceilings} ceilings, band {band})",
        )
        # The loop views of the given, start and final designs and the run's report (issue 17).
        from sftb_optimizer.views.report import write_run_views_and_report

        report = write_run_views_and_report(self.out_dir, run_id, design, out, {
            "convergence": self.out_dir / f"{run_id}-convergence.png",
            "parametric sensitivities": self.out_dir / f"{run_id}-sensitivity.png",
        })  # fmt: skip
        out.report_path = str(Path(report).resolve())
        self.node.get_logger().info(f"optimize run {run_id}: report {out.report_path}")


#: Topics of an optimize-*.mcap file: one OptimizationStep per history entry, then the
#: final design (the action's OptimizationResult).
RUN_HISTORY_TOPIC = "/optimization/history"
RUN_RESULT_TOPIC = "/optimization/result"


def _write_run_messages(rec, history, out) -> None:
    """The run as data (so Foxglove plots it): its convergence history and final design.

    The file's time base is the evaluation count, one second per objective evaluation (the
    history has no clock of its own): each step is logged (and stamped) at its evaluation,
    the final design (``out``, as sent to the client) at the last one.
    """
    from rclpy.serialization import serialize_message

    from sftb_msgs.msg import OptimizationStep
    from sftb_optimizer.recording.mcap_format import channel_metadata

    rec.add_channel(RUN_HISTORY_TOPIC, "sftb_msgs/msg/OptimizationStep", channel_metadata())
    rec.add_channel(RUN_RESULT_TOPIC, "sftb_msgs/msg/OptimizationResult", channel_metadata())
    last_ns = 0
    for k, (evaluation, best, violation) in enumerate(history):
        step = OptimizationStep(
            evaluation=int(evaluation),
            best_objective=float(best),
            constraint_violation=float(violation),
        )
        t_ns = int(evaluation) * 1_000_000_000
        step.header.stamp.sec = int(evaluation)
        rec.write(RUN_HISTORY_TOPIC, "sftb_msgs/msg/OptimizationStep", serialize_message(step),
                  t_ns, t_ns, k)  # fmt: skip
        last_ns = max(last_ns, t_ns)
    rec.write(RUN_RESULT_TOPIC, "sftb_msgs/msg/OptimizationResult", serialize_message(out),
              last_ns, last_ns)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-optimizer``."""
    argv = sys.argv[1:] if argv is None else argv
    args, ros_args = build_parser().parse_known_args(argv)
    apply_network_defaults()
    import rclpy
    from rclpy.exceptions import InvalidParameterTypeException
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    rclpy.init(args=["sftb-optimizer", *ros_args])
    stacks_on_sigusr1()
    try:
        opt = OptimizerNode(args.name, args.namespace)
        executor = MultiThreadedExecutor(num_threads=3)
        executor.add_node(opt.node)
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.2)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except InvalidParameterTypeException as exc:
        print(f"sftb-optimizer: {parameter_type_reason(exc)}", file=sys.stderr)
        return 1
    except UnknownParameterError as exc:
        print(f"sftb-optimizer: {exc}", file=sys.stderr)
        return 1
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
