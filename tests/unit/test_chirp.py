"""Chirp references (thesis Eq. 7): sweeps, custom omega(t), validation, messages."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from sftb_controller.chirp import (
    CHIRP_KINDS,
    THESIS_AMPLITUDE_PA,
    ChirpError,
    ChirpProfile,
    thesis_chirp,
)
from sftb_sim.sample_time import period_ns_from_s, time_from_stamp_ns

T = np.linspace(0.0, 1.0, 2001)


def numeric_frequency(profile: ChirpProfile, t: np.ndarray) -> np.ndarray:
    return np.gradient(np.unwrap(profile.phase_rad(t)), t) / (2 * math.pi)


def test_linear_sweep():
    p = ChirpProfile("linear", 1.0, 50.0, 1.0, 2.0, 0.5, 0)
    np.testing.assert_allclose(
        p.phase_rad(T), 2 * math.pi * (T + 49.0 * T**2 / 2), rtol=1e-14, atol=1e-14
    )
    np.testing.assert_allclose(p.evaluate(T), 0.5 + 2.0 * np.sin(p.phase_rad(T)), rtol=1e-15)
    f = p.instantaneous_frequency_hz(T)
    assert (f[0], f[-1]) == (1.0, 50.0)
    np.testing.assert_allclose(numeric_frequency(p, T)[1:-1], f[1:-1], rtol=1e-6)


def test_log_sweep():
    p = ChirpProfile("log", 1.0, 100.0, 2.0, 1.0, 0.0, 0)
    t = 2.0 * T
    expected = 2 * math.pi * 1.0 * 2.0 / math.log(100.0) * (100.0 ** (t / 2.0) - 1.0)
    np.testing.assert_allclose(p.phase_rad(t), expected, rtol=1e-13, atol=1e-13)
    f = p.instantaneous_frequency_hz(np.array([0.0, 1.0, 2.0]))
    np.testing.assert_allclose(f, [1.0, 10.0, 100.0], rtol=1e-14)
    np.testing.assert_allclose(
        numeric_frequency(p, t)[1:-1], p.instantaneous_frequency_hz(t)[1:-1], rtol=1e-5
    )


@pytest.mark.parametrize("alias", ["logarithmic", "exponential"])
def test_log_aliases(alias):
    assert ChirpProfile(alias, 1.0, 10.0, 1.0, 1.0, 0.0, 0).kind == "log"


def test_custom_breakpoints_reproduce_linear_sweep_exactly():
    lin = ChirpProfile("linear", 1.0, 50.0, 1.0, 3.0, 0.0, 0)
    custom = ChirpProfile("custom", 1.0, 50.0, 1.0, 3.0, 0.0, 0, (0.0, 0.4, 1.0), (1.0, 20.6, 50.0))
    np.testing.assert_allclose(custom.phase_rad(T), lin.phase_rad(T), rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(
        custom.instantaneous_frequency_hz(T), lin.instantaneous_frequency_hz(T), rtol=1e-13
    )


def test_custom_frequency_callable_is_integrated_accurately():
    log = ChirpProfile("log", 1.0, 50.0, 1.0, 1.0, 0.0, 0)
    custom = ChirpProfile(
        "custom", 1.0, 50.0, 1.0, 1.0, 0.0, 0, frequency_fn=lambda t: 50.0 ** np.asarray(t)
    )
    np.testing.assert_allclose(custom.phase_rad(T), log.phase_rad(T), rtol=1e-12, atol=1e-10)
    # A dwell: the sweep may spend time where the user wants (Eq. 7's remark).
    dwell = ChirpProfile(
        "custom", 5.0, 5.0, 1.0, 1.0, 0.0, 0, frequency_fn=lambda t: 5.0 + 0.0 * np.asarray(t)
    )
    np.testing.assert_allclose(dwell.phase_rad(T), 2 * math.pi * 5.0 * T, rtol=1e-13, atol=1e-13)


def test_custom_phase_callable():
    p = ChirpProfile("custom", 0.0, 0.0, 1.0, 2.0, 1.0, 0, phase_fn=lambda t: 3.0 * np.asarray(t))
    np.testing.assert_allclose(p.evaluate(T), 1.0 + 2.0 * np.sin(3.0 * T), rtol=1e-15)
    np.testing.assert_allclose(p.instantaneous_frequency_hz(T), 3.0 / (2 * math.pi), rtol=1e-6)


def test_custom_sweeps_are_bounded_to_the_trial():
    p = ChirpProfile("custom", 1.0, 2.0, 1.0, 1.0, 0.0, 0, (0.0, 1.0), (1.0, 2.0))
    with pytest.raises(ChirpError, match="t:"):
        p.evaluate(1.01)


@pytest.mark.parametrize(
    "profile",
    [
        thesis_chirp(),
        ChirpProfile("log", 1.0, 50.0, 1.0, 1e4, 2e3, 1),
        ChirpProfile("custom", 1.0, 50.0, 1.0, 1e4, 0.0, 0, (0.0, 0.3, 1.0), (1.0, 40.0, 50.0)),
    ],
)
def test_per_sample_and_vector_evaluation_are_bit_identical(profile):
    """The live controller evaluates r at each stamp; the offline loop on the whole vector."""
    period_ns = period_ns_from_s(1e-4)
    stamps = np.arange(10001, dtype=np.int64) * period_ns
    vector = profile.evaluate(time_from_stamp_ns(stamps))
    scalar = np.array([profile.evaluate(int(s) * 1e-9) for s in stamps])
    np.testing.assert_array_equal(vector, scalar)
    assert isinstance(profile.evaluate(0.5), float)
    assert profile.evaluate(np.zeros((2, 3))).shape == (2, 3)


def test_thesis_chirp():
    p = thesis_chirp()
    assert (p.kind, p.f0_hz, p.f1_hz, p.duration_s, p.offset_pa, p.noise_seed) == (
        "linear",
        1.0,
        50.0,
        1.0,
        0.0,
        0,
    )
    assert p.amplitude_pa == THESIS_AMPLITUDE_PA
    assert 52_000.0 < THESIS_AMPLITUDE_PA < 52_200.0  # FINDINGS: A ~ 52.1 kPa
    assert ChirpProfile() == p
    assert thesis_chirp(7).noise_seed == 7


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kind": "square"}, "kind"),
        ({"f0_hz": 0.0}, "f0_hz"),
        ({"f1_hz": 1.0}, "f1_hz"),
        ({"f1_hz": math.nan}, "f1_hz"),
        ({"duration_s": 0.0}, "duration_s"),
        ({"amplitude_pa": math.inf}, "amplitude_pa"),
        ({"offset_pa": "x"}, "offset_pa"),
        ({"noise_seed": -1}, "noise_seed"),
        ({"noise_seed": 2**32}, "noise_seed"),
        ({"noise_seed": 1.5}, "noise_seed"),
        ({"custom_time_s": (0.0, 1.0), "custom_frequency_hz": (1.0, 2.0)}, "custom_time_s"),
        ({"kind": "custom"}, "kind"),
        (
            {"kind": "custom", "custom_time_s": (0.0, 1.0), "custom_frequency_hz": (1.0,)},
            "custom_time_s",
        ),
        (
            {"kind": "custom", "custom_time_s": (0.0, 0.5), "custom_frequency_hz": (1.0, 2.0)},
            "custom_time_s",
        ),
        (
            {
                "kind": "custom",
                "custom_time_s": (0.0, 0.5, 0.5, 1.0),
                "custom_frequency_hz": (1.0,) * 4,
            },
            "custom_time_s",
        ),
        (
            {"kind": "custom", "custom_time_s": (0.0, 1.0), "custom_frequency_hz": (1.0, -2.0)},
            "custom_frequency_hz",
        ),
        ({"kind": "custom", "f0_hz": -1.0, "phase_fn": np.sin}, "f0_hz"),
        ({"kind": "custom", "phase_fn": np.sin, "frequency_fn": np.cos}, "kind"),
    ],
)
def test_validation_names_field(kwargs, field):
    with pytest.raises(ChirpError) as info:
        ChirpProfile(**kwargs)
    assert str(info.value).startswith(f"{field}:")


def message(**fields) -> SimpleNamespace:
    base = {
        "kind": "linear",
        "f0": 1.0,
        "f1": 50.0,
        "duration": 1.0,
        "amplitude": 5e4,
        "offset": 100.0,
        "noise_seed": 3,
        "custom_time": [],
        "custom_frequency": [],
    }
    return SimpleNamespace(**{**base, **fields})


def test_msg_round_trip():
    for msg in (
        message(),
        message(kind="log"),
        message(kind="custom", custom_time=[0.0, 0.5, 1.0], custom_frequency=[1.0, 9.0, 3.0]),
    ):
        profile = ChirpProfile.from_msg(msg)
        out = profile.fill_msg(message(kind="x", f0=0.0))
        assert vars(out) == vars(msg)
        assert ChirpProfile.from_msg(out) == profile
    assert (
        ChirpProfile.from_msg(
            message(kind="custom", custom_time=[0.0, 1.0], custom_frequency=[1.0, 2.0])
        ).kind
        == "custom"
    )


def test_msg_errors():
    with pytest.raises(ChirpError, match="duration_s"):
        ChirpProfile.from_msg(message(duration=-1.0))
    custom = ChirpProfile("custom", 1.0, 2.0, 1.0, 1.0, 0.0, 0, frequency_fn=np.cos)
    with pytest.raises(ChirpError, match="callable"):
        custom.fill_msg(message())


def test_kinds_match_message_constants():
    assert CHIRP_KINDS == ("linear", "log", "custom")
