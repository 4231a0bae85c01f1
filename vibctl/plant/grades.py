"""Strip grades: the deformation-resistance law of each steel grade.

Every grade uses the form of the published model's law (docs/model.md)::

    K_d = A exp(-B T) eps^n epsdot^m   [MPa],   T = absolute temperature / 1000 K,

with ``eps`` the relative reduction ``(H - h) / H`` and ``epsdot`` the mean strain
rate (1/s).  The table below carries the coefficients and their source.

* ``SPA-H`` (default): the weathering steel of the measured passes (Cu-Cr-Ni-P
  alloyed, "container strip"); coefficients of the published model (docs/model.md),
  the law the published model uses.
* ``SPHC``: plain low-carbon hot-rolled sheet (JIS G 3131, C <= 0.15 %, here
  0.05 %).  No published fit of this form exists for it; the coefficients are a
  least-squares fit (in log space) of Misaka's mean deformation resistance of
  plain carbon steels, ``sigma = exp(0.126 - 1.75 C + 0.594 C^2 + (2851 + 2968 C
  - 1120 C^2) / T_K) eps_t^0.21 epsdot^0.13`` kgf/mm^2 (Misaka & Yoshimoto, J.
  Japan Soc. Technol. Plasticity 8 (1967) 414-422), times 1.15 for plane strain,
  with ``eps_t = ln(1 / (1 - eps))``, over 900-1050 degC, reductions 0.2-0.6 and
  5-100 1/s (largest deviation 1.4 %).  At the F3 pass SPA-H is 1.35 x harder,
  which is the published finding that the harder SPA-H raises the load markedly.

Examples
--------
>>> round(deformation_resistance(971.53, 0.5, 44.0, "SPA-H") / 1e6, 1)   # MPa
267.5
>>> grade_names()
('SPA-H', 'SPHC')
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from vibctl.plant.params import ParameterError

__all__ = ["Grade", "GRADES", "DEFAULT_GRADE", "grade_names", "get_grade", "deformation_resistance"]


@dataclass(frozen=True)
class Grade:
    """Coefficients of ``K_d = A exp(-B T) eps^n epsdot^m`` (MPa, ``T`` in 1000 K) and their source."""

    name: str
    A_MPa: float
    B: float
    n: float
    m: float
    description: str
    source: str

    def resistance(self, T_C, eps, eps_dot):
        """Deformation resistance in Pa at entry temperature ``T_C`` (degC)."""
        T = (T_C + 273.15) / 1000.0
        return self.A_MPa * 1e6 * math.exp(-self.B * T) * eps**self.n * eps_dot**self.m


GRADES: dict[str, Grade] = {
    "SPA-H": Grade("SPA-H", 5922.5, 2.95, -0.01, 0.15,
                   "weathering steel (Cu-Cr-Ni-P), the measured container-strip passes",
                   "the published model's law (docs/model.md)"),
    "SPHC": Grade("SPHC", 1610.5, 1.928, 0.269, 0.13,
                  "plain low-carbon hot-rolled sheet, C 0.05 %",
                  "fit of Misaka & Yoshimoto (1967) plain-carbon-steel law, C = 0.05 %, x 1.15 plane strain, "
                  "900-1050 degC, eps 0.2-0.6, 5-100 1/s (within 1.4 %)"),
}
DEFAULT_GRADE = "SPA-H"


def grade_names() -> tuple[str, ...]:
    """Names of the strip grades in the table."""
    return tuple(GRADES)


def get_grade(name: str) -> Grade:
    """The grade called ``name``; :class:`~vibctl.plant.params.ParameterError` naming the valid ones otherwise."""
    try:
        return GRADES[name]
    except (KeyError, TypeError):
        raise ParameterError(f"unknown strip grade {name!r}; valid: {', '.join(GRADES)}") from None


def deformation_resistance(T_C, eps, eps_dot, grade: str = DEFAULT_GRADE):
    """Deformation resistance K_d in Pa of strip grade ``grade`` (see the module docstring)."""
    return get_grade(grade).resistance(T_C, eps, eps_dot)
