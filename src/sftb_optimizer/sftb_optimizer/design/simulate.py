"""Closed-loop chirp trials of the SFTB, deployed (sampled) and continuous (thesis), pure.

Two loop models:

``"deployed"`` (DESIGN.md, "Time: lockstep and real time")
    The lockstep loop exactly as the ROS nodes run it.  At each sample ``k = 0..N``
    (``t_k = k*period_ns*1e-9``, ``N = last_sample_index(T, period_ns)``, endpoint
    included)::

        y_k = twin.measure();  e_k = r(t_k) - y_k;  u_k = PI step(e_k);  twin.apply(u_k)

    with the kernels of :mod:`sftb_sim.twin_core` and :func:`sftb_controller.pi.pi_step`
    called inline in a numba loop, so the result is bit-identical to driving
    :class:`~sftb_sim.twin_core.DiscreteTwin` and :class:`~sftb_controller.pi.PIController`
    sample by sample.  Metrics are the trapezoid rule on ``(t_k, e_k)``
    (:func:`sftb_optimizer.design.metrics.trapezoid_metrics`), as live.

``"continuous"`` (the thesis's Simulink loop)
    Continuous PI ``Kp + Ki/s``, saturation between controller and plant, error on the
    sensed signal ``e = r - (H*y + n)`` with ``n`` held over each ``period_s`` step
    (``n_k`` is the k-th draw of the same noise sequence the deployed loop uses).  The
    closed loop ``X = [plant + sensor states, integral I [V]]`` is linear in
    ``w = r - n``; over each step (``period_s / substeps``) the reference is replaced by
    its quadratic interpolant through the step's start, middle and end, and the state is
    propagated exactly with the exponential of the closed loop augmented by the quadratic's
    generator (Van Loan).  The error is known exactly at the three nodes, and the indices
    are the exact integrals of the quadratic through them (roots located, so ``|e|`` kinks
    cost nothing); every step uses its own noise value.  If the command would leave
    ``[u_min, u_max]`` anywhere the trial is re-run with such steps split into
    :data:`~sftb_optimizer.design.loop_kernels.SATURATION_SUBSTEPS` sub-steps, each
    integrated exactly with the dynamics of its mode (linear, or saturated with the chosen
    anti-windup), picked at its start.

Divergence is detected without exceptions: a trial whose error is non-finite or exceeds
``divergence_limit_pa`` stops there, reports ``stable_run = False`` and infinite metrics.

The jitted loops are in :mod:`sftb_optimizer.design.loop_kernels` (whose development note
says when to clear numba's cache), the continuous loop's matrices in
:mod:`sftb_optimizer.design.continuous_loop`.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sftb_controller.analysis.loops import DEPLOYED_LOOP, LoopModel, checked_loop
from sftb_controller.chirp import ChirpProfile, thesis_chirp
from sftb_controller.pi import PIConfig, initial_state
from sftb_optimizer.design.continuous_loop import plant_arrays, saturation_arrays, step_arrays
from sftb_optimizer.design.loop_kernels import (
    INF_METRICS,
    STATUS_DIVERGED,
    STATUS_OK,
    STATUS_SATURATES,
    continuous_batch,
    continuous_core,
    deployed_batch,
    deployed_core,
    intersample_core,
)
from sftb_optimizer.design.metrics import ErrorMetrics, trapezoid_metrics
from sftb_sim.plant import PARAMETER_NAMES, PlantParameters, discretize_zoh
from sftb_sim.sample_time import (
    last_sample_index,
    period_ns_from_s,
    period_s_from_ns,
    time_from_stamp_ns,
)
from sftb_sim.twin_core import discrete_matrices, noise_std_pa, unit_noise

__all__ = [
    "BatchSimulation",
    "DivergenceError",
    "TrialSimulation",
    "default_divergence_limit_pa",
    "intersample_metrics",
    "simulate_batch",
    "simulate_trial",
]


class DivergenceError(RuntimeError):
    """A trial diverged and the caller asked for an exception (``on_divergence="raise"``)."""


# ==============================================================================================
# Results


@dataclass(frozen=True)
class TrialSimulation:
    """One simulated chirp trial.

    Arrays are per sample ``k = 0..N`` (truncated at the divergence sample if the run
    diverged).
    """

    t_s: np.ndarray
    """Sample times ``k*period_ns*1e-9`` [s]."""
    r_pa: np.ndarray
    """Reference ``r(t_k)`` [Pa]."""
    y_measured_pa: np.ndarray
    """Sensed pressure the controller sees, load cell + noise [Pa]."""
    e_pa: np.ndarray
    """Error ``r - y_measured`` [Pa]."""
    u_v: np.ndarray
    """Saturated command [V]."""
    metrics: ErrorMetrics
    """Indices of the error (infinite when the run diverged)."""
    loop: dict[str, Any]
    """``{"model", "period_s", "delay"}`` (delay [samples], 0 for the continuous loop)."""
    stable_run: bool
    """False when the error became non-finite or exceeded the divergence limit."""
    diverged_at_s: float | None
    """Time [s] of the sample (continuous: the step start) where divergence was detected,
    None for a stable run."""
    saturated_samples: int
    """Samples whose command was clipped (continuous: steps during which it was)."""
    kp: float
    """Proportional gain [V/Pa]."""
    ki: float
    """Integral gain [V/(Pa*s)]."""
    profile: ChirpProfile = field(repr=False)
    """The reference profile."""
    params: PlantParameters = field(repr=False)
    """The plant parameters."""

    def summary(self) -> dict[str, Any]:
        """Return the scalar results (no arrays) as a JSON-ready dict."""
        return {
            "loop": self.loop,
            "kp": self.kp,
            "ki": self.ki,
            "stable_run": self.stable_run,
            "diverged_at_s": self.diverged_at_s,
            "saturated_samples": self.saturated_samples,
            "samples": int(self.t_s.size),
            "metrics": json.loads(self.metrics.to_json()),
            "profile": {
                "kind": self.profile.kind,
                "f0_hz": self.profile.f0_hz,
                "f1_hz": self.profile.f1_hz,
                "duration_s": self.profile.duration_s,
                "amplitude_pa": self.profile.amplitude_pa,
                "offset_pa": self.profile.offset_pa,
                "noise_seed": self.profile.noise_seed,
            },
            "params": self.params.as_dict(),
        }

    def to_json(self) -> str:
        """Return :meth:`summary` as a JSON string."""
        return json.dumps(self.summary())


@dataclass(frozen=True)
class BatchSimulation:
    """Indices of many trials (one per plant / gain pair), arrays of shape (n,)."""

    iae: np.ndarray
    """Integral of ``|e|`` [Pa*s] (inf for diverged runs)."""
    ise: np.ndarray
    """Integral of ``e**2`` [Pa^2*s]."""
    itae: np.ndarray
    """Integral of ``t*|e|`` [Pa*s^2]."""
    itse: np.ndarray
    """Integral of ``t*e**2`` [Pa^2*s^2]."""
    max_abs_error_pa: np.ndarray
    """Largest ``|e|`` [Pa]."""
    stable_run: np.ndarray
    """Boolean: the run did not diverge."""
    saturated_samples: np.ndarray
    """Samples (continuous: steps) with a clipped command."""
    samples: int
    """Samples per trial (``N + 1``)."""
    loop: dict[str, Any]
    """``{"model", "period_s", "delay"}``."""

    def __len__(self) -> int:
        return int(self.iae.size)

    def metrics(self, i: int) -> ErrorMetrics:
        """Indices of trial ``i`` as :class:`~sftb_optimizer.design.metrics.ErrorMetrics`."""
        return ErrorMetrics(
            float(self.iae[i]),
            float(self.ise[i]),
            float(self.itae[i]),
            float(self.itse[i]),
            float(self.max_abs_error_pa[i]),
            self.samples,
        )


# ==============================================================================================
# Public API


def default_divergence_limit_pa(profile: ChirpProfile) -> float:
    """Error magnitude [Pa] above which a trial counts as diverged.

    Parameters
    ----------
    profile : ChirpProfile
        The trial's reference.

    Returns
    -------
    float
        ``100 * (|offset| + |amplitude|)``, at least 1e4 Pa: an error a hundred times the
        reference is a failed loop.  Unstable loops reach it even when the command
        saturates (the thesis gains in the deployed loop settle into a saturated
        oscillation of ~450 times the amplitude); float overflow is far above.
    """
    return max(1e4, 100.0 * (abs(profile.offset_pa) + abs(profile.amplitude_pa)))


def _signals(
    profile: ChirpProfile, period_ns: int, substeps: int, continuous: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample times [s], unit noise and reference nodes [Pa] of a trial (read-only arrays).

    The reference nodes are the samples (deployed) or the points ``i*h/2`` with
    ``h = period / substeps`` (continuous).  Profiles without callables are cached, since
    optimisers repeat the same trial.
    """
    if profile.frequency_fn is None and profile.phase_fn is None:
        return _cached_signals(profile, period_ns, substeps, continuous)
    return _compute_signals(profile, period_ns, substeps, continuous)


