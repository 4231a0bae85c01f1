"""Damping controllers behind one small interface (:class:`~vibctl.controllers.base.Controller`)."""
from .base import Context, Controller, NoControl, Observation, SpeedPI

__all__ = ["Context", "Controller", "Observation", "NoControl", "SpeedPI"]
