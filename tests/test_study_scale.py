"""Studies at scale (docs/studies.md): the typed results table and a report of 10^4 cases.

The 10^4-case table is built without simulating 10^4 runs: two real cases (``pi`` and
``lqr-drive`` on csp-f3, 0.8 s impact) give the real row of each controller, and every drawn
case gets a copy of its controller's row with its torque metrics scaled (a plant-dependent
level, and for ``lqr-drive`` a ratio that grows with the drawn stiffness factor), a few rows
ending ``strip_slack`` or raised. The rows are stored in the case store as a sweep stores them,
so :func:`run_study` computes nothing and builds, types, writes and reports the table as after a
real sweep: the code under test is the table and the report, not the simulation.
"""
from __future__ import annotations

import json
import re
import time

import numpy as np
import pytest

from vibctl.plant.presets import load_preset
from vibctl.reports.study import ALL_CASES_MAX, N_WORST, PARAMS_FOR_BOUND, REPORT_BYTES_MAX, write_study_report
from vibctl.studies.sweep import COUNT_COLUMNS, Case, run_case, run_study

N_DRAWS = 5000  # x 2 controllers = 10^4 cases
PARAMS = ("F3.K", "F3.J_L", "F3.J_M", "F3.C", "F3.mu_b", "F3.T_M_max")  # six drawn plant factors
DUR = 0.8  # s: impact at 0.5 s (as tests/test_study.py)


def _nominal(name):
    stand, key = name.split(".")
    return float(getattr(load_preset("csp-f3").stand(stand), key))


@pytest.fixture(scope="module")
def real_rows():
    """The real flat row of each controller (one simulated case each)."""
    rows = {}
    for ctrl in ("pi", "lqr-drive"):
        r = run_case(Case("csp-f3", "impact", ctrl, duration=DUR))
        assert r["status"] == "ok", r.get("error")
        rows[ctrl] = r
    return rows


def _synthetic_study(tmp, real_rows, n_draws):
    rng = np.random.default_rng(7)
    f = rng.uniform(0.85, 1.15, (n_draws, len(PARAMS)))
    nominal = [_nominal(p) for p in PARAMS]
    level = rng.lognormal(0.0, 0.2, n_draws)  # the plant's own oscillation level (pi)
    ratio = 0.15 + 0.8 * (f[:, 0] - 0.85) + 0.03 * rng.standard_normal(n_draws)
    cases, statuses = [], {"pi": {}, "lqr-drive": {}}
    (tmp / "cases").mkdir(parents=True)
    for i in range(n_draws):
        factors = tuple((p, float(f[i, j])) for j, p in enumerate(PARAMS))
        values = tuple((p, nominal[j] * f[i, j]) for j, p in enumerate(PARAMS))
        for ctrl in ("pi", "lqr-drive"):
            c = Case("csp-f3", "impact", ctrl, plant_overrides=values, duration=DUR, factors=factors, values=values)
            scale = level[i] * (ratio[i] if ctrl == "lqr-drive" else 1.0)
            row = {k: (v * scale if k.endswith("_Nm") and isinstance(v, float) else v)
                   for k, v in real_rows[ctrl].items()}
            if ctrl == "lqr-drive" and i % 100 == 3:
                row = {"status": "error", "error": "TrimError: no trim (synthetic)", "case_wall_s": 0.1}
            elif ctrl == "lqr-drive" and i % 50 == 7:
                row["status"] = "strip_slack"
            statuses[ctrl][row["status"]] = statuses[ctrl].get(row["status"], 0) + 1
            (tmp / "cases" / f"{c.key}.json").write_text(json.dumps({"key": c.key, "row": row}))
            cases.append(c)
    return cases, statuses


@pytest.fixture(scope="module")
def big(tmp_path_factory, real_rows):
    out = tmp_path_factory.mktemp("big")
    cases, statuses = _synthetic_study(out, real_rows, N_DRAWS)
    res = run_study(cases, out, report=False, progress=False)
    return out, res, statuses


