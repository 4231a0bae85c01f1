"""The fit's result: :class:`Identification` (its figures, the identified preset, draws from the
estimate, ``identification.json``, the folder it writes) and :func:`mill_document`, a preset file's
document of a mill.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vibctl.plant.params import MillParams, ParameterError, apply_overrides

__all__ = ["Identification", "mill_document", "MAX_RELATIVE_SE", "MAX_CORRELATION", "Z95"]

MAX_RELATIVE_SE = 0.5  # a relative standard error above this: not determined
MAX_CORRELATION = 0.99  # |correlation| with another parameter above this: not determined
Z95 = 1.959963984540054


@dataclass
class Identification:
    """The result of :func:`~vibctl.identification.fit.identify`.

    Attributes
    ----------
    mill : MillParams
        The preset the fit started from.
    names : tuple of str
        The parameters asked for (``--set`` names).
    nominal : numpy.ndarray
        Their preset values.
    estimate : numpy.ndarray
        The fitted values (the estimate of the fit in which the parameter was free, also for one
        not determined).
    values : numpy.ndarray
        What the identified preset carries: ``estimate`` where determined, the preset's value else.
    std_errors : numpy.ndarray
        Standard errors of ``estimate`` (same units).
    covariance : numpy.ndarray
        Covariance of ``log(estimate)`` (the fit's scale), rows in the order of ``names``; of the
        determined parameters from the final fit, of the others from the fit they were free in.
    correlation : numpy.ndarray
        Correlations of the first fit (every parameter free).
    determined : dict
        Name to ``None`` (determined) or the reason it is not.
    channels : dict
        Per record file, per channel: ``{"nrmse", "noise", "residual_rms", "delay_steps"}``.
    events : dict
        Per record file, its strip event (a bite or tail-out): ``[{"event", "stand", "t_detected", "t"}]``,
        ``t`` the time the fit scheduled it at (s).
    records : list of Record
    iterations, cost, wall_time_s : the solver's figures.
    """

    mill: MillParams
    names: tuple
    nominal: np.ndarray
    estimate: np.ndarray
    values: np.ndarray
    std_errors: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    determined: dict
    channels: dict
    events: dict
    records: list
    iterations: int = 0
    cost: float = 0.0
    wall_time_s: float = 0.0
    # record key -> {"record": Record, "channels": {channel: (fitted, preset simulation as read, delay)}}
    simulated: dict = field(default_factory=dict, repr=False)
    # record key -> {"measured", "preset", "identified"} FRFs (vibctl.identification.frf), or {"none": why}
    frf: dict = field(default_factory=dict, repr=False)

    @property
    def relative_std_errors(self) -> np.ndarray:
        return self.std_errors / np.abs(self.estimate)

    @property
    def intervals95(self) -> np.ndarray:
        """95 % intervals ``(lo, hi)`` per parameter, from the log scale: ``estimate exp(+-1.96 sigma_log)``."""
        s = np.minimum(np.sqrt(np.maximum(np.diag(self.covariance), 0.0)), 300.0)  # exp of more is inf anyway
        return np.column_stack([self.estimate * np.exp(-Z95 * s), self.estimate * np.exp(Z95 * s)])

    def is_determined(self, name: str) -> bool:
        return self.determined[name] is None

    def value(self, name: str) -> float:
        return float(self.values[self.names.index(name)])

    def preset(self) -> MillParams:
        """The preset with the determined parameters at their fitted values (the others as they were)."""
        ov = {n: float(v) for n, v, e in zip(self.names, self.values, self.estimate) if self.determined[n] is None}
        mill = apply_overrides(self.mill, ov) if ov else self.mill
        notes = dict(self.mill.notes)
        notes.update(self.notes())
        import dataclasses  # noqa: PLC0415 - only here

        return dataclasses.replace(mill, notes=notes)

    def notes(self) -> dict[str, str]:
        """A note per fitted parameter: the record(s), the value and its standard error, or why it is not set."""
        src = ", ".join(Path(r.source).name if r.source else "a record in memory" for r in self.records)
        out = {}
        for i, n in enumerate(self.names):
            if self.determined[n] is None:
                out[n] = (f"identified from {src} (vibctl identify): {self.estimate[i]:.6g} +- "
                          f"{self.std_errors[i]:.3g} (standard error, {100 * self.relative_std_errors[i]:.2g} %); "
                          f"preset value {self.nominal[i]:.6g}")
            else:
                out[n] = (f"not determined by {src} ({self.determined[n]}): left at the preset value "
                          f"{self.nominal[i]:.6g}")
        return out

    def draws(self, n: int, seed: int = 0, as_overrides: bool = False):
        """``n`` plants drawn from the estimate: the determined parameters from the normal
        distribution of their logarithms (mean ``log(estimate)``, :attr:`covariance`), the others at
        their preset values.  Returns MillParams (or ``NAME -> value`` dicts with ``as_overrides``)."""
        if not (isinstance(n, (int, np.integer)) and n >= 1):
            raise ParameterError(f"draws: n={n!r} must be an integer >= 1")
        idx = [i for i, nm in enumerate(self.names) if self.determined[nm] is None]
        rng = np.random.default_rng(seed)
        out = []
        if idx:
            C = self.covariance[np.ix_(idx, idx)]
            Z = rng.multivariate_normal(np.log(self.estimate[idx]), C, size=int(n), method="eigh")
        for k in range(int(n)):
            ov = {self.names[i]: float(np.exp(Z[k, j])) for j, i in enumerate(idx)} if idx else {}
            out.append(ov if as_overrides else (apply_overrides(self.mill, ov) if ov else self.mill))
        return out

    def document(self) -> dict:
        """``identification.json`` (docs/contract.md)."""
        ci = self.intervals95
        params = {}
        for i, n in enumerate(self.names):
            params[n] = {
                "preset": float(self.nominal[i]), "estimate": float(self.estimate[i]), "value": float(self.values[i]),
                "std_error": float(self.std_errors[i]), "relative_std_error": float(self.relative_std_errors[i]),
                "ci95": [float(ci[i, 0]), float(ci[i, 1])], "determined": self.determined[n] is None,
                "reason": self.determined[n],
            }
        return {
            "preset": self.mill.name,
            "records": [r.source or "" for r in self.records],
            "fit": list(self.names),
            "parameters": params,
            "correlation": {"names": list(self.names), "matrix": self.correlation.tolist()},
            "covariance_log": {"names": list(self.names), "matrix": self.covariance.tolist()},
            "channels": self.channels,
            "events": self.events,
            "frf": {k: ({"none": v["none"]} if "none" in v else {kind: f.document() for kind, f in v.items()})
                    for k, v in self.frf.items()},
            "solver": {"method": "Levenberg-Marquardt on the simulation error, CasADi derivatives",
                       "iterations": int(self.iterations), "cost": float(self.cost),
                       "wall_time_s": float(self.wall_time_s)},
            "limits": {"max_relative_std_error": MAX_RELATIVE_SE, "max_correlation": MAX_CORRELATION},
        }

    def summary(self) -> str:
        """The result as a few lines of text."""
        ci = self.intervals95
        lines = [f"identified from {len(self.records)} record(s) on {self.mill.name}: "
                 f"{self.iterations} iterations, {self.wall_time_s:.1f} s"]
        for i, n in enumerate(self.names):
            state = "determined" if self.determined[n] is None else f"NOT determined ({self.determined[n]})"
            lines.append(f"  {n:14s} {self.estimate[i]:12.6g} +- {self.std_errors[i]:.3g} "
                         f"(95 % {ci[i, 0]:.6g} .. {ci[i, 1]:.6g}; preset {self.nominal[i]:.6g}) {state}")
        for src, chans in self.channels.items():
            fit = ", ".join(f"{c} {v['nrmse']:.3g}" for c, v in chans.items())
            lines.append(f"  {Path(src).name or 'record'}: normalised RMS error {fit}")
        return "\n".join(lines)

    def write(self, out) -> Path:
        """``identified.json``, ``identification.json`` and ``report.html`` into the folder ``out``."""
        from vibctl.io import write_json  # deferred: only to write
        from vibctl.reports.identification import write_identification_report  # deferred: matplotlib

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "identified.json", mill_document(self.preset()))
        write_json(out / "identification.json", self.document())
        write_identification_report(out, self)
        return out


def mill_document(mill: MillParams) -> dict:
    """A preset file's document of ``mill`` (every value explicit), which
    :func:`vibctl.plant.presets.load_preset` reads back as ``mill``."""
    import dataclasses  # noqa: PLC0415 - only here

    def values(obj, skip=()):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.name not in skip}

    stands = [values(s) for s in mill.stands]
    gaps = []
    for g in mill.gaps:
        d = values(g, skip=("looper",))
        d["looper"] = values(g.looper) if g.looper is not None else None
        gaps.append(d)
    return {"name": mill.name, "description": f"{mill.name} with identified parameters (vibctl identify)",
            "paper_mode": mill.paper_mode, "pivot": mill.pivot, "strain_rate": mill.strain_rate,
            "strip_grade": mill.strip_grade, "stands": stands, "gaps": gaps, "notes": dict(mill.notes)}
