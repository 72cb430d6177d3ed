"""Disturbance-rejection trial of a chain rig such as the RFTB (pure).

The RFTB holds a constant pressure while the sample passes through the nip (thesis, Chapter 3:
"the major performance goal of this system was therefore disturbance rejection in the steady
state"), so its trial replaces the SFTB's chirp: hold the reference ``r`` [Pa] from ``t = 0``
(from rest), let the sample enter the nip (a step input of the description) and the roller
turn (a periodic input at its rotation rate), and score how each channel's loop rejects them.

Loop (per channel, as deployed, the same sampled loop as the SFTB's; DESIGN.md "Time"): at
each sample ``k = 0..N`` (``t_k = k*period_ns*1e-9``, ``N = last_sample_index(T, period_ns)``)::

    y_k = twin.measure();  e_k = r - y_k;  u_k = PIController.step(e_k);  twin.apply(u_k)

with :class:`sftb_sim.chain.ChainTwin` (zero-order hold at ``period_s``, ``delay`` samples of
command delay, disturbances exact between samples, seeded noise) and the project's PI law
(:class:`sftb_controller.pi.PIController`). Channel ``i`` uses the noise seed
:func:`sftb_sim.chain.channel_noise_seed` ``(noise_seed, i)``; the channels are independent
(the thesis neglects their interaction) and see the same disturbance signals.

Metrics of a channel (:func:`disturbance_metrics`), with the *event* at ``t_e``, the first sample
at or after the earliest step input (the start of the trial if there is none), the band
``b = band_fraction * |r|`` (default 2 % of the reference) and the *steady window*, the trial's
last ``W`` seconds (``W`` = one revolution ``60/rpm`` of the slowest turning periodic input, so
that it averages out; ``settle_window_s`` when nothing turns)::

    steady_state_error_pa  = mean of e_k over the steady window (signed)
    steady_std_pa          = standard deviation of e_k over the steady window (noise and
                             the periodic residual)
    rotation_amplitude_pa  = amplitude of the error's component at the rotation rate w over
                             the steady window, (2/M)|sum_k e_k exp(-j w t_k)| (None when
                             nothing turns)
    peak_deviation_pa      = max |e_k| over t_k >= t_e
    recovery_time_s        = t_j - t_e, j the first sample >= t_e from which |e_k| <= b holds to
                             the end of the trial (0 if it never leaves the band, inf if it is
                             outside the band at the last sample)

plus the trapezoid IAE/ISE/ITAE/ITSE of the whole trial
(:func:`sftb_optimizer.design.metrics.error_metrics`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from sftb_controller.pi import PIConfig, PIController
from sftb_optimizer.design.metrics import ErrorMetrics, error_metrics
from sftb_sim.chain import (
    ChainDescription,
    ChainModel,
    ChainTwin,
    DisturbanceSignal,
    PeriodicDisturbance,
    StepDisturbance,
    channel_noise_seed,
    fill_signal_msg,
    signals_from_msgs,
)
from sftb_sim.contracts import DEFAULT_DELAY, DEFAULT_PERIOD_S
from sftb_sim.sample_time import last_sample_index, period_ns_from_s, period_s_from_ns

__all__ = [
    "DIVERGENCE_FACTOR",
    "ChannelTrial",
    "DisturbanceMetrics",
    "DisturbanceTrial",
    "DisturbanceTrialResult",
    "disturbance_metrics",
    "simulate_channel",
    "simulate_disturbance_trial",
]

DIVERGENCE_FACTOR = 100.0
"""A run whose ``|e|`` exceeds this many times ``|r|`` is stopped as diverged."""


@dataclass(frozen=True)
class DisturbanceTrial:
    """A disturbance-rejection trial: constant reference, disturbance signals, scoring rules.

    Parameters
    ----------
    reference_pa
        Constant pressure reference [Pa], finite and > 0, held from ``t = 0``.
    duration_s
        Trial duration T [s], > 0.
    signals
        Disturbance signals by input name of the description (absent inputs stay at zero).
    noise_seed
        Seed of the sensor noise (channel ``i`` uses ``channel_noise_seed(noise_seed, i)``).
    band_fraction
        Recovery band as a fraction of ``|reference_pa|``, in (0, 1).
    settle_window_s
        Steady window [s] when no periodic input turns.

    Raises
    ------
    ValueError
        If a value breaks its rule, or the steady window does not fit after the event.
    """

    reference_pa: float
    duration_s: float
    signals: dict[str, DisturbanceSignal] = field(default_factory=dict)
    noise_seed: int = 0
    band_fraction: float = 0.02
    settle_window_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("reference_pa", "duration_s", "band_fraction", "settle_window_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name}: must be a real number (got {value!r})")
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name}: must be finite and > 0 (got {value!r})")
            object.__setattr__(self, name, float(value))
        if not self.band_fraction < 1.0:
            raise ValueError(f"band_fraction: must be < 1 (got {self.band_fraction!r})")
        if isinstance(self.noise_seed, bool) or not 0 <= int(self.noise_seed) < 2**32:
            raise ValueError(
                f"noise_seed: must be an integer in [0, 2**32) (got {self.noise_seed!r})"
            )
        for name, signal in self.signals.items():
            if not isinstance(signal, StepDisturbance | PeriodicDisturbance):
                raise ValueError(f"signals[{name!r}]: not a disturbance signal ({signal!r})")
        object.__setattr__(self, "signals", dict(self.signals))
        if self.event_time_s + self.window_s > self.duration_s:
            raise ValueError(
                f"duration_s: {self.duration_s:g} s leaves no steady window of {self.window_s:g} s "
                f"after the event at {self.event_time_s:g} s"
            )

    @classmethod
    def nominal(cls, description: ChainDescription, **changes: Any) -> DisturbanceTrial:
        """The description's nominal trial (its ``trial`` section and nominal signals).

        Parameters
        ----------
        description
            A description with a ``trial`` section.
        **changes
            Fields to override.

        Returns
        -------
        DisturbanceTrial

        Raises
        ------
        ValueError
            If the description has no ``trial`` section and ``changes`` do not fill it in.
        """
        values = {**description.trial, "signals": description.nominal_disturbances(), **changes}
        missing = [k for k in ("reference_pa", "duration_s") if k not in values]
        if missing:
            raise ValueError(f"{description.name}: no 'trial' section: give {', '.join(missing)}")
        return cls(**values)

    @property
    def event_time_s(self) -> float:
        """Time [s] of the earliest step input (the sample entering), 0 if there is none."""
        steps = [s.time_s for s in self.signals.values() if isinstance(s, StepDisturbance)]
        return min(steps, default=0.0)

    @property
    def rotation_rad_s(self) -> float | None:
        """Rotation rate [rad/s] of the slowest turning periodic input (None if none turns)."""
        rates = [
            s.omega_rad_s
            for s in self.signals.values()
            if isinstance(s, PeriodicDisturbance) and s.rpm > 0.0
        ]
        return min(rates, default=None)

    @property
    def window_s(self) -> float:
        """Steady window [s]: one revolution at :attr:`rotation_rad_s`, else
        ``settle_window_s``."""
        rate = self.rotation_rad_s
        return self.settle_window_s if rate is None else 2.0 * math.pi / rate

    @classmethod
    def from_msg(cls, msg: Any, description: ChainDescription) -> DisturbanceTrial:
        """A trial from an ``sftb_msgs/DisturbanceProfile``-like object, checked against the rig.

        Every field that is given is applied, whatever else is given: ``duration_s`` 0 means
        the description's nominal trial (its ``trial`` section and nominal signals) with the
        given parts replacing its own (a non-zero ``reference_pa``, ``band_fraction`` or
        ``settle_window_s``; each listed signal replaces the nominal signal of its input, the
        other inputs keep theirs). A non-zero ``duration_s`` gives an explicit trial: only the
        listed signals act (the other inputs stay at zero); ``reference_pa`` 0 is then the
        nominal reference. Signals are checked against the description's inputs (name, kind,
        ``max_rpm``) before anything is built.

        Parameters
        ----------
        msg
            Anything with ``reference_pa`` [Pa], ``duration_s`` [s], ``noise_seed``,
            ``band_fraction`` and ``settle_window_s`` [s] (0: the nominal value or the
            default) and ``signals`` (``sftb_msgs/DisturbanceSignal``-like, see
            :func:`sftb_sim.chain.signal_from_msg`).
        description
            The rig's description (its inputs and its nominal trial).

        Returns
        -------
        DisturbanceTrial

        Raises
        ------
        ValueError
            If a value breaks its rule (:class:`sftb_sim.chain.DescriptionError` for signals:
            an input the description does not have, the wrong kind, an rpm above ``max_rpm``).
        """
        signals = description.check_signals(signals_from_msgs(msg.signals))
        changes: dict[str, Any] = {"noise_seed": int(msg.noise_seed)}
        for name in ("reference_pa", "band_fraction", "settle_window_s"):
            if getattr(msg, name) != 0.0:
                changes[name] = getattr(msg, name)
        if msg.duration_s == 0.0:
            signals = {**description.nominal_disturbances(), **signals}
        else:
            changes["duration_s"] = msg.duration_s
            if "reference_pa" not in changes:
                if "reference_pa" not in description.trial:
                    raise ValueError(
                        f"reference_pa: give one > 0 ({description.name} has no nominal trial)"
                    )
                changes["reference_pa"] = description.trial["reference_pa"]
            return cls(**changes, signals=signals)
        return cls.nominal(description, signals=signals, **changes)

    def fill_msg(self, msg: Any, signal_type: type) -> Any:
        """Write the trial into an ``sftb_msgs/DisturbanceProfile``-like object.

        Parameters
        ----------
        msg
            Target with the attributes listed in :meth:`from_msg`.
        signal_type
            Class of the signal elements (``sftb_msgs.msg.DisturbanceSignal``).

        Returns
        -------
        Any
            ``msg``, filled.
        """
        msg.reference_pa, msg.duration_s = self.reference_pa, self.duration_s
        msg.noise_seed = self.noise_seed
        msg.band_fraction, msg.settle_window_s = self.band_fraction, self.settle_window_s
        msg.signals = [fill_signal_msg(n, s, signal_type()) for n, s in self.signals.items()]
        return msg

    def to_json(self) -> dict[str, Any]:
        """JSON-ready description of the trial (signals with their kind)."""
        out = asdict(self)
        out["signals"] = {
            name: {"kind": "step" if isinstance(s, StepDisturbance) else "periodic", **asdict(s)}
            for name, s in self.signals.items()
        }
        return out


@dataclass(frozen=True)
class DisturbanceMetrics:
    """Disturbance-rejection figures of one channel (definitions in the module docstring)."""

    steady_state_error_pa: float
    """Mean error over the steady window [Pa] (signed, ``r - y``)."""
    steady_std_pa: float
    """Standard deviation of the error over the steady window [Pa]."""
    rotation_amplitude_pa: float | None
    """Amplitude of the error at the rotation rate over the steady window [Pa] (None if
    nothing turns)."""
    peak_deviation_pa: float
    """Largest ``|e|`` from the event on [Pa]."""
    recovery_time_s: float
    """Time [s] from the event until ``|e|`` stays within the band (inf: not recovered)."""
    band_pa: float
    """The recovery band [Pa]."""
    event_time_s: float
    """Sample time of the event [s]."""
    window_s: float
    """Length of the steady window [s] (``samples * period``)."""

    def to_json(self) -> dict[str, float | None]:
        """The figures as a dict, non-finite values as None."""
        return {
            k: (v if v is not None and math.isfinite(v) else None) for k, v in asdict(self).items()
        }


def disturbance_metrics(
    t_s: np.ndarray,
    e_pa: np.ndarray,
    reference_pa: float,
    event_time_s: float,
    window_s: float,
    band_fraction: float = 0.02,
    rotation_rad_s: float | None = None,
) -> DisturbanceMetrics:
    """Score an error record of a disturbance-rejection trial.

    Parameters
    ----------
    t_s
        Sample times [s], uniformly spaced, starting at 0.
    e_pa
        Errors ``r - y`` [Pa] at those times.
    reference_pa
        The constant reference [Pa].
    event_time_s
        Time [s] of the event; scored from the first sample at or after it.
    window_s
        Steady window [s] at the end of the record: its last ``round(window_s / period)``
        samples (at least one).
    band_fraction
        Recovery band as a fraction of ``|reference_pa|``.
    rotation_rad_s
        Rotation rate [rad/s] whose error component to measure (None: nothing turns).

    Returns
    -------
    DisturbanceMetrics

    Raises
    ------
    ValueError
        If the arrays differ in shape, have fewer than two samples, or the event lies after
        the last sample.
    """
    t = np.asarray(t_s, dtype=np.float64)
    e = np.asarray(e_pa, dtype=np.float64)
    if t.ndim != 1 or t.shape != e.shape or t.size < 2:
        raise ValueError(
            f"t_s, e_pa: need equal 1-D records of >= 2 samples ({t.shape}, {e.shape})"
        )
    period = (t[-1] - t[0]) / (t.size - 1)
    event = int(np.searchsorted(t, event_time_s - 1e-3 * period))
    if event >= t.size:
        raise ValueError(f"event_time_s: {event_time_s!r} s lies after the last sample")
    size = max(1, round(window_s / period))
    window = e[-size:]
    rotation = None
    if rotation_rad_s is not None:
        phasor = np.exp(-1j * rotation_rad_s * t[-size:])
        rotation = float(2.0 / size * abs(window @ phasor))
    band = band_fraction * abs(reference_pa)
    after = np.abs(e[event:])
    outside = np.flatnonzero(after > band)
    if outside.size == 0:
        recovery = 0.0
    elif outside[-1] == after.size - 1:
        recovery = math.inf
    else:
        recovery = float(t[event + outside[-1] + 1] - t[event])
    return DisturbanceMetrics(
        steady_state_error_pa=float(np.mean(window)),
        steady_std_pa=float(np.std(window)),
        rotation_amplitude_pa=rotation,
        peak_deviation_pa=float(after.max()),
        recovery_time_s=recovery,
        band_pa=band,
        event_time_s=float(t[event]),
        window_s=float(window.size * period),
    )


@dataclass(frozen=True)
class ChannelTrial:
    """One channel of a simulated disturbance-rejection trial (arrays per sample k = 0..N,
    cut at the divergence sample if the run diverged)."""

    channel: str
    t_s: np.ndarray = field(repr=False)
    """Sample times [s]."""
    r_pa: np.ndarray = field(repr=False)
    """Reference [Pa]."""
    y_measured_pa: np.ndarray = field(repr=False)
    """Sensed pressure the controller sees, load cell + noise [Pa]."""
    e_pa: np.ndarray = field(repr=False)
    """Error ``r - y`` [Pa]."""
    u_v: np.ndarray = field(repr=False)
    """Saturated command [V]."""
    metrics: DisturbanceMetrics | None
    """Disturbance-rejection figures (None when the run diverged)."""
    errors: ErrorMetrics
    """Trapezoid indices of the error over the trial (infinite when diverged)."""
    stable_run: bool
    """False when ``|e|`` exceeded ``DIVERGENCE_FACTOR * |r|`` or became non-finite."""
    saturated_samples: int
    """Samples whose command was clipped."""
    kp: float
    """Proportional gain [V/Pa]."""
    ki: float
    """Integral gain [V/(Pa*s)]."""
    noise_seed: int
    """Noise seed of this channel."""
    values: dict[str, float] = field(repr=False)
    """The channel's plant parameters."""

    def summary(self) -> dict[str, Any]:
        """Scalar results as a JSON-ready dict."""
        return {
            "channel": self.channel,
            "stable_run": self.stable_run,
            "kp": self.kp,
            "ki": self.ki,
            "noise_seed": self.noise_seed,
            "samples": int(self.t_s.size),
            "saturated_samples": self.saturated_samples,
            "metrics": None if self.metrics is None else self.metrics.to_json(),
            "errors": json.loads(self.errors.to_json()),
            "values": dict(self.values),
        }


