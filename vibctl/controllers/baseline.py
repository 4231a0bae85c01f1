"""The two baselines: ``none`` (open loop, the published simulation) and ``pi`` (the stands' speed PI loops)."""
from __future__ import annotations

import numpy as np

from vibctl.loop.contracts import Context, Observation

__all__ = ["NoControl", "SpeedPI"]


class _ZeroTrim:
    """Applies no trim: the plant runs on its basic automation alone."""

    zero_input = True  # lets the simulator integrate whole blocks in compiled code
    measurement_only = True  # reads no state: runs without an estimator under field conditions

    def reset(self, ctx: Context) -> None:
        self._u = np.zeros(ctx.model.nu)

    def __call__(self, obs: Observation) -> np.ndarray:
        return self._u

    def stats(self) -> dict:
        return {"failures": 0, "fallbacks": 0}


class NoControl(_ZeroTrim):
    """``none``: open-loop constant motor torque (the published simulation).

    The speed loops are opened and the torque reference stays at its trim value,
    so the drive only feels the motor-torque ripple and the roll-gap excitation.
    """

    name = "none"
    speed_loop = False


class SpeedPI(_ZeroTrim):
    """``pi``: the industrial baseline, the stands' PI speed loops (and looper automation) alone."""

    name = "pi"
    speed_loop = True
