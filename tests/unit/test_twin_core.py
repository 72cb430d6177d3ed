"""Sampled twin: timing, noise stream, zero-order hold, delay line, reset, parameter changes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from sftb_sim.plant import (
    PlantParameters,
    physical_state_space,
)
from sftb_sim.sample_time import last_sample_index, period_ns_from_s, time_from_stamp_ns
from sftb_sim.twin_core import (
    CommandQueue,
    DiscreteTwin,
    NoiseStream,
    discrete_matrices,
    noise_std_pa,
    unit_noise,
)

QUIET = PlantParameters(noise_variance=0.0)


def test_period_and_sample_times():
    assert period_ns_from_s(1e-4) == 100_000
    assert period_ns_from_s(3.3333333e-4) == 333_333
    for bad in (0.0, 1e-10, math.nan, math.inf, -1e-4):
        with pytest.raises(ValueError, match="period_s"):
            period_ns_from_s(bad)
    stamps = np.arange(20001, dtype=np.int64) * 100_000
    vector = time_from_stamp_ns(stamps)
    np.testing.assert_array_equal(vector, [time_from_stamp_ns(int(s)) for s in stamps])
    assert vector[10000] == 1.0 and vector[1] == 1e-4
    assert last_sample_index(1.0, 100_000) == 10_000
    assert last_sample_index(1.0, 300_000) == 3_333
    assert last_sample_index(0.05, 100_000) == 500


@pytest.mark.parametrize("block", [1, 7, 4096, 20000])
def test_noise_blocks_equal_one_draw(block):
    stream = NoiseStream(12, block=block)
    np.testing.assert_array_equal([stream.unit(k) for k in range(10001)], unit_noise(12, 10001))
    stream.reset()
    assert stream.unit(0) == unit_noise(12, 1)[0]
    stream.reset(13)
    assert stream.seed == 13 and stream.unit(0) == unit_noise(13, 1)[0]


def test_noise_stream_does_not_go_back():
    stream = NoiseStream(0, block=8)
    stream.unit(20)
    with pytest.raises(ValueError, match="precedes"):
        stream.unit(3)


def test_measurement_at_rest_is_the_noise_and_repeatable():
    p = PlantParameters(noise_variance=4.0)
    twin = DiscreteTwin(p, 1e-4, 1, noise_seed=5)
    z = unit_noise(5, 50)
    for k in range(50):
        first = twin.measure()
        assert twin.measure() == first  # same sample, same value
        assert first == 2.0 * z[k]
        twin.apply(0.0)
    assert noise_std_pa(p) == 2.0
    assert twin.sample_index == 50 and twin.stamp_ns == 50 * 100_000
    assert twin.time_s == time_from_stamp_ns(50 * 100_000)


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_delay_line(delay):
    """x_{k+1} = Ad x_k + Bd u_{k-d}: an impulse command at k = 0 is first seen at k = d + 1."""
    twin = DiscreteTwin(QUIET, 1e-4, delay)
    seen = []
    for k in range(8):
        seen.append(twin.measure())
        twin.apply(1e-3 if k == 0 else 0.0)
    first = next(k for k, y in enumerate(seen) if y != 0.0)
    assert first == delay + 1
    assert twin.delay == delay


def _sftb_twin(delay: int) -> DiscreteTwin:
    return DiscreteTwin(PlantParameters(noise_variance=4.0), 1e-4, delay, 3)


def _rftb_twin(delay: int):
    from sftb_sim.chain import ChainTwin, StepDisturbance, load_description

    model = load_description("rftb").model({"noise_variance": 4.0})
    signals = {"sample_entry": StepDisturbance(height=1e-5, time_s=1e-3)}
    return ChainTwin(model, 1e-4, delay, 3, signals)


@pytest.mark.parametrize("make", [_sftb_twin, _rftb_twin], ids=["sftb", "rftb"])
@pytest.mark.parametrize("delay", [0, 1, 3])
def test_pipelined_advance_gives_the_samples_of_apply(make, delay):
    """advance() ahead of the answers (while ready) + enqueue() in order = apply() per sample,
    bit for bit, whatever the order in which commands and advances interleave."""

    def law(y: float) -> float:
        return 1e-3 - 1e-7 * y

    ref, piped = make(delay), make(delay)
    expected = []
    for _ in range(40):
        expected.append(ref.measure())
        ref.apply(law(expected[-1]))
    got, unanswered = [piped.measure()], [piped.measure()]
    while len(got) < 40:
        if piped.ready:  # run ahead as far as the delay allows
            piped.advance()
            got.append(piped.measure())
            unanswered.append(got[-1])
        else:
            piped.enqueue(law(unanswered.pop(0)))
    assert got == expected
    assert len(unanswered) <= delay + 1


@pytest.mark.parametrize("make", [_sftb_twin, _rftb_twin], ids=["sftb", "rftb"])
def test_loading_the_kernels_leaves_the_twin_as_it_is(make):
    """load_kernels (the twin node calls it while discovery runs) mid-trial: the samples,
    the state and the delay line go on exactly as in a twin that never called it."""
    ref, loaded = make(1), make(1)
    got, expected = [], []
    for k in range(30):
        if k in (0, 7):
            loaded.load_kernels()
        expected.append(ref.measure())
        got.append(loaded.measure())
        ref.apply(1e-3 * (k % 5))
        loaded.apply(1e-3 * (k % 5))
    assert got == expected
    np.testing.assert_array_equal(loaded.physical_state, ref.physical_state)
    assert loaded.sample_index == ref.sample_index == 30


def test_command_queue_refuses_what_the_twin_cannot_use():
    twin = DiscreteTwin(QUIET, 1e-4, 1)
    twin.advance()  # u_{-1} = 0 is known
    assert not twin.ready
    with pytest.raises(RuntimeError, match="not arrived"):
        twin.advance()
    with pytest.raises(ValueError, match="finite"):
        twin.enqueue(math.nan)
    twin.enqueue(1e-3)  # u_0
    twin.enqueue(2e-3)  # u_1
    with pytest.raises(ValueError, match="answered already"):
        twin.enqueue(3e-3)  # sample 2 is not taken yet
    with pytest.raises(ValueError, match="delay"):
        CommandQueue(-1)


def test_zoh_matches_scipy_discretisation_of_the_physical_model():
    """Independent path: unscaled plant and sensor, scipy's cont2discrete and dlsim."""
    p = PlantParameters(noise_variance=0.0)
    A, B, C, _ = physical_state_space(p)
    a_s, b_s = -p.sensor_pole, 1.0
    c_s, d_s = -p.sensor_gain * p.sensor_pole, p.sensor_gain
    A7 = np.block([[A, np.zeros((6, 1))], [b_s * C, np.array([[a_s]])]])
    B7 = np.vstack([B, [[0.0]]])
    C7 = np.hstack([d_s * C, np.array([[c_s]])])
    ad, bd, cd, dd, _ = scipy.signal.cont2discrete((A7, B7, C7, np.zeros((1, 1))), 1e-4, "zoh")
    u = np.random.default_rng(1).normal(0.0, 1e-3, 400)
    _, y_ref, _ = scipy.signal.dlsim((ad, bd, cd, dd, 1e-4), u)
    twin = DiscreteTwin(p, 1e-4, 0)
    y = []
    for uk in u:
        y.append(twin.measure())
        twin.apply(uk)
    np.testing.assert_allclose(y, y_ref[:, 0], rtol=0, atol=1e-7 * np.abs(y_ref).max())


