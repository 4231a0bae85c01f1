"""vibctl: design and prove torsional-vibration suppression controllers for hot strip mills."""
__version__ = "0.2.0"
