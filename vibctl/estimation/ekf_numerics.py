"""The numerics of the mill EKF as CasADi functions: one source for the Python filter and the C export.

:class:`vibctl.estimation.ekf.MillEKF` compiles these functions for its native per-sample
call; :mod:`vibctl.export` generates C from the same functions.  Nothing here holds
filter state: every function maps inputs to outputs.

* :func:`augmented_rhs`, :func:`augmented_step_function` -- the augmented model
  ``z = [x; d]`` (one load-torque disturbance per stand) and its RK4 step with the exact
  Jacobian ``F`` (module docstring of :mod:`vibctl.estimation.ekf`);
* :func:`ekf_predict` -- the prior ``z = phi(z, u, p)``, ``P = F P F' + Q`` (each entry
  of the triangle summed over the sparser of its two rows of ``F``);
* :func:`ekf_mean` -- the mean-only prediction (forward prediction through a delay);
* :func:`ekf_gate` -- innovations and the gate's scale per reading;
* :func:`ekf_update` -- the measurement update with a 0/1 mask for missing readings
  (a missing reading's gain is exactly zero: the reduced update).  The readings are
  independent (diagonal ``R``), so it is the sequence of scalar updates
  ``P -= c c' / s`` (``c = P h_i'``, ``s = c_i + r_i``): the Joseph form
  ``(I-KH) P (I-KH)' + K R K'`` for the optimal gain, symmetric by construction (one
  triangle), at a small fraction of its operations (the two differ by rounding only);
* :func:`load_feedforward_function` -- the set-up load-torque feedforward of
  :func:`vibctl.loop.automation.load_feedforward` (the prediction's torque reference under
  field conditions);
* :func:`ekf_sample` -- one whole sample of :class:`~vibctl.estimation.ekf.MillEKF` (queue
  of held inputs through the measurement delay, prediction, stale-reading check,
  innovation gate, update, bound check, forward prediction) as one function.

Covariances travel as their lower triangle, column-major (:func:`lower_index`).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from vibctl.native.kernels import covariance_kernel, covariance_plan
from vibctl.plant.model import MillModel
from vibctl.plant.params import ParameterError

__all__ = ["augmented_rhs", "augmented_step_function", "bias_step_function", "disturbance_matrix", "lower_index", "ekf_predict",
           "ekf_mean", "ekf_gate", "ekf_update", "load_feedforward_function", "ekf_sample", "SampleLayout",
           "open_variances"]


# --------------------------------------------------------------------------- model
def disturbance_matrix(model: MillModel) -> np.ndarray:
    """``E`` (nx x n_stands): ``-1 / J_L`` in each stand's ``omega_L`` row (how ``d`` enters)."""
    E = np.zeros((model.nx, len(model.stands)))
    for j, s in enumerate(model.mill.stands):
        E[model.index(f"{s.name}.omega_L"), j] = -1.0 / s.J_L
    return E


def augmented_rhs(model: MillModel) -> ca.Function:
    """``f_aug(x, d, u, p, t) = f(x, u, p, t) + E d`` (cached per model).

    ``d`` (N m, one per stand in ``model.stands`` order) is an extra load torque
    (positive braking): ``E`` holds ``-1 / J_L`` in each stand's ``omega_L`` row.

    Examples
    --------
    >>> import numpy as np
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.plant.trim import trim
    >>> m = build_model(load_preset("csp-f3")); tr = trim(m)
    >>> f_aug = augmented_rhs(m)
    >>> dx = np.asarray(f_aug(tr.x, [1000.0], tr.u, tr.p, 0.0) - f_aug(tr.x, [0.0], tr.u, tr.p, 0.0)).ravel()
    >>> round(float(dx[m.index("F3.omega_L")]), 9)    # -1000 N m / J_L, J_L = 1000 kg m^2
    -1.0
    """
    key = ("ekf_f_aug",)
    if key not in model.cache:
        x = ca.SX.sym("x", model.nx)
        d = ca.SX.sym("d", len(model.stands))
        u = ca.SX.sym("u", model.nu)
        p = ca.SX.sym("p", model.np_)
        t = ca.SX.sym("t")
        xdot = model.f(x, u, p, t) + ca.mtimes(ca.DM(disturbance_matrix(model)), d)
        model.cache[key] = ca.Function("f_aug", [x, d, u, p, t], [xdot], ["x", "d", "u", "p", "t"], ["xdot"])
    return model.cache[key]


