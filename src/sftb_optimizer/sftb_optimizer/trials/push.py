"""Pure decisions of a co-design's verification and gain push (no rclpy).

How far a live trial may be from the prediction, whether a design is verified on this loop
at all (integrated designs belong to a redesigned machine: on a rig they are recommended,
never run or pushed), and why its gains are not pushed (margins at the controller's own
period and delay, live vs predicted, the constraints). The optimizer node asks the loop and
the controller for the facts; these functions decide and word the outcome.
"""

from __future__ import annotations

import math
from typing import Any

from sftb_controller.analysis.loops import LoopModel
from sftb_controller.analysis.margins import loop_margins

#: Relative difference allowed between a live lockstep trial and the prediction [1]. The
#: lockstep loop runs the offline arithmetic, so anything above rounding is a fault.
TWIN_TOLERANCE = 1e-6
#: The same on a rig, where the model is only a model [1] (without a model file's noise).
RIG_TOLERANCE = 0.10
#: On a rig with a fitted model, a live IAE may differ from the predicted one by
#: ``RIG_IAE_NOISE_FACTOR * sqrt(2 * noise_variance) * duration`` [Pa*s]:
#: ``|IAE_live - IAE_model| <= int |y_live - y_model| dt <= T * rms(y_live - y_model)``
#: (Cauchy-Schwarz), and with the model right ``y_live - y_model`` is two independent noise
#: records of the fit's residual variance (rms ``sqrt(2) s``); the factor 3 covers the
#: closed loop's answer to that noise and what the fit left unexplained.
RIG_IAE_NOISE_FACTOR = 3.0


def relative_tolerance(source: str, tolerance: float = 0.0) -> float:
    """The relative live-vs-predicted tolerance [1]: ``tolerance`` when > 0, else the
    source's default (:data:`TWIN_TOLERANCE` on ``"twin"``, :data:`RIG_TOLERANCE` on a rig)."""
    return float(tolerance) or (TWIN_TOLERANCE if source == "twin" else RIG_TOLERANCE)


def verification_tolerance(
    objective: str,
    predicted: float,
    duration_s: float,
    *,
    source: str,
    tolerance: float = 0.0,
    model_noise_variance: float | None = None,
) -> float:
    """How far a live index may be from the predicted one [the index's unit].

    Parameters
    ----------
    objective : str
        The index compared (``"iae"``, ...).
    predicted : float
        The predicted index.
    duration_s : float
        The trial's length [s].
    source : {"twin", "rig"}
        What the loop runs on.
    tolerance : float
        The user's relative tolerance [1] (0: none given).
    model_noise_variance : float or None
        ``noise_variance`` [Pa^2] of a rig's model file (None: no model file).

    Returns
    -------
    float
        On a rig with a model file, the IAE and no user tolerance,
        :data:`RIG_IAE_NOISE_FACTOR` times the noise bound over ``duration_s``; else
        :func:`relative_tolerance` times ``|predicted|``.
    """
    noise_bound = model_noise_variance is not None and not tolerance > 0.0
    if source == "rig" and objective == "iae" and noise_bound:
        return RIG_IAE_NOISE_FACTOR * math.sqrt(2.0 * model_noise_variance) * duration_s
    return relative_tolerance(source, tolerance) * abs(predicted)


def verification_refusal(mode: str, source: str) -> str:
    """Why a design is not run on this loop ("" when it is): integrated gains on a rig."""
    if mode == "integrated" and source == "rig":
        return (
            "integrated gains belong to the redesigned machine: not run on this rig "
            "(the design is reported as recommended parameters)"
        )
    return ""


def live_comparison(
    objective: str,
    live: float | None,
    predicted: float | None,
    tolerance: float,
    late: str = "",
) -> tuple[bool, str]:
    """Whether the live index matches the prediction, and the sentence that says so.

    Parameters
    ----------
    objective : str
        The index's name.
    live, predicted : float or None
        Live and predicted index (None: no verified trial, or no prediction).
    tolerance : float
        Allowed ``|live - predicted|`` [the index's unit].
    late : str
        A rig's note on late commands (:func:`~sftb_optimizer.trials.checks.late_command_note`).

    Returns
    -------
    matches : bool
        Both known and within the tolerance.
    message : str
        ``""`` without a live index, else ``"live <objective> ... vs predicted ... (...)"``.
    """
    matches = live is not None and predicted is not None and abs(live - predicted) <= tolerance
    if live is None:
        return matches, ""
    return matches, (
        f"live {objective} {live:.6g} vs predicted {predicted:.6g} "
        f"({'within' if matches else 'outside'} the tolerance {tolerance:.3g}"
        + (f"; {late}, which the prediction does not have)" if late else ")")
    )


def push_reasons(
    design: Any, controller_period_s: Any, controller_delay: Any, matches: bool, source: str
) -> list[str]:
    """Why a design's gains must not be pushed to the controller (empty: push them).

    Parameters
    ----------
    design : CodesignResult
        The co-design's result (``params``, ``kp``, ``ki``, ``constraints_satisfied`` and
        ``config`` with ``mode``, ``min_gm_db``, ``min_pm_deg``).
    controller_period_s : float
        The controller's actual period [s].
    controller_delay : int
        The controller's actual command delay [samples].
    matches : bool
        The live trial matched the prediction (:func:`live_comparison`).
    source : {"twin", "rig"}
        What the loop runs on.

    Returns
    -------
    list of str
        The margins at the controller's period and delay below the floor, a live trial off
        the prediction, a constraint broken, integrated gains on a rig: each reason once.
    """
    cfg = design.config
    reasons = []
    at_controller = LoopModel("deployed", float(controller_period_s), int(controller_delay))
    margins = loop_margins(design.params, design.kp, design.ki, at_controller)
    if not (
        margins.stable and margins.gain_db >= cfg.min_gm_db and margins.phase_deg >= cfg.min_pm_deg
    ):
        reasons.append(
            f"margins at the controller's period {controller_period_s:g} s and delay "
            f"{controller_delay}: GM {margins.gain_db:.3g} dB, PM {margins.phase_deg:.3g} "
            f"deg below the floor {cfg.min_gm_db:g} dB / {cfg.min_pm_deg:g} deg"
        )
    if not matches:
        reasons.append("the live trial does not match the prediction")
    if not design.constraints_satisfied:
        reasons.append("the design does not meet every constraint")
    if cfg.mode == "integrated" and source == "rig":
        reasons.append("integrated gains belong to the redesigned machine, not this rig")
    return reasons


def pushed_note(kp: float, ki: float, controller: str, mode: str) -> str:
    """The sentence of a push: the gains [V/Pa], [V/(Pa*s)] and where they went."""
    return f"pushed kp={kp:g} ki={ki:g} to {controller}" + (
        " (the twin now models the recommended design)" if mode == "integrated" else ""
    )
