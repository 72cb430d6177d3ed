"""The live-loop benchmark runs end to end and prints every figure it claims (a short run)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench" / "bench_live.py"

pytestmark = pytest.mark.slow


def test_short_live_bench_prints_rates_beside_the_floor_and_the_cpu_bound(ros_env):
    run = subprocess.run(
        [sys.executable, str(BENCH), "--duration", "1", "--trials", "1"],
        env=ros_env, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    text = run.stdout
    floor = re.search(r"floor: (\d+) exchanges/s .* delivery costs (\d+) us of CPU", text)
    assert floor and int(floor.group(1)) > 0 and int(floor.group(2)) > 0, text
    rate = re.search(r"lockstep, .*: (\d+) steps/s best of 1 .* ratio to the floor [\d.]+", text)
    assert rate and int(rate.group(1)) > 0, text
    cpu = re.search(
        r"CPU per step: twin (\d+) us, controller (\d+) us, client (\d+) us = (\d+) us", text
    )
    assert cpu and all(int(v) > 0 for v in cpu.groups()), text
    assert re.search(r"deliveries per step at the floor's cost bound it to \d+ steps/s", text)
    assert re.search(r"real time at 1 kHz for 1 s .* controller deadline misses \d+", text)
