"""vibctl: design and prove torsional-vibration suppression controllers for hot strip mills.

The names a script needs are here, loaded on first use (``import vibctl`` itself imports
neither CasADi nor numpy)::

    import vibctl

    model = vibctl.build_model(vibctl.load_preset("csp-f2-f4"))
    lin = vibctl.linearize(model, vibctl.trim(model))
    ctrl, est = vibctl.make_controller("lqr-drive+ekf")
    r = vibctl.simulate(model, vibctl.get_scenario("tail-out"), ctrl, estimator=est)
    vibctl.compute_metrics(r)
"""
import importlib

__version__ = "0.3.0.dev0"

# public name -> module that defines it
_PUBLIC = {
    "ParameterError": "vibctl.plant.params",
    "MillParams": "vibctl.plant.params",
    "load_preset": "vibctl.plant.presets",
    "preset_names": "vibctl.plant.presets",
    "build_model": "vibctl.plant.model",
    "MillModel": "vibctl.plant.model",
    "trim": "vibctl.plant.trim",
    "Trim": "vibctl.plant.trim",
    "TrimError": "vibctl.plant.trim",
    "linearize": "vibctl.plant.linearize",
    "Linearization": "vibctl.plant.linearize",
    "modes": "vibctl.plant.linearize",
    "torsional_mode": "vibctl.plant.linearize",
    "to_statespace": "vibctl.plant.linearize",
    "get_scenario": "vibctl.loop.scenarios",
    "load_scenario": "vibctl.loop.scenarios",
    "scenario_names": "vibctl.loop.scenarios",
    "Scenario": "vibctl.loop.scenarios",
    "simulate": "vibctl.loop.simulate",
    "SimResult": "vibctl.loop.simulate",
    "SensorModel": "vibctl.loop.simulate",
    "make_controller": "vibctl.registry",
    "controller_names": "vibctl.registry",
    "controller_settings": "vibctl.registry",
    "CONTROLLER_NAMES": "vibctl.registry",
    "compute_metrics": "vibctl.analysis.metrics",
    "closed_loop": "vibctl.analysis.closed_loop",
    "linearize_document": "vibctl.analysis.closed_loop",
    "analyze": "vibctl.analysis.field",
    "identify": "vibctl.identification.fit",
    "Identification": "vibctl.identification.fit",
    "write_report": "vibctl.reports.comparison",
    "export_controller": "vibctl.export",
    "check_export": "vibctl.export",
    "run_study": "vibctl.studies.sweep",
    "StudySpec": "vibctl.studies.sweep",
    "assert_damping": "vibctl.testing",
    "assert_reduction": "vibctl.testing",
}

__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str):
    """Import the module behind a public name on first use (PEP 562)."""
    try:
        module = _PUBLIC[name]
    except KeyError:
        raise AttributeError(f"module 'vibctl' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted({*globals(), *_PUBLIC})
