"""The EKF's consistency study: NEES and NIS of :class:`~vibctl.estimation.ekf.MillEKF` over seeded runs.

Role: a check of the filter, not a part of it.  :func:`consistency_runs` runs the estimator beside
a true plant (the simulator's, or the filter's own augmented model driven by its own ``Q``) and
records the normalised estimation error squared (NEES) against the true state and the normalised
innovation squared (NIS); :class:`ConsistencyResult` holds them with their chi-square band.  Start
reading at :func:`consistency_runs`.

**Consistency** (:func:`consistency_runs`, 20 seeds, initial errors drawn from
``P0``): with the filter's own assumptions true (``truth="model"``, tuning
``load_rw_gain=1.5`` so that the truth's random walk stays physical) the
ensemble NEES and NIS lie in their two-sided 95 % chi-square bands at about
95 % of the samples, which checks the Jacobian, the Joseph update and the
noise bookkeeping; on the real plant the NIS stays in its band and the NEES
below the band's upper end (the filter is never overconfident); the
``load_rw_gain=1.5`` tuning puts the real-plant NEES inside the band too.
``vibctl.bench.ekf.ekf_study()`` prints every figure.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vibctl.estimation.ekf import MillEKF
from vibctl.estimation.tuning import augmented_step
from vibctl.loop.contracts import Context
from vibctl.loop.sensors import SensorModel, Sensors
from vibctl.loop.stepping import compiled_step
from vibctl.plant.model import MillModel
from vibctl.plant.params import ParameterError
from vibctl.plant.trim import trim as solve_trim

__all__ = ["ConsistencyResult", "consistency_runs"]


@dataclass
class ConsistencyResult:
    """Seeded Monte Carlo runs of :class:`MillEKF` against the true plant state.

    ``nees[i, k]`` is ``e' P^-1 e`` of run ``i`` at sample ``t[k]`` for the
    augmented state restricted to ``states`` (``e`` = truth - estimate, the true
    ``d`` being the load torque the excitation-free model misses);
    ``nis[i, k]`` the normalised innovation squared (``nm`` measurements).
    ``shaft_err[i, k, j]`` the shaft-torque estimate error of stand ``j`` (N m).
    """

    t: np.ndarray
    nees: np.ndarray
    nis: np.ndarray
    states: tuple
    nm: int
    shaft_err: np.ndarray
    shaft_mean: np.ndarray

    @property
    def n_runs(self) -> int:
        return self.nees.shape[0]

    def chi2_band(self, dof: int, alpha: float = 0.05) -> tuple[float, float]:
        """Two-sided ``1 - alpha`` band of a mean of ``n_runs`` chi-square(dof) variables."""
        from scipy.stats import chi2  # deferred: scipy.stats takes ~1 s to import

        n = self.n_runs
        return chi2.ppf(alpha / 2, n * dof) / n, chi2.ppf(1 - alpha / 2, n * dof) / n


def consistency_runs(model: MillModel, scenario, seeds=range(20), duration: float = 0.5, dt: float = 1e-3,
                     n_sub: int = 4, sensors: SensorModel | None = None, estimator=None,
                     states=None, initial_error: bool = True, truth: str = "plant") -> ConsistencyResult:
    """NEES / NIS of the estimator over seeded runs of ``scenario`` under the PI baseline.

    ``truth="plant"``: the plant and its sensors are those of
    :func:`vibctl.loop.simulate.simulate` (same step, same seeded noise, excitation as
    the scenario says).  ``truth="model"``: the filter's own assumptions hold:
    the plant is the augmented model (:func:`augmented_step` with ``n_sub``
    substeps, excitation off) driven by process noise drawn from the filter's
    ``Q`` (so ``d`` is a true random walk), which checks the filter's
    implementation (Jacobian, Joseph update, noise bookkeeping) against the
    chi-square statistics.  The plant starts at the trim, the estimator
    (default ``MillEKF(sensors=sensors)``) at the trim plus an error drawn from its
    own initial covariance ``P0`` (seeded by the run's seed), as the NEES test
    presumes.

    Parameters
    ----------
    model, scenario : plant and scenario.
    seeds : sensor-noise seeds, one run each.
    duration : run length in s.
    dt, n_sub : sample time (s) and plant RK4 substeps.
    sensors : :class:`SensorModel` of the plant (and of the default estimator).
    estimator : a :class:`MillEKF` (reset before each run).
    states : names of the augmented states in the NEES (default all).
    initial_error : draw the estimator's initial error from ``N(0, P0)`` (else start it exact).
    truth : ``"plant"`` or ``"model"`` (see above).

    Returns
    -------
    ConsistencyResult
    """
    if truth not in ("plant", "model"):
        raise ParameterError(f"truth={truth!r}; valid: plant, model")
    if estimator is not None and estimator.tuning.torque_bias_rw > 0:
        raise ParameterError("consistency_runs has no truth for the torque-reading bias states; "
                             "valid: EKFTuning.torque_bias_rw=0")
    sensors = sensors or SensorModel()
    est = estimator if estimator is not None else MillEKF(sensors=sensors)
    t = scenario.times(dt, duration)
    N = t.size - 1
    P = scenario.schedule(model, t)
    P_off = P.copy()
    P_off[model.schedule_index("excitation")] = 0.0
    tr = solve_trim(model, P[:, 0])
    step = compiled_step(model, dt, n_sub) if truth == "plant" else augmented_step(model, dt, n_sub)
    ctx = Context(model=model, trim=tr, dt=dt)
    u = np.zeros(model.nu)
    ymap = model.y.map(N)
    iTL = [model.output_index(f"{s}.load_torque") for s in model.stands]
    iTS = [model.output_index(f"{s}.shaft_torque") for s in model.stands]
    names = None
    nees, nis, serr = [], [], []
    x0_user, d0_user = est.x0, est.d0
    for seed in seeds:
        meas = Sensors(model, sensors, dt, np.random.default_rng(seed))
        est.x0, est.d0 = None, None
        est.reset(ctx, meas.names)
        if initial_error:
            rng0 = np.random.default_rng([int(seed), 7])
            z0 = est.x[:, 0] + np.linalg.cholesky(est.P) @ rng0.standard_normal(est.P.shape[0])
            est.x0, est.d0 = z0[: model.nx], z0[model.nx:]
            est.reset(ctx, meas.names)
        if names is None:
            names = tuple(states) if states is not None else est.state_names
            sel = np.array([est.state_names.index(n) for n in names])
        X = np.empty((model.nx, N))
        Z = np.empty((len(est.state_names), N))
        Ps = np.empty((N, sel.size, sel.size))
        nis_k = np.empty(N)
        x = tr.x.copy()
        if truth == "model":
            zt = np.concatenate([x, np.zeros(len(model.stands))])
            Lq = np.sqrt(np.diag(est.Q))
            rng_w = np.random.default_rng([int(seed), 11])
            Dm = np.empty((len(model.stands), N))
        for k in range(N):
            y = meas(x)
            est.update(y, u, P[:, k], t[k])
            X[:, k] = x
            Z[:, k] = est.x[:, 0]
            Ps[k] = est.P[np.ix_(sel, sel)]
            nis_k[k] = est.nis
            if truth == "plant":
                x = np.asarray(step(x, u, P[:, k], t[k])).ravel()
            else:
                Dm[:, k] = zt[model.nx:]
                zt = np.asarray(step(zt, u, P[:, k], t[k])[0]).ravel() + Lq * rng_w.standard_normal(zt.size)
                x = zt[: model.nx]
        U = np.zeros((model.nu, N))
        Y_on = np.asarray(ymap(X, U, P[:, :N], t[:N]))
        if truth == "plant":
            Y_off = np.asarray(ymap(X, U, P_off[:, :N], t[:N]))
            D = Y_on[iTL] - Y_off[iTL]  # extra load torque the excitation-free model misses
        else:
            D = Dm
        Zt = np.vstack([X, D])
        e = (Zt - Z)[sel].T  # (N, n)
        nees.append(np.einsum("ki,ki->k", e, np.linalg.solve(Ps, e[..., None])[..., 0]))
        nis.append(nis_k)
        Yh = np.asarray(ymap(Z[: model.nx], U, P[:, :N], t[:N]))
        serr.append((Yh[iTS] - Y_on[iTS]).T)
        shaft_mean = Y_on[iTS].mean(axis=1)
    est.x0, est.d0 = x0_user, d0_user
    return ConsistencyResult(t=t[:N], nees=np.array(nees), nis=np.array(nis), states=names, nm=len(meas.names),
                             shaft_err=np.array(serr), shaft_mean=shaft_mean)
