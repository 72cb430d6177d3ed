"""The thesis's published designs and sensitivity tables, shared by the unit tests.

The printed tables are as the thesis shows them (MATLAB "format short" / "short e"), in
:data:`sftb_sim.plant.SENSITIVITY_NAMES` order; :func:`as_printed` formats a computed value
the same way for an exact comparison.
"""

from __future__ import annotations

from sftb_sim.plant import PlantParameters

#: The thesis's Table 7 design (the manually tuned mechanism) [kg, N/m, N*s/m].
TABLE7 = PlantParameters(m1=0.746, m2=0.746, m3=1.373, k12=53058.0, ks=296.0, b1=100.0, b2=1000.0)
#: Table 3: max relative sensitivities of the Table 1 design on the thesis's grid [1].
TABLE3 = ("1.2300e-06", "0.2243", "0.7757", "1.3561e-05", "0.0011", "1.6936e-06", "1.4240e-05",
          "1.2352e-14")  # fmt: skip
#: Table 8: the same of the Table 7 design [1].
TABLE8 = ("5.7787e-07", "0.4669", "0.5331", "2.7229e-05", "7.6341e-04", "1.6935e-06",
          "2.8592e-05", "2.4802e-14")  # fmt: skip
#: Max relative sensitivities of the Table 1 design on the true 1-50 Hz band [1].
TRUE_BAND = {"ks": 1.2304e-6, "k0": 0.5553, "k12": 0.7757, "kc": 3.586e-4, "b1": 0.5286,
             "b2": 6.136e-4, "kt": 3.524e-4, "bt": 1.107e-10}  # fmt: skip


def as_printed(value: float, printed: str) -> str:
    """Format ``value`` the way the thesis printed ``printed`` (4 decimals, fixed or exponent).

    Parameters
    ----------
    value
        A computed sensitivity [1].
    printed
        The table's entry it is compared with.

    Returns
    -------
    str
    """
    return f"{value:.4e}" if "e" in printed else f"{value:.4f}"
