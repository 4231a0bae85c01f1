"""Identification of a mill's plant from its records (docs/identification.md)."""
