"""``sftb-demo``: the product end to end on the embedded default model (README's main job).

Starts ``sftb-twin``, ``sftb-controller`` and ``sftb-optimizer`` as processes in lockstep
(their own ROS domain, discovery on the loopback), then, through ROS only:

1. shows the thesis's hand-tuned gains on the loop as deployed, offline: unstable there
   (negative gain margin), so they are not run live; runs the chirp trial live with the
   demo's start gains (:data:`START_GAINS`, margins above the floors);
2. co-designs controller-only and integrated on the deployed loop, with the thesis's
   configuration (Table 5 ceilings on the thesis's grid) and with the defaults (relative
   ceilings on the true 1-50 Hz band), every design verified by a live trial;
3. pushes the integrated gains of the default configuration to the controller;
4. writes MCAP recordings and PNG plots to ``--out`` and prints a table of nominal /
   controller-only / integrated next to the thesis's published figures.

Every figure is labelled with its loop model and sensitivity band. Offline figures of the
thesis's own (continuous) loop are printed first, for comparison with the thesis.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from sftb_controller.analysis.loops import LoopModel
from sftb_controller.chirp import thesis_chirp
from sftb_optimizer.cli.up import loop_commands, start_loop
from sftb_optimizer.ros.live import wait_known_by
from sftb_sim.contracts import (
    CONTROLLER_STATE_TOPIC,
    DEFAULT_NAMESPACE,
    OPTIMIZE_ACTION,
    OPTIMIZER_NODE,
    RUN_TRIAL_SERVICE,
    qualified_name,
)
from sftb_sim.plant import PlantParameters
from sftb_sim.rosutil import apply_network_defaults, make_executor
from sftb_sim.supervise import ProcessGroup

#: The optimizer the demo drives (the loop in the default namespace).
OPTIMIZER = qualified_name(DEFAULT_NAMESPACE, OPTIMIZER_NODE)
#: The thesis's published figures (Chapter 4, Table 7): IAE of the chirp trial [Pa*s].
THESIS_IAE = {"nominal": 1418.0, "controller": 1368.0, "integrated": 937.0}
NOMINAL_GAINS = (1.4e-6, 3.3e-5)
#: The controller's gains at the start of the demo [V/Pa, V/(Pa*s)]: on the deployed loop
#: GM 21.7 dB, PM 83 deg (the thesis's NOMINAL_GAINS are unstable there).
START_GAINS = (5e-8, 5e-7)
TABLE7_CONTROLLER = (1.465e-6, 3.256e-5)
TABLE7_INTEGRATED = (
    PlantParameters(m1=0.746, m2=0.746, m3=1.373, k12=53058.0, ks=296.0),
    9.701e-7,
    1.407e-5,
)
CONFIGURATIONS = (
    ("thesis", {"ceilings": "table5", "band": "thesis"}),
    ("defaults", {"ceilings": "relative", "band": "hz"}),
)


def say(text: str) -> None:
    """Progress on stdout, flushed (the demo is watched while it runs)."""
    print(text, flush=True)


def _fmt(value: Any, spec: str = ".4g") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec)


class Demo:
    """The demo's ROS client: services and actions of the running optimizer."""

    def __init__(self, out: Path, domain: str) -> None:
        import rclpy
        from rclpy.action import ActionClient

        from sftb_msgs.action import Optimize
        from sftb_msgs.srv import RunTrial

        os.environ["ROS_DOMAIN_ID"] = domain
        rclpy.init()
        self.node = rclpy.create_node("sftb_demo")
        self.executor = make_executor(self.node.context)
        self.executor.add_node(self.node)
        self.run_trial_client = self.node.create_client(
            RunTrial, f"{OPTIMIZER}/{RUN_TRIAL_SERVICE}"
        )
        self.optimize_client = ActionClient(self.node, Optimize, f"{OPTIMIZER}/{OPTIMIZE_ACTION}")
        self.out = out

    def spin_until(self, done, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out after {timeout_s:g} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.05)

    def wait_ready(self) -> None:
        self.spin_until(self.run_trial_client.service_is_ready, 60, "the optimizer")
        self.spin_until(self.optimize_client.server_is_ready, 60, "the optimize action")
        wait_known_by(self.node, self.spin_until, OPTIMIZER, 60)

    def trial(self, trial_id: str):
        from sftb_msgs.srv import RunTrial

        request = RunTrial.Request(trial_id=trial_id)
        thesis_chirp().fill_msg(request.profile)
        future = self.run_trial_client.call_async(request)
        self.spin_until(future.done, 300, f"trial {trial_id}")
        return future.result().result

    def optimize(self, mode: str, push: bool, **options: Any):
        from sftb_msgs.action import Optimize

        goal = Optimize.Goal(mode=mode, push=push, **options)
        thesis_chirp().fill_msg(goal.profile)
        last = [0.0]

        def feedback(msg) -> None:
            fb = msg.feedback
            if time.monotonic() - last[0] > 2.0 or fb.phase != "searching":
                last[0] = time.monotonic()
                say(
                    f"      {fb.phase}: {fb.evaluations} evaluations, best IAE "
                    f"{_fmt(fb.best_iae, '.1f')}, {fb.progress:.0%}"
                )

        sent = self.optimize_client.send_goal_async(goal, feedback_callback=feedback)
        self.spin_until(sent.done, 30, "the goal to be accepted")
        handle = sent.result()
        if not handle.accepted:
            raise RuntimeError(f"optimize {mode} was rejected")
        result = handle.get_result_async()
        self.spin_until(result.done, 1200, f"optimize {mode}")
        return result.result().result.result

    def close(self) -> None:
        import rclpy

        self.node.destroy_node()
        rclpy.try_shutdown()


