"""The per-sample budget of the NMPC: floating-point operations of its compiled functions.

:func:`operation_count` counts the arithmetic operations of a CasADi function from its
algorithm (SX: one per elementary operation; MX: the called functions' counts, elementwise
operations by their nonzeros, a product by its multiply-adds; a conditional call by its costlier
branch, or its cheaper one with ``branch="min"``); loads, stores, constants and copies are not
counted.  :class:`SampleBudget` turns a design's counts into the bound of one sample: the
budget ``deadline * dt * flop_rate`` operations (:class:`~.settings.RuntimeSettings`), the
interior-point iterations that fit in it after the rest of a sample's worst case, and the test
before each active-set correction.  The controller (:mod:`.controllers`) and its C export
(:mod:`vibctl.export.nmpc`) take the same decisions from the same integers, so a sample's
command does not depend on the machine's load.

>>> import casadi as ca
>>> x = ca.SX.sym("x", 3)
>>> operation_count(ca.Function("f", [x], [ca.sin(x) * 2 + x[0]]))
9
"""
from __future__ import annotations

import dataclasses
import math

import casadi as ca

from vibctl.native.kernels import kernel_operations

__all__ = ["operation_count", "SampleBudget", "sample_budget"]

# MX operations that move or view data (no arithmetic)
_MOVES = {getattr(ca, n) for n in ("OP_INPUT", "OP_OUTPUT", "OP_CONST", "OP_PARAMETER", "OP_GETNONZEROS",
                                    "OP_GETNONZEROS_PARAM", "OP_SETNONZEROS", "OP_SETNONZEROS_PARAM",
                                    "OP_ADDNONZEROS", "OP_ADDNONZEROS_PARAM", "OP_SUBREF", "OP_SUBASSIGN",
                                    "OP_RESHAPE", "OP_PROJECT", "OP_HORZCAT", "OP_VERTCAT", "OP_DIAGCAT",
                                    "OP_HORZSPLIT", "OP_VERTSPLIT", "OP_DIAGSPLIT", "OP_TRANSPOSE", "OP_ASSIGN",
                                    "OP_REPMAT", "OP_MONITOR", "OP_SPARSITY_CAST", "OP_LIFT") if hasattr(ca, n)}
_SX_MOVES = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_PARAMETER, ca.OP_ASSIGN}


def operation_count(f: ca.Function, branch: str = "max") -> int:
    """Arithmetic operations of one evaluation of ``f`` (see the module docstring).

    Parameters
    ----------
    f : an SX or MX function, or a map or conditional of them.
    branch : ``"max"`` (default: a conditional call costs its costlier branch, the worst case)
        or ``"min"`` (its cheaper one).

    Raises
    ------
    TypeError
        For a function whose operations are not CasADi expressions (a QP plugin, an external).
    """
    if branch not in ("max", "min"):
        raise ValueError(f"branch={branch!r}; valid: max, min")
    return _count(f, branch, {})


def _count(f, branch, memo) -> int:
    key = hash(f)  # the underlying object: the same for every call node of one function
    if key in memo:
        return memo[key]
    cls = f.class_name()
    if cls == "SXFunction":
        n = sum(1 for k in range(f.n_instructions()) if f.instruction_id(k) not in _SX_MOVES)
    elif cls == "MXFunction":
        n = 0
        for k in range(f.n_instructions()):
            op = f.instruction_id(k)
            if op in _MOVES:
                continue
            m = f.instruction_MX(k)
            if op == ca.OP_CALL:
                n += _count(m.which_function(), branch, memo)
            elif op == ca.OP_MTIMES:
                a, b = m.dep(1), m.dep(2)  # z + x y: x's nonzeros times y's columns, a multiply-add each
                n += 2 * a.nnz() * b.size2()
            else:
                n += m.nnz()
    elif cls == "Switch":
        info = f.info()
        cases = list(info["f"]) + [info["f_def"]]
        counts = [_count(g, branch, memo) for g in cases if not g.is_null()]
        n = max(counts) if branch == "max" else min(counts)
    elif cls in ("Map", "OmpMap", "ThreadMap"):
        info = f.info()
        n = int(info["n"]) * _count(info["f"], branch, memo)
    elif cls == "JitFunction" and kernel_operations(f) is not None:  # compact C of vibctl.native.kernels
        n = kernel_operations(f)
    else:
        raise TypeError(f"operation_count: {f.name()} is a {cls}, not CasADi expressions")
    memo[key] = n
    return n


