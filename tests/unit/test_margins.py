"""Tests of the stability margins (sftb_controller.analysis.margins)."""

from __future__ import annotations

import cmath
import json
import math

import numpy as np
import pytest

from sftb_controller.analysis.loops import (
    LoopModel,
    closed_loop_poles,
    loop_frequency_response,
    open_loop_modes,
)
from sftb_controller.analysis.margins import loop_margins, margin_grid
from sftb_sim.plant import PlantParameters

NOMINAL = PlantParameters()
TABLE7 = PlantParameters(m1=0.746, m2=0.746, m3=1.373, k12=53058.0, ks=296.0)
KP, KI = 1.4e-6, 3.3e-5
# Controller-only optimum for a 0.2-s thesis chirp (deployed, Ts = 1e-4 s, one sample of delay,
# GM >= 6 dB, PM >= 45 deg): ki on its search limit, the PI nearly pure P. |L| crosses 1 twice:
# at 0.03 Hz through the sensor's high-pass (arg L = +28 deg) and at 110 Hz (arg L = -135 deg).
SHORT_CHIRP_GAINS = (8.378830222916637e-08, 1e-10)


def test_nominal_deployed_without_delay_is_barely_stable():
    m = loop_margins(NOMINAL, KP, KI, LoopModel("deployed", 1e-4, 0))
    assert m.stable and m.cancelled_modes == 1
    assert m.loop == "deployed" and m.period_s == 1e-4 and m.delay == 0
    assert m.gain_db == pytest.approx(1.5, abs=0.05)
    assert m.phase_deg == pytest.approx(1.4, abs=0.05)
    assert 0.99 < m.spectral_radius < 1.0 and m.max_real_part_rad_s is None
    assert m.gain_crossover_hz == pytest.approx(377.5, abs=0.5)
    assert m.phase_crossover_hz == pytest.approx(411.1, abs=0.5)
    assert m.peak_sensitivity > 30


@pytest.mark.parametrize("period_s", [1e-3, 5e-4, 2e-4, 1e-4])
@pytest.mark.parametrize(
    ("p", "kp", "ki"),
    [(NOMINAL, 1.4e-6, 3.3e-5), (NOMINAL, 1.465e-6, 3.256e-5), (TABLE7, 9.701e-7, 1.407e-5)],
    ids=["nominal", "controller-only", "integrated"],
)
def test_thesis_gains_with_one_sample_delay_are_unstable(p, kp, ki, period_s):
    m = loop_margins(p, kp, ki, LoopModel("deployed", period_s, 1))
    assert not m.stable and m.spectral_radius > 1.0 and m.cancelled_modes == 1
    assert m.gain_db < 0  # the PM is an angle to -1, never negative: the poles decide


def test_gain_margin_is_the_gain_that_reaches_the_stability_boundary():
    m = loop_margins(NOMINAL, KP, KI, LoopModel("deployed", 1e-4, 0))
    factor = 10 ** (m.gain_db / 20)

    def radius(scale):
        poles = closed_loop_poles(NOMINAL, KP * scale, KI * scale, LoopModel("deployed", 1e-4, 0))
        return poles.spectral_radius

    assert radius(factor) == pytest.approx(1.0, abs=1e-9)
    assert radius(0.999 * factor) < 1.0 < radius(1.001 * factor)


def test_crossings_are_refined():
    for loop in (LoopModel(delay=0), LoopModel(delay=1), LoopModel("continuous")):
        m = loop_margins(NOMINAL, KP, KI, loop)
        for f in m.gain_crossings_hz:
            value = loop_frequency_response(NOMINAL, KP, KI, 2 * math.pi * f, loop)
            assert abs(value) == pytest.approx(1.0, abs=1e-9)
        for f, gm in zip(m.phase_crossings_hz, m.gain_margins_db, strict=True):
            value = loop_frequency_response(NOMINAL, KP, KI, 2 * math.pi * f, loop)
            assert abs(value.imag) < 1e-9 * abs(value) and value.real < 0
            assert gm == pytest.approx(-20 * math.log10(abs(value)), abs=1e-9)
        for f, pm in zip(m.gain_crossings_hz, m.phase_margins_deg, strict=True):
            value = loop_frequency_response(NOMINAL, KP, KI, 2 * math.pi * f, loop)
            assert pm == pytest.approx(180 - abs(math.degrees(cmath.phase(value))), abs=1e-9)
        assert m.gain_db == min(m.gain_margins_db)
        assert m.phase_deg == min(m.phase_margins_deg)


