"""Shaft-torque estimation: an extended Kalman filter with load-torque disturbance states.

A real drive measures motor speed (encoder) and motor torque (from the current),
in a mill also gap tension and looper angle (:func:`vibctl.loop.simulate.measurement_names`);
shaft torque and roll speed are not measured.  :class:`MillEKF` estimates every
plant state of a :class:`~vibctl.plant.model.MillModel` plus one load-torque
disturbance ``d_S`` (N m) per stand, so that any state-feedback controller runs
on measurements: ``simulate(model, scenario, controller, estimator=MillEKF())``.

**Model.** The augmented state is ``z = [x; d]`` with the plant states ``x`` (in
``model.state_names`` order) and ``d = [d_S for S in model.stands]``.  The
disturbance enters each roll equation additively::

    J_L dw_L/dt = T_ML - (T_L + d) - C_L w_L        (f_aug = f + E d, E = -1/J_L in the w_L rows)
    d_{k+1}     = d_k + w_k                          (random walk)

``d`` is the extra load torque the model misses (true load torque = model load
torque + d), positive braking: the convention of ``Observation.d`` that the
LQR and NMPC feedforwards use (:mod:`vibctl.controllers.lqr`).  The prediction
model runs with the excitation switched OFF (schedule entry ``excitation``
forced to 0 inside the compiled function): the spindle-tooth modulation of the
rolling force and the tension ripple are unknown to a real drive and ``d``
absorbs them; the motor-torque ripple (motor side) is covered by process noise
on ``w_M``.  The prediction is ``n_sub`` classic RK4 substeps of ``f_aug`` over
one sample with the inputs and schedule held (as in the plant), tensions
clipped at zero (as in :meth:`MillModel.step_function`); its Jacobian
``F = d z_{k+1} / d z_k`` is CasADi's exact derivative of that discrete map.
Both come from one compiled function (:func:`vibctl.native.build.compiled`) called
through a zero-copy CasADi function buffer.  The measurements are states, so
``H`` is a 0/1 selection matrix.  One RK4 step per 1 ms sample is enough: 2 and
4 substeps change the shaft-torque estimate by < 1e-4 of its error.

**Torque-reading bias** (``EKFTuning.torque_bias_rw > 0``, off by default): one more state
``b_S`` (N m) per motor-torque reading, appended after ``d``; the reading is ``T_M + b`` and the
prediction holds ``b`` (a random walk).  A gain error ``g`` of the torque-from-current model
reads ``g T_M`` too much; without ``b`` the filter takes it for load.  ``b`` is told from ``d``
because the current loop ties ``T_M`` to the torque reference the filter knows; on csp-f2-f4 under
field conditions a +5 % gain error is estimated within 4 % of ``g T_M`` after 3 s
(docs/output-feedback.md "The torque reading's bias state").  The C export refuses it.

**Filter** (:class:`DriveEKF`, a filterpy ``ExtendedKalmanFilter``; textbook
symbols ``x, P, F, H, Q, R, K, S, y``)::

    predict:  x = phi(x, u, p, t),   F = dphi/dx,   P = F P F' + Q
    update:   S = H P H' + R,  K = P H' S^-1,  y = z - H x,  x = x + K y,
              P = (I - K H) P (I - K H)' + K R K'          (Joseph form)

``nis = y' S^-1 y`` is kept for consistency checks.  Measurements that are not
finite (sensor dropout) are left out of that sample's update.  Readings must
have shape ``(m,)`` or ``(m, 1)``: filterpy's generic update broadcasts a flat
``(m,)`` reading against the ``(m, 1)`` prediction into an ``(m, m)`` residual
and silently returns an ``(n, m)`` "state"; here the boundary reshapes, and a
wrong size raises :class:`~vibctl.plant.params.ParameterError`.

The noise models (``Q``, ``R``, ``P0``) and their values are in :mod:`vibctl.estimation.tuning`.

**Where to read.** This module holds :class:`MillEKF`, the estimator the simulator runs, and
:class:`EKFExportDescription`, the set-up filter as the C export generates it; start at
:meth:`MillEKF.reset`, then :meth:`MillEKF.update`.  Its parts, by role:

* :mod:`vibctl.estimation.tuning`: :class:`EKFTuning`, the compiled prediction
  :func:`augmented_step` and the covariances :func:`process_noise`, :func:`initial_covariance`,
  :func:`measurement_noise` (with their reasons and measurements);
* :mod:`vibctl.estimation.reference`: :class:`DriveEKF`, the numpy filter of the reference path;
* :mod:`vibctl.estimation.sample`: the one-call sample under field conditions
  (:class:`~vibctl.estimation.sample.NativeSample`) and its CasADi program
  (:class:`EKFSampleProgram`, the compiled closed loop's);
* :mod:`vibctl.estimation.ekf_numerics`: the CasADi functions both this filter and the C export
  are built from;
* :mod:`vibctl.estimation.consistency`: the NEES / NIS study of the filter
  (:func:`~vibctl.estimation.consistency.consistency_runs`): with its own assumptions true, the
  ensemble NEES and NIS lie in their 95 % chi-square bands; on the real plant the filter is never
  overconfident.

This module re-exports the names of ``tuning``, ``reference`` and ``sample`` its importers read
from it (``from vibctl.estimation.ekf import EKFTuning, DriveEKF, ...``).

Examples
--------
>>> from vibctl.plant.presets import load_preset
>>> from vibctl.plant.model import build_model
>>> from vibctl.loop.scenarios import get_scenario
>>> from vibctl.controllers import SpeedPI
>>> from vibctl.loop.simulate import simulate
>>> m = build_model(load_preset("csp-f3"))
>>> r = simulate(m, get_scenario("steady"), SpeedPI(), estimator=MillEKF(), duration=0.5)
>>> err = r["F3.shaft_torque_est"][200:] - r["F3.shaft_torque"][200:]
>>> bool(np.sqrt(np.mean(err**2)) < 0.02 * np.mean(r["F3.shaft_torque"][200:]))
True
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.stats

from vibctl.estimation.ekf_numerics import (SampleLayout, augmented_rhs, augmented_step_function, bias_step_function,
                                            ekf_sample, load_feedforward_function, lower_index)
from vibctl.estimation.reference import DriveEKF, as_column
from vibctl.estimation.sample import EKFSampleProgram, NativeSample, Predictor, as_flat, unpack_index
from vibctl.estimation.tuning import (EKFTuning, augmented_step, expected_load_rate, front_gap_flags,
                                      initial_covariance, measurement_noise, nominal_torques, open_reading_noise,
                                      open_readings, owner_signal, process_noise, torque_bias_stands)
from vibctl.loop.automation import load_feedforward
from vibctl.loop.contracts import Context
from vibctl.loop.sensors import SensorModel
from vibctl.native.build import cflags, native_library
from vibctl.plant.params import ParameterError
from vibctl.plant.trim import TrimError, trim as solve_trim

__all__ = [
    "EKFTuning",
    "DriveEKF",
    "MillEKF",
    "EKFSampleProgram",
    "EKFExportDescription",
    "augmented_rhs",
    "augmented_step",
    "augmented_step_function",
    "measurement_noise",
    "process_noise",
    "initial_covariance",
    "nominal_torques",
    "expected_load_rate",
    "torque_bias_stands",
]

GATE_MS_RATE = 0.02  # per sample: the innovation gate's running mean square (about 50 samples)
_ndarray = np.ndarray


@functools.lru_cache(maxsize=64)
def _gate_threshold(alpha: float) -> float:
    """The innovation gate's threshold: the chi-square (1 degree of freedom) quantile ``1 - alpha``."""
    return float(scipy.stats.chi2.ppf(1.0 - alpha, 1))


