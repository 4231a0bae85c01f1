"""Native code: CasADi functions compiled with the system C compiler, and called through ctypes."""
