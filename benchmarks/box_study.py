"""Monte Carlo over the uncertainty box of the shipped mill, every output-feedback (+ekf) design.

    python benchmarks/box_study.py --draws N [--workers W] [--designs D1,D2] [--seed S] --out DIR

Preset ``csp-f2-f4``, scenario ``tail-out``, ``--conditions field``. Every draw is one plant (and one
torque-reading gain error) drawn from :data:`BOX`; on it run ``pi`` and each design of ``--designs``
(default :data:`DESIGNS`), the ratio of F3's shaft-torque oscillation after the event to ``pi``'s on
the same drawn plant (the study's ``ratio``). The box and the reasons for its ranges are in
docs/robustness.md. The study is ``vibctl sweep`` with the draws of :func:`box_draws`:

    vibctl sweep --preset csp-f2-f4 --scenario tail-out --conditions field \\
        --controllers pi,lqr-drive+ekf,... --draw F3.K=uniform:0.85:1.15 ... --draws N --out DIR

Written: the study's ``DIR/results.*``, ``summary.json``, ``report.html`` and ``DIR/box.json``
(per design: draws, share ``ok``, worst and median ratio, draws above :data:`PASS_RATIO`, the
worst draws with the command reproducing each). With ``--package-data`` also the short summary
the comparison report shows beside the ratios (:func:`package_summary`, written to
:data:`PACKAGE_DATA`, ``vibctl/reports/data/box_results.json``: per design the share ``ok``, the
worst ratio and its draw's command, with the date, commit, draws and seed of the study);
``--merge-package-data`` replaces only the designs of this study in that summary (the same box:
preset, draws, seed), each design's row then naming the commit, date and command it comes from. Exit
status 1 when a drive-side design (:data:`DRIVE_SIDE`) ends not ``ok`` or above
:data:`PASS_RATIO` in some draw.
"""
from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
from pathlib import Path

import numpy as np

from vibctl.plant.params import ParameterError
from vibctl.registry import split_controller_list
from vibctl.studies.sweep import StudySpec, build_cases, parse_draw, run_study

PRESET, SCENARIO, CONDITIONS = "csp-f2-f4", "tail-out", "field"
DESIGNS = ("lqr-drive+ekf", "lqr-combined+ekf", "nmpc-drive+ekf", "lqr-tension+ekf", "nmpc-tension+ekf")
DRIVE_SIDE = ("lqr-drive+ekf", "lqr-combined+ekf", "nmpc-drive+ekf")
PACKAGE_DATA = Path(__file__).resolve().parents[1] / "vibctl" / "reports" / "data" / "box_results.json"
PASS_RATIO = 0.5  # a design passes a draw: status ok and at most this ratio to pi (docs/targets.md)
# the uncertainty box: NAME -> (draw spec, why that range); docs/robustness.md holds the same table
BOX = {
    "F3.K": ("uniform:0.85:1.15", "spindle stiffness: FE / maker's figure vs coupling wear and play"),
    "F3.J_L": ("uniform:0.85:1.15", "roll-side inertia: work-roll diameter over the campaign, roll change"),
    "F3.C": ("loguniform:0.5:2", "spindle damping: the least known parameter, known to a factor of 2"),
    "F2-F3.E_s": ("uniform:0.5:1.5", "effective strip modulus of the gap: strip temperature, grade, width"),
    "F3-F4.E_s": ("uniform:0.5:1.5", "effective strip modulus of the gap: strip temperature, grade, width"),
    "F3.mu_b": ("uniform:0.5:1.5", "friction-law slope: lubrication, roll wear, scale"),
    "sensor.torque_gain_error": ("uniform:-0.05:0.05", "torque-from-current model: flux and temperature "
                                 "error, +-5 % (every drive's motor-torque reading)"),
    "tau_T": ("uniform:0.67:1.67", "current-loop time constant of every drive: converter tuning, "
              "2-5 ms around the nominal 3 ms"),
}


def box_draws():
    """The :class:`~vibctl.studies.sweep.Draw` list of :data:`BOX`."""
    return [parse_draw(f"{n}={spec}") for n, (spec, _) in BOX.items()]


def box_spec(n_draws: int, designs=DESIGNS, seed: int = 0, duration: float | None = None) -> StudySpec:
    """The study: ``pi`` and ``designs`` on ``n_draws`` plants drawn from :data:`BOX` with ``seed``."""
    return StudySpec(PRESET, SCENARIO, ["pi", *designs], draws=box_draws(), n_draws=n_draws, seed=seed,
                     conditions=CONDITIONS, duration=duration)


def summarize(res, n_worst: int = 5) -> dict:
    """Per design: draws, share ``ok``, worst / median ratio to pi, draws above :data:`PASS_RATIO`,
    the worst draws (not ``ok`` first, then by ratio) with their drawn values and commands."""
    df = res.table
    per = {}
    names = list(BOX)
    for d, g in df[df["controller"] != "pi"].groupby("controller", sort=False, observed=True):
        r = g["ratio"].astype(float)
        bad = (g["status"] != "ok") | ~(r <= PASS_RATIO)
        w = g.assign(_bad=(g["status"] != "ok").astype(int)).sort_values(["_bad", "ratio"], ascending=False,
                                                                        na_position="first")
        per[str(d)] = {
            "draws": int(len(g)),
            "ok_share": float((g["status"] == "ok").mean()),
            "ratio_worst": float(r.max()) if r.notna().any() else None,
            "ratio_median": float(r.median()) if r.notna().any() else None,
            "above_pass_ratio": int((r > PASS_RATIO).sum()),
            "failed_draws": int(bad.sum()),
            "worst": [{"status": str(row["status"]), "ratio": float(row["ratio"]),
                       "draw": {n: float(row[n]) for n in names}, "command": str(row["command"])}
                      for _, row in w.head(n_worst).iterrows()],
        }
    return {"preset": PRESET, "scenario": SCENARIO, "conditions": CONDITIONS, "pass_ratio": PASS_RATIO,
            "box": {n: {"draw": s, "why": why} for n, (s, why) in BOX.items()}, "designs": per,
            "summary": res.summary}