def _frozen(a, dtype=None) -> np.ndarray:
    """A read-only copy of ``a`` (same values, bit for bit)."""
    out = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class EKFExportDescription:
    """A set-up :class:`MillEKF` as the C export generates it (:meth:`MillEKF.export_description`).

    ``nz = nx + n_stands`` is the size of the augmented state (plant states, then one
    load-torque disturbance per stand, N m); arrays are read-only copies.

    Attributes
    ----------
    dt : sample time in s.
    n_sub : RK4 substeps of the prediction per sample.
    y_names : the readings, in order (each a plant state).
    H : measurement matrix ``(ny, nz)`` (one 1 per row: the state read).
    Q : process-noise covariance per sample ``(nz, nz)`` (state units squared).
    R : measurement-noise covariance ``(ny, ny)`` (reading units squared).
    z0 : the augmented estimate the filter starts from at :meth:`MillEKF.reset`, ``(nz,)``.
    P0 : its covariance ``(nz, nz)``, also the covariance of a restart.
    bound : physical bound of the estimate's deviation from the trim per augmented state
        (state units; ``inf`` where unbounded), beyond which the filter restarts.
    delay : measurement delay in samples.
    iuT, ixI : plant-input indices of the stands' torque trims and state indices of their
        speed-PI integrals (the basic automation's torque enters the prediction there).
    i_sl : schedule index of the speed-loop flag (opened in the prediction under the basic
        automation).
    gate : chi-square threshold of the innovation gate on ``y_i^2 / S_ii`` (dimensionless),
        ``None`` without gating.
    gate_reset : consecutive rejections of one channel after which it is accepted again.
    stale_samples : equal consecutive readings taken for a frozen sensor (``None``: off).
    R_open : the readings' covariance ``(ny, ny)`` for the readings ``open_flags`` marks while their
        stand is loaded with its front gap empty (equal to ``R`` elsewhere).
    open_flags : per reading ``None`` or the schedule indices ``(S.load, G.present)``
        (:func:`~vibctl.estimation.tuning.front_gap_flags`; all ``None``: ``R`` in every configuration).
    """

    dt: float
    n_sub: int
    y_names: tuple
    H: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    z0: np.ndarray
    P0: np.ndarray
    bound: np.ndarray
    delay: int
    iuT: np.ndarray
    ixI: np.ndarray
    i_sl: int
    gate: float | None
    gate_reset: int
    stale_samples: int | None
    R_open: np.ndarray | None = None
    open_flags: tuple = ()


# s: the longest sample time the +ekf variants support (measured, docs/controllers.md "Sample
# time"): at 10 ms lqr-drive+ekf, lqr-combined+ekf and nmpc-drive+ekf slacken the strip
EKF_DT_MAX = 0.005


