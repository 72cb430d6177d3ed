"""An independent margin oracle for the tests: python-control's ``stability_margins``."""

from __future__ import annotations

import contextlib
import math
import warnings


def control_margins(p, kp: float, ki: float, period_s: float, delay: int = 1):
    """GM [dB], PM [deg] of the deployed loop by python-control (an independent method):
    the sampled PI ((Kp + Ki Ts) z - Kp)/(z - 1), the ZOH plant and sensor, z^-d."""
    import control

    from sftb_sim.plant import PlantParameters, plant_with_sensor

    ps = plant_with_sensor(p) if isinstance(p, PlantParameters) else p.plant_with_sensor()
    with _quiet():
        plant = control.ss2tf(control.c2d(control.ss(ps.A, ps.B, ps.C, ps.D), period_s, "zoh"))
        pi = control.tf([kp + ki * period_s, -kp], [1.0, -1.0], period_s)
        lag = control.tf([1.0], [1.0] + [0.0] * delay, period_s)
        gm, pm, *_ = control.stability_margins(pi * plant * lag)
    return 20.0 * math.log10(gm) if math.isfinite(gm) else math.inf, abs(pm)


@contextlib.contextmanager
def _quiet():
    """python-control warns that it falls back to its frequency-response method: expected."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield
