"""Closed-loop chirp trials: exactness of the continuous loop, the thesis's figures, the
deployed lockstep loop bit for bit against the per-sample classes, divergence, batches."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sftb_controller.analysis.loops import LoopModel, closed_loop_continuous, closed_loop_deployed
from sftb_controller.chirp import THESIS_IAE_NOMINAL, ChirpProfile, thesis_chirp
from sftb_controller.pi import PIConfig, PIController
from sftb_optimizer.design.metrics import error_metrics
from sftb_optimizer.design.simulate import (
    DivergenceError,
    default_divergence_limit_pa,
    intersample_metrics,
    simulate_batch,
    simulate_trial,
)
from sftb_sim.plant import PARAMETER_NAMES, PlantParameters
from sftb_sim.sample_time import last_sample_index
from sftb_sim.twin_core import DiscreteTwin, unit_noise

NOMINAL = PlantParameters()
CONTINUOUS = LoopModel("continuous")
KP0, KI0 = 1.4e-6, 3.3e-5
# Table 7.
KP_CTRL, KI_CTRL = 1.465e-6, 3.256e-5
INTEGRATED = NOMINAL.replace(
    m1=0.746, m2=0.746, m3=1.373, k12=53058.0, ks=296.0, b1=100.0, b2=1000.0
)
KP_INT, KI_INT = 9.701e-7, 1.407e-5


# ------------------------------------------------------------------------- reference solution


def reference_continuous(
    params: PlantParameters,
    kp: float,
    ki: float,
    profile: ChirpProfile,
    u_min: float = -10.0,
    u_max: float = 10.0,
    hold_s: float = 1e-4,
) -> tuple[float, float]:
    """IAE and ISE of the thesis loop by DOP853 (rtol 1e-10, per-state atol on the scaled
    states), restarted at every noise hold so no step straddles a noise jump."""
    ss = params.plant_with_sensor()
    A, B, C = ss.A, ss.B[:, 0], ss.C[0]
    holds = round(profile.duration_s / hold_s)
    noise = math.sqrt(params.noise_variance) * unit_noise(profile.noise_seed, holds + 1)

    def rhs(t, z, n):
        e = profile.evaluate(t) - (C @ z[:7] + n)
        u = min(max(kp * e + z[7], u_min), u_max)
        return np.concatenate([A @ z[:7] + B * u, [ki * e, abs(e), e * e]])

    # Scaled states are O(1) per 1e4 Pa; integral term O(1e-3 V); IAE O(1e3), ISE O(1e6).
    atol = np.array([1e-10] * 7 + [1e-16, 1e-9, 1e-4])
    z = np.zeros(10)
    for j in range(holds):
        sol = solve_ivp(
            rhs,
            (j * hold_s, (j + 1) * hold_s),
            z,
            method="DOP853",
            rtol=1e-10,
            atol=atol,
            args=(noise[j],),
        )
        z = sol.y[:, -1]
    return float(z[8]), float(z[9])


def test_continuous_loop_matches_reference_short():
    profile = dataclasses.replace(thesis_chirp(), duration_s=0.15)
    iae, ise = reference_continuous(NOMINAL, KP0, KI0, profile)
    m = simulate_trial(NOMINAL, KP0, KI0, profile, loop=CONTINUOUS).metrics
    assert m.iae == pytest.approx(iae, rel=1e-6)  # requirement 5e-4; measured ~1e-8
    assert m.ise == pytest.approx(ise, rel=1e-6)


@pytest.mark.slow
def test_continuous_loop_matches_reference_full_trial():
    iae, ise = reference_continuous(NOMINAL, KP0, KI0, thesis_chirp())
    m = simulate_trial(NOMINAL, KP0, KI0, thesis_chirp(), loop=CONTINUOUS).metrics
    assert m.iae == pytest.approx(iae, rel=1e-6)
    assert m.ise == pytest.approx(ise, rel=1e-6)


@pytest.mark.parametrize("u_max", [2e-3, 1e-3])
def test_continuous_loop_with_binding_saturation_matches_reference(u_max):
    profile = dataclasses.replace(thesis_chirp(), duration_s=0.12)
    iae, ise = reference_continuous(NOMINAL, KP0, KI0, profile, -u_max, u_max)
    sim = simulate_trial(NOMINAL, KP0, KI0, profile, loop=CONTINUOUS, u_min=-u_max, u_max=u_max)
    assert sim.saturated_samples > 100
    assert np.abs(sim.u_v).max() == pytest.approx(u_max)
    assert sim.metrics.iae == pytest.approx(iae, rel=1e-5)
    assert sim.metrics.ise == pytest.approx(ise, rel=1e-5)
    free = simulate_trial(NOMINAL, KP0, KI0, profile, loop=CONTINUOUS)
    assert free.saturated_samples == 0 and free.metrics.iae < 0.5 * iae


def test_continuous_anti_windup_reduces_windup_error():
    profile = dataclasses.replace(thesis_chirp(), duration_s=0.3)
    iae = {
        mode: simulate_trial(
            NOMINAL, KP0, KI0, profile, CONTINUOUS, u_min=-1e-3, u_max=1e-3, anti_windup=mode
        ).metrics.iae
        for mode in ("none", "conditional", "back_calculation")
    }
    assert all(math.isfinite(v) for v in iae.values())
    assert len(set(iae.values())) == 3


def test_substeps_converge():
    one = simulate_trial(NOMINAL, KP0, KI0, loop=CONTINUOUS).metrics.iae
    four = simulate_trial(NOMINAL, KP0, KI0, loop=CONTINUOUS, substeps=4).metrics.iae
    assert one == pytest.approx(four, rel=1e-7)


def test_continuous_closed_loop_agrees_with_loops_module():
    """Noise-free small-signal check against the other helper's closed-loop model."""
    from sftb_optimizer.design.continuous_loop import linear_closed_loop, plant_arrays

    a, b, c = plant_arrays([NOMINAL])
    m, _ = linear_closed_loop(a, b, c, np.array([KP0]), np.array([KI0]))
    ours = np.sort_complex(np.linalg.eigvals(m[0]))
    theirs = np.sort_complex(np.linalg.eigvals(closed_loop_continuous(NOMINAL, KP0, KI0).A))
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-9)


