"""F4's head-bite impact with the head-bite feedforward: the drive-side designs against ``pi``.

csp-f2-f4 ``bite`` under ``conditions="field"``: F4's ``shaft_torque_overshoot_Nm``
(``metrics.json``, window ``all``) of ``pi`` and of each drive-side design without and with
the feedforward (``bite.on=0`` / ``bite.on=1``, :mod:`vibctl.controllers.bite`; on by default), the ratio ``pi``'s over the design's, per seed and
with and without spindle backlash on F4's plant (``--plant-set F4.backlash_rad=...``); the timing
sensitivity: the feedforward's prediction shifted by ``--shifts`` (``bite.shift_s``); and the
prediction's error against the plant's bite (the scenario's, 1.64 s) for each tracking start
(``bite.source``: the upstream load cell or hot-metal detector) and speed (``bite.speed``), taken
from ``pi`` composed with the feedforward (the prediction is frozen before the pulse acts).

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_bite_ff.py [--seeds=0,1,2]
[--backlash=0,0.001] [--shifts=-0.005,0.005] [--designs=lqr-drive+ekf,lqr-combined+ekf,nmpc-drive+ekf]``;
prints one line per run and a JSON summary (about 5 min with the defaults).
"""
from __future__ import annotations

import argparse
import json
import sys

from vibctl.analysis.metrics import compute_metrics
from vibctl.controllers.bite import BiteFeedforward, BiteSettings
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller

STAND = "F4"
DESIGNS = "lqr-drive+ekf,lqr-combined+ekf,nmpc-drive+ekf"


def overshoot(model, spec, seed, backlash):
    """F4's overshoot (N m), the run's status and the controller of one field ``bite`` run of ``spec``."""
    c, e = make_controller(spec)
    po = {f"{STAND}.backlash_rad": backlash} if backlash > 0 else None
    r = simulate(model, get_scenario("bite"), c, estimator=e, seed=seed, conditions="field", plant_overrides=po)
    return compute_metrics(r)["windows"]["all"][STAND]["shaft_torque_overshoot_Nm"], r.status, c


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--backlash", default="0,0.001", help="F4 spindle backlash of the plant, rad")
    ap.add_argument("--shifts", default="-0.005,0.005", help="prediction shifts for the timing sensitivity, s")
    ap.add_argument("--designs", default=DESIGNS)
    a = ap.parse_args(argv)
    try:
        seeds = [int(v) for v in a.seeds.split(",")]
        backlash = [float(v) for v in a.backlash.split(",")]
        shifts = [float(v) for v in a.shifts.split(",") if v.strip()]
    except ValueError:
        print("error: --seeds takes integers, --backlash and --shifts numbers, comma-separated", file=sys.stderr)
        return 2
    if any(not (0.0 <= b <= 0.01) for b in backlash) or any(not (-0.02 <= s <= 0.02) for s in shifts) \
            or any(s < 0 for s in seeds):
        print("error: --backlash in [0, 0.01] rad, --shifts in [-0.02, 0.02] s, --seeds >= 0", file=sys.stderr)
        return 2
    designs = [d.strip() for d in a.designs.split(",") if d.strip()]
    model = build_model(load_preset("csp-f2-f4"))
    t_bite = get_scenario("bite").events[0].t
    out = {"runs": [], "prediction": []}
    for seed in seeds:
        for src in ("load_cell", "hmd"):
            for speed in ("reference", "measured"):
                c, e = make_controller("pi")
                c = BiteFeedforward(c, BiteSettings(on=True, source=src, speed=speed))
                simulate(model, get_scenario("bite"), c, estimator=e, seed=seed, conditions="field")
                tp = c.predictions[STAND]["t_pred"]
                out["prediction"].append({"seed": seed, "source": src, "speed": speed, "t_pred_s": tp,
                                          "error_s": tp - t_bite})
                print(f"seed {seed} prediction ({src}, {speed} speed): {tp:.4f} s, error {(tp - t_bite) * 1e3:+.1f} ms",
                      flush=True)
        for bl in backlash:
            ref, _, _ = overshoot(model, "pi", seed, bl)
            for d in designs:
                cases = [(f"{d}:bite.on=0", 0.0), (f"{d}:bite.on=1", 0.0)] + [(f"{d}:bite.on=1,bite.shift_s={s:g}", s) for s in shifts]
                for spec, shift in cases:
                    ov, status, _ = overshoot(model, spec, seed, bl)
                    row = {"seed": seed, "backlash_rad": bl, "design": d, "spec": spec, "shift_s": shift,
                           "feedforward": ":bite.on=1" in spec, "overshoot_Nm": ov, "pi_overshoot_Nm": ref,
                           "ratio": ref / ov, "status": status}
                    out["runs"].append(row)
                    print(f"seed {seed} backlash {bl:g} rad {spec}: F4 overshoot {ov / 1e6:.3f} MN m, pi's "
                          f"{ref / 1e6:.3f}, ratio {ref / ov:.2f}, {status}", flush=True)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
