"""``sftb-codesign optimize``: JSON schema, summary, progress, exit codes."""

from __future__ import annotations

import io
import json
import subprocess

import pytest

from sftb_optimizer.cli.codesign_cli import ProgressBar, build_parser
from sftb_optimizer.design.codesign import CodesignProgress

FAST = ["--mode", "controller", "--starts", "2"]
# The default starts where a figure is checked: the gains have two local optima on the
# phase-margin floor (IAE 14 476 and 14 692), and which one two starts reach turns on the
# last bits of the margins.
FIGURES = ["--mode", "controller"]


def optimize(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["sftb-codesign", "optimize", *args], capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def controller_run(tmp_path_factory):
    """One controller-only co-design through the CLI, its JSON and its output."""
    folder = tmp_path_factory.mktemp("optimize")
    path = folder / "result.json"
    out = optimize(*FIGURES, "--out", str(path), "--plot", str(folder / "views"))
    return out, json.loads(path.read_text())


def test_json_schema(controller_run):
    out, doc = controller_run
    assert out.returncode == 0, out.stderr
    keys = ("initial", "final", "improvement", "evaluations", "wall_s", "constraints_satisfied",
            "binding", "status", "robustness", "configuration")  # fmt: skip
    assert set(keys) <= set(doc)
    assert doc["status"] == "optimal" and doc["constraints_satisfied"] is True
    for design in ("initial", "final"):  # evaluate's format
        assert {"iae", "ise", "itae", "itse", "margins", "max_sensitivity", "sensitivity_bands",
                "parameters", "loop", "profile", "stable"} <= set(doc[design])  # fmt: skip
    assert doc["initial"]["stable"] is False  # the thesis's nominal gains, deployed
    assert doc["improvement"] is None  # ... whose trial diverges
    assert doc["improvement_over_start"] > 0.2
    assert doc["final"]["iae"] == pytest.approx(14476.0, rel=2e-3)
    config = doc["configuration"]
    assert (config["band"], config["ceiling_scheme"], config["mode"]) == ("hz", "relative",
                                                                          "controller")  # fmt: skip
    assert config["loop"] == {"model": "deployed", "period_s": 1e-4, "delay": 1}
    assert config["margin_floor"] == {"min_gm_db": 6.0, "min_pm_deg": 45.0}
    assert config["robust"] is False
    assert doc["robustness"]["samples"] > 0 and "pm_worst_deg" in doc["robustness"]
    assert "phase margin" in doc["binding"]
    assert isinstance(doc["evaluations"], int) and doc["wall_s"] > 0.0


def test_summary_and_progress_output(controller_run):
    out, _ = controller_run
    assert "co-design controller on the deployed loop" in out.stdout
    assert "IAE" in out.stdout and "binding:" in out.stdout and "robustness" in out.stdout
    # stderr is not a terminal here: occasional whole lines, no carriage returns.
    lines = out.stderr.strip().splitlines()
    assert lines and all(line.startswith("sftb-codesign: [") for line in lines)
    assert "\r" not in out.stderr and "100%" in lines[-1]


def test_result_file_and_loop_views_of_the_given_start_and_final_designs(controller_run):
    from pathlib import Path

    out, doc = controller_run
    printed = dict(
        line.strip().split(": ", 1) for line in out.stdout.splitlines() if " view: " in line
    )
    assert set(printed) == {"bode view", "nyquist view", "sensitivity-st view", "step view"}
    for path in printed.values():
        assert Path(path).is_absolute() and Path(path).read_bytes()[:4] == b"\x89PNG"
    result = next(line for line in out.stdout.splitlines() if line.strip().startswith("result:"))
    assert Path(result.split(": ", 1)[1]).is_absolute()
    assert doc["status"] == "optimal"


def test_json_to_stdout():
    out = optimize(*FAST, "--json", "--objective", "ise", "--min-pm", "50")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["objective"] == "ise"
    assert doc["final"]["margins"]["phase_deg"] >= 50.0


def test_infeasible_exits_1_with_the_least_violating_design(tmp_path):
    path = tmp_path / "r.json"
    out = optimize(*FAST, "--ceilings", "table5", "--band", "hz", "--out", str(path))
    assert out.returncode == 1, out.stderr
    doc = json.loads(path.read_text())
    assert doc["status"] == "infeasible"
    assert doc["configuration"]["band"] == "hz"
    assert "ceiling b1 (hz)" in doc["violated"]
    assert "infeasible" in out.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--mode", "plant"], "invalid choice"),
        (["--starts", "0"], "starts"),
        (["--min-pm", "95"], "min_pm_deg"),
        (["--min-gm", "-3"], "min_gm_db"),
        (["--period", "0"], "period"),
        (["--delay", "-1"], "delay"),
        (["--set", "m9=1"], "--set m9: unknown name"),
        (["--set", "m1=-1"], "m1"),
        (["--ceilings", "table4"], "invalid choice"),
        (["--out", "/nonexistent/dir/r.json"], "--out /nonexistent/dir/r.json"),
        (["--json", "r.json"], "unrecognized arguments: r.json"),  # --json is a flag
        (["--set", "kp=nan", "--mode", "controller"], "kp"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, message):
    out = optimize(*args)
    assert out.returncode == 2, out.stdout
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], out.stderr


def test_robust_flag_and_defaults_parse():
    parser = build_parser()
    assert parser.parse_args(["optimize"]).robust is None
    assert parser.parse_args(["optimize", "--robust"]).robust is True
    assert parser.parse_args(["optimize", "--no-robust"]).robust is False
    args = parser.parse_args(["optimize"])
    assert (args.mode, args.ceilings, args.band, args.starts) == ("integrated", "relative", "hz", 8)


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def report(fraction: float, stage: str = "start 1/2") -> CodesignProgress:
    return CodesignProgress(evaluations=int(100 * fraction), best_objective=1234.5,
                            max_violation=0.0, fraction=fraction, stage=stage)  # fmt: skip


def test_progress_bar_updates_in_place_on_a_terminal():
    stream = _Terminal()
    bar = ProgressBar(stream, unit=" Pa*s")
    for fraction in (0.1, 0.5, 1.0):
        bar(report(fraction))
    bar.close()
    text = stream.getvalue()
    assert text.count("\r") == 3 and text.endswith("\n") and text.count("\n") == 1
    assert "100%" in text and "best 1234.5 Pa*s" in text


def test_progress_bar_writes_occasional_lines_elsewhere():
    stream = io.StringIO()
    bar = ProgressBar(stream, interval_s=3600.0)
    for fraction in (0.1, 0.2, 0.3):
        bar(report(fraction))
    bar(report(0.6, "start 2/2"))
    bar.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and "start 2/2" in lines[1] and "\r" not in stream.getvalue()
