"""Parametric sensitivities of the SFTB plant (thesis Sec. 3, Tables 3, 5, 8).

``S_p(jw) = (dG/dp)(jw) * p / G(jw)`` for the plant alone (command u [V] to pressure [Pa], no
sensor, as in the thesis's ``deriveSensitivity``), with the analytic derivative

    dG/dp = C R (dA/dp) R B + (dC/dp) R B + C R (dB/dp),   R = (jw I - A)^{-1}.

It is evaluated in the plant's scaled states (the derivatives are transformed by the same fixed
similarity, which leaves dG/dp unchanged), vectorised over frequency through the eigen-
decomposition ``A = V diag(lambda) V^{-1}``: ``C R = (C V / (jw - lambda)) V^{-1}`` and
``R B = V ((V^{-1} B) / (jw - lambda))``, after which every ``dA/dp`` (at most four non-zeros)
costs a few vector products. Nearly defective ``A`` falls back to batched solves.

Bands. A figure is only meaningful with its band, so every result carries it:

- ``"hz"``: the true band, ``w = 2 pi f`` for f in [fmin, fmax] Hz: ``HZ_BAND_POINTS``
  log-spaced points (both ends included) plus ``MODE_POINTS`` points clustered around each
  plant mode whose damped frequency lies in the band, so that a lightly damped mode moved into
  the band is resolved (peak error ~1e-4 relative). For the nominal design every maximum lies
  on a band edge; the grid reproduces them exactly.
- ``"thesis"``: the grid of the thesis's MATLAB code, ``fmin*pi/180 : 0.01 : fmax*pi/180``
  rad/s (a degrees-for-hertz slip: 0.017-0.87 rad/s for 1-50 Hz, in effect DC, 86 points),
  built with MATLAB's colon semantics. Tables 3 and 8 reproduce on it to every printed digit.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from sftb_controller.analysis import loops
from sftb_controller.analysis.loops import eigendecomposition
from sftb_sim.plant import (
    PARAMETER_NAMES,
    SENSITIVITY_NAMES,
    PlantParameters,
    StateSpace,
    state_space_derivatives,
)

BANDS = ("hz", "thesis")
"""Frequency bands: the true band in hertz, or the thesis's MATLAB grid."""

HZ_BAND_POINTS = 1000
"""Log-spaced points of the ``"hz"`` band."""

MODE_POINTS = 101
"""Points clustered (tan spacing, +-50 half-bandwidths) around each in-band plant mode."""

THESIS_STEP_RAD_S = 0.01
"""Step of the thesis's frequency grid [rad/s]."""

_MODE_SPAN = 50.0
_MODE_OFFSETS = np.tan(np.linspace(-1.0, 1.0, MODE_POINTS) * math.atan(_MODE_SPAN))
_MODE_OFFSETS.flags.writeable = False
_BAND_TEXT = {
    "hz": "true band: w = 2*pi*f rad/s, f in [fmin_hz, fmax_hz]",
    "thesis": (
        "thesis MATLAB grid: w = fmin_hz*pi/180 : 0.01 : fmax_hz*pi/180 rad/s "
        "(degrees-for-hertz slip, in effect DC)"
    ),
}


def _check_band(band: str, fmin_hz: float, fmax_hz: float) -> None:
    if band not in BANDS:
        raise ValueError(f"band: must be one of {', '.join(BANDS)} (got {band!r})")
    if not (math.isfinite(fmin_hz) and math.isfinite(fmax_hz) and 0.0 < fmin_hz <= fmax_hz):
        raise ValueError(
            f"fmin_hz, fmax_hz: need finite 0 < fmin_hz <= fmax_hz (got {fmin_hz!r}, {fmax_hz!r})"
        )


