"""The control path: sensors, estimator, feedback, valve, safety. Pure per-cycle steps, no I/O."""
