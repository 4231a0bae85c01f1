"""What a mill's data acquisition would have recorded of a simulated run: :func:`simulated_record`.

The record holds, per sample the drive read:

* the readings as the drive delivered them (sensor noise, encoder quantisation, their delay and
  any injected sensor fault: the readings the estimator and the controller saw), named as the
  sensors' (``S.omega_M``, ``S.motor_torque``, ``G.tension``, ``G.looper_angle``);
* a strain-gauge shaft torque per stand, ``S.shaft_torque`` (the sensor model's ``gauge_noise``);
* the commands sent: the controller's trims as applied (``S.torque_trim``, ``S.speed_trim``,
  ``G.looper_torque``) and, under field conditions, the basic automation's torque reference
  (``S.automation_torque``).

It is read back by the same :func:`vibctl.records.io.load` as a measured record.
"""
from __future__ import annotations

import numpy as np

from vibctl.records.io import Record, RecordError

__all__ = ["simulated_record"]


def simulated_record(result) -> Record:
    """The record of a run (a :class:`~vibctl.loop.simulate.SimResult`) as the data acquisition writes it.

    Samples are those the drive read (all but the last of a run that was not cut short).
    """
    readings = getattr(result, "readings", None)
    if not readings:
        raise RecordError(f"the run of {result.controller} has no readings to record")
    n = len(next(iter(readings.values())))
    if n < 2:
        raise RecordError(f"the run of {result.controller} read {n} sample(s); a record needs at least 2")
    signals = {k: np.asarray(v, dtype=float) for k, v in readings.items()}
    model = result.model
    commands = [*model.input_names, *(f"{s}.automation_torque" for s in model.stands)]
    for name in commands:
        if name in result.signals:
            signals[name] = np.asarray(result.signals[name][:n], dtype=float)
    meta = {"preset": str(result.preset), "scenario": str(result.scenario.name), "controller": str(result.controller),
            "conditions": str(result.conditions), "status": str(result.status), "units": "SI", "simulated": "1"}
    if getattr(result, "sensors", None) is not None:  # the readings' lag behind the plant and the commands, samples
        meta["delay_steps"] = str(int(result.sensors.delay_steps))
    return Record(t=np.asarray(result.t[:n], dtype=float), signals=signals, dt=result.dt, source="", meta=meta)
