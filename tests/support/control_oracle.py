"""An independent margin oracle for the tests (not :mod:`sftb_controller.analysis.margins`).

The deployed loop is built with python-control (``c2d`` of the plant and sensor with a
zero-order hold), the sampled PI ``((Kp + Ki Ts) z - Kp)/(z - 1)`` and ``z^-d``, and evaluated
on a dense log grid up to the Nyquist frequency by direct solves of the held matrices
(transfer-function polynomials of this plant are too ill-conditioned: python-control's
``stability_margins`` on them shows crossings at 0.002 s that are not there, and on
frequency-response data it is too slow for a test). Crossings are found on the grid and
interpolated linearly: ``|L| = 1`` gives PM = 180 - |arg L|, ``Im L = 0`` with ``Re L < 0``
gives GM = -20 log10 |L| (and the Nyquist point, where L is real).
"""

from __future__ import annotations

import contextlib
import math
import warnings

import numpy as np

GRID_POINTS = 20_000


def control_margins(p, kp: float, ki: float, period_s: float, delay: int = 1):
    """GM [dB], PM [deg] (smallest, python-control's convention) of the deployed loop."""
    import control

    ps = p.plant_with_sensor()
    with _quiet():
        held = control.c2d(control.ss(ps.A, ps.B, ps.C, ps.D), period_s, "zoh")
        w = np.geomspace(1e-4, math.pi / period_s, GRID_POINTS)
        z = np.exp(1j * w * period_s)
        eye = np.eye(held.A.shape[0])
        solved = np.linalg.solve(
            z[:, None, None] * eye - held.A, np.broadcast_to(held.B, (len(z), *held.B.shape))
        )
        plant = (held.C @ solved)[:, 0, 0] + held.D[0, 0]
        response = ((kp + ki * period_s) * z - kp) / (z - 1.0) * plant * z ** (-delay)
    return _grid_margins(response)


def _grid_margins(L: np.ndarray) -> tuple[float, float]:
    """Smallest GM [dB] and PM [deg] of a sampled open-loop response (math.inf without)."""
    gms, pms = [], []
    mag = np.abs(L)
    for i in np.flatnonzero((mag[:-1] > 1.0) != (mag[1:] > 1.0)):
        t = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        value = L[i] + t * (L[i + 1] - L[i])
        pms.append(180.0 - abs(math.degrees(np.angle(value))))
    im = L.imag
    for i in np.flatnonzero(np.signbit(im[:-1]) != np.signbit(im[1:])):
        t = im[i] / (im[i] - im[i + 1])
        real = L[i].real + t * (L[i + 1].real - L[i].real)
        if real < 0.0:
            gms.append(-20.0 * math.log10(-real))
    if L[-1].real < 0.0:  # the Nyquist point: L is real there
        gms.append(-20.0 * math.log10(abs(L[-1])))
    return min(gms, default=math.inf), min(pms, default=math.inf)


@contextlib.contextmanager
def _quiet():
    """python-control's warnings about its own numerics: expected here."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield
