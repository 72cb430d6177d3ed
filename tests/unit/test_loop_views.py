"""Loop views (sftb_optimizer.views.loop_views): the figures' content against python-control, the
loop built here from the plant's state space (not from the code under test), and the files."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from sftb_controller.analysis.loops import LoopModel
from sftb_optimizer.views.loop_views import (
    LoopDesign,
    bode_figure,
    loop_view,
    nyquist_figure,
    sensitivity_figure,
    step_figure,
    write_loop_views,
)
from sftb_optimizer.views.plots import PlotError
from sftb_sim.plant import PlantParameters

control = pytest.importorskip("control")

NOMINAL = PlantParameters()
PERIOD_S = 1e-4
START = LoopDesign("start", NOMINAL, 1e-7, 1e-6)  # stable at 1e-4 s with one sample of delay
FINAL = LoopDesign("final", NOMINAL, 2e-7, 2e-6)
THESIS = LoopDesign("thesis", NOMINAL, 1.4e-6, 3.3e-5)  # unstable when deployed (README)


def python_control_loop(design: LoopDesign, delay: int = 1):
    """L = C(z) z^-d (H G)_zoh in python-control, from the plant-and-sensor state space."""
    ps = design.params.plant_with_sensor()
    plant = control.c2d(control.ss(ps.A, ps.B, ps.C, ps.D), PERIOD_S, method="zoh")
    z = control.tf([1, 0], [1], PERIOD_S)
    pi = control.ss(design.kp + design.ki * PERIOD_S * z / (z - 1))
    return control.series(pi, control.ss(z ** (-delay)), plant)


@functools.cache
def python_control_margins(design: LoopDesign):
    """GM [dB], PM [deg], their frequencies [Hz] from python-control (as tests/test_margins)."""
    L = python_control_loop(design)
    w = np.geomspace(1e-3, 0.999 * math.pi / PERIOD_S, 4000)
    gm, pm, _, wpc, wgc, _ = control.stability_margins(control.frd(L(np.exp(1j * w * PERIOD_S)), w))
    return 20 * math.log10(gm), pm, wpc / (2 * math.pi), wgc / (2 * math.pi)


@functools.cache
def python_control_response(design: LoopDesign, grid: bytes) -> np.ndarray:
    """python-control's L on a frequency grid [rad/s] (passed as bytes, to be cached)."""
    w = np.frombuffer(grid)
    return python_control_loop(design)(np.exp(1j * w * PERIOD_S))


@pytest.fixture(scope="module")
def views():
    return [loop_view(d, LoopModel("deployed", PERIOD_S, 1)) for d in (START, FINAL, THESIS)]


def marker(ax, label: str):
    (line,) = [line for line in ax.get_lines() if line.get_label() == label]
    return float(line.get_xdata()[0]), float(line.get_ydata()[0])


def test_bode_marks_the_margins_python_control_computes(views):
    fig = bode_figure(views)
    magnitude, phase = fig.axes[:2]
    assert magnitude.get_ylabel() == "|L| [dB]" and phase.get_ylabel() == "arg L [deg]"
    assert phase.get_xlabel() == "frequency [Hz]" and magnitude.get_xscale() == "log"
    title = fig.get_suptitle()
    assert "deployed loop L(e^jwTs), Ts = 0.0001 s, delay 1" in title
    for design in (START, FINAL):
        gm_db, pm, f_pc, f_gc = python_control_margins(design)
        x, y = marker(magnitude, f"{design.label}: PM")
        assert x == pytest.approx(f_gc, rel=1e-5) and y == 0.0
        x, y = marker(magnitude, f"{design.label}: GM")
        assert x == pytest.approx(f_pc, rel=1e-5) and y == pytest.approx(-gm_db, abs=1e-4)
        x, y = marker(phase, f"{design.label}: GM")
        assert x == pytest.approx(f_pc, rel=1e-5) and (y + 180.0) % 360.0 == pytest.approx(0.0)
        x, y = marker(phase, f"{design.label}: PM")
        assert 180.0 - abs((y + 180.0) % 360.0 - 180.0) == pytest.approx(pm, abs=1e-3)
        assert f"{design.label}: GM {gm_db:.4g} dB at {f_pc:.4g} Hz, PM {pm:.4g} deg" in title
    assert "thesis: GM -7.59" in title and "(UNSTABLE)" in title