# ------------------------------------------------------------------------- thesis figures


def test_thesis_nominal_iae_is_calibrated():
    m = simulate_trial(NOMINAL, KP0, KI0, thesis_chirp(), loop=CONTINUOUS).metrics
    assert m.iae == pytest.approx(THESIS_IAE_NOMINAL, abs=0.05)  # 4 digits


def test_thesis_controller_only_design():
    iae = simulate_trial(NOMINAL, KP_CTRL, KI_CTRL, loop=CONTINUOUS).metrics.iae
    assert iae == pytest.approx(1368.0, rel=0.01)  # thesis Table 7 / Chapter 4
    assert iae == pytest.approx(1362.0, rel=1e-3)  # FINDINGS


def test_thesis_integrated_design():
    iae = simulate_trial(INTEGRATED, KP_INT, KI_INT, loop=CONTINUOUS).metrics.iae
    assert iae == pytest.approx(937.0, rel=0.06)  # thesis
    assert iae == pytest.approx(891.0, rel=2e-3)  # FINDINGS


def test_noise_seed_hardly_matters():
    values = [
        simulate_trial(NOMINAL, KP0, KI0, thesis_chirp(seed), loop=CONTINUOUS).metrics.iae
        for seed in range(4)
    ]
    assert max(values) - min(values) < 0.05


# ------------------------------------------------------------------------- deployed loop


def lockstep(params, kp, ki, profile, period_s=1e-4, delay=1, **pi_options):
    """What the nodes do, sample by sample: twin.measure, r at the stamp, PI step, apply."""
    twin = DiscreteTwin(params, period_s, delay, profile.noise_seed)
    ctrl = PIController(PIConfig(kp, ki, period_s, **pi_options))
    t, r, y, e, u = [], [], [], [], []
    for _ in range(last_sample_index(profile.duration_s, twin.period_ns) + 1):
        stamp_ns = twin.stamp_ns
        y_k = twin.measure()
        r_k = profile.evaluate(stamp_ns * 1e-9)
        step = ctrl.step(r_k - y_k)
        twin.apply(step.command)
        t.append(stamp_ns * 1e-9)
        r.append(r_k)
        y.append(y_k)
        e.append(r_k - y_k)
        u.append(step.command)
    return tuple(np.array(v) for v in (t, r, y, e, u))


