"""Robustness studies: the same closed-loop case over a grid or random draws, on Dask."""
