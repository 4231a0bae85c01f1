"""Linearization, modes and discretization against independent computations."""
import control
import numpy as np
import pytest
import scipy.signal

from vibctl.plant.linearize import discretize, linearize, modes, to_statespace, torsional_mode
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import trim

PRESETS = ("csp-f3", "csp-f2-f4")


@pytest.fixture(scope="module", params=PRESETS)
def case(request):
    m = build_model(load_preset(request.param))
    tr = trim(m)
    return m, tr, linearize(m, tr)


def _fd_jacobian(fun, z0, h):
    """Central differences, column k with step h[k]."""
    cols = []
    for k in range(z0.size):
        e = np.zeros(z0.size)
        e[k] = h[k]
        cols.append((fun(z0 + e) - fun(z0 - e)) / (2 * h[k]))
    return np.column_stack(cols)


def test_jacobians_match_central_differences(case):
    m, tr, lin = case
    f = lambda x, u: np.asarray(m.f(x, u, tr.p, 0.0)).ravel()
    y = lambda x, u: np.asarray(m.y(x, u, tr.p, 0.0)).ravel()
    # steps of 1e-4 of each variable's physical scale: truncation error ~ (1e-4)^2 relative,
    # round-off ~ eps / 1e-4 = 2e-12 relative; both far below the 1e-6 bound
    hx = 1e-4 * m.state_scale
    hu = 1e-4 * m.input_scale
    A_fd = _fd_jacobian(lambda x: f(x, tr.u), tr.x, hx)
    B_fd = _fd_jacobian(lambda u: f(tr.x, u), tr.u, hu)
    C_fd = _fd_jacobian(lambda x: y(x, tr.u), tr.x, hx)
    D_fd = _fd_jacobian(lambda u: y(tr.x, u), tr.u, hu)
    for exact, fd, sc in ((lin.A, A_fd, m.state_scale), (lin.B, B_fd, m.input_scale),
                          (lin.C, C_fd, m.state_scale), (lin.D, D_fd, m.input_scale)):
        # compare in scaled columns (derivative times a physical step), relative to the largest entry
        E, F = exact * sc[None, :], fd * sc[None, :]
        err = np.max(np.abs(E - F)) / np.max(np.abs(E))
        assert err < 1e-6, err


def test_central_difference_error_is_second_order(case):
    """The FD error shrinks as h^2: the exact Jacobian is the limit, not a nearby matrix."""
    m, tr, lin = case
    f = lambda x: np.asarray(m.f(x, tr.u, tr.p, 0.0)).ravel()

    def err(rel):
        fd = _fd_jacobian(f, tr.x, rel * m.state_scale)
        return np.max(np.abs((lin.A - fd) * m.state_scale)) / np.max(np.abs(lin.A * m.state_scale))

    # steps 10 % and 1 % of the physical scales: truncation dominates round-off (measured 2e-7 / 2e-9
    # on csp-f2-f4, 2e-9 / 2e-11 on csp-f3); a second-order error falls by 100 per decade of h
    ratio = err(0.1) / err(0.01)
    assert 50 < ratio < 200, ratio


def test_one_stand_torsional_mode_is_the_published_one():
    m = build_model(load_preset("csp-f3"))
    lin = linearize(m, trim(m))
    md = torsional_mode(lin, "F3")
    # docs/model.md checks: ~17.3 Hz, open-loop damping ~0.07 (paper mode with the speed PI: 0.079)
    assert abs(md.freq_hz - 17.3) < 0.2
    assert 0.05 < md.zeta < 0.1
    # the mode is an eigenvalue of A: |lambda| / 2 pi
    lam = np.linalg.eigvals(lin.A)
    assert np.min(np.abs(lam - md.eigenvalue)) < 1e-9 * abs(md.eigenvalue)


def test_participation_factors_are_normalised(case):
    m, tr, lin = case
    for md in modes(lin.A, lin.state_names, 1.0, 100.0, stands=lin.stands):
        # w^H v = 1 and the normalised |v_i w_i| sum to 1 over the groups (rounding only)
        assert abs(sum(md.participation.values()) - 1.0) < 1e-12
        assert abs(np.vdot(md.left, md.right) - 1.0) < 1e-8


def test_zoh_discretization_matches_scipy(case):
    m, tr, lin = case
    dt = 1e-3
    Ad, Bd = discretize(lin, dt)
    ref = scipy.signal.cont2discrete((lin.A, lin.B, lin.C, lin.D), dt, method="zoh")
    # same matrix exponential, two code paths: agreement to round-off
    assert np.max(np.abs(Ad - ref[0])) < 1e-10
    assert np.max(np.abs(Bd - ref[1])) < 1e-10 * np.max(np.abs(ref[1]))


def test_statespace_export_has_the_same_poles(case):
    m, tr, lin = case
    sys = to_statespace(lin, outputs=["F3.shaft_torque"])
    p = np.sort_complex(control.poles(sys))
    lam = np.sort_complex(np.linalg.eigvals(lin.A))
    assert np.max(np.abs(p - lam)) < 1e-8 * np.max(np.abs(lam))


# --------------------------------------------------------------------------
# modal controllability / observability and the operating envelope (vibctl.analysis.modal)
# --------------------------------------------------------------------------
from vibctl.analysis.modal import (  # noqa: E402
    modal_controllability,
    modal_observability,
    modal_table,
    operating_points,
    operating_schedule,
    to_markdown,
)


def test_modal_controllability_is_the_transfer_function_residue():
    """|w^H b| |c v| is |residue| of c (sI - A)^-1 b at the pole: check it on the transfer function."""
    m = build_model(load_preset("csp-f2-f4"))
    tr = trim(m)
    lin = linearize(m, tr)
    c = lin.C[m.output_index("F3.shaft_torque")]
    rows = modal_controllability(m, tr, inputs=["F3.torque_trim", "F3-F4.looper_torque"])
    assert rows
    for r in rows:
        lam = next(md.eigenvalue for md in modes(lin.A, lin.state_names, 5, 60, stands=lin.stands)
                   if abs(md.freq_hz - r["mode_freq_hz"]) < 1e-9)
        b = lin.B[:, m.input_index(r["channel"])] * r["input_unit"]
        # f(e) = e G(lam + e) = residue + e * (the other poles' part) + O(e^2); Richardson
        # 2 f(e/2) - f(e) removes the first-order term (error ~ (e / pole distance)^2 times the
        # strongest residue ratio ~ 1e-8)
        f = lambda e: e * (c @ np.linalg.solve((lam + e) * np.eye(m.nx) - lin.A, b))
        e = 1e-6 * abs(lam)
        res = abs(2 * f(e / 2) - f(e))
        assert abs(res - r["shaft_torque_rate_Nm_s"]) < 1e-6 * r["shaft_torque_rate_Nm_s"]


def test_tension_channel_is_weaker_than_the_drive_and_lost_upstream_after_tail_out():
    m = build_model(load_preset("csp-f2-f4"))
    rows = modal_table(m)
    nom = {r["channel"]: r["shaft_torque_rate_Nm_s"] for r in rows
           if r["label"] == "nominal" and r["mode_stand"] == "F3"}
    post = {r["channel"]: r["shaft_torque_rate_Nm_s"] for r in rows
            if r["label"] == "after tail-out" and r["mode_stand"] == "F3"}
    # per physical unit, F3's own motor dominates every tension-channel input (measured >= 3x)
    for ch in ("F2.speed_trim", "F4.speed_trim", "F2-F3.looper_torque", "F3-F4.looper_torque"):
        assert nom["F3.torque_trim"] > 3 * nom[ch], ch
    # after tail-out the upstream channel has no leverage at all (the gap is empty)
    assert post["F2-F3.looper_torque"] < 1e-9 * post["F3.torque_trim"]
    assert post["F2.speed_trim"] < 1e-9 * post["F3.torque_trim"]
    md = to_markdown(rows)
    assert md.count("\n") == 1 + len({(r["label"], r["mode_freq_hz"]) for r in rows})


def test_modal_observability_motor_encoder_sees_the_f3_mode():
    m = build_model(load_preset("csp-f2-f4"))
    rows = [r for r in modal_observability(m) if r["mode_stand"] == "F3"]
    snr = {r["channel"]: r["snr_per_Nm"] for r in rows}
    # a 1e4 N m shaft-torque oscillation of the mode must stand above the encoder noise (SNR > 1)
    assert 1e4 * snr["motor_speed"] > 1.0
    assert set(snr) == {"motor_speed", "motor_torque", "tension", "looper_angle"}


@pytest.mark.parametrize("preset", PRESETS)
def test_operating_points_span_the_envelope(preset):
    mill = load_preset(preset)
    pts = operating_points(mill)
    assert len(pts) == 18 and len({p.label for p in pts}) == 18
    piv = mill.stand(mill.pivot)
    speeds = sorted({p.overrides[f"{piv.name}.omega_r"] / piv.omega_r for p in pts})
    forces = sorted({p.overrides["force_scale"] for p in pts})
    assert np.allclose(speeds, [0.5, 1.0, 1.5]) and np.allclose(forces, [0.5, 1.0, 1.3])
    for p in (pts[0], pts[1]):  # with and without back tension
        m = build_model(load_preset(preset, p.overrides))
        tr = trim(m, operating_schedule(m, p))
        sb = tr.output(f"{mill.pivot}.back_tension")
        assert (sb > 0) == p.back_tension
