"""Measured records in and out: :class:`Record`, :func:`load` (CSV or Parquet), :func:`write_record`.

A record is what a mill's data acquisition wrote: a time column ``t`` in s and one column per
channel, named as vibctl signals (``F3.omega_M``, ``F3.motor_torque``, ``F2-F3.tension``,
``F3.shaft_torque`` for a strain gauge, ...) in SI units.  A column map renames a user's columns
and scales their units (``Drehzahl_F3=F3.omega_M*0.10472``: rpm to rad/s).  :func:`load` checks
the file and names the file and the column in one line for anything it refuses
(:class:`RecordError`); runs of missing values are a :class:`RecordWarning`, not an error.

Nothing here imports CasADi: the units check against a preset loads the plant only when asked.
"""
from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import numpy as np

from vibctl.io import write_atomic
from vibctl.plant.params import ParameterError

__all__ = ["Record", "RecordError", "RecordWarning", "load", "parse_map", "write_record", "RECORD_FORMATS",
           "UNIFORM_TOLERANCE"]

RECORD_FORMATS = (".csv", ".parquet")
UNIFORM_TOLERANCE = 0.01  # a time step may differ from the median step by this fraction
CSV_FORMAT = "%.10g"  # the precision of a written CSV record
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*(-[A-Za-z][A-Za-z0-9_]*)?\.[A-Za-z_][A-Za-z0-9_]*$")
_NAN_RUNS_SHOWN = 5  # per channel in the warning


class RecordError(ParameterError):
    """A record file refused by :func:`load`: one line naming the file and the column."""


class RecordWarning(UserWarning):
    """Something a record holds that is not an error (runs of missing values, ignored columns)."""


@dataclass(frozen=True)
class Record:
    """A measured (or simulated) record: sample times and named channels in SI units.

    Attributes
    ----------
    t : numpy.ndarray
        Sample times, s (increasing, uniform within :data:`UNIFORM_TOLERANCE`); read-only.
    signals : Mapping[str, numpy.ndarray]
        Channel name (``STAND.SIGNAL`` / ``GAP.SIGNAL``) to values per sample (NaN: missing); read-only.
    dt : float
        The sample time, s (the median step of ``t``).
    source : str
        The file it was read from ("" for one made in memory).
    map : tuple of (column, name, scale)
        The column map applied (the file's column, the channel it became, the factor applied).
    meta : Mapping[str, str]
        A Parquet file's ``vibctl.*`` metadata (a simulated record's preset, scenario, controller, ...).
    """

    t: np.ndarray
    signals: Mapping[str, np.ndarray]
    dt: float
    source: str = ""
    map: tuple = ()
    meta: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self):
        t = np.array(self.t, dtype=float)
        t.setflags(write=False)
        sig = {}
        for k, v in self.signals.items():
            a = np.array(v, dtype=float)
            if a.shape != t.shape:
                raise RecordError(f"{self.source or 'record'}: channel {k} has {a.size} samples, t has {t.size}")
            a.setflags(write=False)
            sig[str(k)] = a
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "signals", MappingProxyType(sig))
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "map", tuple(self.map))
        object.__setattr__(self, "meta", MappingProxyType(dict(self.meta)))

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.signals[name]
        except KeyError:
            raise KeyError(f"no channel {name!r} in {self.source or 'the record'}; have "
                           f"{', '.join(self.signals)}") from None

    @property
    def names(self) -> tuple[str, ...]:
        """The channel names, in the file's order."""
        return tuple(self.signals)

    @property
    def duration(self) -> float:
        """Time from the first to the last sample, s."""
        return float(self.t[-1] - self.t[0]) if self.t.size else 0.0

    def to_dataframe(self):
        """The record as a pandas DataFrame: column ``t`` (s), then the channels."""
        import pandas as pd  # deferred: pandas (~0.7 s) only for tables

        df = pd.DataFrame({k: np.array(v) for k, v in self.signals.items()})
        df.insert(0, "t", np.array(self.t))
        return df


# --- the column map --------------------------------------------------------------------------

