"""Output-feedback (LQG) design and analysis: LQR gain, Kalman estimator, input filter and delays as one loop.

An output-feedback design is the LQR of :mod:`vibctl.controllers.lqr_design`
(gain and first-order input filter on the delay-augmented design model) plus
the Kalman estimator of :mod:`vibctl.estimation.ekf` (the EKF's augmented model
``z = [x; d]`` with one load-torque disturbance per stand), closed through the
delays a drive has: ``D`` samples of measurement delay (the estimator runs at
the readings' time and predicts forward, :class:`~vibctl.estimation.ekf.MillEKF`)
and one sample of computation delay (the command computed at sample ``k`` is
applied over sample ``k+1``: the input filter's state, so the gain was
designed for it).

* :func:`kalman_design`: the steady-state Kalman gain of the EKF's linearized
  model at a trim (``scipy.linalg.solve_discrete_are``): the gain the EKF
  converges to at that operating point;
* :func:`output_feedback_loop`: the discrete closed loop of plant, measurement
  delay, estimator (update and forward prediction), LQR (input filter,
  integrals, shaft-torque filters, tooth-line feedforward of the disturbance
  estimate) and computation delay: ``(Acl, names, Bw, Cu)`` with the noise
  input ``Bw`` (measurement noise) and the applied-input map ``Cu``;
* :func:`output_feedback_modes`: its modes (estimator and controller states
  named ``est.*`` / ``ctrl.*``; only plant twist counts as participation);
* :func:`input_noise_rms`: the RMS of an applied input above a corner
  frequency (4th-order Butterworth high-pass, forward-backward, as measured on
  ``timeseries.csv``) driven by the measurement noise: the linear prediction of
  the torque-trim noise.

Examples
--------
>>> from vibctl.plant.presets import load_preset
>>> from vibctl.plant.model import build_model
>>> from vibctl.plant.trim import trim
>>> from vibctl.controllers.lqr_design import design_drive
>>> m = build_model(load_preset("csp-f3")); tr = trim(m)
>>> d = design_drive(m, tr, input_filter_hz=50.0)
>>> loop = output_feedback_loop(m, d, meas_delay_steps=1)
>>> bool(max(abs(np.linalg.eigvals(loop.A))) < 1)
True
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal

from vibctl.plant.params import ParameterError
from vibctl.plant.linearize import Mode
from vibctl.controllers.lqr_design import LQRDesign, active_states, zoh
from vibctl.estimation.ekf import EKFTuning, process_noise, torque_bias_stands
from vibctl.estimation.tuning import reading_noise_at
from vibctl.estimation.ekf_numerics import disturbance_matrix
from vibctl.plant.linearize import linearize
from vibctl.loop.sensors import measurement_names, SensorModel
from vibctl.controllers.lqr_closed_loop import min_damping_cl
from vibctl.controllers.lqr_design import design_drive, tooth_lines

__all__ = ["block_layout", "KalmanDesign", "kalman_design", "OutputFeedbackLoop", "output_feedback_loop", "LoopPlant",
           "loop_plant",
           "output_feedback_modes", "input_noise_rms", "load_disturbance_gain", "OutputFeedbackTuning",
           "tune_output_feedback"]


@dataclass(frozen=True, eq=False)
class KalmanDesign:
    """Steady-state Kalman filter of the EKF's augmented model at one trim.

    ``Phi, Gamma`` (ZOH of ``[A E; 0 0]``, ``[B; 0]``), ``H`` (reading selection),
    ``Q, R`` (process and measurement covariance), ``P`` (prior covariance, DARE),
    ``L = P H' (H P H' + R)^-1`` (filter-form gain).
    """

    Phi: np.ndarray
    Gamma: np.ndarray
    H: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    L: np.ndarray
    y_names: tuple
    state_names: tuple
    state_index: np.ndarray  # plant states (indices into model.state_names)


def block_layout(sizes):
    """Named consecutive blocks of a stacked vector (the state of a sampled closed loop).

    Parameters
    ----------
    sizes : sequence of ``(name, length)`` in stacking order.

    Returns
    -------
    (slices, n, rows)
        ``slices[name]`` the block's slice, ``n`` the stacked length, ``rows(name)`` the block's
        rows of the ``n x n`` identity (the matrix that selects the block).

    Examples
    --------
    >>> sl, n, rows = block_layout([("x", 2), ("u", 1)])
    >>> sl["u"], n, rows("u").tolist()
    (slice(2, 3, None), 3, [[0.0, 0.0, 1.0]])
    """
    slices, k0 = {}, 0
    for name, size in sizes:
        slices[name] = slice(k0, k0 + size)
        k0 += size
    eye = np.eye(k0)
    return slices, k0, lambda name: eye[slices[name]]

def kalman_design(model, tr, dt: float = 1e-3, tuning=None, sensors=None, y_names=None,
                  states=None) -> KalmanDesign:
    """Steady-state Kalman gain of :class:`~vibctl.estimation.ekf.MillEKF` linearized at ``tr``.

    Parameters
    ----------
    model, tr : plant and operating point.
    dt : sample time in s.
    tuning : :class:`~vibctl.estimation.ekf.EKFTuning` (default tuning).
    sensors : :class:`~vibctl.loop.simulate.SensorModel` (default sensors).
    y_names : readings (default :func:`vibctl.loop.simulate.measurement_names`).
    states : indices of the plant states in the design (default: the states active under
        ``tr.p``; a gap without strip is decoupled and left out, with its readings).

    Returns
    -------
    KalmanDesign

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.plant.trim import trim
    >>> m = build_model(load_preset("csp-f3")); tr = trim(m)
    >>> kd = kalman_design(m, tr)
    >>> bool(np.all(np.abs(np.linalg.eigvals(kd.Phi - kd.Phi @ kd.L @ kd.H)) < 1))
    True
    """
    tuning = tuning or EKFTuning()
    y_names = tuple(measurement_names(model) if y_names is None else y_names)
    lin = linearize(model, tr)
    idx = active_states(model, tr.p) if states is None else np.asarray(states, dtype=int)
    nx, ns = len(idx), len(model.stands)
    pos = {int(i): k for k, i in enumerate(idx)}
    y_names = tuple(y for y in y_names if model.index(y) in pos)
    # the reading-bias states (EKFTuning.torque_bias_rw > 0): constant in the model, read with T_M
    bias = torque_bias_stands(model, y_names, tuning)
    nb = len(bias)
    Ac = np.zeros((nx + ns + nb, nx + ns + nb))
    Ac[:nx, :nx] = lin.A[np.ix_(idx, idx)]
    Ac[:nx, nx:nx + ns] = disturbance_matrix(model)[idx]
    Bc = np.vstack([lin.B[idx], np.zeros((ns + nb, model.nu))])
    Phi, Gamma = zoh(Ac, Bc, dt)
    H = np.zeros((len(y_names), nx + ns + nb))
    for i, n in enumerate(y_names):
        H[i, pos[model.index(n)]] = 1.0
        owner, sig = n.split(".", 1)
        if sig == "motor_torque" and owner in bias:
            H[i, nx + ns + bias.index(owner)] = 1.0
    sel = np.concatenate([idx, model.nx + np.arange(ns + nb)])
    Q = process_noise(model, tuning, dt, y_names)[np.ix_(sel, sel)]
    # the readings' covariance under this trim's strip configuration (a torque reading of a stand
    # without front strip: EKFTuning.torque_reading_scale_no_front), as the filter takes it there
    R = reading_noise_at(model, y_names, tuning, tr.p, sensors, dt)
    # scaled coordinates: the SI problem spans many decades
    sc = np.sqrt(np.maximum(np.diag(Q), 1e-300))
    sy = np.sqrt(np.diag(R))
    Phs = Phi / sc[:, None] * sc[None, :]
    Hs = H * sc[None, :] / sy[:, None]
    Ps = scipy.linalg.solve_discrete_are(Phs.T, Hs.T, Q / np.outer(sc, sc), R / np.outer(sy, sy))
    P = Ps * np.outer(sc, sc)
    L = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    names = (tuple(model.state_names[i] for i in idx) + tuple(f"{s}.load_disturbance" for s in model.stands)
             + tuple(f"{s}.torque_bias" for s in bias))
    return KalmanDesign(Phi, Gamma, H, Q, R, P, L, y_names, names, idx)


@dataclass(frozen=True, eq=False)
class OutputFeedbackLoop:
    """Discrete closed loop ``s+ = A s + Bw w`` (``w``: measurement noise, unit variance).

    ``w`` holds one unit-variance white input per reading and one per encoder
    speed reading (the count rounding, differenced: blue noise).
    ``Cu`` maps ``s`` to the applied design inputs (SI), ``names`` labels ``s``:
    plant states (the design's active states), ``meas.*`` (readings in the delay line),
    ``est.*`` (estimator), ``uhist.*`` (applied inputs the estimator replays),
    ``ctrl.*`` (controller), ``hist.*`` (past plant states, read by nothing: they
    define the error coordinates ``T`` of the modal analysis).  ``plant_input`` is where the
    applied inputs enter the plant rows (``A`` holds ``plant_input @ Cu``): the loop broken at the
    plant's inputs is ``A - plant_input @ Cu`` from ``plant_input`` to ``Cu``.
    """

    A: np.ndarray
    Bw: np.ndarray
    Cu: np.ndarray
    names: tuple
    dt: float
    design: LQRDesign
    kalman: KalmanDesign
    error_coordinates: np.ndarray  # T: s_err = T s (copies of plant signals as errors)
    plant_input: np.ndarray | None = None  # Bu: where the applied inputs Cu s enter s+ (the plant rows)


@dataclass(frozen=True)
class LoopPlant:
    """The plant block of a sampled linear loop (:func:`loop_plant`).

    ``Ad``, ``Bd``: the ZOH-sampled plant on its loop states ``names`` (the design's active states
    first, then the plant's drive-train states the design model has not), driven by the design's
    inputs; ``Hx``: the readings ``y_names`` as a map of those states; ``index``: the states' indices
    into the plant's linearization.
    """

    Ad: np.ndarray
    Bd: np.ndarray
    Hx: np.ndarray
    names: tuple
    index: np.ndarray


def loop_plant(model, idx, input_index, dt: float, lin, y_names) -> LoopPlant:
    """The plant block of a sampled loop: ``lin`` (a :class:`~vibctl.plant.linearize.Linearization` of
    the design model ``model`` or of a plant of the same mill) on the design's active states ``idx``,
    the inputs ``input_index``, ZOH at ``dt``, its readings ``y_names`` (state names).

    A plant with states the design model has not (a three-inertia drive train, a second-order
    torque loop: the design model's states are a subset of its states by name) keeps them after the
    design's: the design's controller and estimator act on the readings only, so the loop is the
    design on the true plant.
    """
    dnames = [model.state_names[i] for i in idx]
    if tuple(lin.state_names) == tuple(model.state_names):
        names, pidx = dnames, np.asarray(idx, dtype=int)
    else:
        missing = [n for n in dnames if n not in lin.state_names]
        if missing or tuple(lin.input_names) != tuple(model.input_names):
            raise ParameterError(f"the plant lacks the design model's states {', '.join(missing) or '(inputs differ)'}"
                                 ": a plant of the same mill with drive-train options (J_S, torque_loop_hz) only")
        names = dnames + [n for n in lin.state_names if n not in model.state_names]
        pidx = np.array([lin.state_names.index(n) for n in names], dtype=int)
    Ad, Bd = zoh(lin.A[np.ix_(pidx, pidx)], lin.B[np.ix_(pidx, np.asarray(input_index, dtype=int))], dt)
    Hx = np.zeros((len(y_names), len(names)))
    for i, y in enumerate(y_names):
        Hx[i, names.index(y)] = 1.0
    return LoopPlant(Ad, Bd, Hx, tuple(names), pidx)


def output_feedback_loop(model, d: LQRDesign, kalman: KalmanDesign | None = None, meas_delay_steps: int = 1,
                         comp_delay_steps: int = 1, feedforward_lead: int = 0, plant=None, **kalman_kw
                         ) -> OutputFeedbackLoop:
    """The linear closed loop of plant, delays, estimator and the LQR design ``d``.

    Mirrors the run-time code sample by sample (saturation aside): at sample ``k``
    the estimator predicts its state ``z_{k-D-1}`` to ``z_{k-D}`` with the input
    then applied, corrects it with the reading taken at ``k - D``, predicts forward
    through the ``D`` applied inputs since; the controller acts on that estimate
    (deviation from the trim) and on the disturbance estimate (tooth-line
    feedforward, advanced by ``feedforward_lead + D + comp_delay_steps`` samples);
    the applied input over sample ``k`` is the input filter's (or delay's) state.

    Parameters
    ----------
    model : the design model.
    d : :class:`~vibctl.controllers.lqr_design.LQRDesign`; with ``comp_delay_steps = 1``
        it must have an input filter or delay state (``d.delay``).
    kalman : :class:`KalmanDesign` (default :func:`kalman_design` at ``d.trim`` with ``kalman_kw``).
    meas_delay_steps : ``D``, integer in [0, 10].
    comp_delay_steps : 0 or 1.
    feedforward_lead : the controller's ``feedforward_lead``.
    plant : a :class:`~vibctl.plant.linearize.Linearization` of the *plant* (model mismatch, a plant
        with drive-train states the design model has not: :func:`loop_plant`); default the design's own.

    Returns
    -------
    OutputFeedbackLoop
    """
    if not (isinstance(meas_delay_steps, (int, np.integer)) and 0 <= meas_delay_steps <= 10):
        raise ParameterError(f"meas_delay_steps={meas_delay_steps!r} out of range; valid integer [0, 10]")
    if comp_delay_steps not in (0, 1):
        raise ParameterError(f"comp_delay_steps={comp_delay_steps!r}; valid 0 or 1")
    if comp_delay_steps and not d.delay:
        raise ParameterError("comp_delay_steps=1 needs a design with an input filter or delay state "
                             "(design it with input_filter_hz or delay=True)")
    kd = kalman_design(model, d.trim, d.dt, states=d.state_index, **kalman_kw) if kalman is None else kalman
    if not np.array_equal(kd.state_index, d.state_index):
        raise ParameterError("the Kalman design and the LQR design must have the same plant states")
    D = int(meas_delay_steps)
    idx = d.state_index
    nx, ns = len(idx), len(model.stands)
    ne = kd.Phi.shape[0]  # plant states, load disturbances, reading biases (if any)
    ny = kd.H.shape[0]
    m = len(d.inputs)
    n = d.n_active
    nzc = d.Ad.shape[0] - n
    lin = d.lin if plant is None else plant
    lp = loop_plant(model, idx, d.input_index, d.dt, lin, kd.y_names)
    Ap, Bp, Hx = lp.Ad, lp.Bd, lp.Hx
    nxp = len(lp.names)  # the plant's loop states: the design's, then the plant's own
    nw = 0 if d.ff_W is None else d.ff_W.shape[0]
    # state layout
    # encoder speed readings: count differences, noise (r_{k-1} - r_k) / dt with r the rounding
    # error (uniform, std q / sqrt 12): blue noise, one memory state per speed reading
    sens = kalman_kw.get("sensors") or _default_sensors()
    spd = [i for i, y in enumerate(kd.y_names) if y.endswith(".omega_M")]
    q_ang = 2 * math.pi / sens.encoder_counts if sens.encoder_counts else 0.0
    s_r = q_ang / math.sqrt(12.0) / d.dt
    nr = len(spd) if s_r > 0 else 0
    sizes = [("x", nxp), ("meas", ny * D), ("est", ne), ("uh", m * (D + 1)), ("c", nzc), ("w", nw), ("rq", nr),
             ("xh", nxp * (D + 1))]
    sl, N, rows = block_layout(sizes)

    # the applied input over sample k: the filter / delay state (or, without one, the new command)
    c_rows = rows("c")
    iu = slice(d.blocks["u_prev"].start - n, d.blocks["u_prev"].stop - n) if d.delay else None
    Gam_u = kd.Gamma[:, d.input_index]
    # estimator: uh holds the applied inputs of samples k-D-1 .. k-1 (oldest first)
    uh = [rows("uh")[j * m:(j + 1) * m] for j in range(D + 1)]
    reading = rows("meas")[:ny] if D else Hx @ rows("x")  # the reading delivered at k (taken at k-D)
    # measurement noise (unit-variance inputs w = [white per reading; rounding per speed reading])
    # enters the reading when it is taken: directly into this sample's correction without
    # delay, else into the delay line
    sw = _white_std(model, kd.y_names, sens)
    G = np.zeros((ny, nr))
    G[spd[:nr], np.arange(nr)] = 1.0
    nv = ny + nr
    Nw = np.hstack([np.diag(sw), -s_r * G])  # reading noise from w ...
    Nrq = np.zeros((ny, N)) if nr == 0 else G @ rows("rq")  # ... and from the rounding memory
    if D == 0:
        reading = reading + Nrq
    Bw_zp = kd.L @ Nw if D == 0 else np.zeros((ne, nv))
    zm = kd.Phi @ rows("est") + Gam_u @ uh[0]
    zp = zm + kd.L @ (reading - kd.H @ zm)
    zf = zp
    for j in range(1, D + 1):
        zf = kd.Phi @ zf + Gam_u @ uh[j]
    Bw_zf = Bw_zp
    e = zf[:nx]
    Be = Bw_zf[:nx]
    Kx, Kc = d.K[:, :n], d.K[:, n:]
    Acc, Acx, Bc = d.Ad[n:, n:], d.Ad[n:, :n], d.Bd[n:]
    v = -Kx @ e - Kc @ c_rows
    Bv = -Kx @ Be
    c_new = (Acx - Bc @ Kx) @ e + (Acc - Bc @ Kc) @ c_rows
    Bc_new = (Acx - Bc @ Kx) @ Be
    w_next = np.zeros((nw, N))
    Bw_w = np.zeros((nw, nv))
    if nw:
        lead = feedforward_lead + D + comp_delay_steps
        Kw = d.ff_gain @ np.linalg.matrix_power(d.ff_W, lead)
        dh = zf[nx:nx + ns]
        Bdh = Bw_zf[nx:nx + ns]
        w_post = rows("w") + d.ff_L @ (dh - d.ff_H @ rows("w"))
        Bw_post = d.ff_L @ Bdh
        v = v - Kw @ w_post
        Bv = Bv - Kw @ Bw_post
        c_new = c_new - Bc @ (Kw @ w_post)
        Bc_new = Bc_new - Bc @ (Kw @ Bw_post)
        w_next = d.ff_W @ w_post
        Bw_w = d.ff_W @ Bw_post
    if d.delay:
        u_now, Bu_now = c_rows[iu], np.zeros((m, nv))  # applied over sample k: the filter state
    else:
        u_now, Bu_now = v, Bv
    A = np.zeros((N, N))
    Bw = np.zeros((N, nv))
    A[sl["x"]] = Ap @ rows("x") + Bp @ u_now
    Bw[sl["x"]] = Bp @ Bu_now
    if D:
        sm = sl["meas"]
        A[sm.start:sm.start + ny * (D - 1)] = rows("meas")[ny:]
        A[sm.stop - ny:sm.stop] = Hx @ rows("x")
    A[sl["est"]] = zp
    Bw[sl["est"]] = Bw_zp
    su = sl["uh"]
    A[su.start:su.stop - m] = rows("uh")[m:]
    A[su.stop - m:su.stop] = u_now
    Bw[su.stop - m:su.stop] = Bu_now
    A[sl["c"]] = c_new
    Bw[sl["c"]] = Bc_new
    A[sl["w"]] = w_next
    Bw[sl["w"]] = Bw_w
    Cu = u_now
    if D:
        sm = sl["meas"]
        A[sm.stop - ny:sm.stop] += Nrq
        Bw[sm.stop - ny:sm.stop] = Nw
    if nr:
        Bw[sl["rq"], ny + np.arange(nr)] = s_r
    # plant-state history x_{k-1} .. x_{k-D-1} (read by nothing: it only defines the errors below)
    sh = sl["xh"]
    A[sh.start:sh.start + nxp] = rows("x")
    A[sh.start + nxp:sh.stop] = rows("xh")[:nxp * D]
    pnames = list(lp.names)
    names = list(pnames)
    names += [f"meas.{k}.{y}" for k in range(D) for y in kd.y_names]
    names += [f"est.{s}" for s in kd.state_names]
    names += [f"uhist.{j}.{u}" for j in range(D + 1) for u in d.inputs]
    names += list(d.state_names[n:])
    names += [f"ctrl.ff.{k}" for k in range(nw)]
    names += [f"meas.rounding.{kd.y_names[i]}" for i in spd[:nr]]
    names += [f"hist.{j}.{x}" for j in range(D + 1) for x in pnames]
    # error coordinates for the modal analysis: estimator, delay-line and input-history states
    # as differences from the plant signals they copy (the eigenvalues are unchanged; the
    # participation of a plant mode then lies in the plant and controller states)
    T = np.eye(N)
    xh = [sh.start + j * nxp for j in range(D + 1)]  # x_{k-1-j}
    T[sl["est"].start + np.arange(nx), xh[D] + np.arange(nx)] = -1.0  # the estimate of x_{k-D-1}
    for k in range(D):  # meas[k]: the reading taken at k-D+k = x_{k-1-(D-1-k)}
        r0 = sl["meas"].start + k * ny
        T[r0:r0 + ny, xh[D - 1 - k]:xh[D - 1 - k] + nxp] -= Hx
    Bu = np.zeros((N, m))
    Bu[sl["x"]] = Bp
    return OutputFeedbackLoop(A, Bw, Cu, tuple(names), d.dt, d, kd, T, Bu)


def _default_sensors():
    return SensorModel()


def _white_std(model, y_names, sens) -> np.ndarray:
    """Standard deviations of the white part of each reading's noise (SI)."""
    out = []
    for n in y_names:
        owner, sig = n.split(".", 1)[0], n.rsplit(".", 1)[1]
        out.append({"omega_M": sens.omega_noise, "motor_torque": sens.torque_noise,
                    "looper_angle": sens.angle_noise}.get(sig, None)
                   if sig != "tension" else sens.tension_noise * model.mill.gap(owner).sigma_ref)
    return np.asarray(out, dtype=float)


def output_feedback_modes(loop: OutputFeedbackLoop, band_hz=(0.1, 500.0), stands=None):
    """Modes of the closed loop (see :func:`vibctl.controllers.lqr_closed_loop.closed_loop_modes`).

    Participation factors are taken in error coordinates (estimates, delayed
    readings and replayed inputs as their errors), so a plant mode's
    participation lies in the plant and controller states and an estimator mode's
    in the estimation errors.  Only the plant's ``S.twist`` states give twist
    participation, so estimator, filter and delay modes are never a stand's
    torsional mode.
    """
    model_stands = stands if stands is not None else loop.design.lin.stands
    T = loop.error_coordinates
    Ae = T @ loop.A @ np.linalg.solve(T, np.eye(T.shape[0]))
    # discrete eigenvalues with left and right eigenvectors: the delay lines are nilpotent
    # (Jordan blocks at z = 0), so the loop is not mapped to a continuous matrix as a whole
    lam, W, V = scipy.linalg.eig(Ae, left=True, right=True)
    names = loop.names
    groups = sorted({n.split(".")[0] for n in names})
    tw = {st: names.index(f"{st}.twist") for st in model_stands if f"{st}.twist" in names}
    f_lo, f_hi = band_hz
    out = []
    for k, z in enumerate(lam):
        if abs(z) < 1e-9 or z.imag <= 1e-12:
            continue
        sk = np.log(complex(z)) / loop.dt
        wn = abs(sk)
        f = wn / (2 * math.pi)
        if not f_lo <= f <= f_hi:
            continue
        v = V[:, k]
        w = W[:, k] / np.conj(np.vdot(W[:, k], v))
        part = np.abs(np.conj(w) * v)
        part = part / part.sum()
        pg = {g: 0.0 for g in groups}
        for n, pk in zip(names, part):
            pg[n.split(".")[0]] += float(pk)
        tp = {st: float(part[i]) for st, i in tw.items()}
        dom = max(model_stands, key=lambda st: pg.get(st, 0.0)) if model_stands else ""
        out.append(Mode(complex(sk), f, float(-sk.real / wn), dom, pg, tp, v, w))
    return sorted(out, key=lambda x: x.freq_hz)


def input_noise_rms(loop: OutputFeedbackLoop, input_name: str, corner_hz: float = 30.0,
                    n_freq: int = 4000) -> float:
    """RMS (SI) of the applied input above ``corner_hz`` driven by the measurement noise.

    The linear prediction of the measured figure: the input's spectrum from the
    closed loop, weighted by ``|H_hp|^4`` (a 4th-order Butterworth high-pass
    applied forward and backward squares its magnitude), integrated up to Nyquist.
    """
    d = loop.design
    if input_name not in d.inputs:
        raise ParameterError(f"input {input_name!r} is not an input of the design; valid: {', '.join(d.inputs)}")
    j = d.inputs.index(input_name)
    dt = loop.dt
    f = np.linspace(0.0, 0.5 / dt, n_freq + 1)[1:]
    z = np.exp(1j * 2 * math.pi * f * dt)
    b, a = scipy.signal.butter(4, corner_hz, btype="high", fs=1.0 / dt)
    _, h = scipy.signal.freqz(b, a, worN=f, fs=1.0 / dt)
    N = loop.A.shape[0]
    c = loop.Cu[j]
    psd = np.zeros(f.size)
    for k, zk in enumerate(z):
        g = c @ np.linalg.solve(zk * np.eye(N) - loop.A, loop.Bw)
        psd[k] = float(np.sum(np.abs(g) ** 2))
    # one-sided: variance = (1/pi) * integral_0^pi |G|^2 dw (unit-variance white inputs) = 2 dt * integral_0^(fs/2) ...
    var = 2.0 * dt * np.trapezoid(psd * np.abs(h) ** 4, f)
    return float(math.sqrt(var))


def load_disturbance_gain(loop: OutputFeedbackLoop, model, freqs_hz, stand: str | None = None,
                          open_loop: bool = False) -> np.ndarray:
    """Gain from a load torque on ``stand``'s roll to its shaft torque (N m / N m) at ``freqs_hz``.

    The disturbance acts on the plant only (the estimator does not know it: it
    has to estimate it); ``open_loop=True`` gives the same gain of the plant with
    its speed loops alone (the ``pi`` baseline).  At the spindle-tooth lines
    (:func:`~vibctl.controllers.lqr_design.tooth_lines`) the ratio of the two is
    the linear prediction of the oscillation ratio to ``pi``.
    """
    d = loop.design
    stand = d.stand if stand is None else stand
    lin = d.lin
    idx = d.state_index
    nx = len(idx)
    e = np.zeros((nx, 1))
    e[list(idx).index(model.index(f"{stand}.omega_L")), 0] = -1.0 / model.mill.stand(stand).J_L
    Ap, Ed = zoh(lin.A[np.ix_(idx, idx)], e, d.dt)
    c = lin.C[lin.output_names.index(f"{stand}.shaft_torque")][idx]
    if open_loop:
        A, b, cc = Ap, Ed[:, 0], c
    else:
        N = loop.A.shape[0]
        A, b, cc = loop.A, np.zeros(N), np.zeros(N)
        b[:nx], cc[:nx] = Ed[:, 0], c
    out = []
    for f in np.atleast_1d(freqs_hz):
        z = np.exp(1j * 2 * math.pi * f * d.dt)
        out.append(abs(cc @ np.linalg.solve(z * np.eye(A.shape[0]) - A, b)))
    return np.asarray(out)


@dataclass(frozen=True)
class OutputFeedbackTuning:
    """Result of :func:`tune_output_feedback`: the chosen settings and their linear predictions.

    ``ratio`` is the predicted oscillation ratio to ``pi`` at the tooth lines (RMS over the
    lines of :func:`load_disturbance_gain`, closed / open loop), ``noise_Nm`` the predicted
    torque-trim noise above the corner (:func:`input_noise_rms`), ``zeta`` the smallest damping
    ratio of the loop's modes in which the target stand's twist takes part; ``table`` every evaluated point as
    ``(input_filter_hz, feedforward_lead, load_rw_gain, ratio, noise_Nm, zeta)``.
    """

    input_filter_hz: float
    feedforward_lead: int
    load_rw_gain: float
    ratio: float
    noise_Nm: float
    zeta: float
    table: tuple


def tune_output_feedback(model, tr, noise_trim=None, noise_limit_Nm: float = 40e3, zeta_min: float = 0.5,
                         input_filters_hz=(22.0, 26.0, 30.0), leads=(8, 10, 12, 14), load_rw_gains=(1.0, 1.5, 2.5),
                         meas_delay_steps: int = 1, comp_delay_steps: int = 1, q: float = 1.0,
                         noise_input: str | None = None, corner_hz: float = 30.0) -> OutputFeedbackTuning:
    """Joint choice of input filter, EKF load random walk and feedforward lead of ``lqr-drive+ekf``.

    For every combination the LQR (with the input filter designed in) and the
    Kalman filter are designed, the output-feedback loop with both delays is
    formed, and the point is kept if its predicted torque-trim noise is at most
    ``noise_limit_Nm`` and every 5-60 Hz mode in which the target stand's twist
    takes part (participation >= 5 %) has ``zeta >= zeta_min``, at both
    operating points; of those, the one with the smallest predicted tooth-line
    oscillation ratio to ``pi`` wins (docs/targets.md: noise <= 50 kN m, ratio <= 0.35).

    Parameters
    ----------
    model : the design model.
    tr : operating point of the performance prediction (e.g. after tail-out).
    noise_trim : operating point of the noise prediction (default ``tr``).
    noise_limit_Nm : admissible predicted noise, N m (leave a margin below the target).
    zeta_min : admissible torsional damping ratio.
    input_filters_hz, leads, load_rw_gains : the candidates.
    meas_delay_steps, comp_delay_steps : the loop's delays (field: 1, 1).
    q : LQR weight scale.
    noise_input : the input whose noise is limited (default the target stand's torque trim).
    corner_hz : high-pass corner of the noise figure, Hz.

    Returns
    -------
    OutputFeedbackTuning

    Raises
    ------
    vibctl.plant.params.ParameterError
        If no candidate meets the noise limit and the damping.
    """
    noise_trim = tr if noise_trim is None else noise_trim
    table = []
    best = None
    for fhz in input_filters_hz:
        d = design_drive(model, tr, q=q, input_filter_hz=fhz, feedforward="cancel")
        dn = d if noise_trim is tr else design_drive(model, noise_trim, q=q, input_filter_hz=fhz, feedforward="cancel")
        # the loop's plant eigenvalues are the LQR's (separation): the smallest damping ratio of the
        # band's modes in which the target stand's twist takes part (>= 5 %), at both operating
        # points (two modes may share the twist almost equally)
        zeta = float(min(min_damping_cl(d), min_damping_cl(dn)))
        lines = tooth_lines(model, [d.stand]) / (2 * math.pi)
        if lines.size == 0:
            raise ParameterError(f"{d.stand}.kappa = 0: no tooth lines to tune the feedforward on")
        name = noise_input or f"{d.stand}.torque_trim"
        for g in load_rw_gains:
            tun = EKFTuning(load_rw_gain=g)
            kd = kalman_design(model, tr, d.dt, tuning=tun, states=d.state_index)
            kn = kd if dn is d else kalman_design(model, noise_trim, d.dt, tuning=tun, states=dn.state_index)
            for lead in leads:
                loop = output_feedback_loop(model, d, kd, meas_delay_steps, comp_delay_steps, lead)
                gcl = load_disturbance_gain(loop, model, lines)
                gol = load_disturbance_gain(loop, model, lines, open_loop=True)
                ratio = float(np.sqrt(np.mean(gcl ** 2) / np.mean(gol ** 2)))
                ln = loop if dn is d and kn is kd else output_feedback_loop(model, dn, kn, meas_delay_steps,
                                                                            comp_delay_steps, lead)
                noise = input_noise_rms(ln, name, corner_hz, n_freq=300)
                stable = float(np.max(np.abs(np.linalg.eigvals(loop.A)))) < 1.0
                row = (float(fhz), int(lead), float(g), ratio, noise, zeta)
                table.append(row)
                if stable and noise <= noise_limit_Nm and zeta >= zeta_min and (best is None or ratio < best[3]):
                    best = row
    if best is None:
        raise ParameterError(f"no candidate meets noise <= {noise_limit_Nm:g} N m and zeta >= {zeta_min:g}; "
                             "widen the candidates or relax the limits")
    return OutputFeedbackTuning(*best[:3], ratio=best[3], noise_Nm=best[4], zeta=best[5], table=tuple(table))