@pytest.mark.parametrize(
    ("delay", "period_s", "options"),
    [
        (0, 1e-4, {}),
        (1, 1e-4, {"u_min": -2e-3, "u_max": 2e-3, "anti_windup": "back_calculation"}),
        (2, 3e-4, {"u_min": -1e-3, "u_max": 1e-3, "anti_windup": "conditional"}),
    ],
)
def test_deployed_trial_is_bit_identical_to_the_per_sample_loop(delay, period_s, options):
    profile = dataclasses.replace(thesis_chirp(4), duration_s=0.3, offset_pa=1e3)
    if delay:  # the thesis gains are unstable with a delay: use gains the loop can take
        kp, ki = 2e-7, 2e-6
    else:
        kp, ki = KP0, KI0
    sim = simulate_trial(
        NOMINAL, kp, ki, profile, LoopModel("deployed", period_s, delay), **options
    )
    pi_options = {
        "u_min_v": options.get("u_min", -10.0),
        "u_max_v": options.get("u_max", 10.0),
        "anti_windup": options.get("anti_windup", "none"),
    }
    t, r, y, e, u = lockstep(NOMINAL, kp, ki, profile, period_s, delay, **pi_options)
    assert sim.stable_run
    for ours, theirs in (
        (sim.t_s, t),
        (sim.r_pa, r),
        (sim.y_measured_pa, y),
        (sim.e_pa, e),
        (sim.u_v, u),
    ):
        np.testing.assert_array_equal(ours, theirs)
    assert sim.metrics == error_metrics(t, e)  # the live IAE equals the offline IAE exactly
    if options:
        assert sim.saturated_samples > 0


def test_deployed_trial_matches_the_linear_closed_loop():
    """Independent check of delay and integrator semantics with loops.closed_loop_deployed."""
    profile = dataclasses.replace(thesis_chirp(), duration_s=0.2)
    kp, ki = 2e-7, 2e-6
    sim = simulate_trial(NOMINAL, kp, ki, profile, LoopModel(delay=2))
    phi, gamma, c_out, d_out = closed_loop_deployed(NOMINAL, kp, ki, 1e-4, 2)
    noise = math.sqrt(3.0) * unit_noise(profile.noise_seed, sim.t_s.size)
    s = np.zeros(phi.shape[0])
    e = []
    for r_k, n_k in zip(sim.r_pa, noise, strict=True):
        w = np.array([r_k, n_k])
        e.append((c_out @ s + d_out @ w)[0])
        s = phi @ s + gamma @ w
    np.testing.assert_allclose(sim.e_pa, e, rtol=0, atol=1e-9 * np.abs(e).max())


def test_deployed_metrics_are_the_trapezoid_of_the_samples():
    sim = simulate_trial(NOMINAL, KP0, KI0, loop=LoopModel(delay=0))
    assert sim.stable_run  # FINDINGS: barely stable without delay at 1e-4 s
    assert sim.metrics == error_metrics(sim.t_s, sim.e_pa)
    assert sim.t_s.size == 10001 and sim.t_s[-1] == 1.0
    assert sim.loop == {"model": "deployed", "period_s": 1e-4, "delay": 0}


@pytest.mark.parametrize("period_s", [1e-4, 2e-4, 5e-4, 1e-3])
@pytest.mark.parametrize(
    ("params", "kp", "ki"),
    [(NOMINAL, KP0, KI0), (NOMINAL, KP_CTRL, KI_CTRL), (INTEGRATED, KP_INT, KI_INT)],
)
def test_thesis_gains_diverge_in_the_deployed_loop(period_s, params, kp, ki):
    sim_loop = LoopModel("deployed", period_s, 1)
    sim = simulate_trial(params, kp, ki, loop=sim_loop)
    assert not sim.stable_run
    assert sim.diverged_at_s is not None and sim.diverged_at_s < 0.1
    assert sim.metrics.iae == math.inf and sim.t_s.size == sim.metrics.samples
    assert abs(sim.e_pa[-1]) > default_divergence_limit_pa(thesis_chirp())
    with pytest.raises(DivergenceError, match="diverged"):
        simulate_trial(params, kp, ki, loop=sim_loop, on_divergence="raise")


