"""Which of a loop's modes is which: each stand's torsional mode, and the mode of each drive-train
option of the plant.

:func:`torsional_marks` picks per stand the 5-60 Hz mode with the largest participation of its
twist; :func:`drive_train_modes` pairs each drive-train option (:data:`DRIVE_TRAIN_MODE_STATES`:
a three-inertia train's second shaft mode, a second-order torque loop's pair) with the loop's mode
and the plant's own that carry its states.  The modes are :class:`vibctl.plant.linearize.Mode`
lists (:func:`vibctl.plant.linearize.modes`); the marks go into the linearization document
(:mod:`~vibctl.analysis.linearization_document`) and the per-plant damping grid.
"""
from __future__ import annotations

import numpy as np

from vibctl.plant.linearize import Mode

__all__ = ["torsional_marks", "drive_train_modes", "DRIVE_TRAIN_MODE_STATES"]


def torsional_marks(ms, stands) -> dict:
    """Per stand, the 5-60 Hz mode with the largest participation of its twist (index -> stand)."""
    marks = {}
    for s in stands:
        cand = [i for i, m in enumerate(ms) if 5.0 <= m.freq_hz <= 60.0 and m.twist_participation.get(s, 0.0) > 0]
        if cand:
            marks[max(cand, key=lambda i: ms[i].twist_participation[s])] = s
    return marks


#: the states of a drive-train option by the mode they carry: ``shaft`` (the second shaft mode of a
#: three-inertia train) and ``torque_loop`` (a second-order torque loop's own pair)
DRIVE_TRAIN_MODE_STATES = {"shaft": ("motor_twist", "omega_S"), "torque_loop": ("motor_torque_rate",)}


def _state_share(m: Mode, names, wanted) -> float:
    """The participation |w_i v_i| (normalised to sum 1) of the states ``wanted`` in mode ``m``."""
    part = np.abs(np.conj(m.left) * m.right)
    part = part / part.sum()
    return float(sum(part[i] for i, n in enumerate(names) if n in wanted))


def drive_train_modes(ms, names, open_ms, open_names, stands) -> list[dict]:
    """Per stand and drive-train option of the plant, the loop's mode that carries it.

    ``ms`` are the loop's modes on the state ``names``, ``open_ms`` the plant's own (open-loop: its
    basic automation only) on ``open_names``. A mode carries a stand's option when its states
    (:data:`DRIVE_TRAIN_MODE_STATES`) take the largest participation among the oscillatory modes;
    an option whose pair is real in the plant (an overdamped torque loop) or in the loop is left out.

    Returns
    -------
    list of dict
        ``{"stand", "kind", "freq_hz", "zeta", "participation", "open_loop_freq_hz", "open_loop_zeta"}``.
    """
    out = []
    for s in stands:
        for kind, states in DRIVE_TRAIN_MODE_STATES.items():
            wanted = {f"{s}.{n}" for n in states}
            if not wanted & set(open_names):
                continue
            shares = [_state_share(m, names, wanted) for m in ms]
            o_shares = [_state_share(m, open_names, wanted) for m in open_ms]
            if not shares or not o_shares or max(shares) < 0.05 or max(o_shares) < 0.05:
                continue  # not oscillatory (a real pair) in the loop or in the plant
            m, mo = ms[int(np.argmax(shares))], open_ms[int(np.argmax(o_shares))]
            out.append({"stand": s, "kind": kind, "freq_hz": m.freq_hz, "zeta": m.zeta,
                        "participation": max(shares), "open_loop_freq_hz": mo.freq_hz, "open_loop_zeta": mo.zeta})
    return out
