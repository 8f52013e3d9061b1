"""One control cycle, the same object in the daemon, `pendctl simulate` and the HIL tests.

    volts -> sensors (SI, rails) -> estimator -> safety -> state feedback -> valve

:meth:`ControlCycle.step` is pure: no I/O, no logging, no allocation on the
normal path. It returns the valve voltage to write; anything but RUNNING
returns the null. Trips latch in :attr:`latch` for the caller to report.

The sensors are converted in every state, FAULT included, so whoever re-arms
sees where the pendulum is (:meth:`ControlCycle.status`). A rail (a reading at
or past a channel's valid range) is a fault while RUNNING, and on a pressure
channel in any state (the chambers cannot leave the transducers' range: a rail
there is a wire). On the slider or the angle in IDLE it is "not armable", not a
fault: a pendulum lying fallen reads past the pot's range, and so does a broken
wire, and nothing tells the two apart electrically; either way the valve is at
its null, the status names the channel, the daemon logs ``sensor_at_rail``,
and the window cannot arm until the channel reads live again.

:meth:`ControlCycle.reset_refusal` says why a reset could not hold (a rail, a
limit still broken, the loop still overrunning) so that ``reset`` refuses it
instead of clearing a fault that trips again one cycle later.
"""

from __future__ import annotations

import math
from typing import Any

from pendctl.config import CHANNELS, Config
from pendctl.control.estimator import DerivativeEstimator, KalmanEstimator
from pendctl.control.feedback import StateFeedback
from pendctl.control.friction import FrictionCompensator
from pendctl.control.governor import ChatterGovernor
from pendctl.control.safety import (
    FAULT,
    IDLE,
    RUNNING,
    ArmingWindow,
    FaultLatch,
    LimitCheck,
    OverrunWatch,
    ValveSwingWatch,
)
from pendctl.control.sensors import SensorMap, Zeros
from pendctl.control.valve import ValveOutput
from pendctl.design import DesignReport, design
from pendctl.design.kalman import kalman_gain
from pendctl.model import PlantParams