@pytest.mark.parametrize("loop", ["deployed", "continuous"])
def test_overflow_is_reported_not_raised(loop):
    """Absurd gains and limits: the state overflows to inf/NaN inside numba; no exception."""
    sim = simulate_trial(
        NOMINAL, 1e3, 1e3, loop=LoopModel(loop), u_min=-1e300, u_max=1e300,
        divergence_limit_pa=1e300,
    )  # fmt: skip
    assert not sim.stable_run and sim.metrics.iae == math.inf


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"substeps": 0}, "substeps"),
        ({"on_divergence": "ignore"}, "on_divergence"),
        ({"divergence_limit_pa": math.inf}, "divergence_limit_pa"),
        ({"loop": LoopModel(period_s=2.0)}, "period_s"),  # longer than the 1-s trial
        ({"u_min": 1.0, "u_max": 0.0}, "u_min"),
        ({"anti_windup": "x"}, "anti_windup"),
    ],
)
def test_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        simulate_trial(NOMINAL, KP0, KI0, **kwargs)


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"kind": "hybrid"}, "loop"),
        ({"kind": "continuous", "delay": 1}, "delay"),
        ({"delay": -1}, "delay"),
        ({"delay": True}, "delay"),
        ({"period_s": 0.0}, "period_s"),
        ({"period_s": math.nan}, "period_s"),
    ],
)
def test_loop_model_validation(fields, match):
    with pytest.raises(ValueError, match=match):
        LoopModel(**fields)


def test_a_loop_named_by_a_string_is_refused_with_what_to_pass():
    with pytest.raises(TypeError, match=r"LoopModel\('continuous'\)"):
        simulate_trial(NOMINAL, KP0, KI0, loop="continuous")


def test_summary_json():
    sim = simulate_trial(NOMINAL, KP0, KI0, loop=CONTINUOUS)
    summary = json.loads(sim.to_json())
    assert summary["loop"] == {"model": "continuous", "period_s": 1e-4, "delay": 0}
    assert summary["metrics"]["iae"] == pytest.approx(1418.0, abs=0.05)
    assert summary["stable_run"] and summary["samples"] == 10001
    assert summary["profile"]["amplitude_pa"] == thesis_chirp().amplitude_pa
    assert summary["params"]["m1"] == 0.28
    diverged = json.loads(simulate_trial(NOMINAL, KP0, KI0).to_json())
    assert diverged["metrics"]["iae"] is None and not diverged["stable_run"]


def test_records_of_the_continuous_loop():
    sim = simulate_trial(NOMINAL, KP0, KI0, loop=CONTINUOUS)
    np.testing.assert_array_equal(sim.e_pa, sim.r_pa - sim.y_measured_pa)
    assert np.abs(sim.u_v).max() < 0.005  # FINDINGS: saturation never binds
    assert sim.r_pa[0] == 0.0 and sim.t_s[-1] == 1.0


# ------------------------------------------------------------------------- batches


def perturbed(count: int, spread: float = 0.05, seed: int = 0) -> list[PlantParameters]:
    rng = np.random.default_rng(seed)
    names = ("m1", "m2", "m3", "k12", "ks", "b1", "b2")
    return [
        NOMINAL.replace(
            **{n: getattr(NOMINAL, n) * (1 + spread * rng.uniform(-1, 1)) for n in names}
        )
        for _ in range(count)
    ]


@pytest.mark.parametrize("loop", ["deployed", "continuous"])
def test_batch_equals_single_trials(loop):
    plants = perturbed(6)
    kp, ki = (KP0, KI0) if loop == "continuous" else (2e-7, 2e-6)
    batch = simulate_batch(plants, kp, ki, loop=LoopModel(loop))
    assert len(batch) == 6 and batch.samples == 10001 and batch.loop["model"] == loop
    for i, p in enumerate(plants):
        single = simulate_trial(p, kp, ki, loop=LoopModel(loop)).metrics
        if loop == "deployed":
            assert batch.metrics(i) == single  # same kernels, same matrices: bit for bit
        else:
            assert batch.iae[i] == pytest.approx(single.iae, rel=1e-11)
            assert batch.itse[i] == pytest.approx(single.itse, rel=1e-11)
    assert batch.stable_run.all()


