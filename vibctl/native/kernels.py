"""Compact C for the one product a straight-line expression graph makes large: ``F P F' + Q``.

A covariance prediction ``P+ = F P F' + Q`` (``P`` symmetric, ``F`` sparse, ``Q`` diagonal) written
out as CasADi SX is one operation per multiply and per add: on the mill filter's 26 states and
390 nonzeros of ``F`` about 25 000 operations, 300 kB of straight-line machine code that a sample
reads from the second-level cache every time.  The same operations as two small loops over the
sparsity pattern are a few hundred bytes of code, and the inner loop (a row of ``G = F P``: a
scaled row of ``P`` added per nonzero of ``F``) is elementwise, which the compiler vectorizes.

:func:`covariance_plan` is the one source of the order of the operations: which nonzeros of
``F`` enter each entry, in which order they are summed.  The SX reference
(:func:`vibctl.estimation.ekf_numerics.ekf_predict` and the filter's one-call sample) and the C
of :func:`covariance_kernel` follow it term by term, each sum from its first term (or ``Q``'s
diagonal) on, every product rounded before it is added (the library is built without
contraction into fused multiply-adds, ``cflags("exact")``), so the two compute the same numbers
bit for bit:

* ``G[b, c] = sum_k F[b, k] P[k, c]`` over the nonzeros of row ``b`` of ``F``, ascending ``k``
  (the order of CasADi's sparse product ``mtimes(F, P)``);
* entry ``(i, j)``, ``i >= j``, of the lower triangle: ``Q[i, j] + sum_c F[a, c] G[b, c]`` over the
  nonzeros of row ``a`` of ``F``, ascending ``c``, with ``a`` the sparser of rows ``i`` and ``j``
  (the sum over the other row is the same number in exact arithmetic, ``P`` being symmetric).

CasADi's SX folds a constant into a product with a constant (``c1 (c2 x) -> (c1 c2) x``); where
``F`` has a row whose one nonzero is such a constant, the SX triangle would hold those folded
products, so the filter keeps its SX for such an ``F``
(:func:`vibctl.estimation.ekf_numerics.ekf_sample`); the mill filter's single-entry rows are its
identity rows.

:func:`covariance_kernel` is a ``casadi.Function.jit`` whose body is that C: CasADi's code
generator writes it into the generated source of any function that calls it, so the kernel is
part of a native library (:func:`vibctl.native.build.native_library`); CasADi's virtual machine
does not evaluate it (where no library can be built, the SX reference runs).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["CovariancePlan", "covariance_plan", "covariance_kernel", "kernel_operations", "unpack_index"]

_OPERATIONS: dict = {}  # per process: the kernels made here (their objects' hash) -> their arithmetic operations


def kernel_operations(f: ca.Function) -> int | None:
    """The arithmetic operations of one call of a kernel of this module (multiplies and adds), None for
    another function: what :func:`vibctl.controllers.nmpc.budget.operation_count` counts for it."""
    return _OPERATIONS.get(hash(f))


@dataclass(frozen=True)
class CovariancePlan:
    """The order of the operations of ``lower(F P F' + Q)`` for one sparsity of ``F`` (module docstring).

    Attributes
    ----------
    n : size of ``F`` (square).
    rows : per row of ``F`` its nonzeros as ``(column, position)`` pairs, ascending column; the
        position indexes ``F``'s nonzeros in CasADi's (column-major) order.
    pairs : per entry of the lower triangle (column-major: ``(0, 0), (1, 0), ..., (n-1, n-1)``)
        ``(i, j, a, b)``: the entry, the row ``a`` of ``F`` it is summed over and the row ``b`` of
        ``G = F P`` it is summed against.
    """

    n: int
    rows: tuple
    pairs: tuple

    @property
    def multiply_adds(self) -> int:
        """Multiplies (each followed by an add but a row's first) of ``G`` and of the triangle."""
        return self.n * sum(len(r) for r in self.rows) + sum(len(self.rows[a]) for _, _, a, _ in self.pairs)

    @property
    def operations(self) -> int:
        """Multiplies and adds of ``lower(F P F' + diag(q))`` (``q`` added on the diagonal)."""
        rows = [len(r) for r in self.rows]
        adds = self.n * sum(max(r - 1, 0) for r in rows) + sum(max(rows[a] - 1, 0) for _, _, a, _ in self.pairs)
        return self.multiply_adds + adds + self.n


def covariance_plan(F_sparsity: ca.Sparsity) -> CovariancePlan:
    """The :class:`CovariancePlan` of a square sparsity of ``F`` (an entry over an empty row is ``Q``'s).

    Examples
    --------
    >>> import casadi as ca
    >>> plan = covariance_plan(ca.Sparsity.diag(3))
    >>> plan.rows[1], plan.pairs[1], plan.multiply_adds
    (((1, 1),), (1, 0, 1, 0), 15)
    """
    n = F_sparsity.size1()
    if F_sparsity.size2() != n:
        raise ValueError(f"F is {n} x {F_sparsity.size2()}: a covariance prediction needs a square F")
    rows = [[] for _ in range(n)]
    for k, (i, j) in enumerate(zip(F_sparsity.row(), F_sparsity.get_col())):
        rows[i].append((int(j), k))  # column-major: each row's columns come ascending
    pairs = []
    for j in range(n):
        for i in range(j, n):
            a, b = (i, j) if len(rows[i]) <= len(rows[j]) else (j, i)
            pairs.append((i, j, a, b))
    return CovariancePlan(n, tuple(tuple(r) for r in rows), tuple(pairs))


@functools.lru_cache(maxsize=16)
def unpack_index(n: int) -> np.ndarray:
    """``(n, n)`` positions into a lower-triangle vector (column-major: ``(0, 0), (1, 0), ..., (n-1, n-1)``,
    the layout the filter's covariances travel in) giving the full symmetric matrix (made once per ``n``
    and process, read only).

    Examples
    --------
    >>> unpack_index(3).tolist()
    [[0, 1, 2], [1, 3, 4], [2, 4, 5]]
    """
    r, c = np.triu_indices(n)  # row-major over r <= c: entry (c, r) of the lower triangle, column r
    out = np.empty((n, n), dtype=int)
    out[c, r] = out[r, c] = np.arange(r.size)
    out.flags.writeable = False
    return out


def _c_array(ctype: str, name: str, values) -> str:
    vals = [int(v) for v in values]
    body = ",".join(str(v) for v in vals) if vals else "0"
    return f"  static const {ctype} {name}[{max(len(vals), 1)}] = {{{body}}};"


def covariance_body(plan: CovariancePlan) -> str:
    """The C body of :func:`covariance_kernel` (inputs ``F``, ``P``, ``q``; output ``Pn``).

    ``G = F P`` row by row, each row the sum of scaled rows of ``P``; then per row ``a`` of ``F``
    the sums ``F[a, :] G[b, :]'`` for every ``b`` at once (over the rows of ``G'``), of which the
    triangle keeps the entries the plan sums over row ``a``.  Every sum is elementwise over a
    row: with GNU C (gcc, clang) on a CPU with double-precision vector registers a row is held in
    them (``vector_size``: four lanes with AVX, two with SSE2 or AArch64's NEON; lanes beyond ``n``
    are padding), elsewhere, or with ``VIBCTL_SCALAR_KERNELS`` defined, it is a plain loop; each
    lane adds in the plan's order, so all compute the same bits.
    """
    n = plan.n
    full = unpack_index(n).ravel()  # P's full (row-major, symmetric) entries from its lower triangle
    start, col, pos = [0], [], []
    for r in plan.rows:
        col += [c for c, _ in r]
        pos += [k for _, k in r]
        start.append(len(col))
    by_row = [[] for _ in range(n)]  # per row a of F: the triangle's entries k summed over it, with their b
    for k, (_, _, a, b) in enumerate(plan.pairs):
        by_row[a].append((k, b))
    keep_start, keep_k, keep_b = [0], [], []
    for r in by_row:
        keep_k += [k for k, _ in r]
        keep_b += [b for _, b in r]
        keep_start.append(len(keep_k))
    return "\n".join([
        "  /* vibctl.native.kernels: lower(F P F' + diag(q)) in the order of covariance_plan */",
        _c_array("int", "row_start", start), _c_array("int", "row_col", col), _c_array("int", "row_pos", pos),
        _c_array("int", "full", full), _c_array("int", "keep_start", keep_start),
        _c_array("int", "keep_k", keep_k), _c_array("int", "keep_b", keep_b),
        "  int i, a, b, c, e;",
        "#if defined(__GNUC__) && (defined(__SSE2__) || defined(__aarch64__)) && !defined(VIBCTL_SCALAR_KERNELS)",
        "#if defined(__AVX__)",  # four lanes where the CPU has 256-bit registers, else SSE2's two
        "#define VIBCTL_VL 4",
        "#else",
        "#define VIBCTL_VL 2",
        "#endif",
        f"#define VIBCTL_NB (({n} + VIBCTL_VL - 1) / VIBCTL_VL)",
        "  typedef double vv __attribute__((vector_size(8 * VIBCTL_VL)));",
        f"  vv Pv[{n}][VIBCTL_NB], Gv[{n}][VIBCTL_NB], GTv[{n}][VIBCTL_NB], acc[VIBCTL_NB];",
        f"  for (i = 0; i < {n}; ++i)",
        "    for (c = 0; c < VIBCTL_NB * VIBCTL_VL; ++c)",
        f"      Pv[i][c / VIBCTL_VL][c % VIBCTL_VL] = c < {n} ? P[full[i * {n} + c]] : 0.0;",
        f"  for (b = 0; b < {n}; ++b) {{  /* G[b, :]: over row b of F, F[b, k] P[k, :] */",
        "    e = row_start[b];",
        "#pragma GCC unroll 16",
        "    for (i = 0; i < VIBCTL_NB; ++i) acc[i] = F[row_pos[e]] * Pv[row_col[e]][i];",
        "    for (++e; e < row_start[b + 1]; ++e) {",
        "      const double f = F[row_pos[e]];",
        "      const vv* pk = Pv[row_col[e]];",
        "#pragma GCC unroll 16",
        "      for (i = 0; i < VIBCTL_NB; ++i) acc[i] += f * pk[i];",
        "    }",
        "    for (i = 0; i < VIBCTL_NB; ++i) Gv[b][i] = acc[i];",
        "  }",
        f"  for (c = 0; c < {n}; ++c)",
        "    for (b = 0; b < VIBCTL_NB * VIBCTL_VL; ++b)",
        f"      GTv[c][b / VIBCTL_VL][b % VIBCTL_VL] = b < {n} ? Gv[b][c / VIBCTL_VL][c % VIBCTL_VL] : 0.0;",
        f"  for (a = 0; a < {n}; ++a) {{  /* acc[b] = F[a, :] G[b, :]', over row a of F; q[a] after the first term */",
        "    if (keep_start[a] == keep_start[a + 1]) continue;",
        "    e = row_start[a];",
        "#pragma GCC unroll 16",
        "    for (i = 0; i < VIBCTL_NB; ++i) acc[i] = F[row_pos[e]] * GTv[row_col[e]][i];",
        "    acc[a / VIBCTL_VL][a % VIBCTL_VL] = q[a] + acc[a / VIBCTL_VL][a % VIBCTL_VL];",
        "    for (++e; e < row_start[a + 1]; ++e) {",
        "      const double f = F[row_pos[e]];",
        "      const vv* gc = GTv[row_col[e]];",
        "#pragma GCC unroll 16",
        "      for (i = 0; i < VIBCTL_NB; ++i) acc[i] += f * gc[i];",
        "    }",
        "    for (e = keep_start[a]; e < keep_start[a + 1]; ++e)",
        "      Pn[keep_k[e]] = acc[keep_b[e] / VIBCTL_VL][keep_b[e] % VIBCTL_VL];",
        "  }",
        "#undef VIBCTL_NB",
        "#undef VIBCTL_VL",
        "#else",
        f"  casadi_real Pf[{n * n}], G[{n * n}], GT[{n * n}], acc[{n}];",
        f"  for (i = 0; i < {n * n}; ++i) Pf[i] = P[full[i]];",
        f"  for (b = 0; b < {n}; ++b) {{",
        f"    casadi_real* g = G + b * {n};",
        "    e = row_start[b];",
        f"    for (c = 0; c < {n}; ++c) g[c] = F[row_pos[e]] * Pf[row_col[e] * {n} + c];",
        "    for (++e; e < row_start[b + 1]; ++e)",
        f"      for (c = 0; c < {n}; ++c) g[c] += F[row_pos[e]] * Pf[row_col[e] * {n} + c];",
        "  }",
        f"  for (b = 0; b < {n}; ++b)",
        f"    for (c = 0; c < {n}; ++c) GT[c * {n} + b] = G[b * {n} + c];",
        f"  for (a = 0; a < {n}; ++a) {{",
        "    if (keep_start[a] == keep_start[a + 1]) continue;",
        "    e = row_start[a];",
        f"    for (b = 0; b < {n}; ++b) acc[b] = F[row_pos[e]] * GT[row_col[e] * {n} + b];",
        "    acc[a] = q[a] + acc[a];",
        "    for (++e; e < row_start[a + 1]; ++e)",
        f"      for (b = 0; b < {n}; ++b) acc[b] += F[row_pos[e]] * GT[row_col[e] * {n} + b];",
        "    for (e = keep_start[a]; e < keep_start[a + 1]; ++e) Pn[keep_k[e]] = acc[keep_b[e]];",
        "  }",
        "#endif",
        "",  # the body ends with a newline: CasADi writes the next statement after it
    ])


def covariance_kernel(F_sparsity: ca.Sparsity, name: str = "covariance_kernel") -> ca.Function:
    """``(F, P, q) -> Pn``: ``lower(F P F' + diag(q))`` as compact C (module docstring).

    ``F``: the nonzeros of a matrix of sparsity ``F_sparsity`` (CasADi's order); ``P``, ``Pn``: lower
    triangles, column-major (``n (n + 1) / 2``); ``q``: ``Q``'s diagonal (``n``).  A
    ``casadi.Function.jit`` for code generation only: its C goes into the generated source of the
    functions that call it; CasADi's virtual machine cannot evaluate it.
    """
    plan = covariance_plan(F_sparsity)
    if any(not r for r in plan.rows):
        raise ValueError("F has an empty row: the kernel needs a nonzero in every row")
    n = plan.n
    ntri = n * (n + 1) // 2
    f = ca.Function.jit(name, covariance_body(plan), ["F", "P", "q"], ["Pn"],
                        [ca.Sparsity.dense(F_sparsity.nnz()), ca.Sparsity.dense(ntri), ca.Sparsity.dense(n)],
                        [ca.Sparsity.dense(ntri)], {"jit": False})
    _OPERATIONS[hash(f)] = plan.operations
    return f
