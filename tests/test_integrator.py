"""Numerics of the plant integration (vibctl.plant.model RK4 step, vibctl.loop.simulate) and mass-flow physics.

Errors are measured in each state's physical unit ``model.state_scale`` (1 % of a
speed, 5 % of a set-point tension, ...), as max |x - x_ref| / scale over states and samples.
"""
import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from vibctl.controllers import NoControl, SpeedPI
from vibctl.plant.linearize import linearize
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.loop.scenarios import gap_transit_s, get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.trim import trim

DT = 1e-3  # s, the simulator's default sample

_models = {}


def _model(preset: str, loopers: bool = True):
    key = (preset, loopers)
    if key not in _models:
        mill = load_preset(preset)
        if not loopers:
            mill = dataclasses.replace(mill, gaps=tuple(dataclasses.replace(g, looper=None) for g in mill.gaps))
        _models[key] = build_model(mill)
    return _models[key]


def _schedule(m, excitation: float, speed_loop: float) -> np.ndarray:
    p = trim(m).p.copy()
    p[m.schedule_index("excitation")] = excitation
    p[m.schedule_index("speed_loop")] = speed_loop
    return p


def _exposed(m, r):
    """State names the SimResult carries as signals (all but the automation's integrators and looper rate)."""
    return [n for n in m.state_names if n in r.signals]


def _steady_no_excitation():
    return dataclasses.replace(get_scenario("steady"), excitation=0.0)


# ----------------------------------------------------------------------------- order of the RK4 step
@pytest.mark.parametrize("preset", ["csp-f2-f4", "csp-f3"])
@pytest.mark.parametrize("speed_loop", [0.0, 1.0])
def test_rk4_step_converges_with_fourth_order(preset, speed_loop):
    m = _model(preset)
    p = _schedule(m, excitation=1.0, speed_loop=speed_loop)
    x0 = trim(m, p).x  # the equilibrium of this loop configuration (open loop: constant torque reference)
    u = np.zeros(m.nu)
    N = 100  # 0.1 s: two periods of the ~20 Hz torsional modes, the excitation switching on at t = 0

    def run(n_sub):
        F = m.step_function(DT, n_sub)
        x, X = x0.copy(), [x0]
        for k in range(N):
            x = np.asarray(F(x, u, p, k * DT)).ravel()
            X.append(x)
        return np.array(X).T

    ref = run(64)  # h = 15.6 us: its own error is (8/64)^4 = 1/4096 of the finest tested step's
    err = {n: np.max(np.abs(run(n) - ref) / m.state_scale[:, None]) for n in (2, 4, 8)}
    # substeps h = 0.5, 0.25, 0.125 ms: h |lambda| <= 0.17 for the fastest eigenvalue (torque lag, 333 1/s)
    # and h w <= 0.06 for the torsional modes, so the leading h^4 term dominates: halving h divides the
    # error by 2^4 (1 + O(h |lambda|)) = 16 +- 3; a third- or fifth-order method would give 8 or 32
    for coarse, fine in ((2, 4), (4, 8)):
        ratio = err[coarse] / err[fine]
        assert 12.0 < ratio < 20.0, f"{preset}: error ratio n_sub {coarse}->{fine} is {ratio:.2f} ({err})"
    # the errors are far above round-off (states/scale ~ 1e2, eps 2e-16): the ratios are not noise
    assert err[8] > 1e-11


# ----------------------------------------------------------------------------- against solve_ivp
@pytest.mark.parametrize("preset", ["csp-f2-f4", "csp-f3"])
@pytest.mark.parametrize("ctrl", [NoControl, SpeedPI])
def test_default_simulation_matches_solve_ivp(preset, ctrl):
    m = _model(preset)
    c = ctrl()
    T = 0.2
    r = simulate(m, get_scenario("steady"), c, duration=T)  # dt 1 ms, 4 RK4 substeps, excitation on
    p = _schedule(m, excitation=1.0, speed_loop=float(c.speed_loop))
    u = np.zeros(m.nu)

    def rhs(t, x):
        return np.asarray(m.f(x, u, p, t)).ravel()

    s = solve_ivp(rhs, (r.t[0], r.t[-1]), r.trim.x, method="DOP853", rtol=1e-10, atol=1e-10 * m.state_scale,
                  t_eval=r.t)
    assert s.status == 0
    names = _exposed(m, r)
    err = max(np.max(np.abs(r[n] - s.y[m.index(n)])) / m.state_scale[m.index(n)] for n in names)
    amp = max(np.max(np.abs(s.y[m.index(n)] - r.trim.x[m.index(n)])) / m.state_scale[m.index(n)] for n in names)
    # RK4's error on an oscillation of amplitude A and frequency w is a phase lag of w (w h)^5 / 120 per
    # step, i.e. A w T (w h)^4 / 120 after T.  The amplitude sits in the F2/F3 torsional modes
    # (17.3-19.8 Hz, A ~ 20-30 roll-speed units here); take w = 2 pi 20 Hz, h = 0.25 ms, and a factor 3
    w, h = 2 * np.pi * 20.0, DT / 4
    tol = 3 * amp * w * T * (w * h) ** 4 / 120
    assert amp > 1.0  # the run does oscillate: the comparison is not trivially at trim
    assert err < tol, f"{preset}/{c.name}: error {err:.2e} > {tol:.2e} (amplitude {amp:.1f})"
    # and the solver reference itself is far tighter than the tolerance (DOP853 at 1e-10)
    assert tol > 1e3 * 1e-10 * amp


# ----------------------------------------------------------------------------- trim is a fixed point
@pytest.mark.parametrize("preset, loopers", [("csp-f3", True), ("csp-f2-f4", True), ("csp-f2-f4", False)])
@pytest.mark.parametrize("ctrl", [NoControl, SpeedPI])
def test_stays_at_trim_without_excitation_all_states(preset, loopers, ctrl):
    m = _model(preset, loopers)
    T = 2.0
    r = simulate(m, _steady_no_excitation(), ctrl(), duration=T)
    assert r.status == "ok"
    # the trim is accepted at a scaled residual < 1e-9 1/s: even integrated linearly over T (neutral
    # modes of the open loop: the speed-PI integrators with the loop off) the drift stays < 1e-9 T scale
    # units; RK4 maps an exact equilibrium onto itself, so the rest is round-off
    drift = max(np.max(np.abs(r[n] - r.trim.x[m.index(n)])) / m.state_scale[m.index(n)] for n in _exposed(m, r))
    assert drift < 1e-9 * T
    assert r.trim.residual < 1e-9


# ----------------------------------------------------------------------------- mass flow and tension
def test_matched_speeds_hold_tension_without_loopers():
    # no looper: tension changes only by the speed mismatch; at trim the speeds match by mass flow
    m = _model("csp-f2-f4", loopers=False)
    r = simulate(m, _steady_no_excitation(), SpeedPI(), duration=1.0)
    for g in m.mill.gaps:
        assert r.trim.x[m.index(f"{g.name}.tension")] == pytest.approx(g.sigma_ref, rel=1e-9)
        # 1e-6 of the set point (60 Pa): far below any physical change (a 0.1 % speed error builds
        # E_s/L dv ~ 4 MPa/s)
        assert np.max(np.abs(r[f"{g.name}.tension"] - g.sigma_ref)) < 1e-6 * g.sigma_ref


@pytest.mark.parametrize("stand, rel", [("F4", 0.005), ("F3", 0.005), ("F3", -0.005)])
def test_speed_mismatch_builds_tension_at_Es_over_L(stand, rel):
    # d(sigma)/dt = E_s / L (v_in,downstream - v_out,upstream) (docs/model.md), no looper take-up:
    # start from the trim with one stand's roll and motor speeds stepped by `rel` (twist and shaft
    # torque unchanged) and compare the first sample's slope with the formula
    m = _model("csp-f2-f4", loopers=False)
    mill = m.mill
    tr = trim(m)
    x0 = tr.x.copy()
    for nm in ("omega_M", "omega_L"):
        x0[m.index(f"{stand}.{nm}")] *= 1 + rel
    dt = 1e-4
    r = simulate(m, _steady_no_excitation(), SpeedPI(), dt=dt, duration=10 * dt, x0=x0)
    s = mill.stand(stand)
    f = r[f"{stand}.forward_slip"][0]
    dv_out = (1 + f) * s.R * tr.x[m.index(f"{stand}.omega_L")] * rel  # exit strip speed step, m/s
    lin = linearize(m, tr)
    checked = 0
    for j, g in enumerate(mill.gaps):
        if stand == g.downstream:
            dv = dv_out * s.h / s.H  # the strip enters the downstream stand at its exit speed times h/H
        elif stand == g.upstream:
            dv = -dv_out
        else:
            continue
        expected = g.E_s / g.L * dv
        sig = r[f"{g.name}.tension"]
        slope = (sig[1] - sig[0]) / dt
        # during the sample the tension's own feedback (forward slip) bends the slope by
        # A_ss dt / 2, A_ss = d(sigma')/d(sigma) from the linearization (~1e-4 here), and the stepped
        # roll already decelerates under its changed load and damping torque: for the light F4 roll
        # (J_L = 260 kg m^2) C_L dw / J_L dt / 2 ~ 0.3 % of the step.  Allow 0.5 %.
        i = m.index(f"{g.name}.tension")
        a = lin.A[i, i]
        assert abs(a) * dt < 0.01
        assert slope == pytest.approx(expected * (1 + 0.5 * a * dt), rel=5e-3), (g.name, slope, expected)
        checked += 1
    assert checked == (2 if stand == "F3" else 1)


