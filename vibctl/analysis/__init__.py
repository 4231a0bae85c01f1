"""Analysis of runs and designs: signal analysis, metrics, modal analysis, closed-loop linear analysis.

Two modules gather the public names of a family of modules: :mod:`vibctl.analysis.signals` those of
the signal analysis (``signal_checks``, ``spectra``, ``signal_filters``, ``decay_damping``,
``half_power``, ``matrix_pencil``, ``drive_figures``) and :mod:`vibctl.analysis.closed_loop` those
of the closed-loop linear analysis (``linear_setup``, ``design_loops``, ``mode_marks``,
``nmpc_loop``, ``linearization_document``, ``damping_grid``, ``damping_grid_batched``).  The others
stand alone: ``metrics``, ``modal``, ``margins``, ``field``.
"""
