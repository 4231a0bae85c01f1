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


# Output feedback: the EKF's load-torque estimate lags the 17-18 Hz tooth lines (random-walk
# disturbance model); the LQR feeds it forward with an 8-sample lead and low-passes its trim at
# 50 Hz against estimation noise.  Measured on csp-f2-f4 tail-out (F3 oscillation after the
# event / PI): 0.096 with these settings, trim noise 0.34 MN m RMS (EKF load_rw_gain 5);
# 0.084 with the EKF default gain 20 and lead 5, but 0.67 MN m RMS of trim noise.
EKF_LOAD_RW_GAIN = 5.0
LQR_EKF_OPTIONS = {"feedforward_lead": 8, "input_filter_hz": 50.0}
# nmpc-drive on the EKF's estimate: a cheaper input rate (the estimate's noise would otherwise
# drive the trim bang-bang between its bounds) and a lighter twist-rate weight; the tooth-line
# states of the disturbance model advanced by 10 samples against the lag of the EKF's random-walk
# load-torque estimate.  Measured under field conditions, csp-f2-f4 tail-out, F3 after the event /
# pi, seed 0 (with the delay-compensating EKF): 0.230 with the state-feedback tuning, 0.113 with
# these settings, QP fast path on every sample.
NMPC_EKF_OPTIONS = {"weights": {"input_rate": (1.0, 7e3), "twist_rate": (1.0, 0.01)}, "line_lead": 10.0,
                    "tension_floor": 0.3, "qp_tol": 1e-6}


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
        opts = NMPC_EKF_OPTIONS if output_feedback and name == "nmpc-drive" else {}
        return getattr(nmpc, cls)(**opts)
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

        estimator = MillEKF(tuning=EKFTuning(load_rw_gain=EKF_LOAD_RW_GAIN))
        ctrl.name = name
    return ctrl, estimator
