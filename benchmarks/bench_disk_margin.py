"""Disk margins of the linear loops at the drives' torque inputs (``vibctl linearize --json``'s
``disk_margin``).

csp-f2-f4, the drive-side output-feedback designs under ``conditions="field"`` (and the
``lqr-drive+ekf`` without the delays and the state-feedback ``lqr-drive`` under ideal conditions for comparison), at the first sample of
``steady`` and of ``tail-out`` and after the tail-out (``--at`` the scenario's end).  ``nmpc-drive+ekf``'s
loop is its fast-path gain at the trim with the estimator and both delays, broken at F3's torque
input, its margin taken above 1 Hz (``vibctl.analysis.closed_loop.nmpc_input_disk_margin``).

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_disk_margin.py``; prints one line per loop and
a JSON summary.
"""
from __future__ import annotations

import json
import sys
import time

from vibctl.analysis.closed_loop import linearize_document
from vibctl.loop.scenarios import get_scenario
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset

CASES = (("lqr-drive+ekf", "field"), ("lqr-combined+ekf", "field"), ("nmpc-drive+ekf", "field"), ("lqr-drive+ekf", "ideal"),
         ("lqr-drive", "ideal"))


def main() -> int:
    model = build_model(load_preset("csp-f2-f4"))
    sc = get_scenario("tail-out")
    points = (("steady", None), ("tail-out", None), ("tail-out", sc.t_start + sc.duration))
    out = []
    for spec, cond in CASES:
        for scen, at in points:
            t0 = time.perf_counter()
            dm = linearize_document(model, scen, spec, at=at, conditions=cond)["disk_margin"]
            laat = {k: round(v["alpha"], 3) for k, v in dm.get("loop_at_a_time", {}).items()}
            print(f"{spec} {cond} {scen}@{at}: alpha {dm['alpha']:.3f} at {dm['freq_hz']:.2f} Hz "
                  f"(+-{dm['gain_margin_db']:.2f} dB, +-{dm['phase_margin_deg']:.1f} deg); loop at a time {laat} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
            out.append({"controller": spec, "conditions": cond, "scenario": scen, "at_s": at, **dm})
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