class MillEKF:
    """Output feedback for any state-feedback controller: the :class:`~vibctl.loop.contracts.Estimator` interface.

    Estimates the plant state and one load-torque disturbance per stand from the
    sensor readings (:func:`vibctl.loop.simulate.measurement_names`) with a
    :class:`DriveEKF` on the augmented model (module docstring).

    **Measurement delay.** The readings delivered at sample ``k`` were taken
    ``D = ctx.meas_delay_steps`` samples earlier (field conditions: ``D = 1``).
    The filter itself runs at the measurement time: it predicts ``x_{k-D|k-D-1}``
    with the input applied over that interval, corrects it with the reading, and
    the estimate handed out is forward-predicted (mean only, the same compiled
    model) through the ``D`` intervals since, with the inputs actually applied
    over them, to ``x_{k|k-D}``: the state at the time the next command is
    computed.  ``u_prev`` of :meth:`update` is the input applied to the plant
    over the last sample (under a computation delay, the command computed one
    sample earlier: the controller, not the estimator, owns that delay).

    **Basic automation.** Under field conditions the stands' speed PI runs
    discretely on the readings (``ctx.automation`` not None); the filter then predicts
    with the model's speed loop opened and the automation's torque reference that
    acted (the ``torque_automation`` argument of :meth:`update`) added to the
    torque-trim input, so the motor-torque reference of the prediction is the one
    the drive received.

    **Faults.** A non-finite reading (dropout) is left out of that sample's
    update, and so is a stale one (a stuck encoder repeats its last value: equal
    bit for bit on ``stale_samples`` consecutive samples).  Each remaining reading is gated on its normalized innovation
    ``y_i^2 / S_ii`` against the chi-square (1 dof) quantile ``1 - gate_alpha``
    (``gate_alpha = 1e-5``: 19.5, a 4.4 sigma outlier; a healthy filter rejects
    one reading in 1e5), where the innovation variance ``S_ii`` is replaced by the
    running mean square of the channel's accepted innovations when that is larger
    (about 50 samples; a model mismatch makes innovations persistently larger than
    predicted, which is no outlier); a rejected reading is counted
    (``rejected_measurements``) and not fed in.  A channel rejected on
    ``gate_reset`` consecutive samples is no outlier but a real change: the reading
    is then accepted.  A restart (estimate
    non-finite, or outside its physical bounds: a speed further from its set
    point than half of it plus the swing of a released twist of 3 torque units,
    a twist or load disturbance beyond 3 torque units; the unit is the largest of
    the stand's nominal rolling torque, trim shaft torque and rated torque ``T_M0``) resets
    the filter to the trim of the schedule it was given (the *detected*
    configuration under field conditions) with the initial covariance, and is
    counted (``estimator_restarts``).

    **One native call per sample.** Under field conditions the whole sample (the queue
    of held inputs through the delay, prediction with the exact Jacobian and covariance,
    stale check, gate, masked update, bound check and forward prediction) is
    :func:`vibctl.estimation.ekf_numerics.ekf_sample`, compiled once per model structure (the
    tuning, ``R``, bounds and gate are its data; no fused multiply-adds, so that it
    computes what CasADi's virtual machine computes, the fallback without a compiler)
    and called through ``ctypes``; Python keeps the queue count and the restart.  The update there is the sequence of scalar
    updates of the independent readings (the Joseph form for the optimal gain, one
    triangle), the C export's arithmetic; the reference path (``native=False``:
    :class:`DriveEKF`, numpy) agrees to rounding (``tests/test_estimation_native.py``).
    ``x``, ``P`` and ``nis`` read the native state; ``ekf`` then holds ``H``, ``Q``,
    ``R`` and the initial values, ``F`` is not formed.

    Parameters
    ----------
    tuning : :class:`EKFTuning` (process noise, initial covariance).
    sensors : :class:`~vibctl.loop.simulate.SensorModel` the noise covariance ``R`` is
        built from (default: the simulator's default sensors; ``ctx.sensors`` when
        the context has one).
    n_sub : RK4 substeps of the prediction per sample, integer in [1, 20].
    x0 : initial plant-state estimate ``(nx,)`` (default: the run's trim).
    d0 : initial disturbance estimate ``(n_stands,)`` in N m (default 0).
    name : estimator name (default ``"ekf"``).
    gate_alpha : false-rejection probability of the innovation gate per reading, in
        (0, 0.5); ``None`` turns gating off.
    gate_reset : consecutive rejections of one channel after which it is accepted again
        (integer >= 1).
    meas_delay_steps : measurement delay in samples, integer in [0, 100]; ``None``
        (default) takes ``ctx.meas_delay_steps`` (0 if the context has none).
    stale_samples : a reading equal bit for bit to the previous one on this many consecutive
        samples is a frozen sensor and left out (counted as rejected; integer >= 1, ``None``
        off).  Noisy readings never repeat exactly; a noise-free encoder at an exactly
        constant count rate would, and should set ``None``.
    native : run each sample as one compiled call (``True``), on the reference path
        (``False``), or ``None`` (default): compiled under field conditions
        (``ctx.conditions == "field"``), reference otherwise.  Without a native library
        (no C compiler, an unwritable cache) CasADi's virtual machine evaluates the same
        function, with the same result bit for bit; a full ``Q`` or ``R`` takes the
        reference path.

    Attributes
    ----------
    ekf : the :class:`DriveEKF` (``x, P, F, H, Q, R`` also readable here).
    state_names : names of the augmented state (``model.state_names`` then ``S.load_disturbance``).
    nis : normalised innovation squared of the last update.
    restarts : estimator restarts so far (see :meth:`stats`).
    rejected : readings rejected by the gate so far.

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.plant.trim import trim
    >>> from vibctl.loop.contracts import Context
    >>> from vibctl.loop.sensors import measurement_names
    >>> m = build_model(load_preset("csp-f3")); tr = trim(m)
    >>> est = MillEKF()
    >>> est.reset(Context(m, tr, 1e-3), measurement_names(m))
    >>> x_hat, d_hat = est.update(tr.x[[1, 3]], tr.u, tr.p, 0.0)
    >>> x_hat.shape, d_hat.shape
    ((5,), (1,))
    >>> y = tr.x[[1, 3]] + [1000.0, 0.0]          # a 1000 rad/s speed spike
    >>> _ = est.update(y, tr.u, tr.p, 1e-3)
    >>> est.stats()["rejected_measurements"], est.stats()["estimator_restarts"]
    (1, 0)
    """

    DT_MAX = EKF_DT_MAX  # s: the longest sample time supported

    def __init__(self, tuning: EKFTuning | None = None, sensors: SensorModel | None = None, n_sub: int = 1,
                 x0=None, d0=None, name: str = "ekf", gate_alpha: float | None = 1e-5, gate_reset: int = 5,
                 meas_delay_steps: int | None = None, stale_samples: int | None = 2, native: bool | None = None):
        if not (isinstance(n_sub, int) and 1 <= n_sub <= 20):
            raise ParameterError(f"n_sub={n_sub!r} out of range; valid integer [1, 20]")
        if gate_alpha is not None and not (np.isfinite(gate_alpha) and 0 < gate_alpha < 0.5):
            raise ParameterError(f"gate_alpha={gate_alpha!r} out of range; valid (0, 0.5) or None")
        if not (isinstance(gate_reset, (int, np.integer)) and gate_reset >= 1):
            raise ParameterError(f"gate_reset={gate_reset!r} out of range; valid integer >= 1 samples")
        if meas_delay_steps is not None and not (isinstance(meas_delay_steps, (int, np.integer))
                                                 and 0 <= meas_delay_steps <= 100):
            raise ParameterError(f"meas_delay_steps={meas_delay_steps!r} out of range; valid integer [0, 100] or None")
        self.tuning = tuning or EKFTuning()
        self.sensors = sensors
        self.n_sub = n_sub
        self.x0 = None if x0 is None else np.asarray(x0, dtype=float).ravel()
        self.d0 = None if d0 is None else np.asarray(d0, dtype=float).ravel()
        self.name = name
        self.gate_alpha = gate_alpha
        self.gate_reset = int(gate_reset)
        self.meas_delay_steps = meas_delay_steps
        if stale_samples is not None and not (isinstance(stale_samples, (int, np.integer)) and stale_samples >= 1):
            raise ParameterError(f"stale_samples={stale_samples!r} out of range; valid integer >= 1 or None")
        self.stale_samples = stale_samples
        if native is not None and not isinstance(native, (bool, np.bool_)):
            raise ParameterError(f"native={native!r}; valid True, False or None (native under field conditions)")
        self.native = native
        self.ekf: DriveEKF | None = None
        self._nat = None

    # -- the textbook symbols, read through to the filter
    @property
    def x(self):
        """Augmented state estimate at the filter's time, ``(nz, 1)``."""
        nat = self._nat
        return self.ekf.x if nat is None else nat.state("z").reshape(-1, 1).copy()

    @property
    def P(self):
        """Its covariance ``(nz, nz)``."""
        nat = self._nat
        return self.ekf.P if nat is None else nat.state("P")[self._unpack]

    @property
    def nis(self):
        """Normalised innovation squared of the last update (NaN if no reading was used)."""
        nat = self._nat
        if nat is None:
            return self.ekf.nis
        return float(nat.info[2]) if nat.info[3] > 0 else float("nan")

    F = property(lambda self: self.ekf.F)
    H = property(lambda self: self.ekf.H)
    Q = property(lambda self: self.ekf.Q)
    R = property(lambda self: self.ekf.R)

    @property
    def is_native(self) -> bool:
        """Whether :meth:`update` runs the one-call sample (else the reference path)."""
        return self._nat is not None

    @property
    def is_compiled(self) -> bool:
        """Whether that sample runs as native code (else CasADi's virtual machine evaluates it)."""
        return self._nat is not None and self._nat.compiled

    @classmethod
    def check_dt(cls, dt: float) -> None:
        """Refuse a sample time ``dt`` (s) the filter does not support (ParameterError naming the range);
        the simulator's runs (:meth:`reset`) and the linear analyses of a ``+ekf`` design both check it."""
        if not 1e-4 <= float(dt) <= cls.DT_MAX:
            raise ParameterError(f"the EKF of a +ekf controller supports dt in [1e-4, {cls.DT_MAX:g}] s; got "
                                 f"dt={float(dt):g} s")

    def reset(self, ctx: Context, y_names) -> None:
        """Build the filter for ``ctx.model`` at ``ctx.dt`` and start it at the trim (or ``x0``)."""
        model = ctx.model
        self.model = model
        self.dt = float(ctx.dt)
        self.check_dt(self.dt)
        self.y_names = tuple(y_names)
        nx, ns = model.nx, len(model.stands)
        self.nx, self.ns = nx, ns
        for n in self.y_names:
            if n not in model.state_names:
                raise ParameterError(f"measurement {n!r} is not a state of preset {model.mill.name}; "
                                     f"valid: {', '.join(model.state_names)}")
        self.bias_stands = torque_bias_stands(model, self.y_names, self.tuning)
        nb = len(self.bias_stands)
        self.nb, self.nz = nb, nx + ns + nb
        self.state_names = (tuple(model.state_names) + tuple(f"{s}.load_disturbance" for s in model.stands)
                            + tuple(f"{s}.torque_bias" for s in self.bias_stands))
        H = np.zeros((len(self.y_names), self.nz))
        self._bias_index = [-1] * len(self.y_names)
        for i, n in enumerate(self.y_names):
            H[i, model.index(n)] = 1.0
            owner, sig = owner_signal(n)
            if sig == "motor_torque" and owner in self.bias_stands:
                j = nx + ns + self.bias_stands.index(owner)
                H[i, j] = 1.0
                self._bias_index[i] = j
        x0 = ctx.trim.x if self.x0 is None else self.x0
        d0 = np.zeros(ns) if self.d0 is None else self.d0
        if x0.shape != (nx,):
            raise ParameterError(f"x0 has shape {x0.shape}; expected ({nx},) states of preset {model.mill.name}")
        if d0.shape != (ns,):
            raise ParameterError(f"d0 has shape {d0.shape}; expected ({ns},), one per stand")
        sensors = self.sensors or getattr(ctx, "sensors", None) or SensorModel()
        D = self.meas_delay_steps
        self.delay = int(getattr(ctx, "meas_delay_steps", 0) or 0) if D is None else int(D)
        self._step_fn = augmented_step(model, self.dt, self.n_sub, nb)
        self.ekf = DriveEKF(
            self._step_fn, H,
            Q=process_noise(model, self.tuning, self.dt, self.y_names),
            R=measurement_noise(model, self.y_names, sensors, self.dt, self.tuning.torque_reading_scale),
            x0=np.concatenate([x0, d0, np.zeros(nb)]),
            P0=initial_covariance(model, self.tuning, self.y_names),
        )
        # a stand loaded with its front gap empty: its torque reading's variance (EKFTuning.
        # torque_reading_scale_no_front), chosen per update by the schedule of the readings' time
        self._open_flags = front_gap_flags(model, self.y_names, self.tuning)
        self._R_base = self.ekf.R.copy()
        self._R_open = open_reading_noise(model, self.y_names, self.tuning, sensors, self.dt)
        self._R_by_cfg = {}
        self._trim = ctx.trim
        self._trims = {}  # restart states per strip configuration
        self._P0 = self.ekf.P.copy()
        self._z0 = self.ekf.x[:, 0].copy()
        self._hist: list = []  # (u, p, t) of the intervals since the filter's time, oldest first
        self._p_prev = None
        self._t_prev = 0.0
        self._gate = _gate_threshold(self.gate_alpha) if self.gate_alpha else np.inf
        self._streak = np.zeros(len(self.y_names), dtype=int)
        self._same = np.zeros(len(self.y_names), dtype=int)
        self._y2 = np.diag(self.ekf.R).copy()  # running mean square of the accepted innovations
        self._z_last = np.full(len(self.y_names), np.nan)
        self._bounds_setup(model)
        self._pred = Predictor(self._step_fn)
        # field conditions: the basic automation (discrete speed PI on the readings) replaces
        # the model's continuous speed loop; its torque reference that acted is given to update()
        self._with_automation = getattr(ctx, "automation", None) is not None
        self._iuT = np.array([model.input_index(f"{s}.torque_trim") for s in model.stands])
        self._ixI = np.array([model.index(f"{s}.speed_int") for s in model.stands])
        self._i_sl = model.schedule_index("speed_loop")
        self._ff_cache = {}
        self.restarts = 0
        self.rejected = 0
        use = self.native if self.native is not None else getattr(ctx, "conditions", "ideal") == "field"
        self._nat = self._native_setup(ctx) if use else None

    def export_description(self) -> EKFExportDescription:
        """The filter as the C export generates it (after :meth:`reset`): tuning, start, bounds,
        gate and the indices of the basic automation (see :class:`EKFExportDescription`).

        Raises
        ------
        ParameterError
            Before :meth:`reset`.
        """
        ekf = self.ekf
        if ekf is None:
            raise ParameterError("MillEKF.export_description called before reset(ctx, y_names)")
        if self.nb:
            raise ParameterError("the C export has no torque-reading bias states: export needs "
                                 f"EKFTuning.torque_bias_rw=0 (got {self.tuning.torque_bias_rw:g})")
        return EKFExportDescription(
            dt=self.dt, n_sub=self.n_sub, y_names=self.y_names, H=_frozen(ekf.H), Q=_frozen(ekf.Q),
            R=_frozen(ekf.R), z0=_frozen(self._z0), P0=_frozen(self._P0), bound=_frozen(self._bound),
            delay=self.delay, iuT=_frozen(self._iuT), ixI=_frozen(self._ixI), i_sl=self._i_sl,
            gate=self._gate if self.gate_alpha is not None else None, gate_reset=self.gate_reset,
            stale_samples=self.stale_samples, R_open=_frozen(self._R_open), open_flags=self._open_flags)

    def _native_setup(self, ctx):
        """The compiled one-call sample (:func:`vibctl.estimation.ekf_numerics.ekf_sample`), or ``None`` without one."""
        model, ekf = self.model, self.ekf
        nz = self.nz
        h_index = [int(np.argmax(r)) for r in ekf.H]
        layout = SampleLayout(nz, model.nu, model.np_, len(self.y_names), self.delay)
        try:
            params = layout.params(ekf.Q, ekf.R, self._bound, self._ref(None), self._gate, self.gate_reset,
                                   self.stale_samples, GATE_MS_RATE, R_open=self._R_open)
        except ParameterError:  # a full Q or R: the reference path
            return None
        auto = self._with_automation
        # the compiled function depends on the model, the sample time and the structure only
        key = ("ekf_sample", self.dt, self.n_sub, self.delay, tuple(h_index), self.gate_alpha is not None,
               bool(self.stale_samples), auto, tuple(self._bias_index), self._open_flags,
               # the set-up feedforward reads the state only in models without a setup_feedforward output
               tuple(self._trim.x) if auto and f"{model.stands[0]}.setup_feedforward" not in model.output_names
               else None)
        cache = model.cache
        if key not in cache:
            automation = None
            if auto:
                automation = {"ff": load_feedforward_function(model, self._trim.x, "mill_ekf_ffwd"),
                              "iuT": self._iuT, "ixI": self._ixI, "i_sl": self._i_sl}
            step = bias_step_function(augmented_step_function(model, self.dt, self.n_sub), self.nb)
            kw = dict(gate=self.gate_alpha is not None, stale=bool(self.stale_samples), automation=automation,
                      name="mill_ekf_sample", bias_index=self._bias_index if self.nb else None,
                      open_flags=self._open_flags if any(f is not None for f in self._open_flags) else None)
            f = ekf_sample(step, h_index, layout, **kw)
            # the library from the same sample with F P F' + Q as compact C (covariance="kernel"), without
            # contraction into fused multiply-adds ("exact": -ffp-contract=off): it computes what CasADi's
            # virtual machine computes for f, bit for bit, so runs with and without compiled code agree
            lib = native_library(ekf_sample(step, h_index, layout, covariance="kernel", **kw), cflags("exact"),
                                 codegen_options={"casadi_int": "long long int"})
            cache[key] = (f, lib)
        f, lib = cache[key]
        nat = NativeSample(f, lib, layout)  # lib None (no compiler, unwritable cache): CasADi's VM
        nat.params[:] = params
        st = nat.cur
        sl = layout.slices
        nq = layout.delay + 1
        st[sl["z"]] = ekf.x[:, 0]
        st[sl["P"]] = ekf.P.ravel(order="F")[lower_index(nz)]
        st[sl["U"]] = np.tile(self._trim.u, nq)
        st[sl["Pq"]] = np.tile(self._trim.p, nq)
        st[sl["y_last"]] = np.nan
        st[sl["y2"]] = np.diag(ekf.R)
        self._flag_table = [[layout.flags(n, new) for new in (False, True)] for n in range(layout.delay + 2)]
        self._nq = 0
        self._unpack = unpack_index(nz)
        self._yshape = ((len(self.y_names),), (len(self.y_names), 1))
        self._ushape = ((model.nu,), (model.nu, 1))
        self._pshape = ((model.np_,), (model.np_, 1))
        self._flags_of = None  # 2 x queue count + new of the flags in nat.flags
        self._Tshape = self._iuT.shape
        self._out_x, self._out_d = slice(0, self.nx), slice(self.nx, self.nx + self.ns)
        return nat

    def _bounds_setup(self, model):
        """Physical bounds of the estimate deviation from the trim (see the class docstring)."""
        tr = self._trim
        T = nominal_torques(model)
        b = np.full(self.nz, np.inf)
        for s in model.stands:
            sp = model.mill.stand(s)
            # torque scale: the largest of the nominal rolling torque, the trim shaft torque
            # and the drive's rated torque
            T[s] = max(T[s], abs(tr.output(f"{s}.shaft_torque")), sp.T_M0)
            w = abs(tr.x[model.index(f"{s}.omega_L")]) or 1.0
            # half the set point plus the roll-speed swing of releasing 3 nominal torques of
            # twist (an emptied stand rings: F2 at tail-out swings by 15 rad/s about 2.3 rad/s)
            w0 = math.sqrt(sp.K * (sp.J_M + sp.J_L) / (sp.J_M * sp.J_L))
            dw = 0.5 * w + 3.0 * w0 * T[s] / sp.K
            b[model.index(f"{s}.omega_L")] = dw
            b[model.index(f"{s}.omega_M")] = dw * sp.gear_ratio
            b[model.index(f"{s}.twist")] = 3.0 * T[s] / sp.K
            b[self.nx + list(model.stands).index(s)] = 3.0 * T[s]
            if s in self.bias_stands:  # a reading bias beyond 3 torque units is no gain error
                b[self.nx + self.ns + self.bias_stands.index(s)] = 3.0 * T[s]
        self._bound = b

    def compiled_sample(self, ctx):
        """This filter's sample as CasADi (:class:`EKFSampleProgram`), right after :meth:`reset`.

        The program is the one-call sample (:func:`vibctl.estimation.ekf_numerics.ekf_sample`) the filter
        runs (``native``: under field conditions by default).  None on the reference path (ideal
        conditions by default, a full ``Q`` or ``R``): its numpy arithmetic is not the one-call
        sample's, and the two differ beyond rounding on a run's record."""
        if self.ekf is None:
            raise ParameterError("MillEKF.compiled_sample called before reset(ctx, y_names)")
        if self._nat is None:  # the reference path (numpy): its arithmetic is not the one-call sample's
            return None
        return EKFSampleProgram(self)

    @property
    def native_sample(self) -> NativeSample | None:
        """The one-call sample the filter runs (:class:`~vibctl.estimation.sample.NativeSample`), None on the
        reference path."""
        return self._nat

    def queue_flags(self, n: int) -> np.ndarray:
        """The queue flags of the next ``n`` updates of the one-call sample, ``(n, n_flags)`` (no restart
        among them; :meth:`EKFSampleProgram.flags`)."""
        nq, new = self._nq, self._p_prev is not None
        out = np.empty((n, self._nat.layout.n_flags))
        for k in range(n):
            m = nq + new
            out[k] = self._flag_table[m][new]
            nq, new = m - (m > self.delay), True
            if nq == self.delay:  # the queue full: every later update has the flags of a full queue
                out[k + 1:] = self._flag_table[self.delay + 1][True]
                break
        return out

    def advance_queue(self, s: np.ndarray, n: int, rejected: int, p_last: np.ndarray, t_last: float) -> None:
        """After ``n`` compiled updates: the state ``s``, the rejected readings, the last schedule and time
        (:meth:`EKFSampleProgram.advance`)."""
        if n <= 0:
            return
        nat = self._nat
        m = self._nq + (self._p_prev is not None)
        nq = m - (m > self.delay)
        if n > 1:  # each later update queues one more reading, up to a full queue
            nq = min(nq + n - 1, self.delay) if nq <= self.delay else nq
        self._nq = nq
        nat.cur[:] = s
        self.rejected += int(rejected)
        nat.p[:] = p_last
        nat.t[0] = t_last
        self._p_prev = nat.p
        self._t_prev = float(t_last)

    def stats(self) -> dict:
        """``estimator_restarts`` (resets to a bounded state) and ``rejected_measurements`` (gated readings)."""
        return {"estimator_restarts": int(getattr(self, "restarts", 0)),
                "rejected_measurements": int(getattr(self, "rejected", 0))}

    def _restart(self, p):
        """Reset to the trim of schedule ``p`` (the configuration the estimator was told), P = P0."""
        key = p.tobytes()
        if key not in self._trims:
            try:
                self._trims[key] = solve_trim(self.model, p).x
            except (TrimError, ValueError, np.linalg.LinAlgError):
                self._trims[key] = self._trim.x
        z0 = np.concatenate([self._trims[key], np.zeros(self.nz - self.nx)])
        if self._nat is not None:
            self._nat.state("z")[:] = z0
            self._nat.state("P")[:] = self._P0.ravel(order="F")[lower_index(z0.size)]
            self._nat.state("streak")[:] = 0.0
            self._nq = 0
        else:
            self.ekf.x = z0.reshape(-1, 1)
            self.ekf.P = self._P0.copy()
        self._streak[:] = 0
        self.restarts += 1

    def _correct(self, z):
        """Gated, dropout-aware Joseph update with the readings ``z`` (column)."""
        ekf = self.ekf
        ok = np.isfinite(z[:, 0])
        if self.stale_samples:  # a reading repeated bit for bit is a frozen sensor, not news
            same = ok & (z[:, 0] == self._z_last)
            self._same = np.where(same, self._same + 1, 0)
            stale = self._same >= self.stale_samples
            self._z_last = np.where(ok, z[:, 0], self._z_last)
            self.rejected += int(stale.sum())
            ok &= ~stale
        if self.gate_alpha is not None and ok.any():
            y = z[:, 0] - (ekf.H @ ekf.x)[:, 0]
            s = np.einsum("ij,jk,ik->i", ekf.H, ekf.P, ekf.H) + np.diag(ekf.R)
            # the gate's scale: the predicted innovation variance, or the recent innovations'
            # mean square when larger (model mismatch makes innovations persistently larger
            # than predicted: that is no outlier and must not be gated away)
            scale = np.maximum(s, self._y2)
            with np.errstate(invalid="ignore", over="ignore"):
                bad = ok & ~(y * y <= self._gate * scale)
            lost = bad & (self._streak + 1 >= self.gate_reset)
            self._streak = np.where(bad, self._streak + 1, 0)
            bad &= ~lost  # rejected gate_reset times in a row: a real change, accepted
            self._streak[lost] = 0
            acc = ok & ~bad
            with np.errstate(invalid="ignore", over="ignore"):
                self._y2 = np.where(acc, self._y2 + GATE_MS_RATE * (y * y - self._y2), self._y2)
            self.rejected += int(bad.sum())
            ok &= ~bad
        if ok.all():
            ekf.joseph_update(z, ekf.H, ekf.R, ekf.H @ ekf.x)
        else:
            ekf.update_partial(np.where(ok[:, None], z, 0.0), ok)

    def update(self, y, u_prev, p, t: float, torque_automation=None):
        """One sample: predict the filter to the readings' time, correct, predict forward to ``t``.

        Parameters
        ----------
        y : readings delivered at ``t`` (taken ``meas_delay_steps`` samples earlier), in
            ``y_names`` order, shape ``(m,)`` (or ``(m, 1)``); NaN marks a missing reading.
        u_prev : plant input applied over the last sample, shape ``(nu,)``.
        p : schedule at ``t`` (the detected one under field conditions; the excitation
            entry is ignored), used for the prediction over the next sample.
        t : sample time in s.
        torque_automation : with the basic automation (field conditions, ``ctx.automation`` not
            None): its torque reference per stand in N m that acted with ``u_prev`` over the last
            sample, shape ``(n_stands,)``; read from the second update on.  None otherwise.

        Returns
        -------
        x_hat : (nx,) plant-state estimate at ``t``.
        d_hat : (n_stands,) extra load torque estimate in N m (positive braking).

        Raises
        ------
        ParameterError : a wrong shape, or ``torque_automation`` missing with the basic automation.
        """
        nat = self._nat
        if nat is None:
            return self._update_reference(y, u_prev, p, t, torque_automation)
        # the one-call sample, in this one Python frame; the bookkeeping (queue count, restarts) stays
        # here.  A float vector of the right length is copied into the sample's input buffer as it
        # is; anything else is converted (or refused) first by as_flat
        if y.__class__ is not _ndarray or y.shape != self._yshape[0]:
            y = as_flat(y, self._yshape, f"y (readings {', '.join(self.y_names)})")
        nat.y[...] = y  # (an Ellipsis index: numpy's shortest path of a full copy)
        new = self._p_prev is not None
        if new:
            if u_prev.__class__ is not _ndarray or u_prev.shape != self._ushape[0]:
                u_prev = as_flat(u_prev, self._ushape, "u_prev")
            nat.u[...] = u_prev
            if self._with_automation:
                T = torque_automation
                nat.applied[...] = (T if T.__class__ is _ndarray and T.shape == self._Tshape
                                  else self._torque_automation(T))
        if p.__class__ is not _ndarray or p.shape != self._pshape[0]:
            p = as_flat(p, self._pshape, "p")
        n = self._nq + new
        key = n + n + new
        if self._flags_of != key:  # (the same queue count as the last sample's: the same flags)
            nat.flags[...] = self._flag_table[n][new]
            self._flags_of = key
        # the library's entry point on the buffers holding the current state (ping-pong, see
        # NativeSample), inlined: no Python frame of its own
        k = nat.k
        rc = nat.runs[k]()
        nat.k = k = 1 - k
        nat.cur = nat.buffers[k]
        fine, rejected, _, _ = nat.info.tolist()
        if rejected:
            self.rejected += int(rejected)
        self._nq = n - (n > self.delay)
        nat.p[...] = p
        nat.t[0] = t
        self._p_prev = nat.p
        self._t_prev = float(t)
        # non-finite or out of bounds (NaN fails every comparison), or a forward prediction through
        # the delay that left the model's domain (the posterior within bounds, the prediction not
        # finite).  The estimate's squares' sum is finite where every entry is (and below 1e154):
        # else the entries decide
        out = nat.x_est
        if rc != 0 or fine != 1.0 or not (math.isfinite(out.dot(out)) or bool(np.isfinite(out).all())):
            self._restart(nat.p.copy())
            out = nat.state("z")
        out = out.copy()  # one copy, handed out as two views (the estimate of the next sample is apart)
        return out[self._out_x], out[self._out_d]

    def _update_reference(self, y, u_prev, p, t, torque_automation=None):
        """:meth:`update` on the reference path (:class:`DriveEKF`, numpy)."""
        ekf = self.ekf
        if ekf is None:
            raise ParameterError("MillEKF.update called before reset(ctx, y_names)")
        z = as_column(y, ekf.dim_z, f"y (readings {', '.join(self.y_names)})")
        if self._p_prev is not None:
            u = as_column(u_prev, self.model.nu, "u_prev")[:, 0].copy()
            pp = self._p_prev
            if self._with_automation:  # the model's speed loop opened, the automation's torque as input
                pp = pp.copy()
                pp[self._i_sl] = 0.0
                u[self._iuT] += (self._torque_automation(torque_automation) - ekf.x[self._ixI, 0]
                                 - self._own_feedforward(pp))
            self._hist.append((u, pp, self._t_prev))
        if len(self._hist) > self.delay:  # the interval that ends at the readings' time
            u0, p0, t0 = self._hist.pop(0)
            ekf.predict(u0, p0, t0)
        ekf.R = self._readings_noise(self._p_prev)
        self._correct(z)
        xz = ekf.x[:, 0]
        p_now = as_column(p, self.model.np_, "p")[:, 0].copy()
        with np.errstate(invalid="ignore"):
            fine = (np.isfinite(xz).all() and bool(np.all(np.abs(xz - self._ref(p_now)) <= self._bound))
                    and bool(np.all(np.diag(ekf.P) >= 0)))  # False for a NaN covariance too
        if not fine:
            self._restart(p_now)
            self._hist.clear()
        self._p_prev = p_now
        self._t_prev = float(t)
        xz = ekf.x[:, 0]
        if self._hist:  # forward prediction through the measurement delay (mean only)
            xz = self._pred(xz, self._hist)
            if not np.isfinite(xz).all():  # the prediction left the model's domain: restart
                self._restart(p_now)
                self._hist.clear()
                xz = ekf.x[:, 0]
        return xz[: self.nx].copy(), xz[self.nx:self.nx + self.ns].copy()

    def _readings_noise(self, p_prev):
        """``R`` of an update whose readings were taken under schedule ``p_prev`` (the previous update's;
        ``None`` on the first): a reading of :func:`~vibctl.estimation.tuning.front_gap_flags` takes its
        open variance where its stand is loaded and its front gap empty, as the one-call sample does."""
        if p_prev is None or all(f is None for f in self._open_flags):
            return self._R_base
        pick = open_readings(self._open_flags, p_prev)
        R = self._R_by_cfg.get(pick)
        if R is None:
            R = self._R_by_cfg[pick] = np.diag(np.where(pick, np.diag(self._R_open), np.diag(self._R_base)))
        return R

    def _torque_automation(self, torque_automation) -> np.ndarray:
        """The basic automation's torque reference of an update (N m per stand) as an array, checked."""
        if torque_automation is None:
            raise ParameterError("MillEKF.update needs torque_automation (the basic automation's torque "
                                 "reference per stand, N m) when reset with ctx.automation")
        T = np.asarray(torque_automation, dtype=float)
        if T.shape != self._iuT.shape:
            raise ParameterError(f"torque_automation has shape {T.shape}; expected {self._iuT.shape} (one per stand)")
        return T

    def _own_feedforward(self, p):
        """The feedforward the prediction model adds to its torque reference under ``p`` (N m per stand)."""
        key = p.tobytes()
        v = self._ff_cache.get(key)
        if v is None:
            v = self._ff_cache[key] = load_feedforward(self.model, p, self._trim.x)
        return v

    def _ref(self, p):
        """Centre of the physical bounds: the trim (speeds), zero disturbance."""
        r = np.zeros(self.nz)
        r[: self.nx] = self._trim.x
        return r
