"""A neighbour's drive while a strip end passes its roll gap: released, and braked through a tail-out.

A tension design that damps the pivot through its neighbours' motor-torque trims
(``neighbour_torque``) moves the pivot's tensions through the neighbours' rolls.  While a strip
end passes a neighbour's roll gap (its load in the schedule between 0 and 1: under field
conditions the detected schedule, :mod:`vibctl.loop.events`) that path is going or not yet
there, and the design's model (the stand loaded, or empty) mispredicts the roll: the trim is
**released** (held at zero).

Through a **tail-out** the stand loses its load faster than the basic automation's load-torque
feedforward, which follows the detected ramp, takes the drive's torque away: the detection comes
5-20 ms after the tail reaches the roll gap and the twisted spindle keeps driving the light roll,
whose speed about doubles within 25 ms on ``csp-f2-f4`` (F2, ``tail-out``), so the span behind
it loses its tension before the tail has left (docs/tension-channel.md, "Tension through the
tail-out").  The **tail brake** takes the surplus out: from the sample the tail is detected in
the roll gap until the detected load has fallen to ``until``, the stand's torque trim is
``-gain * T_ff``, ``T_ff`` the stand's set-up load-torque feedforward at the design's trim
(:func:`vibctl.loop.automation.load_feedforward`, N m at the motor).

Examples
--------
>>> TailBrake().gain, TailBrake().until
(0.0, 0.5)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vibctl.loop.automation import load_feedforward
from vibctl.plant.params import ParameterError

__all__ = ["TailBrake", "NeighbourEnds"]


@dataclass(frozen=True)
class TailBrake:
    """The tail brake of a tension design's neighbour torque trims (see the module docstring).

    Parameters
    ----------
    gain : float
        Brake over the stand's set-up load torque, in [0, 2]; 0: no brake (the trim is still
        released while a strip end passes).
    until : float
        The brake ends when the detected load has fallen to this fraction, in [0, 1).
    """

    gain: float = 0.0
    until: float = 0.5

    def __post_init__(self):
        # named as the designs' settings (tail_brake, tail_until) take them
        for nm, v, lo, hi, closed in (("tail_brake", self.gain, 0.0, 2.0, True),
                                      ("tail_until", self.until, 0.0, 1.0, False)):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and lo <= v and (
                v <= hi if closed else v < hi)
            if not ok:
                raise ParameterError(f"{nm}={v!r} out of range; valid [{lo:g}, {hi:g}{']' if closed else ')'}")
        object.__setattr__(self, "gain", float(self.gain))
        object.__setattr__(self, "until", float(self.until))


class NeighbourEnds:
    """Per run: which neighbour torque trims are released and the tail brake on them.

    Parameters
    ----------
    model : the design model (:class:`~vibctl.plant.model.MillModel`).
    trim : the design's trim (``x``, ``p``): the set-up load torque is taken there.
    inputs : names of the design's torque-trim inputs (``S.torque_trim``) this applies to.
    brake : :class:`TailBrake`.
    """

    def __init__(self, model, trim, inputs, brake: TailBrake):
        self.inputs = tuple(inputs)
        stands = [n.rsplit(".", 1)[0] for n in self.inputs]
        self.load_index = np.array([model.schedule_index(f"{s}.load") for s in stands], dtype=int)
        ff = load_feedforward(model, np.asarray(trim.p, float), np.asarray(trim.x, float))
        order = list(model.stands)
        self.brake_Nm = np.array([-brake.gain * abs(float(ff[order.index(s)])) for s in stands])
        self.until = brake.until
        lam = np.asarray(trim.p, float)[self.load_index]
        self._loaded = lam >= 1.0  # fully loaded at the last sample
        self._tail = np.zeros(len(stands), dtype=bool)  # a tail in the roll gap, detected

    def update(self, p) -> tuple[np.ndarray, np.ndarray]:
        """For the schedule ``p`` of this sample: ``(released, brake_Nm)`` per input (bool, N m).

        ``released``: the stand's load is below 1 (a strip end in its roll gap, or no strip);
        ``brake_Nm``: the tail brake's torque trim (0 where none acts).
        """
        lam = np.asarray(p, float)[self.load_index]
        full = lam >= 1.0
        self._tail = (self._tail | (self._loaded & ~full)) & ~full & (lam > 0.0)
        self._loaded = full
        on = self._tail & (lam > self.until)
        taper = np.clip((lam - self.until) / (1.0 - self.until), 0.0, 1.0)
        return ~full, np.where(on, self.brake_Nm * taper, 0.0)
