"""``nmpc-drive+ekf`` through F4's head bite (``bite``): F3 without front strip before it, with after.

Before the bite F3 is the last threaded stand: no front tension, so its roll mode lies at 17.2 Hz
beside F2's 17.35 Hz, and the F2-F3 tension acts on F2's roll (1.05e4 N m per MPa) far more than on
F3's (562 N m per MPa).  The drive's prediction holds F2, so the back tension is weighed only while
F3's front holds strip (:func:`~vibctl.controllers.nmpc.prediction.drive_prediction_model`).  After
the bite the cost beyond the horizon is the loaded configuration's
(:meth:`~vibctl.controllers.nmpc.drive.NMPCDrive.terminal_weight`), not the empty gap's.
"""
from __future__ import annotations

import numpy as np
import pytest

from vibctl.controllers.lqr import LQRController, flag_indices
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.registry import make_controller


@pytest.fixture(scope="module")
def model():
    return build_model(load_preset("csp-f2-f4"))


@pytest.fixture(scope="module")
def bite_run(model):
    ctrl, est = make_controller("nmpc-drive+ekf")
    return simulate(model, get_scenario("bite"), ctrl, est, conditions="ideal", seed=0)


def _window(r, lo_s, hi_s):
    t = r.t - r.t[0]
    return (t > lo_s) & (t < hi_s)


def test_f3_stays_damped_before_the_bite(bite_run):
    """0.35-0.95 s into the run (F4 empty): F3's roll speed stays at the shipped design's level, the
    torque trim off its 1 MN m bound.  Without the fix the loop grows a 15 Hz oscillation of F3 and
    F2 through the F2-F3 strip: roll-speed std 1.89 rad/s, the trim saturated 46 % of the window."""
    k = _window(bite_run, 0.35, 0.95)
    w = bite_run["F3.omega_L"][k]
    trim_Nm = np.abs(bite_run["F3.torque_trim"][k])
    # 0.21 rad/s measured; the design's own level in steady is 0.23 (ideal, seed 0) and the state-feedback
    # nmpc-drive's here 0.12: twice the steady level bounds a damped F3, the growing oscillation is 8x it
    assert w.std() < 0.45
    # 0.41 MN m measured: the trim's bound u_max is 1 MN m (0.25 T_M_max); 0.8 of it leaves no saturated sample
    assert trim_Nm.max() < 0.8e6


def test_bite_keeps_the_strip_and_f3_damped_after_it(bite_run):
    """From 0.46 s after the bite to the end: no slack strip, F3's roll speed below twice its
    steady level (0.37 rad/s measured; with the empty gap's terminal weight 1.85 and the strip slack)."""
    assert not any(e["event"] == "strip_slack" for e in bite_run.events)
    k = _window(bite_run, 1.1, 2.0)
    assert bite_run["F3.omega_L"][k].std() < 0.5  # twice the steady 0.23 rad/s, plus the bite's own transient


def test_terminal_weight_is_the_loaded_configurations(model):
    """The weight the design switches to at the bite is the one a design reset at the loaded trim has
    (the same LQR of the same cost, to rounding), and not the empty gap's."""
    from vibctl.loop.contracts import Context
    from vibctl.plant.trim import trim

    sc = get_scenario("bite")
    P = sc.schedule(model, sc.times(1e-3))
    tr_empty = trim(model, P[:, 0])
    loaded = LQRController.settled_schedule(model, P[:, -1])
    ctrl, _ = make_controller("nmpc-drive+ekf")
    design = ctrl.inner
    design.reset(Context(model=model, trim=tr_empty, dt=1e-3))
    S_empty = design.terminal_weight(np.asarray(tr_empty.p)[flag_indices(model)] > 0.5)
    S_loaded = design.terminal_weight(loaded[flag_indices(model)] > 0.5)
    ref, _ = make_controller("nmpc-drive+ekf")
    ref.inner.reset(Context(model=model, trim=trim(model, loaded), dt=1e-3))
    S_ref = np.array(ref.inner.rti.S, float).reshape(S_loaded.shape, order="F")
    scale = np.abs(S_ref).max()
    # the same Riccati equation from the same trim: equal to rounding (1e-9 of the largest entry)
    assert np.abs(S_loaded - S_ref).max() < 1e-9 * scale
    # the empty gap's weight is another design: its entries differ by a sizeable fraction of the largest
    assert np.abs(S_empty - S_loaded).max() > 1e-2 * scale


