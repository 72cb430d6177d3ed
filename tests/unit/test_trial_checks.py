"""Pure trial decisions: the verdict on a trial's samples, trial names, bounds, publishers."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from sftb_controller.analysis.loops import LoopModel
from sftb_controller.analysis.margins import loop_margins
from sftb_controller.chirp import thesis_chirp
from sftb_optimizer.design.simulate import simulate_trial
from sftb_optimizer.trials.checks import (
    MAX_STARTS,
    MAX_TRIAL_DURATION_S,
    MAX_TRIAL_ID_CHARS,
    TrialRequestError,
    check_duration,
    check_new_trial_id,
    check_starts,
    floors_at_least,
    rig_sample_problem,
    start_violations,
    trial_verdict,
    validate_trial_id,
)
from sftb_sim.plant import PlantParameters
from sftb_sim.rosutil import process_start_ticks, publisher_problem, publisher_processes

THESIS_GAINS = (1.4e-6, 3.3e-5)
SAFE_GAINS = (5e-8, 5e-7)  # GM 21.7 dB, PM 83 deg on the deployed loop


def _deployed(kp: float, ki: float):
    return simulate_trial(
        PlantParameters(), kp, ki, thesis_chirp(), loop=LoopModel("deployed", 1e-4, 1),
        divergence_limit_pa=1e300,
    )  # fmt: skip


def test_the_thesis_gains_on_the_deployed_loop_are_unstable_not_ok():
    # Oracle: the closed loop's poles (loop_margins) say unstable; the samples come from the
    # offline simulation of the deployed loop, saturated where the command was clipped.
    assert not loop_margins(PlantParameters(), *THESIS_GAINS, LoopModel("deployed", 1e-4, 1)).stable
    run = _deployed(*THESIS_GAINS)
    saturated = np.abs(run.u_v) >= 10.0 * (1 - 1e-12)
    assert saturated.sum() == run.saturated_samples
    verdict = trial_verdict(thesis_chirp(), run.e_pa, saturated)
    assert verdict.status == "unstable"
    assert verdict.diverged and verdict.saturated_fraction > 0.5
    assert "diverged" in verdict.reason and "saturated on" in verdict.reason


def test_a_stable_loop_is_ok():
    assert loop_margins(PlantParameters(), *SAFE_GAINS, LoopModel("deployed", 1e-4, 1)).stable
    run = _deployed(*SAFE_GAINS)
    verdict = trial_verdict(thesis_chirp(), run.e_pa, np.abs(run.u_v) >= 10.0)
    assert (verdict.status, verdict.reason, verdict.diverged) == ("ok", "", False)
    assert verdict.saturated_fraction == 0.0


def test_persistent_saturation_alone_is_unstable_and_brief_saturation_is_not():
    e = np.full(1000, 10.0)
    brief = np.zeros(1000, bool)
    brief[:50] = True  # 5 %: the limit itself
    assert trial_verdict(thesis_chirp(), e, brief).status == "ok"
    brief[50] = True
    verdict = trial_verdict(thesis_chirp(), e, brief)
    assert verdict.status == "unstable" and not verdict.diverged
    assert verdict.saturated_fraction == pytest.approx(0.051)


def test_non_finite_errors_fail_with_the_count():
    e = np.ones(10)
    e[3:5] = np.nan
    verdict = trial_verdict(thesis_chirp(), e, np.zeros(10, bool), faults=2)
    assert verdict.status == "failed"
    assert verdict.reason == "2 of 10 samples have a non-finite error (2 answered with a fault)"


@pytest.mark.parametrize(
    "bad", ["no/such/dir/x", "/abs/path", "..", "a..b", "", ".hidden", "x" * 101, "a b", "é"]
)
def test_unsafe_trial_ids_are_refused_naming_the_field(bad):
    with pytest.raises(TrialRequestError, match=r"^trial_id: "):
        validate_trial_id(bad)


def test_safe_trial_ids_pass_and_taken_ones_are_refused(tmp_path):
    assert validate_trial_id("x" * MAX_TRIAL_ID_CHARS) == "x" * MAX_TRIAL_ID_CHARS
    assert check_new_trial_id(tmp_path, "run-1.a_b") == "run-1.a_b"
    (tmp_path / "run-1.png").write_bytes(b"")
    with pytest.raises(TrialRequestError, match=r"taken.*never overwritten"):
        check_new_trial_id(tmp_path, "run-1")


def test_bounds_are_stated_and_enforced():
    assert check_duration(MAX_TRIAL_DURATION_S) == MAX_TRIAL_DURATION_S
    for bad in (1e6, float("inf"), float("nan")):
        with pytest.raises(TrialRequestError, match=r"^duration: at most 60 s"):
            check_duration(bad)
    assert check_starts(0) == 0 and check_starts(MAX_STARTS) == MAX_STARTS
    for bad in (MAX_STARTS + 1, 4294967295, -1):
        with pytest.raises(TrialRequestError, match=rf"^starts: must be 1 to {MAX_STARTS}"):
            check_starts(bad)


def test_a_goal_never_lowers_the_controllers_floor():
    gm, pm, notes = floors_at_least(1e-6, 1e-6, 6.0, 45.0)
    assert (gm, pm) == (6.0, 45.0) and len(notes) == 2
    assert floors_at_least(0.0, 0.0, 6.0, 45.0) == (6.0, 45.0, [])
    assert floors_at_least(8.0, 60.0, 6.0, 45.0) == (8.0, 60.0, [])


def test_second_and_foreign_publishers_are_named():
    expected = {"/sftb/command": "/sftb/controller", "/sftb/load_cell": "/sftb/twin"}
    one = {"/sftb/command": ["/sftb/controller"], "/sftb/load_cell": ["/sftb/twin"]}
    assert publisher_problem(one, expected) == ""
    two = {"/sftb/command": ["/rogue/node", "/sftb/controller"], "/sftb/load_cell": ["/sftb/twin"]}
    assert publisher_problem(two, expected).startswith(
        "second publisher on /sftb/command: /rogue/node (besides /sftb/controller)"
    )
    # The expected node listed twice: its killed predecessor (a live namesake refuses to
    # start), not a second loop; an unexpected name listed twice is.
    restarted = {"/sftb/command": ["/sftb/controller"], "/sftb/load_cell": ["/sftb/twin"] * 2}
    assert publisher_problem(restarted, expected) == ""
    twins = {"/sftb/command": ["/sftb/controller"], "/sftb/load_cell": ["/x/twin"] * 2}
    assert "second publisher on /sftb/load_cell: /x/twin (besides /x/twin)" in (
        publisher_problem(twins, expected)
    )
    rogue = {"/sftb/command": ["/rogue/node"], "/sftb/load_cell": ["/sftb/twin"]}
    assert publisher_problem(rogue, expected) == (
        "foreign publisher on /sftb/command: /rogue/node (expected /sftb/controller)"
    )
    assert publisher_problem(rogue, expected, strict=False) == ""


def test_a_start_that_violates_a_constraint_is_explained_with_the_amount():
    from sftb_optimizer.design.evaluate import evaluate_design

    initial = evaluate_design(
        PlantParameters(), 1e-6, 1e-5, thesis_chirp(), LoopModel("deployed", 1e-4, 1)
    )
    gm = initial["margins"]["gain_db"]
    assert gm is not None and gm < 0  # the --help example of old (GM -4.4 dB)
    found = start_violations(initial, 6.0, 45.0, {}, "hz")
    assert any(f"by {6.0 - gm:.3g} dB" in v for v in found)
    good = evaluate_design(
        PlantParameters(), *SAFE_GAINS, thesis_chirp(), LoopModel("deployed", 1e-4, 1)
    )
    assert start_violations(good, 6.0, 45.0, {}, "hz") == []


@pytest.mark.parametrize(
    ("main", "args", "rule"),
    [
        ("optimize", ["--starts", "99999999999"], "--starts: must be 1 to 256"),
        ("optimize", ["--duration", "1e6"], "--duration: at most 60 s"),
        ("trial", ["--duration", "1e6"], "--duration: at most 60 s"),
        ("trial", ["--trial-id", "no/such/dir/x"], "trial_id: letters, digits"),
        ("trial", ["--trial-id", "x" * 300], "trial_id: at most 100 characters"),
    ],
)
def test_the_clis_refuse_out_of_bounds_requests_before_any_ros(main, args, rule, capsys):
    from sftb_optimizer.cli import optimize_cli, trial_cli

    entry = {"optimize": optimize_cli.main, "trial": trial_cli.main}[main]
    with pytest.raises(SystemExit) as exited:
        entry(args)
    assert exited.value.code == 2 and rule in capsys.readouterr().err


def test_a_rig_trial_with_missing_samples_has_no_figure():
    """A 1-s rig trial at 2e-3 s (501 samples on the rig's sample clock): whole, with a few
    lost samples, with a long stall, and with most samples missing (the case seen: 200 of
    501 states reported ok)."""
    period_s = 2e-3
    grid = np.arange(501, dtype=np.int64) * 2_000_000 + 10**18
    assert rig_sample_problem(grid, period_s) == ""
    assert rig_sample_problem(np.delete(grid, [10, 20, 30]), period_s) == ""  # 3 lost
    stall = np.delete(grid, np.arange(100, 120))  # 20 in a row: a gap over 10 samples
    assert rig_sample_problem(stall, period_s).startswith(
        "the rig trial has a gap of 20 samples after 0.198 s (at most 10)"
    )
    sparse = grid[::5]  # every fifth sample (101 of 501): 4-sample gaps
    problem = rig_sample_problem(sparse, period_s)
    assert problem.startswith("the rig trial lacks 400 of 501 samples (79.8%; at most 5%)")
    # Arrival stamps (a transport without a sample counter): bursts of late and early ones.
    jittered = grid + np.random.default_rng(0).integers(-1_400_000, 1_400_000, grid.size)
    jittered[0], jittered[-1] = grid[0], grid[-1]
    assert rig_sample_problem(np.sort(jittered), period_s) == ""


def test_the_optimizers_own_trial_bound_follows_the_trial_length():
    """It was 120 s whatever the trial: a 60-s trial at 1e-4 s is 600 001 lockstep samples,
    200 s even at the 3 000 samples/s of a quiet day (README "Lockstep speed") and 780 s at
    the 770 samples/s measured under load (10-s trial in 130 s, 2026-12-18)."""
    from sftb_optimizer.trials.checks import trial_timeout_s

    long_s = trial_timeout_s(60.0, 1e-4)
    assert long_s >= 600_001 / 770.0  # the slowest rate seen still finishes
    # A 1-s trial at the 250 samples/s of a slow day with an observer (2026-12-24) too.
    assert trial_timeout_s(1.0, 1e-4) >= 10_001 / 250.0 + 30.0
    assert trial_timeout_s(1.0, 1e-4) < long_s / 20  # and a short trial is not waited on
    assert trial_timeout_s(60.0, 1e-3) < long_s / 5  # 60 001 samples
    assert trial_timeout_s(60.0, 1e-4, "rig") < 120.0  # a rig trial runs on the wall clock
    assert trial_timeout_s(60.0, 1e-4, "rig") >= 60.0


def test_sftb_trial_states_a_long_trials_wall_time_and_refuses_a_shorter_timeout():
    from sftb_optimizer.cli.trial_cli import wall_time_plan

    assert wall_time_plan(1.0, 1e-4, "twin", 300.0) == ""  # 10 001 samples: about 5 s
    said = wall_time_plan(30.0, 1e-4, "twin", 300.0)  # 300 001 samples at 2 000/s: 150 s
    assert said == (
        "a 30-s trial is 300001 lockstep samples at Ts = 0.0001 s: about 150 s at 2000 "
        "samples/s (expected) (--timeout 300 s)"
    )
    refused = wall_time_plan(60.0, 1e-4, "twin", 299.6)
    assert refused.startswith("refused: a 60-s trial is 600001 lockstep samples")
    assert "longer than --timeout 300 s: give --timeout 320 or more" in refused
    # The rate the optimizer measured on its latest trial replaces the stated one; slower
    # (a loaded machine), it warns, as the load may pass; it refuses only a trial that fits
    # at neither rate.
    slow = wall_time_plan(20.0, 1e-4, "twin", 200.0, measured=770.0)  # 260 s
    assert slow == (
        "warning: a 20-s trial is 200001 lockstep samples at Ts = 0.0001 s: about 260 s at "
        "770 samples/s (measured on the latest trial), longer than --timeout 200 s: it may "
        "end aborted; give --timeout 280 or more"
    )
    fast = wall_time_plan(60.0, 1e-4, "twin", 299.6, measured=4000.0)  # 150 s: it fits
    assert fast == (
        "a 60-s trial is 600001 lockstep samples at Ts = 0.0001 s: about 150 s at 4000 "
        "samples/s (measured on the latest trial) (--timeout 300 s)"
    )
    assert wall_time_plan(60.0, 1e-4, "rig", 100.0) == (
        "a 60-s trial is on the rig's wall clock: about 60 s (--timeout 100 s)"
    )


def fastdds_gid(host: int, pid: int, entity: int = 0x1303) -> bytes:
    """An endpoint GUID as Fast DDS 2.x lays it out (``GuidUtils``): vendor 01.0f, host id,
    the pid's low 16 bits little-endian, two random bytes, the participant id, the entity."""
    return (bytes((0x01, 0x0F)) + host.to_bytes(2, "little") + (pid & 0xFFFF).to_bytes(2, "little")
            + b"\x5a\xa5" + (1).to_bytes(4, "little") + entity.to_bytes(4, "big"))  # fmt: skip


def test_publisher_processes_name_the_other_processes_on_this_host():
    def info(name: str, gid: bytes, ns: str = "/sftb"):
        return SimpleNamespace(node_name=name, node_namespace=ns, endpoint_gid=list(gid))

    me = os.getpid()
    infos = [
        info("twin", fastdds_gid(0x78FD, me)),  # this process's own publisher
        info("twin", fastdds_gid(0x78FD, 4242)),  # a namesake in another process
        info("silent", fastdds_gid(0x78FD, 0x12345)),  # only the low 16 bits travel
        info("remote", fastdds_gid(0x0001, 4242)),  # another host
        info("other_vendor", bytes((0x01, 0x10)) + fastdds_gid(0x78FD, 7)[2:]),
        info("_NODE_NAME_UNKNOWN_", fastdds_gid(0x78FD, 99), "_NODE_NAMESPACE_UNKNOWN_"),
    ]
    node = SimpleNamespace(
        get_publishers_info_by_topic=lambda topic: infos, resolve_topic_name=lambda t: t
    )
    assert publisher_processes(node, "/sftb/load_cell") == {
        "/sftb/twin": {4242},
        "/sftb/silent": {0x2345},
        "/sftb/remote": {None},
        "/sftb/other_vendor": {None},
    }


def test_a_process_has_a_start_until_killed_a_zombie_counts_as_gone(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    only_child = tmp_path / "proc"  # /proc with the child alone: no other process's low bits
    only_child.mkdir()
    (only_child / str(child.pid)).symlink_to(f"/proc/{child.pid}")
    try:
        mine = process_start_ticks(os.getpid() & 0xFFFF)
        started = process_start_ticks(child.pid & 0xFFFF, only_child)
        assert mine is not None and started is not None and started >= mine  # started later
        os.kill(child.pid, signal.SIGKILL)
        os.waitid(os.P_PID, child.pid, os.WEXITED | os.WNOWAIT)  # dead, not reaped: a zombie
        assert process_start_ticks(child.pid & 0xFFFF, only_child) is None
    finally:
        child.kill()
        child.wait()
    assert process_start_ticks(child.pid & 0xFFFF, only_child) is None