@dataclass(frozen=True)
class DisturbanceTrialResult:
    """A disturbance-rejection trial of every channel."""

    trial: DisturbanceTrial
    channels: dict[str, ChannelTrial]
    loop: dict[str, Any]
    """``{"model": "deployed", "period_s", "delay"}``."""
    model: str
    """Name of the plant description."""

    def summary(self) -> dict[str, Any]:
        """Scalar results of the trial and of every channel, JSON-ready."""
        return {
            "model": self.model,
            "loop": self.loop,
            "trial": self.trial.to_json(),
            "channels": {name: ch.summary() for name, ch in self.channels.items()},
        }

    def to_json(self) -> str:
        """:meth:`summary` as a JSON string."""
        return json.dumps(self.summary())


def simulate_channel(
    model: ChainModel,
    config: PIConfig,
    trial: DisturbanceTrial,
    *,
    delay: int = DEFAULT_DELAY,
    noise_seed: int | None = None,
    channel: str = "",
) -> ChannelTrial:
    """Simulate one channel of a disturbance-rejection trial (see the module docstring).

    Parameters
    ----------
    model
        The channel's plant.
    config
        The PI law; its ``period_s`` is the controller period.
    trial
        Reference, signals, scoring rules.
    delay
        Command delay [samples].
    noise_seed
        Noise seed of the channel (default ``trial.noise_seed``).
    channel
        Name of the channel (for the result).

    Returns
    -------
    ChannelTrial
    """
    seed = trial.noise_seed if noise_seed is None else int(noise_seed)
    twin = ChainTwin(model, config.period_s, delay, seed, trial.signals)
    controller = PIController(config)
    samples = last_sample_index(trial.duration_s, twin.period_ns) + 1
    records = np.zeros((4, samples))  # t, y, e, u
    limit = DIVERGENCE_FACTOR * abs(trial.reference_pa)
    saturated = 0
    done = samples
    for k in range(samples):
        y = twin.measure()
        e = trial.reference_pa - y
        records[:3, k] = twin.time_s, y, e
        if not abs(e) <= limit:
            done = k + 1
            break
        step = controller.step(e)
        records[3, k] = step.command
        saturated += step.saturated
        twin.apply(step.command)
    t, y, e, u = records[:, :done]
    stable = done == samples
    return ChannelTrial(
        channel=channel,
        t_s=t,
        r_pa=np.full(done, trial.reference_pa),
        y_measured_pa=y,
        e_pa=e,
        u_v=u,
        metrics=(
            disturbance_metrics(
                t,
                e,
                trial.reference_pa,
                trial.event_time_s,
                trial.window_s,
                trial.band_fraction,
                trial.rotation_rad_s,
            )
            if stable
            else None
        ),
        errors=(
            error_metrics(t, e)
            if stable
            else ErrorMetrics(math.inf, math.inf, math.inf, math.inf, math.inf, done)
        ),
        stable_run=stable,
        saturated_samples=int(saturated),
        kp=config.kp,
        ki=config.ki,
        noise_seed=seed,
        values=dict(model.values),
    )


