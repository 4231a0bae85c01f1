"""The case store and the table of a study: each finished case as ``DIR/cases/<hash>.json``
(:func:`case_doc`, :func:`load_case`: a damaged entry is computed again), :class:`StudyResult`, the
table of the rows with the ratios to the baseline and its column types (:func:`study_table`,
:func:`typed_table`), and the files ``results.parquet``, ``results.csv``, ``summary.json`` and
``report.html`` (:func:`write_outputs`).
"""
from __future__ import annotations

import io as _io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vibctl.io import to_jsonable, write_atomic, write_json, write_text
from vibctl.reports.study import write_study_report
from vibctl.studies.cases import Case, case_command

__all__ = ["StudyResult", "typed_table", "study_table", "case_doc", "load_case", "store_case", "write_outputs", "HEADLINE",
           "COUNT_COLUMNS"]

HEADLINE = "shaft_torque_osc_rms_Nm"  # the metric the ratio to the baseline is taken of
# the table's count columns: nullable integers (``Int64``: a case that raised has none)
COUNT_COLUMNS = ("seed", "overruns", "failures", "controller_failures", "fallbacks", "estimator_restarts",
                 "rejected_measurements", "worker_pid")


def case_doc(case: Case, row: dict) -> dict:
    """The stored document of ``case`` and its ``row``: ``{"key", "case", "factors", "values", "row"}``."""
    return {"key": case.key, "case": case.identity(), "factors": [list(p) for p in case.factors],
            "values": [list(p) for p in case.values], "row": row}


def store_case(case_dir: Path, case: Case, row: dict) -> None:
    """Store ``case`` and its ``row`` atomically as ``case_dir/<key>.json`` (one line: the compact JSON
    is written by the C encoder, about 5x faster than an indented one, for 10^4 cases a study)."""
    write_text(case_dir / f"{case.key}.json", json.dumps(to_jsonable(case_doc(case, row)), allow_nan=False) + "\n")


def load_case(path: Path) -> dict | None:
    """A stored case document, or None where there is none or it is damaged."""
    try:
        doc = json.loads(path.read_text())
        return doc if isinstance(doc, dict) and isinstance(doc.get("row"), dict) else None
    except (OSError, ValueError):
        return None  # a damaged entry is recomputed


@dataclass
class StudyResult:
    """A finished study: the table (pandas DataFrame, one row per case) and the bookkeeping."""

    table: object
    summary: dict
    out: Path | None
    cases: list

    def worst(self, n: int = 5):
        """The ``n`` worst rows (baseline rows left out): errors first, then the other non-``ok``
        statuses, then by ``ratio`` (descending)."""
        df = self.table.copy()
        base = self.summary.get("baseline")
        if base is not None and (df["controller"] != base).any():
            df = df[df["controller"] != base]
        df["_bad"] = (df["status"] != "ok").astype(int) + (df["status"] == "error").astype(int)
        sort = ["_bad", "ratio"] if "ratio" in df else ["_bad"]
        return df.sort_values(sort, ascending=False, na_position="last").drop(columns="_bad").head(n)


def study_table(cases: list[Case], rows: dict, baseline: str | None, pivot: str):
    """The table of the cases' rows (:func:`typed_table`), with the ratios to ``baseline`` on the same plant."""
    import pandas as pd  # deferred: pandas (~0.7 s) only for tables

    recs = []
    for c in cases:
        r = dict(rows[c.key])
        rec = {}
        for (name, f), (_, v) in zip(c.factors, c.values):
            rec[name] = f
            rec[f"{name}_value"] = v
        rec.update(preset=c.preset, controller=c.controller, scenario=c.scenario_name, conditions=c.conditions,
                   faults=";".join(c.faults), seed=c.seed, status=r.pop("status"), error=r.pop("error", ""))
        rec.update(r)
        rec["case"] = c.key
        rec["plant"] = c.plant_key
        rec["command"] = case_command(c)
        recs.append(rec)
    df = pd.DataFrame.from_records(recs)
    if "error" in df:
        df["error"] = df["error"].fillna("")
    df["ratio"] = np.nan
    if baseline is not None and len(df):
        ratio_cols = [c for c in df.columns if c.endswith(f".{pivot}.{HEADLINE}")]
        base = df[df["controller"] == baseline].set_index("plant")
        for col in ratio_cols:
            w = col.split(".")[0]
            b = df["plant"].map(base[col]) if col in base else np.nan
            df[f"{w}.{pivot}.osc_ratio"] = df[col] / b
        head = f"after.{pivot}.osc_ratio" if f"after.{pivot}.osc_ratio" in df else f"all.{pivot}.osc_ratio"
        if head in df:
            df["ratio"] = df[head]
    return typed_table(df)


def typed_table(df):
    """The study table with its column types fixed (as stored in ``results.parquet``).

    Every text column (names, statuses, labels, commands, hashes) becomes a ``category``; the
    count columns (:data:`COUNT_COLUMNS`, and any other column of whole numbers that came in as
    integers) nullable ``Int64``; every other numeric column ``float64``.

    Parameters
    ----------
    df : pandas.DataFrame, one row per case.

    Returns
    -------
    pandas.DataFrame
        A new frame, the same columns and rows.
    """
    import pandas as pd  # deferred: pandas (~0.7 s) only for tables

    out = {}
    for name in df.columns:
        col = df[name]
        if isinstance(col.dtype, pd.CategoricalDtype):
            out[name] = col
            continue
        vals = col.dropna()
        if name in COUNT_COLUMNS or pd.api.types.is_integer_dtype(col.dtype):
            num = pd.to_numeric(col, errors="coerce")
            whole = vals.empty or bool(np.all(np.mod(num.dropna().to_numpy(float), 1.0) == 0.0))
            out[name] = num.astype("Int64") if whole and num.notna().sum() == len(vals) else num.astype("float64")
        elif pd.api.types.is_bool_dtype(col.dtype):
            out[name] = col
        elif pd.api.types.is_numeric_dtype(col.dtype):
            out[name] = col.astype("float64")
        elif len(vals) and all(isinstance(v, str) for v in vals):
            out[name] = col.astype("category")
        elif len(vals) and all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
                               for v in vals):
            out[name] = pd.to_numeric(col).astype("float64")
        elif not len(vals):  # a column no case filled: numbers missing
            out[name] = pd.Series(np.nan, index=col.index, dtype="float64")
        else:
            out[name] = col
    return pd.DataFrame(out, index=df.index)


def write_outputs(res: StudyResult, report: bool) -> None:
    """``results.parquet``, ``results.csv``, ``summary.json`` (and ``report.html``) into ``res.out``."""
    out = res.out
    df = res.table

    def parquet(fh):
        buf = _io.BytesIO()
        df.to_parquet(buf, index=False)
        fh.write(buf.getvalue())

    write_atomic(out / "results.parquet", parquet)
    write_atomic(out / "results.csv", lambda fh: fh.write(df.to_csv(index=False).encode()))
    write_json(out / "summary.json", res.summary)
    if report:
        write_study_report(out / "report.html", res)
