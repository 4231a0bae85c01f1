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


def _base_controller(name: str):
    from .controllers.base import NoControl, SpeedPI

    if name == "none":
        return NoControl()
    if name == "pi":
        return SpeedPI()
    if name.startswith("lqr-"):
        from .controllers import lqr

        cls = {"lqr-drive": "LQRDrive", "lqr-tension": "LQRTension", "lqr-combined": "LQRCombined"}[name]
        return getattr(lqr, cls)()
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
    ctrl = _base_controller(base)
    estimator = None
    if est == "ekf":
        from .estimation import MillEKF

        estimator = MillEKF()
        ctrl.name = name
    return ctrl, estimator