def test_results_parquet_is_typed(big):
    import pandas as pd

    out, res, _ = big
    assert (res.summary["cases"], res.summary["computed"], res.summary["cached"]) == (2 * N_DRAWS, 0, 2 * N_DRAWS)
    df = pd.read_parquet(out / "results.parquet")
    assert len(df) == 2 * N_DRAWS
    cat = {c for c in df.columns if isinstance(df[c].dtype, pd.CategoricalDtype)}
    text = {"preset", "controller", "scenario", "conditions", "faults", "status", "error", "events", "command",
            "case", "plant"}
    assert text <= cat, text - cat
    assert set(df["controller"].cat.categories) == {"pi", "lqr-drive"}
    assert set(df["status"].cat.categories) == {"ok", "strip_slack", "error"}
    counts = [c for c in COUNT_COLUMNS if c in df]
    assert {"seed", "overruns", "failures", "worker_pid"} <= set(counts)
    for c in counts:
        assert df[c].dtype == "Int64", (c, df[c].dtype)
    assert df.loc[df["status"] == "error", "worker_pid"].isna().all()  # a raised case has no counts
    floats = [*PARAMS, *(f"{p}_value" for p in PARAMS), "ratio", "after.F3.shaft_torque_osc_rms_Nm",
              "all.F3.damping_ratio_est", "step_time_ms_p99", "case_wall_s"]
    for c in floats:
        assert df[c].dtype == "float64", (c, df[c].dtype)
    # every column is one of these types: no object column left
    assert all(isinstance(df[c].dtype, pd.CategoricalDtype) or df[c].dtype in ("float64", "Int64", "bool")
               for c in df.columns), {c: str(df[c].dtype) for c in df.columns if df[c].dtype == object}
    # the in-memory table is the stored one (same types, same values)
    assert dict(df.dtypes) == dict(res.table.dtypes)
    assert np.array_equal(df["ratio"].to_numpy(), res.table["ratio"].to_numpy(), equal_nan=True)


def test_report_of_10k_cases_is_aggregated_and_bounded(big, tmp_path):
    out, res, statuses = big
    path = tmp_path / "report.html"
    t0 = time.perf_counter()
    write_study_report(path, res)
    wall = time.perf_counter() - t0
    size = path.stat().st_size
    print(f"report of {len(res.table)} cases: {wall:.2f} s, {size / 1e6:.2f} MB")
    html = path.read_text()
    assert len(PARAMS) <= PARAMS_FOR_BOUND
    # the bound the report module states for this many parameters
    assert size < REPORT_BYTES_MAX, size
    # figures: the distributions, one ratio figure per drawn parameter, the pass maps; no figure per case
    assert html.count("<img") == 1 + len(PARAMS) + 1
    # tables: per-controller summary, status counts, the worst cases; never a row per case
    assert len(res.table) > ALL_CASES_MAX
    assert html.count("<tr>") <= 1 + 2 + 1 + 2 + 1 + N_WORST
    # the status count table has the stored counts
    for ctrl, st in statuses.items():
        row = re.search(rf"<tr><td>{ctrl}</td>((?:<td>[^<]*</td>)+)</tr>", html.split("Run status per controller")[1])
        assert row is not None
        cells = [int(v) for v in re.findall(r"<td>(\d+)</td>", row.group(1))]
        assert sorted(cells) == sorted([*st.values(), *([0] * (len(cells) - len(st)))]), (ctrl, cells, st)
    # the worst cases: the raised ones first, each with its command
    assert html.count("TrimError: no trim (synthetic)") >= 1
    worst = html.split("Worst cases")[1]
    assert worst.count("<li><code>vibctl simulate") == N_WORST


def test_small_study_report_lists_every_case(tmp_path, real_rows):
    """Below ALL_CASES_MAX cases the table of all cases stays (and the same figures are drawn)."""
    cases, _ = _synthetic_study(tmp_path, real_rows, 40)
    res = run_study(cases, tmp_path, progress=False)
    html = (tmp_path / "report.html").read_text()
    assert html.split("<h2>All cases</h2>")[1].count("<tr>") == 1 + 80
    assert html.count("<img") == 1 + len(PARAMS) + 1
    assert res.summary["computed"] == 0