def offline_thesis_table() -> list[str]:
    """The thesis's three designs on its own continuous loop and on the deployed loop."""
    from sftb_optimizer.design.evaluate import evaluate_design

    rows = [
        "Offline, the thesis's designs (thesis chirp, amplitude calibrated to IAE 1418):",
        f"  {'design':<24}{'thesis IAE':>11}{'continuous IAE':>16}{'deployed IAE':>14}"
        f"{'deployed GM dB':>16}{'deployed PM deg':>17}",
    ]
    designs = {
        "nominal (manual tuning)": (PlantParameters(), *NOMINAL_GAINS, "nominal"),
        "Table 7 controller-only": (PlantParameters(), *TABLE7_CONTROLLER, "controller"),
        "Table 7 integrated": (*TABLE7_INTEGRATED, "integrated"),
    }
    for label, (params, kp, ki, key) in designs.items():
        cont = evaluate_design(params, kp, ki, thesis_chirp(), LoopModel("continuous"))
        dep = evaluate_design(params, kp, ki, thesis_chirp(), LoopModel("deployed", 1e-4, 1))
        deployed_iae = _fmt(dep["iae"], ".1f") if dep["stable"] else "unstable"
        rows.append(
            f"  {label:<24}{THESIS_IAE[key]:>11.0f}{_fmt(cont['iae'], '.1f'):>16}"
            f"{deployed_iae:>14}{_fmt(dep['margins']['gain_db'], '.2f'):>16}"
            f"{_fmt(dep['margins']['phase_deg'], '.2f'):>17}"
        )
    rows.append(
        "  (continuous = the thesis's loop; deployed = sampled PI at Ts = 1e-4 s, one sample "
        "of delay, ZOH plant: the loop the nodes run)"
    )
    return rows


def nominal_offline() -> str:
    """The thesis's gains on the deployed loop (Ts = 1e-4 s, one sample of delay), offline:
    stability and margins (:func:`sftb_controller.analysis.margins.loop_margins`)."""
    from sftb_controller.analysis.margins import loop_margins

    m = loop_margins(PlantParameters(), *NOMINAL_GAINS, LoopModel("deployed", 1e-4, 1))
    verdict = "stable" if m.stable else "unstable"
    return f"{verdict} on the deployed loop (GM {m.gain_db:.2f} dB, PM {m.phase_deg:.1f} deg)"


def start_nodes(out: Path, env: dict[str, str]) -> ProcessGroup:
    """Start twin, controller and optimizer (``sftb-up twin``'s nodes, at the demo's start
    gains); their logs go to ``out/logs``."""
    group = ProcessGroup(env)
    start_loop(group, loop_commands("twin", out, START_GAINS), out / "logs", say)
    return group


def result_row(label: str, res, thesis: float | None) -> str:
    """One line of the final table."""
    worst = max(res.sensitivity_values) if res.sensitivity_values else None
    return (
        f"  {label:<34}{_fmt(thesis, '.0f'):>8}{_fmt(res.final_iae, '.1f'):>11}"
        f"{_fmt(res.live_iae, '.1f'):>11}{_fmt(res.gain_margin_db, '.2f'):>8}"
        f"{_fmt(res.phase_margin_deg, '.1f'):>8}{_fmt(worst, '.3g'):>10}  {res.status}"
        f"{' (pushed)' if res.pushed else ''}"
    )


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-demo``."""
    parser = argparse.ArgumentParser(prog="sftb-demo", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", default="out/demo", help="folder for MCAPs, PNGs, summary (default out/demo)"
    )
    parser.add_argument(
        "--starts", type=int, default=0, metavar="N",
        help="local searches of each co-design (default 0: the optimizer's default, 8); fewer "
        "is a short run with the same steps",
    )  # fmt: skip
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-demo``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.starts < 0:
        parser.error(f"--starts: must be >= 0 (got {args.starts})")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    apply_network_defaults()
    domain = os.environ.get("SFTB_DEMO_DOMAIN", str(120 + os.getpid() % 80))
    env = dict(os.environ, ROS_DOMAIN_ID=domain)

    say(
        "SFTB demo: digital twin + controller + optimizer in lockstep (ROS domain "
        f"{domain}, discovery on the loopback); outputs in {out}"
    )
    for row in offline_thesis_table():
        say(row)
    nominal_text = nominal_offline()
    say("Starting the nodes:")
    nodes = start_nodes(out, env)
    summary: dict[str, Any] = {"out": str(out), "runs": {}}
    table: list[str] = []
    try:
        demo = Demo(out, domain)
        demo.wait_ready()
        say(f"1) nominal (the thesis's gains kp={NOMINAL_GAINS[0]:g}, ki={NOMINAL_GAINS[1]:g}): "
            f"{nominal_text}; not run live")  # fmt: skip
        kp0, ki0 = START_GAINS
        say(f"   start trial (the demo's start gains kp={kp0:g}, ki={ki0:g}) through the live loop")
        start = demo.trial("start")
        say(
            f"   {start.status}: IAE {_fmt(start.iae, '.1f')} over {start.samples} samples"
            f"{': ' + start.message if start.message else ''}; {start.mcap_path}"
        )
        summary["nominal"] = {"deployed_offline": nominal_text, "run_live": False}
        summary["start"] = {
            "gains": list(START_GAINS),
            "status": start.status,
            "iae": start.iae,
            "message": start.message,
            "mcap": start.mcap_path,
        }
        results = {}
        for config_name, options in CONFIGURATIONS:
            for mode in ("controller", "integrated"):
                push = config_name == "defaults" and mode == "integrated"
                say(
                    f"2) co-design {mode}, {config_name} configuration ({options['ceilings']} "
                    f"ceilings on band {options['band']}), deployed loop"
                    f"{', push' if push else ''}"
                )
                res = demo.optimize(mode, push, starts=args.starts, **options)
                say(
                    f"   {res.status}: IAE {_fmt(res.initial_iae, '.1f')} -> "
                    f"{_fmt(res.final_iae, '.1f')}, GM {_fmt(res.gain_margin_db, '.2f')} dB, "
                    f"PM {_fmt(res.phase_margin_deg, '.1f')} deg; {res.message}"
                )
                results[(config_name, mode)] = res
                summary["runs"][f"{config_name}/{mode}"] = {
                    "status": res.status,
                    "initial_iae": res.initial_iae,
                    "final_iae": res.final_iae,
                    "live_iae": res.live_iae,
                    "gain_margin_db": res.gain_margin_db,
                    "phase_margin_deg": res.phase_margin_deg,
                    "pushed": res.pushed,
                    "improvement": None if math.isnan(res.improvement) else res.improvement,
                    "binding": list(res.binding),
                    "message": res.message,
                    "mcap": res.mcap_path,
                    "band": res.sensitivity_band,
                    "sensitivities": dict(
                        zip(res.sensitivity_names, res.sensitivity_values, strict=True)
                    ),
                }
        demo.close()
    finally:
        nodes.stop_all()

    table.append(
        "Results on the deployed loop (Ts = 1e-4 s, one sample of delay, GM >= 6 dB, "
        "PM >= 45 deg), live = verified through ROS:"
    )
    table.append(
        f"  {'design':<34}{'thesis':>8}{'predicted':>11}{'live':>11}{'GM dB':>8}"
        f"{'PM deg':>8}{'max S_p':>10}  status"
    )
    table.append(
        f"  {'nominal (thesis gains)':<34}{THESIS_IAE['nominal']:>8.0f}  offline: {nominal_text}, "
        "not run live"
    )
    table.append(
        f"  {f'start kp={START_GAINS[0]:g} ki={START_GAINS[1]:g}':<34}{'-':>8}{'':>11}"
        f"{_fmt(start.iae, '.1f'):>11}  {'':>24}  live trial {start.status}"
    )
    for config_name, options in CONFIGURATIONS:
        for mode in ("controller", "integrated"):
            res = results[(config_name, mode)]
            label = f"{mode} [{options['ceilings']}, band {options['band']}]"
            table.append(result_row(label, res, THESIS_IAE[mode]))
        ctl, integ = results[(config_name, "controller")], results[(config_name, "integrated")]
        if ctl.final_iae > 0 and math.isfinite(integ.final_iae):
            summary.setdefault("integrated_vs_controller", {})[config_name] = (
                1 - integ.final_iae / ctl.final_iae
            )
            table.append(
                f"    integrated vs controller-only ({config_name}): "
                f"{1 - integ.final_iae / ctl.final_iae:.1%} lower IAE "
                "(thesis: 31.5 %)"
            )
    table.append(
        "  max S_p = largest max |S_p(jw)| of the eight parameters on the band named; "
        "thesis figures are its continuous loop"
    )
    for row in table:
        say(row)
    _plots(out, summary)
    summary["table"] = table
    summary["wall_s"] = time.monotonic() - started
    report = _report(out, summary, table)
    summary["report"] = str(report)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    say(f"demo done in {summary['wall_s']:.0f} s; summary in {out / 'summary.json'}")
    say(f"report: {report}")
    return 0


def _report(out: Path, summary: dict[str, Any], table: list[str]) -> Path:
    """One HTML file: the table, the comparison and each run's loop views (issue 17)."""
    from sftb_optimizer.views.report import demo_report

    images = {"live trials compared": out / "comparison.png"}
    for name, run in summary["runs"].items():
        run_id = Path(run["mcap"] or "").name.removesuffix("-verify.mcap")
        for view in ("bode", "step") if run_id else ():
            images[f"{name}: {view} (given, start, final)"] = out / f"{run_id}-{view}.png"
        if run_id:
            run["report"] = str(out / f"{run_id}-report.html")
    return demo_report(out / "report.html", table, images, [f"Outputs in {out}."])


