"""State feedback u = -K (x - x_ref), bounded by controller.output_limit. Friction compensation is
pendctl.control.friction's."""

from __future__ import annotations

import math

from pendctl.config import ControllerConfig


class StateFeedback:
    """Volts around the null for the estimated state."""

    __slots__ = ("_k", "_limit", "_ref")

    def __init__(self, gain: list[float], cfg: ControllerConfig):
        self._k = tuple(float(v) for v in gain)
        self._ref = cfg.slider_reference
        self._limit = math.inf if cfg.output_limit is None else cfg.output_limit

    @property
    def dp_gain(self) -> float:
        """K[dp] [V/Pa]: how hard the feedback holds dp (pendctl.control.friction realises forces
        through it)."""
        return self._k[4]

    def update(self, x: list[float]) -> float:
        """Bounded to +-controller.output_limit; the caller feeds the estimator the command as
        sent, so the Kalman filter predicts from the bounded one."""
        k = self._k
        u = -(k[0] * (x[0] - self._ref) + k[1] * x[1] + k[2] * x[2] + k[3] * x[3] + k[4] * x[4])
        lim = self._limit
        return lim if u > lim else (-lim if u < -lim else u)
