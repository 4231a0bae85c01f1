"""Linearization at a trim point (exact CasADi Jacobians) and modal analysis.

>>> from vibctl.plant.presets import load_preset
>>> from vibctl.plant.model import build_model
>>> from vibctl.plant.trim import trim
>>> m = build_model(load_preset("csp-f3")); tr = trim(m)
>>> lin = linearize(m, tr)
>>> f3 = torsional_mode(lin, "F3")
>>> print(f"{f3.freq_hz:.1f} Hz, zeta {f3.zeta:.3f}")
17.3 Hz, zeta 0.079
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg

from vibctl.plant.model import MillModel
from vibctl.plant.params import ParameterError
from vibctl.plant.trim import Trim

__all__ = ["Linearization", "Mode", "linearize", "modes", "torsional_mode", "discretize", "to_statespace",
           "signal_label", "disturbance_names", "signal_name", "select_indices"]


@dataclass(frozen=True)
class Linearization:
    """Continuous-time model ``dx = A dx + B du + Bw w``, ``dy = C dx + D du + Dw w`` about a trim.

    ``w`` are the disturbance inputs ``disturbance_names``: per stand
    ``S.load_torque_dist`` (N m, an extra load torque braking the roll) and
    ``S.rolling_force_dist`` (N, an additive change of the rolling force; it acts
    only on a stand with strip).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    trim: Trim
    stands: tuple[str, ...]
    gaps: tuple[str, ...]
    Bw: np.ndarray | None = None
    Dw: np.ndarray | None = None
    disturbance_names: tuple[str, ...] = ()


def disturbance_names(model: MillModel) -> tuple[str, ...]:
    """Names of the disturbance inputs of :func:`linearize`: ``S.load_torque_dist``, ``S.rolling_force_dist``."""
    return tuple(f"{s}.{k}" for s in model.stands for k in ("load_torque_dist", "rolling_force_dist"))


@dataclass(frozen=True)
class Mode:
    """One oscillatory mode (eigenvalue pair with positive imaginary part)."""

    eigenvalue: complex
    freq_hz: float  # undamped natural frequency |lambda| / 2 pi
    zeta: float  # -Re(lambda) / |lambda|
    stand: str  # stand whose states dominate the mode ("" if none)
    participation: dict  # group (stand or gap name) -> summed participation
    twist_participation: dict  # stand -> participation of its twist state
    right: np.ndarray
    left: np.ndarray


def linearize(model: MillModel, tr: Trim, t: float = 0.0) -> Linearization:
    """Exact Jacobians of ``f`` and of the outputs ``y`` at ``tr`` (excitation off)."""
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    f = model.f(x, u, tr.p, t)
    y = model.y(x, u, tr.p, t)
    J = ca.Function("J", [x, u], [ca.jacobian(f, x), ca.jacobian(f, u), ca.jacobian(y, x), ca.jacobian(y, u)])
    A, B, C, D = (np.asarray(M, dtype=float) for M in J(tr.x, tr.u))
    Bw, Dw = _disturbance_columns(model, tr, t)
    return Linearization(A, B, C, D, model.state_names, model.input_names, model.output_names, tr,
                         model.stands, model.gaps, Bw, Dw, disturbance_names(model))


def _disturbance_columns(model: MillModel, tr: Trim, t: float):
    """``Bw``, ``Dw`` of the load-torque and rolling-force disturbances (exact, from the model).

    An extra load torque ``d`` enters the roll equation as ``J_L dw_L/dt = ... - d``;
    a rolling-force change ``dF`` is the Jacobian with respect to the stand's
    ``force_factor`` schedule (the force is ``force_factor * P_base``) divided by
    ``P_base`` at the trim.
    """
    ns = len(model.stands)
    ny = len(model.output_names)
    Bw, Dw = np.zeros((model.nx, 2 * ns)), np.zeros((ny, 2 * ns))
    pp = ca.SX.sym("p", model.np_)
    ff_rows = [model.schedule_index(f"{s}.force_factor") for s in model.stands]
    Jp = ca.Function("Jp", [pp], [ca.jacobian(model.f(tr.x, tr.u, pp, t), pp)[:, ff_rows],
                                  ca.jacobian(model.y(tr.x, tr.u, pp, t), pp)[:, ff_rows]])
    Fp, Yp = (np.asarray(M, dtype=float) for M in Jp(tr.p))
    for i, s in enumerate(model.stands):
        J_L = model.mill.stand(s).J_L
        Bw[model.index(f"{s}.omega_L"), 2 * i] = -1.0 / J_L
        lam = tr.p[model.schedule_index(f"{s}.load")]
        ff = tr.p[ff_rows[i]]
        force = tr.output(f"{s}.rolling_force")
        if lam > 0 and ff > 0 and force > 0:
            P_base = force / (lam * ff)
            Bw[:, 2 * i + 1] = Fp[:, i] / P_base
            Dw[:, 2 * i + 1] = Yp[:, i] / P_base
    return Bw, Dw


def _group(name: str) -> str:
    return name.split(".")[0]


