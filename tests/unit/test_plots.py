"""Figures: valid PNG files of a sane size; bad data gives a clear error, not a crash."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from sftb_optimizer.design.metrics import error_metrics
from sftb_optimizer.views import plots
from sftb_optimizer.views.plots import PlotError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    """Width and height [px] of a PNG file (checks the signature and the IHDR chunk)."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert data[12:16] == b"IHDR"
    assert data[-8:-4] == b"IEND"
    return struct.unpack(">II", data[16:24])


def sane(path: Path) -> None:
    width, height = png_size(path)
    assert 600 <= width <= 3000 and 400 <= height <= 3000, (width, height)
    assert path.stat().st_size > 20_000  # lines and text, not an empty canvas


@pytest.fixture(scope="module")
def trial():
    t = np.arange(2001) * 1e-4
    r = 5e4 * np.sin(2 * np.pi * (1 + 24.5 * t) * t)
    y = 0.8 * np.roll(r, 20)
    return {"t_s": t, "r_pa": r, "y_pa": y, "u_v": 1e-7 * (r - y), "e_pa": r - y}


def test_trial_figure(tmp_path, trial):
    out = plots.trial_figure(
        tmp_path / "trial.png", trial["t_s"], trial["r_pa"], trial["y_pa"], trial["u_v"],
        trial["e_pa"], "Chirp trial", {"loop": "deployed, Ts = 1e-4 s, delay 1"},
    )  # fmt: skip
    assert out == tmp_path / "trial.png"
    sane(out)


def test_cumulative_iae_ends_at_the_trials_iae(trial):
    iae = plots.cumulative_iae(trial["t_s"], trial["e_pa"])
    assert iae[0] == 0.0 and np.all(np.diff(iae) >= 0.0)
    assert iae[-1] == pytest.approx(error_metrics(trial["t_s"], trial["e_pa"]).iae, rel=1e-12)


def test_comparison_figure(tmp_path, trial):
    other = dict(trial, y_pa=0.9 * trial["r_pa"], e_pa=0.1 * trial["r_pa"])
    del other["r_pa"]
    out = plots.comparison_figure(
        tmp_path / "cmp.png",
        {"nominal": trial, "controller-only": other, "integrated": dict(other, u_v=trial["u_v"])},
        labels={"loop": "deployed"},
    )
    sane(out)


def test_sensitivity_figure(tmp_path):
    w = np.logspace(np.log10(2 * np.pi), np.log10(2 * np.pi * 50), 300)
    mags = {"k0": 0.2 + w / 600, "ks": np.full_like(w, 1.2e-6), "b1": w / 600, "kt": 0 * w}
    out = plots.sensitivity_figure(
        tmp_path / "sens.png", w, mags, {"k0": 0.9, "b1": 0.6}, "hz: w = 2*pi*f, f in 1-50 Hz"
    )
    sane(out)
    single = plots.sensitivity_figure(tmp_path / "one.png", w / (2 * np.pi), {"k0": mags["k0"]},
                                      {}, "hz", frequency_unit="Hz")  # fmt: skip
    sane(single)


def test_convergence_figure(tmp_path):
    history = [(i, 1400.0 / (1 + i), max(0.0, 0.5 - i / 20)) for i in range(60)]
    history[3] = (3, float("inf"), 1.0)  # a design that could not be evaluated
    out = plots.convergence_figure(tmp_path / "conv.png", history, labels={"mode": "integrated"})
    sane(out)


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"t_s": []}, "t_s: is empty"),
        ({"y_pa": np.full(2001, np.nan)}, "y_pa: 2001 of 2001 values are NaN or infinite"),
        ({"u_v": np.zeros(5)}, "u_v: has 5 samples, expected 2001"),
        ({"e_pa": np.zeros((2, 2))}, "e_pa: must be 1-D"),
        ({"t_s": -np.arange(2001.0)}, "t_s: must be non-decreasing"),
        ({"r_pa": ["a"] * 2001}, "r_pa: not numeric"),
    ],
)
def test_trial_figure_rejects_bad_series(tmp_path, trial, change, reason):
    data = dict(trial, **change)
    with pytest.raises(PlotError, match=reason.replace("(", r"\(")):
        plots.trial_figure(tmp_path / "x.png", data["t_s"], data["r_pa"], data["y_pa"],
                           data["u_v"], data["e_pa"], "bad")  # fmt: skip
    assert not (tmp_path / "x.png").exists()


def test_other_figures_reject_bad_input(tmp_path, trial):
    w = np.linspace(1.0, 10.0, 5)
    nans = np.full(2001, np.nan)
    cases = [
        (lambda: plots.comparison_figure(tmp_path / "c.png", {}), "trials: no trial"),
        (lambda: plots.comparison_figure(tmp_path / "c.png", {"a": {"t_s": [0.0]}}),
         "trials['a']: missing y_pa, u_v, e_pa"),
        (lambda: plots.comparison_figure(tmp_path / "c.png", {"a": dict(trial, e_pa=nans)}),
         "trials['a'].e_pa: 2001 of 2001 values are NaN"),
        (lambda: plots.sensitivity_figure(tmp_path / "s.png", w, {}, {}, "hz"),
         "magnitudes: no parameter"),
        (lambda: plots.sensitivity_figure(tmp_path / "s.png", w - 1, {"k0": w}, {}, "hz"),
         "frequency: must be > 0"),
        (lambda: plots.sensitivity_figure(tmp_path / "s.png", w, {"k0": -w}, {}, "hz"),
         "cannot be negative"),
        (lambda: plots.sensitivity_figure(tmp_path / "s.png", w, {"k0": w}, {"k0": np.nan}, "hz"),
         "ceilings['k0']: must be a positive number"),
        (lambda: plots.sensitivity_figure(tmp_path / "s.png", w, {"k0": w}, {}, "hz",
                                          frequency_unit="deg"), "frequency_unit"),
        (lambda: plots.convergence_figure(tmp_path / "v.png", []), "history: no evaluation"),
        (lambda: plots.convergence_figure(tmp_path / "v.png", [(0, np.nan, 0.0)]),
         "history objectives: none is finite"),
        (lambda: plots.convergence_figure(tmp_path / "v.png", [(0, 1.0)]), "history: expected"),
        (lambda: plots.convergence_figure(tmp_path / "v.png", [(0, 1.0, -1.0)]),
         "violations: must be >= 0"),
        (lambda: plots.trial_figure(tmp_path / "no" / "t.png", *[trial[k] for k in
                                    ("t_s", "r_pa", "y_pa", "u_v", "e_pa")], "t"),
         "does not exist"),
    ]  # fmt: skip
    for make, reason in cases:
        with pytest.raises(PlotError) as info:
            make()
        assert reason in str(info.value), (reason, str(info.value))