def parse_map(items) -> tuple[tuple[str, str, float], ...]:
    """The column map as ``(column, name, scale)`` triples.

    Parameters
    ----------
    items : None, a dict ``COLUMN -> "NAME[*SCALE]"`` (or ``COLUMN -> (NAME, SCALE)``), or an
        iterable of ``"COLUMN=NAME[*SCALE]"`` strings (the command line's ``--map``).

    Examples
    --------
    >>> parse_map(["Drehzahl_F3=F3.omega_M*0.10472"])
    (('Drehzahl_F3', 'F3.omega_M', 0.10472),)
    >>> parse_map({"time_ms": "t*1e-3"})
    (('time_ms', 't', 0.001),)
    """
    if items is None:
        return ()
    if isinstance(items, str):
        items = [items]
    if isinstance(items, Mapping):
        pairs = [(str(c), v) for c, v in items.items()]
    else:
        pairs = []
        for it in items:
            if isinstance(it, (tuple, list)) and len(it) == 3:  # an applied map, as a Record holds it
                pairs.append((str(it[0]), (it[1], it[2])))
                continue
            col, eq, target = str(it).rpartition("=")
            if not eq or not col.strip():
                raise RecordError(f"--map {it!r}: expected COLUMN=NAME[*SCALE], e.g. Drehzahl_F3=F3.omega_M*0.10472")
            pairs.append((col.strip(), target))
    out, seen = [], {}
    for col, target in pairs:
        if isinstance(target, (tuple, list)):
            name, scale = str(target[0]), target[1]
        else:
            name, star, sc = str(target).partition("*")
            scale = sc if star else 1.0
        name = name.strip()
        try:
            scale = float(scale)
        except (TypeError, ValueError):
            raise RecordError(f"--map {col}={target}: scale {scale!r} is not a number") from None
        if not (math.isfinite(scale) and scale != 0.0):
            raise RecordError(f"--map {col}={target}: scale {scale!r} must be finite and not 0")
        if name != "t" and not _NAME.match(name):
            raise RecordError(f"--map {col}={target}: {name!r} is not a vibctl signal name "
                              "(t, STAND.SIGNAL or GAP.SIGNAL, e.g. F3.omega_M, F2-F3.tension)")
        if col in seen:
            raise RecordError(f"--map: column {col!r} is mapped twice")
        if name in seen.values():
            raise RecordError(f"--map: two columns are mapped to {name}")
        seen[col] = name
        out.append((col, name, scale))
    return tuple(out)


# --- reading ---------------------------------------------------------------------------------

