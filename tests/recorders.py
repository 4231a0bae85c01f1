"""Test helpers that stand between the simulator and an estimator (not a test module)."""
from __future__ import annotations

import numpy as np


class Recorder:
    """Wraps an estimator; records what the simulator hands it (with the automation's torque that acted)."""

    def __init__(self, inner):
        self.inner, self.name, self.calls = inner, inner.name, []

    def reset(self, ctx, y_names):
        self.ctx, self.y_names = ctx, tuple(y_names)
        return self.inner.reset(ctx, y_names)

    def update(self, y, u, p, t, torque_automation=None):
        self.calls.append((np.array(y), np.array(u), np.array(p), float(t),
                           None if torque_automation is None else np.array(torque_automation, dtype=float)))
        return self.inner.update(y, u, p, t, torque_automation=torque_automation)

    def stats(self):
        return self.inner.stats()
