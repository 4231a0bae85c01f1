"""The plant: parameters (with the strip grades), rolling force, the CasADi model, trim, linearization, presets."""
