"""``--rt-priority``: the twin and controller can run under SCHED_FIFO, or say why not."""

from __future__ import annotations

import subprocess

import pytest

from sftb_sim import rosutil


@pytest.mark.parametrize("priority", [0, -1, 100])
def test_priority_outside_1_to_99_is_refused(priority: int) -> None:
    with pytest.raises(ValueError, match=r"priority must be in 1\.\.99"):
        rosutil.set_realtime_priority(priority)


def test_missing_privilege_says_how_to_grant_it(monkeypatch) -> None:
    def refuse(*args) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(rosutil.os, "sched_setscheduler", refuse)
    with pytest.raises(PermissionError, match="CAP_SYS_NICE"):
        rosutil.set_realtime_priority(10)


@pytest.mark.parametrize("node", ["sftb-twin", "sftb-controller", "sftb-bridge"])
def test_bad_priority_stops_the_node_with_the_reason(ros_env, node: str) -> None:
    run = subprocess.run(
        [node, "--rt-priority", "100"], env=ros_env, capture_output=True, text=True, timeout=60
    )
    assert run.returncode != 0
    assert f"{node}: --rt-priority 100: SCHED_FIFO priority must be in 1..99" in run.stderr
