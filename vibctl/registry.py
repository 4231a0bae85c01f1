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
# is chosen on its linear closed loop with the estimator and both delays in it by
# vibctl.controllers.lqg_design.tune_output_feedback (csp-f2-f4; performance after tail-out, noise
# in steady; predicted trim noise <= 40 kN m, F3 torsional zeta >= 0.5 in both configurations;
# benchmarks/bench_field_design.py --tune): LQR weights x1.5, a 22 Hz input filter designed into
# the LQR (with the computation delay its state is the applied command), the EKF's load random
# walk at 1.5x the expected load rate, the tooth-line feedforward advanced 11 samples (+ the
# loop's delays).  Predicted: tooth-line ratio to pi 0.091, trim noise 39.5 kN m, zeta 0.79.
# With weights x1 the steady configuration keeps zeta 0.41-0.45 (22-26 Hz filters); a 26 Hz
# filter at x1.5 predicts 46 kN m.  The ideal-conditions tuning (50 Hz, gain 5, lead 8) gives
# 144 kN m of trim noise under field conditions.  Other +ekf designs keep gain 5.
EKF_LOAD_RW_GAIN = 5.0
LQG_LOAD_RW_GAIN = 1.5
LQR_EKF_OPTIONS = {"q": 1.5, "feedforward_lead": 11, "input_filter_hz": 22.0}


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
