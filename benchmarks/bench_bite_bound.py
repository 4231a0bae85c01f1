"""How far a drive can lower a stand's head-bite impact: the bound of any motor-torque command.

csp-f2-f4 ``bite`` under ``conditions="field"`` (seed 0): the run of ``pi`` gives F4's load torque
through the bite (the rolling torque the strip puts on the roll, N m) and the drive's state before
it. On F4's linear two-mass drive train (motor ``J_M``, spindle ``K``, ``C``, roll ``J_L``, bearing
losses ``C_M``, ``C_L``, the torque loop's first-order lag ``tau_T``) driven by that load torque, a
linear programme (``scipy.optimize.linprog``, HiGHS) finds the motor-torque reference that makes
F4's largest shaft torque in ``[t_bite - 0.04 s, t_bite + 0.26 s]`` smallest when the command may
leave ``pi``'s from ``t_act`` on: within the drive's limit ``|T_ref| <= T_M_max``, its rate
``|T_ref - T_M| <= tau_T dT_M_max`` and with the motor speed within ``band`` of its reference.
Any controller that keeps to those limits and starts acting at ``t_act`` peaks at least as high
(the load torque is taken as given: its dependence on the roll speed and the tension moves it by a
few per cent; the linear model replays ``pi``'s peak to 0.1 %). The overshoot is the bound's peak
minus the steady torque after the bite of the ``pi`` run (``metrics.json``'s
``shaft_torque_overshoot_Nm``), the ratio ``pi``'s overshoot over it.

``t_act`` is given relative to the bite (``--leads`` in s before the bite; negative: after it, e.g.
-0.006 for the load cell's detection 6 ms after the bite).

``--pulse lead,on,brake`` evaluates one simple shape on the same linear drive: the two-pulse
impact-drop feedforward (``two_pulse``) added to ``pi``'s command, ``+T_M_max`` for ``on`` s from
``lead`` s before the predicted bite, then ``-T_M_max`` for ``brake`` s, with the prediction
-3..3 ms off the bite, and then in the closed loop: ``pi`` plus that feedforward on F4's torque
trim, timed on the scenario's bite -2..2 ms off (``PulseOnPI``: an experiment on what a predictor
of that accuracy is worth; no shipped design is given the bite time), without and with 1 mrad of
F4 backlash.

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_bite_bound.py [--leads=-0.006,0,0.01,0.02]
[--bands=0.05,0.10,0.15] [--pulse=0.012,0.008,0.018]``; prints one line per case and a JSON
summary (about 15 s).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import scipy.linalg as sl
from scipy.optimize import linprog

from vibctl.analysis.metrics import compute_metrics
from vibctl.controllers.baseline import SpeedPI
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller

STAND = "F4"
T_BITE_S = 1.64  # the scenario's bite (the window of the programme only; no controller is given it)
WINDOW_S = (-0.04, 0.26)  # programme window around the bite, s


def drive_matrices(s, dt):
    """Zero-order-hold model of the linear drive train, state (twist, omega_M, omega_L, T_M), inputs (T_ref, T_L)."""
    K, C, CM, CL, JM, JL, tau = s.K, s.C, s.C_M, s.C_L, s.J_M, s.J_L, s.tau_T
    A = np.array([[0, 1, -1, 0], [-K / JM, -(C + CM) / JM, C / JM, 1 / JM],
                  [K / JL, C / JL, -(C + CL) / JL, 0], [0, 0, 0, -1 / tau]])
    B = np.array([[0, 0], [0, 0], [0, -1 / JL], [1 / tau, 0]])
    M = sl.expm(np.block([[A, B], [np.zeros((2, 6))]]) * dt)
    return M[:4, :4], M[:4, 4:], np.array([K, C, -C, 0.0])


def bound(s, t, T_L, T_ref_pi, x0, t_act, band, w_ref):
    """Smallest peak shaft torque (N m) of any command equal to ``T_ref_pi`` before ``t_act`` (see module)."""
    dt = float(t[1] - t[0])
    Ad, Bd, Cs = drive_matrices(s, dt)
    N = t.size
    X_free = np.zeros((N, 4))
    G = np.zeros((N, 4, N))  # state k's response to the command of sample j < k
    x = np.array(x0, dtype=float)
    for k in range(N):
        X_free[k] = x
        x = Ad @ x + Bd[:, 1] * T_L[k]
    col = Bd[:, 0]
    for j in range(N - 1):
        g = col.copy()
        for k in range(j + 1, N):
            G[k, :, j] = g
            g = Ad @ g
    Ts_free, Gs = X_free @ Cs, np.einsum("i,kij->kj", Cs, G)
    replay = float(np.max(Ts_free + Gs @ T_ref_pi))
    rate = s.tau_T * s.dT_M_max
    rows, rhs = [], []
    for k in range(N):
        rows.append(np.r_[Gs[k], -1.0]); rhs.append(-Ts_free[k])  # shaft torque <= z
        r = np.r_[-G[k, 3], 0.0]; r[k] += 1.0  # T_ref - T_M within the rate
        rows.append(r); rhs.append(rate + X_free[k, 3])
        rows.append(-r); rhs.append(rate - X_free[k, 3])
        rows.append(np.r_[G[k, 1], 0.0]); rhs.append(w_ref * (1 + band) - X_free[k, 1])
        rows.append(np.r_[-G[k, 1], 0.0]); rhs.append(-w_ref * (1 - band) + X_free[k, 1])
    lim = s.T_M_max
    bounds = [(-lim, lim) if tk >= t_act else (T_ref_pi[k], T_ref_pi[k]) for k, tk in enumerate(t)] + [(None, None)]
    res = linprog(np.r_[np.zeros(N), 1.0], A_ub=np.array(rows), b_ub=np.array(rhs), bounds=bounds, method="highs")
    if res.status != 0:
        return replay, None
    return replay, float(res.x[-1])


def replay(s, t, T_L, T_ref, x0):
    """Peak shaft torque (N m) and motor-speed range (rad/s) of the linear drive under ``T_ref``,
    held within ``T_M_max`` and the rate ``tau_T dT_M_max`` of the motor torque."""
    Ad, Bd, Cs = drive_matrices(s, float(t[1] - t[0]))
    x = np.array(x0, dtype=float)
    Ts, W = np.zeros(t.size), np.zeros(t.size)
    rate = s.tau_T * s.dT_M_max
    for k in range(t.size):
        Ts[k], W[k] = Cs @ x, x[1]
        u = min(max(T_ref[k], -s.T_M_max, x[3] - rate), s.T_M_max, x[3] + rate)
        x = Ad @ x + Bd[:, 0] * u + Bd[:, 1] * T_L[k]
    return float(Ts.max()), float(W.min()), float(W.max())


def two_pulse(t, t_bite, lead, on, brake, amp):
    """Impact-drop feedforward (N m): ``+amp`` for ``on`` s from ``lead`` s before ``t_bite``, then
    ``-amp`` for ``brake`` s (the motor pre-accelerated before the head arrives, braked through the impact)."""
    t0 = t_bite - lead
    return amp * (((t >= t0) & (t < t0 + on)).astype(float) - ((t >= t0 + on) & (t < t0 + on + brake)).astype(float))


class PulseOnPI(SpeedPI):
    """``pi`` plus the two-pulse feedforward on ``stand``'s torque trim, timed on a given bite time
    ``t_bite`` (s): what a predictor with that timing would be worth (an experiment, no design)."""

    zero_input = False

    def __init__(self, t_bite, lead, on, brake, stand=STAND):
        self.t_bite, self.shape, self.stand = float(t_bite), (lead, on, brake), stand

    def reset(self, ctx):
        super().reset(ctx)
        self.u = np.zeros(ctx.model.nu)
        self.i = ctx.model.input_index(f"{self.stand}.torque_trim")
        self.amp = ctx.model.mill.stand(self.stand).T_M_max

    def __call__(self, obs):
        u = self.u.copy()
        u[self.i] = two_pulse(np.array([obs.t]), self.t_bite, *self.shape, self.amp)[0]
        return u


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--leads", default="-0.006,0,0.01,0.02", help="command free from this long before the bite, s")
    ap.add_argument("--bands", default="0.05,0.10,0.15", help="motor speed band, fraction of its reference")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pulse", default="0.012,0.008,0.018", help="two-pulse feedforward on pi's command: "
                    "lead, on, brake (s), amplitude T_M_max; evaluated with bite-time errors of -3..3 ms")
    a = ap.parse_args(argv)
    try:
        leads = [float(v) for v in a.leads.split(",")]
        bands = [float(v) for v in a.bands.split(",")]
    except ValueError:
        print("error: --leads and --bands take comma-separated numbers", file=sys.stderr)
        return 2
    try:
        lead_p, on_p, brake_p = (float(v) for v in a.pulse.split(","))
    except ValueError:
        print("error: --pulse takes three numbers: lead,on,brake (s)", file=sys.stderr)
        return 2
    if not (0 < lead_p <= 0.05 and 0 < on_p <= 0.05 and 0 <= brake_p <= 0.05):
        print("error: --pulse lead in (0, 0.05] s, on in (0, 0.05] s, brake in [0, 0.05] s", file=sys.stderr)
        return 2
    if any(not (-0.02 <= v <= 0.04) for v in leads) or any(not (0.0 < v <= 0.5) for v in bands):
        print("error: --leads in [-0.02, 0.04] s, --bands in (0, 0.5]", file=sys.stderr)
        return 2
    model = build_model(load_preset("csp-f2-f4"))
    c, e = make_controller("pi")
    r = simulate(model, get_scenario("bite"), c, estimator=e, seed=a.seed, conditions="field")
    w = compute_metrics(r)["windows"]["all"][STAND]
    steady = w["shaft_torque_peak_Nm"] - w["shaft_torque_overshoot_Nm"]
    sel = (r.t >= T_BITE_S + WINDOW_S[0]) & (r.t < T_BITE_S + WINDOW_S[1])
    sig = {k: np.asarray(r.signals[f"{STAND}.{k}"])[sel] for k in
           ("load_torque", "torque_ref", "twist", "omega_M", "omega_L", "motor_torque")}
    t = r.t[sel]
    x0 = [sig["twist"][0], sig["omega_M"][0], sig["omega_L"][0], sig["motor_torque"][0]]
    s = model.mill.stand(STAND)
    w_ref = float(sig["omega_M"][0])
    out = {"pi_overshoot_Nm": w["shaft_torque_overshoot_Nm"], "pi_peak_Nm": w["shaft_torque_peak_Nm"],
           "steady_after_Nm": steady, "cases": []}
    for lead in leads:
        for band in bands:
            rp, z = bound(s, t, sig["load_torque"], sig["torque_ref"], x0, T_BITE_S - lead, band, w_ref)
            case = {"lead_s": lead, "band": band, "replay_peak_Nm": rp, "bound_peak_Nm": z,
                    "bound_overshoot_Nm": None if z is None else z - steady,
                    "max_ratio": None if z is None else w["shaft_torque_overshoot_Nm"] / (z - steady)}
            out["cases"].append(case)
            print(f"lead {lead * 1e3:+5.1f} ms band {band:4.2f}: peak >= {z / 1e6:.3f} MN m, "
                  f"overshoot >= {(z - steady) / 1e6:.3f} MN m, ratio to pi <= {case['max_ratio']:.2f}"
                  if z is not None else f"lead {lead * 1e3:+5.1f} ms band {band:4.2f}: infeasible", flush=True)
    out["pulse"] = {"lead_s": lead_p, "on_s": on_p, "brake_s": brake_p, "amp_Nm": s.T_M_max, "cases": []}
    for err in (-0.003, -0.002, -0.001, 0.0, 0.001, 0.002, 0.003):
        ff = two_pulse(t, T_BITE_S + err, lead_p, on_p, brake_p, s.T_M_max)
        pk, wmin, wmax = replay(s, t, sig["load_torque"], sig["torque_ref"] + ff, x0)
        ratio = w["shaft_torque_overshoot_Nm"] / (pk - steady)
        out["pulse"]["cases"].append({"timing_error_s": err, "peak_Nm": pk, "ratio": ratio,
                                      "omega_M_min": wmin, "omega_M_max": wmax})
        print(f"two-pulse, predicted bite {err * 1e3:+4.1f} ms off: peak {pk / 1e6:.3f} MN m, ratio to pi "
              f"{ratio:.2f}, F4 motor {wmin:.2f}-{wmax:.2f} rad/s", flush=True)
    out["pulse"]["closed_loop"] = []
    for bl in (0.0, 1e-3):
        po = {f"{STAND}.backlash_rad": bl} if bl > 0 else None
        ref = compute_metrics(simulate(model, get_scenario("bite"), SpeedPI(), seed=a.seed, conditions="field",
                                       plant_overrides=po))["windows"]["all"][STAND]["shaft_torque_overshoot_Nm"]
        for err in (-0.002, -0.001, 0.0, 0.001, 0.002):
            rr = simulate(model, get_scenario("bite"), PulseOnPI(T_BITE_S + err, lead_p, on_p, brake_p), seed=a.seed,
                          conditions="field", plant_overrides=po)
            ov = compute_metrics(rr)["windows"]["all"][STAND]["shaft_torque_overshoot_Nm"]
            out["pulse"]["closed_loop"].append({"backlash_rad": bl, "timing_error_s": err, "overshoot_Nm": ov,
                                                "pi_overshoot_Nm": ref, "ratio": ref / ov, "status": rr.status})
            print(f"closed loop (pi + two-pulse, {STAND}.backlash_rad={bl:g}), bite time given {err * 1e3:+4.1f} ms "
                  f"off: overshoot {ov / 1e6:.3f} MN m against pi's {ref / 1e6:.3f}, ratio {ref / ov:.2f}, {rr.status}",
                  flush=True)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
