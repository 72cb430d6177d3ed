"""Matrices of the continuous loop of :mod:`sftb_optimizer.design.simulate`, batched over plants.

The closed loop ``X = [plant + sensor states, integral I [V]]`` of the continuous PI, and its
exact propagation over a step for a quadratic reference (Van Loan), as the arrays the kernels
of :mod:`sftb_optimizer.design.loop_kernels` take.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg

from sftb_controller.pi import PIConfig
from sftb_optimizer.design.loop_kernels import SATURATION_SUBSTEPS
from sftb_sim.plant import PlantParameters

__all__ = ["linear_closed_loop", "plant_arrays", "saturation_arrays", "step_arrays"]


def plant_arrays(params: Sequence[PlantParameters]) -> tuple[np.ndarray, ...]:
    """Stacked scaled A (n, 7, 7), B (n, 7), C (n, 7) of the plants with their load cell."""
    models = [p.plant_with_sensor() for p in params]
    return (
        np.stack([m.A for m in models]),
        np.stack([m.B[:, 0] for m in models]),
        np.stack([m.C[0] for m in models]),
    )


def _node_to_generator(h: float) -> np.ndarray:
    """Map values of a quadratic at s = 0, h/2, h to its value, slope and curvature at 0."""
    return np.array(
        [[1.0, 0.0, 0.0], [-3.0 / h, 4.0 / h, -1.0 / h], [4.0 / h**2, -8.0 / h**2, 4.0 / h**2]]
    )


def _propagators(
    m: np.ndarray, bw: np.ndarray, bl: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact propagation of ``X' = m X + bw w + bl L`` over ``h`` for quadratic ``w``.

    The system is augmented with the generator of the quadratic (``w, w', w''``) and the
    constant ``L`` and exponentiated (Van Loan), batched over the leading axis.  Returns
    ``E(h/2)`` and ``E(h)`` of the augmented system, shape (n, 12, 12).
    """
    n, k = bw.shape
    aug = np.zeros((n, k + 4, k + 4))
    aug[:, :k, :k] = m
    aug[:, :k, k] = bw
    aug[:, k, k + 1] = 1.0
    aug[:, k + 1, k + 2] = 1.0
    aug[:, :k, k + 3] = bl
    half = scipy.linalg.expm(aug * (0.5 * h))
    return half, half @ half


def linear_closed_loop(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, kp: np.ndarray, ki: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous PI loop ``X = [x, I]``: ``X' = M X + bw (r - n)``, batched over plants."""
    n, k = b.shape
    m = np.zeros((n, k + 1, k + 1))
    m[:, :k, :k] = a - kp[:, None, None] * b[:, :, None] * c[:, None, :]
    m[:, :k, k] = b
    m[:, k, :k] = -ki[:, None] * c
    bw = np.concatenate([kp[:, None] * b, ki[:, None]], axis=1)
    return m, bw


def step_arrays(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, kp: np.ndarray, ki: np.ndarray, h: float
) -> tuple[np.ndarray, ...]:
    """Kernel arrays ``phi_t, g, fn, mid, c8`` of the unsaturated continuous loop."""
    m, bw = linear_closed_loop(a, b, c, kp, ki)
    n, k = bw.shape
    half, full = _propagators(m, bw, np.zeros_like(bw), h)
    to_gen = _node_to_generator(h)
    c8 = np.concatenate([c, np.zeros((n, 1))], axis=1)
    phi_t = np.ascontiguousarray(full[:, :k, :k].transpose(0, 2, 1))
    g = np.ascontiguousarray(full[:, :k, k : k + 3] @ to_gen)
    fn = np.ascontiguousarray(-full[:, :k, k])
    # Rows (output, integral) of the propagation to the step's middle.
    rows = np.zeros((n, 2, k))
    rows[:, 0] = c8
    rows[:, 1, k - 1] = 1.0
    mid = np.empty((n, 2, k + 4))
    mid[:, :, :k] = rows @ half[:, :k, :k]
    mid[:, :, k : k + 3] = rows @ (half[:, :k, k : k + 3] @ to_gen)
    mid[:, :, k + 3] = -(rows @ half[:, :k, k : k + 1])[:, :, 0]
    return phi_t, g, fn, mid, c8


def saturation_arrays(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, cfg: PIConfig, h: float
) -> tuple[np.ndarray, ...]:
    """Sub-step arrays of one plant for the modes linear, saturated, saturated and frozen."""
    k = b.size
    kp, ki = cfg.kp, cfg.ki
    lin_m, lin_bw = linear_closed_loop(a[None], b[None], c[None], np.array([kp]), np.array([ki]))
    sat_m = np.zeros((k + 1, k + 1))
    sat_m[:k, :k] = a
    sat_bw = np.zeros(k + 1)
    sat_bl = np.concatenate([b, [0.0]])
    frozen_m, frozen_bw, frozen_bl = sat_m.copy(), sat_bw.copy(), sat_bl.copy()
    if cfg.anti_windup == "back_calculation":
        gain = cfg.tracking_gain / cfg.period_s  # 1/Tt [1/s]
        sat_m[k, :k] = (gain * kp - ki) * c
        sat_m[k, k] = -gain
        sat_bw[k] = ki - gain * kp
        sat_bl[k] = gain
    else:
        sat_m[k, :k] = -ki * c
        sat_bw[k] = ki
    m = np.stack([lin_m[0], sat_m, frozen_m])
    bw = np.stack([lin_bw[0], sat_bw, frozen_bw])
    bl = np.stack([np.zeros(k + 1), sat_bl, frozen_bl])
    hs = h / SATURATION_SUBSTEPS
    _, full = _propagators(m, bw, bl, hs)
    n = k + 1
    return (
        np.ascontiguousarray(full[:, :n, :n].transpose(0, 2, 1)),
        np.ascontiguousarray(full[:, :n, n : n + 3] @ _node_to_generator(hs)),
        np.ascontiguousarray(-full[:, :n, n]),
        np.ascontiguousarray(full[:, :n, n + 3]),
    )