def test_matches_python_control_on_the_continuous_loop():
    control = pytest.importorskip("control")
    ps = NOMINAL.plant_with_sensor()
    L = control.series(control.ss(ps.A, ps.B, ps.C, ps.D), control.tf([KP, KI], [1, 0]))
    gm, pm, _, wpc, wgc, _ = control.stability_margins(L)
    m = loop_margins(NOMINAL, KP, KI, LoopModel("continuous"))
    assert m.stable and m.cancelled_modes == 1 and m.spectral_radius is None
    assert m.gain_db == pytest.approx(20 * math.log10(gm), rel=1e-6)
    assert m.phase_deg == pytest.approx(pm, rel=1e-6)
    assert m.phase_crossover_hz * 2 * math.pi == pytest.approx(wpc, rel=1e-6)
    assert m.gain_crossover_hz * 2 * math.pi == pytest.approx(wgc, rel=1e-6)


def test_a_crossing_at_positive_phase_is_far_from_minus_one():
    m = loop_margins(NOMINAL, *SHORT_CHIRP_GAINS, LoopModel("deployed", 1e-4, 1))
    assert m.stable and m.cancelled_modes == 1 and m.spectral_radius < 1.0
    low, high = m.gain_crossings_hz
    assert low == pytest.approx(0.0293, rel=1e-3) and high == pytest.approx(110.14, rel=1e-4)
    value = loop_frequency_response(
        NOMINAL, *SHORT_CHIRP_GAINS, 2 * math.pi * low, LoopModel("deployed")
    )
    assert math.degrees(cmath.phase(value)) == pytest.approx(28.15, abs=0.01)
    # Not 180 + 28.15 - 360 = -151.85: that crossing is 151.85 deg from -1, the crossover's
    # 45 deg is the margin (the co-design held PM >= 45 there and called it satisfied).
    assert m.phase_margins_deg == pytest.approx((151.85, 45.0), abs=0.01)
    assert m.phase_deg == min(m.phase_margins_deg) and m.gain_crossover_hz == high
    assert m.phase_deg >= 45.0
    assert m.to_json()["phase_deg"] == m.phase_deg


def test_matches_python_control_on_the_deployed_loop_with_a_lead_crossing():
    control = pytest.importorskip("control")
    kp, ki = SHORT_CHIRP_GAINS
    period_s = 1e-4
    ps = NOMINAL.plant_with_sensor()
    plant = control.c2d(control.ss(ps.A, ps.B, ps.C, ps.D), period_s, method="zoh")
    z = control.tf([1, 0], [1], period_s)
    L = control.series(control.ss(kp + ki * period_s * z / (z - 1)), control.ss(1 / z), plant)
    w = np.geomspace(1e-3, 0.999 * math.pi / period_s, 4000)
    gm, pm, _, _, wgc, _ = control.stability_margins(control.frd(L(np.exp(1j * w * period_s)), w))
    m = loop_margins(NOMINAL, kp, ki, LoopModel("deployed", period_s, 1))
    assert m.phase_deg == pytest.approx(pm, abs=1e-5)
    assert m.gain_crossover_hz * 2 * math.pi == pytest.approx(wgc, rel=1e-6)
    assert m.gain_db == pytest.approx(20 * math.log10(gm), abs=1e-6)
    # Closed loop: the pole at z = 1 the sensor's zero cancels, then all inside the unit circle.
    radii = np.sort(np.abs(control.feedback(L, 1).poles()))[::-1]
    assert m.stable and m.cancelled_modes == 1 and radii[0] == pytest.approx(1.0, abs=1e-9)
    assert radii[1] == pytest.approx(m.spectral_radius, abs=1e-9) and radii[1] < 1.0


