"""vibctl.native.chunk: a sample function's loop over samples in one C call."""
import casadi as ca
import numpy as np
import pytest

from vibctl.native.build import compiled, have_compiler, library_of
from vibctl.native.chunk import NativeChunk, chunk_library

pytestmark = pytest.mark.skipif(not have_compiler(), reason="no C compiler (gcc or $CC) on this machine")


def _sample():
    """``(S, a, c) -> (S_next, O)``: a damped oscillator's explicit step driven by ``a`` (its numbers ``c``),
    the output rows ``[S_next[0] > c[2], S_next[0]]``."""
    S, a, c = ca.SX.sym("S", 2), ca.SX.sym("a"), ca.SX.sym("c", 3)
    Sn = ca.vertcat(S[0] + c[0] * S[1], S[1] - c[0] * (c[1] * S[0] + 0.2 * S[1] - a))
    return ca.Function("chunk_probe", [S, a, c], [Sn, ca.vertcat(Sn[0] > c[2], Sn[0])])


def test_loop_equals_mapaccum_and_stops_after_the_flagged_sample():
    f = _sample()
    lib = chunk_library(f, stop_rows=[0], n_finite=2)
    assert lib is not None
    drive = np.sin(0.05 * np.arange(400.0))
    ch = NativeChunk(f, lib, 300)
    ch.bind(0, np.array([0.1, 0.0]), per_sample=False)
    ch.bind(1, drive)
    c = np.array([0.01, 4.0, 1e9])  # a threshold never crossed: every sample runs
    ch.bind(2, c, per_sample=False)
    assert ch(50, 300) == 300
    S_ref, O_ref = (np.asarray(v) for v in f.mapaccum(300)(ca.DM([0.1, 0.0]), ca.DM(drive[50:350]).T, ca.DM(c)))
    # the same operations in the same order, no fused multiply-adds (cflags("exact")): bit for bit
    np.testing.assert_array_equal(ch.S.T, S_ref)
    np.testing.assert_array_equal(ch.O.T, O_ref)
    # a threshold crossed at some sample: the loop stops after that sample, which is computed
    k = int(np.argmax(O_ref[1] > 0.5 * O_ref[1].max()))
    c[2] = 0.5 * O_ref[1].max()  # bound without a copy: the next call reads it
    assert ch(50, 300) == k + 1
    np.testing.assert_array_equal(ch.S[:k + 1].T, S_ref[:, :k + 1])


def test_non_finite_state_stops_and_bad_bindings_are_refused():
    f = _sample()
    ch = NativeChunk(f, chunk_library(f, stop_rows=[], n_finite=2), 50)
    drive = np.zeros(50)
    drive[7] = np.inf  # sample 7's drive is infinite: its state is not finite, the loop stops after it
    ch.bind(0, np.array([0.1, 0.0]), per_sample=False)
    ch.bind(1, drive)
    ch.bind(2, np.array([0.01, 4.0, 0.0]), per_sample=False)
    assert ch(0, 50) == 8 and not np.all(np.isfinite(ch.S[7]))
    with pytest.raises(ValueError, match="samples 10..59 asked"):  # beyond the bound rows
        ch(10, 50)
    with pytest.raises(ValueError, match="expected 3"):
        ch.bind(2, np.zeros(2), per_sample=False)


def test_external_functions_are_called_through_their_own_library():
    # the sample calls a compiled function of another library (as the loop's sample calls the plant's
    # step): the chunk's library holds only a forwarding call, so one library serves two such functions
    # of the same name and sizes with other numbers
    x, k = ca.SX.sym("x", 2), ca.SX.sym("k")
    outs = []
    for gain in (0.5, 0.25):
        inner = compiled(ca.Function("chunk_probe_inner", [x, k], [x * gain + k]))
        lib_inner = library_of(inner)
        assert lib_inner is not None
        S, a = ca.MX.sym("S", 2), ca.MX.sym("a")
        Sn = inner(S, a)
        f = ca.Function("chunk_probe_outer", [S, a], [Sn, Sn[1]])
        lib = chunk_library(f, [], 2, ["chunk_probe_inner"])
        ch = NativeChunk(f, lib, 5, [("chunk_probe_inner", lib_inner)])
        ch.bind(0, np.array([1.0, 2.0]), per_sample=False)
        ch.bind(1, np.arange(5.0))
        assert ch(0, 5) == 5
        outs.append((lib, ch.S.copy(), np.asarray(f.mapaccum(5)(ca.DM([1.0, 2.0]), ca.DM(np.arange(5.0)).T)[0]).T))
    assert outs[0][0] == outs[1][0]  # one library for both
    for _, got, ref in outs:
        np.testing.assert_array_equal(got, ref)
    assert not np.array_equal(outs[0][1], outs[1][1])
