"""The linear mode of a study (``vibctl sweep --linear``): no case runs; per plant of the grid or
draws and per controller the damping of the torsional mode in the design's linear closed loop, batched
in this process (:func:`vibctl.analysis.closed_loop.damping_grid`): :func:`linear_study`.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from vibctl.loop.scenarios import Scenario, get_scenario
from vibctl.plant.model import build_model
from vibctl.plant.params import ParameterError, apply_overrides, parse_overrides
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller
from vibctl.studies.cases import parameter_owners, scaled_overrides
from vibctl.studies.runner import one_line
from vibctl.studies.spec import SENSOR_PREFIX, StudySpec
from vibctl.studies.store import StudyResult, typed_table, write_outputs

__all__ = ["linear_study", "LINEAR_MAX_PLANTS"]

# plants of a linear study (--linear): at about 1 ms per plant 10^6 plants are a quarter of an hour and a
# table of 10^6 rows per controller
LINEAR_MAX_PLANTS = 1_000_000


def _linear_plants(spec: StudySpec):
    """The plants of a linear study: ``(plants NAME -> values, factors NAME -> factors, labels)``: the
    full factorial of the ``--vary`` axes times the ``--draw``/``--draw-from`` draws (as
    :func:`~vibctl.studies.cases.build_cases`), every plant with the ``--plant-set`` values."""
    if any(v.design for v in spec.vary):
        raise ParameterError("--vary-design changes the design model; the linear mode analyses one design on "
                             "many plants: use --vary (or run one linear study per design)")
    if any(d.name.startswith(SENSOR_PREFIX) for d in spec.draws):
        raise ParameterError("--draw sensor.*: the linear mode has no sensor model (its loops are linear, noise-free)")
    if spec.faults or spec.fault_sets:
        raise ParameterError("--fault: the linear mode analyses the loop at the operating point; faults need runs")
    if spec.sensors:
        raise ParameterError("--sensor: the linear mode has no sensor model (its loops are linear, noise-free)")
    drawn = bool(spec.draws) or spec.draw_from is not None
    if drawn and (isinstance(spec.n_draws, bool) or not isinstance(spec.n_draws, int) or spec.n_draws < 1):
        raise ParameterError(f"draws={spec.n_draws!r}: --draw and --draw-from need --draws N with N >= 1")
    if spec.n_draws and not drawn:
        raise ParameterError("--draws N needs at least one --draw NAME=DIST or --draw-from FILE")
    if isinstance(spec.seed, bool) or not isinstance(spec.seed, (int, np.integer)) or not 0 <= spec.seed < 2**63:
        raise ParameterError(f"seed={spec.seed!r} must be an integer in [0, 2**63)")
    names = [v.name for v in spec.vary] + [d.name for d in spec.draws] + \
        list(spec.draw_from.names if spec.draw_from is not None else ())
    if len(set(names)) != len(names):
        raise ParameterError(f"a parameter is varied twice: {', '.join(names)}")
    n_plants = math.prod(v.n for v in spec.vary) * max(int(spec.n_draws or 0), 1)
    if n_plants > LINEAR_MAX_PLANTS:
        raise ParameterError(f"the linear study has {n_plants} plants; valid at most {LINEAR_MAX_PLANTS}")
    sets = parse_overrides([f"{k}={v}" for k, v in spec.overrides.items()]) if spec.overrides else {}
    plant_sets = dict(spec.plant_overrides or {})
    plant = apply_overrides(load_preset(spec.preset, sets), plant_sets)
    grids = [np.array(v.factors) for v in spec.vary]
    mesh = [g.ravel() for g in np.meshgrid(*grids, indexing="ij")] if grids else []
    reps = max(int(spec.n_draws or 0), 1)
    factors = {v.name: np.repeat(f, reps) for v, f in zip(spec.vary, mesh)}
    if drawn:
        rng = np.random.default_rng(spec.seed)
        n_grid = math.prod(v.n for v in spec.vary)
        samples = {d.name: d.sample(rng, spec.n_draws) for d in spec.draws}
        if spec.draw_from is not None:
            V = spec.draw_from.sample_values(rng, spec.n_draws)
            for j, n in enumerate(spec.draw_from.names):
                samples[n] = V[:, j] / scaled_overrides(plant, n, 1.0, "--draw-from")[1]
        for n, f in samples.items():
            factors[n] = np.tile(np.round(f, 12), n_grid)
    plants = {}
    for k, v in plant_sets.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise ParameterError(f"--plant-set {k}={v}: the linear mode takes numeric plant values")
        plants[k] = np.full(n_plants, float(v))
    for n, f in factors.items():
        flag = "--vary" if n in {v.name for v in spec.vary} else "--draw"
        base, _ = scaled_overrides(plant, n, 1.0, flag)
        for full, b in base.items():
            plants[full] = b * f
    if not plants:
        raise ParameterError("the linear mode needs plants: --vary NAME=LO:HI:N, --draw NAME=DIST --draws N, "
                             "--draw-from FILE --draws N or --plant-set NAME=VALUE")
    return plants, factors, n_plants


def linear_study(spec: StudySpec, out=None, *, threads: int = 1, stand: str | None = None):
    """The linear mode of a study (``vibctl sweep --linear``): per plant and controller the damping
    ratio and frequency of the pivot's (or ``stand``'s) torsional mode in the design's linear closed
    loop (:func:`vibctl.analysis.closed_loop.damping_grid`, batched), no runs.

    The plants are those :func:`~vibctl.studies.cases.build_cases` would run (``--vary`` grid x
    ``--draw`` draws, with ``--plant-set``); each design is made once on the design model (``--set``)
    at the operating point of the scenario's first sample.

    Parameters
    ----------
    spec : StudySpec (``faults``, ``sensors``, ``vary_design`` and ``sensor.*`` draws are refused).
    out : folder for ``results.parquet``, ``results.csv`` and ``summary.json`` (None: nothing stored).
    threads : threads of the batched eigenvalue computation.
    stand : the stand (default the preset's pivot).

    Returns
    -------
    StudyResult
        ``table`` one row per plant and controller: each varied name's factor and ``_value``,
        ``controller``, ``conditions``, ``stand``, ``zeta``, ``freq_hz``, ``growth_per_s``, ``stable``,
        ``status``, ``error``; ``summary`` with ``mode`` ``"linear"``, ``plants``, ``cases``,
        ``wall_s``, ``plants_per_s`` and per controller ``zeta_min``, ``zeta_median``, ``unstable``,
        ``no_trim``, ``no_mode``.
    """
    import pandas as pd  # deferred: pandas (~0.7 s) only for tables

    from vibctl.analysis.closed_loop import damping_grid

    controllers = [c.strip() for c in spec.controllers if c and c.strip()]
    if not controllers:
        raise ParameterError("controllers: at least one controller name is needed")
    if len(set(controllers)) != len(controllers):
        raise ParameterError(f"controllers: duplicate names in {','.join(controllers)}")
    if not isinstance(spec.scenario, (str, Scenario)):
        raise ParameterError("the linear mode takes one scenario (its first sample is the operating point)")
    if isinstance(spec.scenario, str):
        get_scenario(spec.scenario)
    for c in controllers:
        make_controller(c)
    plants, factors, n_plants = _linear_plants(spec)
    sets = parse_overrides([f"{k}={v}" for k, v in spec.overrides.items()]) if spec.overrides else {}
    model = build_model(load_preset(spec.preset, sets))
    t0 = time.perf_counter()
    grids = [damping_grid(model, c, plants, stand=stand, conditions=spec.conditions, dt=spec.dt,
                          scenario=spec.scenario, threads=threads) for c in controllers]
    wall = time.perf_counter() - t0
    frames = []
    for g in grids:
        cols = {}
        for n, f in factors.items():
            cols[n] = f
            full = parameter_owners(model.mill, n)
            vals = [plants[k] for k, _ in full if k in plants]
            cols[f"{n}_value"] = vals[0] if len(vals) == 1 else np.full(n_plants, np.nan)
        for k, v in plants.items():
            if k not in cols and k not in factors:
                cols[f"{k}_value"] = v
        cols.update(preset=spec.preset, controller=g.controller, conditions=g.conditions, stand=g.stand,
                    zeta=g.zeta, freq_hz=g.freq_hz, growth_per_s=g.growth_per_s, stable=g.stable,
                    status=list(g.status), error=list(g.error))
        frames.append(pd.DataFrame(cols))
    df = typed_table(pd.concat(frames, ignore_index=True))
    per = {}
    for g in grids:
        st = np.array(g.status)
        per[g.controller] = {
            "zeta_min": float(np.nanmin(g.zeta)) if np.isfinite(g.zeta).any() else None,
            "zeta_median": float(np.nanmedian(g.zeta)) if np.isfinite(g.zeta).any() else None,
            "unstable": int((~g.stable & (st != "no_trim")).sum()), "no_trim": int((st == "no_trim").sum()),
            "no_mode": int((st == "no_mode").sum()), "trim_fallbacks": int(g.trim_fallbacks)}
    summary = {"mode": "linear", "plants": int(n_plants), "cases": int(n_plants * len(controllers)),
               "computed": int(n_plants * len(controllers)), "cached": 0,
               "failed": int(sum(v["no_trim"] for v in per.values())), "wall_s": wall,
               "plants_per_s": float(n_plants * len(controllers) / wall) if wall > 0 else None,
               "threads": int(threads), "stand": grids[0].stand, "conditions": spec.conditions,
               "varied": list(factors), "controllers": controllers, "per_controller": per}
    out = Path(out) if out is not None else None
    res = StudyResult(table=df, summary=summary, out=out, cases=[])
    if out is not None:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ParameterError(f"--out {out}: not writable ({one_line(e)})") from None
        write_outputs(res, report=False)
    return res
