"""The closed loop: its contracts, the simulator, plant stepping, sensors, events, automation, faults, scenarios."""
