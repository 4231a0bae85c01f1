"""Where a linear analysis of a design starts: the operating point of a scenario, and which designs
have a linear closed loop to analyse.

:func:`operating_point` trims the model in a scenario's strip configuration (at its first sample or
at a given time on its clock); :func:`with_speed_loop` re-trims it with the speed loops open (the
``none`` controller holds the motor torque as a constant reference).  :func:`base_controller` makes
the controller of a spec and names its base design (``lqr-drive`` of ``lqr-drive+ekf:q=0.3``),
:func:`with_ekf` and :func:`is_nmpc` classify a spec, and :func:`linear_design_check` refuses, in one
line, a design without a linear loop here or under conditions it cannot be analysed in.

Every closed-loop module of this layer builds on these: :mod:`~vibctl.analysis.design_loops` (the
LQR and LQG loops), :mod:`~vibctl.analysis.nmpc_loop`, :mod:`~vibctl.analysis.linearization_document`,
:mod:`~vibctl.analysis.closed_loop` and :mod:`~vibctl.analysis.damping_grid`.
"""
from __future__ import annotations

import numpy as np

from vibctl.plant.params import ParameterError
from vibctl.loop.scenarios import get_scenario
from vibctl.plant.trim import trim
from vibctl.registry import make_controller, parse_controller_spec

__all__ = ["operating_point", "base_controller", "with_ekf", "is_nmpc", "linear_design_check", "with_speed_loop"]


def operating_point(model, scenario="steady", at: float | None = None):
    """The trim of ``model`` in the strip configuration of ``scenario`` at time ``at``.

    Parameters
    ----------
    model : from :func:`vibctl.plant.model.build_model`.
    scenario : name, file or :class:`~vibctl.loop.scenarios.Scenario`.
    at : time in s on the scenario clock, within the scenario's run (default its
        first sample), e.g. after a tail-out to analyse the post-event mill.

    Returns
    -------
    vibctl.plant.trim.Trim
    """
    sc = get_scenario(scenario)
    sc.check(model)
    if at is None:
        return trim(model, sc.initial_schedule(model))
    if isinstance(at, bool) or not isinstance(at, (int, float, np.integer, np.floating)):
        raise TypeError(f"at must be a time in s, got {type(at).__name__} {at!r}")
    t_end = sc.t_start + sc.duration
    if not (np.isfinite(at) and sc.t_start <= at <= t_end):
        raise ParameterError(f"--at {at!r} s is outside scenario {sc.name}: valid [{sc.t_start:g}, {t_end:g}] s "
                             "(scenario clock)")
    return trim(model, sc.schedule(model, [float(at)])[:, 0])


def base_controller(spec):
    """The base design name of ``spec`` (``lqr-drive`` of ``lqr-drive+ekf:q=0.3``) and its controller
    (:func:`vibctl.registry.make_controller`)."""
    name, _ = parse_controller_spec(spec)
    ctrl, _ = make_controller(spec)
    return name.partition("+")[0], ctrl


def with_ekf(spec: str) -> bool:
    """Whether ``spec`` names a design behind the EKF (``NAME+ekf``)."""
    return parse_controller_spec(spec)[0].endswith("+ekf")


def linear_design_check(base: str, spec: str, conditions: str = "ideal", dt: float | None = None):
    """Refuse (:class:`~vibctl.plant.params.ParameterError`, one line) a design ``spec`` (base name
    ``base``) without a linear closed loop here, ``conditions`` other than ``"ideal"``/``"field"``,
    a design that reads the true state under ``field``, and a sample time ``dt`` in s its estimator
    refuses."""
    nmpc_ekf = is_nmpc(base) and with_ekf(spec)
    if not (base in ("none", "pi") or base.startswith("lqr-") or base == "nmpc-drive" or nmpc_ekf):
        raise ParameterError(
            f"--controller {spec}: no linear closed loop to analyse (nonlinear MPC); "
            "closed-loop modes are available for none, pi, lqr-drive, lqr-tension, lqr-combined, nmpc-drive "
            "(and every +ekf variant, nmpc-tension+ekf too)")
    if conditions not in ("ideal", "field"):
        raise ParameterError(f"conditions={conditions!r}; valid: ideal, field")
    if base == "nmpc-drive" and not nmpc_ekf and conditions != "ideal":
        # without the estimator the NMPC's linearized law is analysed as state feedback without delays
        raise ParameterError(f"--controller {spec}: the NMPC's linearized loop without an estimator is the ideal "
                             f"state-feedback loop; use --conditions ideal (or {spec.partition(':')[0]}+ekf "
                             "for the loop with the estimator and the field delays)")
    if conditions == "field" and base not in ("none", "pi") and not parse_controller_spec(spec)[0].endswith("+ekf"):
        # the same refusal as a field run's (vibctl.loop.simulate): no true state to feed back
        name, colon, settings = spec.partition(":")
        raise ParameterError(f"{spec} reads the true state; under --conditions field use "
                             f"{name}+ekf{colon}{settings} (or a measurement-only controller: none, pi)")
    if dt is not None:  # the estimator's sample-time limit, as a run's estimator refuses it (MillEKF.reset)
        _, est = make_controller(spec)
        check_dt = getattr(est, "check_dt", None)
        if check_dt is not None:
            check_dt(dt)


def with_speed_loop(model, tr, on: bool):
    """The operating point with the speed loops open (``none``): re-trimmed, so the motor torque
    is held as a constant reference."""
    if on:
        return tr
    p = tr.p.copy()
    p[model.schedule_index("speed_loop")] = 0.0
    return trim(model, p)


def is_nmpc(base: str) -> bool:
    """Whether the base design name ``base`` is an NMPC (``nmpc-drive``, ``nmpc-tension``)."""
    return base.startswith("nmpc-")