@dataclasses.dataclass(frozen=True)
class SampleBudget:
    """The operation budget of one sample and the operation counts it is spent on.

    Parameters
    ----------
    limit : operations per sample, ``deadline * dt * flop_rate`` (None: no operation budget).
    predict, prep, fast, ric : operations of the delay prediction, the preparation (linearization,
        QP data, Riccati factorization of the guess), one fast feedback and one Riccati sweep of an
        active-set correction.
    qp_base, qp_iter : the interior point's operations outside its iterations and per iteration
        (0 without an interior point behind the fast path).
    qp_iter_max : the design's iteration limit of the interior point.
    max_corrections : the design's active-set corrections per sample at most.
    """

    limit: float | None
    predict: int
    prep: int
    fast: int
    ric: int
    qp_base: int = 0
    qp_iter: int = 0
    qp_iter_max: int = 0
    max_corrections: int = 0

    @property
    def fixed(self) -> int:
        """A sample's operations without the QP solver, at most: the prediction, two preparations
        (again at a schedule change, and the next sample's), the fast feedback and every correction."""
        return (self.predict + 2 * self.prep + self.fast
                + self.max_corrections * (self.ric + self.fast))

    @property
    def qp_iterations(self) -> int:
        """The interior-point iterations that fit in the budget after :attr:`fixed`, at most
        ``qp_iter_max`` (0: the QP never fits; ``qp_iter_max`` without a budget)."""
        if self.limit is None or not self.qp_iter:
            return self.qp_iter_max
        room = self.limit - self.fixed - self.qp_base
        return max(0, min(self.qp_iter_max, int(math.floor(room / self.qp_iter)))) if room > 0 else 0

    @property
    def qp_reserve(self) -> int:
        """Operations kept for the QP solver when a correction is tested (0 where none fits): with
        room for the interior point after :attr:`fixed` no correction is ever stopped; without, the
        corrections stop where the next one would exceed the budget."""
        k = self.qp_iterations
        return self.qp_base + k * self.qp_iter if k else 0

    def as_dict(self) -> dict:
        """The counts and the derived bounds (the export's ``check.json`` / ``export.json``)."""
        out = {k: getattr(self, k) for k in ("predict", "prep", "fast", "ric", "qp_base", "qp_iter", "qp_iter_max",
                                             "max_corrections")}
        out.update({"limit": self.limit, "fixed": self.fixed, "qp_iterations": self.qp_iterations,
                    "qp_reserve": self.qp_reserve})
        return out


def sample_budget(ocp, predictor, qp_function, qp_iter_max: int, limit: float | None,
                  max_corrections: int = 0) -> SampleBudget:
    """The :class:`SampleBudget` of a transcription ``ocp`` (:class:`~.ocp.ShootingOCP`), its delay
    ``predictor`` (a CasADi function) and interior point ``qp_function`` (None: none behind the
    fast path); the counts are cached on ``ocp`` per function."""
    cache = ocp.__dict__.setdefault("_operation_counts", {})

    def count(f, branch="max"):
        key = (f.name(), hash(f), branch)
        if key not in cache:
            cache[key] = operation_count(f, branch)
        return cache[key]

    qp_base = qp_iter = 0
    if qp_function is not None and qp_iter_max > 0:
        hi, lo = count(qp_function), count(qp_function, "min")  # every iteration taken / skipped
        qp_iter = (hi - lo) // int(qp_iter_max)
        qp_base = lo
    return SampleBudget(limit=None if limit is None else float(limit), predict=count(predictor),
                        prep=count(ocp.prep), fast=count(ocp.fast_feedback), ric=count(ocp.riccati),
                        qp_base=int(qp_base), qp_iter=int(qp_iter), qp_iter_max=int(qp_iter_max),
                        max_corrections=int(max_corrections))