def test_tail_out_drops_the_gap_tension_to_zero():
    m = _model("csp-f2-f4")
    sc = get_scenario("tail-out")
    r = simulate(m, sc, SpeedPI())
    g = "F2-F3"
    t = r.t
    t_in = sc.event_s - gap_transit_s(m, "F2")  # the tail enters F2's roll gap (its load ramps out to te)
    before = r[f"{g}.tension"][(t > t_in - 0.2) & (t < t_in)]
    assert np.all(before > 0.5 * m.mill.gap(g).sigma_ref)  # rolling under tension until the tail reaches F2
    # the strip-less gap relaxes its tension state with a 5 ms time constant: after 50 ms, e^-10 = 4.5e-5
    after = r[f"{g}.tension"][t >= sc.event_s + 0.05]
    assert np.max(after) < 1e-4 * m.mill.gap(g).sigma_ref
    assert np.min(r[f"{g}.tension"]) >= 0.0
    # F3 loses its back tension at once (presence gates it), and a tail-out is not a slack strip
    assert np.all(r["F3.back_tension"][t >= sc.event_s] == 0.0)
    assert r.status == "ok"



@pytest.mark.parametrize("preset, off", [("csp-f2-f4", True), ("csp-f1-f6", True), ("csp-f3", False)])
def test_tail_out_starts_without_the_tension_the_tail_has_passed(preset, off):
    """The tail passes the stands in order: where the tail-out's stand is the mill's first (F2 of
    csp-f2-f4) the stand the entry tension stands for (F1) lost the strip before the run began, so
    the entry tension is off at every sample (on csp-f1-f6 the tail leaves F2 with F1 in the mill:
    F1 empty, no entry tension either); a one-stand mill's tail-out is the entry's own event, whose
    back tension ramps out at the event."""
    m = _model(preset)
    sc = get_scenario("tail-out")
    t = sc.times(1e-3)
    P = sc.schedule(m, t)
    entry = P[m.schedule_index("entry_tension")]
    if off:
        assert np.all(entry == 0.0)
    else:
        assert entry[0] == 1.0 and entry[-1] == 0.0
        assert np.all(entry[t < sc.event_s] == 1.0)


class _SpeedTrimStep:
    """Steps one stand's speed reference by a fraction of its trim speed at ``t0`` (a test actuator)."""

    name = "speed-trim-step"
    speed_loop = True

    def __init__(self, stand, fraction, t0):
        self.stand, self.fraction, self.t0 = stand, fraction, t0

    def reset(self, ctx):
        m = ctx.model
        self.i = m.input_index(f"{self.stand}.speed_trim")
        self.u = np.zeros(m.nu)
        self.v = self.fraction * ctx.trim.x[m.index(f"{self.stand}.omega_M")]

    def __call__(self, obs):
        u = self.u.copy()
        if obs.t >= self.t0:
            u[self.i] = self.v
        return u


def test_large_speed_trim_slackens_the_strip_and_is_reported():
    # F3 runs 30 % fast from 0.5 s: it feeds strip into F3-F4 faster than F4 takes it; the loopers and
    # the tension dependence of forward slip absorb up to ~15 % (checked: 15 % leaves 22 MPa), 30 % does not
    m = _model("csp-f2-f4")
    r = simulate(m, get_scenario("steady"), _SpeedTrimStep("F3", 0.30, 0.5), duration=1.5)
    assert r.status == "strip_slack"
    slack = [e for e in r.events if e["event"] == "strip_slack"]
    assert [e["gap"] for e in slack] == ["F3-F4"]
    assert slack[0]["t"] > 0.5
    for v in r.signals.values():
        assert np.all(np.isfinite(v))
    sig = r["F3-F4.tension"]
    assert np.min(sig) == 0.0  # clipped at zero: a strip cannot push
    assert np.all(sig >= 0.0)
    # while slack the downstream stand feels no back tension
    assert np.all(r["F4.back_tension"][sig == 0.0] == 0.0)
