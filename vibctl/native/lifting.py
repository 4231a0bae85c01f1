"""A CasADi function with its numbers as an input: one compiled library for every plant of a structure.

An SX function (the plant's sample step, its outputs) is a sequence of operations on its
inputs and on numbers: the numbers are what the plant's parameters, its trim and its rolling
model give (stiffnesses, inertias, set-point speeds and slips, the passes' force factors, the
load feedforward, ...), folded as CasADi folded them when the equations were built.  Two plants
of the same mill structure (stands, gaps, loopers, the options that select a branch of the
equations: backlash on or off, ``paper_mode``, ``strain_rate``, pinned force or gains) differ only
in these numbers.

:func:`lift` reads the numbers of ``f(a_0, ..., a_{n-1})`` into a vector ``c`` (one entry per use of a
number) and a *signature* of everything else (the operations and their wiring, hashed);
:func:`lifted_function`
gives, once per signature and process, ``g(a_0, ..., a_{n-1}, c)``: the same operations in the
same order with the numbers read from ``c``, so ``g(..., c)`` equals ``f(...)`` bit for bit, and
its generated C is the same for every plant of the structure (one native library:
:func:`vibctl.native.build.native_library` keys libraries by their source).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["Lifted", "lift", "lifted_function", "LiftError"]


class LiftError(RuntimeError):
    """The rebuilt function does not compute what the original computes (a CasADi operation that
    cannot take its number as a symbol): the caller keeps the original function."""


@dataclass(frozen=True)
class Lifted:
    """The numbers of an SX function and the signature of the rest (see :func:`lift`).

    Attributes
    ----------
    signature : str
        Hash of the operations, their wiring, the inputs' and outputs' sparsity and the name;
        equal for two functions that differ only in their numbers.
    constants : numpy.ndarray
        The numbers, in the order the function's algorithm loads them.
    function : casadi.Function
        The original function (what :func:`lifted_function` rebuilds).
    """

    signature: str
    constants: np.ndarray
    function: ca.Function


def _program(f: ca.Function):
    """``f``'s algorithm in a form that does not depend on how CasADi shared its numbers.

    Yields ``(op, operands, out)`` per operation (constants and input reads folded into the operands):
    an operand is ``("o", j)`` (the result of operation ``j``), ``("i", i, nz)`` (input ``i``, nonzero
    ``nz``) or ``("c", value)`` (a number, one per use: CasADi shares a node between equal
    integer-valued numbers, so one plant's graph may load a number once that another's loads twice);
    ``out`` is ``(j, nz)`` for an output, else None.
    """
    src: dict = {}
    n_ops = 0
    op_const, op_input, op_output = ca.OP_CONST, ca.OP_INPUT, ca.OP_OUTPUT
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        o = f.instruction_output(k)
        if op == op_const:
            src[o[0]] = ("c", f.instruction_constant(k))
        elif op == op_input:
            src[o[0]] = ("i", *f.instruction_input(k))
        elif op == op_output:
            yield op, (src[f.instruction_input(k)[0]],), tuple(o)
        else:
            yield op, tuple(src[w] for w in f.instruction_input(k)), None
            src[o[0]] = ("o", n_ops)
            n_ops += 1


def lift(f: ca.Function) -> Lifted:
    """The numbers of the SX function ``f`` and the signature of its operations.

    Parameters
    ----------
    f : an SX ``casadi.Function`` (its algorithm is a list of scalar instructions).

    Returns
    -------
    Lifted
        ``constants``: one entry per use of a number, in the order of the operations.

    Examples
    --------
    >>> import casadi as ca
    >>> x = ca.SX.sym("x")
    >>> a, b = lift(ca.Function("g", [x], [3.5 * x + 1])), lift(ca.Function("g", [x], [2.5 * x + 7]))
    >>> a.signature == b.signature, b.constants.tolist()
    (True, [2.5, 7.0])
    """
    if not f.is_a("SXFunction"):
        raise TypeError(f"lift needs an SX function, got {f.class_name()} {f.name()}")
    h = hashlib.sha1(f"{f.name()} {ca.__version__}".encode())
    for i in range(f.n_in()):
        h.update(f"in {f.sparsity_in(i).serialize()};".encode())
    for j in range(f.n_out()):
        h.update(f"out {f.sparsity_out(j).serialize()};".encode())
    consts = []
    for op, operands, out in _program(f):
        for a in operands:
            if a[0] == "c":
                consts.append(a[1])
        h.update(repr((op, tuple(a if a[0] != "c" else "c" for a in operands), out)).encode())
    return Lifted(signature=h.hexdigest()[:20], constants=np.array(consts, dtype=float), function=f)


_LIFTED: dict = {}  # per process: signature -> g(a_0, ..., a_{n-1}, c)


def lifted_function(lf: Lifted) -> ca.Function:
    """``g(a_0, ..., a_{n-1}, c)``: ``lf.function``'s operations with its numbers read from ``c``.

    Built once per signature and process from the original's instructions and checked on one
    set of inputs: ``g(..., lf.constants)`` must equal the original bit for bit (NaN where it is NaN),
    else :class:`LiftError`.  The name is the original's with ``_lifted``; the last input is ``c``.
    """
    g = _LIFTED.get(lf.signature)
    if g is not None:
        return g
    f = lf.function
    ins = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    c = ca.SX.sym("c", lf.constants.size)
    outs = [[None] * f.nnz_out(j) for j in range(f.n_out())]
    res_ops: list = []
    n_c = 0

    def operand(a):
        nonlocal n_c
        if a[0] == "o":
            return res_ops[a[1]]
        if a[0] == "i":
            return ins[a[1]].nz[a[2]]
        n_c += 1
        return c[n_c - 1]

    for op, operands, out in _program(f):
        args = [operand(a) for a in operands]
        if out is not None:
            outs[out[0]][out[1]] = args[0]
        else:
            res_ops.append(ca.SX.unary(op, args[0]) if len(args) == 1 else ca.SX.binary(op, args[0], args[1]))
    res = [ca.SX(f.sparsity_out(jj), ca.vertcat(*v)) if v else ca.SX(f.sparsity_out(jj))
           for jj, v in enumerate(outs)]
    g = ca.Function(f.name() + "_lifted", [*ins, c], res, [*f.name_in(), "c"], f.name_out())
    rng = np.random.default_rng(0)
    args = [rng.uniform(0.5, 1.5, f.nnz_in(i)) for i in range(f.n_in())]
    mine = g.call([*(ca.DM(a) for a in args), ca.DM(lf.constants)])
    theirs = f.call([ca.DM(a) for a in args])
    for m_, t_ in zip(mine, theirs):
        if not np.array_equal(np.asarray(m_), np.asarray(t_), equal_nan=True):
            raise LiftError(f"{f.name()}: the function with its numbers as an input differs from the original")
    _LIFTED[lf.signature] = g
    return g