def augmented_step_function(model: MillModel, dt: float, n_sub: int = 1) -> ca.Function:
    """The symbolic (SX) EKF prediction ``(z, u, p, t) -> (z_next, F)`` (cached per model).

    ``z = [x; d]``; ``z_next`` is ``n_sub`` RK4 substeps of :func:`augmented_rhs` over
    ``dt`` (s) with ``u``, ``p`` held and ``d`` constant, tensions clipped at zero, the
    schedule entry ``excitation`` forced to 0; ``F`` (dense) its exact Jacobian, by the
    chain rule through the RK4 stages (equal to CasADi's derivative of the whole step to
    1e-13, with 36 % fewer operations on ``csp-f2-f4``).
    :func:`vibctl.estimation.tuning.augmented_step` compiles it; :mod:`vibctl.export` writes
    C generated from it.
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ParameterError(f"dt={dt!r} s must be finite and > 0")
    if not (isinstance(n_sub, int) and 1 <= n_sub <= 20):
        raise ParameterError(f"n_sub={n_sub!r} out of range; valid integer [1, 20]")
    key = ("ekf_step_sx", float(dt), int(n_sub))
    if key not in model.cache:
        ns = len(model.stands)
        nz = model.nx + ns
        f_aug = augmented_rhs(model)
        z = ca.SX.sym("z", nz)
        u = ca.SX.sym("u", model.nu)
        p = ca.SX.sym("p", model.np_)
        t = ca.SX.sym("t")
        iexc = model.schedule_index("excitation")
        p_off = ca.vertcat(*[ca.SX(0) if i == iexc else p[i] for i in range(model.np_)])
        x, d = z[: model.nx], z[model.nx:]
        h = dt / n_sub
        # the exact Jacobian by the chain rule through the RK4 stages: with the continuous
        # Jacobian A = df/dx (sparse) at each stage point and the sensitivity X = dx_k/dz,
        # dk_i = A_i (X + c_i h dk_{i-1}) + [0 E] (E = df/dd, constant); 40 % fewer operations
        # than differentiating the whole step (the same derivative, up to rounding)
        xs = ca.SX.sym("xs", model.nx)
        A_fun = ca.Function("ekf_A", [xs, d, u, p, t], [ca.sparsify(ca.jacobian(f_aug(xs, d, u, p_off, t), xs))])
        nx = model.nx
        Ed = ca.horzcat(ca.SX(nx, nx), ca.SX(ca.sparsify(ca.DM(disturbance_matrix(model)))))
        X = ca.horzcat(ca.SX.eye(nx), ca.SX(nx, ns))
        xk = x
        for k in range(n_sub):
            tk = t + k * h
            k1 = f_aug(xk, d, u, p_off, tk)
            x2 = xk + 0.5 * h * k1
            k2 = f_aug(x2, d, u, p_off, tk + 0.5 * h)
            x3 = xk + 0.5 * h * k2
            k3 = f_aug(x3, d, u, p_off, tk + 0.5 * h)
            x4 = xk + h * k3
            k4 = f_aug(x4, d, u, p_off, tk + h)
            D1 = ca.mtimes(A_fun(xk, d, u, p, tk), X) + Ed
            D2 = ca.mtimes(A_fun(x2, d, u, p, tk + 0.5 * h), X + 0.5 * h * D1) + Ed
            D3 = ca.mtimes(A_fun(x3, d, u, p, tk + 0.5 * h), X + 0.5 * h * D2) + Ed
            D4 = ca.mtimes(A_fun(x4, d, u, p, tk + h), X + h * D3) + Ed
            xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            X = X + (h / 6.0) * (D1 + 2 * D2 + 2 * D3 + D4)
        v = ca.SX.sym("v")
        clip_der = ca.Function("clip_der", [v], [ca.jacobian(ca.fmax(v, 0), v)])  # as the AD of the clip
        for i in model.tension_indices:
            X[i, :] = clip_der(xk[i]) * X[i, :]
            xk[i] = ca.fmax(xk[i], 0)
        z_next = ca.vertcat(xk, d)
        F = ca.densify(ca.vertcat(X, ca.horzcat(ca.SX(ns, nx), ca.SX.eye(ns))))
        model.cache[key] = ca.Function("ekf_step", [z, u, p, t], [z_next, F], ["z", "u", "p", "t"], ["z_next", "F"])
    return model.cache[key]


def bias_step_function(step_sx: ca.Function, n_bias: int) -> ca.Function:
    """``step_sx`` with ``n_bias`` reading-bias states appended, held constant: ``(z, u, p, t) -> (z_next, F)``.

    The biases (N m, one per motor-torque reading) are random walks: the prediction leaves
    them unchanged (``F`` holds an identity block for them), they enter only the readings
    (``y = T_M + b``).  ``n_bias = 0`` returns ``step_sx`` itself.
    """
    nb = int(n_bias)
    if nb == 0:
        return step_sx
    nz = step_sx.size1_in(0)
    z = ca.SX.sym("z", nz + nb)
    u = ca.SX.sym("u", step_sx.size1_in(1))
    p = ca.SX.sym("p", step_sx.size1_in(2))
    t = ca.SX.sym("t")
    zn, F = step_sx(z[:nz], u, p, t)
    F_ext = ca.densify(ca.vertcat(ca.horzcat(F, ca.SX(nz, nb)), ca.horzcat(ca.SX(nb, nz), ca.SX.eye(nb))))
    return ca.Function(step_sx.name() + "_bias", [z, u, p, t], [ca.vertcat(zn, z[nz:]), F_ext],
                       ["z", "u", "p", "t"], ["z_next", "F"])


# --------------------------------------------------------------------------- helpers
def _sym_lower(name: str, n: int):
    """A symmetric ``n x n`` symbol stored as its lower triangle (column-major), and the full matrix."""
    low = ca.SX.sym(name, n * (n + 1) // 2)
    return low, _unpack_lower(low, n)


def _unpack_lower(low, n: int):
    M = ca.SX(n, n)
    k = 0
    for j in range(n):
        for i in range(j, n):
            M[i, j] = low[k]
            M[j, i] = low[k]
            k += 1
    return M


def _lower(M) -> ca.SX:
    """Lower triangle (column-major) of a square SX matrix as a vector."""
    n = M.shape[0]
    return ca.vertcat(*[M[i, j] for j in range(n) for i in range(j, n)])


def lower_index(n: int) -> np.ndarray:
    """Positions of the lower-triangle entries in a column-major ``n x n`` array (for packing in Python)."""
    return np.array([i + n * j for j in range(n) for i in range(j, n)], dtype=int)


def _covariance_lower(F, P, q_lower) -> ca.SX:
    """Lower triangle (column-major) of ``F P F' + Q`` for a sparse ``F``; ``q_lower`` is ``Q``'s.

    With ``G = F P``, entry ``(i, j)`` is ``F[i, :] G[j, :]'`` or, equal by the symmetry of
    ``P``, ``F[j, :] G[i, :]'``: each entry is summed over the sparser of the two rows of
    ``F`` (on ``csp-f2-f4`` 4.0k multiply-adds for the triangle instead of 6.0k), in the order of
    :func:`vibctl.native.kernels.covariance_plan`, which the compact C of the same product follows.
    """
    plan = covariance_plan(F.sparsity())
    G = ca.mtimes(F, P)  # G[b, c] summed over row b of F, ascending column (the plan's order)
    out = []
    for k, (_, _, a, b) in enumerate(plan.pairs):
        acc = q_lower[k]
        for c, pos in plan.rows[a]:
            acc = acc + F.nz[pos] * G[b, c]
        out.append(acc)
    return ca.vertcat(*out)


def _kernel_computes_the_sx(F) -> bool:
    """Whether :func:`vibctl.native.kernels.covariance_kernel` computes ``_covariance_lower(F, ...)`` bit
    for bit: CasADi folds a constant into a product with a constant (``c1 (c2 x) -> (c1 c2) x``), which
    the kernel does not, so a row of ``F`` whose one nonzero is a constant other than +-1 (a row of ``G``
    that is such a product) keeps the SX."""
    plan = covariance_plan(F.sparsity())
    for r in plan.rows:
        if len(r) == 1:
            v = F.nz[r[0][1]]
            if v.is_constant() and float(v) not in (1.0, -1.0):
                return False
    return True


def _diagonal_r(R) -> np.ndarray:
    Rd = np.asarray(R, dtype=float)
    if not np.allclose(Rd, np.diag(np.diag(Rd)), rtol=0, atol=0):
        raise ParameterError("export needs a diagonal measurement covariance R")
    return np.diag(Rd).copy()


def _update(z, P, y, mask, h_index, r, bias_index=None):
    """Masked update (module docstring): ``(z_post, P_post, nis)`` as expressions.

    The readings are independent (diagonal ``R``), so the update is the sequence of
    scalar updates, one per reading: with ``c = P h_i'`` and ``s = c_i + r_i``,
    ``z += c (y_i - z_i) / s``, ``P -= c c' / s`` (the Joseph form for the optimal gain,
    the lower triangle only), ``nis += (y_i - z_i)^2 / s``; equal to the batch update
    with ``S = H P H' + R`` up to rounding, at 3/4 of its operations.  A missing reading
    (``mask`` 0) has a zero gain.  ``bias_index[k] >= 0`` (default none) makes reading ``k``
    the sum of states ``h_index[k]`` and ``bias_index[k]`` (a reading with a bias state).
    """
    nz = z.shape[0]
    L = [[P[i, j] for j in range(i + 1)] for i in range(nz)]  # lower triangle, L[i][j] with i >= j

    def col(h):
        return [L[i][h] if i >= h else L[h][i] for i in range(nz)]

    zs = [z[i] for i in range(nz)]
    nis = ca.SX(0)
    for k, h in enumerate(h_index):
        b = bias_index[k] if bias_index else -1
        if b < 0:
            c = col(h)
            inv_s = 1.0 / (c[h] + r[k])
            e = mask[k] * (y[k] - zs[h])
        else:  # the reading is state h plus its bias state b: h_i has two ones
            c = [ci + cb for ci, cb in zip(col(h), col(b))]
            inv_s = 1.0 / (c[h] + c[b] + r[k])
            e = mask[k] * (y[k] - zs[h] - zs[b])
        g = [mask[k] * inv_s * ci for ci in c]  # gain
        zs = [zs[i] + g[i] * e for i in range(nz)]
        L = [[L[i][j] - g[i] * c[j] for j in range(i + 1)] for i in range(nz)]
        nis = nis + e * e * inv_s
    Pn = ca.SX(nz, nz)
    for i in range(nz):
        for j in range(i + 1):
            Pn[i, j] = L[i][j]
            Pn[j, i] = L[i][j]
    return ca.vertcat(*zs), Pn, nis


# --------------------------------------------------------------------------- the parts
def ekf_predict(model, step_sx: ca.Function, Q: np.ndarray, name: str, covariance: str = "expressions") -> ca.Function:
    """``(z, P, u, p) -> (z_next, P_next)`` with ``P`` as its lower triangle.

    ``step_sx`` is :func:`augmented_step_function`; ``Q`` the process-noise covariance
    per sample.  The prediction of the mill EKF does not depend on time (the excitation
    is switched off inside it); a model that does is refused, since the generated step
    carries no clock.  ``covariance="kernel"`` (for code generation: the C export) returns the
    same prediction with ``F P F' + Q`` as the compact C of
    :func:`vibctl.native.kernels.covariance_kernel` (bit for bit the SX function's numbers; a
    full ``Q`` keeps the SX function).
    """
    if covariance not in ("expressions", "kernel"):
        raise ParameterError(f"covariance={covariance!r}; valid: 'expressions', 'kernel'")
    nz = step_sx.size1_in(0)
    z = ca.SX.sym("z", nz)
    u = ca.SX.sym("u", step_sx.size1_in(1))
    p = ca.SX.sym("p", step_sx.size1_in(2))
    t = ca.SX.sym("t")
    z_next, F = step_sx(z, u, p, t)
    if ca.depends_on(ca.vertcat(z_next, ca.vec(F)), t):
        raise ParameterError(f"the EKF prediction of preset {model.mill.name} depends on time; export needs a "
                             "time-invariant prediction")
    Pl, P = _sym_lower("P", nz)
    Qd = np.asarray(Q, dtype=float)
    names_in, names_out = ["z", "P", "u", "p"], ["z_next", "P_next"]
    z_next, F = step_sx(z, u, p, 0.0)
    F = ca.sparsify(F)  # structural zeros of the Jacobian cost nothing below
    if covariance == "kernel" and np.array_equal(Qd, np.diag(np.diag(Qd))) and _kernel_computes_the_sx(F):
        prior = ca.Function(name + "_prior", [z, u, p], [z_next, F.nz[:]], {"cse": True})
        kernel = covariance_kernel(F.sparsity(), name + "_covariance")
        mx = [ca.MX.sym(nm, v.sparsity()) for nm, v in zip(names_in, (z, Pl, u, p))]
        zm, Fm = prior(mx[0], mx[2], mx[3])
        return ca.Function(name, mx, [zm, kernel(Fm, mx[1], ca.DM(np.diag(Qd)))], names_in, names_out)
    Pn = _covariance_lower(F, P, Qd.ravel(order="F")[lower_index(nz)].tolist())
    return ca.Function(name, [z, Pl, u, p], [z_next, Pn], names_in, names_out, {"cse": True})


def ekf_mean(step_sx: ca.Function, name: str) -> ca.Function:
    """``(z, u, p) -> z_next``: the mean-only prediction (forward prediction through a measurement delay)."""
    z = ca.SX.sym("z", step_sx.size1_in(0))
    u = ca.SX.sym("u", step_sx.size1_in(1))
    p = ca.SX.sym("p", step_sx.size1_in(2))
    z_next, _ = step_sx(z, u, p, 0.0)
    return ca.Function(name, [z, u, p], [z_next], ["z", "u", "p"], ["z_next"], {"cse": True})


def open_variances(r, r_open, open_flags, p, new):
    """The readings' variances ``r`` with those of :func:`ekf_sample`'s ``open_flags`` taken from
    ``r_open`` where ``new`` and the schedule ``p`` has the reading's stand loaded and its front gap
    empty (expressions; the other readings' entries are ``r``'s, unchanged)."""
    return ca.vertcat(*[r[k] if of is None else
                        ca.if_else(new * (p[int(of[0])] > 0.5) * (p[int(of[1])] < 0.5), r_open[k], r[k])
                        for k, of in enumerate(open_flags)])


def _open_inputs(R_open, open_flags, r, np_):
    """``(r_expr, extra_inputs, extra_names)`` of :func:`ekf_gate` / :func:`ekf_update`: without
    ``open_flags`` (or none set) ``r`` itself and no inputs, else the open variances on the inputs
    ``p`` (the readings' schedule, ``np_``) and ``new`` (1 from the second sample on)."""
    if open_flags is None or all(of is None for of in open_flags):
        return r, [], []
    if R_open is None or np_ is None:
        raise ParameterError("open_flags need R_open and np_ (the schedule's size)")
    p, new = ca.SX.sym("p", int(np_)), ca.SX.sym("new")
    r_open = np.diag(np.asarray(R_open, dtype=float))
    return open_variances(r, r_open, open_flags, p, new), [p, new], ["p", "new"]


def ekf_gate(h_index, R: np.ndarray, nz: int, name: str, R_open=None, open_flags=None, np_=None) -> ca.Function:
    """``(z, P, y, y2) -> (innov, scale)``: innovation ``y - z[h]`` and the gate's scale per reading.

    The scale is the innovation variance ``P_hh + R_hh`` or, when larger, ``y2``, the running
    mean square of the reading's accepted innovations; the chi-square gate of
    :class:`~vibctl.estimation.ekf.MillEKF` compares ``innov**2`` with ``gate * scale``.  With
    ``open_flags`` (as :func:`ekf_sample`'s) the function takes two more inputs, ``p`` (the schedule
    of the readings' time, ``np_`` entries) and ``new``, and the readings they mark take their
    variance from ``R_open`` where :func:`open_variances` says so."""
    h_index = [int(i) for i in h_index]
    r = np.diag(np.asarray(R, dtype=float))
    r, extra, extra_names = _open_inputs(R_open, open_flags, r, np_)
    z = ca.SX.sym("z", nz)
    Pl, P = _sym_lower("P", nz)
    y = ca.SX.sym("y", len(h_index))
    y2 = ca.SX.sym("y2", len(h_index))
    s = ca.vertcat(*[P[i, i] + r[k] for k, i in enumerate(h_index)])
    return ca.Function(name, [z, Pl, y, y2, *extra], [y - z[h_index], ca.fmax(s, y2)],
                       ["z", "P", "y", "y2", *extra_names], ["innov", "scale"])


def ekf_update(h_index, R: np.ndarray, nz: int, name: str, R_open=None, open_flags=None,
               np_=None) -> ca.Function:
    """``(z, P, y, mask) -> (z_post, P_post, nis)``: update for readings ``y = z[h_index] + v``.

    ``R`` is the (diagonal) measurement covariance; ``mask[i]`` is 1 for a reading
    present, 0 for a missing one (its ``y[i]`` must be finite, e.g. 0).  ``P`` in and
    out as its lower triangle; ``P_post = P - W W'`` equals the Joseph form of
    :class:`~vibctl.estimation.reference.DriveEKF` for the optimal gain (this module's docstring).
    ``R_open``, ``open_flags``, ``np_``: the two more inputs ``p``, ``new`` of :func:`ekf_gate`.
    """
    h_index = [int(i) for i in h_index]
    r = _diagonal_r(R)
    r, extra, extra_names = _open_inputs(R_open, open_flags, r, np_)
    z = ca.SX.sym("z", nz)
    Pl, P = _sym_lower("P", nz)
    y = ca.SX.sym("y", len(h_index))
    mask = ca.SX.sym("mask", len(h_index))
    z_post, P_post, nis = _update(z, P, y, mask, h_index, r)
    return ca.Function(name, [z, Pl, y, mask, *extra], [z_post, _lower(P_post), nis],
                       ["z", "P", "y", "mask", *extra_names], ["z_post", "P_post", "nis"], {"cse": True})


def load_feedforward_function(model, x_ref: np.ndarray, name: str, automation_on: bool | None = None) -> ca.Function:
    """``p -> T_ff``: the set-up load-torque feedforward per stand (N m) of
    :func:`vibctl.loop.automation.load_feedforward` with the same arguments: the model's
    ``S.setup_feedforward`` output (speed-loop flag from ``p``, or forced by
    ``automation_on``), or, for a model without that output, the ``torque_ref`` output
    with the speed loop opened, the speed integrators at zero and no input."""
    p = ca.SX.sym("p", model.np_)
    x = np.array(x_ref, dtype=float).copy()
    i_sl = model.schedule_index("speed_loop")
    direct = f"{model.stands[0]}.setup_feedforward" in model.output_names
    sl = p[i_sl] if automation_on is None else ca.SX(1.0 if automation_on else 0.0)
    if direct:
        rows = [model.output_index(f"{s}.setup_feedforward") for s in model.stands]
    else:
        sl = ca.SX(0.0)
        for s in model.stands:
            x[model.index(f"{s}.speed_int")] = 0.0
        rows = [model.output_index(f"{s}.torque_ref") for s in model.stands]
    p_used = ca.vertcat(*[sl if i == i_sl else p[i] for i in range(model.np_)])
    y = model.y(ca.DM(x), ca.DM.zeros(model.nu), p_used, 0.0)
    return ca.Function(name, [p], [y[rows]], ["p"], ["T_ff"])


# --------------------------------------------------------------------------- one whole sample
class SampleLayout:
    """Where the parts of the filter state and of the design data live in :func:`ekf_sample`.

    The state vector ``s`` holds, in this order: ``z`` (nz), ``P`` (lower triangle,
    ``nz (nz + 1) / 2``), the queue of held inputs ``U`` (``nu x (delay + 1)``,
    column-major: one column per slot), their schedules ``Pq`` (``np x (delay + 1)``),
    their start times ``Tq`` (``delay + 1``), and per reading the last finite value
    ``y_last``, the count of bit-for-bit repeats ``same``, the gate's rejection streak
    ``streak`` and the running mean square of accepted innovations ``y2``.  The queue
    holds the ``n`` most recent intervals in its last ``n`` slots, the newest last.

    The design data ``params`` are the process-noise variances ``q`` (diagonal of
    ``Q``, nz), the measurement-noise variances ``r`` (diagonal of ``R``, ny) and
    ``r_open`` (ny: those of a reading whose stand carries strip with its front gap empty,
    :func:`ekf_sample`'s ``open_flags``), the
    bounds ``bound`` and their centre ``zref`` (nz each; ``1e300`` for no bound), and
    the scalars ``gate`` (threshold of the squared normalized innovation), ``gate_reset``,
    ``stale_samples`` and ``gate_ms_rate``: inputs, not constants, so that one compiled
    function serves every tuning and sensor set.

    ``flags`` (input) are ``[new, predict, active_1..active_D]`` (:meth:`flags`); ``info``
    (output) is ``[fine, rejected, nis, accepted]``.

    Parameters
    ----------
    nz, nu, np_, ny : sizes of the augmented state, input, schedule and readings.
    delay : measurement delay in samples (``D``).

    Attributes
    ----------
    slices, param_slices : dict name -> ``slice`` into ``s`` and ``params``;
    size, n_params, n_flags : lengths of ``s``, ``params`` and ``flags``.
    """

    def __init__(self, nz: int, nu: int, np_: int, ny: int, delay: int):
        self.nz, self.nu, self.np_, self.ny, self.delay = int(nz), int(nu), int(np_), int(ny), int(delay)
        q = self.delay + 1
        self.slices, self.size = self._slices([("z", nz), ("P", nz * (nz + 1) // 2), ("U", nu * q),
                                               ("Pq", np_ * q), ("Tq", q), ("y_last", ny), ("same", ny),
                                               ("streak", ny), ("y2", ny)])
        self.param_slices, self.n_params = self._slices([("q", nz), ("r", ny), ("r_open", ny), ("bound", nz), ("zref", nz),
                                                         ("gate", 1), ("gate_reset", 1), ("stale_samples", 1),
                                                         ("gate_ms_rate", 1)])
        self.n_flags = 2 + self.delay

    @staticmethod
    def _slices(sizes):
        out, k = {}, 0
        for nm, n in sizes:
            out[nm] = slice(k, k + int(n))
            k += int(n)
        return out, k

    def params(self, Q, R, bound, zref, gate: float | None, gate_reset: int, stale_samples: int | None,
               gate_ms_rate: float, R_open=None) -> np.ndarray:
        """The ``params`` vector (``Q``, ``R`` and ``R_open`` must be diagonal; ``inf`` bounds become ``1e300``;
        ``R_open`` (default ``R``) is the readings' covariance while their stand has no front strip)."""
        v = np.zeros(self.n_params)
        ps = self.param_slices
        v[ps["q"]] = _diagonal(Q, "Q")
        v[ps["r"]] = _diagonal(R, "R")
        v[ps["r_open"]] = _diagonal(R if R_open is None else R_open, "R_open")
        b = np.asarray(bound, dtype=float)
        v[ps["bound"]] = np.where(np.isfinite(b), b, 1e300)
        v[ps["zref"]] = zref
        v[ps["gate"]] = np.inf if gate is None else float(gate)
        v[ps["gate_reset"]] = int(gate_reset)
        v[ps["stale_samples"]] = np.inf if not stale_samples else int(stale_samples)
        v[ps["gate_ms_rate"]] = float(gate_ms_rate)
        return v

    def flags(self, n_queued: int, new: bool) -> np.ndarray:
        """``flags`` for ``n_queued`` held intervals after this sample's new one (``new``) is queued."""
        D = self.delay
        predict = n_queued > D
        left = n_queued - int(predict)  # intervals between the readings' time and now
        f = np.zeros(self.n_flags)
        f[0], f[1] = float(new), float(predict)
        for k in range(1, D + 1):
            f[1 + k] = float(k >= D + 1 - left)  # forward-prediction slots
        return f


def _diagonal(M, what: str) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.ndim != 2 or np.any(M != np.diag(np.diag(M))):
        raise ParameterError(f"the one-call EKF sample needs a diagonal {what}")
    return np.diag(M).copy()


def ekf_sample(step_sx: ca.Function, h_index, layout: SampleLayout, gate: bool = True, stale: bool = True,
               automation: dict | None = None, name: str = "ekf_sample", bias_index=None,
               covariance: str = "expressions", open_flags=None) -> ca.Function:
    """One sample of :class:`~vibctl.estimation.ekf.MillEKF` as one function.

    ``(s, y, u_new, p_new, t_new, applied, flags, params) -> (s_next, x_est, info)``
    with the vectors of :class:`SampleLayout`:

    1. with ``flags[0]`` the new interval (input ``u_new`` held from ``t_new``, schedule
       ``p_new``) enters the queue as its last slot, the others move up by one; under
       field conditions (``automation``) its schedule's speed loop is opened and the
       basic automation's torque reference that acted (``applied``, N m per stand) less
       the speed-integrator estimate and the set-up feedforward is added to the
       torque-trim inputs;
    2. with ``flags[1]`` the filter predicts through the first slot (``z = phi(z)``,
       ``P = F P F' + Q``, as :func:`ekf_predict`);
    3. a reading is used if finite, not repeated bit for bit on ``stale_samples``
       samples (``stale``), and (``gate``) its squared innovation is within ``gate``
       times its scale (as :func:`ekf_gate`), unless rejected ``gate_reset`` times
       running; the running mean square of accepted innovations moves by ``gate_ms_rate``;
    4. the masked update (as :func:`ekf_update`);
    5. ``fine`` (``info[0]``): every state finite and within ``bound`` of ``zref``, every
       variance >= 0 (else the caller restarts the filter);
    6. ``x_est``: the posterior predicted (mean only) through the queue slots ``1..D``
       that ``flags[2:]`` mark active.

    Parameters
    ----------
    step_sx : :func:`augmented_step_function`.
    h_index : the state index of each reading.
    layout : :class:`SampleLayout`.
    gate, stale : with the innovation gate / the stale-reading check.
    automation : ``None``, or ``{"ff": p -> T_ff, "iuT": ..., "ixI": ..., "i_sl": ...}``:
        :func:`load_feedforward_function`, the torque-trim inputs, the speed-integrator
        states and the speed-loop schedule entry.
    name : the function's name.
    bias_index : per reading the index of its bias state, or -1 (default: none); a reading
        with one is the sum of its state and the bias (:func:`bias_step_function`).
    open_flags : per reading ``None`` or the schedule indices ``(load, front_present)`` of its stand's
        ``S.load`` flag and its front gap's ``G.present`` flag (default: none): such a reading takes
        its variance from ``r_open`` instead of ``r`` while the schedule of the readings' time
        (``p_new``, the previous update's) has the stand loaded and the gap empty
        (:func:`vibctl.estimation.tuning.front_gap_flags`); on the first sample (no ``new``), ``r``.
    covariance : ``"expressions"`` (default): one SX function, ``F P F' + Q`` written out;
        ``"kernel"``: for code generation only, the same sample as an MX function of three parts,
        the prior's mean and ``F`` (SX), ``F P F' + Q`` as the compact C of
        :func:`vibctl.native.kernels.covariance_kernel` and the rest (SX): the same operations in
        the same order, so its library computes what the SX function computes, bit for bit, with
        a fraction of the machine code.  CasADi's virtual machine cannot evaluate it.

    Returns
    -------
    casadi.Function
    """
    if covariance not in ("expressions", "kernel"):
        raise ParameterError(f"covariance={covariance!r}; valid: 'expressions', 'kernel'")
    L = layout
    nz, nu, np_, m, D = L.nz, L.nu, L.np_, L.ny, L.delay
    q = D + 1
    h_index = [int(i) for i in h_index]
    s = ca.SX.sym("s", L.size)
    y = ca.SX.sym("y", m)
    u_new = ca.SX.sym("u_new", nu)
    p_new = ca.SX.sym("p_new", np_)
    t_new = ca.SX.sym("t_new")
    applied = ca.SX.sym("applied", len(automation["iuT"]) if automation else 1)
    flags = ca.SX.sym("flags", L.n_flags)
    par = ca.SX.sym("params", L.n_params)
    sl, ps = L.slices, L.param_slices
    z = s[sl["z"]]
    P = _unpack_lower(s[sl["P"]], nz)
    U = ca.reshape(s[sl["U"]], nu, q)
    Pq = ca.reshape(s[sl["Pq"]], np_, q)
    Tq = s[sl["Tq"]]
    y_last, same, streak, y2 = s[sl["y_last"]], s[sl["same"]], s[sl["streak"]], s[sl["y2"]]
    new, predict, active = flags[0], flags[1], flags[2:]
    qd, r, bound, zref = par[ps["q"]], par[ps["r"]], par[ps["bound"]], par[ps["zref"]]
    if open_flags is not None and any(of is not None for of in open_flags):
        # a stand loaded with its front gap empty (the schedule of the readings' time): r_open
        r = open_variances(r, par[ps["r_open"]], open_flags, p_new, flags[0])
    g, g_reset, n_stale, rate = (par[ps[k]][0] for k in ("gate", "gate_reset", "stale_samples", "gate_ms_rate"))

    # 1. the new interval into the queue
    u_in, p_in = u_new, p_new
    if automation:
        i_sl = int(automation["i_sl"])
        p_in = ca.vertcat(*[ca.SX(0) if i == i_sl else p_new[i] for i in range(np_)])
        delta = applied - z[[int(i) for i in automation["ixI"]]] - automation["ff"](p_in)
        u_in = ca.SX(u_new)
        for j, i in enumerate(automation["iuT"]):
            u_in[int(i)] = u_new[int(i)] + delta[j]
    cols_u, cols_p, ts = [], [], []
    for k in range(q):
        last = k == D
        cols_u.append(ca.if_else(new, u_in if last else U[:, k + 1], U[:, k]))
        cols_p.append(ca.if_else(new, p_in if last else Pq[:, k + 1], Pq[:, k]))
        ts.append(ca.if_else(new, t_new if last else Tq[k + 1], Tq[k]))

    # 2. prior at the readings' time
    q_lower = [qd[i] if i == j else 0.0 for j in range(nz) for i in range(j, nz)]
    z_prior, F = step_sx(z, cols_u[0], cols_p[0], ts[0])
    F = ca.sparsify(F)  # structural zeros of the Jacobian cost nothing below
    if covariance == "kernel" and _kernel_computes_the_sx(F):  # the rest on symbols the kernel's C fills
        z_next, Pn = ca.SX.sym("z_prior", nz), ca.SX.sym("P_prior", nz * (nz + 1) // 2)
    else:
        covariance = "expressions"
        z_next, Pn = z_prior, _covariance_lower(F, P, q_lower)
    z1 = ca.if_else(predict, z_next, z)
    P1 = _unpack_lower(ca.if_else(predict, Pn, s[sl["P"]]), nz)

    # 3. which readings are used
    ok = ca.fabs(y) < ca.inf  # finite
    yc = ca.if_else(ok, y, 0)
    rejected = ca.SX(0)
    same_next, y_last_next = same, y_last
    if stale:
        same_next = ok * (y == y_last) * (same + 1)
        is_stale = same_next >= n_stale
        y_last_next = ca.if_else(ok, yc, y_last)
        rejected = rejected + ca.sum1(is_stale)
        ok = ok * (1 - is_stale)
    streak_next, y2_next = streak, y2
    if gate:
        any_ok = ca.sum1(ok) > 0
        bi = list(bias_index) if bias_index is not None else [-1] * m
        if all(b < 0 for b in bi):
            innov = yc - z1[h_index]
            scale = ca.fmax(ca.vertcat(*[P1[i, i] + r[k] for k, i in enumerate(h_index)]), y2)
        else:
            innov = yc - ca.vertcat(*[z1[i] if b < 0 else z1[i] + z1[b] for i, b in zip(h_index, bi)])
            scale = ca.fmax(ca.vertcat(*[P1[i, i] + r[k] if b < 0 else P1[i, i] + 2 * P1[i, b] + P1[b, b] + r[k]
                                         for k, (i, b) in enumerate(zip(h_index, bi))]), y2)
        e2 = innov * innov
        bad = ok * (1 - (e2 <= g * scale))
        lost = bad * (streak + 1 >= g_reset)  # rejected gate_reset times running: a real change
        bad = bad * (1 - lost)
        acc = ok * (1 - bad)
        streak_next = ca.if_else(any_ok, bad * (streak + 1), streak)
        y2_next = ca.if_else(any_ok, ca.if_else(acc, y2 + rate * (e2 - y2), y2), y2)
        rejected = rejected + ca.sum1(bad)
        ok = ok * (1 - bad)

    # 4. the update
    z2, P2, nis = _update(z1, P1, yc, ok, h_index, r, bias_index)

    # 5. within the physical bounds (a NaN fails every comparison)
    fine = ca.SX(1)
    for i in range(nz):
        fine = fine * (ca.fabs(z2[i] - zref[i]) <= bound[i]) * (P2[i, i] >= 0)

    # 6. forward prediction (mean only) through the active slots
    zf = z2
    for k in range(1, q):
        zk, _ = step_sx(zf, cols_u[k], cols_p[k], ts[k])
        zf = ca.if_else(active[k - 1], zk, zf)

    s_next = ca.vertcat(z2, _lower(P2), ca.vertcat(*cols_u), ca.vertcat(*cols_p), ca.vertcat(*ts),
                        y_last_next, same_next, streak_next, y2_next)
    info = ca.vertcat(fine, rejected, nis, ca.sum1(ok))
    ins = [s, y, u_new, p_new, t_new, applied, flags, par]
    names_in, names_out = ["s", "y", "u_new", "p_new", "t_new", "applied", "flags", "params"], ["s_next", "x_est", "info"]
    if covariance == "kernel":
        prior = ca.Function(name + "_prior", ins, [z_prior, F.nz[:]], {"cse": True})
        post = ca.Function(name + "_post", [*ins, z_next, Pn], [s_next, zf, info], {"cse": True})
        kernel = covariance_kernel(F.sparsity(), name + "_covariance")
        mx = [ca.MX.sym(nm, v.sparsity()) for nm, v in zip(names_in, ins)]
        zm, Fm = prior(*mx)
        Pm = kernel(Fm, mx[0][sl["P"]], mx[7][ps["q"]])
        return ca.Function(name, mx, post(*mx, zm, Pm), names_in, names_out)
    f = ca.Function(name, ins, [s_next, zf, info])
    # common subexpressions merged (the same operations, fewer of them: results unchanged)
    return ca.Function(name, ins, f.call(ins), names_in, names_out, {"cse": True})
