"""Controller design: LQR (continuous and ZOH-discrete), poles, controllability. Pure."""

from pendctl.design.lqr import (
    DesignReport,
    continuous_lqr,
    controllability,
    design,
    discrete_lqr,
    discretise,
)

__all__ = [
    "DesignReport",
    "continuous_lqr",
    "controllability",
    "design",
    "discrete_lqr",
    "discretise",
]
