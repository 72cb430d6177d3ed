"""Every figure of one design (plant parameters + PI gains) on one loop model (pure).

:func:`evaluate_design` is what ``sftb-codesign evaluate`` prints and what the co-design
reports for its initial and final designs: chirp-trial indices, sensitivity maxima on both
bands, margins and the closed-loop stability verdict, each labelled with its band or loop.
"""

from __future__ import annotations

from typing import Any

from sftb_controller.analysis.loops import DEPLOYED_LOOP, LoopModel, closed_loop_poles
from sftb_controller.analysis.margins import loop_margins
from sftb_controller.chirp import ChirpProfile
from sftb_optimizer.design.sensitivity import BANDS, max_sensitivities
from sftb_optimizer.design.simulate import simulate_trial
from sftb_sim.plant import PlantParameters
from sftb_sim.validation import finite_or_none


def evaluate_design(
    params: PlantParameters,
    kp: float,
    ki: float,
    profile: ChirpProfile,
    loop: LoopModel = DEPLOYED_LOOP,
) -> dict[str, Any]:
    """Evaluate a design and return a JSON-ready dict.

    Parameters
    ----------
    params
        Plant, load-cell and noise parameters.
    kp, ki
        PI gains [V/Pa], [V/(Pa*s)].
    profile
        The chirp trial (amplitude, sweep, noise seed).
    loop
        The deployed loop (sampled PI at the model's period and delay, ZOH plant: the loop the
        nodes run) or the continuous one (the thesis's loop; its period is the noise hold).

    Returns
    -------
    dict
        ``iae ise itae itse`` [Pa*s, Pa^2*s, Pa*s^2, Pa^2*s^2] (None when the run diverged),
        ``max_abs_error_pa``, ``samples``, ``stable`` (closed-loop poles), ``stable_run``,
        ``max_sensitivity`` ``{"hz": {...}, "thesis": {...}}`` with ``sensitivity_bands``
        describing them, ``margins`` (dB, deg; None when infinite), ``poles``,
        ``parameters`` (every plant parameter and the gains), ``loop`` and ``profile``.
    """
    sim = simulate_trial(params, kp, ki, profile, loop=loop)
    sens = {band: max_sensitivities(params, band=band) for band in BANDS}
    margins = loop_margins(params, kp, ki, loop)
    poles = closed_loop_poles(params, kp, ki, loop)
    m = sim.metrics
    return {
        "iae": finite_or_none(m.iae),
        "ise": finite_or_none(m.ise),
        "itae": finite_or_none(m.itae),
        "itse": finite_or_none(m.itse),
        "max_abs_error_pa": finite_or_none(m.max_abs_error_pa),
        "samples": int(sim.t_s.size),
        "stable": bool(poles.stable),
        "stable_run": bool(sim.stable_run),
        "diverged_at_s": sim.diverged_at_s,
        "saturated_samples": int(sim.saturated_samples),
        "max_sensitivity": {band: dict(s.values) for band, s in sens.items()},
        "sensitivity_bands": {
            band: {k: v for k, v in s.to_json().items() if k not in ("values",)}
            for band, s in sens.items()
        },
        "margins": margins.to_json(),
        "poles": {
            "cancelled_modes": poles.cancelled_modes,
            "spectral_radius": poles.spectral_radius,
            "max_real_part_rad_s": poles.max_real_part_rad_s,
        },
        "parameters": {**params.as_dict(), "kp": kp, "ki": ki},
        "loop": loop.description,
        "profile": sim.summary()["profile"],
    }