def _compute_signals(
    profile: ChirpProfile, period_ns: int, substeps: int, continuous: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    last = last_sample_index(profile.duration_s, period_ns)
    t = time_from_stamp_ns(np.arange(last + 1, dtype=np.int64) * period_ns)
    noise_unit = unit_noise(profile.noise_seed, last + 1)
    if continuous:
        stamps = np.arange(2 * substeps * last + 1, dtype=np.int64) * period_ns
        r_nodes = profile.evaluate(stamps / (2 * substeps) * 1e-9)
    else:
        r_nodes = profile.evaluate(t)
    for v in (t, noise_unit, r_nodes):
        v.flags.writeable = False
    return t, noise_unit, r_nodes


_cached_signals = functools.lru_cache(maxsize=16)(_compute_signals)

#: :func:`~sftb_sim.twin_core.discrete_matrices` per (plant, period): an optimiser's
#: gradient stencil simulates each plant with several gain pairs, and the matrices (model
#: and expm) cost about as much as the trial itself. The kernels never write them.
_discrete_matrices = functools.lru_cache(maxsize=256)(discrete_matrices)


@dataclass(frozen=True)
class _Setup:
    """Validated options and signals shared by :func:`simulate_trial` and
    :func:`simulate_batch`."""

    loop: str
    profile: ChirpProfile
    period_ns: int
    delay: int
    substeps: int
    limit: float
    t: np.ndarray
    noise_unit: np.ndarray
    r_nodes: np.ndarray

    @property
    def period_s(self) -> float:
        """Period [s] of the samples (deployed: controller; continuous: noise hold)."""
        return period_s_from_ns(self.period_ns)

    @property
    def step_s(self) -> float:
        """Propagation step of the continuous loop [s]."""
        return self.period_s / self.substeps

    @property
    def r(self) -> np.ndarray:
        """Reference at the samples [Pa]."""
        return self.r_nodes[:: 2 * self.substeps] if self.loop == "continuous" else self.r_nodes

    @property
    def description(self) -> dict[str, Any]:
        """The loop description of the results."""
        return {"model": self.loop, "period_s": self.period_s, "delay": self.delay}


def _setup(
    loop: LoopModel,
    profile: ChirpProfile | None,
    substeps: int,
    divergence_limit_pa: float | None,
) -> _Setup:
    period_s = checked_loop(loop).period_s
    profile = thesis_chirp() if profile is None else profile
    period_ns = period_ns_from_s(period_s)
    continuous = loop.kind == "continuous"
    if isinstance(substeps, bool) or int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps: must be an integer >= 1 (got {substeps!r})")
    if last_sample_index(profile.duration_s, period_ns) < 1:
        raise ValueError(
            f"period_s: must be at most duration_s = {profile.duration_s!r} (got {period_s!r})"
        )
    limit = (
        default_divergence_limit_pa(profile) if divergence_limit_pa is None else divergence_limit_pa
    )
    if not 0.0 < limit < math.inf:
        raise ValueError(f"divergence_limit_pa: must be finite and > 0 (got {limit!r})")
    substeps = int(substeps) if continuous else 1
    signals = _signals(profile, period_ns, substeps, continuous)
    return _Setup(loop.kind, profile, period_ns, loop.delay, substeps, float(limit), *signals)


def _pi_configs(
    kp: np.ndarray, ki: np.ndarray, setup: _Setup, options: dict[str, Any]
) -> list[PIConfig]:
    """Validated PI configurations (the continuous loop reads the same fields)."""
    return [
        PIConfig(kp=float(p), ki=float(i), period_s=setup.period_s, **options)
        for p, i in zip(kp, ki, strict=True)
    ]


def _run_continuous(
    params: PlantParameters,
    cfg: PIConfig,
    setup: _Setup,
    records: tuple[np.ndarray, np.ndarray, np.ndarray],
    step: tuple[np.ndarray, ...] | None = None,
) -> tuple:
    """One continuous trial: the linear pass, then the saturation pass if the command clips."""
    a, b, c = plant_arrays([params])
    h = setup.step_s
    if step is None:
        arrays = step_arrays(a, b, c, np.array([cfg.kp]), np.array([cfg.ki]), h)
        step = tuple(v[0] for v in arrays)
    scalars = (cfg.kp, cfg.u_min_v, cfg.u_max_v, h, setup.limit, noise_std_pa(params))
    args = (scalars, setup.substeps, cfg.anti_windup == "conditional", setup.r_nodes)
    empty = (np.zeros((0, 1, 1)), np.zeros((0, 1, 3)), np.zeros((0, 1)), np.zeros((0, 1)))
    result = continuous_core(step, empty, *args, setup.noise_unit, records)
    if result[0] == STATUS_SATURATES:
        sub = saturation_arrays(a[0], b[0], c[0], cfg, h)
        result = continuous_core(step, sub, *args, setup.noise_unit, records)
    return result


def simulate_trial(
    params: PlantParameters,
    kp: float,
    ki: float,
    profile: ChirpProfile | None = None,
    loop: LoopModel = DEPLOYED_LOOP,
    *,
    u_min: float = -10.0,
    u_max: float = 10.0,
    anti_windup: str = "none",
    tracking_time_s: float | None = None,
    substeps: int = 1,
    divergence_limit_pa: float | None = None,
    on_divergence: str = "flag",
) -> TrialSimulation:
    """Simulate one chirp trial of the closed loop.

    Parameters
    ----------
    params : PlantParameters
        Plant, load cell and noise variance.
    kp : float
        Proportional gain [V/Pa].
    ki : float
        Integral gain [V/(Pa*s)].
    profile : ChirpProfile, optional
        Reference and noise seed; default :func:`~sftb_controller.chirp.thesis_chirp`.
    loop : LoopModel
        Loop model (see the module docstring).  Its period is the controller's on the
        deployed loop and the noise hold and record period on the continuous one; its delay
        counts on the deployed loop.
    u_min, u_max : float
        Command limits [V].
    anti_windup : str
        ``"none"``, ``"conditional"`` or ``"back_calculation"`` (see
        :mod:`sftb_controller.pi`); the continuous loop uses the continuous analogue.
    tracking_time_s : float, optional
        Back-calculation tracking time [s] (default ``Kp/Ki``).
    substeps : int
        Continuous: propagation steps per noise hold (1 is exact to < 0.05 % in IAE).
    divergence_limit_pa : float, optional
        Error magnitude [Pa] treated as divergence; default
        :func:`default_divergence_limit_pa`.
    on_divergence : {"flag", "raise"}
        Report a diverged run with ``stable_run = False``, or raise
        :class:`DivergenceError`.

    Returns
    -------
    TrialSimulation
        Samples, metrics and loop description.

    Raises
    ------
    ValueError, sftb_controller.pi.PIConfigError
        On invalid options.
    DivergenceError
        If the run diverges and ``on_divergence == "raise"``.
    """
    if on_divergence not in ("flag", "raise"):
        raise ValueError(f"on_divergence: must be 'flag' or 'raise' (got {on_divergence!r})")
    setup = _setup(loop, profile, substeps, divergence_limit_pa)
    options = {"u_min_v": u_min, "u_max_v": u_max, "anti_windup": anti_windup}
    (cfg,) = _pi_configs([kp], [ki], setup, {**options, "tracking_time_s": tracking_time_s})
    size = setup.t.size
    records = (np.empty(size), np.empty(size), np.empty(size))  # filled up to `done`
    if setup.loop == "deployed":
        done, diverged, saturated = deployed_core(
            _discrete_matrices(params, setup.period_s),
            setup.delay,
            cfg.kernel_array(),
            initial_state(),
            setup.r_nodes,
            setup.noise_unit,
            noise_std_pa(params),
            setup.limit,
            records,
        )
        values = INF_METRICS if diverged else trapezoid_metrics(setup.t, records[1])
    else:
        status, steps, *integrals, saturated = _run_continuous(params, cfg, setup, records)
        diverged = status == STATUS_DIVERGED
        done = (steps - 1) // setup.substeps + 1 if diverged else size
        values = INF_METRICS if diverged else tuple(integrals)
    result = TrialSimulation(
        t_s=setup.t[:done],
        r_pa=setup.r[:done],
        y_measured_pa=records[0][:done],
        e_pa=records[1][:done],
        u_v=records[2][:done],
        metrics=ErrorMetrics(*values, samples=int(done)),
        loop=setup.description,
        stable_run=not diverged,
        diverged_at_s=float(setup.t[done - 1]) if diverged else None,
        saturated_samples=int(saturated),
        kp=cfg.kp,
        ki=cfg.ki,
        profile=setup.profile,
        params=params,
    )
    if diverged and on_divergence == "raise":
        raise DivergenceError(
            f"trial diverged at t = {result.diverged_at_s} s ({setup.loop} loop, "
            f"kp = {cfg.kp!r}, ki = {cfg.ki!r})"
        )
    return result


def intersample_metrics(trial: TrialSimulation, points_per_sample: int = 10) -> ErrorMetrics:
    """Indices of a deployed trial's error evaluated between the samples.

    DESIGN.md: a design whose inter-sample IAE differs from the sampled IAE by more than
    5 % exploits aliasing and is flagged.  The plant is propagated exactly between samples
    under the held command; the reference is evaluated on the fine grid and the sample's
    noise is held, so the fine grid reproduces every sample's error exactly; indices by the
    trapezoid rule on the fine grid.

    Parameters
    ----------
    trial : TrialSimulation
        A deployed trial from :func:`simulate_trial`.
    points_per_sample : int
        Grid points per controller period (>= 2).

    Returns
    -------
    ErrorMetrics
        Fine-grid indices (infinite if the trial diverged).

    Raises
    ------
    ValueError
        For a continuous trial or ``points_per_sample < 2``.
    """
    if trial.loop["model"] != "deployed":
        raise ValueError("trial: inter-sample metrics are for deployed trials")
    if isinstance(points_per_sample, bool) or int(points_per_sample) != points_per_sample:
        raise ValueError(f"points_per_sample: must be an integer (got {points_per_sample!r})")
    m = int(points_per_sample)
    if m < 2:
        raise ValueError(f"points_per_sample: must be >= 2 (got {m})")
    samples = trial.t_s.size
    if not trial.stable_run:
        return ErrorMetrics(*INF_METRICS, samples=(samples - 1) * m + 1)
    period_ns = period_ns_from_s(trial.loop["period_s"])
    delay = trial.loop["delay"]
    applied = np.concatenate([np.zeros(delay), trial.u_v])[:samples]
    model = trial.params.plant_with_sensor()
    subs = [discretize_zoh(model, period_s_from_ns(period_ns) * s / m) for s in range(1, m)]
    sub_ad_t = np.ascontiguousarray(np.stack([ad.T for ad, _ in subs]))
    sub_bd = np.ascontiguousarray(np.stack([bd[:, 0] for _, bd in subs]))
    t_fine = np.arange((samples - 1) * m + 1, dtype=np.int64) * period_ns / m * 1e-9
    r_fine = trial.profile.evaluate(t_fine)
    noise = noise_std_pa(trial.params) * unit_noise(trial.profile.noise_seed, samples)
    e_fine = np.empty(t_fine.size)
    plant = discrete_matrices(trial.params, trial.loop["period_s"])
    intersample_core(plant, sub_ad_t, sub_bd, applied, r_fine, noise, e_fine)
    return ErrorMetrics(*trapezoid_metrics(t_fine, e_fine), samples=int(t_fine.size))


def _as_parameter_list(
    params: Sequence[PlantParameters] | np.ndarray, base: PlantParameters | None
) -> list[PlantParameters]:
    if isinstance(params, np.ndarray):
        values = np.atleast_2d(np.asarray(params, dtype=np.float64))
        if values.ndim != 2 or values.shape[1] != len(PARAMETER_NAMES):
            raise ValueError(
                f"params: an array must have shape (n, {len(PARAMETER_NAMES)}) with columns "
                f"{PARAMETER_NAMES} (got {values.shape})"
            )
        base = PlantParameters() if base is None else base
        return [
            base.replace(**dict(zip(PARAMETER_NAMES, map(float, row), strict=True)))
            for row in values
        ]
    out = [params] if isinstance(params, PlantParameters) else list(params)
    if not out or not all(isinstance(p, PlantParameters) for p in out):
        raise ValueError(
            "params: must be PlantParameters, a non-empty sequence of them or an (n, 12) array"
        )
    return out


def _broadcast_gains(
    plants: list[PlantParameters], kp: float | np.ndarray, ki: float | np.ndarray
) -> tuple[list[PlantParameters], np.ndarray, np.ndarray]:
    kp_arr = np.atleast_1d(np.asarray(kp, dtype=np.float64)).ravel()
    ki_arr = np.atleast_1d(np.asarray(ki, dtype=np.float64)).ravel()
    count = max(len(plants), kp_arr.size, ki_arr.size)
    if len(plants) == 1:
        plants = plants * count
    try:
        kp_arr, ki_arr = (np.broadcast_to(v, (count,)).copy() for v in (kp_arr, ki_arr))
    except ValueError:
        raise ValueError(
            f"kp, ki: must be scalars or have one value per trial ({count}); got "
            f"{kp_arr.size} and {ki_arr.size}"
        ) from None
    if len(plants) != count:
        raise ValueError(f"params: {len(plants)} plants for {count} gain pairs")
    return plants, kp_arr, ki_arr


def simulate_batch(
    params: PlantParameters | Sequence[PlantParameters] | np.ndarray,
    kp: float | np.ndarray,
    ki: float | np.ndarray,
    profile: ChirpProfile | None = None,
    loop: LoopModel = DEPLOYED_LOOP,
    *,
    u_min: float = -10.0,
    u_max: float = 10.0,
    anti_windup: str = "none",
    tracking_time_s: float | None = None,
    substeps: int = 1,
    divergence_limit_pa: float | None = None,
    base: PlantParameters | None = None,
) -> BatchSimulation:
    """Simulate the same trial for many plants and/or gain pairs, in parallel.

    Each trial's metrics equal those of :func:`simulate_trial` for it (the same kernels);
    all trials share the reference and the noise draws (scaled by each plant's noise
    standard deviation).

    Parameters
    ----------
    params : PlantParameters, sequence of PlantParameters or numpy.ndarray
        The plants, or an array of shape (n, 12) of the mechanical parameters in the order
        of :data:`sftb_sim.plant.PARAMETER_NAMES` (other fields from ``base``).  A single
        plant is paired with every gain pair.
    kp, ki : float or numpy.ndarray
        Gains [V/Pa], [V/(Pa*s)]: scalars or one value per trial.
    profile, loop, u_min, u_max, anti_windup, tracking_time_s, substeps, divergence_limit_pa
        As in :func:`simulate_trial`.
    base : PlantParameters, optional
        Source of the fields not in an array ``params`` (default nominal).

    Returns
    -------
    BatchSimulation
        Metrics, stability and saturation counts per trial.

    Raises
    ------
    ValueError, sftb_controller.pi.PIConfigError
        On invalid options or mismatched sizes.
    """
    setup = _setup(loop, profile, substeps, divergence_limit_pa)
    plants, kp_arr, ki_arr = _broadcast_gains(_as_parameter_list(params, base), kp, ki)
    options = {"u_min_v": u_min, "u_max_v": u_max, "anti_windup": anti_windup}
    cfgs = _pi_configs(kp_arr, ki_arr, setup, {**options, "tracking_time_s": tracking_time_s})
    noise_std = np.array([noise_std_pa(p) for p in plants])
    out = np.zeros((len(plants), 7))
    if setup.loop == "deployed":
        mats = [_discrete_matrices(p, setup.period_s) for p in plants]
        ad_t, bd, c = (np.stack([m[i] for m in mats]) for i in range(3))
        cfg_arr = np.stack([cfg.kernel_array() for cfg in cfgs])
        deployed_batch(
            ad_t,
            bd,
            c,
            setup.delay,
            cfg_arr,
            initial_state(),
            setup.t,
            setup.r_nodes,
            setup.noise_unit,
            noise_std,
            setup.limit,
            out,
        )
    else:
        a, b, c = plant_arrays(plants)
        arrays = step_arrays(a, b, c, kp_arr, ki_arr, setup.step_s)
        scalars = (u_min, u_max, setup.step_s, setup.limit)
        continuous_batch(
            *arrays,
            kp_arr,
            noise_std,
            scalars,
            setup.substeps,
            setup.r_nodes,
            setup.noise_unit,
            out,
        )
        no_records = (np.zeros(0),) * 3
        for i in np.flatnonzero(out[:, 5] == STATUS_SATURATES):
            step = tuple(v[i] for v in arrays)
            status, _, *integrals, saturated = _run_continuous(
                plants[i], cfgs[i], setup, no_records, step
            )
            out[i] = (*integrals, status, saturated)
    stable = out[:, 5] == STATUS_OK
    out[~stable, :5] = math.inf
    return BatchSimulation(
        iae=out[:, 0].copy(),
        ise=out[:, 1].copy(),
        itae=out[:, 2].copy(),
        itse=out[:, 3].copy(),
        max_abs_error_pa=out[:, 4].copy(),
        stable_run=stable,
        saturated_samples=out[:, 6].astype(np.int64),
        samples=int(setup.t.size),
        loop=setup.description,
    )
