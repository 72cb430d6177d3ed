"""The deployed loop as python-control objects and a MATLAB ``.mat`` file (pure).

``sftb-codesign evaluate --export FILE`` writes the loop the nodes run, in blocks a controls
engineer rebuilds it from (``L = PI * delay * plant_sensor_zoh``, negative unit feedback on the
sensed pressure):

- ``plant``: G, command u [V] -> pressure on the sample y [Pa], continuous;
- ``sensor``: H, pressure y [Pa] -> sensed pressure [Pa] (the capacitive load cell), continuous;
- ``plant_sensor_zoh``: H G held and sampled at Ts (exact zero-order hold), discrete;
- ``pi``: the sampled PI ``u_k = kp e_k + ki Ts sum_{j<=k} e_j``, i.e.
  ``C(z) = kp + ki Ts z/(z - 1)``, error [Pa] -> command [V], discrete;
- ``delay``: ``z^-d``, the command delay of d samples (a static gain of 1 when d = 0);
- ``open_loop`` ``L = pi * delay * plant_sensor_zoh`` and ``closed_loop`` (r -> sensed
  pressure, ``feedback(L, 1)``).

The continuous blocks are in the project's scaled states (:func:`sftb_sim.plant.
plant_with_sensor`: inputs and outputs in SI, each state scaled to its natural size), which
keeps the 1e12-Pa/m stiffnesses well conditioned; never convert them to transfer-function
polynomials. Note the closed loop's pole at exactly z = 1: the sensor's zero at s = 0 cancels
the PI's integrator (:mod:`sftb_controller.analysis.loops`), so that mode is uncontrollable or
unobservable and stability is judged on the other poles.

``.mat`` (``scipy.io.savemat``, MATLAB 5 format): for each block ``<name>_A``, ``_B``,
``_C``, ``_D`` (and ``Ts`` for the discrete ones), plus ``Ts``, ``delay``, ``kp``, ``ki``, the
plant parameters under ``param_<name>``, the project's figures (``gain_margin_db``,
``phase_margin_deg``, ``gain_crossover_hz``, ``phase_crossover_hz``, ``peak_sensitivity``,
``spectral_radius``) and ``howto``, the MATLAB lines that rebuild ``L``. In Python,
:func:`deployed_loop_systems` gives the python-control objects themselves (python-control
0.10's ``StateSpace`` cannot be pickled, so they are not written to a file; rebuild them from
the ``.mat`` with ``control.ss(A, B, C, D, Ts)``).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from sftb_controller.analysis.loops import LoopModel
from sftb_controller.analysis.margins import loop_margins
from sftb_sim.contracts import DEFAULT_DELAY, DEFAULT_PERIOD_S
from sftb_sim.plant import (
    PlantParameters,
    discretize_zoh,
)

__all__ = [
    "EXPORT_FORMATS",
    "ExportError",
    "check_export_path",
    "deployed_loop_systems",
    "export_loop",
]

EXPORT_FORMATS = (".mat",)
"""File suffixes :func:`export_loop` writes."""

HOWTO = (
    "P = ss(plant_sensor_zoh_A, plant_sensor_zoh_B, plant_sensor_zoh_C, plant_sensor_zoh_D, Ts);"
    " C = ss(pi_A, pi_B, pi_C, pi_D, Ts); Dl = ss(delay_A, delay_B, delay_C, delay_D, Ts);"
    " L = C * Dl * P; margin(L); T = feedback(L, 1); step(T)"
)

_BLOCKS = ("plant", "sensor", "plant_sensor_zoh", "pi", "delay", "open_loop", "closed_loop")


class ExportError(ValueError):
    """The loop cannot be exported as asked; the message says why."""


def _pi(kp: float, ki: float, period_s: float) -> tuple[np.ndarray, ...]:
    """``C(z) = kp + ki Ts z/(z - 1)``: ``x_{k+1} = x_k + e_k``, ``u_k = ki Ts x_k + c1 e_k``."""
    return (
        np.array([[1.0]]),
        np.array([[1.0]]),
        np.array([[ki * period_s]]),
        np.array([[kp + ki * period_s]]),
    )


def _delay(delay: int) -> tuple[np.ndarray, ...]:
    """``z^-d`` as a shift register of d states (a unit gain when d = 0)."""
    if delay == 0:
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.ones((1, 1))
    A = np.eye(delay, k=-1)
    B = np.zeros((delay, 1))
    B[0, 0] = 1.0
    C = np.zeros((1, delay))
    C[0, -1] = 1.0
    return A, B, C, np.zeros((1, 1))


def deployed_loop_systems(
    params: PlantParameters,
    kp: float,
    ki: float,
    period_s: float = DEFAULT_PERIOD_S,
    delay: int = DEFAULT_DELAY,
) -> dict[str, Any]:
    """The deployed loop's blocks as python-control state-space objects (module docstring).

    Parameters
    ----------
    params
        Plant parameters.
    kp, ki
        PI gains [V/Pa], [V/(Pa*s)].
    period_s
        Controller period Ts [s].
    delay
        Command delay d [samples].

    Returns
    -------
    dict
        Block name -> ``control.StateSpace`` (``plant``, ``sensor``, ``plant_sensor_zoh``,
        ``pi``, ``delay``, ``open_loop``, ``closed_loop``).
    """
    import control

    plant, sensor = params.plant_state_space(), params.sensor_state_space()
    both = params.plant_with_sensor()
    Ad, Bd = discretize_zoh(both, period_s)
    systems: dict[str, Any] = {
        "plant": control.ss(
            plant.A, plant.B, plant.C, plant.D, name="plant", inputs=["u [V]"], outputs=["y [Pa]"]
        ),
        "sensor": control.ss(
            sensor.A,
            sensor.B,
            sensor.C,
            sensor.D,
            name="sensor",
            inputs=["y [Pa]"],
            outputs=["sensed [Pa]"],
        ),
        "plant_sensor_zoh": control.ss(
            Ad,
            Bd,
            both.C,
            both.D,
            period_s,
            name="plant_sensor_zoh",
            inputs=["u [V]"],
            outputs=["sensed [Pa]"],
        ),
        "pi": control.ss(
            *_pi(kp, ki, period_s), period_s, name="pi", inputs=["e [Pa]"], outputs=["u [V]"]
        ),
        "delay": control.ss(
            *_delay(int(delay)), period_s, name="delay", inputs=["u [V]"], outputs=["u delayed [V]"]
        ),
    }
    L = control.series(systems["pi"], systems["delay"], systems["plant_sensor_zoh"])
    systems["open_loop"] = L
    systems["closed_loop"] = control.feedback(L, 1)
    return systems


def _figures(params: PlantParameters, kp: float, ki: float, period_s: float, delay: int) -> dict:
    m = loop_margins(params, kp, ki, LoopModel("deployed", period_s, delay))

    def plain(value: float | None) -> float:
        return math.nan if value is None else float(value)

    return {
        "gain_margin_db": plain(m.gain_db),
        "phase_margin_deg": plain(m.phase_deg),
        "gain_crossover_hz": plain(m.gain_crossover_hz),
        "phase_crossover_hz": plain(m.phase_crossover_hz),
        "peak_sensitivity": plain(m.peak_sensitivity),
        "spectral_radius": plain(m.spectral_radius),
        "stable": bool(m.stable),
    }


def check_export_path(path: str | os.PathLike[str]) -> Path:
    """The absolute path :func:`export_loop` would write, checked before any work.

    Parameters
    ----------
    path
        The file asked for.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ExportError
        On another suffix than :data:`EXPORT_FORMATS` or a missing folder.
    """
    path = Path(path).resolve()
    if path.suffix not in EXPORT_FORMATS:
        raise ExportError(
            f"--export {path.name}: the suffix must be one of {', '.join(EXPORT_FORMATS)}"
        )
    if not path.parent.is_dir():
        raise ExportError(f"--export {path}: folder {path.parent} does not exist")
    return path


def export_loop(
    path: str | os.PathLike[str],
    params: PlantParameters,
    kp: float,
    ki: float,
    period_s: float = DEFAULT_PERIOD_S,
    delay: int = DEFAULT_DELAY,
) -> Path:
    """Write the deployed loop to a MATLAB ``.mat`` file (see the module docstring).

    Parameters
    ----------
    path
        File to write; its folder must exist.
    params
        Plant parameters.
    kp, ki
        PI gains [V/Pa], [V/(Pa*s)].
    period_s, delay
        Controller period [s] and command delay [samples].

    Returns
    -------
    pathlib.Path
        The absolute path written.

    Raises
    ------
    ExportError
        On another suffix or a missing folder.
    """
    path = check_export_path(path)
    import scipy.io

    systems = deployed_loop_systems(params, kp, ki, period_s, delay)
    figures = _figures(params, kp, ki, period_s, delay)

    content: dict[str, Any] = {
        "Ts": float(period_s),
        "delay": float(delay),
        "kp": float(kp),
        "ki": float(ki),
        "howto": HOWTO,
        **{k: float(v) for k, v in figures.items()},
        **{f"param_{k}": float(v) for k, v in params.as_dict().items() if _is_number(v)},
    }
    for name in _BLOCKS:
        block = systems[name]
        for part in "ABCD":
            content[f"{name}_{part}"] = np.asarray(getattr(block, part), dtype=float)
        if block.dt:
            content[f"{name}_Ts"] = float(block.dt)
    scipy.io.savemat(path, content, oned_as="column")
    return path


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
