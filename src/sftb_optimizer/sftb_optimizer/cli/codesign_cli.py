"""``sftb-codesign``: offline evaluation and co-design of SFTB designs.

``sftb-codesign evaluate`` simulates the chirp trial of one design on a loop model and
prints its indices, sensitivity maxima (both bands), margins and stability, as a table or
(``--json``) as one JSON object; ``--plot DIR`` draws its loop views
(:func:`sftb_optimizer.views.loop_views.write_loop_views`: Bode, Nyquist, |S| and |T|, step
response) and ``--export FILE`` writes the deployed loop for MATLAB or python-control
(:mod:`sftb_optimizer.views.loop_export`). ``sftb-codesign optimize`` co-designs the PI gains alone
or with the mechanism (:func:`sftb_optimizer.design.codesign.optimize_design`) from the same start
design, shows its progress on stderr and prints a summary (``--json``: the full result on
stdout instead; ``--out FILE``: the full result to a file; ``--plot DIR``: the loop views of
the start and the final design side by side). Paths in the output are absolute. Bad input
exits with code 2 and a one-line reason.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any, NoReturn, TextIO

from sftb_controller.analysis.loops import LoopModel
from sftb_controller.analysis.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG
from sftb_controller.chirp import THESIS_AMPLITUDE_PA, ChirpError, ChirpProfile, thesis_chirp
from sftb_sim.contracts import DEFAULT_PERIOD_S
from sftb_sim.plant import PARAMETER_NAMES, ParameterError, PlantParameters, load_params_file
from sftb_sim.validation import finite_float

GAIN_NAMES = ("kp", "ki")
#: The thesis's nominal (manually tuned) gains, Table 7 [V/Pa], [V/(Pa*s)].
NOMINAL_GAINS = {"kp": 1.4e-6, "ki": 3.3e-5}
SETTABLE = (*PARAMETER_NAMES, "sensor_gain", "sensor_pole", "noise_variance", *GAIN_NAMES)


class UsageError(Exception):
    """Bad command-line input; the message is the one-line reason."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