def test_nyquist_shows_the_critical_point_and_the_ms_circle(views):
    fig = nyquist_figure(views)
    near = fig.axes[1]
    assert marker(near, "critical point -1") == (-1.0, 0.0)
    assert near.get_xlabel() == "Re L [1]" and near.get_ylabel() == "Im L [1]"
    expected = python_control_response(FINAL, views[1].omega_rad_s.tobytes())
    ms = np.abs(1.0 / (1.0 + expected)).max()  # on the grid; the project's Ms is refined
    (ring,) = [line for line in near.get_lines() if line.get_label().startswith("final: 1/Ms")]
    radius = np.abs(ring.get_xdata() + 1j * ring.get_ydata() + 1.0)
    assert radius == pytest.approx(1.0 / ms, rel=1e-3) and radius.max() <= 1.0 / ms * (1 + 1e-9)
    # The curve is python-control's L on the frequency grid.
    (curve,) = [line for line in near.get_lines() if line.get_label() == "final: w > 0"]
    np.testing.assert_allclose(curve.get_xdata() + 1j * curve.get_ydata(), expected, rtol=1e-6)


def test_sensitivity_peaks_are_marked(views):
    fig = sensitivity_figure(views)
    (ax,) = fig.axes
    assert ax.get_ylabel() == "magnitude [dB]" and ax.get_xlabel() == "frequency [Hz]"
    L = python_control_response(FINAL, views[1].omega_rad_s.tobytes())
    ms = np.abs(1.0 / (1.0 + L)).max()
    label = f"final: Ms {views[1].margins.peak_sensitivity:.3g}"
    x, y = marker(ax, label)
    assert y == pytest.approx(20 * math.log10(ms), abs=1e-2)
    assert x == pytest.approx(views[1].margins.peak_sensitivity_hz)
    assert views[1].peak_complementary == pytest.approx(np.abs(L / (1 + L)).max(), rel=1e-6)
    assert f"Mt {views[1].peak_complementary:.4g}" in fig.get_suptitle()


@pytest.mark.parametrize("index", [0, 1])
def test_step_figures_are_python_control_s_step_info(views, index):
    view, design = views[index], (START, FINAL)[index]
    closed = control.feedback(python_control_loop(design), 1)
    t = view.step_t_s
    assert t[1] - t[0] == pytest.approx(PERIOD_S)  # every sample (short enough a horizon)
    response = control.step_response(closed, T=t)
    y = np.squeeze(response.outputs)
    np.testing.assert_allclose(view.step_y, y, atol=1e-9)
    assert view.step.final_value == pytest.approx(y[-1], rel=1e-3)  # T(0), reached at the end
    info = control.step_info(y, t, yfinal=view.step.final_value)
    assert view.step.rise_time_s == pytest.approx(info["RiseTime"], abs=1e-12)
    assert view.step.settling_time_s == pytest.approx(info["SettlingTime"], abs=1e-12)
    assert view.step.overshoot_pct == pytest.approx(info["Overshoot"], rel=1e-9)
    assert view.step.peak == pytest.approx(info["Peak"], rel=1e-9)
    fig = step_figure(views)
    whole, first = fig.axes[:2]
    assert first.get_ylabel() == "sensed pressure / reference step [1]"
    assert first.get_xlabel() == "time [s]"
    x, _ = marker(whole, f"{design.label}: settling {view.step.settling_time_s:.3g} s")
    assert x == pytest.approx(info["SettlingTime"])
    x, y_peak = marker(first, f"{design.label}: peak, overshoot {info['Overshoot']:.3g} %")
    assert (x, y_peak) == pytest.approx((info["PeakTime"], info["Peak"]))
    assert f"rise {info['RiseTime']:.4g} s" in fig.get_suptitle()
    assert "thesis: UNSTABLE (no step figures)" in fig.get_suptitle()


def test_write_loop_views_writes_every_view(tmp_path):
    paths, views = write_loop_views(tmp_path, [START, FINAL], prefix="run-")
    assert set(paths) == {"bode", "nyquist", "sensitivity-st", "step"}
    for name, path in paths.items():
        assert path == tmp_path.resolve() / f"run-{name}.png"
        assert path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size > 20_000
    assert [v.design.label for v in views] == ["start", "final"]
    with pytest.raises(PlotError, match="no design"):
        write_loop_views(tmp_path, [])
    with pytest.raises(PlotError, match="not a folder"):
        write_loop_views(tmp_path / "missing", [START])


def test_continuous_loop_views():
    view = loop_view(LoopDesign("thesis", NOMINAL, 1.4e-6, 3.3e-5), LoopModel("continuous"))
    assert view.margins.stable and view.step is not None and view.delay is None
    assert "continuous loop L(jw)" in bode_figure([view]).get_suptitle()
    assert 0.0 < view.step.final_value < 1.0  # the capacitive load cell does not see DC
