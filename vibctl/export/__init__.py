"""Deployable controllers: a designed controller as self-contained C99 (see docs/export.md).

* :func:`export_controller` writes ``DIR/NAME.h``, ``DIR/NAME.c``, ``DIR/README.md``
  (and ``DIR/export.json``) from the CasADi functions of the Python design (the LQR designs
  and their EKF here; ``nmpc-drive+ekf`` in :mod:`vibctl.export.nmpc`);
* :func:`check_export` compiles it warning-free and runs it in the closed loop on the
  nonlinear plant with the Python design in shadow -> ``DIR/check.json``;
* :func:`load` returns the compiled C as a controller object for
  :func:`vibctl.loop.simulate.simulate`.
"""
from vibctl.export.check import ShadowPair, check_export
from vibctl.export.runtime import ExportedController, ExportError, compile_check, load
from vibctl.export.controller import export_controller
from vibctl.export.writer import EXPORTABLE

__all__ = ["EXPORTABLE", "export_controller", "check_export", "load", "ExportedController", "ExportError",
           "ShadowPair", "compile_check"]