def _assignment(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep:
        raise argparse.ArgumentTypeError(f"--set {text!r}: expected NAME=VALUE")
    if name not in SETTABLE:
        raise argparse.ArgumentTypeError(
            f"--set {name}: unknown name; allowed: {', '.join(SETTABLE)}"
        )
    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--set {name}: {value!r} is not a number") from None
    return name, number


def _add_start_options(parser: argparse.ArgumentParser, set_prefix: str, params_help: str) -> None:
    """Add the start-design and loop options that ``evaluate`` and ``optimize`` share.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The subcommand's parser.
    set_prefix : str
        Put before the help text of ``--set``.
    params_help : str
        Help text of ``--params``.
    """
    parser.add_argument(
        "--set", action="append", default=[], type=_assignment, metavar="NAME=VALUE",
        help=f"{set_prefix}override a parameter or gain (repeatable): {', '.join(SETTABLE)}",
    )  # fmt: skip
    parser.add_argument("--params", metavar="FILE", help=params_help)
    parser.add_argument(
        "--loop", choices=("deployed", "continuous"), default="deployed",
        help="loop model (default deployed: the sampled PI with hold and delay the nodes run)",
    )  # fmt: skip
    parser.add_argument(
        "--period", type=float, default=DEFAULT_PERIOD_S, metavar="S",
        help="controller period [s] (default 1e-4)",
    )  # fmt: skip
    parser.add_argument(
        "--delay", type=int, metavar="N",
        help="command delay [samples] of the deployed loop (default 1; continuous: none)",
    )  # fmt: skip
    parser.add_argument(
        "--amplitude", type=float, default=THESIS_AMPLITUDE_PA, metavar="PA",
        help=f"chirp amplitude [Pa] (default {THESIS_AMPLITUDE_PA:g}, the thesis calibration)",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="noise seed (default 0)")


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-codesign``."""
    parser = _Parser(
        prog="sftb-codesign",
        description="Offline evaluation of SFTB designs (plant parameters + PI gains).",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    ev = sub.add_parser(
        "evaluate",
        help="simulate one design's chirp trial and report every figure",
        description="Simulate one design's chirp trial (thesis chirp: linear 1->50 Hz, 1 s, "
        f"amplitude {THESIS_AMPLITUDE_PA:g} Pa calibrated to the thesis's nominal IAE 1418) "
        "and report IAE/ISE/ITAE/ITSE, max sensitivities on both bands, margins and "
        "stability. Defaults: Table 1 plant, thesis nominal gains kp=1.4e-6 ki=3.3e-5, "
        "deployed loop (Ts = 1e-4 s, one sample of delay). The thesis's own figures come "
        "from --loop continuous.",
    )
    _add_start_options(ev, set_prefix="", params_help="ROS-style YAML params file (plant, kp, ki)")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.add_argument(
        "--plot", metavar="DIR",
        help="write the loop views (bode.png, nyquist.png, sensitivity-st.png, step.png) to DIR "
        "(created if missing)",
    )  # fmt: skip
    ev.add_argument(
        "--export", metavar="FILE",
        help="write the deployed loop (plant, sensor, PI, delay as state-space blocks, and its "
        "figures) to FILE.mat for MATLAB or python-control (scipy.io; see README)",
    )  # fmt: skip
    _add_optimize_parser(sub)
    return parser


def _goal_starts(text: str) -> int:
    """``--starts`` of a goal: an integer from 1 to the optimizer's limit ``MAX_STARTS``."""
    from sftb_optimizer.trials.checks import MAX_STARTS

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid int value: {text!r}") from None
    if not 1 <= value <= MAX_STARTS:
        raise argparse.ArgumentTypeError(f"must be 1 to {MAX_STARTS} (got {value})")
    return value


def add_codesign_options(parser: argparse.ArgumentParser, *, goal: bool = False) -> None:
    """Add the co-design options that ``sftb-codesign optimize`` and ``sftb-optimize`` share.

    ``--mode``, ``--objective``, ``--ceilings``, ``--band``, ``--starts``, ``--global``,
    ``--robust`` and the margin floors ``--min-gm`` and ``--min-pm``, each with the default of
    :class:`~sftb_optimizer.design.codesign.CodesignConfig`.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser.
    goal : bool
        Whether the options fill an ``sftb_msgs/Optimize`` goal (``sftb-optimize``) rather
        than a configuration. A goal's ``robust`` cannot say off (False is the optimizer's
        choice), so there is no ``--no-robust``; its floor 0 means "not given", so a floor
        must be a finite number > 0 (offline the configuration checks the floors, naming
        ``min_gm_db`` / ``min_pm_deg``); its ``starts`` are at most
        :data:`~sftb_optimizer.trials.checks.MAX_STARTS`.
    """
    from sftb_optimizer.design.codesign import CEILING_SCHEMES, MODES, OBJECTIVES
    from sftb_optimizer.design.sensitivity import BANDS
    from sftb_optimizer.ros.optimizer_client import number
    from sftb_optimizer.trials.checks import MAX_STARTS

    # (option, choices, default, help): every default shown in --help
    for option, choices, default, text in (
        ("--mode", MODES, "integrated", "design variables: the PI gains (controller) or gains "
         "and mechanism (integrated, the default)"),
        ("--objective", OBJECTIVES, "iae", "index to minimise: iae [Pa*s], ise [Pa^2*s], "
         "itae [Pa*s^2], itse [Pa^2*s^2] (default iae)"),
        ("--ceilings", CEILING_SCHEMES, "relative", "sensitivity ceilings: factor x the "
         "Table 1 design's maxima (relative, the default) or the thesis's Table 5 (table5)"),
        ("--band", BANDS, "hz", "band of the sensitivity maxima: true 1-50 Hz (hz, the "
         "default) or the thesis's MATLAB grid (thesis)"),
    ):  # fmt: skip
        parser.add_argument(option, choices=choices, default=default, help=text)
    limit = f", 1 to {MAX_STARTS}" if goal else ""
    parser.add_argument(
        "--starts", type=_goal_starts if goal else int, default=8, metavar="N",
        help=f"local searches{limit} (default 8)",
    )  # fmt: skip
    parser.add_argument(
        "--global", dest="global_search", action="store_true",
        help="run differential evolution before the local searches",
    )  # fmt: skip
    chooser = "the optimizer's choice, " if goal else ""
    parser.add_argument(
        "--robust",
        action="store_true" if goal else argparse.BooleanOptionalAction,
        default=False if goal else None,
        help=f"hold the margin floor over the manufacturing tolerances (default: {chooser}on "
        "for deployed loops with a period >= 5e-4 s)",
    )
    floor = number(0.0, strict=True) if goal else float
    parser.add_argument(
        "--min-gm", type=floor, default=MIN_GAIN_MARGIN_DB, metavar="DB",
        help=f"gain-margin floor [dB] (default {MIN_GAIN_MARGIN_DB:g})",
    )  # fmt: skip
    parser.add_argument(
        "--min-pm", type=floor, default=MIN_PHASE_MARGIN_DEG, metavar="DEG",
        help=f"phase-margin floor [deg] (default {MIN_PHASE_MARGIN_DEG:g})",
    )  # fmt: skip


def _add_optimize_parser(sub: argparse._SubParsersAction) -> None:
    """The ``optimize`` subcommand: the co-design options (:func:`add_codesign_options`), the
    start-design and loop options of ``evaluate`` (:func:`_add_start_options`) and its
    outputs."""
    op = sub.add_parser(
        "optimize",
        help="co-design the PI gains (controller) or gains and mechanism (integrated)",
        description="Minimise the chirp trial's index subject to the Table 4 bounds, the "
        "sensitivity ceilings and a margin floor on the loop as deployed; the start design "
        "is given as for evaluate (its gains are halved until the floor holds). Progress on "
        "stderr, summary on stdout. Exit 0: every constraint verified; 1: infeasible "
        "(least-violating design), failed or interrupted (best design so far); 2: bad input.",
    )
    add_codesign_options(op)
    _add_start_options(
        op, set_prefix="start design: ", params_help="start design: ROS-style YAML params file"
    )
    op.add_argument("--json", action="store_true", help="print the full result as one JSON object")
    op.add_argument("--out", metavar="FILE", help="write the full result as JSON to FILE")
    op.add_argument(
        "--plot", metavar="DIR",
        help="write the loop views of the start and the final design to DIR (created if "
        "missing)",
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class _Start:
    """The start-design and loop options of a command line, read and checked."""

    params: PlantParameters
    kp: float
    ki: float
    profile: ChirpProfile
    loop: LoopModel


def _read_start_options(args: argparse.Namespace) -> _Start:
    """Read the options of :func:`_add_start_options`.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line of ``evaluate`` or ``optimize``.

    Returns
    -------
    _Start
        Table 1 plant and the thesis's nominal gains, updated by ``--params`` then
        ``--set``; the thesis chirp with ``--seed`` and ``--amplitude``; the loop.

    Raises
    ------
    UsageError, ParameterError, ChirpError
        On an unreadable params file or invalid values.
    """
    params = PlantParameters()
    gains = dict(NOMINAL_GAINS)
    if args.params:
        try:
            params, extra = load_params_file(args.params, allowed_extra=GAIN_NAMES)
        except OSError as exc:
            raise UsageError(f"--params {args.params}: {exc.strerror or exc}") from None
        gains.update({k: finite_float(k, v, ParameterError) for k, v in extra.items()})
    overrides = dict(args.set)
    gains.update({k: overrides.pop(k) for k in GAIN_NAMES if k in overrides})
    params = params.replace(**overrides)
    profile = dataclasses.replace(thesis_chirp(args.seed), amplitude_pa=args.amplitude)
    loop = LoopModel(args.loop, args.period, args.delay)
    return _Start(params, gains["kp"], gains["ki"], profile, loop)


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _table(result: dict[str, Any]) -> str:
    loop = result["loop"]
    where = (
        f"deployed loop (Ts = {loop['period_s']:g} s, {loop['delay']} sample(s) of delay)"
        if loop["model"] == "deployed"
        else "continuous loop (the thesis's PI)"
    )
    m = result["margins"]
    lines = [
        f"design evaluated on the {where}",
        f"  stable: {_fmt(result['stable'])}   GM {_fmt(m['gain_db'])} dB   "
        f"PM {_fmt(m['phase_deg'])} deg   Ms {_fmt(m['peak_sensitivity'])}",
        f"  IAE {_fmt(result['iae'])} Pa*s   ISE {_fmt(result['ise'])} Pa^2*s   "
        f"ITAE {_fmt(result['itae'])}   ITSE {_fmt(result['itse'])}   "
        f"max|e| {_fmt(result['max_abs_error_pa'])} Pa",
        f"  chirp: amplitude {result['profile']['amplitude_pa']:g} Pa, seed "
        f"{result['profile']['noise_seed']}, {result['samples']} samples",
        "  max |S_p(jw)|        band hz (1-50 Hz, w = 2 pi f)   band thesis (MATLAB grid)",
    ]
    for name, value in result["max_sensitivity"]["hz"].items():
        thesis = result["max_sensitivity"]["thesis"][name]
        lines.append(f"    {name:<5} {value:>24.5g} {thesis:>28.5g}")
    lines.append("  parameters: " + ", ".join(
        f"{k}={_fmt(v)}" for k, v in result["parameters"].items()
    ))  # fmt: skip
    return "\n".join(lines)


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-codesign``; exit 0 on success, 2 on bad input."""
    from sftb_optimizer.design.evaluate import evaluate_design

    try:
        args = build_parser().parse_args(argv)
        start = _read_start_options(args)
        if args.command == "optimize":
            config = _optimize_config(args, start)
        else:
            _check_evaluate_files(args, start)  # before the (slow) evaluation
            result = evaluate_design(start.params, start.kp, start.ki, start.profile, start.loop)
    except (UsageError, ParameterError, ChirpError, ValueError) as exc:
        print(f"sftb-codesign: error: {exc}", file=sys.stderr)
        return 2
    if args.command == "optimize":
        return _optimize(args, start, config)
    try:
        files = _evaluate_files(args, start)
    except (UsageError, ValueError, OSError) as exc:
        print(f"sftb-codesign: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(_json_safe({**result, "files": files})))
    else:
        print(_table(result))
        for name, path in files.items():
            print(f"  {name}: {path}")
    return 0


def _plot_folder(text: str) -> Path:
    """``--plot DIR`` made absolute and created."""
    folder = Path(text).resolve()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--plot {text}: {exc.strerror or exc}") from None
    return folder


def _check_evaluate_files(args: argparse.Namespace, start: _Start) -> None:
    """Refuse an ``--export`` that cannot be written, before any work."""
    if args.export:
        from sftb_optimizer.views.loop_export import check_export_path

        if start.loop.kind != "deployed":
            raise UsageError("--export: only the deployed loop (the loop the nodes run)")
        check_export_path(args.export)


def _evaluate_files(args: argparse.Namespace, start: _Start) -> dict[str, str]:
    """The files of ``evaluate --plot/--export``: name -> absolute path."""
    from sftb_optimizer.views.loop_views import LoopDesign, write_loop_views

    files: dict[str, str] = {}
    if args.export:
        from sftb_optimizer.views.loop_export import export_loop

        loop = start.loop
        files["export"] = str(
            export_loop(args.export, start.params, start.kp, start.ki, loop.period_s, loop.delay)
        )
    if args.plot:
        design = LoopDesign("design", start.params, start.kp, start.ki)
        paths, _ = write_loop_views(_plot_folder(args.plot), [design], start.loop)
        files.update({f"{name} view": str(path) for name, path in paths.items()})
    return files


# ----------------------------------------------------------------------------------------------
# optimize


def _optimize_config(args: argparse.Namespace, start: _Start) -> Any:
    """The :class:`~sftb_optimizer.design.codesign.CodesignConfig` of the command line."""
    from sftb_optimizer.design.codesign import CodesignConfig

    if args.out is not None and not Path(args.out).resolve().parent.is_dir():
        raise UsageError(f"--out {args.out}: no such directory")
    return CodesignConfig(
        mode=args.mode,
        objective=args.objective,
        ceilings=args.ceilings,
        band=args.band,
        loop=start.loop.kind,
        period_s=start.loop.period_s,
        delay=start.loop.delay,
        min_gm_db=args.min_gm,
        min_pm_deg=args.min_pm,
        starts=args.starts,
        global_search=args.global_search,
        robust=args.robust,
    )


class ProgressBar:
    """Progress of a co-design on a text stream (stderr by default).

    On a terminal one line is rewritten in place (``\\r``); otherwise a line is written when
    the stage changes and at most every ``interval_s`` seconds, so logs stay short.

    Parameters
    ----------
    stream : TextIO, optional
        Where to write (default ``sys.stderr``).
    unit : str
        Unit of the index, for the best value shown.
    interval_s : float
        Least time between two lines when the stream is not a terminal [s].
    width : int
        Characters of the bar.
    """

    def __init__(
        self, stream: TextIO | None = None, unit: str = "", interval_s: float = 2.0, width: int = 24
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.unit = unit
        self.interval_s = interval_s
        self.width = width
        self._last_time = -math.inf
        self._last_stage = None
        self._shown = 0

    def text(self, p: Any) -> str:
        """One line for a :class:`~sftb_optimizer.design.codesign.CodesignProgress`."""
        filled = round(self.width * p.fraction)
        best = "-" if p.best_objective is None else f"{p.best_objective:.6g}{self.unit}"
        return (
            f"[{'#' * filled}{'.' * (self.width - filled)}] {100.0 * p.fraction:3.0f}%  "
            f"{p.evaluations} simulations  best {best}  violation {p.max_violation:.2g}  "
            f"{p.stage}"
        )

    def __call__(self, p: Any) -> None:
        """Show one progress report."""
        now = time.monotonic()
        line = self.text(p)
        if self.tty:
            self.stream.write("\r" + line.ljust(self._shown))
            self._shown = len(line)
        elif p.stage != self._last_stage or now - self._last_time >= self.interval_s:
            self.stream.write(f"sftb-codesign: {line}\n")
            self._last_time, self._last_stage = now, p.stage
        self.stream.flush()

    def close(self) -> None:
        """End the in-place line (terminal only)."""
        if self.tty and self._shown:
            self.stream.write("\n")
            self.stream.flush()


_UNITS = {"iae": " Pa*s", "ise": " Pa^2*s", "itae": " Pa*s^2", "itse": " Pa^2*s^2"}


def _optimize(args: argparse.Namespace, start: _Start, config: Any) -> int:
    """Run the co-design with a progress bar and Ctrl-C as a request to stop."""
    from sftb_optimizer.design.codesign import optimize_design

    interrupted = []
    previous = signal.signal(signal.SIGINT, lambda *_: interrupted.append(True))
    bar = ProgressBar(unit=_UNITS[config.objective])
    try:
        result = optimize_design(start.params, start.kp, start.ki, start.profile, config,
                                 progress=bar, should_stop=lambda: bool(interrupted))  # fmt: skip
    except ValueError as exc:
        bar.close()
        print(f"sftb-codesign: error: {exc}", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGINT, previous)
    bar.close()
    document = json.dumps(_json_safe(result.to_json()))
    files = {}
    if args.out:
        out = Path(args.out).resolve()
        out.write_text(document + "\n", encoding="utf-8")
        files["result"] = str(out)
    if args.plot:
        from sftb_optimizer.views.loop_views import codesign_designs, write_loop_views

        cfg = result.config
        paths, _ = write_loop_views(
            _plot_folder(args.plot), codesign_designs(result), cfg.loop_model
        )
        files.update({f"{name} view": str(path) for name, path in paths.items()})
    if args.json:
        print(document)
    else:
        print(_optimize_summary(result))
        for name, path in files.items():
            print(f"  {name}: {path}")
    return 0 if result.status == "optimal" else 1


def _optimize_summary(result: Any) -> str:
    """Human-readable outcome of a co-design."""
    cfg = result.config
    unit = _UNITS[cfg.objective]
    loop = (
        f"deployed loop (Ts = {cfg.period_s:g} s, {cfg.loop_model.delay} sample(s) of delay)"
        if cfg.loop == "deployed"
        else "continuous loop (the thesis's PI)"
    )
    name = cfg.objective.upper()
    initial = (
        f"{_fmt(result.objective_initial)}{unit} (improvement {100.0 * result.improvement:.1f} %)"
        if result.improvement is not None
        else "diverges"
    )
    m = result.final["margins"]
    lines = [
        f"co-design {cfg.mode} on the {loop}: {result.status} ({result.message})",
        f"  {name} {_fmt(result.objective_final)}{unit}; given design: {initial}; start with "
        f"gains x{_fmt(result.start['gain_scale'])}: {_fmt(result.start['objective'])}{unit} "
        f"(improvement {100.0 * result.improvement_over_start:.1f} %)",
        f"  final: GM {_fmt(m['gain_db'])} dB  PM {_fmt(m['phase_deg'])} deg  "
        f"Ms {_fmt(m['peak_sensitivity'])}  stable {_fmt(result.final['stable'])}",
        f"  ceilings: {cfg.ceilings} on band {cfg.band}, worst ratio "
        f"{result.worst_ceiling_ratio:.4g}; margin floor GM >= {cfg.min_gm_db:g} dB, "
        f"PM >= {cfg.min_pm_deg:g} deg{' over the tolerances' if cfg.robust_search else ''}",
        f"  constraints satisfied: {_fmt(result.constraints_satisfied)}; binding: "
        f"{', '.join(result.binding) or '-'}",
    ]
    if result.robustness is not None:
        r = result.robustness
        lines.append(
            f"  robustness ({r['samples']} samples of the thesis's uncertainty): {name} p50 "
            f"{_fmt(r['indices'][cfg.objective]['p50'])}, p95 "
            f"{_fmt(r['indices'][cfg.objective]['p95'])}, worst GM {_fmt(r['gm_worst_db'])} dB, "
            f"PM {_fmt(r['pm_worst_deg'])} deg, unstable {100.0 * r['unstable_fraction']:.0f} %"
        )
    if result.intersample is not None and result.intersample["flagged"]:
        lines.append(
            "  warning: the inter-sample IAE differs by "
            f"{100.0 * result.intersample['relative_difference']:.1f} % (aliasing)"
        )
    variables = {k: result.final["parameters"][k] for k in cfg.variables}
    lines.append("  design: " + ", ".join(f"{k}={_fmt(v)}" for k, v in variables.items()))
    lines.append(f"  {result.evaluations} simulations, {result.wall_s:.1f} s")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
