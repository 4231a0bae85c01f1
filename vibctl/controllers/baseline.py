"""The two baselines: ``none`` (open loop, the published simulation) and ``pi`` (the stands' speed PI loops)."""
from __future__ import annotations

import numpy as np

from vibctl.loop.contracts import Context, Observation

__all__ = ["NoControl", "SpeedPI", "ZeroTrimProgram"]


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

    def compiled_sample(self, ctx: Context, estimate: bool = False) -> "ZeroTrimProgram":
        """The sample as CasADi (the compiled closed loop): no state, no trim."""
        return ZeroTrimProgram(ctx.model)


class ZeroTrimProgram:
    """The sample of ``none`` and ``pi`` as a CasADi function: ``(s, x, d, p, skip) -> (s, 0, 0, 0)``
    (no state, no trim, no decision); the program interface of :mod:`vibctl.loop.compiled`.  ``bitwise``:
    the compiled sample is the Python one bit for bit (no sums to round)."""

    bitwise = True

    def __init__(self, model):
        import casadi as ca  # deferred: the baselines' own path does not need CasADi

        s, x, d, p, skip = (ca.SX.sym(n, k) for n, k in (("s", 0), ("x", model.nx), ("d", len(model.stands)),
                                                          ("p", model.np_), ("skip", 1)))
        self.function = ca.Function("zero_trim_sample", [s, x, d, p, skip],
                                    [s, ca.SX.zeros(model.nu), ca.SX(0), ca.SX(0)],
                                    ["s", "x", "d", "p", "skip"], ["s_next", "u", "event", "saturated"])
        self.key = f"zero_trim {model.nx} {model.nu} {len(model.stands)} {model.np_}"

    def state(self) -> np.ndarray:
        return np.zeros(0)

    def decide(self, s, x, p) -> "ZeroTrimProgram":  # pragma: no cover - never asked: no event
        return self

    def finish(self, s, saturated_samples: int) -> None:
        """Nothing to write back."""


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
