"""Analysis of runs and designs: signal analysis, metrics, modal analysis, closed-loop linear analysis."""
