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
import sys
import threading
from pathlib import Path

from sftb_optimizer.ros.live import LoopClient
from sftb_optimizer.ros.loop_graph import LoopGraph
from sftb_optimizer.ros.optimize_goal import OptimizeGoal
from sftb_optimizer.ros.trial_runner import TrialRunner
from sftb_optimizer.trials.checks import RATE_PARAMETER
from sftb_optimizer.trials.push import RIG_TOLERANCE, TWIN_TOLERANCE
from sftb_sim.contracts import (
    DEFAULT_DELAY,
    DEFAULT_PERIOD_S,
    GAINS_TOPIC,
    OPTIMIZE_ACTION,
    PLANT_PARAMETERS_TOPIC,
    RUN_DISTURBANCE_TRIAL_SERVICE,
    RUN_TRIAL_SERVICE,
)
from sftb_sim.plant import ParameterError, PlantParameters
from sftb_sim.rosutil import (
    NodeParameter,
    UnknownParameterError,
    apply_network_defaults,
    declare_parameters,
    latched_qos,
    node_parser,
    parameter_type_reason,
    reject_unknown_parameters,
    stacks_on_sigusr1,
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


class OptimizerNode:
    """The ROS side of the optimizer: its parameters, topics, services and action.

    Trials run in :class:`~sftb_optimizer.ros.trial_runner.TrialRunner`, goals in
    :class:`~sftb_optimizer.ros.optimize_goal.OptimizeGoal`; the loop's guards are a
    :class:`~sftb_optimizer.ros.loop_graph.LoopGraph`.
    """

    def __init__(self, name: str, namespace: str) -> None:
        import rclpy.node

        self.node = node = rclpy.node.Node(name, namespace=namespace)
        # RATE_PARAMETER: the clients' expected wall time of a trial (sftb-trial).
        cfg = declare_parameters(node, PARAMETERS)
        if cfg["source"] not in ("twin", "rig"):
            raise SystemExit(f"sftb-optimizer: source: must be twin or rig (got {cfg['source']!r})")
        self.period_s = float(cfg["period"])
        self.delay = int(cfg["delay"])
        self.source = cfg["source"]
        self.tolerance = float(cfg["tolerance"])  # 0: the source's default
        self.out_dir = Path(cfg["out_dir"]).absolute()  # paths in answers and logs: absolute
        self.model_file = cfg["model_file"]
        if self.model_file and self.source != "rig":
            raise SystemExit(
                "sftb-optimizer: model_file: only with source:=rig (a twin publishes its own "
                "model on plant_parameters)"
            )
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
        self.graph = LoopGraph(self.loop_node, self.client, self.namespace, self.source)
        # The trial plot's matplotlib, loaded before serving (numba's metrics come with
        # trial_runner): at a trial's end a loaded machine took over 20 s to import it, and
        # the waiting client took the silent optimizer for gone.
        import sftb_optimizer.views.plots  # noqa: F401

        self._serve()
        reject_unknown_parameters(node)
        node.get_logger().info(
            f"optimizer up: source {self.source}, period {self.period_s:g} s, delay "
            f"{self.delay}, recordings in {self.out_dir}"
        )

    def _serve(self) -> None:
        """The node's publishers, the model's subscription, the services and the action."""
        from rclpy.action import ActionServer, CancelResponse
        from rclpy.callback_groups import ReentrantCallbackGroup

        from sftb_msgs.action import Optimize
        from sftb_msgs.msg import PIGains
        from sftb_msgs.msg import PlantParameters as PlantParametersMsg
        from sftb_msgs.srv import RunDisturbanceTrial, RunTrial

        node = self.node
        latched = latched_qos()
        self.pub_gains = node.create_publisher(PIGains, GAINS_TOPIC, latched)
        self.pub_design = node.create_publisher(
            PlantParametersMsg, "recommended_parameters", latched
        )
        self.trials = TrialRunner(
            node, self.record_node, self.client, self.graph, source=self.source,
            period_s=self.period_s, delay=self.delay, out_dir=self.out_dir,
            plant=lambda: self.plant, busy=self.busy,
        )  # fmt: skip
        self.loop_node.create_subscription(
            PlantParametersMsg, PLANT_PARAMETERS_TOPIC, self._on_plant, latched
        )
        group = ReentrantCallbackGroup()
        node.create_service(
            RunTrial, f"~/{RUN_TRIAL_SERVICE}", self.trials.on_run_trial, callback_group=group
        )
        node.create_service(
            RunDisturbanceTrial,
            f"~/{RUN_DISTURBANCE_TRIAL_SERVICE}",
            self.trials.on_run_disturbance_trial,
            callback_group=group,
        )
        self._action = ActionServer(
            node,
            Optimize,
            f"~/{OPTIMIZE_ACTION}",
            execute_callback=self._execute,
            goal_callback=self._on_goal,
            cancel_callback=lambda handle: CancelResponse.ACCEPT,
            callback_group=group,
        )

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

    def _on_plant(self, msg) -> None:
        if self.model_file:
            return  # the model file is the model
        try:
            self.plant = PlantParameters.from_msg(msg)
        except ParameterError as exc:
            self.node.get_logger().warning(f"twin's plant parameters unusable: {exc}")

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
            result = OptimizeGoal(self, handle).run()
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
    except (InvalidParameterTypeException, UnknownParameterError) as exc:
        # The reason names a mistyped parameter; an unknown one's text is already its reason.
        print(f"sftb-optimizer: {parameter_type_reason(exc)}", file=sys.stderr)
        return 1
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
