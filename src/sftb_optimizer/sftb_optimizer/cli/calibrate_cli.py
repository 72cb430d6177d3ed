"""``sftb-calibrate``: fit parameters of the SFTB twin to recorded trials (the command line of
:mod:`sftb_optimizer.calibration.calibrate`).

Usage::

    sftb-calibrate TRIAL.mcap [TRIAL.mcap ...] --fit sensor_gain,b1,k12 \\
        [--params START.yaml] [--out PARAMS.yaml] [--plot FIT.png]

Output. A ROS 2 parameter file the twin loads (``sftb-twin --ros-args --params-file FILE``):
every plant field under node ``/**`` (``--out-node`` to choose), plus the twin settings of the
``--params`` file (period, delay, ...). The plot overlays, per trial, the measured load cell,
the twin at the start parameters and the fitted twin, with the residual below.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sftb_optimizer.calibration.calibrate import (
    FITTABLE,
    RESIDUAL_RATIO,
    TWIN_SETTINGS,
    calibrate,
    calibration_figure,
    check_names,
)
from sftb_optimizer.calibration.recordings import CalibrationError, read_trial
from sftb_sim.plant import ParameterError, PlantParameters, load_params_file, write_params_file
from sftb_sim.rosutil import add_renamed_option

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``sftb-calibrate``."""
    parser = argparse.ArgumentParser(
        prog="sftb-calibrate",
        description="Fit parameters of the SFTB twin to recorded trials (MCAP) by least squares "
        "on the twin's sampled plant driven by the recorded commands; report the fit with ~95 % "
        "confidence intervals and write a parameter file the twin loads. Exit 1, nothing "
        "written, when a recording cannot be used (or is of another model, e.g. an RFTB "
        "trial), or the fit is not usable: not converged, a parameter not determined, or the "
        "residual RMS above --max-residual-ratio x the noise level.",
    )
    parser.add_argument("trials", nargs="+", type=Path, help="MCAP recordings of trials")
    parser.add_argument(
        "--fit",
        action="append",
        required=True,
        metavar="NAMES",
        help=f"comma-separated parameters to fit (repeatable), among {', '.join(FITTABLE)}",
    )
    parser.add_argument(
        "--params", type=Path, help="start parameters: a ROS 2 parameter file (default nominal)"
    )
    parser.add_argument(
        "--params-node", help="node entry to read from --params (if it holds several)"
    )
    parser.add_argument("--out", type=Path, help="write the fitted parameters here (ROS 2 YAML)")
    parser.add_argument(
        "--out-node", default="/**", metavar="NODE",
        help="node name of the --out entry (default /**: every node)",
    )  # fmt: skip
    add_renamed_option(parser, "--node", "--out-node")
    parser.add_argument("--plot", type=Path, help="write measured vs twin to this PNG")
    parser.add_argument("--namespace", default="/sftb", help="topics' namespace (default /sftb)")
    parser.add_argument(
        "--delay", type=int, help="command delay [samples] if a recording does not say (default 1)"
    )
    parser.add_argument(
        "--keep-noise", action="store_true",
        help="keep the start's noise_variance (default: the residual variance)",
    )  # fmt: skip
    parser.add_argument(
        "--max-evaluations", type=int, metavar="N",
        help="most residual evaluations of the fit (default: scipy's, 100 per parameter)",
    )  # fmt: skip
    parser.add_argument(
        "--max-residual-ratio", type=float, default=RESIDUAL_RATIO, metavar="K",
        help="largest residual RMS of a usable fit, in multiples of the noise level (default "
        f"{RESIDUAL_RATIO:g}; 1 is the noise itself)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sftb-calibrate``; returns the exit status (1 on a data or fit error,
    or a fit that is not usable,
    :attr:`~sftb_optimizer.calibration.calibrate.CalibrationResult.problems`: then no
    parameter file is written)."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    names = [n.strip() for item in args.fit for n in item.split(",") if n.strip()]
    try:
        start, extra = PlantParameters(), {}
        if args.params is not None:
            start, extra = load_params_file(
                args.params, node=args.params_node, allowed_extra=TWIN_SETTINGS
            )
        check_names(names, start)  # before the (slow) reading
        trials = [read_trial(p, args.namespace, args.delay) for p in args.trials]
        for trial in trials:
            if trial.unanswered:
                print(
                    f"sftb-calibrate: note: {trial.path}: {trial.unanswered} sample(s) with no "
                    "recorded answer: the command before is held over them",
                    file=sys.stderr,
                )
            if trial.late_commands:
                print(
                    f"sftb-calibrate: note: {trial.path}: {trial.late_commands} command(s) "
                    "reached the rig late (the bridge's late_command): the model applies each "
                    "from the sample it acted at",
                    file=sys.stderr,
                )
            if trial.missing:
                print(
                    f"sftb-calibrate: note: {trial.path}: {trial.missing} of "
                    f"{trial.samples + trial.missing} samples missing in {trial.gaps} gap(s) (lost "
                    "on the way or skipped by the rig): the command is held over them, the "
                    "residual skips them",
                    file=sys.stderr,
                )
        if args.plot is not None and not args.plot.parent.is_dir():
            raise CalibrationError(f"--plot: folder {args.plot.parent} does not exist")
        result = calibrate(
            trials, names, start, keep_noise=args.keep_noise,
            max_evaluations=args.max_evaluations, max_residual_ratio=args.max_residual_ratio,
        )  # fmt: skip
        if args.out is not None and not result.problems:
            write_params_file(args.out, result.params, node=args.out_node, extra=extra)
        if args.plot is not None:
            calibration_figure(args.plot, trials, result)
    except (CalibrationError, ParameterError, OSError) as exc:
        print(f"sftb-calibrate: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(result.to_json()) if args.json else result.report())
    if args.plot is not None and not args.json:
        print(f"plot: {args.plot.resolve()}")
    if result.problems:
        written = f": {args.out.resolve()} not written" if args.out is not None else ""
        print(f"sftb-calibrate: {'; '.join(result.problems)}{written}", file=sys.stderr)
        return 1
    if args.out is not None and not args.json:
        out = args.out.resolve()
        print(f"wrote {out} (load with: sftb-twin --ros-args --params-file {out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
