"""Pure decisions of the optimizer node: the verification tolerance, live vs predicted, the
gain push, and the checks of a trial's recording (no ROS processes)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from sftb_optimizer.design.codesign import CodesignConfig
from sftb_optimizer.trials.checks import loop_topics, recording_mismatch, trial_episode
from sftb_optimizer.trials.live_trial import EpisodeStates
from sftb_optimizer.trials.push import (
    RIG_IAE_NOISE_FACTOR,
    RIG_TOLERANCE,
    TWIN_TOLERANCE,
    live_comparison,
    push_reasons,
    pushed_note,
    relative_tolerance,
    verification_refusal,
    verification_tolerance,
)
from sftb_sim.plant import PlantParameters

GAINS = (7e-8, 7e-7)  # GM 18.7 dB, PM 53 deg at 1e-4 s and one sample of delay


def design(mode: str = "controller", satisfied: bool = True, **config) -> SimpleNamespace:
    """A co-design result as push_reasons reads it."""
    return SimpleNamespace(
        params=PlantParameters(),
        kp=GAINS[0],
        ki=GAINS[1],
        constraints_satisfied=satisfied,
        config=CodesignConfig(mode=mode, **config),
    )


def test_the_relative_tolerance_is_the_users_or_the_sources_default():
    assert relative_tolerance("twin") == TWIN_TOLERANCE
    assert relative_tolerance("rig") == RIG_TOLERANCE
    assert relative_tolerance("rig", 0.25) == 0.25


def test_the_verification_tolerance_on_a_rig_with_a_model_is_the_noise_bound_for_the_iae():
    bound = RIG_IAE_NOISE_FACTOR * math.sqrt(2.0 * 4.0) * 2.0
    kwargs = {"source": "rig", "model_noise_variance": 4.0}
    assert verification_tolerance("iae", 100.0, 2.0, **kwargs) == pytest.approx(bound)
    # another index, a user's tolerance or no model file: relative to the prediction
    assert verification_tolerance("ise", 100.0, 2.0, **kwargs) == pytest.approx(10.0)
    assert verification_tolerance("iae", 100.0, 2.0, tolerance=0.5, **kwargs) == 50.0
    assert verification_tolerance("iae", -100.0, 2.0, source="rig") == pytest.approx(10.0)
    assert verification_tolerance("iae", 100.0, 2.0, source="twin") == pytest.approx(1e-4)


def test_integrated_designs_are_not_run_on_a_rig():
    assert verification_refusal("integrated", "rig").startswith(
        "integrated gains belong to the redesigned machine: not run on this rig"
    )
    assert verification_refusal("integrated", "twin") == ""
    assert verification_refusal("controller", "rig") == ""


def test_live_comparison_says_within_or_outside_the_tolerance():
    assert live_comparison("iae", None, 10.0, 1.0) == (False, "")
    assert live_comparison("iae", 10.5, 10.0, 1.0) == (
        True,
        "live iae 10.5 vs predicted 10 (within the tolerance 1)",
    )
    matches, note = live_comparison("iae", 12.0, 10.0, 1.0, "3 command(s) acted late")
    assert not matches
    assert note == (
        "live iae 12 vs predicted 10 (outside the tolerance 1; 3 command(s) acted late, which "
        "the prediction does not have)"
    )


def test_a_verified_design_within_its_margins_is_pushed():
    assert push_reasons(design(), 1e-4, 1, True, "twin") == []


def test_the_margins_are_checked_at_the_controllers_own_period():
    reasons = push_reasons(design(), 1e-3, 1, True, "twin")
    assert len(reasons) == 1
    assert reasons[0].startswith("margins at the controller's period 0.001 s and delay 1: GM ")
    assert reasons[0].endswith("deg below the floor 6 dB / 45 deg")


def test_every_reason_against_a_push_is_named():
    reasons = push_reasons(design("integrated", satisfied=False), 1e-4, 1, False, "rig")
    assert reasons == [
        "the live trial does not match the prediction",
        "the design does not meet every constraint",
        "integrated gains belong to the redesigned machine, not this rig",
    ]


def test_the_push_note_says_where_the_gains_went():
    assert pushed_note(7e-8, 7e-7, "/sftb/controller", "controller") == (
        "pushed kp=7e-08 ki=7e-07 to /sftb/controller"
    )
    assert pushed_note(7e-8, 7e-7, "/sftb/controller", "integrated").endswith(
        " (the twin now models the recommended design)"
    )


def test_loop_topics_are_each_channels_and_the_clock():
    assert loop_topics("/sftb", [""]) == [
        "/clock", "/sftb/load_cell", "/sftb/command", "/sftb/controller_state",
    ]  # fmt: skip
    assert loop_topics("/rftb/", ["a", "b"])[1:4:2] == [
        "/rftb/a/load_cell",
        "/rftb/a/controller_state",
    ]


def test_the_trials_episode_is_the_one_that_starts_last():
    a, b = "load_cell#1", "load_cell#2"
    received = [
        (0, a, 5.0), (1, a, 4.0),  # an earlier episode
        (0, a, math.nan),  # the watchdog's routine answer to its held sample 0
        (0, b, 3.0), (0, b, 9.0), (1, b, 2.0), (1, b, 7.0), (2, b, 1.0),  # the trial, resent
        (2, b, math.nan),  # the watchdog's answer after the trial's last sample
    ]  # fmt: skip
    assert trial_episode(received) == {0: 3.0, 1: 2.0, 2: 1.0}
    assert trial_episode([(1, a, 1.0)]) == {}  # no start: no episode
    # The same episode from sample 0 again after later samples (a restarted twin): over.
    assert trial_episode([(0, a, 1.0), (1, a, 2.0), (0, a, 3.0)]) == {0: 3.0}


def test_a_routine_watchdog_answer_before_the_trial_is_not_its_sample_0():
    """Seen in the demo: the controller's watchdog answered the held twin's start-up sample 0
    (episode 1) just after the trial's reset; the trial (episode 2) must not take it."""
    episode = EpisodeStates()
    episode.add(0, "load_cell#1", "safe answer of episode 1")
    for k in range(3):
        episode.add(k, "load_cell#2", f"trial sample {k}")
    episode.add(1, "load_cell#1", "late state of episode 1")
    assert episode.frame_id == "load_cell#2"
    assert episode.states == {0: "trial sample 0", 1: "trial sample 1", 2: "trial sample 2"}


def test_a_recording_without_every_sample_is_named():
    stamps, errors = np.array([0, 100, 200]), np.array([1.0, 2.0, 3.0])
    assert recording_mismatch(stamps, errors, {0: 1.0, 100: 2.0, 200: 3.0}, "/t") == ""
    assert recording_mismatch(stamps, errors, {0: 1.0, 100: 2.5}, "/sftb/controller_state") == (
        "the recording lacks 1 and differs in 1 of 3 controller states on /sftb/controller_state"
    )
