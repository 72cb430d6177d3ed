"""``sftb-codesign optimize`` and ``sftb-optimize`` take their co-design options from one
function (:func:`sftb_optimizer.cli.codesign_cli.add_codesign_options`): both accept and refuse
the same values, but for what an ``sftb_msgs/Optimize`` goal cannot carry."""

from __future__ import annotations

import contextlib

import pytest

from sftb_controller.analysis.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG
from sftb_optimizer.cli import codesign_cli, optimize_cli
from sftb_optimizer.design.codesign import CodesignConfig
from sftb_optimizer.trials.checks import floors_at_least
from sftb_sim.contracts import DEFAULT_DELAY, DEFAULT_PERIOD_S


def offline_accepts(argv: list[str]) -> bool:
    """Whether ``sftb-codesign optimize`` makes a valid configuration of ``argv``."""
    try:
        args = codesign_cli.build_parser().parse_args(["optimize", *argv])
        codesign_cli._optimize_config(args, codesign_cli._read_start_options(args))
    except (codesign_cli.UsageError, ValueError):
        return False
    return True


class _StoppedAtRosError(Exception):
    """``sftb-optimize`` got as far as its ROS node: the client took the command line."""


def live_accepts(argv: list[str], monkeypatch: pytest.MonkeyPatch) -> bool:
    """Whether ``sftb-optimize`` sends ``argv`` (its checks up to its ROS node) and the
    optimizer configures the goal (floors raised to the controller's, as it does)."""

    @contextlib.contextmanager
    def no_ros(prog: str):
        raise _StoppedAtRosError
        yield

    monkeypatch.setattr(optimize_cli, "client_node", no_ros)
    try:
        optimize_cli.main(argv)
    except SystemExit:
        return False
    except _StoppedAtRosError:
        pass
    goal = optimize_cli.build_parser().parse_args(argv)  # the goal's fields, as main sends them
    gm, pm, _ = floors_at_least(goal.min_gm, goal.min_pm, MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG)
    try:
        CodesignConfig.from_goal(
            goal, period_s=DEFAULT_PERIOD_S, delay=DEFAULT_DELAY, min_gm_db=gm, min_pm_deg=pm
        )
    except ValueError:
        return False
    return True


@pytest.mark.parametrize(
    ("argv", "accepted"),
    [
        (["--mode", "controller"], True),
        (["--mode", "plant"], False),
        (["--objective", "itse"], True),
        (["--objective", "iae2"], False),
        (["--ceilings", "table5"], True),
        (["--ceilings", "table4"], False),
        (["--band", "thesis"], True),
        (["--band", "khz"], False),
        (["--starts", "3"], True),
        (["--starts", "0"], False),
        (["--starts", "2.5"], False),
        (["--global"], True),
        (["--robust"], True),
        (["--min-gm", "12.5"], True),
        (["--min-gm", "3"], True),  # the goal's floor is raised to the controller's
        (["--min-gm", "40"], False),
        (["--min-gm", "-3"], False),
        (["--min-gm", "nan"], False),
        (["--min-gm", "inf"], False),
        (["--min-gm", "six"], False),
        (["--min-pm", "60"], True),
        (["--min-pm", "95"], False),
        (["--min-pm", "-1"], False),
        (["--min-pm", "-inf"], False),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) else str(v),
)
def test_both_clis_accept_and_refuse_the_same_values(argv, accepted, monkeypatch):
    assert offline_accepts(argv) is accepted
    assert live_accepts(argv, monkeypatch) is accepted


@pytest.mark.parametrize(
    "argv",
    [
        ["--min-gm", "0"],  # a goal's floor 0 means "not given"
        ["--min-pm", "0"],
        ["--no-robust"],  # a goal's robust False is the optimizer's choice, not "off"
        ["--starts", "300"],  # a goal's starts are capped (MAX_STARTS)
    ],
    ids=" ".join,
)
def test_only_the_offline_run_takes_what_a_goal_cannot_carry(argv, monkeypatch):
    assert offline_accepts(argv)
    assert not live_accepts(argv, monkeypatch)