def test_discrete_matrices_layout():
    ad_t, bd, c = discrete_matrices(PlantParameters(), 1e-4)
    ss = PlantParameters().plant_with_sensor()
    assert ad_t.shape == (7, 7) and bd.shape == (7,) and c.shape == (7,)
    assert all(v.flags.c_contiguous for v in (ad_t, bd, c))
    np.testing.assert_array_equal(c, ss.C[0])
    # ad_t is Ad transposed: the first column of Ad is the response of state 0.
    from sftb_sim.plant import discretize_zoh

    ad, _ = discretize_zoh(ss, 1e-4)
    np.testing.assert_array_equal(ad_t, ad.T)


def test_reset_reproduces_a_trial():
    twin = DiscreteTwin(PlantParameters(), 1e-4, 1, noise_seed=9)

    def trial() -> list[float]:
        out = []
        for k in range(300):
            out.append(twin.measure())
            twin.apply(1e-4 * math.sin(0.05 * k))
        return out

    first = trial()
    twin.reset()
    assert twin.sample_index == 0 and np.all(twin.physical_state == 0.0)
    assert trial() == first
    twin.reset(noise_seed=10)
    assert twin.noise_seed == 10 and trial() != first


def test_set_plant_keeps_the_physical_state():
    twin = DiscreteTwin(PlantParameters(), 1e-4, 2, noise_seed=1)
    for k in range(200):
        twin.measure()
        twin.apply(1e-4 * (k % 7))
    before = twin.physical_state
    heavier = PlantParameters(m1=0.5, noise_variance=0.0)
    twin.set_plant(heavier)
    np.testing.assert_allclose(twin.physical_state, before, rtol=1e-14, atol=0.0)
    assert twin.plant == heavier and twin.sample_index == 200
    # Same parameters again: the trajectory continues as if nothing happened.
    a = DiscreteTwin(PlantParameters(), 1e-4, 1, noise_seed=2)
    b = DiscreteTwin(PlantParameters(), 1e-4, 1, noise_seed=2)
    for _ in range(100):
        for twin_ in (a, b):
            twin_.measure()
            twin_.apply(1e-4)
    b.set_plant(PlantParameters())
    for _ in range(100):
        assert a.measure() == pytest.approx(b.measure(), rel=1e-12, abs=1e-9)
        a.apply(2e-4)
        b.apply(2e-4)


def test_apply_rejects_non_finite_commands():
    twin = DiscreteTwin(PlantParameters())
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="command_v"):
            twin.apply(bad)
    assert twin.sample_index == 0


@pytest.mark.parametrize("delay", [-1, 1.5, True])
def test_delay_validation(delay):
    with pytest.raises(ValueError, match="delay"):
        DiscreteTwin(PlantParameters(), 1e-4, delay)


def test_properties():
    twin = DiscreteTwin(PlantParameters(), 2e-4, 1, 3)
    assert (twin.period_ns, twin.period_s, twin.delay, twin.noise_seed) == (200_000, 2e-4, 1, 3)
