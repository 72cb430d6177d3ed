"""Co-design core: the FINDINGS figures on the deployed loop, re-verified independently."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from sftb_controller.analysis.loops import LoopModel, LoopResponse, closed_loop_poles
from sftb_controller.analysis.margins import loop_margins, margin_grid
from sftb_controller.chirp import thesis_chirp
from sftb_optimizer.design.codesign import (
    TABLE4_BOUNDS,
    TABLE5_CEILINGS,
    CodesignConfig,
    CodesignProgress,
    margin_clearance,
    optimize_design,
    sensitivity_ceilings,
    stabilise_gains,
)
from sftb_optimizer.design.codesign.config import STALL_ITERATIONS
from sftb_optimizer.design.evaluate import evaluate_design
from sftb_optimizer.design.sensitivity import max_sensitivities
from sftb_sim.plant import SENSITIVITY_NAMES, PlantParameters

NOMINAL = PlantParameters()
THESIS_GAINS = (1.4e-6, 3.3e-5)  # unstable on the deployed loop
PROFILE = thesis_chirp()
# FINDINGS, "The loop as deployed" (Ts = 1e-4 s, one sample of delay, GM >= 6 dB, PM >= 45).
FINDINGS = {
    ("relative", "hz"): {"controller": 14476.0, "integrated": 2818.0},
    ("table5", "thesis"): {"controller": 14500.0, "integrated": 1140.0},
}
CONFIGS = list(FINDINGS)


def run(mode: str, ceilings: str = "relative", band: str = "hz", **options):
    config = CodesignConfig(mode=mode, ceilings=ceilings, band=band, **options)
    return optimize_design(NOMINAL, *THESIS_GAINS, PROFILE, config)


@pytest.fixture(scope="module")
def results():
    """One optimisation per (configuration, mode), computed on first use."""
    cache = {}

    def get(ceilings: str, band: str, mode: str):
        key = (ceilings, band, mode)
        if key not in cache:
            cache[key] = run(mode, ceilings, band, report_samples=16)
        return cache[key]

    return get


# ---------------------------------------------------------------------------------- figures


@pytest.mark.slow
@pytest.mark.parametrize(("ceilings", "band"), CONFIGS)
def test_integrated_beats_controller_only_by_30_percent(results, ceilings, band):
    controller = results(ceilings, band, "controller")
    integrated = results(ceilings, band, "integrated")
    assert controller.status == integrated.status == "optimal"
    assert integrated.objective_final <= 0.7 * controller.objective_final
    # At least as good as the FINDINGS figures, and in their neighbourhood.
    expected = FINDINGS[(ceilings, band)]
    for result, mode in ((controller, "controller"), (integrated, "integrated")):
        assert result.objective_final <= expected[mode] * 1.001
        assert result.objective_final >= expected[mode] * 0.9
    # Same loop, floor and ceilings for both modes.
    for key in ("band", "ceiling_scheme", "loop", "margin_floor"):
        assert (
            controller.to_json()["configuration"][key]
            == (integrated.to_json()["configuration"][key])
        )


@pytest.mark.slow
@pytest.mark.parametrize(("ceilings", "band"), CONFIGS)
@pytest.mark.parametrize("mode", ["controller", "integrated"])
def test_final_design_meets_every_constraint_when_recomputed(results, ceilings, band, mode):
    result = results(ceilings, band, mode)
    assert result.constraints_satisfied and not result.violated
    params, kp, ki = result.params, result.kp, result.ki
    again = evaluate_design(params, kp, ki, PROFILE)
    assert again["iae"] == pytest.approx(result.objective_final, rel=1e-12)
    assert again["stable"] and again["stable_run"]
    margins = loop_margins(params, kp, ki, LoopModel("deployed", 1e-4, 1))
    assert margins.stable
    assert margins.gain_db >= 6.0
    assert margins.phase_deg >= 45.0
    assert closed_loop_poles(params, kp, ki, LoopModel("deployed", 1e-4, 1)).spectral_radius < 1.0
    sens = max_sensitivities(params, band=band).values
    for name, ceiling in sensitivity_ceilings(ceilings, band).items():
        assert sens[name] <= ceiling, name
    values = {**params.as_dict(), "kp": kp, "ki": ki}
    for name in result.config.variables:
        lo, hi = TABLE4_BOUNDS[name]
        assert lo <= values[name] <= hi, name
    # Everything else is the start plant's.
    for name in ("k0", "kc", "kt", "bt", "cs", "sensor_pole", "noise_variance"):
        assert getattr(params, name) == getattr(NOMINAL, name)


@pytest.mark.slow
def test_binding_constraints_match_findings(results):
    relative = results("relative", "hz", "integrated")
    # FINDINGS: PM and the b1/kt/bt ceilings bind; m1 on its lower bound, b2 = 1000.
    assert {"phase margin", "ceiling b1", "ceiling kt", "ceiling bt"} <= set(relative.binding)
    assert relative.params.m1 == pytest.approx(0.1)
    assert relative.params.b2 == pytest.approx(1000.0)
    assert relative.params.k12 == pytest.approx(1.21e5, rel=0.05)
    thesis = results("table5", "thesis", "integrated")
    # FINDINGS: masses and ks on their lower bounds, k12 and b1 where the ceilings bind.
    assert {"phase margin", "ceiling b1", "ceiling kt", "m1 at lower bound"} <= set(thesis.binding)
    assert thesis.params.ks == pytest.approx(70.0)
    assert thesis.params.k12 == pytest.approx(2.8e5, rel=0.05)
    assert thesis.params.b1 == pytest.approx(990.0, rel=0.02)
    controller = results("relative", "hz", "controller")
    assert "phase margin" in controller.binding


@pytest.mark.slow
def test_table5_on_the_true_band_is_infeasible_with_the_least_violating_design():
    result = run("integrated", "table5", "hz", report_samples=0)
    assert result.status == "infeasible"
    assert not result.constraints_satisfied
    # FINDINGS: best joint worst-ratio ~9.3 (the nominal design breaks b1 by 211x).
    assert 1.0 < result.worst_ceiling_ratio <= 9.4
    assert result.ceilings["relaxation"] == pytest.approx(result.worst_ceiling_ratio, rel=1e-2)
    assert "ceiling b1" in result.binding and "ceiling kt" in result.binding
    assert set(result.violated) <= {f"ceiling {n} (hz)" for n in SENSITIVITY_NAMES}
    assert "ceiling b1 (hz)" in result.violated
    # The margin floor still holds on the least-violating design.
    margins = loop_margins(result.params, result.kp, result.ki)
    assert margins.stable and margins.gain_db >= 6.0 and margins.phase_deg >= 45.0
    assert "worst ceiling ratio" in result.message


def test_controller_only_cannot_change_the_ceilings_verdict():
    # The default starts: the gains have two local optima on the phase-margin floor (14 476
    # and 14 692), and which one two starts reach turns on the last bits of the margins.
    result = run("controller", "table5", "hz", report_samples=0)
    assert result.status == "infeasible"
    assert result.worst_ceiling_ratio == pytest.approx(211.4, rel=1e-3)  # b1 on the true band
    assert result.objective_final == pytest.approx(14476.0, rel=2e-3)


# ---------------------------------------------------------------------------------- starts


def test_a_start_at_a_plausible_range_edge_is_differenced_one_sided():
    # b1's search limit is the edge of its plausible range (1e5 N*s/m): the gradient stencil
    # once stepped beyond it and the plant refused the value (ParameterError).
    config = CodesignConfig(starts=1, max_iterations=2, report_samples=0)
    result = optimize_design(NOMINAL.replace(b1=1e5), 5e-8, 1.4e-5, PROFILE, config)
    assert result.initial["parameters"]["b1"] == 1e5
    assert math.isfinite(result.objective_final)


def test_thesis_gains_are_scaled_down_until_the_floor_holds():
    assert not closed_loop_poles(NOMINAL, *THESIS_GAINS, LoopModel("deployed")).stable
    kp, ki, halvings = stabilise_gains(NOMINAL, *THESIS_GAINS)
    assert halvings > 0 and kp == THESIS_GAINS[0] * 0.5**halvings
    margins = loop_margins(NOMINAL, kp, ki)
    assert margins.stable and margins.gain_db >= 6.0 and margins.phase_deg >= 45.0


def test_initial_is_the_given_design_and_start_is_stabilised():
    result = run("controller", starts=1, report_samples=0)
    assert result.initial["parameters"]["kp"] == THESIS_GAINS[0]
    assert result.initial["stable"] is False and result.objective_initial == math.inf
    assert result.improvement is None  # the given design diverges
    assert 0.0 < result.start["gain_scale"] < 1.0
    assert result.improvement_over_start > 0.2


def test_short_chirp_controller_only_reports_the_phase_margin_it_held():
    # A 0.2-s chirp drives ki to its search limit: the PI is nearly pure P and |L| crosses 1 a
    # second time at 0.03 Hz, at positive phase. The report once gave that crossing's wrapped
    # 180 + arg L = -151.9 deg as the PM (and the push check refused the design) while the
    # verification, like the search, took the 45-deg crossover and called the floor held.
    profile = dataclasses.replace(PROFILE, duration_s=0.2)
    config = CodesignConfig(mode="controller", starts=1, report_samples=0)
    result = optimize_design(NOMINAL, *THESIS_GAINS, profile, config)
    assert result.ki == pytest.approx(config.search_box()["ki"][0], rel=1e-9)
    assert "ki at search limit" in result.binding
    assert result.status == "optimal" and result.constraints_satisfied
    assert "phase margin" in result.binding
    reported = result.final["margins"]
    assert len(reported["gain_crossings_hz"]) == 2 and reported["gain_crossings_hz"][0] < 0.1
    checks = {c["constraint"]: c for c in result.checks}
    assert checks["phase margin"]["value"] == reported["phase_deg"]
    assert reported["phase_deg"] == pytest.approx(45.0, abs=0.01)
    assert reported["phase_deg"] >= config.min_pm_deg
    # The optimizer node's push check recomputes the margins at the controller's period/delay.
    pushed = loop_margins(result.params, result.kp, result.ki, LoopModel("deployed", 1e-4, 1))
    assert pushed.stable and pushed.gain_db >= 6.0 and pushed.phase_deg == reported["phase_deg"]


# ---------------------------------------------------------------------------------- surrogate


def test_margin_clearance_is_the_phase_margin_slack_on_the_unit_circle():
    for pm in (30.0, 45.0, 60.0, 100.0, 180.0):
        value = np.exp(1j * math.radians(pm - 180.0))
        assert margin_clearance(np.array([value]))[0] == pytest.approx(
            math.radians(pm - 45.0), abs=1e-12
        )
    # Gain side: at a phase crossing inside the floor the clearance is g - |L|.
    g = 10.0 ** (-6.0 / 20.0)
    assert margin_clearance(np.array([-0.3 + 0j]))[0] == pytest.approx(g - 0.3)
    assert margin_clearance(np.array([-0.7 + 0j]))[0] < 0.0  # GM 3.1 dB
    assert margin_clearance(np.array([-3.0 + 0j]))[0] < margin_clearance(np.array([-1.5]))[0]
    assert margin_clearance(np.array([0.01j, 5.0 + 0j])).min() > 0.0


def test_positive_clearance_implies_the_real_floor_on_a_gain_grid():
    grid = margin_grid(NOMINAL, LoopModel("deployed", 1e-4))
    checked = 0
    for kp in np.geomspace(1e-8, 3e-7, 6):
        for ki in np.geomspace(1e-7, 3e-5, 6):
            clearance = margin_clearance(
                LoopResponse(NOMINAL, kp, ki, LoopModel("deployed"))(grid)
            ).min()
            if clearance > 1e-3:
                margins = loop_margins(NOMINAL, kp, ki)
                assert margins.stable
                assert margins.gain_db >= 6.0 and margins.phase_deg >= 45.0
                checked += 1
    assert checked >= 5


# ---------------------------------------------------------------------------------- API


def test_progress_reports_and_cancellation_return_the_best_design_so_far():
    reports: list[CodesignProgress] = []

    def stop() -> bool:
        return len(reports) >= 6

    config = CodesignConfig(mode="controller", starts=3, report_samples=0)
    result = optimize_design(NOMINAL, *THESIS_GAINS, PROFILE, config, progress=reports.append,
                             should_stop=stop)  # fmt: skip
    assert result.status == "stopped"
    assert math.isfinite(result.objective_final)
    assert result.final["stable"]
    evaluations = [p.evaluations for p in reports]
    assert evaluations == sorted(evaluations) and evaluations[-1] > 0
    assert all(0.0 <= p.fraction <= 1.0 and p.max_violation >= 0.0 for p in reports)
    assert reports[-1].fraction == 1.0
    assert any(p.best_objective is not None for p in reports)


def test_restoring_the_ceilings_ends_once_it_stops_gaining():
    # The third start of the default co-design breaks the b1, kt and bt ceilings by a factor
    # ~1.9 on a plateau of their maxima that no step in the plant variables lowers: the
    # restoring search once ran all its 200 iterations there (2.5 s, a quarter of the run)
    # and ended where it began. It now ends after STALL_ITERATIONS without gain.
    reports: list[CodesignProgress] = []
    config = CodesignConfig(starts=3, max_iterations=2, report_samples=0)
    result = optimize_design(NOMINAL, *THESIS_GAINS, PROFILE, config, progress=reports.append)
    stages = [p.stage for p in reports]
    restoring = stages.count("start 3/3: restoring the ceilings")
    assert 0 < restoring <= 3 * STALL_ITERATIONS
    assert "start 3/3" in stages[len(stages) - stages[::-1].index("start 3/3: restoring the "
                                                                  "ceilings"):]  # fmt: skip
    assert result.status == "optimal"


def test_result_json_has_the_documented_fields():
    result = run("controller", starts=2, report_samples=4)
    doc = json.loads(json.dumps(result.to_json()))
    keys = ("initial", "final", "improvement", "evaluations", "wall_s", "constraints_satisfied",
            "binding", "status", "robustness", "configuration")  # fmt: skip
    assert set(keys) <= set(doc)
    assert doc["configuration"]["band"] == "hz"
    assert doc["configuration"]["ceiling_scheme"] == "relative"
    assert doc["configuration"]["loop"] == {"model": "deployed", "period_s": 1e-4, "delay": 1}
    assert doc["final"]["iae"] == pytest.approx(result.objective_final)
    assert {"margins", "max_sensitivity", "parameters"} <= set(doc["final"])
    assert doc["robustness"]["samples"] == 4
    assert doc["intersample"]["flagged"] is False
    assert doc["evaluations"] > 0 and doc["wall_s"] > 0.0


def test_other_objectives_and_bounds_are_honoured():
    config = CodesignConfig(
        mode="controller", objective="ise", starts=2, report_samples=0,
        bounds={"kp": (1e-9, 3e-8)},
    )  # fmt: skip
    result = optimize_design(NOMINAL, 1e-8, 1e-6, PROFILE, config)
    assert result.objective_final == pytest.approx(result.final["ise"])
    assert 1e-9 <= result.kp <= 3e-8
    assert "kp at upper bound" in result.binding or result.kp < 3e-8


def test_global_search_option():
    result = run("controller", starts=1, global_search=True, global_generations=4,
                 report_samples=0)  # fmt: skip
    assert result.status == "optimal"
    assert result.starts[0]["stage"] == "global + local"
    assert result.objective_final < 15000.0


def test_table5_ceilings_and_relative_ceilings():
    assert sensitivity_ceilings("table5", "hz") == {
        n: TABLE5_CEILINGS[n] for n in SENSITIVITY_NAMES
    }
    relative = sensitivity_ceilings("relative", "hz")
    nominal = max_sensitivities(NOMINAL, band="hz").values
    assert relative["b1"] == nominal["b1"] and relative["k12"] == 2.0 * nominal["k12"]


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"mode": "plant"}, "mode"),
        ({"objective": "iaee"}, "objective"),
        ({"ceilings": "table4"}, "ceilings"),
        ({"band": "rad"}, "band"),
        ({"min_pm_deg": 95.0}, "min_pm_deg"),
        ({"min_gm_db": -1.0}, "min_gm_db"),
        ({"starts": 0}, "starts"),
        ({"period_s": 0.0}, "period_s"),
        ({"bounds": {"k0": (1.0, 2.0)}}, "bounds"),
        ({"bounds": {"m1": (2.0, 1.0)}}, "m1"),
    ],
)
def test_invalid_configuration_is_refused(options, message):
    with pytest.raises(ValueError, match=message):
        CodesignConfig(**options)


def test_robust_search_defaults_to_the_slow_periods():
    assert CodesignConfig().robust_search is False  # 1e-4 s: +-5 % costs <= 2 deg
    assert CodesignConfig(period_s=5e-4).robust_search is True
    assert CodesignConfig(period_s=1e-3, robust=False).robust_search is False
    assert CodesignConfig(loop="continuous", period_s=1e-3).robust_search is False
