"""Controller names (DESIGN section 4) to controller and estimator objects.

``none``, ``pi``, ``lqr-drive``, ``lqr-tension``, ``lqr-combined``, ``nmpc-drive``,
``nmpc-tension``; a state-feedback design with ``+ekf`` appended runs as output
feedback on the EKF's estimate (e.g. ``lqr-drive+ekf``).
"""
from __future__ import annotations

from .params import ParameterError

__all__ = ["CONTROLLER_NAMES", "make_controller", "controller_names"]

_BASE = ("none", "pi", "lqr-drive", "lqr-tension", "lqr-combined", "nmpc-drive", "nmpc-tension")
CONTROLLER_NAMES = _BASE + tuple(f"{n}+ekf" for n in _BASE if n not in ("none", "pi"))


def controller_names() -> tuple[str, ...]:
    return CONTROLLER_NAMES


# Output feedback.  The drive-side LQR's output-feedback design (lqr-drive+ekf, lqr-combined+ekf)
# is tuned on its linear closed loop with the estimator and both delays in it
# (vibctl.controllers.lqg_design): a 30 Hz input filter designed into the LQR (with the
# computation delay it is the applied command's state), the EKF's load random walk at 1.5x the
# expected load rate (the smallest trim noise), the tooth-line feedforward advanced 12 samples
# (+ the loop's delays).  csp-f2-f4, --conditions field: predicted torque-trim noise above 30 Hz
# 48.7 kN m (simulated 47-49), F3 after tail-out 0.15-0.16 of pi; load_rw_gain 5 with a 50 Hz
# filter: 0.12 of pi but 126-161 kN m of trim noise.  Other +ekf designs keep gain 5.
EKF_LOAD_RW_GAIN = 5.0
LQG_LOAD_RW_GAIN = 1.5
LQR_EKF_OPTIONS = {"feedforward_lead": 12, "input_filter_hz": 30.0}


def _base_controller(name: str, output_feedback: bool = False):
    from .controllers.base import NoControl, SpeedPI

    if name == "none":
        return NoControl()
    if name == "pi":
        return SpeedPI()
    if name.startswith("lqr-"):
        from .controllers import lqr

        cls = {"lqr-drive": "LQRDrive", "lqr-tension": "LQRTension", "lqr-combined": "LQRCombined"}[name]
        opts = LQR_EKF_OPTIONS if output_feedback and name != "lqr-tension" else {}
        return getattr(lqr, cls)(**opts)
    if name.startswith("nmpc-"):
        from .controllers import nmpc

        cls = {"nmpc-drive": "NMPCDrive", "nmpc-tension": "NMPCTension"}[name]
        return getattr(nmpc, cls)()
    raise KeyError(name)


def make_controller(name: str):
    """Return ``(controller, estimator_or_None)`` for a controller name.

    Examples
    --------
    >>> c, e = make_controller("pi")
    >>> c.name, e
    ('pi', None)
    """
    if name not in CONTROLLER_NAMES:
        raise ParameterError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLER_NAMES)}")
    base, _, est = name.partition("+")
    ctrl = _base_controller(base, output_feedback=est == "ekf")
    estimator = None
    if est == "ekf":
        from .estimation import EKFTuning, MillEKF

        g = LQG_LOAD_RW_GAIN if base in ("lqr-drive", "lqr-combined") else EKF_LOAD_RW_GAIN
        estimator = MillEKF(tuning=EKFTuning(load_rw_gain=g))
        ctrl.name = name
    return ctrl, estimator