def _per_channel(name: str, value: Any, channels: tuple[str, ...]) -> dict[str, Any]:
    if isinstance(value, Mapping):
        missing = [c for c in channels if c not in value]
        unknown = sorted(set(value) - set(channels))
        if missing or unknown:
            raise ValueError(
                f"{name}: needs exactly the channels {', '.join(channels)} "
                f"(missing {missing}, unknown {unknown})"
            )
        return dict(value)
    return dict.fromkeys(channels, value)


def simulate_disturbance_trial(
    plant: ChainDescription | Mapping[str, ChainModel],
    kp: float | Mapping[str, float] | None = None,
    ki: float | Mapping[str, float] | None = None,
    trial: DisturbanceTrial | None = None,
    *,
    period_s: float = DEFAULT_PERIOD_S,
    delay: int = DEFAULT_DELAY,
    u_min: float = -10.0,
    u_max: float = 10.0,
    anti_windup: str = "none",
) -> DisturbanceTrialResult:
    """Simulate a disturbance-rejection trial on every channel of a rig.

    Parameters
    ----------
    plant
        A description (each channel gets its nominal model) or one model per channel
        (channel name -> model, in channel order; all of one description).
    kp, ki
        Gains [V/Pa], [V/(Pa*s)]: one value for every channel or one per channel; default
        the description's ``controller`` section.
    trial
        The trial; default :meth:`DisturbanceTrial.nominal` of the description.
    period_s
        Controller period [s].
    delay
        Command delay [samples].
    u_min, u_max
        Command limits [V].
    anti_windup
        Anti-windup mode of the PI law (see :mod:`sftb_controller.pi`).

    Returns
    -------
    DisturbanceTrialResult

    Raises
    ------
    ValueError, sftb_controller.pi.PIConfigError
        On missing gains, mismatched channels or invalid options.
    """
    if isinstance(plant, ChainDescription):
        description = plant
        models = {c: description.model() for c in description.channels}
    else:
        models = dict(plant)
        if not models:
            raise ValueError("plant: no channel model given")
        description = next(iter(models.values())).description
        if any(m.description != description for m in models.values()):
            raise ValueError("plant: every channel model must come from the same description")
    channels = tuple(models)
    gains = {}
    for name, value in (("kp", kp), ("ki", ki)):
        if value is None:
            if name not in description.controller:
                raise ValueError(
                    f"{name}: not given and {description.name} has no controller gains"
                )
            value = description.controller[name]
        gains[name] = _per_channel(name, value, channels)
    trial = DisturbanceTrial.nominal(description) if trial is None else trial
    period_ns = period_ns_from_s(period_s)
    result = {}
    for index, channel in enumerate(channels):
        config = PIConfig(
            kp=gains["kp"][channel],
            ki=gains["ki"][channel],
            period_s=period_s_from_ns(period_ns),
            u_min_v=u_min,
            u_max_v=u_max,
            anti_windup=anti_windup,
        )
        result[channel] = simulate_channel(
            models[channel],
            config,
            trial,
            delay=delay,
            noise_seed=channel_noise_seed(trial.noise_seed, index),
            channel=channel,
        )
    return DisturbanceTrialResult(
        trial=trial,
        channels=result,
        loop={"model": "deployed", "period_s": period_s_from_ns(period_ns), "delay": int(delay)},
        model=description.name,
    )
