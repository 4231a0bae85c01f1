"""Records: what a mill's data acquisition wrote (drive speeds and torques, load cells, looper
tensions, strain gauges), read into a checked :class:`~vibctl.records.io.Record`
(:func:`~vibctl.records.io.load`), and the same kind of record written from a simulated run
(:func:`~vibctl.records.simulated.simulated_record`, ``vibctl simulate --record FILE``).
See docs/records.md.  Importing it loads numpy, not CasADi.
"""
from __future__ import annotations

from vibctl.records.io import Record, RecordError, RecordWarning, load, parse_map, write_record
from vibctl.records.simulated import simulated_record

__all__ = ["Record", "RecordError", "RecordWarning", "load", "parse_map", "write_record", "simulated_record"]
