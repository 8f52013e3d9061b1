"""``estimator:``: filtered derivative or steady-state Kalman filter."""

from __future__ import annotations

from typing import Annotated, Literal

from pendctl.config.base import Section, between

# filter corners [0.1 Hz, 1 kHz]: below 0.1 Hz a "derivative" lags by seconds; 1 kHz is the
# Nyquist rate of the fastest loop (2 kHz)
Corner = Annotated[float, between(0.1, 1000.0)]


class KalmanConfig(Section):
    """Steady-state Kalman filter on the discretised linear model.

    Ranges: from far below any sensor's resolution to far above the quantity's
    whole span; the ratios between them set the gain (preflight solves it).
    """

    # process noise: unmodelled force on the slider, 1 sigma [N]: 1 uN .. 10 kN
    force_noise: Annotated[float, between(1.0e-6, 1.0e4)] = 1.6
    # process noise: disturbance torque on the pendulum [N m]: 1 nN m .. 1 kN m
    torque_noise: Annotated[float, between(1.0e-9, 1.0e3)] = 0.015
    pressure_noise: Annotated[float, between(1.0e-3, 1.0e7)] = 2.3e3  # process noise on dp [Pa]
    slider_noise: Annotated[float, between(1.0e-9, 1.0)] = 1.2e-4  # measurement noise of q1 [m]
    angle_noise: Annotated[float, between(1.0e-9, 1.0)] = 5.5e-4  # measurement noise of q2 [rad]
    dp_noise: Annotated[float, between(1.0e-3, 1.0e7)] = 1.2e3  # measurement noise of dp [Pa]
    # process-noise floor: riccati_floor * trace(Qd) added to every diagonal of the discretised
    # process noise Qd, as a fraction of its trace (dimensionless). The three noises above give a Qd
    # of rank 3 (none on the slider or the angle themselves), and scipy's Riccati solver then fails
    # or returns a diverging filter on 9 % of noise settings drawn within 6 decades of the shipped
    # ones (1 in 500 within 2; with the floor 1.4 % and none); the floor makes Qd full rank. It
    # tunes the filter: trace(Qd) is dp's Pa^2, so 1e-12 is 1.84e-6 on every state of the shipped
    # model, a 1.4 mm and 1.4 mrad walk per period on the slider and the angle. [0, 1e-6]: 0 is
    # none (preflight refuses, in one line, a filter the solver cannot give); at 1e-6 the slider
    # walks 1.4 m a period
    riccati_floor: Annotated[float, between(0.0, 1.0e-6)] = 1.0e-12


class EstimatorConfig(Section):
    kind: Literal["filtered_derivative", "kalman"] = "kalman"
    derivative_cutoff_hz: Corner = 20.0  # corner of the dirty derivative s/(s/wc + 1)
    lowpass_hz: Corner | None = None  # optional first-order low-pass on q1, q2, dp
    kalman: KalmanConfig = KalmanConfig()
