"""The contracts of the closed loop: what the simulator hands a controller and an estimator.

The ground floor of :mod:`vibctl.loop`: plain types and protocols, importing nothing of the
package at run time (the model, trim, sensor and automation types are named for type
checkers only).

A controller (:class:`Controller`) is a small object with

* ``name`` (str) and ``speed_loop`` (bool: keep the stands' basic speed PI loops),
* ``reset(ctx)`` called once before a run with a :class:`Context`,
* ``__call__(obs) -> u``: the plant input vector (actuator trims in the order of
  ``ctx.model.input_names``) for one sample, from an :class:`Observation`,
* ``stats() -> dict`` (optional): solver figures such as ``failures`` and ``fallbacks``.

The simulator applies ``u`` with a zero-order hold over the sample; a ``u`` that is
non-finite or has the wrong shape, or a controller that raises, counts as a
controller failure and the last good command is held.  ``measurement_only = True``
marks a controller that reads no state (allowed without an estimator under
``conditions="field"``); ``zero_input = True`` one that never applies a trim (the
simulator may then integrate the record in compiled blocks).

Optionally, ``compiled_sample(ctx, estimate) -> program`` (after ``reset``; None where the
sample needs Python) offers the controller's sample as CasADi for the compiled loop
(:mod:`vibctl.loop.compiled`): the program has ``function(s, x, d, p, skip) -> (s_next, u, event,
saturated)`` on a state vector ``s``, ``state()`` (the controller's state as ``s``),
``decide(s, x, p) -> program`` (what Python decides at a sample whose ``event`` is 1, e.g. a gain
switch; the sample then runs again with ``skip`` 1) and ``finish(s, saturated_samples)`` (the
state and counts written back).  An estimator may offer ``compiled_sample(ctx) -> program`` (after
``reset``) with ``function(s, y, u_new, p_new, t_new, applied, flags, params) -> (s_next, x_est,
info)``, ``params``, ``state()``, ``flags(n)`` and ``advance(s, n, rejected, p_last, t_last)``
(see :class:`vibctl.estimation.ekf.EKFSampleProgram`).  The simulator knows both only through these.

An estimator (:class:`Estimator`) is reset once with the :class:`Context` and the names of
the readings, then updated every sample, before the controller, with the readings, the
input that acted over the last sample, the schedule, the time and the basic automation's
torque reference that acted with it; it returns the state estimate the controller sees in
:attr:`Observation.x` and the load-torque estimate in :attr:`Observation.d`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # named for type checkers; not imported at run time
    from vibctl.loop.automation import BasicAutomation
    from vibctl.loop.sensors import SensorModel
    from vibctl.plant.model import MillModel
    from vibctl.plant.trim import Trim

__all__ = ["Context", "Observation", "Controller", "Estimator"]


@dataclass(frozen=True)
class Context:
    """What a controller (and an estimator) may know before a run.

    Attributes
    ----------
    model : MillModel
        The *design* model (under model mismatch the plant differs).
    trim : Trim
        The design model's trim at the run's initial schedule (under ``conditions="field"``:
        the initial *detected* schedule).
    dt : float
        Controller sample time, s.
    conditions : str
        ``"ideal"`` or ``"field"``.
    meas_delay_steps : int
        Whole samples by which a reading lags the plant (the sensor model's ``delay_steps``).
    comp_delay_steps : int
        Samples between the sample a command is computed in and the one it is applied in
        (field: 1, the command of sample k acts during sample k+1).
    sensors : SensorModel or None
        The :class:`~vibctl.loop.sensors.SensorModel` of the readings.
    automation : BasicAutomation or None
        The discrete basic automation (:class:`~vibctl.loop.automation.BasicAutomation`) under
        field conditions, else None.  Its torque reference reaches an estimator and a
        controller each sample as :attr:`Observation.torque_automation`.
    """

    model: MillModel
    trim: Trim
    dt: float
    conditions: str = "ideal"
    meas_delay_steps: int = 0
    comp_delay_steps: int = 0
    sensors: SensorModel | None = None
    automation: BasicAutomation | None = None


@dataclass(frozen=True)
class Observation:
    """What a controller sees at one sample.

    Under ``conditions="field"``: ``y`` are delayed readings (a missing reading is
    NaN), ``x`` is the estimate (all NaN without an estimator: the true state is not
    available), and ``p`` is the *detected* schedule (:mod:`vibctl.loop.events`), same
    layout as the true one, never the true one.

    Attributes
    ----------
    t : float
        Sample time, s.
    x : numpy.ndarray, shape ``(nx,)``
        The state the controller may use: the true plant state for state feedback, the
        estimator's estimate for output feedback.
    y : numpy.ndarray, shape ``(m,)``
        Sensor readings, SI units, names in ``y_names``.
    y_names : tuple of str
        Names of the readings.
    p : numpy.ndarray, shape ``(np,)``
        The schedule (strip presence etc.).
    d : numpy.ndarray, shape ``(n_stands,)``, or None
        Estimated extra load torque per stand, N m, positive braking the roll, in the order
        of ``ctx.model.stands``.
    torque_automation : numpy.ndarray, shape ``(n_stands,)``, or None
        Field conditions: the basic automation's torque reference per stand (N m, in the
        order of ``ctx.model.stands``) that acted on the plant over the last sample, added
        there to the controller's torque trim (before the first sample: the automation's
        initial torque reference).  None under ideal conditions.
    events : tuple of dict
        The strip events known by this sample (``{"event", "signal", "t", "source", "t_est"}``, times
        in s: ``t`` when it was known, ``t_est`` when it happened): under field conditions the event
        detection's (:class:`~vibctl.loop.events.EventDetector`), the first of them ``head_track``:
        a head on its way to ``stand``, seen biting the stand before it (``signal``) by that stand's
        load cell and hot-metal detector before the run
        (:func:`~vibctl.loop.events.heads_in_flight`); under ideal conditions only ``head_track``
        with the true time (source ``"schedule"``).
    """

    t: float
    x: np.ndarray
    y: np.ndarray
    y_names: tuple
    p: np.ndarray
    d: np.ndarray | None = None
    torque_automation: np.ndarray | None = None
    events: tuple = ()


@runtime_checkable
class Controller(Protocol):
    """A damping controller as the simulator calls it (see the module docstring).

    Attributes
    ----------
    name : str
        Name in results and reports.
    speed_loop : bool
        Keep the stands' basic speed PI loops closed.
    """

    name: str
    speed_loop: bool

    def reset(self, ctx: Context) -> None:
        """Prepare a run with the context ``ctx``."""
        ...

    def __call__(self, obs: Observation) -> np.ndarray:
        """The plant input, shape ``(nu,)`` in the order of ``ctx.model.input_names``, for one sample."""
        ...


@runtime_checkable
class Estimator(Protocol):
    """A state estimator as the simulator calls it (e.g. :class:`vibctl.estimation.ekf.MillEKF`).

    ``reset(ctx, y_names)`` once; then each sample, before the controller,
    ``update(y, u_prev, p, t, torque_automation)`` returns ``(x_hat, d_hat)``: the plant-state
    estimate and the estimated extra load torque per stand (N m, positive braking the roll;
    or ``None``).  An optional ``stats() -> dict`` may report ``restarts`` (or
    ``estimator_restarts``) and ``rejected_measurements``.

    ``u_prev`` is the controller's command that acted on the plant during the last sample
    (under field conditions: the one computed a sample before that).  Under field conditions
    ``y`` is delayed by ``ctx.meas_delay_steps`` samples and may hold NaN (a missing
    reading), ``p`` is the detected schedule, and the plant's speed loops are open: the
    basic automation's torque reference ``torque_automation`` (N m per stand, a deterministic
    function of the readings) acted together with the torque trim of ``u_prev``.  Under
    ideal conditions ``torque_automation`` is None.

    Attributes
    ----------
    name : str
        Name in results and reports.
    """

    name: str

    def reset(self, ctx: Context, y_names: tuple) -> None:
        """Prepare a run with the context ``ctx`` and the names of the readings ``y_names``."""
        ...

    def update(self, y: np.ndarray, u_prev: np.ndarray, p: np.ndarray, t: float,
               torque_automation: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """One sample: the readings ``y`` at time ``t`` (s) in; ``(x_hat, d_hat)`` out."""
        ...
