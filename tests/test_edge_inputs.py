"""Inputs at the edges of what vibctl supports: refused in one line, or marked in the results.

Objects of the wrong kind for ``simulate``, sample times beyond an estimator's range in the
linear analyses, analysis windows too short for a long sample time, a plant whose fastest mode
the integrator cannot follow, a damaged library in the cache and Ctrl-C while functions compile.
"""
from __future__ import annotations

import pytest

from vibctl.cli import main
from vibctl.plant.params import ParameterError


def _cli_error(capsys, *argv) -> str:
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# ----------------------------------------------------------------------------------------------
# simulate() given a name or a number where an object belongs
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("estimator", ["ekf", 5, object()])
def test_estimator_that_is_not_an_estimator_is_named(f3_model, estimator):
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    c, _ = make_controller("lqr-drive+ekf")
    with pytest.raises(TypeError, match=r"^estimator must be None or an object with the Estimator interface of "
                                        r"vibctl\.loop\.contracts .*make_controller\('lqr-drive\+ekf'\)"):
        simulate(f3_model, get_scenario("impact"), c, estimator=estimator, duration=0.05)


@pytest.mark.parametrize("controller", ["lqr-drive", 3.0, None])
def test_controller_that_is_not_a_controller_is_named(f3_model, controller):
    from vibctl.loop.scenarios import get_scenario
    from vibctl.loop.simulate import simulate
    from vibctl.registry import make_controller

    _, est = make_controller("lqr-drive+ekf")
    with pytest.raises(TypeError, match=r"^controller must be a controller object .*make_controller"):
        simulate(f3_model, get_scenario("impact"), controller, estimator=est, duration=0.05)
