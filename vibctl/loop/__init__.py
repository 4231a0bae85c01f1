"""The closed loop: its contracts, the simulator and its conditions, plant stepping, sensors, events, automation,
faults, scenarios."""
