"""The README's main job under test (issue 17): ``ros_ws/run demo`` in its short mode (one
local search per co-design, the same steps) ends well and leaves what it says it leaves."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.sim_time]

RUN = Path(__file__).resolve().parents[2] / "ros_ws" / "run"
RUNS = ("thesis/controller", "thesis/integrated", "defaults/controller", "defaults/integrated")


def test_short_demo_summary_and_files(ros_env, tmp_path):
    env = dict(ros_env, SFTB_DEMO_DOMAIN=ros_env["ROS_DOMAIN_ID"])
    done = subprocess.run(
        [str(RUN), "demo", "--out", str(tmp_path), "--starts", "1"],
        capture_output=True, text=True, timeout=1500, env=env,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    report = Path(lines[-1].removeprefix("report: "))
    assert lines[-1].startswith("report: ") and report == tmp_path.resolve() / "report.html"

    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["runs"]) == set(RUNS)
    # The thesis's gains are unstable on the deployed loop: shown offline, never run live.
    assert summary["nominal"]["run_live"] is False
    assert "unstable" in summary["nominal"]["deployed_offline"]
    assert summary["start"]["status"] == "ok"  # the live trial runs gains that hold the margins
    for name, run in summary["runs"].items():
        assert run["status"] in ("converged", "infeasible"), (name, run["message"])
        # Live = predicted: every design was verified through ROS and matched.
        assert run["live_iae"] == pytest.approx(run["final_iae"], rel=1e-6), name
        assert run["final_iae"] > 0 and Path(run["mcap"]).is_file(), name
        assert run["improvement"] is None or run["improvement"] < 1.0
        run_id = Path(run["mcap"]).name.removesuffix("-verify.mcap")
        for view in ("bode", "nyquist", "sensitivity-st", "step", "convergence"):
            assert (tmp_path / f"{run_id}-{view}.png").stat().st_size > 10_000, (name, view)
        assert Path(run["report"]).is_file()
    pushed = [name for name, run in summary["runs"].items() if run["pushed"]]
    assert pushed in ([], ["defaults/integrated"])  # only the integrated default design
    assert set(summary["integrated_vs_controller"]) <= {"thesis", "defaults"}
    table = "\n".join(summary["table"])
    assert "live = verified through ROS" in table and "lower IAE" in table
    for figure in summary["integrated_vs_controller"].values():
        assert f"{figure:.1%} lower IAE" in table
    assert (tmp_path / "comparison.png").is_file()
    page = report.read_text(encoding="utf-8")
    assert len(re.findall(r'src="data:image/png;base64,', page)) >= 1 + 2 * len(RUNS)
    assert "integrated vs controller-only" in page