def test_peak_sensitivity_bounds_the_margins():
    for loop in (LoopModel(delay=0), LoopModel("continuous"), LoopModel(delay=1)):
        for kp, ki in ((KP, KI), (0.3 * KP, 0.3 * KI), (0.1 * KP, 0.0)):
            m = loop_margins(NOMINAL, kp, ki, loop)
            if not m.stable:
                continue
            if math.isfinite(m.gain_db):
                assert m.peak_sensitivity >= 1 / (1 - 10 ** (-m.gain_db / 20)) * (1 - 1e-9)
            if math.isfinite(m.phase_deg):
                assert m.peak_sensitivity >= 1 / (2 * math.sin(math.radians(m.phase_deg) / 2)) * (
                    1 - 1e-9
                )
            grid = margin_grid(NOMINAL, loop)
            L = loop_frequency_response(NOMINAL, kp, ki, grid, loop)
            assert m.peak_sensitivity >= np.max(np.abs(1 / (1 + L)))


def test_no_crossing_gives_infinite_margins_and_null_json():
    m = loop_margins(NOMINAL, 0.0, 0.0, LoopModel("deployed", 1e-4, 1))
    assert m.stable and m.cancelled_modes == 0
    assert m.gain_db == math.inf and m.phase_deg == math.inf
    assert m.gain_crossover_hz is None and m.phase_crossover_hz is None
    assert m.peak_sensitivity == pytest.approx(1.0)
    data = json.loads(json.dumps(m.to_json()))
    assert data["gain_db"] is None and data["phase_deg"] is None
    assert data["gain_margins_db"] == [] and data["loop"] == "deployed"
    assert data["delay"] == 1 and data["period_s"] == 1e-4 and data["stable"] is True


def test_json_of_a_finite_case():
    data = loop_margins(NOMINAL, KP, KI, LoopModel("continuous")).to_json()
    json.dumps(data)
    assert data["period_s"] is None and data["delay"] is None
    assert data["gain_db"] == pytest.approx(21.68, abs=0.01)
    assert data["cancelled_modes"] == 1 and isinstance(data["phase_crossings_hz"], list)


def test_grid_resolves_the_lightly_damped_modes():
    for kind, period_s in (("continuous", 1e-4), ("deployed", 1e-4), ("deployed", 1e-3)):
        loop = LoopModel(kind, period_s)
        grid = margin_grid(NOMINAL, loop)
        centres, widths = open_loop_modes(NOMINAL, loop)
        for centre, width in zip(centres, widths, strict=True):
            if centre <= 0 or centre > grid[-1]:
                continue
            near = grid[np.abs(grid - centre) < width]
            assert near.size >= 20  # >= 20 points within one half-bandwidth of each mode
        if kind == "deployed":
            assert grid[-1] == pytest.approx(math.pi / period_s)


def test_lightly_damped_aliased_mode_at_slow_period():
    """At 1e-3 s the 10.59 kHz mode aliases to ~411 Hz; margins must still be consistent."""
    gains = (0.2 * KP, 0.2 * KI)
    m = loop_margins(NOMINAL, *gains, LoopModel("deployed", 1e-3, 1))
    grid = margin_grid(NOMINAL, LoopModel("deployed", 1e-3))
    fine = np.unique(np.concatenate([grid, np.linspace(grid[0], grid[-1], 200001)]))
    L = loop_frequency_response(NOMINAL, *gains, fine, LoopModel("deployed", 1e-3, 1))
    crossings = np.count_nonzero(np.diff(np.signbit(np.log(np.abs(L)))))
    assert crossings == len(m.gain_crossings_hz)
