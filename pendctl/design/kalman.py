"""The steady-state Kalman gain: the Riccati design of the estimator ControlCycle runs. Pure.

In pendctl.design, beside the LQR, so that the margins (pendctl.design.margins) and the control
cycle (pendctl.control) use one design and the design never imports the controller.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from pendctl.config import EstimatorConfig


def process_noise(Ad: np.ndarray, cfg: EstimatorConfig, period: float, params) -> np.ndarray:
    """Qd: the configured process noise, discretised, with estimator.kalman.riccati_floor's floor.

    Process noise enters as a force on the slider, a torque on the pendulum and a disturbance
    on dp, each held over the period (first-order discretisation G Qc G' T: rank 3, so the
    slider and angle get none of their own). riccati_floor * trace(Qd) is then added to every
    diagonal; trace(Qd) is dominated by dp's Pa^2, so the floor is one number on states of
    five units (config/pendulum.yaml says its size and what it does to the margins).
    """
    k = cfg.kalman
    n = Ad.shape[0]
    # map (force, torque, dp disturbance) into state derivatives through the linear model
    m11 = params.m1 + params.m2
    m22 = params.m2 * params.L**2 + params.J
    m12 = params.m2 * params.L
    det = m11 * m22 - m12**2
    G = np.zeros((n, 3))
    G[1, 0], G[3, 0] = m22 / det, m12 / det  # force on the slider
    G[1, 1], G[3, 1] = m12 / det, m11 / det  # torque on the pendulum
    G[4, 2] = 1.0 / params.tau  # dp disturbance through the lag
    Qc = np.diag([k.force_noise**2, k.torque_noise**2, k.pressure_noise**2])
    Qd = G @ Qc @ G.T * period
    return Qd + np.eye(n) * k.riccati_floor * np.trace(Qd)


def kalman_gain(Ad: np.ndarray, Bd: np.ndarray, C: np.ndarray, cfg: EstimatorConfig,
                period: float, params) -> np.ndarray:
    """Steady-state (current-estimator) gain M, x+ = x- + M (y - C x-)."""
    k = cfg.kalman
    Qd = process_noise(Ad, cfg, period, params)
    Rd = np.diag([k.slider_noise**2, k.angle_noise**2, k.dp_noise**2])
    P = scipy.linalg.solve_discrete_are(Ad.T, C.T, Qd, Rd)  # a-priori covariance
    return P @ C.T @ np.linalg.inv(C @ P @ C.T + Rd)