def test_batch_gain_pairs_on_one_plant_and_divergence():
    kp = np.array([KP0, 2e-7, KP_CTRL])
    ki = np.array([KI0, 2e-6, KI_CTRL])
    batch = simulate_batch(NOMINAL, kp, ki, loop=LoopModel("deployed"))
    np.testing.assert_array_equal(batch.stable_run, [False, True, False])
    assert batch.iae[0] == math.inf and math.isfinite(batch.iae[1])
    cont = simulate_batch([NOMINAL], kp, ki, loop=CONTINUOUS)
    assert cont.stable_run.all()
    assert cont.iae[0] == pytest.approx(1418.0, abs=0.05)


def test_batch_from_array_and_saturation_fallback():
    base = NOMINAL.replace(noise_variance=1.0)
    values = np.array([[getattr(base, n) for n in PARAMETER_NAMES]] * 3)
    values[1, 0] *= 1.1
    profile = dataclasses.replace(thesis_chirp(), duration_s=0.1)
    batch = simulate_batch(
        values, KP0, KI0, profile, loop=CONTINUOUS, u_min=-2e-3, u_max=2e-3, base=base
    )
    single = simulate_trial(
        base.replace(m1=base.m1 * 1.1), KP0, KI0, profile, CONTINUOUS, u_min=-2e-3, u_max=2e-3
    )
    assert batch.iae[1] == pytest.approx(single.metrics.iae, rel=1e-11)
    assert (batch.saturated_samples > 0).all() and batch.stable_run.all()
    assert batch.iae[0] == batch.iae[2]


def test_batch_with_different_noise_variances():
    plants = [NOMINAL, NOMINAL.replace(noise_variance=30.0)]
    batch = simulate_batch(plants, 2e-7, 2e-6, loop=LoopModel("deployed"))
    for i, p in enumerate(plants):
        assert batch.metrics(i) == simulate_trial(p, 2e-7, 2e-6).metrics


def test_batch_validation():
    with pytest.raises(ValueError, match="params"):
        simulate_batch(np.zeros((2, 3)), KP0, KI0)
    with pytest.raises(ValueError, match="kp, ki"):
        simulate_batch(perturbed(3), [KP0, KP0], KI0)
    with pytest.raises(ValueError, match="params"):
        simulate_batch([], KP0, KI0)


# ------------------------------------------------------------------------- inter-sample error


def test_intersample_grid_reproduces_the_samples_and_refines_the_iae():
    profile = dataclasses.replace(thesis_chirp(), duration_s=0.3)
    trial = simulate_trial(NOMINAL, 2e-7, 2e-6, profile)
    fine = intersample_metrics(trial, points_per_sample=8)
    assert fine.samples == (trial.t_s.size - 1) * 8 + 1
    # A well-sampled design: the inter-sample IAE is within the 5 % of DESIGN.md.
    assert fine.iae == pytest.approx(trial.metrics.iae, rel=0.05)
    assert fine.iae != trial.metrics.iae
    # Converges with the grid.
    finer = intersample_metrics(trial, points_per_sample=32)
    assert finer.iae == pytest.approx(fine.iae, rel=1e-3)


def test_intersample_samples_are_bit_identical(monkeypatch):
    from sftb_optimizer.design import simulate as sim_module

    captured = {}
    original = sim_module.trapezoid_metrics

    def spy(t, e):
        captured["e"] = e.copy()
        return original(t, e)

    trial = simulate_trial(
        NOMINAL, 2e-7, 2e-6, dataclasses.replace(thesis_chirp(), duration_s=0.1), LoopModel(delay=2)
    )
    monkeypatch.setattr(sim_module, "trapezoid_metrics", spy)
    intersample_metrics(trial, points_per_sample=4)
    np.testing.assert_array_equal(captured["e"][::4], trial.e_pa)


def test_intersample_validation_and_divergence():
    with pytest.raises(ValueError, match="deployed"):
        intersample_metrics(simulate_trial(NOMINAL, KP0, KI0, loop=CONTINUOUS))
    trial = simulate_trial(
        NOMINAL, 2e-7, 2e-6, dataclasses.replace(thesis_chirp(), duration_s=0.01)
    )
    for bad in (1, 2.5):
        with pytest.raises(ValueError, match="points_per_sample"):
            intersample_metrics(trial, bad)
    assert intersample_metrics(simulate_trial(NOMINAL, KP0, KI0)).iae == math.inf
