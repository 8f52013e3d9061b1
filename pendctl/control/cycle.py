"""One control cycle, the same object in the daemon, `pendctl simulate` and the HIL tests.

    volts -> sensors (SI, rails) -> estimator -> safety -> state feedback -> valve

:meth:`ControlCycle.step` is pure: no I/O, no logging, no allocation on the
normal path. It returns the valve voltage to write; anything but RUNNING
returns the null. Trips latch in :attr:`latch` for the caller to report.
"""

from __future__ import annotations

import math
from typing import Any

from pendctl.config import CHANNELS, Config
from pendctl.control.estimator import DerivativeEstimator, KalmanEstimator, kalman_gain
from pendctl.control.feedback import StateFeedback
from pendctl.control.safety import FAULT, IDLE, RUNNING, ArmingWindow, FaultLatch, LimitCheck
from pendctl.control.sensors import SensorMap, Zeros
from pendctl.control.valve import ValveOutput
from pendctl.design import DesignReport, design
from pendctl.model import PlantParams


class ControlCycle:
    """Sensors, estimator, supervisor, feedback and valve for one period."""

    def __init__(self, cfg: Config, zeros: Zeros | None = None,
                 report: DesignReport | None = None):
        self.cfg = cfg
        self.period = 1.0 / cfg.controller.rate_hz
        self.report = report if report is not None else design(cfg)
        params = PlantParams.from_config(cfg)
        self.sensors = SensorMap(cfg.sensors, zeros)
        if cfg.estimator.kind == "kalman":
            M = kalman_gain(self.report.Ad, self.report.Bd, self.report.C, cfg.estimator,
                            self.period, params)
            self.estimator: DerivativeEstimator | KalmanEstimator = KalmanEstimator(
                self.report.Ad, self.report.Bd, M)
        else:
            self.estimator = DerivativeEstimator(cfg.estimator, self.period)
        self.feedback = StateFeedback(self.report.K.ravel().tolist(), cfg.controller,
                                      params.force_per_volt)
        self.valve = ValveOutput(cfg.valve)
        self.limits = LimitCheck(cfg.limits, cfg.controller.slider_reference)
        self.window = ArmingWindow(cfg.limits, self.period, cfg.controller.slider_reference)
        self.latch = FaultLatch()
        self._max_late = cfg.limits.max_latency_ms * 1e-3
        self.state = IDLE
        self.primed = False
        self.t = 0.0  # the caller's clock at the last step [s]
        self.x = self.estimator.x  # live view of the estimate
        self.u = 0.0  # volts around the null of the last command
        self.valve_v = self.valve.null
        self.cycles = 0
        self.arms = 0

    # ------------------------------------------------------------------ per cycle
    def step(self, volts: tuple[float, ...], t: float, lateness: float = 0.0) -> float:
        """One period: returns the valve voltage to write now."""
        self.t = t
        self.cycles += 1
        if self.state == FAULT:
            return self._hold_null()
        s = self.sensors
        rail = s.rail_fault(volts)
        if rail >= 0:
            return self.trip("sensor_rail", {"channel": CHANNELS[rail], "volts": volts[rail]})
        s.convert(volts)
        if not self.primed:
            self.estimator.prime(s.q1, s.q2, s.dp)
            self.primed = True
        x = self.estimator.update(s.q1, s.q2, s.dp, self.u)
        if not math.isfinite(x[0] + x[1] + x[2] + x[3] + x[4]):
            return self.trip("non_finite", {"estimate": list(x)})
        why = self.limits.pressure(s.pa, s.pb)
        if why:
            return self.trip(why, {"pressure_a_pa": s.pa, "pressure_b_pa": s.pb})
        if self.state == RUNNING:
            why = self.limits.motion(s.q1, s.q2)
            if why:
                return self.trip(why, {"slider_m": s.q1, "angle_rad": s.q2})
            if lateness > self._max_late:
                return self.trip("latency", {"late_ms": lateness * 1e3,
                                             "limit_ms": self._max_late * 1e3})
            v = self.valve.command(self.feedback.update(x))
            self.u = v - self.valve.null
            self.valve_v = v
            return v
        if self.window.update(s.q1, s.q2):  # IDLE: arm once held in the window
            self.state = RUNNING
            self.arms += 1
            v = self.valve.command(self.feedback.update(x))
            self.u = v - self.valve.null
            self.valve_v = v
            return v
        return self._hold_null()

    def _hold_null(self) -> float:
        self.u = 0.0
        self.valve_v = self.valve.null
        return self.valve_v

    # ------------------------------------------------------------------ events
    def trip(self, reason: str, values: dict[str, Any]) -> float:
        """Latch a fault: the null now and until :meth:`reset`."""
        values = {**values, "state_before": self.state}
        self.latch.trip(reason, values, self.t)
        self.state = FAULT
        self.window.clear()
        return self._hold_null()

    def reset(self) -> bool:
        """FAULT -> IDLE; the controller re-arms only through the capture window."""
        if self.state != FAULT:
            return False
        self.latch.reset()
        self.window.clear()
        self.primed = False
        self.state = IDLE
        return True

    def status(self) -> dict[str, Any]:
        s = self.sensors
        return {
            "state": self.state,
            "cycles": self.cycles,
            "arms": self.arms,
            "slider_m": s.q1,
            "angle_rad": s.q2,
            "angle_deg": math.degrees(s.q2),
            "dp_pa": s.dp,
            "estimate": list(self.x),
            "valve_v": self.valve_v,
            "trip": {"reason": self.latch.reason, "values": self.latch.values,
                     "t": self.latch.t} if self.latch.tripped else None,
            "trips": self.latch.count,
        }
