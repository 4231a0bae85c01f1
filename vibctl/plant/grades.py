"""Strip grades: the deformation-resistance law of each steel grade.

Every grade uses the form of the published model's law (docs/model.md)::

    K_d = A exp(-B T) eps^n epsdot^m   [MPa],   T = absolute temperature / 1000 K,

with ``eps`` the relative reduction ``(H - h) / H`` and ``epsdot`` the mean strain
rate (1/s).  The table, :data:`vibctl.plant.params.GRADES` (next to the parameters whose
``strip_grade`` it checks), carries the coefficients and their source.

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

from vibctl.plant.params import DEFAULT_GRADE, GRADES, Grade, get_grade, grade_names

__all__ = ["Grade", "GRADES", "DEFAULT_GRADE", "grade_names", "get_grade", "deformation_resistance"]


def deformation_resistance(T_C, eps, eps_dot, grade: str = DEFAULT_GRADE):
    """Deformation resistance K_d in Pa of strip grade ``grade`` (see the module docstring)."""
    return get_grade(grade).resistance(T_C, eps, eps_dot)