def modes(A: np.ndarray, state_names, f_min_hz: float = 0.0, f_max_hz: float = np.inf,
          stands=None) -> list[Mode]:
    """Oscillatory modes of ``A`` with participation factors |v_ik w_ik| (w^H v = 1)."""
    lam, W, V = scipy.linalg.eig(A, left=True, right=True)
    groups = sorted({_group(n) for n in state_names})
    stands = tuple(stands) if stands is not None else tuple(g for g in groups if "-" not in g)
    out = []
    for k in range(len(lam)):
        lk = lam[k]
        if lk.imag <= 1e-9:
            continue
        wn = abs(lk)
        f = wn / (2 * np.pi)
        if not f_min_hz <= f <= f_max_hz:
            continue
        v = V[:, k]
        w = W[:, k] / np.conj(np.vdot(W[:, k], v))  # normalise so that w^H v = 1
        part = np.abs(np.conj(w) * v)
        part = part / part.sum()
        pg = {g: 0.0 for g in groups}
        for n, pi in zip(state_names, part):
            pg[_group(n)] += pi
        tp = {s: float(part[list(state_names).index(f"{s}.twist")]) for s in stands if f"{s}.twist" in state_names}
        dom = max(stands, key=lambda s: pg.get(s, 0.0)) if stands else ""
        out.append(Mode(complex(lk), f, float(-lk.real / wn), dom, pg, tp, v, w))
    return sorted(out, key=lambda m: m.freq_hz)


def torsional_mode(lin: Linearization, stand: str, A: np.ndarray | None = None,
                   band_hz=(5.0, 60.0)) -> Mode:
    """The 5-60 Hz mode with the largest participation of ``stand``'s twist.

    ``A`` defaults to the open-loop matrix; pass a closed-loop one to analyse a design.
    """
    ms = modes(lin.A if A is None else A, lin.state_names, *band_hz, stands=lin.stands)
    if not ms:
        raise ValueError(f"no oscillatory mode in {band_hz} Hz")
    return max(ms, key=lambda m: m.twist_participation.get(stand, 0.0))


def discretize(lin: Linearization, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization ``(Ad, Bd)`` at sample time ``dt`` (s)."""
    n, m = lin.B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = lin.A
    M[:n, n:] = lin.B
    E = scipy.linalg.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def select_indices(names, wanted, what):
    """Indices into ``names`` of the signals ``wanted`` (a name, names with ``.`` or ``:``, or
    ``None`` for all); ParameterError naming the ``what`` for an unknown one."""
    if wanted is None:
        return list(range(len(names)))
    if isinstance(wanted, str):
        wanted = [wanted]
    idx = []
    for w in wanted:
        key = w.replace(":", ".")
        if key not in names:
            raise ParameterError(f"unknown {what} {w!r}; valid: {', '.join(names)}")
        idx.append(list(names).index(key))
    return idx


def to_statespace(lin: Linearization, dt: float | None = None, outputs=None, inputs=None,
                  disturbances: bool = False, name: str | None = None):
    """Export to ``control.StateSpace`` with named states, inputs and outputs.

    Parameters
    ----------
    lin : from :func:`linearize`.
    dt : ``None`` for the continuous model, a sample time (s) for the ZOH discrete one.
    outputs, inputs : vibctl names to keep (default all), e.g. ``["F3.shaft_torque"]``;
        the inputs are the plant's trims followed, with ``disturbances=True``, by the
        disturbance inputs (``F3.load_torque_dist``, ``F3.rolling_force_dist``).
    disturbances : include the disturbance inputs.
    name : system name (default ``"plant"``).

    Returns
    -------
    control.StateSpace
        States carry the vibctl names (``F3.omega_M``). Input and output labels are
        the vibctl names with ``:`` for the ``.`` (:func:`signal_label`):
        python-control refuses ``.`` in an input or output name, where it separates
        system and signal in ``interconnect`` (``"plant.F3:shaft_torque"``).

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.plant.trim import trim
    >>> m = build_model(load_preset("csp-f3"))
    >>> sys = to_statespace(linearize(m, trim(m)), inputs=["F3.load_torque_dist"], outputs=["F3.shaft_torque"],
    ...                     disturbances=True)
    >>> sys.input_labels, sys.output_labels
    (['F3:load_torque_dist'], ['F3:shaft_torque'])
    """
    import control  # deferred: python-control takes ~2 s to import

    B, D, in_names = lin.B, lin.D, list(lin.input_names)
    if disturbances or (inputs is not None and any(str(i).replace(":", ".") in lin.disturbance_names
                                                   for i in ([inputs] if isinstance(inputs, str) else inputs))):
        B, D = np.hstack([B, lin.Bw]), np.hstack([D, lin.Dw])
        in_names += list(lin.disturbance_names)
    io = select_indices(lin.output_names, outputs, "output")
    ii = select_indices(in_names, inputs, "input")
    names = dict(states=list(lin.state_names), inputs=[signal_label(in_names[i]) for i in ii],
                 outputs=[signal_label(lin.output_names[i]) for i in io],
                 name=name or "plant")
    C, D = lin.C[io], D[np.ix_(io, ii)]
    if dt is None:
        return control.ss(lin.A, B[:, ii], C, D, **names)
    M = np.zeros((lin.A.shape[0] + len(ii),) * 2)
    M[:lin.A.shape[0], :lin.A.shape[0]] = lin.A
    M[:lin.A.shape[0], lin.A.shape[0]:] = B[:, ii]
    E = scipy.linalg.expm(M * dt)
    n = lin.A.shape[0]
    return control.ss(E[:n, :n], E[:n, n:], C, D, dt, **names)


def signal_label(name: str) -> str:
    """python-control input/output label of a vibctl name: ``F3.shaft_torque`` -> ``F3:shaft_torque``.

    python-control refuses ``.`` in input and output names (in ``interconnect`` it
    separates a system's name from its signal's); state names keep the ``.``.
    """
    return name.replace(".", ":")


def signal_name(label: str) -> str:
    """vibctl name of a python-control label: ``F3:shaft_torque`` -> ``F3.shaft_torque``."""
    return label.replace(":", ".")
