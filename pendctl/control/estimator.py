"""Full state x = [q1, q1', q2, q2', dp] from the measurements [q1, q2, dp].

Two kinds: the filtered ("dirty") derivative, which needs no model, and a
steady-state Kalman filter on the same ZOH model the LQR was designed on (its gain is
designed in :mod:`pendctl.design.kalman`).
Both are primed from a measurement before the first command, so arming is
bumpless: no derivative kick from a zero initial state.
"""

from __future__ import annotations

import math

import numpy as np

from pendctl.config import EstimatorConfig


class LowPass:
    """First-order low-pass, exact discretisation: y += (1 - a) (x - y)."""

    __slots__ = ("a", "y")

    def __init__(self, cutoff_hz: float | None, period: float):
        self.a = 0.0 if cutoff_hz is None else math.exp(-2.0 * math.pi * cutoff_hz * period)
        self.y = 0.0

    def prime(self, x: float) -> None:
        self.y = x

    def update(self, x: float) -> float:
        self.y += (1.0 - self.a) * (x - self.y)
        return self.y


class FilteredDerivative:
    """v = s / (s/wc + 1) x, discretised exactly for a ZOH'd difference."""

    __slots__ = ("_a", "_inv_t", "v", "x")

    def __init__(self, cutoff_hz: float, period: float):
        self._a = math.exp(-2.0 * math.pi * cutoff_hz * period)
        self._inv_t = 1.0 / period
        self.x = 0.0
        self.v = 0.0

    def prime(self, x: float) -> None:
        self.x, self.v = x, 0.0

    def update(self, x: float) -> float:
        self.v = self._a * self.v + (1.0 - self._a) * (x - self.x) * self._inv_t
        self.x = x
        return self.v


class DerivativeEstimator:
    """q1', q2' by filtered derivatives; dp measured; optional measurement low-pass."""

    __slots__ = ("_d1", "_d2", "_lp", "_lp_on", "x")

    def __init__(self, cfg: EstimatorConfig, period: float):
        self._lp_on = cfg.lowpass_hz is not None
        self._lp = tuple(LowPass(cfg.lowpass_hz, period) for _ in range(3))
        self._d1 = FilteredDerivative(cfg.derivative_cutoff_hz, period)
        self._d2 = FilteredDerivative(cfg.derivative_cutoff_hz, period)
        self.x = [0.0] * 5

    def prime(self, q1: float, q2: float, dp: float) -> None:
        for f, v in zip(self._lp, (q1, q2, dp), strict=True):
            f.prime(v)
        self._d1.prime(q1)
        self._d2.prime(q2)
        x = self.x
        x[0], x[1], x[2], x[3], x[4] = q1, 0.0, q2, 0.0, dp

    def update(self, q1: float, q2: float, dp: float, u_prev: float) -> list[float]:
        if self._lp_on:
            q1 = self._lp[0].update(q1)
            q2 = self._lp[1].update(q2)
            dp = self._lp[2].update(dp)
        x = self.x
        x[0] = q1
        x[1] = self._d1.update(q1)
        x[2] = q2
        x[3] = self._d2.update(q2)
        x[4] = dp
        return x


class KalmanEstimator:
    """Current-estimator form with a fixed gain, folded into one affine map per cycle.

    x[k] = (I - M C)(Ad x[k-1] + Bd u[k-1]) + M y[k]: each row of the map holds
    the 5 state, 1 input and 3 measurement coefficients, in plain floats.
    """

    __slots__ = ("_rows", "x")

    def __init__(self, Ad: np.ndarray, Bd: np.ndarray, M: np.ndarray):
        n = Ad.shape[0]
        C = np.zeros((3, n))
        C[0, 0] = C[1, 2] = C[2, 4] = 1.0
        IMC = np.eye(n) - M @ C
        F, G = IMC @ Ad, IMC @ Bd
        self._rows = tuple(tuple(float(v) for v in (*F[i], G[i, 0], *M[i])) for i in range(n))
        self.x = [0.0] * 5

    def prime(self, q1: float, q2: float, dp: float) -> None:
        x = self.x
        x[0], x[1], x[2], x[3], x[4] = q1, 0.0, q2, 0.0, dp

    def update(self, q1: float, q2: float, dp: float, u_prev: float) -> list[float]:
        x = self.x
        x0, x1, x2, x3, x4 = x
        x[:] = [r[0] * x0 + r[1] * x1 + r[2] * x2 + r[3] * x3 + r[4] * x4 + r[5] * u_prev
                + r[6] * q1 + r[7] * q2 + r[8] * dp for r in self._rows]
        return x
