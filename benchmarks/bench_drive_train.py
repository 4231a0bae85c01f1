"""Unmodelled drive-train dynamics on the plant only: a second shaft mode (three inertias) and a
second-order torque loop, the drive-side ``+ekf`` designs against ``pi`` (long: not part of the test suite).

csp-f2-f4, every design on the nominal (two-inertia, first-order torque lag) model, ``conditions="field"``:

* **second shaft mode** at ``--shaft-hz`` (default 60, 90, 120 Hz) on the stands ``--stands``
  (default F3; ``F2,F3,F4``: every stand at once): an intermediate inertia ``J_S`` of ``--share``
  (default 0.1) of the motor inertia, taken out of ``J_M`` (the rigid inertia unchanged), a motor-side
  shaft ``K_S`` solved so that the three-inertia chain's upper mode lies at the frequency (on the
  stiff side of its minimum over ``K_S``: the motor against the intermediate inertia), the
  spindle stiffened to ``K K_S / (K_S - K)`` (the static stiffness unchanged: the first mode stays
  where the design has it), ``C_S`` for a damping ratio ``--shaft-zeta`` (default 0.02) of the pair;
* **second-order torque loop** at ``--torque-hz`` (default 50, 100, 200 Hz natural frequency,
  damping ``--torque-zeta`` 0.7) on the same stands.

Per case and design: the linear loop of the design on that plant (``linearize_document`` with
``plant_overrides``: the loop's mode of the option, its ``zeta``; the loop's least-damped mode above 1 Hz; the
pivot's torsional mode; the disk margin at the torque inputs), and
the nonlinear field ``tail-out`` run: F3's shaft-torque oscillation after the event as a ratio to
``pi``'s on the same plant, and the run's status.

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_drive_train.py [--stands F3] [--only shaft|torque]``;
prints one line per case and design and a JSON summary.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
from scipy.optimize import brentq

from vibctl.analysis.closed_loop import linearize_document
from vibctl.analysis.metrics import compute_metrics
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller, split_controller_list

DESIGNS = ("lqr-drive+ekf", "lqr-combined+ekf", "nmpc-drive+ekf")


def chain_frequencies_hz(J1: float, J2: float, J3: float, K12: float, K23: float) -> np.ndarray:
    """Undamped natural frequencies (Hz) of the free chain J1 -K12- J2 -K23- J3 (rigid-body 0 first)."""
    M = np.diag([J1, J2, J3])
    Kmat = np.array([[K12, -K12, 0.0], [-K12, K12 + K23, -K23], [0.0, -K23, K23]])
    w2 = np.linalg.eigvals(np.linalg.solve(M, Kmat)).real
    return np.sqrt(np.clip(np.sort(w2), 0.0, None)) / (2 * math.pi)


def second_mode_overrides(mill, stands, f_hz: float, share: float = 0.1, zeta: float = 0.02) -> dict:
    """Plant overrides giving each of ``stands`` a second shaft mode at ``f_hz`` (see the module text)."""
    ov = {}
    for name in stands:
        s = mill.stand(name)
        J_S = share * s.J_M
        J_M = s.J_M - J_S

        def upper(K_S):
            K = s.K * K_S / (K_S - s.K)
            return chain_frequencies_hz(J_M, J_S, s.J_L, K_S, K)[-1] - f_hz

        # the upper frequency has a minimum over K_S (35 Hz for F3 at share 0.1): the root on its stiff
        # side, where the second mode is the motor against the intermediate inertia
        ks = np.geomspace(1.02 * s.K, 1e12, 600)
        k_min = ks[int(np.argmin([upper(k) for k in ks]))]
        if upper(k_min) >= 0:
            raise ValueError(f"{name}: no second shaft mode as low as {f_hz:g} Hz at share {share:g}")
        K_S = brentq(upper, k_min, 1e12, xtol=1.0, rtol=1e-12)
        w2 = 2 * math.pi * f_hz
        ov.update({f"{name}.J_S": J_S, f"{name}.J_M": J_M, f"{name}.K_S": K_S,
                   f"{name}.K": s.K * K_S / (K_S - s.K), f"{name}.C_S": 2 * zeta * w2 * J_M * J_S / (J_M + J_S)})
    return ov


def torque_loop_overrides(stands, f_hz: float, zeta: float = 0.7) -> dict:
    """Plant overrides making the torque loop of each of ``stands`` a second-order lag."""
    ov = {}
    for name in stands:
        ov.update({f"{name}.torque_loop_hz": f_hz, f"{name}.torque_loop_zeta": zeta})
    return ov


def linear_figures(model, name: str, po: dict) -> dict:
    """The design's linear field loop on the plant ``po``: its drive-train modes and the pivot's torsional mode."""
    doc = linearize_document(model, "tail-out", name, 1e-3, conditions="field", plant_overrides=po)
    tors = doc.get("torsional_mode")
    if tors is None:
        marked = [m for m in doc["modes"] if m.get("torsional") and m["stand"] == model.mill.pivot]
        tors = marked[0] if marked else None
    # the least-damped mode above 1 Hz (the NMPC loop's slow 0.12 Hz pair is left out, as in docs/model.md)
    fast = [m for m in doc["modes"] if m["freq_hz"] > 1.0]
    least = min(fast, key=lambda m: m["zeta"]) if fast else None
    return {"drive_train_modes": doc["drive_train_modes"],
            "least_damped": None if least is None else {"freq_hz": least["freq_hz"], "zeta": least["zeta"]},
            "torsional_zeta": None if tors is None else tors["zeta"],
            "torsional_hz": None if tors is None else tors["freq_hz"],
            "disk_margin": (doc.get("disk_margin") or {}).get("alpha")}


def run_one(model, name: str, po: dict, seed: int):
    """F3's shaft-torque oscillation after the tail-out (N m; NaN when the run was cut before that window)
    and the run's status."""
    c, e = make_controller(name)
    r = simulate(model, get_scenario("tail-out"), c, estimator=e, seed=seed, conditions="field", plant_overrides=po)
    after = compute_metrics(r)["windows"].get("after", {}).get("F3")
    return (float("nan") if after is None else after["shaft_torque_osc_rms_Nm"]), r.status


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stands", default="F3", help="stands with the option (comma-separated; all at once)")
    ap.add_argument("--shaft-hz", default="60,90,120", help="second shaft mode frequencies, Hz")
    ap.add_argument("--share", type=float, default=0.1, help="intermediate inertia as a share of J_M")
    ap.add_argument("--shaft-zeta", type=float, default=0.02, help="damping ratio of the motor-side shaft pair")
    ap.add_argument("--torque-hz", default="50,100,200", help="second-order torque loop natural frequencies, Hz")
    ap.add_argument("--torque-zeta", type=float, default=0.7)
    ap.add_argument("--only", choices=("shaft", "torque"), default=None)
    ap.add_argument("--designs", default=",".join(DESIGNS))
    a = ap.parse_args(argv)
    mill = load_preset("csp-f2-f4")
    model = build_model(mill)
    stands = [s for s in a.stands.split(",") if s]
    cases = []
    if a.only != "torque":
        cases += [("shaft", float(f), second_mode_overrides(mill, stands, float(f), a.share, a.shaft_zeta))
                  for f in a.shaft_hz.split(",")]
    if a.only != "shaft":
        cases += [("torque_loop", float(f), torque_loop_overrides(stands, float(f), a.torque_zeta))
                  for f in a.torque_hz.split(",")]
    out = []
    for kind, f, po in cases:
        t0 = time.perf_counter()
        osc_pi, st_pi = run_one(model, "pi", po, a.seed)
        lf = linear_figures(model, "pi", po)
        mode = next((m for m in lf["drive_train_modes"] if m["kind"] == kind), None)
        pm = "-" if mode is None else f"{mode['freq_hz']:.1f} Hz zeta {mode['zeta']:.4f}"
        print(f"{kind} {f:g} Hz on {a.stands}  pi: {osc_pi / 1e3:.1f} kN m, {st_pi}; plant mode {pm} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
        out.append({"kind": kind, "f_hz": f, "stands": stands, "controller": "pi", "osc_after_Nm": osc_pi,
                    "ratio": 1.0, "status": st_pi, **lf})
        for name in split_controller_list(a.designs):
            t0 = time.perf_counter()
            osc, st = run_one(model, name, po, a.seed)
            lf = linear_figures(model, name, po)
            ms = [m for m in lf["drive_train_modes"] if m["kind"] == kind]
            zs = ", ".join(f"{m['stand']} {m['freq_hz']:.1f} Hz zeta {m['zeta']:.4f}" for m in ms) or "-"
            ld = lf["least_damped"]
            print(f"{kind} {f:g} Hz on {a.stands}  {name}: ratio {osc / osc_pi:.3f}, {st}; loop mode {zs}; "
                  f"least damped {ld['freq_hz']:.1f} Hz zeta {ld['zeta']:.4f}; "
                  f"torsional zeta {lf['torsional_zeta']}; disk margin {lf['disk_margin']} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
            out.append({"kind": kind, "f_hz": f, "stands": stands, "controller": name, "osc_after_Nm": osc,
                        "ratio": osc / osc_pi, "status": st, **lf})
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
