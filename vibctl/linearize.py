"""Linearization at a trim point (exact CasADi Jacobians) and modal analysis.

>>> from vibctl.presets import load_preset
>>> from vibctl.model import build_model
>>> from vibctl.trim import trim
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

from .model import MillModel
from .trim import Trim

__all__ = ["Linearization", "Mode", "linearize", "modes", "torsional_mode", "discretize", "to_statespace",
           "signal_label"]


@dataclass(frozen=True)
class Linearization:
    """Continuous-time model ``dx = A dx + B du``, ``dy = C dx + D du`` about a trim."""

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
    return Linearization(A, B, C, D, model.state_names, model.input_names, model.output_names, tr,
                         model.stands, model.gaps)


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


def to_statespace(lin: Linearization, dt: float | None = None, outputs=None):
    """Export to ``control.StateSpace`` with named states, inputs and outputs.

    ``dt=None`` gives the continuous model, a number the ZOH discrete one.
    ``outputs`` selects output names (default all).  Signal labels use ``:`` for the
    dot of vibctl names (:func:`signal_label`), e.g. ``F3:shaft_torque``.
    """
    import control

    idx = list(range(len(lin.output_names))) if outputs is None else [lin.output_names.index(o) for o in outputs]
    C, D = lin.C[idx], lin.D[idx]
    names = dict(states=[signal_label(n) for n in lin.state_names], inputs=[signal_label(n) for n in lin.input_names],
                 outputs=[signal_label(lin.output_names[i]) for i in idx])
    if dt is None:
        return control.ss(lin.A, lin.B, C, D, **names)
    Ad, Bd = discretize(lin, dt)
    return control.ss(Ad, Bd, C, D, dt, **names)


def signal_label(name: str) -> str:
    """python-control signal label of a vibctl name: ``F3.shaft_torque`` -> ``F3:shaft_torque``.

    (python-control reserves ``.`` in signal names.)
    """
    return name.replace(".", ":")
