"""The plant: parameters, grades, rolling force, the CasADi model, trim, linearization, presets."""
