"""One ``~/optimize`` goal of the optimizer node: co-design from the live design, a live
verification trial, the push decision (:mod:`sftb_optimizer.trials.push`) and the run's
files (MCAP of the history and the result, plots, report).

The ROS side of :func:`sftb_optimizer.design.codesign.optimize_design`; the decisions are pure.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sftb_controller.analysis.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG
from sftb_controller.chirp import ChirpError
from sftb_optimizer.ros.trial_runner import gains_msg, profile_from_msg
from sftb_optimizer.trials.checks import (
    check_duration,
    check_starts,
    floors_at_least,
    late_command_note,
    start_violations,
)
from sftb_optimizer.trials.live_trial import LiveLoopError
from sftb_optimizer.trials.push import (
    live_comparison,
    push_reasons,
    pushed_note,
    verification_refusal,
    verification_tolerance,
)
from sftb_sim.contracts import PLANT_PARAMETERS_TOPIC
from sftb_sim.plant import PlantParameters

if TYPE_CHECKING:
    from sftb_optimizer.design.codesign import CodesignConfig, CodesignResult
    from sftb_optimizer.ros.node import OptimizerNode

#: Topics of an optimize-*.mcap file: one OptimizationStep per history entry, then the
#: final design (the action's OptimizationResult).
RUN_HISTORY_TOPIC = "/optimization/history"
RUN_RESULT_TOPIC = "/optimization/result"


class OptimizeGoal:
    """Runs one Optimize goal on the optimizer's loop (the busy lock held by the caller).

    Parameters
    ----------
    opt : OptimizerNode
        The optimizer (its loop client, guards, trial runner, publishers and settings).
    handle
        The goal's handle (request, feedback, cancel).
    """

    def __init__(self, opt: OptimizerNode, handle: Any) -> None:
        self.opt, self.handle, self.goal = opt, handle, handle.request
        self.client = opt.client
        self.log = opt.node.get_logger()
        self.history: list[tuple[int, float, float]] = []

    def run(self):
        """Co-design, verify, decide the push; returns an OptimizationResult message."""
        from sftb_msgs.msg import OptimizationResult
        from sftb_optimizer.design.codesign import optimize_design

        opt, goal = self.opt, self.goal
        out = OptimizationResult(mode=goal.mode, loop_model="deployed", live_iae=math.nan)
        out.period_s, out.delay_samples = opt.period_s, opt.delay
        try:
            config, floor_notes = self._config()
            profile = profile_from_msg(goal.profile)
            plant = self._live_plant()
            if opt.source == "rig":  # relative ceilings: this rig's maxima, not Table 1's
                config = dataclasses.replace(config, reference=plant)
            values = self.client.get_parameters(self.client.controller_node, ["kp", "ki"])
            kp0, ki0 = float(values["kp"]), float(values["ki"])
        except (ValueError, ChirpError, LiveLoopError) as exc:
            out.status, out.message = OptimizationResult.STATUS_FAILED, str(exc)
            self.log.error(f"optimize goal refused: {exc}")
            return out
        out.sensitivity_band = config.band
        self.log.info(
            f"co-design {config.mode} from kp={kp0:g} ki={ki0:g} ({config.ceilings} on "
            f"{config.band}, deployed loop Ts={opt.period_s:g} s, delay {opt.delay})"
        )
        run_id = opt.trials.next_id(f"optimize-{config.mode}")
        try:
            design = optimize_design(
                plant, kp0, ki0, profile, config, progress=self._feedback,
                should_stop=lambda: self.handle.is_cancel_requested,
            )  # fmt: skip
        except ValueError as exc:
            out.status, out.message = OptimizationResult.STATUS_FAILED, str(exc)
            return out
        design.fill_msg(out)
        out.final_gains.header.stamp = opt.node.get_clock().now().to_msg()
        out.initial_gains = gains_msg(opt.node, kp0, ki0, "controller", "start of the co-design")
        plant.fill_msg(out.initial_parameters)
        messages = [design.message, *floor_notes, *self._start_note(design)]
        if out.status == OptimizationResult.STATUS_CANCELED:
            out.message = "canceled; best design so far reported, nothing pushed"
            return out
        opt.pub_gains.publish(
            gains_msg(opt.node, design.kp, design.ki, f"optimizer:{config.mode}", design.message)
        )
        opt.pub_design.publish(_plant_msg(opt.node, design.params))
        if out.status == OptimizationResult.STATUS_FAILED:
            out.message = f"{design.message}; not verified, nothing pushed"
            return out
        matches = self._verify(out, design, profile, run_id, messages)
        self._push(out, design, matches, (plant, kp0, ki0), messages)
        out.message = "; ".join(messages)
        self.log.info(f"optimize {config.mode}: {out.status}: {out.message}")
        self._write_run(run_id, config, design, out)
        return out

    # --- before the search ----------------------------------------------------------------

    def _config(self) -> tuple[CodesignConfig, list[str]]:
        """The goal's checked options on this loop, and the notes on raised margin floors."""
        from sftb_optimizer.design.codesign import CodesignConfig

        opt, goal = self.opt, self.goal
        check_starts(int(goal.starts))
        check_duration(profile_from_msg(goal.profile).duration_s)
        opt.graph.require_partners()
        floor_gm, floor_pm, notes = floors_at_least(
            goal.min_gain_margin_db, goal.min_phase_margin_deg, *self._controller_floors()
        )
        config = CodesignConfig.from_goal(
            goal, period_s=opt.period_s, delay=opt.delay, min_gm_db=floor_gm, min_pm_deg=floor_pm
        )
        return config, notes

    def _controller_floors(self) -> tuple[float, float]:
        """The controller's margin floors [dB], [deg]: its read-only parameters
        ``min_gain_margin_db``, ``min_phase_margin_deg``, or the shared defaults of
        :mod:`sftb_controller.analysis.margins` when it does not declare them."""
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

    def _live_plant(self) -> PlantParameters:
        """The loop's model: a rig's model file, or the twin's (while that twin lives)."""
        opt = self.opt
        if opt.source == "rig" and opt.plant is None:
            raise LiveLoopError(
                "no model of the rig: start sftb-optimizer with -p model_file:=FILE"
            )
        self.client.spin_until(lambda: opt.plant is not None, 10.0, "the twin's plant model")
        if opt.source == "twin" and not opt.graph.publishers(PLANT_PARAMETERS_TOPIC):
            raise LiveLoopError(
                "the twin's model is stale: no node publishes "
                f"{opt.graph.topic('plant_parameters')} any more (the twin that latched it is "
                "gone); start sftb-twin"
            )
        return opt.plant

    def _feedback(self, p) -> None:
        """Record and send one progress report of the search."""
        from sftb_msgs.action import Optimize

        best = math.nan if p.best_objective is None else float(p.best_objective)
        self.history.append((p.evaluations, best, p.max_violation))
        self.handle.publish_feedback(
            Optimize.Feedback(
                evaluations=p.evaluations,
                best_iae=best,
                constraint_violation=float(p.max_violation),
                phase="searching",
                progress=float(p.fraction),
            )
        )

    @staticmethod
    def _start_note(design: CodesignResult) -> list[str]:
        """The note when the start design breaks a constraint (empty when it meets all)."""
        cfg = design.config
        violated = start_violations(
            design.initial, cfg.min_gm_db, cfg.min_pm_deg, design.ceilings["values"], cfg.band
        )
        if not violated:
            return []
        return [
            "the start violates a constraint, so the objective is compared with an "
            f"infeasible start: {'; '.join(violated)}"
        ]

    # --- after the search -----------------------------------------------------------------

    def _verify(self, out, design: CodesignResult, profile, run_id: str, messages: list) -> bool:
        """The live verification trial of the design; whether it matches the prediction."""
        from sftb_msgs.action import Optimize

        opt, cfg = self.opt, design.config
        self.handle.publish_feedback(
            Optimize.Feedback(
                evaluations=design.evaluations,
                best_iae=float(design.objective_final),
                phase="verifying",
                progress=1.0,
            )
        )
        predicted = design.final.get(cfg.objective)
        live_value = None
        try:
            if refusal := verification_refusal(cfg.mode, opt.source):
                raise LiveLoopError(refusal)
            if cfg.mode == "integrated":
                self._set_twin_plant(design.params)
            trial, _ = opt.trials.run_trial(
                profile,
                (design.kp, design.ki),
                f"{run_id}-verify",
                {"optimization": {"mode": cfg.mode, "predicted": predicted}},
            )
            out.mcap_path = trial.mcap_path
            live_value = getattr(trial, cfg.objective) if trial.status == "ok" else None
            if trial.status != "ok":
                messages.append(f"verification trial {trial.status}: {trial.message}")
        except LiveLoopError as exc:
            messages.append(f"verification failed: {exc}")
        tolerance = math.nan
        if predicted is not None:
            tolerance = verification_tolerance(
                cfg.objective, predicted, profile.duration_s, source=opt.source,
                tolerance=opt.tolerance,
                model_noise_variance=opt.plant.noise_variance if opt.model_file else None,
            )  # fmt: skip
        late = ""
        if live_value is not None:
            out.live_iae = float(live_value)
            late = late_command_note(out.mcap_path, opt.namespace) if opt.source == "rig" else ""
        matches, note = live_comparison(cfg.objective, live_value, predicted, tolerance, late)
        messages.extend(filter(None, [note]))
        return matches

    def _push(self, out, design: CodesignResult, matches: bool, before, messages: list) -> None:
        """Leave the gains on the controller if nothing speaks against it, else restore the
        settings from ``before`` (plant, kp, ki)."""
        opt, mode = self.opt, design.config.mode
        reasons = []
        if self.goal.push:
            ctl = self.client.get_parameters(self.client.controller_node, ["period", "delay"])
            reasons = push_reasons(design, ctl["period"], ctl["delay"], matches, opt.source)
        out.pushed = bool(self.goal.push and not reasons)
        if out.pushed:
            messages.append(pushed_note(design.kp, design.ki, self.client.controller_node, mode))
            return
        if self.goal.push:
            messages.append("not pushed: " + "; ".join(reasons))
        plant, kp0, ki0 = before
        try:  # the twin (integrated) and the controller get their settings from before
            if mode == "integrated":
                self._set_twin_plant(plant)
            ok, reason = self.client.set_gains(
                kp0, ki0, source="sftb-optimizer: restoring the gains from before the run"
            )
            if not ok:
                messages.append(f"could not restore the previous gains: {reason}")
        except LiveLoopError as exc:
            messages.append(f"could not restore the previous settings: {exc}")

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
        self.client.spin_until(lambda: self.opt.plant == params, 10.0, "the twin's new model")
        # The controller receives the same latched message; give it the same short time
        # before gains are validated against it.
        self.client.drain(0.2)

    def _write_run(self, run_id: str, config, design, out) -> None:
        """The run's MCAP (metadata: configuration, result, history) and its plots."""
        from sftb_optimizer.design.sensitivity import band_omega, sensitivity_magnitudes
        from sftb_optimizer.recording.mcap_io import TrialRecording
        from sftb_optimizer.views import plots
        from sftb_optimizer.views.report import write_run_views_and_report

        out_dir, history = self.opt.out_dir, self.history
        summary = {
            "configuration": config.to_json(),
            "result": design.to_json(),
            "verification_mcap": out.mcap_path,
            "pushed": out.pushed,
            "message": out.message,
            "history": history,
        }
        with TrialRecording(
            out_dir / f"{run_id}.mcap",
            {k: json.dumps(v) for k, v in summary.items()},
            name="sftb_optimization",
        ) as rec:
            _write_run_messages(rec, history, out)
        plots.convergence_figure(out_dir / f"{run_id}-convergence.png", history)
        band = config.band
        omega = band_omega(band)
        names = list(design.ceilings["values"])
        plots.sensitivity_figure(
            out_dir / f"{run_id}-sensitivity.png",
            omega,
            dict(zip(names, sensitivity_magnitudes(design.params, omega, names), strict=True)),
            design.ceilings["values"],
            band,
            title=f"Final design's sensitivities ({config.ceilings} ceilings, band {band})",
        )
        # The loop views of the given, start and final designs and the run's report (issue 17).
        report = write_run_views_and_report(out_dir, run_id, design, out, {
            "convergence": out_dir / f"{run_id}-convergence.png",
            "parametric sensitivities": out_dir / f"{run_id}-sensitivity.png",
        })  # fmt: skip
        out.report_path = str(Path(report).resolve())
        self.log.info(f"optimize run {run_id}: report {out.report_path}")


def _plant_msg(node, params: PlantParameters):
    """An ``sftb_msgs/PlantParameters`` of ``params`` stamped with ``node``'s clock now."""
    from sftb_msgs.msg import PlantParameters as PlantParametersMsg

    msg = PlantParametersMsg()
    msg.header.stamp = node.get_clock().now().to_msg()
    return params.fill_msg(msg)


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
