"""Run reports (sftb_optimizer.views.report): one self-contained HTML file with the loop views
embedded, the designs compared, every constraint with its margin, verification and push."""

from __future__ import annotations

import base64
import re
from types import SimpleNamespace

import pytest

from sftb_controller.chirp import thesis_chirp
from sftb_optimizer.design.codesign import CodesignConfig, optimize_design
from sftb_optimizer.views.report import constraint_rows, html_report, write_run_views_and_report
from sftb_sim.plant import PlantParameters


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A short controller-only co-design (one start, no Monte Carlo report) and its report."""
    folder = tmp_path_factory.mktemp("run")
    config = CodesignConfig(mode="controller", starts=1, report_samples=0, max_iterations=20)
    design = optimize_design(PlantParameters(), 1.4e-6, 3.3e-5, thesis_chirp(), config)
    result = SimpleNamespace(
        mcap_path=str(folder / "run-1-verify.mcap"), final_iae=design.objective_final,
        live_iae=design.objective_final, pushed=True, message="pushed kp=... (test)",
    )  # fmt: skip
    path = write_run_views_and_report(folder, "run-1", design, result)
    return design, path, path.read_text(encoding="utf-8")


def test_report_is_one_file_with_the_views_embedded(run):
    _, path, text = run
    assert path.name == "run-1-report.html" and path.is_absolute()
    assert "<img" in text and 'src="http' not in text and "<link" not in text  # self-contained
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', text)
    assert len(images) == 4  # bode, nyquist, sensitivity-st, step
    assert all(base64.b64decode(i)[:4] == b"\x89PNG" for i in images)
    for name in ("bode", "nyquist", "sensitivity-st", "step"):
        assert (path.parent / f"run-1-{name}.png").is_file()


def test_report_compares_designs_and_states_constraints_verification_and_push(run):
    design, _, text = run
    # The thesis's gains (given) are unstable when deployed: the table says so.
    given = re.search(r"<tr><td>given</td>(.*?)</tr>", text).group(1)
    assert '<span class="bad">NO</span>' in given  # stable: NO
    final = re.search(r"<tr><td>final</td>(.*?)</tr>", text).group(1)
    assert f"<td>{design.objective_final:.5g}</td>" in final
    assert f"<td>{design.final['margins']['gain_db']:.5g}</td>" in final
    for check in design.checks:
        assert f"<td>{check['constraint']}</td>" in text
    assert "Verification through the live loop" in text and "run-1-verify.mcap" in text
    verified = re.search(r"Verification through the live loop.*?</tr>\s*<tr>(.*?)</tr>", text, re.S)
    assert "<td>0</td>" in verified.group(1)  # live / predicted - 1: the live index as predicted
    assert "Pushed to the controller: yes" in text


def test_constraint_margins_are_the_distance_to_the_nearer_limit(tmp_path):
    rows = constraint_rows([
        {"constraint": "gain margin", "value": 7.5, "lower": 6.0, "satisfied": True},
        {"constraint": "ceiling b1", "value": 0.5, "upper": 0.4, "satisfied": False},
        {"constraint": "bound kp", "value": 2.0, "lower": 1.0, "upper": 2.5, "satisfied": True},
        {"constraint": "stable", "value": True, "satisfied": True},
    ])  # fmt: skip
    assert [r[4] for r in rows] == [1.5, pytest.approx(-0.1), 0.5, None]
    page = html_report(tmp_path / "r.html", "t <x>", ["a & b"], [("c", ["h"], [[None]])])
    assert "t &lt;x&gt;" in page.read_text() and "a &amp; b" in page.read_text()
