"""Robustness over the uncertainty set: the Monte Carlo report and the robust co-design."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sftb_controller.analysis.loops import LoopModel
from sftb_controller.analysis.margins import loop_margins
from sftb_controller.chirp import thesis_chirp
from sftb_optimizer.design.codesign import CodesignConfig, optimize_design
from sftb_optimizer.design.robustness import (
    GROUPS,
    THESIS_UNCERTAINTY,
    TOLERANCES,
    UncertaintySet,
    apply_factors,
    robustness_report,
)
from sftb_sim.plant import PlantParameters

PROFILE = thesis_chirp()
SLOW_LOOP = LoopModel("deployed", 5e-4)
# The controller-only optimum of the deployed loop at 1e-4 s (relative ceilings on hz).
CONTROLLER_1E4 = (PlantParameters(), 4.967e-08, 1.3973e-05)
# The integrated optimum at 1e-4 s (relative ceilings on hz).
INTEGRATED_1E4 = (
    PlantParameters(m1=0.1, m2=0.59165, m3=0.14136, k12=121052.6, ks=493.36, b1=340.375,
                    b2=1000.0),
    6.52407e-08,
    4.7567e-05,
)  # fmt: skip
# A knife-edge design: the non-robust integrated optimum at Ts = 5e-4 s (Table 5 on the thesis
# band; IAE 4378, GM 6.0 dB, PM 45.0 deg), as optimize_design(..., robust=False) found it.
FRAGILE_5E4 = (
    PlantParameters(m1=0.1, m2=2.74205, m3=3.29805, k12=283236.2, ks=70.0, b1=990.420,
                    b2=1378.289),
    4.24964e-08,
    2.80522e-05,
)  # fmt: skip
MASSES_1PCT = UncertaintySet(masses=0.01, springs=0.0, dampers=1.0, sample=1.0)


def test_uncertainty_set_defaults_are_the_thesis_spreads():
    assert (THESIS_UNCERTAINTY.springs, THESIS_UNCERTAINTY.dampers) == (0.05, 20.0)
    assert (THESIS_UNCERTAINTY.sample, THESIS_UNCERTAINTY.masses) == (1000.0, 0.02)
    assert TOLERANCES.uncertain() == (*GROUPS["masses"], *GROUPS["springs"])
    assert set(THESIS_UNCERTAINTY.to_json()["groups"]) == set(GROUPS)


def test_draws_are_seeded_and_within_the_spreads():
    draws = THESIS_UNCERTAINTY.draw(400, seed=3)
    assert draws == THESIS_UNCERTAINTY.draw(400, seed=3)
    assert draws != THESIS_UNCERTAINTY.draw(400, seed=4)
    for name, low, high in (("m2", 0.98, 1.02), ("k12", 0.95, 1.05), ("b1", 1 / 20, 20.0),
                            ("kt", 1e-3, 1e3)):  # fmt: skip
        values = np.array([d[name] for d in draws])
        assert low <= values.min() and values.max() <= high
    # Dampers and sample are log-uniform: about half the draws below the nominal.
    b1 = np.log([d["b1"] for d in draws])
    assert abs(np.mean(b1 < 0.0) - 0.5) < 0.1
    assert np.ptp(b1) > 0.8 * 2 * math.log(20.0)


def test_members_are_nominal_axis_points_and_corners():
    members = TOLERANCES.members(samples=5, seed=0)
    k = len(TOLERANCES.uncertain())
    assert len(members) == 1 + 4 * k + 5 and members[0] == {}
    first = members[1]  # m1 alone at -1 of its spread, then -1/2, +1/2, +1
    assert first["m1"] == pytest.approx(0.98)
    assert all(f == 1.0 for name, f in first.items() if name != "m1")
    assert [m["m1"] for m in members[1:5]] == pytest.approx([0.98, 0.99, 1.01, 1.02])
    corner = members[-1]
    assert set(corner) == set(TOLERANCES.uncertain())
    assert all(math.isclose(abs(f - 1.0), 0.02) for n, f in corner.items() if n.startswith("m"))
    assert UncertaintySet(masses=0, springs=0, dampers=1, sample=1).members(3, 0) == [{}]


@pytest.mark.parametrize(
    "options", [{"masses": 1.0}, {"springs": -0.1}, {"dampers": 0.5}, {"sample": math.inf}]
)
def test_invalid_spreads_are_refused(options):
    with pytest.raises(ValueError):
        UncertaintySet(**options)


def test_report_fields_and_determinism():
    report = robustness_report(*CONTROLLER_1E4, PROFILE, samples=24, seed=1)
    doc = report.to_json()
    assert {"uncertainty", "samples", "seed", "loop", "floor", "nominal", "indices",
            "unstable_fraction", "gm_worst_db", "pm_worst_deg",
            "floor_held_fraction"} <= set(doc)  # fmt: skip
    assert set(doc["indices"]) == {"iae", "ise", "itae", "itse"}
    assert set(doc["indices"]["iae"]) == {"worst", "p50", "p90", "p95"}
    assert doc["nominal"]["iae"] == pytest.approx(14476.0, rel=2e-3)
    assert report == robustness_report(*CONTROLLER_1E4, PROFILE, samples=24, seed=1)
    # b1/20 and kt/1000 destabilise even the controller-only optimum: over the thesis's set
    # some plants are unstable, their IAE is infinite and so is the worst case.
    assert 0.0 < report.unstable_fraction < 1.0
    assert doc["indices"]["iae"]["worst"] is None
    assert doc["indices"]["iae"]["p50"] > 0.0
    assert report.floor_held_fraction <= 1.0 - report.unstable_fraction


def test_at_1e4_s_the_tolerances_cost_little_margin():
    report = robustness_report(*INTEGRATED_1E4, PROFILE, uncertainty=TOLERANCES, samples=24)
    assert report.unstable_fraction == 0.0
    assert report.pm_worst_deg >= 45.0 - 3.0  # FINDINGS: +-5 % costs <= ~2 deg at 1e-4 s
    assert report.nominal["iae"] == pytest.approx(2818.0, rel=2e-3)
    assert report.indices["iae"]["worst"] == pytest.approx(2818.0, rel=0.05)


def test_worst_phase_margin_is_the_crossover_s_not_a_lead_crossing_s():
    # Controller-only optimum for a 0.2-s chirp: ki at its limit, |L| also crosses 1 at
    # 0.03 Hz at arg L = +28 deg (151.9 deg from -1); the 110-Hz crossover's 45 deg is the PM.
    design = (PlantParameters(), 8.378830222916637e-08, 1e-10)
    profile = dataclasses.replace(PROFILE, duration_s=0.2)
    report = robustness_report(*design, profile, uncertainty=TOLERANCES, samples=4)
    assert report.unstable_fraction == 0.0
    margins = [
        loop_margins(apply_factors(design[0], f), *design[1:]) for f in TOLERANCES.draw(4, 0)
    ]
    assert all(len(m.gain_crossings_hz) == 2 for m in margins)
    assert report.pm_worst_deg == min(m.phase_deg for m in margins)
    assert report.pm_worst_deg == pytest.approx(45.0, abs=2.5)  # +-5 %: ~2 deg at 1e-4 s


def test_a_fragile_design_at_5e4_s_loses_margin_under_one_percent_of_mass():
    params, kp, ki = FRAGILE_5E4
    nominal = loop_margins(params, kp, ki, SLOW_LOOP)
    assert nominal.stable and nominal.phase_deg >= 44.9 and nominal.gain_db >= 5.99
    report = robustness_report(params, kp, ki, PROFILE, SLOW_LOOP, uncertainty=MASSES_1PCT,
                               samples=32)  # fmt: skip
    assert report.pm_worst_deg < 44.0
    assert report.floor_held_fraction < 0.5
    worse = robustness_report(params, kp, ki, PROFILE, SLOW_LOOP, uncertainty=TOLERANCES,
                              samples=32)  # fmt: skip
    assert worse.pm_worst_deg < 38.0  # FINDINGS: +-5 % takes such designs to ~20-34 deg


def test_robust_gains_hold_the_floor_over_the_set_where_nominal_ones_do_not():
    params, kp, ki = FRAGILE_5E4
    common = {"mode": "controller", "period_s": 5e-4, "ceilings": "table5", "band": "thesis",
              "starts": 3, "report_samples": 32}  # fmt: skip
    nominal = optimize_design(params, kp, ki, PROFILE, CodesignConfig(robust=False, **common))
    robust = optimize_design(params, kp, ki, PROFILE, CodesignConfig(**common))  # default
    assert robust.config.robust_search and not nominal.config.robust_search
    assert robust.status == nominal.status == "optimal"
    # Verified over every member of the robust set, with loop_margins.
    checks = {c["constraint"]: c for c in robust.checks}
    held = [c for name, c in checks.items() if "over the robust set" in name]
    assert len(held) == 3 and all(c["satisfied"] for c in held)
    for factors in TOLERANCES.members(8, 0)[::5]:
        margins = loop_margins(apply_factors(robust.params, factors), robust.kp, robust.ki,
                               SLOW_LOOP)  # fmt: skip
        assert margins.stable and margins.gain_db >= 6.0 and margins.phase_deg >= 45.0
    # Monte Carlo over the tolerances: the robust design keeps (almost all of) its margin.
    assert robust.tolerance_robustness["pm_worst_deg"] >= 44.0
    assert nominal.tolerance_robustness["pm_worst_deg"] < 40.0
    assert robust.tolerance_robustness["floor_held_fraction"] >= 0.9
    assert robust.objective_final > nominal.objective_final  # robustness has a price


@pytest.mark.slow
def test_integrated_co_design_at_5e4_s_is_robust_by_default():
    config = CodesignConfig(mode="integrated", period_s=5e-4, ceilings="table5", band="thesis",
                            starts=4, report_samples=32)  # fmt: skip
    result = optimize_design(PlantParameters(), 1.4e-6, 3.3e-5, PROFILE, config)
    assert result.config.robust_search
    assert result.status == "optimal" and result.constraints_satisfied
    assert any("robust round" in s.get("stage", "") for s in result.starts)
    assert result.tolerance_robustness["pm_worst_deg"] >= 44.0
    assert result.tolerance_robustness["unstable_fraction"] == 0.0