def matlab_colon(start: float, step: float, stop: float) -> np.ndarray:
    """Return MATLAB's ``start:step:stop`` (for ``step > 0``), element for element.

    Follows MATLAB's algorithm (C. Moler, "colonop"): ``n = round((stop - start)/step)``
    intervals, one fewer if ``start + n step`` overshoots ``stop`` by more than
    ``tol = 2 eps max(|start|, |stop|)``; the end point ``c = start + n step`` snaps to ``stop``
    within ``tol``; the first half is built up from ``start``, the second half down from ``c``,
    and for even ``n`` the middle element is ``(start + c)/2``.

    Parameters
    ----------
    start, step, stop
        As in MATLAB; ``step`` must be > 0.

    Returns
    -------
    numpy.ndarray
        The range (empty if ``stop < start``).
    """
    if not step > 0.0:
        raise ValueError(f"step: must be > 0 (got {step!r})")
    tol = 2.0 * np.finfo(float).eps * max(abs(start), abs(stop))
    n = math.floor((stop - start) / step + 0.5)
    if start + n * step - stop > tol:
        n -= 1
    if n < 0:
        return np.empty(0)
    end = start + n * step
    if end - stop > -tol:
        end = stop
    k = np.arange(n + 1)
    values = start + k * step
    upper = k > n // 2
    values[upper] = end - (n - k[upper]) * step
    if n % 2 == 0:
        values[n // 2] = (start + end) / 2.0
    return values


def band_omega(
    band: str, fmin_hz: float = 1.0, fmax_hz: float = 50.0, points: int = HZ_BAND_POINTS
) -> np.ndarray:
    """Angular frequencies [rad/s] of a band (without the mode points of the ``"hz"`` band).

    Parameters
    ----------
    band
        ``"hz"`` (``w = 2 pi f``, ``points`` log-spaced) or ``"thesis"`` (MATLAB grid
        ``fmin*pi/180 : 0.01 : fmax*pi/180``; ``points`` is ignored).
    fmin_hz, fmax_hz
        Band edges [Hz], ``0 < fmin_hz <= fmax_hz``.
    points
        Number of points of the ``"hz"`` band.

    Returns
    -------
    numpy.ndarray
        Ascending frequencies [rad/s].
    """
    _check_band(band, fmin_hz, fmax_hz)
    return _band_omega(band, float(fmin_hz), float(fmax_hz), int(points))


@functools.lru_cache(maxsize=16)
def _band_omega(band: str, fmin_hz: float, fmax_hz: float, points: int) -> np.ndarray:
    """:func:`band_omega`, once per band (read-only; a search asks for it per plant)."""
    if band == "thesis":
        omega = matlab_colon(
            fmin_hz * math.pi / 180.0, THESIS_STEP_RAD_S, fmax_hz * math.pi / 180.0
        )
    else:
        omega = 2.0 * math.pi * np.geomspace(fmin_hz, fmax_hz, points)
    omega.flags.writeable = False
    return omega


def _check_names(names: Sequence[str]) -> tuple[str, ...]:
    names = tuple(names)
    unknown = [name for name in names if name not in PARAMETER_NAMES]
    if unknown or not names:
        raise ValueError(
            f"names: {', '.join(unknown) or '(none)'} not allowed "
            f"(choose among {', '.join(PARAMETER_NAMES)})"
        )
    return names


def _plant_modes(p: PlantParameters) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`~sftb_controller.analysis.loops.eigendecomposition` of the scaled plant, once per
    plant (and per value of its conditioning limit, which the tests vary)."""
    return _cached_modes(p, loops.EIGENVECTOR_COND_LIMIT)


@functools.lru_cache(maxsize=64)
def _cached_modes(p: PlantParameters, _limit: float) -> tuple[np.ndarray, ...] | None:
    eig = eigendecomposition(p.plant_state_space().A)
    for array in eig or ():
        array.flags.writeable = False
    return eig


def _resolvent_products(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Return ``C R(s)`` and ``(R(s) B)^T``, each of shape (len(s), n), ``R = (sI - A)^{-1}``,
    by batched solves (for a few points, or where ``A`` is nearly defective)."""
    shifted = s[:, np.newaxis, np.newaxis] * np.eye(A.shape[0]) - A
    right = np.linalg.solve(shifted, np.broadcast_to(B.astype(complex), (len(s), *B.shape)))
    left = np.linalg.solve(
        np.swapaxes(shifted, 1, 2), np.broadcast_to(C.T.astype(complex), (len(s), *C.T.shape))
    )
    return left[..., 0], right[..., 0]


@njit(cache=True)
def _modal_sensitivities(omega, eig, cv, wb, V, W, c, k, i, j, a_ij, dB, dC, values, out):
    """:func:`sensitivity_functions` in the modal form, point by point (numpy's version made
    a dozen temporaries per name and point and took ten times as long).

    ``C R = ((C V) / (s - eig)) V^{-1}`` and ``R B = V ((V^{-1} B) / (s - eig))`` at
    ``s = j omega``; ``dA`` as its non-zeros ``a_ij`` at ``(i, j)`` of name ``k``, ``dB`` and
    ``dC`` as ``(name, index, value)`` of theirs (at most one each per name, and no name has
    both: the same sums as the dense products, the zero terms left out).
    """
    n = eig.shape[0]
    left = np.empty(n, dtype=np.complex128)
    right = np.empty(n, dtype=np.complex128)
    gap_left = np.empty(n, dtype=np.complex128)
    gap_right = np.empty(n, dtype=np.complex128)
    dG = np.empty(values.shape[0], dtype=np.complex128)
    for q in range(omega.shape[0]):
        s = 1j * omega[q]
        for m in range(n):
            inverse_gap = 1.0 / (s - eig[m])
            gap_left[m] = cv[m] * inverse_gap
            gap_right[m] = wb[m] * inverse_gap
        G = 0.0j
        for col in range(n):
            lc = 0.0j
            rc = 0.0j
            for m in range(n):
                lc += gap_left[m] * W[m, col]
                rc += V[col, m] * gap_right[m]
            left[col] = lc
            right[col] = rc
            G += rc * c[col]
        dG[:] = 0.0j
        for t in range(dC[0].shape[0]):
            dG[dC[0][t]] += right[dC[1][t]] * dC[2][t]
        for t in range(dB[0].shape[0]):
            dG[dB[0][t]] += left[dB[1][t]] * dB[2][t]
        for t in range(k.shape[0]):
            dG[k[t]] += a_ij[t] * left[i[t]] * right[j[t]]
        for r in range(values.shape[0]):
            out[r, q] = dG[r] * (values[r] / G)


def _derivative_stacks(
    p: PlantParameters, ss: StateSpace, names: tuple[str, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``dA, dB, dC`` of :func:`~sftb_sim.plant.state_space_derivatives` per name, in the scaled
    states of ``ss``, stacked: shapes (k, n, n), (k, n), (k, n)."""
    T = ss.state_scale
    n = T.size
    dA, dB, dC = np.empty((len(names), n, n)), np.empty((len(names), n)), np.empty((len(names), n))
    for k, name in enumerate(names):  # filled in place: np.stack took half of the time
        dA[k], b, c = state_space_derivatives(p, name)
        dB[k], dC[k] = b[:, 0], c[0]
    return dA * (T[np.newaxis, :] / T[:, np.newaxis]), dB / T, dC * T


def sensitivity_functions(
    p: PlantParameters, omega_rad_s: np.ndarray, names: Sequence[str] = SENSITIVITY_NAMES
) -> np.ndarray:
    """Complex relative sensitivities ``S_p(jw) = (dG/dp) p / G`` of the plant.

    Parameters
    ----------
    p
        Plant parameters.
    omega_rad_s
        Angular frequencies [rad/s], 1-D.
    names
        Parameters (any of :data:`sftb_sim.plant.PARAMETER_NAMES`), default the thesis's eight.

    Returns
    -------
    numpy.ndarray
        Shape (len(names), len(omega_rad_s)), dimensionless.
    """
    names = _check_names(names)
    omega = np.asarray(omega_rad_s, dtype=float).ravel()
    ss = p.plant_state_space()
    dA, dB, dC = _derivative_stacks(p, ss, names)
    k, i, j = np.nonzero(dA)  # every name's dA has a few non-zeros
    values = np.array([getattr(p, name) for name in names])
    eig = _plant_modes(p)
    if eig is not None:
        modes, V, W = eig
        out = np.empty((len(names), omega.size), dtype=complex)
        cv, wb = (ss.C @ V)[0], (W @ ss.B)[:, 0]
        sparse = []  # (name, index, value) of the non-zeros of dB, then of dC
        for d in (dB, dC):
            at = np.nonzero(d)
            sparse.append((*at, d[at]))
        _modal_sensitivities(omega, modes, cv, wb, V, W, ss.C[0], k, i, j, dA[k, i, j], *sparse,
                             values, out)  # fmt: skip
        return out
    left, right = _resolvent_products(ss.A, ss.B, ss.C, 1j * omega)
    weights = np.zeros((k.size, len(names)))  # sums the products of each name's non-zeros
    weights[np.arange(k.size), k] = dA[k, i, j]
    dG = (left[:, i] * right[:, j]) @ weights + right @ dC.T + left @ dB.T
    return (dG * (values / (right @ ss.C[0])[:, np.newaxis])).T


@njit(cache=True)
def _direct_sensitivities_at(A, B, C, dA, dB, dC, values, omega, out):
    """:func:`sensitivities_at` of plant ``q`` per slice of the stacks, each name ``r`` at
    ``s = j omega[r]``: one LU factorisation of ``sI - A`` (partial pivoting) solves both
    ``(sI - A) x = B`` and ``(sI - A)^T y = C^T``, then ``dG = y dA x + dC x + y dB``."""
    n = A.shape[1]
    M = np.empty((n, n), dtype=np.complex128)
    perm = np.empty(n, dtype=np.int64)
    x = np.empty(n, dtype=np.complex128)
    y = np.empty(n, dtype=np.complex128)
    left = np.empty(n, dtype=np.complex128)  # C R = y in the original row order
    for q in range(A.shape[0]):
        for r in range(omega.shape[0]):
            s = 1j * omega[r]
            for a in range(n):
                perm[a] = a
                for b in range(n):
                    M[a, b] = -A[q, a, b]
                M[a, a] += s
            for col in range(n):  # M = P^T L U, rows swapped in place
                pivot = col
                for a in range(col + 1, n):
                    if abs(M[a, col]) > abs(M[pivot, col]):
                        pivot = a
                if pivot != col:
                    for b in range(n):
                        M[col, b], M[pivot, b] = M[pivot, b], M[col, b]
                    perm[col], perm[pivot] = perm[pivot], perm[col]
                for a in range(col + 1, n):
                    M[a, col] /= M[col, col]
                    for b in range(col + 1, n):
                        M[a, b] -= M[a, col] * M[col, b]
            for a in range(n):  # x = U^-1 L^-1 P B
                acc = B[q, perm[a]] + 0j
                for b in range(a):
                    acc -= M[a, b] * x[b]
                x[a] = acc
            for a in range(n - 1, -1, -1):
                acc = x[a]
                for b in range(a + 1, n):
                    acc -= M[a, b] * x[b]
                x[a] = acc / M[a, a]
            for a in range(n):  # z = U^-T C^T, then y = P^T L^-T z
                acc = C[q, a] + 0j
                for b in range(a):
                    acc -= M[b, a] * y[b]
                y[a] = acc / M[a, a]
            for a in range(n - 1, -1, -1):
                acc = y[a]
                for b in range(a + 1, n):
                    acc -= M[b, a] * y[b]
                y[a] = acc
            for a in range(n):
                left[perm[a]] = y[a]
            G = 0j
            dG = 0j
            for a in range(n):
                G += C[q, a] * x[a]
                dG += dC[q, r, a] * x[a] + left[a] * dB[q, r, a]
                for b in range(n):
                    dG += left[a] * dA[q, r, a, b] * x[b]
            out[q, r] = dG * (values[q, r] / G)


def sensitivities_at(
    p: PlantParameters | Sequence[PlantParameters],
    omega_rad_s: np.ndarray,
    names: Sequence[str] = SENSITIVITY_NAMES,
) -> np.ndarray:
    """``S_{names[k]}(j omega[k])``: each parameter's sensitivity at its own frequency.

    The figures of :func:`sensitivity_functions` at one point per parameter (e.g. where each
    maximum lies, for Danskin gradients), by direct solves: no eigen-decomposition, as for a
    plant met once. Given several plants (a gradient's stencil), all in one compiled call.

    Parameters
    ----------
    p
        Plant parameters, or a sequence of them.
    omega_rad_s
        One angular frequency [rad/s] per name.
    names
        Parameters, default the thesis's eight.

    Returns
    -------
    numpy.ndarray
        Shape (len(names),), complex, dimensionless; (len(p), len(names)) for a sequence.
    """
    names = _check_names(names)
    omega = np.asarray(omega_rad_s, dtype=float).ravel()
    if omega.size != len(names):
        raise ValueError(f"omega_rad_s: one frequency per name ({len(names)}, got {omega.size})")
    plants = [p] if isinstance(p, PlantParameters) else list(p)
    models = [q.plant_state_space() for q in plants]
    stacks = [_derivative_stacks(q, ss, names) for q, ss in zip(plants, models, strict=True)]
    out = np.empty((len(plants), len(names)), dtype=complex)
    _direct_sensitivities_at(
        np.stack([ss.A for ss in models]),
        np.stack([ss.B[:, 0] for ss in models]),
        np.stack([ss.C[0] for ss in models]),
        *(np.stack([stack[k] for stack in stacks]) for k in range(3)),
        np.array([[getattr(q, name) for name in names] for q in plants]),
        omega,
        out,
    )
    return out[0] if isinstance(p, PlantParameters) else out


def sensitivity_magnitudes(
    p: PlantParameters, omega_rad_s: np.ndarray, names: Sequence[str] = SENSITIVITY_NAMES
) -> np.ndarray:
    """Magnitudes ``|S_p(jw)|`` for plotting; see :func:`sensitivity_functions`.

    Parameters
    ----------
    p
        Plant parameters.
    omega_rad_s
        Angular frequencies [rad/s], 1-D.
    names
        Parameters, default the thesis's eight.

    Returns
    -------
    numpy.ndarray
        Shape (len(names), len(omega_rad_s)).
    """
    return np.abs(sensitivity_functions(p, omega_rad_s, names))


def sensitivity_grid(
    p: PlantParameters,
    band: str = "hz",
    fmin_hz: float = 1.0,
    fmax_hz: float = 50.0,
    points: int = HZ_BAND_POINTS,
) -> np.ndarray:
    """Frequencies [rad/s] on which :func:`max_sensitivities` searches.

    The ``"thesis"`` grid is returned as is; the ``"hz"`` band gets the extra points around
    each plant mode whose damped frequency lies in the band.

    Parameters
    ----------
    p
        Plant parameters.
    band, fmin_hz, fmax_hz, points
        See :func:`band_omega`.

    Returns
    -------
    numpy.ndarray
        Ascending, unique frequencies [rad/s].
    """
    omega = band_omega(band, fmin_hz, fmax_hz, points)
    if band == "thesis":
        return omega
    eig = _plant_modes(p)  # its sensitivities need the decomposition next
    values = np.linalg.eigvals(p.plant_state_space().A) if eig is None else eig[0]
    values = values[values.imag > 0.0]
    offsets = _MODE_OFFSETS
    lo, hi = omega[0], omega[-1]
    parts = [omega]
    for value in values:
        if lo <= value.imag <= hi:
            extra = value.imag + max(-value.real, 1e-9 * value.imag) * offsets
            parts.append(extra[(extra >= lo) & (extra <= hi)])
    return np.unique(np.concatenate(parts))


@dataclass(frozen=True)
class SensitivityResult:
    """Maximum sensitivities of one design on one band.

    Attributes
    ----------
    band
        ``"hz"`` or ``"thesis"`` (see the module docstring).
    fmin_hz, fmax_hz
        Band edges as requested [Hz].
    omega_min_rad_s, omega_max_rad_s
        First and last frequency actually evaluated [rad/s].
    points
        Number of frequencies evaluated.
    values
        Name -> ``max_w |S_p(jw)|``.
    argmax_omega_rad_s
        Name -> frequency [rad/s] of that maximum.
    """

    band: str
    fmin_hz: float
    fmax_hz: float
    omega_min_rad_s: float
    omega_max_rad_s: float
    points: int
    values: dict[str, float] = field(default_factory=dict)
    argmax_omega_rad_s: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """Return a JSON-ready dict, including the band and its description."""
        return {
            "band": self.band,
            "band_description": _BAND_TEXT[self.band],
            "fmin_hz": self.fmin_hz,
            "fmax_hz": self.fmax_hz,
            "omega_min_rad_s": self.omega_min_rad_s,
            "omega_max_rad_s": self.omega_max_rad_s,
            "points": self.points,
            "values": dict(self.values),
            "argmax_omega_rad_s": dict(self.argmax_omega_rad_s),
        }


def max_sensitivities(
    p: PlantParameters,
    band: str = "hz",
    names: Sequence[str] = SENSITIVITY_NAMES,
    fmin_hz: float = 1.0,
    fmax_hz: float = 50.0,
    points: int = HZ_BAND_POINTS,
) -> SensitivityResult:
    """Maximum relative sensitivities ``max_w |S_p(jw)|`` over a band.

    Parameters
    ----------
    p
        Plant parameters.
    band
        ``"hz"`` (true band) or ``"thesis"`` (MATLAB grid); see the module docstring.
    names
        Parameters, default the thesis's eight (Table 3 order).
    fmin_hz, fmax_hz
        Band edges [Hz].
    points
        Log-spaced points of the ``"hz"`` band.

    Returns
    -------
    SensitivityResult
        The maxima, where they occur, and the band they were taken on.
    """
    names = _check_names(names)
    omega = sensitivity_grid(p, band, fmin_hz, fmax_hz, points)
    magnitudes = sensitivity_magnitudes(p, omega, names)
    peaks = np.argmax(magnitudes, axis=1)
    return SensitivityResult(
        band=band,
        fmin_hz=float(fmin_hz),
        fmax_hz=float(fmax_hz),
        omega_min_rad_s=float(omega[0]),
        omega_max_rad_s=float(omega[-1]),
        points=int(omega.size),
        values={name: float(magnitudes[k, peaks[k]]) for k, name in enumerate(names)},
        argmax_omega_rad_s={name: float(omega[peaks[k]]) for k, name in enumerate(names)},
    )
