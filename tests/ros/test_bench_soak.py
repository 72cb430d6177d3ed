"""The soak benchmark runs end to end and counts what it claims (a short run)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from sftb_optimizer.recording.mcap_read import summarize

BENCH = Path(__file__).resolve().parents[2] / "bench" / "bench_soak.py"

pytestmark = pytest.mark.slow


def test_short_soak_reports_every_figure_and_loses_nothing(ros_env, tmp_path):
    out = tmp_path / "soak.mcap"
    run = subprocess.run(
        [sys.executable, str(BENCH), "--duration", "6", "--out", str(out)],
        env=ros_env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert run.returncode in (0, 1), run.stderr  # 1: a goal missed (a loaded CI machine)
    text = run.stdout
    samples = int(re.search(r"samples (\d+) ", text).group(1))
    assert samples > 1000  # ~6 s at 1 kHz, less the recorder's start
    # Reliable streams deep enough for the run: nothing may go missing, even under load.
    assert re.search(r"lost 0 \(DDS-reported 0;", text), text
    assert re.search(r"deadline misses \d+ \(\d+\.\d+%\)", text)
    assert re.search(r"p50 [\d.]+, p99 [\d.]+, p99\.9 [\d.]+, max [\d.]+", text)
    for name in ("twin", "controller", "recorder"):
        assert re.search(rf"{name} [+-]\d+\.\d+% \(\d+ -> \d+ MiB\)", text)
    assert re.search(r"goals: (all met|missed: .+)", text)
    # The recording it analysed is a complete file with the loop's three streams.
    topics = {t.topic: t.count for t in summarize(out).topics}
    assert min(topics[f"/sftb/{n}"] for n in ("load_cell", "command", "controller_state")) > 1000
