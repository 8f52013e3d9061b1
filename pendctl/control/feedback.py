"""State feedback u = -K (x - x_ref), plus optional Coulomb friction feed-forward."""

from __future__ import annotations

import math

from pendctl.config import ControllerConfig


class StateFeedback:
    """Volts around the null for the estimated state."""

    __slots__ = ("_band", "_ff", "_k", "_ref")

    def __init__(self, gain: list[float], cfg: ControllerConfig, force_per_volt: float):
        self._k = tuple(float(v) for v in gain)
        self._ref = cfg.slider_reference
        fc = cfg.friction_compensation
        self._ff = fc.force / force_per_volt if fc.enabled else 0.0
        self._band = fc.velocity_band

    def update(self, x: list[float]) -> float:
        k = self._k
        u = -(k[0] * (x[0] - self._ref) + k[1] * x[1] + k[2] * x[2] + k[3] * x[3] + k[4] * x[4])
        if self._ff:
            u += self._ff * math.tanh(x[1] / self._band)
        return u
