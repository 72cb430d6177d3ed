"""``sftb-optimize``'s progress as a person reads it: one updating line on a terminal, a line
per phase in a log, and closing totals that say what was done (also after a cancel)."""

from __future__ import annotations

import io
import math
import time
from types import SimpleNamespace

from sftb_optimizer.cli.optimize_cli import ProgressView


def feedback(phase: str, evaluations: int, best: float, progress: float) -> SimpleNamespace:
    return SimpleNamespace(
        phase=phase, evaluations=evaluations, best_iae=best, constraint_violation=0.0,
        progress=progress,
    )  # fmt: skip


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_gets_a_line_per_phase_and_the_totals_of_a_canceled_run():
    out = io.StringIO()
    view = ProgressView("iae", out)
    for k in range(1, 30):
        view.update(feedback("searching", 10 * k, 2000.0 - k, k / 100))
    view.update(feedback("verifying", 300, 1971.0, 0.37))
    view.close("canceled")
    lines = out.getvalue().splitlines()
    assert len(lines) == 3, lines  # quiet: not one line per feedback
    assert lines[0].startswith("sftb-optimize: searching: 10 evaluations, best IAE 1999")
    assert lines[1].startswith("sftb-optimize: verifying: 300 evaluations")
    # The totals are what was done when it stopped, not 100 %.
    assert lines[2].startswith("sftb-optimize: canceled after 300 evaluations, best IAE 1971")
    assert "37% of the planned work done" in lines[2]


def test_the_closing_line_counts_the_time_up_to_the_result_not_the_last_feedback():
    out = io.StringIO()
    view = ProgressView("iae", out)
    view.update(feedback("searching", 5, math.inf, 0.1))
    time.sleep(0.3)  # the verification trial runs without feedback
    elapsed = float(view.close("converged").rsplit(", ", 1)[1].removesuffix(" s"))
    assert elapsed >= 0.3
    assert "best IAE -" in out.getvalue()  # nothing feasible yet


def test_a_terminal_gets_one_updating_line_with_elapsed_and_eta():
    out = Terminal()
    view = ProgressView("iae", out)
    for k in range(1, 6):
        view.update(feedback("searching", 40 * k, 1500.0 - k, k / 10))
    screen = out.getvalue()
    assert "\n" not in screen.rstrip("\n").split("\r")[-1]  # redrawn in place
    last = screen.split("\r")[-1]
    assert "sftb-optimize: searching" in last and "200 evaluations, best IAE 1495" in last
    assert " 50%|" in last and "<" in last  # elapsed<remaining (tqdm's ETA)
    view.close("converged")
    bar, closing = out.getvalue().rstrip("\n").rsplit("\n", 2)[-2:]
    assert "50%|" in bar.rsplit("\r", 1)[-1]  # the bar stays where it stopped
    assert closing.startswith("sftb-optimize: converged after 200 evaluations, best IAE 1495")
    assert "50% of the planned work done" in closing
