"""A status that tells the truth: the trim's physical branch and the run's operating envelope."""
import numpy as np
import pytest

from vibctl.cli import main
from vibctl.loop.envelope import envelope_events
from vibctl.plant.model import build_model
from vibctl.plant.presets import load_preset
from vibctl.plant.trim import TrimError, trim


def test_trim_refuses_the_falling_branch_of_the_spindle_spring():
    """F3.K = 1e6 N m/rad is inside the parameter's range, but the cubic spring K (1 - tw^2/6) tw carries
    at most 2 sqrt(2)/3 K = 0.94 MN m, below F3's 1.76 MN m: the only steady state has a twist beyond
    sqrt(2) rad, where the spring's stiffness is negative.  It is refused, not linearized."""
    model = build_model(load_preset("csp-f2-f4", {"F3.K": 1e6}))
    with pytest.raises(TrimError, match=r"F3.*falling branch.*F3\.K"):
        trim(model)


def test_linearize_on_the_falling_branch_exits_2_with_one_line(capsys):
    rc = main(["linearize", "--preset", "csp-f2-f4", "--set", "F3.K=1e6"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "F3.K" in err[0] and "falling branch" in err[0], err


def test_a_soft_spindle_on_its_rising_branch_still_trims():
    """F3.K = 2e6 N m/rad carries up to 1.9 MN m: the trim exists, with a twist below sqrt(2) rad."""
    model = build_model(load_preset("csp-f2-f4", {"F3.K": 2e6}))
    tr = trim(model)
    assert abs(tr.x[model.index("F3.twist")]) < np.sqrt(2.0)


def test_field_analysis_of_a_state_feedback_design_is_refused_as_a_field_run_is(capsys):
    """Under field conditions there is no true state to feed back: ``linearize`` refuses ``lqr-drive`` the
    way ``simulate`` does (exit 2, one line naming the +ekf design), and so does ``assert_damping``."""
    import vibctl
    from vibctl.plant.params import ParameterError

    rc = main(["linearize", "--preset", "csp-f3", "--controller", "lqr-drive:q=0.3", "--conditions", "field"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "use lqr-drive+ekf:q=0.3" in err[0], err
    with pytest.raises(ParameterError, match=r"lqr-drive reads the true state.*lqr-drive\+ekf"):
        vibctl.assert_damping("csp-f3", "lqr-drive", 0.1, conditions="field")