def test_fallback_gain_follows_the_configuration(model):
    """The LQR fallback's gain after a sample of the loaded configuration (F4 bitten) is the LQR gain of
    that configuration's trim, from an independent Riccati solution; a sample of the run's own
    configuration leaves the gain (and the terminal weight) as reset designed them."""
    from vibctl.loop.contracts import Context, Observation
    from vibctl.plant.trim import trim

    sc = get_scenario("bite")
    P = sc.schedule(model, sc.times(1e-3))
    tr_empty = trim(model, P[:, 0])
    tr_loaded = trim(model, LQRController.settled_schedule(model, P[:, -1]))
    fi = flag_indices(model)
    # the two configurations differ (F4's presence): the test exercises a change
    assert not np.array_equal(np.asarray(tr_empty.p)[fi] > 0.5, np.asarray(tr_loaded.p)[fi] > 0.5)

    def sample(design, p):
        x = np.asarray(tr_empty.x, float)
        return design(Observation(t=0.0, x=x, y=np.zeros(0), y_names=(), p=np.asarray(p, float), d=None))

    def reset_design():
        ctrl, _ = make_controller("nmpc-drive")
        design = getattr(ctrl, "inner", ctrl)
        design.reset(Context(model=model, trim=tr_empty, dt=1e-3))
        return design

    def lqr_gain(design, tr):  # an independent design of the same cost at trim tr
        pm = design.pm
        theta = pm.theta(tr.x, np.asarray(tr.p, float))
        return design.ocp.lqr(theta, np.asarray(pm.equilibrium(theta), float).ravel())[1]

    design = reset_design()
    K0, S0 = np.array(design.K, float), np.array(design.S, float)
    sample(design, tr_empty.p)
    # no configuration change: nothing moves, bit for bit
    assert np.array_equal(design.K, K0) and np.array_equal(design.S, S0)

    sample(design, tr_loaded.p)
    K_ref = lqr_gain(design, tr_loaded)
    scale = np.abs(K_ref).max()
    # the same Riccati equation from the same trim: equal to rounding (1e-9 of the largest entry)
    assert np.abs(np.asarray(design.K) - K_ref).max() < 1e-9 * scale
    assert np.abs(design.fallback_gain(np.asarray(tr_loaded.p)[fi] > 0.5) - K_ref).max() < 1e-9 * scale
    # the run's starting gain is another design (no front tension on F3): it differs by a sizeable fraction
    assert np.abs(K0 - K_ref).max() > 1e-2 * scale
    # back in the run's own configuration: the gain reset designed, again
    sample(design, tr_empty.p)
    assert np.array_equal(design.K, K0)


def test_bite_stays_within_the_sample_budget(model, bite_run):
    """Through the bite every sample fits the default operation budget (0.8 ms at 2e9 flop/s), ideal
    and field.  The drive swings from one trim bound to the other after the bite; the active-set
    corrections used to judge the drive's limit rows at a trial far beyond the trim's bound and
    cycled through all ten corrections, and the interior point behind them needed 17-27 iterations
    where the budget leaves 4: one to three samples fell back (``solver_fallback``)."""
    ctrl, est = make_controller("nmpc-drive+ekf")
    field = simulate(model, get_scenario("bite"), ctrl, est, conditions="field", seed=0)
    for r in (bite_run, field):
        assert r.status == "ok"
        assert r.solver["deadline_misses"] == 0 and r.solver["fallbacks"] == 0
        # measured 0.42 (ideal) and 0.48 (field) of the budget at the heaviest sample, against 0.999
        # before: below 0.7 leaves that sample room for a third more corrections
        assert r.solver["sample_flops_max"] < 0.7 * r.solver["deadline_flops"]
