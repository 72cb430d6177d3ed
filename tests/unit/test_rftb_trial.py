"""The RFTB's pure pieces the live trial relies on: the chain's stability check against the
SFTB's, the trial's message round trip, the figure's refusal of no channel."""

from __future__ import annotations

import pytest

from sftb_controller.analysis.loops import LoopModel, closed_loop_poles
from sftb_optimizer.cli.up import RFTB_GAINS, RFTB_PERIOD_S
from sftb_optimizer.design.disturbance import DisturbanceTrial
from sftb_sim.chain import (
    DescriptionError,
    PeriodicDisturbance,
    StepDisturbance,
    load_description,
)
from sftb_sim.plant import PlantParameters

PERIOD_S = RFTB_PERIOD_S  # the RFTB's loop is slow ("tenths of a second")
KP, KI = RFTB_GAINS  # the description's nominal gains, stable at this period
TRIAL = DisturbanceTrial(
    reference_pa=5e4,
    duration_s=2.0,
    signals={
        "sample_entry": StepDisturbance(time_s=0.5, height=2e-4),
        "roller_runout": PeriodicDisturbance(rpm=60.0, amplitude=1e-5),
    },
    noise_seed=9,
)


def test_chain_stability_check_matches_the_sftb_one_and_judges_the_rftb():
    sftb = load_description("sftb").model()
    for kp, ki in ((1e-7, 1e-6), (1.4e-6, 3.3e-5)):
        chain = closed_loop_poles(sftb, kp, ki, LoopModel("deployed", 1e-4, 1))
        plant = closed_loop_poles(PlantParameters(), kp, ki, LoopModel("deployed", 1e-4, 1))
        assert chain.stable == plant.stable
        assert chain.spectral_radius == pytest.approx(plant.spectral_radius, rel=1e-12)
    rftb = load_description("rftb").model()
    assert closed_loop_poles(rftb, KP, KI, LoopModel("deployed", PERIOD_S, 1)).stable
    assert not closed_loop_poles(rftb, 1e-4, 1e-3, LoopModel("deployed", PERIOD_S, 1)).stable


def test_trial_round_trips_through_its_message_and_zero_duration_means_nominal():
    from sftb_msgs.msg import DisturbanceProfile, DisturbanceSignal

    rftb = load_description("rftb")
    msg = TRIAL.fill_msg(DisturbanceProfile(), DisturbanceSignal)
    assert DisturbanceTrial.from_msg(msg, rftb) == TRIAL
    nominal = DisturbanceTrial.from_msg(DisturbanceProfile(noise_seed=3), rftb)
    assert nominal == DisturbanceTrial.nominal(rftb, noise_seed=3)
    msg.signals.append(msg.signals[0])
    with pytest.raises(DescriptionError, match="given twice"):
        DisturbanceTrial.from_msg(msg, rftb)
    msg.signals = [DisturbanceSignal(name="sample_entry", kind="ramp")]
    with pytest.raises(DescriptionError, match="kind must be one of"):
        DisturbanceTrial.from_msg(msg, rftb)


def test_disturbance_figure_needs_a_channel(tmp_path):
    from sftb_optimizer.views.plots import PlotError, disturbance_figure

    with pytest.raises(PlotError, match="no channel"):
        disturbance_figure(tmp_path / "x.png", [0.0, 1.0], {}, 1.0, {}, 0.5, "empty")
