"""Chirp references for the tracking trial (thesis Eq. 7), pure.

``r(t) = offset + A*sin(phase(t))`` with the phase of one of three sweeps:

``"linear"``
    ``phase = 2*pi*(f0*t + (f1 - f0)*t**2/(2*T))``: frequency ``f0 + (f1 - f0)*t/T``.
``"log"`` (logarithmic, exponential)
    ``phase = 2*pi*f0*T/ln(f1/f0) * ((f1/f0)**(t/T) - 1)``: frequency ``f0*(f1/f0)**(t/T)``.
``"custom"``
    Eq. 7's remark that any continuous omega(t) may be used: either breakpoints
    ``(custom_time_s, custom_frequency_hz)`` of a piecewise-linear instantaneous frequency
    (phase integrated exactly; this form travels in ``sftb_msgs/ChirpProfile``), or an
    offline-only callable giving the instantaneous frequency [Hz] (integrated numerically by
    8-point Gauss-Legendre panels) or the phase [rad] directly.

The formulas are evaluated for any ``t``; a trial uses ``0 <= t <= T`` (custom sweeps are
defined only there).  :meth:`ChirpProfile.evaluate` gives bit-identical values whether it
is called per sample (live nodes) or on a whole time vector (offline simulation).

The thesis does not state the amplitude.  :data:`THESIS_AMPLITUDE_PA` is calibrated so
that the thesis's continuous-time loop (nominal plant, ``Kp = 1.4e-6 V/Pa``,
``Ki = 3.3e-5 V/(Pa*s)``, noise variance 3 Pa^2 held over 1e-4 s, noise seed 0) gives the
thesis's nominal IAE of 1418 Pa*s; see :data:`THESIS_AMPLITUDE_PA`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from sftb_sim.validation import finite_float

__all__ = [
    "CHIRP_KINDS",
    "THESIS_AMPLITUDE_PA",
    "THESIS_IAE_NOMINAL",
    "ChirpError",
    "ChirpProfile",
    "thesis_chirp",
]

#: Sweep kinds, as in ``sftb_msgs/ChirpProfile`` (``KIND_LINEAR``, ``KIND_LOG``, ``KIND_CUSTOM``).
CHIRP_KINDS: tuple[str, ...] = ("linear", "log", "custom")
_KIND_ALIASES = {"logarithmic": "log", "exponential": "log"}

#: The thesis's nominal IAE [Pa*s] (Chapter 4) that :data:`THESIS_AMPLITUDE_PA` reproduces.
THESIS_IAE_NOMINAL: float = 1418.0

#: Chirp amplitude [Pa] of the thesis trial (linear 1 -> 50 Hz over 1 s, zero offset).
#:
#: Calibrated by solving ``IAE(A) = 1418`` (the thesis's nominal figure) with a secant
#: iteration on ``sftb_optimizer.design.simulate.simulate_trial`` on the continuous loop,
#: whose exact closed-loop discretisation agrees with a DOP853 reference (rtol 1e-10, restarted
#: at every noise hold) to 1e-8 in IAE.  Setting: nominal plant (Table 1), continuous PI
#: ``Kp = 1.4e-6 V/Pa``, ``Ki = 3.3e-5 V/(Pa*s)``, saturation +-10 V (never reached),
#: error on the sensed signal ``e = r - (H*y + n)``, noise variance 3 Pa^2 held over 1e-4 s
#: from ``Generator(PCG64(0))``.  The root is A = 52114.545 Pa; the stored 52114.5 Pa gives
#: IAE 1418.00 (seeds 1-5 give 1417.99-1418.00, so the seed hardly matters).  FINDINGS
#: quotes A ~ 52.1 kPa; ``tests/unit/test_chirp.py`` and ``tests/unit/test_simulate.py``
#: re-check it.
THESIS_AMPLITUDE_PA: float = 52114.5

_TWO_PI = 2.0 * math.pi
# 8-point Gauss-Legendre nodes and weights on [-1, 1].
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


class ChirpError(ValueError):
    """A chirp profile value breaks a rule; the message names the field and the rule."""


def _real(name: str, value: Any) -> float:
    """Return ``value`` as a finite float, or raise :class:`ChirpError` naming ``name``."""
    return finite_float(name, value, ChirpError)


@dataclass(frozen=True)
class ChirpProfile:
    """A chirp reference ``r(t) = offset + A*sin(phase(t))``.

    Parameters
    ----------
    kind : str
        ``"linear"``, ``"log"`` (aliases ``"logarithmic"``, ``"exponential"``) or
        ``"custom"``.
    f0_hz, f1_hz : float
        Start and end frequency [Hz].  Linear and log sweeps need ``f1 > f0 > 0``; for
        custom sweeps they only label the band and must be finite and >= 0.
    duration_s : float
        Sweep duration T [s], > 0.
    amplitude_pa : float
        Sine amplitude A [Pa], finite.  Whether the actuator can reach it depends on the
        plant and the command limits: :meth:`check_reach`.
    offset_pa : float
        Constant offset [Pa], finite.
    noise_seed : int
        Seed of the sensor noise for this trial, ``0 <= seed < 2**32``.
    custom_time_s, custom_frequency_hz : tuple of float
        Custom sweep breakpoints: times increasing from 0 to ``duration_s`` [s] and the
        instantaneous frequency at each [Hz], finite and >= 0, linear in between.
    frequency_fn : callable, optional
        Custom sweep: vectorised ``f(t) -> instantaneous frequency [Hz]`` (offline only).
    phase_fn : callable, optional
        Custom sweep: vectorised ``phi(t) -> phase [rad]`` (offline only).

    Raises
    ------
    ChirpError
        Naming the offending field and the rule it breaks.  A custom sweep needs exactly
        one of breakpoints, ``frequency_fn`` or ``phase_fn``; other kinds take none.
    """

    kind: str = "linear"
    f0_hz: float = 1.0
    f1_hz: float = 50.0
    duration_s: float = 1.0
    amplitude_pa: float = THESIS_AMPLITUDE_PA
    offset_pa: float = 0.0
    noise_seed: int = 0
    custom_time_s: tuple[float, ...] = ()
    custom_frequency_hz: tuple[float, ...] = ()
    frequency_fn: Callable[[np.ndarray], np.ndarray] | None = field(
        default=None, compare=False, repr=False
    )
    phase_fn: Callable[[np.ndarray], np.ndarray] | None = field(
        default=None, compare=False, repr=False
    )

    def __post_init__(self) -> None:
        kind = _KIND_ALIASES.get(self.kind, self.kind)
        if kind not in CHIRP_KINDS:
            raise ChirpError(f"kind: must be one of {CHIRP_KINDS} (got {self.kind!r})")
        object.__setattr__(self, "kind", kind)
        for name in ("f0_hz", "f1_hz", "duration_s", "amplitude_pa", "offset_pa"):
            object.__setattr__(self, name, _real(name, getattr(self, name)))
        if self.duration_s <= 0.0:
            raise ChirpError(f"duration_s: must be > 0 (got {self.duration_s!r})")
        seed = self.noise_seed
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ChirpError(f"noise_seed: must be an integer (got {seed!r})")
        if not 0 <= int(seed) < 2**32:
            raise ChirpError(f"noise_seed: must satisfy 0 <= seed < 2**32 (got {seed!r})")
        object.__setattr__(self, "noise_seed", int(seed))
        times = tuple(_real("custom_time_s", v) for v in self.custom_time_s)
        freqs = tuple(_real("custom_frequency_hz", v) for v in self.custom_frequency_hz)
        object.__setattr__(self, "custom_time_s", times)
        object.__setattr__(self, "custom_frequency_hz", freqs)
        sources = sum(
            (bool(times or freqs), self.frequency_fn is not None, self.phase_fn is not None)
        )
        if kind != "custom":
            if not self.f0_hz > 0.0:
                raise ChirpError(f"f0_hz: must be > 0 (got {self.f0_hz!r})")
            if not self.f0_hz < self.f1_hz:
                raise ChirpError(f"f1_hz: must be > f0_hz = {self.f0_hz!r} (got {self.f1_hz!r})")
            if sources:
                raise ChirpError(
                    "custom_time_s: breakpoints, frequency_fn and phase_fn are only for "
                    f"kind 'custom' (got kind {kind!r})"
                )
            return
        for name in ("f0_hz", "f1_hz"):
            if getattr(self, name) < 0.0:
                raise ChirpError(f"{name}: must be >= 0 (got {getattr(self, name)!r})")
        if sources != 1:
            raise ChirpError(
                "kind: 'custom' needs exactly one of breakpoints (custom_time_s, "
                f"custom_frequency_hz), frequency_fn or phase_fn (got {sources})"
            )
        if times or freqs:
            self._check_breakpoints(times, freqs)

    def _check_breakpoints(self, times: tuple[float, ...], freqs: tuple[float, ...]) -> None:
        if len(times) < 2 or len(freqs) != len(times):
            raise ChirpError(
                "custom_time_s: needs >= 2 breakpoints and as many custom_frequency_hz values "
                f"(got {len(times)} and {len(freqs)})"
            )
        if times[0] != 0.0 or not math.isclose(times[-1], self.duration_s, rel_tol=1e-12):
            raise ChirpError(
                f"custom_time_s: must run from 0 to duration_s = {self.duration_s!r} "
                f"(got {times[0]!r} .. {times[-1]!r})"
            )
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ChirpError("custom_time_s: must be strictly increasing")
        if min(freqs) < 0.0:
            raise ChirpError(f"custom_frequency_hz: must be >= 0 (got min {min(freqs)!r})")

    def check_reach(self, dc_gain_pa_per_v: float, u_min_v: float, u_max_v: float) -> None:
        """Refuse a reference the actuator cannot hold, given the plant's DC gain.

        Rule: the reference's range ``[offset - |A|, offset + |A|]`` must lie within the
        steady-state pressures ``G*u`` that commands ``u_min_v <= u <= u_max_v`` can hold
        through the DC gain ``G`` of the plant (e.g.
        :meth:`sftb_sim.plant.PlantParameters.static_gain_pa_per_v`, about 1.36e7 Pa/V for
        Table 1 with +-10 V).  A chirp's frequencies lie above DC, where a resonant plant may
        need more or less command, so this is the necessary condition the controller can check
        before a trial, not a guarantee that the loop tracks without saturating.

        Parameters
        ----------
        dc_gain_pa_per_v : float
            Plant DC gain [Pa/V], finite and non-zero.
        u_min_v, u_max_v : float
            Command limits [V], ``u_min_v < u_max_v``.

        Raises
        ------
        ChirpError
            Naming ``amplitude_pa`` and the reachable range when the peak or the trough of
            the reference lies outside it; ``dc_gain_pa_per_v`` or ``u_min_v`` when those
            are invalid.
        """
        gain = _real("dc_gain_pa_per_v", dc_gain_pa_per_v)
        lo_v, hi_v = _real("u_min_v", u_min_v), _real("u_max_v", u_max_v)
        if gain == 0.0:
            raise ChirpError("dc_gain_pa_per_v: must be non-zero (got 0.0)")
        if not lo_v < hi_v:
            raise ChirpError(f"u_min_v: must be < u_max_v (got {lo_v!r} >= {hi_v!r})")
        low, high = sorted((gain * lo_v, gain * hi_v))
        peak = self.offset_pa + abs(self.amplitude_pa)
        trough = self.offset_pa - abs(self.amplitude_pa)
        if peak > high or trough < low:
            raise ChirpError(
                f"amplitude_pa: the reference [{trough:g}, {peak:g}] Pa (offset_pa +- "
                f"|amplitude_pa|) exceeds the actuator's reach [{low:g}, {high:g}] Pa "
                f"(commands [{lo_v:g}, {hi_v:g}] V through the DC gain {gain:g} Pa/V)"
            )

    # ------------------------------------------------------------------ evaluation

    def evaluate(self, t: float | np.ndarray) -> float | np.ndarray:
        """Reference value ``r(t)`` [Pa].

        Parameters
        ----------
        t : float or array_like
            Time(s) since the trial start [s].

        Returns
        -------
        float or numpy.ndarray
            ``offset + A*sin(phase(t))``; a float for scalar ``t``.  Per-sample and
            vectorised calls give bit-identical values.
        """
        tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = self.offset_pa + self.amplitude_pa * np.sin(self.phase_rad(tt))
        return float(out[0]) if np.ndim(t) == 0 else out.reshape(np.shape(t))

    def phase_rad(self, t: float | np.ndarray) -> np.ndarray:
        """Sweep phase [rad] at time(s) ``t`` [s], as an array of ``t``'s shape (>= 1-D)."""
        tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if self.kind == "linear":
            rate = 0.5 * (self.f1_hz - self.f0_hz) / self.duration_s
            return _TWO_PI * (self.f0_hz * tt + rate * (tt * tt))
        if self.kind == "log":
            log_ratio = math.log(self.f1_hz / self.f0_hz)
            scale = _TWO_PI * self.f0_hz * self.duration_s / log_ratio
            return scale * np.expm1((log_ratio / self.duration_s) * tt)
        self._check_custom_time(tt)
        if self.phase_fn is not None:
            return np.asarray(self.phase_fn(tt), dtype=np.float64).reshape(tt.shape)
        if self.frequency_fn is not None:
            return self._phase_from_callable(tt)
        return self._phase_from_breakpoints(tt)

    def instantaneous_frequency_hz(self, t: float | np.ndarray) -> np.ndarray:
        """Instantaneous frequency ``phase'(t)/(2*pi)`` [Hz] at time(s) ``t`` [s].

        For a custom ``phase_fn`` this is a central finite difference.
        """
        tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if self.kind == "linear":
            return self.f0_hz + (self.f1_hz - self.f0_hz) * tt / self.duration_s
        if self.kind == "log":
            return self.f0_hz * (self.f1_hz / self.f0_hz) ** (tt / self.duration_s)
        self._check_custom_time(tt)
        if self.frequency_fn is not None:
            return np.asarray(self.frequency_fn(tt), dtype=np.float64).reshape(tt.shape)
        if self.phase_fn is None:
            return np.interp(tt, self.custom_time_s, self.custom_frequency_hz)
        h = 1e-6 * self.duration_s
        lo = np.maximum(tt - h, 0.0)
        hi = np.minimum(tt + h, self.duration_s)
        return (self.phase_rad(hi) - self.phase_rad(lo)) / (_TWO_PI * (hi - lo))

    def _check_custom_time(self, tt: np.ndarray) -> None:
        slack = 1e-12 * self.duration_s
        if tt.size and (tt.min() < -slack or tt.max() > self.duration_s + slack):
            raise ChirpError(
                f"t: custom sweeps are defined on [0, duration_s = {self.duration_s!r}] only"
            )

    def _phase_from_breakpoints(self, tt: np.ndarray) -> np.ndarray:
        times = np.asarray(self.custom_time_s)
        freqs = np.asarray(self.custom_frequency_hz)
        widths = np.diff(times)
        cycles = np.concatenate(([0.0], np.cumsum(0.5 * widths * (freqs[1:] + freqs[:-1]))))
        i = np.clip(np.searchsorted(times, tt, side="right") - 1, 0, times.size - 2)
        dt = tt - times[i]
        slope = (freqs[i + 1] - freqs[i]) / widths[i]
        return _TWO_PI * (cycles[i] + freqs[i] * dt + 0.5 * slope * dt * dt)

    @cached_property
    def _callable_panels(self) -> tuple[np.ndarray, np.ndarray]:
        """Panel edges [s] and the cycles accumulated at each edge, for ``frequency_fn``."""
        probe = np.linspace(0.0, self.duration_s, 1025)
        f_max = float(np.max(np.abs(self.frequency_fn(probe))))
        n_panels = max(256, math.ceil(8.0 * self.duration_s * f_max))
        edges = np.linspace(0.0, self.duration_s, n_panels + 1)
        cycles = np.concatenate(([0.0], np.cumsum(self._gauss_legendre(edges[:-1], edges[1:]))))
        return edges, cycles

    def _gauss_legendre(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """8-point Gauss-Legendre integrals of ``frequency_fn`` over ``[a, b]`` [cycles]."""
        half = 0.5 * (b - a)
        nodes = (a + half)[:, None] + half[:, None] * _GL_X[None, :]
        values = np.asarray(self.frequency_fn(nodes.ravel()), dtype=np.float64)
        return half * (values.reshape(nodes.shape) @ _GL_W)

    def _phase_from_callable(self, tt: np.ndarray) -> np.ndarray:
        edges, cycles = self._callable_panels
        i = np.clip(np.searchsorted(edges, tt, side="right") - 1, 0, edges.size - 2)
        flat = tt.ravel()
        partial = self._gauss_legendre(edges[i].ravel(), flat)
        return (_TWO_PI * (cycles[i].ravel() + partial)).reshape(tt.shape)

    # ------------------------------------------------------------------ messages

    @classmethod
    def from_msg(cls, msg: Any) -> ChirpProfile:
        """Build a profile from an ``sftb_msgs/ChirpProfile``-like object.

        Parameters
        ----------
        msg : object
            Anything with attributes ``kind``, ``f0`` [Hz], ``f1`` [Hz], ``duration`` [s],
            ``amplitude`` [Pa], ``offset`` [Pa], ``noise_seed`` and, for custom sweeps,
            ``custom_time`` [s] and ``custom_frequency`` [Hz].

        Returns
        -------
        ChirpProfile
            The validated profile.

        Raises
        ------
        ChirpError
            If a value breaks a rule.
        """
        return cls(
            kind=str(msg.kind),
            f0_hz=msg.f0,
            f1_hz=msg.f1,
            duration_s=msg.duration,
            amplitude_pa=msg.amplitude,
            offset_pa=msg.offset,
            noise_seed=int(msg.noise_seed),
            custom_time_s=tuple(getattr(msg, "custom_time", ())),
            custom_frequency_hz=tuple(getattr(msg, "custom_frequency", ())),
        )

    def fill_msg(self, msg: Any) -> Any:
        """Write this profile into an ``sftb_msgs/ChirpProfile``-like object.

        Parameters
        ----------
        msg : object
            Target with the attributes listed in :meth:`from_msg`.

        Returns
        -------
        object
            ``msg``, filled.

        Raises
        ------
        ChirpError
            For custom sweeps given by a callable, which a message cannot carry.
        """
        if self.frequency_fn is not None or self.phase_fn is not None:
            raise ChirpError(
                "kind: a custom sweep given by a callable cannot be sent; use breakpoints"
            )
        msg.kind = self.kind
        msg.f0 = self.f0_hz
        msg.f1 = self.f1_hz
        msg.duration = self.duration_s
        msg.amplitude = self.amplitude_pa
        msg.offset = self.offset_pa
        msg.noise_seed = self.noise_seed
        msg.custom_time = list(self.custom_time_s)
        msg.custom_frequency = list(self.custom_frequency_hz)
        return msg


def thesis_chirp(noise_seed: int = 0) -> ChirpProfile:
    """The thesis trial: linear 1 -> 50 Hz over 1 s, amplitude :data:`THESIS_AMPLITUDE_PA`.

    Parameters
    ----------
    noise_seed : int
        Sensor-noise seed of the trial (0 is the seed the amplitude was calibrated with).

    Returns
    -------
    ChirpProfile
        The profile.
    """
    return ChirpProfile("linear", 1.0, 50.0, 1.0, THESIS_AMPLITUDE_PA, 0.0, noise_seed)
