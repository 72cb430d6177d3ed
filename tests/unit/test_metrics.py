"""Trapezoid-rule performance indices."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sftb_optimizer.design.metrics import ErrorMetrics, error_metrics, trapezoid_metrics


def test_constant_error_is_exact():
    t = np.linspace(0.0, 2.0, 201)
    m = error_metrics(t, np.full_like(t, -3.0))
    assert m.iae == pytest.approx(6.0, rel=1e-14)
    assert m.ise == pytest.approx(18.0, rel=1e-14)
    assert m.itae == pytest.approx(3.0 * 2.0**2 / 2, rel=1e-14)
    assert m.itse == pytest.approx(9.0 * 2.0**2 / 2, rel=1e-14)
    assert m.max_abs_error_pa == 3.0
    assert m.samples == 201


def test_matches_numpy_trapezoid_on_uneven_grid():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(1e-4, 2e-4, 5000))
    e = 1e3 * np.sin(40.0 * t) + rng.normal(0.0, 5.0, t.size)
    m = error_metrics(t, e)
    for value, integrand in (
        (m.iae, np.abs(e)),
        (m.ise, e**2),
        (m.itae, t * np.abs(e)),
        (m.itse, t * e**2),
    ):
        assert value == pytest.approx(np.trapezoid(integrand, t), rel=1e-12)
    assert m.max_abs_error_pa == np.abs(e).max()


def test_sign_change_uses_samples_only():
    # The rule is the trapezoid on the samples (what the live loop sees), no root finding.
    m = error_metrics(np.array([0.0, 1.0]), np.array([-1.0, 1.0]))
    assert m.iae == 1.0


def test_kernel_equals_wrapper_bit_for_bit():
    t = np.arange(10001) * 1e-4
    e = np.cos(7.0 * t) * 1e3
    m = error_metrics(t, e)
    assert (m.iae, m.ise, m.itae, m.itse, m.max_abs_error_pa) == trapezoid_metrics(t, e)


def test_short_records():
    assert error_metrics([0.0], [2.0]) == ErrorMetrics(0.0, 0.0, 0.0, 0.0, 2.0, 1)
    assert error_metrics([], []) == ErrorMetrics(0.0, 0.0, 0.0, 0.0, 0.0, 0)


def test_non_finite_errors_propagate():
    m = error_metrics([0.0, 1.0, 2.0], [1.0, math.nan, 1.0])
    assert math.isnan(m.iae) and math.isnan(m.max_abs_error_pa)
    m = error_metrics([0.0, 1.0], [1.0, math.inf])
    assert m.iae == math.inf and m.max_abs_error_pa == math.inf


@pytest.mark.parametrize(
    ("t", "e", "match"),
    [
        ([0.0, 1.0], [1.0], "equal length"),
        ([[0.0, 1.0]], [[1.0, 2.0]], "1-D"),
        ([1.0, 0.0], [1.0, 2.0], "non-decreasing"),
        ([0.0, math.nan], [1.0, 2.0], "finite"),
    ],
)
def test_validation(t, e, match):
    with pytest.raises(ValueError, match=match):
        error_metrics(t, e)


def test_to_json():
    m = ErrorMetrics(1.0, 2.0, 3.0, math.inf, 5.0, 7)
    assert json.loads(m.to_json()) == {
        "iae": 1.0,
        "ise": 2.0,
        "itae": 3.0,
        "itse": None,
        "max_abs_error_pa": 5.0,
        "samples": 7,
    }
    assert m.as_dict()["samples"] == 7