def _read_columns(path: Path) -> tuple[dict, dict]:
    """``column -> raw values`` (numpy arrays, any dtype) and the file's metadata."""
    suffix = path.suffix.lower()
    if suffix not in RECORD_FORMATS:
        raise RecordError(f"{path}: unknown record format {path.suffix or '(no suffix)'!r}; "
                          f"valid: {', '.join(RECORD_FORMATS)}")
    if not path.is_file():
        raise RecordError(f"{path}: no such file")
    if suffix == ".parquet":
        import pyarrow as pa  # deferred: pyarrow only for Parquet records
        import pyarrow.parquet as pq  # deferred: as above

        try:
            table = pq.read_table(path)
        except (pa.ArrowException, OSError, ValueError) as e:
            raise RecordError(f"{path}: not a readable Parquet file ({_first_line(e)})") from None
        meta = {k.decode(errors="replace"): v.decode(errors="replace")
                for k, v in (table.schema.metadata or {}).items() if k.startswith(b"vibctl.")}
        cols = {}
        for name in table.column_names:
            col = table.column(name)
            try:
                cols[name] = col.to_numpy(zero_copy_only=False)
            except (pa.ArrowException, ValueError) as e:
                raise RecordError(f"{path}: column {name!r} cannot be read ({_first_line(e)})") from None
        return cols, meta
    import pandas as pd  # deferred: pandas only for CSV records

    sep, decimal = _separator(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", pd.errors.ParserWarning)  # more fields in a row than the header
            df = pd.read_csv(path, encoding="utf-8", skipinitialspace=True, comment="#", index_col=False,
                             sep=sep, decimal=decimal)
    except pd.errors.ParserWarning:
        raise RecordError(f"{path}: not a CSV table (a row has more fields than the header)") from None
    except UnicodeDecodeError as e:
        raise RecordError(f"{path}: not a UTF-8 text file (byte 0x{e.object[e.start]:02x} at offset {e.start}); "
                          "save the CSV as UTF-8") from None
    except pd.errors.EmptyDataError:
        raise RecordError(f"{path}: empty file; expected a CSV header t,NAME,... and one row per sample") from None
    except (pd.errors.ParserError, ValueError) as e:
        raise RecordError(f"{path}: not a CSV table ({_first_line(e)})") from None
    if any(str(c).startswith("Unnamed:") for c in df.columns):
        raise RecordError(f"{path}: a column without a name in the header (column "
                          f"{[str(c).startswith('Unnamed:') for c in df.columns].index(True) + 1})")
    return {str(c): df[c].to_numpy() for c in df.columns}, {}


def _separator(path: Path) -> tuple[str, str]:
    """The field separator of a CSV file from its first line that is not a comment (``,``, ``;`` or a
    tab; the most frequent) and its decimal mark (``,`` in a ``;``-separated file, else ``.``)."""
    with open(path, "rb") as fh:
        for raw in fh:
            if raw.strip() and not raw.lstrip().startswith(b"#"):
                counts = {s: raw.count(s.encode()) for s in (",", ";", "\t")}
                sep = max(counts, key=counts.get)
                return sep, ("," if sep == ";" else ".")
    return ",", "."


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


def _numeric(path: Path, col: str, raw: np.ndarray) -> np.ndarray:
    if raw.dtype.kind in "fiu":
        return raw.astype(float)
    if raw.dtype.kind == "b":
        return raw.astype(float)
    vals = np.empty(raw.size)
    for i, v in enumerate(raw):
        if v is None or (isinstance(v, float) and math.isnan(v)):
            vals[i] = np.nan
            continue
        try:
            vals[i] = float(str(v).strip()) if str(v).strip() else np.nan
        except ValueError:
            raise RecordError(f"{path}: column {col!r} is not numeric (row {i + 1}: {str(v)[:40]!r})") from None
    return vals


def _check_time(path: Path, col: str, t: np.ndarray) -> float:
    """The sample time of the time column (raises for a bad one)."""
    where = f"{path}: column {col!r}" + (" (t)" if col != "t" else "")
    if t.size < 2:
        raise RecordError(f"{where} has {t.size} sample(s); a record needs at least 2")
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.argmax(bad))
        raise RecordError(f"{where} has a missing or non-finite time at row {i + 1}")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        raise RecordError(f"{where} is not increasing: row {i + 2} (t={t[i + 1]:.9g} s) follows "
                          f"row {i + 1} (t={t[i]:.9g} s)")
    med = float(np.median(d))
    off = np.abs(d - med)
    nbad = int(np.sum(off > UNIFORM_TOLERANCE * med))
    if nbad:
        i = int(np.argmax(off))
        raise RecordError(f"{where} is not uniform: the worst step, {d[i]:.6g} s between t={t[i]:.9g} s and "
                          f"t={t[i + 1]:.9g} s (rows {i + 1}-{i + 2}), is {d[i] / med:.3g}x the median step "
                          f"{med:.6g} s ({nbad} step(s) off by more than {UNIFORM_TOLERANCE:.0%}); "
                          "resample the record to a uniform time")
    return med