POSE = 2  # CHANNELS[:POSE] are the slider and the angle: a rail there in IDLE is "not armable"
assert CHANNELS[:POSE] == ("slider", "angle")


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
        self.feedback = StateFeedback(self.report.K.ravel().tolist(), cfg.controller)
        # its output only while RUNNING (_command), reset on every arm, trip and reset
        self.friction = FrictionCompensator.from_config(
            cfg, 1.0 / params.force_per_volt + self.feedback.dp_gain / params.A,
            self.report.K.ravel().tolist(), params.A)
        self.valve = ValveOutput(cfg.valve)
        vc = cfg.valve
        # contracts from the output_limit, or from the valve's largest excursion (a wider bound acts on
        # nothing); its bound applies while RUNNING only, reset with the friction compensator
        self.governor = ChatterGovernor(
            cfg.controller.governor,
            cfg.controller.output_limit if cfg.controller.output_limit is not None
            else max(vc.max_voltage - vc.null_voltage, vc.null_voltage - vc.min_voltage), self.period)
        self.limits = LimitCheck(cfg.limits, cfg.controller.slider_reference)
        self.window = ArmingWindow(cfg.limits, self.period, cfg.controller.slider_reference)
        self.latch = FaultLatch()
        lim = cfg.limits
        self.overruns = OverrunWatch.for_rate(lim.max_overrun_fraction, lim.overrun_window_s,
                                              cfg.controller.rate_hz)
        self.swings = ValveSwingWatch(lim.max_valve_swings, lim.valve_swing_window_s,
                                      cfg.valve.min_voltage, cfg.valve.max_voltage)
        self._max_late = cfg.limits.max_latency_ms * 1e-3
        self.rail = -1  # the channel at a rail in the last reading, -1: all live
        self.volts: tuple[float, ...] = (math.nan,) * 4  # the last reading, as read
        self.state = IDLE
        self.primed = False
        self.t = 0.0  # the caller's clock at the last step [s]
        self.x = self.estimator.x  # live view of the estimate
        self.u = 0.0  # volts around the null of the last command
        self.valve_v = self.valve.null
        self.cycles = 0
        self.arms = 0
        # a bring-up experiment (pendctl/ident) runs in place of the feedback while RUNNING, under
        # the same supervisor; bring-up mode never arms the feedback through the capture window
        self.bring_up = cfg.ident.bring_up
        self.experiment: Any = None  # pendctl.ident.experiments.Experiment while one runs
        self.recording: Any = None  # its record (the runner writes it; pendctl.telemetry.Telemetry)
        self.exp_ref = self.exp_excite = 0.0  # its slider reference and added command now
        self.exp_code = 0

    # ------------------------------------------------------------------ per cycle
    def step(self, volts: tuple[float, ...], t: float, lateness: float = 0.0) -> float:
        """One period: returns the valve voltage to write now."""
        self.t = t
        self.cycles += 1
        self.volts = volts
        s = self.sensors
        self.rail = rail = s.rail_fault(volts)
        exp = self.experiment
        if rail == 1 and exp is not None and not exp.watch_angle:
            rail = s.rail_fault(volts, 2)  # the angle unwatched (pendulum removed): the pressures are
        s.convert(volts)  # live in every state; a railed channel is flagged by self.rail
        state = self.state
        # counted in every state (a reset checks them), a trip only outside FAULT
        if lateness >= self.period and self.overruns.overrun(t) and state != FAULT:
            return self.trip("overruns", {"overruns": self.overruns.limit + 1,
                                          "window_s": self.overruns.window,
                                          "late_ms": lateness * 1e3})
        if state == FAULT:
            return self._hold_null()
        if rail >= 0:
            if state == RUNNING or rail >= POSE:
                return self.trip("sensor_rail", {"channel": CHANNELS[rail], "volts": volts[rail]})
            self.window.clear()  # IDLE, slider or angle at a rail: not armable
            self.primed = False
            return self._hold_null()
        if not self.primed:
            self.estimator.prime(s.q1, s.q2, s.dp)
            self.primed = True
        x = self.estimator.update(s.q1, s.q2, s.dp, self.u)
        if not math.isfinite(x[0] + x[1] + x[2] + x[3] + x[4]):
            return self.trip("non_finite", {"estimate": list(x)})
        why = self.limits.pressure(s.pa, s.pb)
        if why:
            return self.trip(why, {"pressure_a_pa": s.pa, "pressure_b_pa": s.pb})
        if state == RUNNING:
            why = self.limits.motion(s.q1, s.q2 if exp is None or exp.watch_angle else 0.0)
            if why:
                return self.trip(why, {"slider_m": s.q1, "angle_rad": s.q2})
            if lateness > self._max_late:
                return self.trip("latency", {"late_ms": lateness * 1e3,
                                             "limit_ms": self._max_late * 1e3})
            if exp is None:
                u = self._command(x)
            elif exp.done:
                return self.end_experiment("done")
            else:
                u = exp.update(s.q1)
                self.exp_ref, self.exp_excite = exp.r, exp.excite_now
            v = self.valve.command(u)
            if self.swings.command(v, t):
                return self.trip("valve_chatter", {"swings": self.swings.limit + 1,
                                                   "window_s": self.swings.window, "valve_v": v})
            self.u = v - self.valve.null
            self.valve_v = v
            return v
        if not self.bring_up and self.window.update(s.q1, s.q2):  # IDLE: arm once held in the window
            self.state = RUNNING
            self.arms += 1
            self.friction.reset()
            self.governor.clear()
            self.swings.clear()
            v = self.valve.command(self._command(x))
            self.swings.command(v, t)
            self.u = v - self.valve.null
            self.valve_v = v
            return v
        return self._hold_null()

    def _command(self, x: list[float]) -> float:
        """RUNNING only: the state feedback plus the friction compensator's bounded share [V]."""
        u = self.feedback.update(x)
        gov = self.governor
        b = gov.bound
        u = b if u > b else (-b if u < -b else u)
        gov.observe(u)  # the feedback's own command: the compensator's pulses are not chatter
        return u + self.friction.update(x, u)

    def _hold_null(self) -> float:
        self.u = 0.0
        self.valve_v = self.valve.null
        return self.valve_v

    # ------------------------------------------------------------------ events
    def trip(self, reason: str, values: dict[str, Any]) -> float:
        """Latch a fault: the null now and until :meth:`reset`."""
        values = {**values, "state_before": self.state}
        if self.experiment is not None:
            values["experiment"] = self.experiment.name
        self.latch.trip(reason, values, self.t)
        self.state = FAULT
        self.window.clear()
        self._stop_experiment(f"trip: {reason}")
        self.friction.reset()
        self.governor.clear()
        self.swings.clear()
        return self._hold_null()

    # ------------------------------------------------------------------ experiments
    def start_experiment(self, exp: Any) -> str:
        """IDLE -> RUNNING ``exp`` in place of the feedback; '' or why not (then nothing changed)."""
        if not self.bring_up:
            return ("this daemon balances (ident.bring_up: false); experiments run only in a bring-up "
                    "daemon: pendctl start --config FILE --set ident.bring_up=true")
        if self.experiment is not None:
            return f"the {self.experiment.name} experiment is running"
        if self.state != IDLE:
            return f"state {self.state}, expected IDLE" + (" (pendctl reset first)" * (self.state == FAULT))
        if self.cycles == 0:
            return "no sensor reading yet"
        if self.rail >= 0 and (exp.watch_angle or self.rail != 1):
            ch = CHANNELS[self.rail]
            return f"{ch} sensor at its rail ({_v(self.volts[self.rail])} V): fix it first"
        exp.begin(self.sensors.q1)
        self.swings.clear()
        self.experiment, self.recording, self.exp_code = exp, exp.record, exp.code
        self.exp_ref, self.exp_excite = exp.r, 0.0
        self.window.clear()
        self.state = RUNNING
        return ""

    def end_experiment(self, outcome: str) -> float:
        """The experiment over (done, or aborted by its client): IDLE at the null."""
        if self.experiment is not None and self.state == RUNNING:
            self.state = IDLE
        self._stop_experiment(outcome)
        self.window.clear()
        return self._hold_null()

    def _stop_experiment(self, outcome: str) -> None:
        exp = self.experiment
        if exp is not None:
            exp.outcome = outcome
            self.experiment = None  # the runner writes this cycle's row, then lets the record go
            self.exp_ref = self.exp_excite = 0.0
            self.exp_code = 0

    def reset(self) -> bool:
        """FAULT -> IDLE, unless :meth:`reset_refusal` says it could not hold; the controller
        re-arms only through the capture window."""
        if self.state != FAULT or self.reset_refusal():
            return False
        self.latch.reset()
        self.window.clear()
        self.friction.reset()
        self.governor.clear()
        self.overruns.clear()
        self.swings.clear()
        self.primed = False
        self.state = IDLE
        return True

    def reset_refusal(self) -> str:
        """'' when a reset now would hold; else what to fix first, in one line (from the last
        reading: a channel at a rail, a trip limit still broken, the loop still overrunning)."""
        s, lim = self.sensors, self.cfg.limits
        if self.cycles == 0:
            return "no sensor reading yet"
        window = (f"stand the pendulum up (capture window |angle| < {math.degrees(lim.arm_angle):.1f} deg, "
                  f"slider within {lim.arm_stroke * 1e3:.0f} mm of the reference)")
        if self.rail >= 0:
            ch = CHANNELS[self.rail]
            c = getattr(self.cfg.sensors, ch)
            lo, hi = c.valid_min, c.valid_max
            cause = {"slider": "the slider outside the sensor's range",
                     "angle": "the pendulum outside the sensor's range"}.get(ch, "a dead transducer")
            fix = window if self.rail < POSE else "fix the sensor or its wire"
            return (f"{ch} sensor at its rail ({_v(self.volts[self.rail])} V, live range {lo:g} .. "
                    f"{hi:g} V: a broken wire, or {cause}); {fix}, then reset")
        if self.limits.pressure(s.pa, s.pb):
            return (f"chamber pressures {s.pa / 1e5:.2f} / {s.pb / 1e5:.2f} bar outside limits."
                    f"pressure_min .. pressure_max ({lim.pressure_min / 1e5:g} .. "
                    f"{lim.pressure_max / 1e5:g} bar); check the supply, then reset")
        why = self.limits.motion(s.q1, s.q2)
        if why == "angle":
            return (f"angle {math.degrees(s.q2):+.1f} deg beyond limits.angle "
                    f"{math.degrees(lim.angle):.1f} deg; {window}, then reset")
        if why == "stroke":
            return (f"slider {s.q1 * 1e3:+.0f} mm beyond limits.stroke {lim.stroke * 1e3:.0f} mm; "
                    f"{window}, then reset")
        n = self.overruns.recent(self.t)
        if n > self.overruns.limit:
            return (f"the loop overran {n} times in the last {self.overruns.window:g} s (more than "
                    f"limits.max_overrun_fraction {lim.max_overrun_fraction:g} of its periods): lower "
                    "controller.rate_hz or the load on this PC, then reset")
        return ""

    def armable(self) -> str:
        """'' when the window can arm from here (or it is not IDLE); else why not."""
        if self.state == IDLE and self.bring_up:
            return ("bring-up daemon (ident.bring_up): the feedback never arms; pendctl excite runs "
                    "experiments")
        if self.state != IDLE or self.rail < 0:
            return ""
        ch = CHANNELS[self.rail]
        return (f"{ch} sensor at its rail ({_v(self.volts[self.rail])} V): the "
                f"{'pendulum' if ch == 'angle' else 'slider'} outside the sensor's range, or a "
                "broken wire")

    def status(self) -> dict[str, Any]:
        s = self.sensors
        rail = self.rail
        return {
            "state": self.state,
            "cycles": self.cycles,
            "arms": self.arms,
            "slider_m": s.q1,
            "angle_rad": s.q2,
            "angle_deg": math.degrees(s.q2),
            "dp_pa": s.dp,
            "rail": {"channel": CHANNELS[rail], "volts": self.volts[rail]} if rail >= 0 else None,
            "estimate": list(self.x),
            "valve_v": self.valve_v,
            # the chatter governor's bound on the feedback [V from the null]; None: not contracted
            "governor_bound_v": self.governor.bound if self.governor.contracted else None,
            "window": {"inside": rail < 0 and self.window.inside(s.q1, s.q2),
                       "held_s": self.window.held * self.period,
                       "need_s": self.cfg.limits.arm_hold_s},
            "armable": self.armable(),
            "reset_refusal": self.reset_refusal() if self.state == FAULT else "",
            "overruns_recent": self.overruns.recent(self.t),
            "trip": {"reason": self.latch.reason, "values": self.latch.values,
                     "t": self.latch.t} if self.latch.tripped else None,
            "trips": self.latch.count,
            "bring_up": self.bring_up,
            "experiment": None if self.experiment is None else {
                "name": self.experiment.name, "samples": self.experiment.record.count},
        }


def _v(volts: float) -> str:
    return f"{volts:.3f}" if math.isfinite(volts) else str(volts)
