"""Identification: experiments a drive can play and the frequency response read from their records.

:mod:`~vibctl.identification.experiment` designs a torque-trim excitation (PRBS or multisine)
within the drive's headroom and a twist budget and the scenario that plays it on the simulator;
:mod:`~vibctl.identification.frf` reads the measured frequency response (H1 with coherence) from a
record and the linearized model's beside it; :mod:`~vibctl.identification.fit` fits named plant
parameters to field records (:func:`~vibctl.identification.fit.identify`).  See
docs/identification.md.
"""
from __future__ import annotations

from vibctl.identification.experiment import Experiment, design_experiment, load_experiment
from vibctl.identification.frf import FRF, Resonance, excitation_lines_Hz, measured_frf, model_frf, resonance

__all__ = ["Experiment", "design_experiment", "load_experiment", "FRF", "Resonance", "measured_frf", "model_frf",
           "resonance", "excitation_lines_Hz"]