def _nan_runs(v: np.ndarray) -> list[tuple[int, int]]:
    """``(start, length)`` of each run of NaN in ``v``."""
    m = np.isnan(v).astype(np.int8)
    if not m.any():
        return []
    edges = np.diff(np.concatenate(([0], m, [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(int(s), int(e - s)) for s, e in zip(starts, ends)]


def _nan_warning(path: Path, t: np.ndarray, signals: dict) -> str | None:
    parts = []
    for name, v in signals.items():
        runs = _nan_runs(v)
        if not runs:
            continue
        shown = ", ".join(f"t={t[s]:.6g} s (row {s + 1}) for {n} sample{'s' if n > 1 else ''}"
                          for s, n in runs[:_NAN_RUNS_SHOWN])
        more = f" and {len(runs) - _NAN_RUNS_SHOWN} more" if len(runs) > _NAN_RUNS_SHOWN else ""
        parts.append(f"{name} at {shown}{more}")
    return f"{path}: missing values (NaN runs): " + "; ".join(parts) if parts else None


# --- units against a preset ------------------------------------------------------------------

# signal kind -> (what the trim value is called, unit, hints by factor below the preset's value)
_UNITS = {
    "motor_torque": ("trim torque", "N m", {1e-3: "kN m", 1e-6: "MN m"}),
    "shaft_torque": ("trim torque", "N m", {1e-3: "kN m", 1e-6: "MN m"}),
    "load_torque": ("trim torque", "N m", {1e-3: "kN m", 1e-6: "MN m"}),
    "torque_ref": ("trim torque", "N m", {1e-3: "kN m", 1e-6: "MN m"}),
    "omega_M": ("trim speed", "rad/s", {}),
    "omega_L": ("trim speed", "rad/s", {}),
    "tension": ("tension set point", "Pa", {1e-6: "MPa (N/mm2)", 1e-3: "kPa"}),
    "tension_force": ("trim tension force", "N", {1e-3: "kN", 1e-6: "MN"}),
    "rolling_force": ("trim rolling force", "N", {1e-3: "kN", 1e-6: "MN"}),
}
RPM = 60.0 / (2.0 * math.pi)  # rad/s -> rpm
# a channel whose level is within half a decade of 1e3, 1e6, ... (or 1e-3, ...) times its preset's value is
# in the wrong unit; a smaller ratio may be a stand running empty, and is left alone
_UNIT_DECADES = 0.5


def _short(x: float, digits: int = 2) -> str:
    """``digits`` significant digits, an exponent without sign padding: 1.8e3, 0.45, 7.5, 1e6."""
    s = f"{x:.{digits}g}"
    if "e" in s:
        m, e = s.split("e")
        s = f"{m}e{int(e)}"
    return s


def _preset_model(preset):
    """The plant model of ``preset`` (a name or file, a MillParams, or a MillModel)."""
    from vibctl.plant.model import MillModel, build_model  # deferred: loads CasADi, only with a preset
    from vibctl.plant.params import MillParams
    from vibctl.plant.presets import load_preset

    if isinstance(preset, MillModel):
        return preset
    if isinstance(preset, MillParams):
        return build_model(preset)
    return build_model(load_preset(str(preset)))


def _check_names(path: Path, model, columns: dict, signals: dict) -> None:
    known = set(model.output_names) | set(model.input_names) | {f"{s}.automation_torque" for s in model.stands}
    units = list(model.stands) + [g.name for g in model.mill.gaps]
    for name in signals:
        if name in known:
            continue
        unit, _, kind = name.partition(".")
        if unit not in units:
            why = f"no stand or gap {unit} in preset {model.mill.name} (have {', '.join(units)})"
        else:
            kinds = sorted({n.partition('.')[2] for n in known if n.partition('.')[0] == unit})
            why = f"{unit} has no signal {kind!r} (have {', '.join(kinds)})"
        raise RecordError(f"{path}: column {columns[name]!r} ({name}): {why}")


def _check_units(path: Path, model, columns: dict, scales: dict, signals: dict) -> None:
    from vibctl.plant.trim import trim  # deferred: loads CasADi, only with a preset

    tr = trim(model)
    for name, v in signals.items():
        kind = name.partition(".")[2]
        if kind not in _UNITS or name not in tr.outputs:
            continue
        ref = abs(float(tr.outputs[name]))
        a = np.abs(v[np.isfinite(v)])
        if not (ref > 0 and a.size):
            continue
        level = float(np.percentile(a, 95))  # the loaded level; a stand empty part of the record reads less
        if level == 0.0:
            continue
        r = level / ref
        what, unit, hints = _UNITS[kind]
        col, s = columns[name], scales.get(name, 1.0)
        fix = None
        if kind.startswith("omega") and abs(r / RPM - 1) < 0.25:
            fix, why, hint = 1 / RPM, f"{r:.3g}x above", "rpm"
        elif round(math.log10(r) / 3) and abs(math.log10(r) - 3 * round(math.log10(r) / 3)) < _UNIT_DECADES:
            factor = 10.0 ** (3 * round(math.log10(r) / 3))
            fix = 1 / factor
            why = f"{1 / factor:.0f}x below" if factor < 1 else f"{factor:.0f}x above"
            hint = hints.get(factor, "")
        if fix is not None:
            scale = _short(s * fix, 6)
            raise RecordError(f"{path}: column {col!r}: {name} is {_short(level)}, {why} the preset's {what} "
                              f"{_short(ref)} {unit}: {hint + '? ' if hint else ''}use --map {col}={name}*{scale}")


# --- load ------------------------------------------------------------------------------------

def load(path, map=None, *, require=(), preset=None) -> Record:
    """Read a record (CSV or Parquet) and check it.

    Parameters
    ----------
    path : str or Path
        A ``.csv`` (UTF-8, a header ``t,NAME,...``, ``#`` comments) or ``.parquet`` file.
    map : column map (see :func:`parse_map`): renames a file's columns to vibctl signal names and
        multiplies them by a scale (``{"Drehzahl_F3": "F3.omega_M*0.10472"}``).  Columns neither
        named as signals nor mapped are left out (a :class:`RecordWarning` names them).
    require : channel names the caller needs (missing: an error).
    preset : optional preset (name, file, MillParams or MillModel): the channels' names are checked
        against its stands and gaps, and their levels against its trim (a channel 1000x off its
        trim value is an error naming the likely factor).  Loads CasADi.

    Returns
    -------
    Record

    Raises
    ------
    RecordError : one line naming the file and the column: an unreadable or non-UTF-8 file, no
        time column, a time not increasing or not uniform (within 1 % of the median step: the worst
        gap named), a non-numeric or infinite value, a missing required channel, a unit off the preset.

    Warns
    -----
    RecordWarning : runs of missing values (each channel, start and length of each run); columns
        left out.
    """
    path = Path(path)
    applied = parse_map(map)
    raw, meta = _read_columns(path)
    for col, name, _ in applied:
        if col not in raw:
            raise RecordError(f"{path}: --map column {col!r} is not in the file; columns: {', '.join(raw)}")
    by_col = {col: (name, scale) for col, name, scale in applied}
    columns, scales, values, ignored = {}, {}, {}, []
    for col, v in raw.items():
        name, scale = by_col.get(col, (col, 1.0))
        if col not in by_col and name != "t" and not _NAME.match(name):
            ignored.append(col)
            continue
        if col not in by_col and name in {n for n, _ in by_col.values()}:
            ignored.append(col)  # a column of that name is replaced by the mapped one
            continue
        if name in columns:
            raise RecordError(f"{path}: columns {columns[name]!r} and {col!r} are both {name}")
        columns[name], scales[name] = col, scale
        values[name] = (col, v)
    if "t" not in values:
        raise RecordError(f"{path}: no time column 't' (s); columns: {', '.join(raw)}; "
                          "map one with --map COLUMN=t (or COLUMN=t*0.001 for ms)")
    tcol, traw = values.pop("t")
    if traw.dtype.kind == "M":  # timestamps: seconds from the first sample
        traw = (traw - traw[0]) / np.timedelta64(1, "ns") * 1e-9
    t = _numeric(path, tcol, traw) * scales["t"]
    dt = _check_time(path, tcol, t)
    signals = {}
    for name, (col, v) in values.items():
        x = _numeric(path, col, v) * scales[name]
        if np.isinf(x).any():
            i = int(np.argmax(np.isinf(x)))
            raise RecordError(f"{path}: column {col!r} ({name}) is infinite at row {i + 1} (t={t[i]:.9g} s)")
        signals[name] = x
    missing = [n for n in (require or ()) if n not in signals]
    if missing:
        raise RecordError(f"{path}: no channel {', '.join(missing)} (required); channels: "
                          f"{', '.join(signals) or 'none'}; map a column with --map COLUMN={missing[0]}")
    if preset is not None:
        model = _preset_model(preset)
        _check_names(path, model, columns, signals)
        _check_units(path, model, columns, scales, signals)
    if ignored:
        warnings.warn(f"{path}: columns left out (not vibctl signal names; map them with --map COLUMN=NAME): "
                      f"{', '.join(ignored)}", RecordWarning, stacklevel=2)
    note = _nan_warning(path, t, signals)
    if note:
        warnings.warn(note, RecordWarning, stacklevel=2)
    return Record(t=t, signals=signals, dt=dt, source=str(path), map=applied, meta=meta)


# --- writing ---------------------------------------------------------------------------------

def write_record(path, record: Record) -> Path:
    """Write ``record`` as ``path`` (``.csv``: ``%.10g`` text; ``.parquet``: float64, exact), atomically.

    The file is what :func:`load` reads back: column ``t`` (s), then the channels.  A Parquet file
    keeps ``record.meta`` as ``vibctl.*`` metadata.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in RECORD_FORMATS:
        raise RecordError(f"{path}: a record file ends in {' or '.join(RECORD_FORMATS)}")
    names = list(record.signals)
    if suffix == ".csv":
        data = np.column_stack([record.t] + [record.signals[n] for n in names])

        def w(fh):
            fh.write((",".join(["t"] + names) + "\n").encode())
            np.savetxt(fh, data, delimiter=",", fmt=CSV_FORMAT)

        write_atomic(path, w)
        return path
    import pyarrow as pa  # deferred: pyarrow only for Parquet records
    import pyarrow.parquet as pq  # deferred: as above

    cols = {"t": np.asarray(record.t, dtype=float)}
    cols.update({n: np.asarray(record.signals[n], dtype=float) for n in names})
    meta = {(k if k.startswith("vibctl.") else f"vibctl.{k}"): str(v) for k, v in record.meta.items()}
    table = pa.table(cols).replace_schema_metadata(meta or None)
    write_atomic(path, lambda fh: pq.write_table(table, fh))
    return path
