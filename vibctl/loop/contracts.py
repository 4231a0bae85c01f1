"""The contracts of the closed loop: what the simulator hands a controller and an estimator.

A controller is a small object with

* ``name`` (str) and ``speed_loop`` (bool: keep the stands' basic speed PI loops),
* ``reset(ctx)`` called once before a run with a :class:`Context`,
* ``__call__(obs) -> u``: the plant input vector (actuator trims in the order of
  ``ctx.model.input_names``) for one sample, from an :class:`Observation`,
* ``stats() -> dict`` (optional): solver figures such as ``failures`` and ``fallbacks``.

The simulator applies ``u`` with a zero-order hold over the sample; a ``u`` that is
non-finite or has the wrong shape, or a controller that raises, counts as a
controller failure and the last good command is held.  ``measurement_only = True``
marks a controller that reads no state (allowed without an estimator under
``conditions="field"``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Context", "Observation", "Controller"]


@dataclass(frozen=True)
class Context:
    """What a controller (and an estimator) may know before a run.

    ``model`` is the *design* model (under model mismatch the plant differs), ``trim``
    its trim at the run's initial schedule (under ``conditions="field"``: the initial
    *detected* schedule), ``dt`` the sample time in s.  ``conditions`` is ``"ideal"``
    or ``"field"``; ``meas_delay_steps`` the whole samples by which a reading lags the
    plant (the sensor model's ``delay_steps``), ``comp_delay_steps`` the samples between
    the sample a command is computed in and the one it is applied in (field: 1, the
    command of sample k acts during sample k+1), ``sensors`` the
    :class:`~vibctl.loop.sensors.SensorModel`, ``automation`` the discrete basic automation
    (:class:`~vibctl.loop.automation.BasicAutomation`, field only, else None).
    """

    model: object  # vibctl.plant.model.MillModel
    trim: object  # vibctl.plant.trim.Trim at the run's initial schedule
    dt: float  # controller sample time, s
    conditions: str = "ideal"
    meas_delay_steps: int = 0
    comp_delay_steps: int = 0
    sensors: object = None  # vibctl.loop.sensors.SensorModel
    automation: object = None  # vibctl.loop.automation.BasicAutomation under field conditions


@dataclass(frozen=True)
class Observation:
    """What a controller sees at one sample.

    ``x`` is the state the controller may use: the true plant state for state
    feedback, the estimator's estimate for output feedback.  ``y`` are the sensor
    readings (names in ``y_names``), ``p`` the schedule (strip presence etc.),
    ``d`` the estimated extra load torque per stand (N m, positive braking the
    roll, in the order of ``ctx.model.stands``) or ``None``.

    Under ``conditions="field"``: ``y`` are delayed readings (a missing reading is
    NaN), ``x`` is the estimate (all NaN without an estimator: the true state is not
    available), and ``p`` is the *detected* schedule (:mod:`vibctl.loop.events`), same
    layout as the true one, never the true one.
    """

    t: float
    x: np.ndarray
    y: np.ndarray
    y_names: tuple
    p: np.ndarray
    d: np.ndarray | None = None


@runtime_checkable
class Controller(Protocol):
    name: str
    speed_loop: bool

    def reset(self, ctx: Context) -> None: ...

    def __call__(self, obs: Observation) -> np.ndarray: ...
