"""The compact C of ``F P F' + Q`` (vibctl.native.kernels) against its SX reference, bit for bit.

The kernel and :func:`vibctl.estimation.ekf_numerics._covariance_lower`'s expressions follow one plan
(:func:`covariance_plan`): the same products, each sum in the same order, no fused multiply-adds
(``cflags("exact")``).  So the equality asserted here is exact (values: ``-0 == 0``), on the vector
paths (four lanes with AVX, two with SSE2 alone) and on the plain-loop path (``VIBCTL_SCALAR_KERNELS``).
"""
import platform

import casadi as ca
import numpy as np
import pytest

from vibctl.estimation.ekf_numerics import _covariance_lower, _sym_lower, lower_index
from vibctl.native.build import cflags, have_compiler, native_library
from vibctl.native.calls import NativeFunction
from vibctl.native.kernels import covariance_kernel, covariance_plan

needs_cc = pytest.mark.skipif(not have_compiler(), reason="no C compiler: the kernel cannot be built")


def _pattern(n, density, rng):
    M = (rng.random((n, n)) < density) | np.eye(n, dtype=bool)
    M[n - 1, :] = False
    M[n - 1, n - 1] = True  # a row with one nonzero (as a held disturbance's row of the filter's F)
    return ca.sparsify(ca.DM(M.astype(float))).sparsity()


def _reference(sp):
    n = sp.size1()
    F = ca.SX.sym("F", sp)
    Pl, P = _sym_lower("P", n)
    q = ca.SX.sym("q", n)
    ql = [q[i] if i == j else 0.0 for j in range(n) for i in range(j, n)]
    return ca.Function("cov", [F.nz[:], Pl, q], [_covariance_lower(F, P, ql)])


def test_plan_sums_each_entry_over_the_sparser_row():
    sp = ca.sparsify(ca.DM([[1, 1, 1], [0, 1, 0], [1, 0, 1]])).sparsity()
    plan = covariance_plan(sp)
    assert plan.rows[0] == ((0, 0), (1, 2), (2, 4))  # row 0: columns 0, 1, 2 at F's nonzeros 0, 2, 4
    assert plan.pairs[1] == (1, 0, 1, 0)  # entry (1, 0): over row 1 (one nonzero) against row 0 of G
    # G: 3 rows of 3 columns over 6 nonzeros of F = 18; the triangle: 3 + 1 + 2 + 1 + 1 + 2
    assert plan.multiply_adds == 18 + 10


def test_kernel_refuses_an_empty_row():
    sp = ca.Sparsity.triplet(3, 3, [0, 1], [0, 1])
    with pytest.raises(ValueError, match="empty row"):
        covariance_kernel(sp)


X86 = platform.machine().lower() in ("x86_64", "amd64")
NO_AVX = pytest.mark.skipif(not X86, reason="-mno-avx is an x86 flag")


@needs_cc
# the build's own flags (four lanes with AVX), two lanes (SSE2: -mno-avx), plain loops; n = 5, 7 leave padding lanes
@pytest.mark.parametrize("n, extra", [(26, ()), (5, ()), pytest.param(26, ("-mno-avx",), marks=NO_AVX),
                                      pytest.param(7, ("-mno-avx",), marks=NO_AVX),
                                      (26, ("-DVIBCTL_SCALAR_KERNELS",)), (7, ("-DVIBCTL_SCALAR_KERNELS",))])
def test_kernel_computes_the_reference_bit_for_bit(n, extra):
    rng = np.random.default_rng(n)
    sp = _pattern(n, 0.5, rng)
    ref = _reference(sp)
    x = [ca.MX.sym(f"a{i}", ref.sparsity_in(i)) for i in range(3)]
    g = ca.Function("cov", x, [covariance_kernel(sp, "cov_kernel")(*x)])
    lib = native_library(g, cflags("exact") + extra, codegen_options={"casadi_int": "long long int"})
    assert lib is not None
    nf = NativeFunction(ref, lib)
    assert nf.native
    for trial in range(20):
        A = rng.normal(size=(n, n)) * 10.0 ** rng.integers(-8, 4, size=n)  # states of very different scales
        Pm = A @ A.T
        F = rng.normal(size=sp.nnz())
        F[rng.random(sp.nnz()) < 0.1] = 1.0  # exact ones, as the Jacobian's identity rows hold
        ins = [F, Pm.ravel(order="F")[lower_index(n)], rng.random(n) * 1e-3]
        want = np.asarray(ref(*ins)).ravel()
        nf(*ins)
        assert np.array_equal(nf.outputs[0], want)


@needs_cc
def test_exported_prediction_with_the_kernel_is_the_sx_prediction():
    """The C export's EKF prior (``ekf_predict(..., covariance="kernel")``) computes the SX prior's numbers
    bit for bit (the same plan, no contraction), here at the export check's portable ``-O1``; its
    operation count is the kernel's multiplies and adds (a few % above the SX's, whose products with
    an exact 1 of ``F`` CasADi drops)."""
    from vibctl.controllers.nmpc.budget import operation_count
    from vibctl.estimation.ekf_numerics import augmented_step_function, ekf_predict
    from vibctl.plant.model import build_model
    from vibctl.plant.presets import load_preset
    from vibctl.plant.trim import trim

    m = build_model(load_preset("csp-f3"))
    tr = trim(m)
    step = augmented_step_function(m, 1e-3, 1)
    nz = step.size1_in(0)
    Q = np.diag(np.linspace(1e-8, 1e-2, nz))
    ref = ekf_predict(m, step, Q, "pred")
    ker = ekf_predict(m, step, Q, "pred", covariance="kernel")
    assert ker.class_name() == "MXFunction" and ref.class_name() == "SXFunction"
    assert 1.0 <= operation_count(ker) / operation_count(ref) < 1.2
    lib = native_library(ker, ("-O1", "-ffp-contract=off"), codegen_options={"casadi_int": "long long int"})
    assert lib is not None
    nf = NativeFunction(ref, lib)
    rng = np.random.default_rng(3)
    for trial in range(10):
        A = rng.normal(size=(nz, nz))
        z = np.r_[tr.x, np.zeros(nz - m.nx)] * (1 + 1e-3 * rng.normal(size=nz))
        ins = [z, (A @ A.T * 1e-4).ravel(order="F")[lower_index(nz)], tr.u, tr.p]
        want = [np.asarray(v).ravel() for v in ref(*ins)]
        nf(*ins)
        assert all(np.array_equal(a, b) for a, b in zip(want, nf.outputs))
    # a full Q keeps the SX prediction (the kernel adds a diagonal only)
    assert ekf_predict(m, step, Q + 1e-9, "pred", covariance="kernel").class_name() == "SXFunction"


def test_a_constant_single_entry_row_keeps_the_sx():
    """CasADi folds constants in a product (``c1 (c2 x) -> (c1 c2) x``) where a row of ``G = F P`` is one
    product with a constant; the kernel does not, so such an ``F`` keeps the SX expressions."""
    from vibctl.estimation.ekf_numerics import _kernel_computes_the_sx

    x = ca.SX.sym("x", 3)
    assert _kernel_computes_the_sx(ca.sparsify(ca.vertcat(ca.horzcat(x[0], x[1], 0), ca.horzcat(0, 1, 0),
                                                          ca.horzcat(0, 0, -1))))
    assert not _kernel_computes_the_sx(ca.sparsify(ca.vertcat(ca.horzcat(x[0], x[1], 0), ca.horzcat(0, 2.0, 0),
                                                              ca.horzcat(x[2], 0, 1))))