def _commit() -> str:
    """The repository's commit (``git rev-parse --short HEAD``, ``+dirty`` with local changes), else ``"unknown"``."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def package_summary(doc: dict, n_draws: int, seed: int, commit: str, date: str) -> dict:
    """The short box summary the comparison report shows (:data:`PACKAGE_DATA`).

    Per design of ``doc`` (:func:`summarize`): draws, share ``ok``, worst ratio to ``pi``, draws
    failed, and the worst draw (status, ratio, the ``vibctl simulate`` command); with the study's
    ``n_draws``, ``seed``, the ``commit`` and ``date`` (ISO, UTC) it was run on.
    """
    designs = {}
    for d, v in doc["designs"].items():
        w = v["worst"][0] if v["worst"] else None
        designs[d] = {"draws": v["draws"], "ok_share": v["ok_share"], "ratio_worst": v["ratio_worst"],
                      "ratio_median": v["ratio_median"], "failed_draws": v["failed_draws"],
                      "worst": None if w is None else {"status": w["status"], "ratio": w["ratio"],
                                                       "command": w["command"]}}
    return {"preset": doc["preset"], "scenario": doc["scenario"], "conditions": doc["conditions"],
            "pass_ratio": doc["pass_ratio"], "draws": int(n_draws), "seed": int(seed), "commit": commit,
            "date": date, "command": f"python benchmarks/box_study.py --draws {n_draws} --seed {seed} "
                                     f"--designs {','.join(doc['designs'])} --package-data --out DIR",
            "designs": designs}


def merge_package_summary(old: dict | None, new: dict) -> dict:
    """``new``'s designs replacing theirs in ``old`` (a summary of the same box: preset, scenario,
    conditions, draws, seed), the others kept; every design row then names the ``commit``, ``date``
    and ``command`` of the study it comes from. ``old`` None or of another box: ``new``."""
    same = old is not None and all(old.get(k) == new[k] for k in
                                   ("preset", "scenario", "conditions", "pass_ratio", "draws", "seed"))
    if not same:
        return new
    out = dict(old)
    designs = {}
    for d, v in old["designs"].items():
        designs[d] = {**v, **{k: v.get(k, old[k]) for k in ("commit", "date", "command")}}
    for d, v in new["designs"].items():
        designs[d] = {**v, "commit": new["commit"], "date": new["date"], "command": new["command"]}
    out["designs"] = designs
    out["commit"], out["date"] = new["commit"], new["date"]
    out["command"] = "per design (each row's command)"
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--draws", type=int, default=500)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--designs", default=",".join(DESIGNS))
    ap.add_argument("--package-data", action="store_true",
                    help=f"also write the report's box summary {PACKAGE_DATA.relative_to(PACKAGE_DATA.parents[3])}")
    ap.add_argument("--merge-package-data", action="store_true",
                    help="as --package-data, replacing only this study's designs in the summary (the same box)")
    a = ap.parse_args(argv)
    try:
        designs = split_controller_list(a.designs)  # a spec's own settings may hold commas
        cases = build_cases(box_spec(a.draws, designs, a.seed))
        res = run_study(cases, a.out, workers=a.workers, baseline="pi")
    except ParameterError as e:
        print(f"box_study: {e}", file=sys.stderr)
        return 2
    doc = summarize(res)
    from vibctl.io import write_json

    write_json(Path(a.out) / "box.json", doc)
    if a.package_data or a.merge_package_data:
        import json

        date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d")
        summary = package_summary(doc, a.draws, a.seed, _commit(), date)
        if a.merge_package_data and PACKAGE_DATA.is_file():
            summary = merge_package_summary(json.loads(PACKAGE_DATA.read_text(encoding="utf-8")), summary)
        write_json(PACKAGE_DATA, summary)
    print(f"{'design':20s} {'draws':>5s} {'ok':>6s} {'worst':>7s} {'median':>7s} {'>0.5':>5s}")
    for d, v in doc["designs"].items():
        fmt = lambda x: "–" if x is None or not np.isfinite(x) else f"{x:.3f}"  # noqa: E731
        print(f"{d:20s} {v['draws']:5d} {v['ok_share']:6.1%} {fmt(v['ratio_worst']):>7s} "
              f"{fmt(v['ratio_median']):>7s} {v['above_pass_ratio']:5d}")
    for d, v in doc["designs"].items():
        for w in v["worst"][:3]:
            print(f"{d} {w['status']} ratio {w['ratio']:.3f}: {w['command']}")
    failed = sum(v["failed_draws"] for d, v in doc["designs"].items() if d.split(":", 1)[0] in DRIVE_SIDE)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