def _plots(out: Path, summary: dict[str, Any]) -> None:
    """Comparison of the verified trials (from their MCAPs)."""
    from sftb_optimizer.recording.mcap_read import read_messages
    from sftb_optimizer.views import plots

    trials = {}
    sources = {
        f"{k} (live)": v["mcap"] for k, v in summary["runs"].items() if k.startswith("defaults")
    }
    for label, path in sources.items():
        if not path or not Path(path).exists():
            continue
        states = [
            m.message
            for m in read_messages(
                path, [qualified_name(DEFAULT_NAMESPACE, CONTROLLER_STATE_TOPIC)]
            )
        ]
        # A watchdog's safe state (a stalled sample under load) has no measurement: not a sample.
        states = [s for s in states if math.isfinite(s.measurement_pa)]
        trials[label] = {
            "t_s": [s.header.stamp.sec + s.header.stamp.nanosec * 1e-9 for s in states],
            "r_pa": [s.reference_pa for s in states],
            "y_pa": [s.measurement_pa for s in states],
            "u_v": [s.command_v for s in states],
            "e_pa": [s.error_pa for s in states],
        }
    if trials:
        path = plots.comparison_figure(
            out / "comparison.png",
            trials,
            "Controller-only / integrated (defaults), deployed loop (Ts = 1e-4 s, delay 1)",
        )
        say(f"plot: {path}")


if __name__ == "__main__":
    sys.exit(main())
