"""Message conversions of the co-design's pure types: an Optimize goal to a CodesignConfig,
a CodesignResult into an OptimizationResult (sftb_msgs built directly, no ROS processes)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from sftb_msgs.action import Optimize
from sftb_msgs.msg import OptimizationResult
from sftb_optimizer.design.codesign import CodesignConfig, CodesignResult
from sftb_sim.plant import PlantParameters

LOOP = {"period_s": 5e-4, "delay": 2, "min_gm_db": 8.0, "min_pm_deg": 50.0}


def goal(**fields) -> Optimize.Goal:
    return Optimize.Goal(mode="controller", **fields)


def test_an_empty_goal_takes_the_dataclass_defaults():
    config = CodesignConfig.from_goal(goal(), **LOOP)
    defaults = CodesignConfig(mode="controller", loop="deployed", **LOOP)
    assert config == defaults
    assert (config.objective, config.ceilings, config.band, config.starts) == (
        "iae", "relative", "hz", 8,
    )  # fmt: skip
    assert config.robust is None and config.robust_search  # 5e-4 s: robust by default
    assert not config.global_search


def test_a_goals_choices_are_taken():
    config = CodesignConfig.from_goal(
        Optimize.Goal(mode="integrated", objective="itae", ceilings="table5", band="thesis",
                      starts=3, global_search=True, robust=True),
        **LOOP,
    )  # fmt: skip
    assert (config.mode, config.objective, config.ceilings, config.band) == (
        "integrated", "itae", "table5", "thesis",
    )  # fmt: skip
    assert (config.starts, config.global_search, config.robust) == (3, True, True)
    assert (config.period_s, config.delay, config.min_gm_db, config.min_pm_deg) == (
        5e-4, 2, 8.0, 50.0,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("fields", "message"),
    [({"mode": ""}, "mode: must be one of"), ({"mode": "controller", "band": "x"}, "band:")],
)
def test_a_goal_with_an_unknown_choice_is_refused(fields, message):
    with pytest.raises(ValueError, match=message):
        CodesignConfig.from_goal(Optimize.Goal(**fields), **LOOP)


def result(status: str, **changes) -> CodesignResult:
    plant = PlantParameters().replace(m1=2.0)
    final = {
        "max_sensitivity": {"hz": {"ks": 0.5, "b1": 1e-3}, "thesis": {"ks": 9.0, "b1": 9.0}},
        "margins": {"gain_db": 12.5, "phase_deg": None},
    }
    fields = dict(
        status=status, params=plant, kp=7e-8, ki=7e-7, initial={}, final=final,
        objective_initial=2000.0, objective_final=1500.0, improvement=0.25,
        improvement_over_start=0.1, start={}, evaluations=321, margin_evaluations=99,
        wall_s=4.5, constraints_satisfied=True, binding=("ceiling ks", "phase margin"),
        violated=(), checks=[], ceilings={}, worst_ceiling_ratio=0.9, robustness=None,
        tolerance_robustness=None, intersample=None, starts=[],
        config=CodesignConfig(mode="integrated"), message="every constraint verified",
    )  # fmt: skip
    return CodesignResult(**{**fields, **changes})


def test_a_result_fills_the_design_fields_of_its_message():
    msg = result("optimal").fill_msg(OptimizationResult())
    assert msg.status == OptimizationResult.STATUS_CONVERGED
    assert (msg.final_gains.kp, msg.final_gains.ki) == (7e-8, 7e-7)
    assert (msg.final_gains.source, msg.final_gains.reason) == (
        "optimizer", "every constraint verified",
    )  # fmt: skip
    assert PlantParameters.from_msg(msg.final_parameters) == PlantParameters().replace(m1=2.0)
    assert (msg.initial_iae, msg.final_iae, msg.improvement) == (2000.0, 1500.0, 0.25)
    assert list(msg.sensitivity_names) == ["ks", "b1"]
    assert list(msg.sensitivity_values) == [0.5, 1e-3]
    assert (msg.gain_margin_db, msg.phase_margin_deg) == (12.5, math.inf)
    assert msg.constraints_satisfied and list(msg.binding) == ["ceiling ks", "phase margin"]
    assert (msg.evaluations, msg.wall_time_s) == (321, 4.5)
    # the start, the loop and the verification are the caller's
    assert msg.mode == "" and msg.mcap_path == "" and not msg.pushed


@pytest.mark.parametrize(
    ("status", "expected"),
    [
        ("optimal", OptimizationResult.STATUS_CONVERGED),
        ("infeasible", OptimizationResult.STATUS_INFEASIBLE),
        ("stopped", OptimizationResult.STATUS_CANCELED),
        ("failed", OptimizationResult.STATUS_FAILED),
    ],
)
def test_a_results_status_maps_onto_the_messages(status, expected):
    assert result(status).fill_msg(OptimizationResult()).status == expected


def test_an_unknown_improvement_is_nan_and_the_band_is_the_configurations():
    config = dataclasses.replace(CodesignConfig(mode="integrated"), band="thesis")
    msg = result("failed", improvement=None, config=config).fill_msg(OptimizationResult())
    assert math.isnan(msg.improvement)
    assert list(msg.sensitivity_values) == [9.0, 9.0]
