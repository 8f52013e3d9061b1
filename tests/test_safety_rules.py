"""One test per safety rule, at the level where the rule lives, each failing when the rule breaks.

Issue 13's mutation audit found rules that could break without any test noticing; each test
here is named for the rule it guards and was checked against the mutant that breaks it
(tools/mutation/README.md). Pure steps are tested directly (valve, limits, window, cycle,
runner, ValveGuard, config validation); where a rule has a consequence on the rig side, the
simulated rig is stepped in lock step with the real control path (CycleRunner + SimBackend),
and the daemon's exit path runs in process on the same backend. Fast: the whole file runs in
seconds, so the mutation run can use it for every mutant.
"""

from __future__ import annotations

import functools
import io
import json
import math
import sys

import pytest

from drivers.base import ConversionTimeout, DriverError, FrameCorrupt, LinkLost, LinkTimeout
from drivers.sim.backend import SimBackend
from pendctl.config import Config, LimitsConfig, ValveConfig, load_config
from pendctl.control.cycle import ControlCycle
from pendctl.control.safety import FAULT, IDLE, RUNNING, ArmingWindow, LimitCheck
from pendctl.control.valve import ValveOutput
from pendctl.daemon.supervisor import Daemon, ValveGuard
from pendctl.design import DesignReport, design
from pendctl.errors import ConfigError
from pendctl.runner import CycleRunner
from tests.conftest import CONFIG, load

LSB = 10.0 / 4095  # one D/A code of the shipped 12-bit 0..10 V valve output
CHANNEL_NAMES = ("slider", "angle", "pressure_a", "pressure_b")


# ============================================================================ helpers
@functools.cache
def _config(*overrides: str) -> Config:
    """The shipped config with overrides, loaded once per process (a Config is frozen)."""
    return load(*overrides)


@functools.cache
def _design(*overrides: str) -> DesignReport:
    """The LQR/Kalman design of that config, once per process: the mutation run starts this
    file for every mutant, and the design is not what these tests are about."""
    return design(_config(*overrides))


def _cycle(*overrides: str) -> ControlCycle:
    return ControlCycle(_config(*overrides), report=_design(*overrides))


def _volts(cyc: ControlCycle, q1: float = 0.0, q2: float = 0.0, pa: float = 3e5,
           pb: float = 3e5) -> tuple[float, ...]:
    """What the A/D reads for this pose (the inverse of the cycle's own sensor map)."""
    return cyc.sensors.to_volts(q1, q2, pa, pb)


def _driven(*overrides: str) -> tuple[ControlCycle, float]:
    """A cycle RUNNING whose last command is far from the null (the angle well off upright).

    A trip that returned the last command instead of the null would be invisible if the last
    command were the null already; this makes it visible."""
    cyc = _cycle("limits.arm_hold_s=0", *overrides)
    assert cyc.u == 0.0  # before any command the estimator is told the valve is at its null
    v = cyc.step(_volts(cyc, q2=0.02), 0.0)  # inside the capture window (0.03 rad): arms now
    assert cyc.state == RUNNING and cyc.valve_v == v
    assert cyc.u == pytest.approx(v - cyc.valve.null, abs=1e-12)  # the arming cycle's command too
    v = cyc.step(_volts(cyc, q2=0.02), cyc.period)
    assert cyc.state == RUNNING
    assert abs(v - cyc.valve.null) > 1.0, v
    # what the cycle remembers of it: the volts written, and (for the estimator's model) the
    # command around the null that was really sent, after the clamp and the D/A step
    assert cyc.valve_v == v and cyc.u == pytest.approx(v - cyc.valve.null, abs=1e-12)
    return cyc, v


class ScriptedSim(SimBackend):
    """The real simulated backend, with a call log and faults raised on chosen calls.

    ``fail_read[n]`` / ``fail_write[n]``: the exception the n-th read / write (from 1) raises
    instead of doing its work; ``fail_safe``: raised by every safe()."""

    def __init__(self, cfg, **kw):
        super().__init__(cfg, mode="lockstep", **kw)
        self.calls: list[str] = []
        self.written: list[float] = []
        self.fail_read: dict[int, DriverError] = {}
        self.fail_write: dict[int, DriverError] = {}
        self.fail_safe: DriverError | None = None
        self.on_read = None
        self._n_read = self._n_write = 0

    def open(self):
        self.calls.append("open")
        super().open()

    def read(self):
        self._n_read += 1
        if self.on_read is not None:
            self.on_read(self._n_read)
        exc = self.fail_read.get(self._n_read)
        if exc is not None:
            self.calls.append(f"read!{exc.reason}")
            raise exc
        self.calls.append("read")
        return super().read()

    def write(self, volts):
        self._n_write += 1
        exc = self.fail_write.get(self._n_write)
        if exc is not None:
            self.calls.append(f"write!{exc.reason}")
            raise exc
        self.calls.append("write")
        self.written.append(volts)
        super().write(volts)

    def safe(self):
        self.calls.append("safe")
        if self.fail_safe is not None:
            raise self.fail_safe
        super().safe()

    def close(self):
        self.calls.append("close")
        super().close()


def _runner(*overrides: str) -> tuple[CycleRunner, ScriptedSim]:
    sets = ("limits.arm_hold_s=0", "rig.sensors.slider.noise=0", "rig.sensors.angle.noise=0", *overrides)
    cfg = _config(*sets)
    be = ScriptedSim(cfg)
    runner = CycleRunner(be, _cycle(*sets))
    be.open()
    return runner, be


def _run_driven(runner: CycleRunner, be: ScriptedSim, angle: float = 0.02, ticks: int = 3) -> float:
    """Stand the simulated pendulum at ``angle`` and run until the valve is driven off null."""
    be.rig.plant.set_state((0.0, 0.0, angle, 0.0, 0.0))
    v = None
    for k in range(ticks):
        v = runner.tick(k * runner.cycle.period)
    assert runner.cycle.state == RUNNING
    assert v is not None and abs(be.rig.valve_v - runner.cycle.valve.null) > 1.0, be.rig.valve_v
    return v


# ============================================================================ valve output
def _smallest_code_at_or_above(volts: float, cfg: ValveConfig) -> int:
    lsb = (cfg.dac_max - cfg.dac_min) / ((1 << cfg.dac_bits) - 1)
    return math.ceil((volts - cfg.dac_min) / lsb - 1e-9)


@pytest.mark.parametrize("vmin", [2.0, 2.001, 2.0012, 3.3333, 0.5])
def test_lower_clamp_never_below_min_voltage_by_one_code(vmin):
    cfg = _config(f"valve.min_voltage={vmin}").valve
    valve = ValveOutput(cfg)
    lsb = (cfg.dac_max - cfg.dac_min) / ((1 << cfg.dac_bits) - 1)
    lowest = cfg.dac_min + _smallest_code_at_or_above(vmin, cfg) * lsb
    assert lowest >= vmin - 1e-12
    for u in (-100.0, -math.inf, vmin - valve.null - 0.4 * lsb, vmin - valve.null - 0.6 * lsb):
        v = valve.command(u)
        assert v >= vmin - 1e-12, (u, v)
        assert v == pytest.approx(lowest, abs=1e-9), (u, v)  # the lowest code allowed, not one below
    assert valve.saturated


@pytest.mark.parametrize("vmax", [8.0, 7.999, 7.9988, 6.6667, 9.5])
def test_upper_clamp_never_above_max_voltage_by_one_code(vmax):
    cfg = _config(f"valve.max_voltage={vmax}").valve
    valve = ValveOutput(cfg)
    lsb = (cfg.dac_max - cfg.dac_min) / ((1 << cfg.dac_bits) - 1)
    highest = cfg.dac_min + math.floor((vmax - cfg.dac_min) / lsb + 1e-9) * lsb
    for u in (100.0, math.inf, vmax - valve.null + 0.4 * lsb, vmax - valve.null + 0.6 * lsb):
        v = valve.command(u)
        assert v <= vmax + 1e-12, (u, v)
        assert v == pytest.approx(highest, abs=1e-9), (u, v)
    assert valve.saturated


def _ulps_around(x: float, n: int = 300) -> list[float]:
    """The ``2 n + 1`` floats nearest ``x``: the exact edge where a clamp's comparison flips."""
    out, lo, hi = [x], x, x
    for _ in range(n):
        lo, hi = math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)
        out += [lo, hi]
    return out


@pytest.mark.parametrize("span", [("0.0", "10.0"), ("2.0", "8.0"), ("2.001", "7.999")])
def test_no_float_at_the_clamp_edges_gets_a_code_outside_the_span(span):
    """At the half-step past the top code (and below the bottom one) the comparison flips;
    every float there must still give a code inside [min_voltage, max_voltage]."""
    cfg = _config(f"valve.min_voltage={span[0]}", f"valve.max_voltage={span[1]}").valve
    valve = ValveOutput(cfg)
    lsb = (cfg.dac_max - cfg.dac_min) / ((1 << cfg.dac_bits) - 1)
    for code_edge in ((valve.volts(math.inf) - cfg.dac_min) / lsb + 0.5,
                      (valve.volts(-math.inf) - cfg.dac_min) / lsb - 0.5):
        for wanted in _ulps_around(cfg.dac_min + code_edge * lsb):
            v = valve.volts(wanted)
            assert cfg.min_voltage - 1e-12 <= v <= cfg.max_voltage + 1e-12, (wanted, v)


def test_every_code_next_to_the_clamps_is_still_reachable():
    """The clamp takes only what is outside the span: the codes just inside its edges come out
    as asked, unsaturated."""
    cfg = _config("valve.min_voltage=2.0", "valve.max_voltage=8.0").valve
    valve = ValveOutput(cfg)
    lsb = (cfg.dac_max - cfg.dac_min) / ((1 << cfg.dac_bits) - 1)
    lo = _smallest_code_at_or_above(cfg.min_voltage, cfg)
    hi = math.floor((cfg.max_voltage - cfg.dac_min) / lsb + 1e-9)
    for code in (lo, lo + 1, lo + 2, hi - 2, hi - 1, hi):
        v = valve.volts(cfg.dac_min + code * lsb)
        assert v == pytest.approx(cfg.dac_min + code * lsb, abs=1e-9), code
        assert not valve.saturated, code  # asking for a code inside the span is not saturation
    valve.volts(cfg.dac_min + (hi + 0.6) * lsb)
    assert valve.saturated
    valve.volts(cfg.dac_min + (lo - 0.6) * lsb)
    assert valve.saturated


def test_a_dac_range_not_starting_at_zero_keeps_the_codes_on_its_own_grid():
    """A D/A whose code 0 is 1 V: volts = dac_min + code * (dac_max - dac_min) / 4095, and the
    null is the code nearest 5 V on that grid, not a code of the 0..10 V grid."""
    cfg = _config("valve.dac_min=1.0", "valve.min_voltage=1.0").valve
    valve = ValveOutput(cfg)
    lsb = 9.0 / 4095
    for u in (0.0, 0.3, -1.7, 2.2, -100.0, 100.0):
        v = valve.command(u)
        code = (v - cfg.dac_min) / lsb
        assert code == pytest.approx(round(code), abs=1e-6), (u, v)
        assert cfg.min_voltage - 1e-12 <= v <= cfg.max_voltage + 1e-12
    assert abs(valve.null - 5.0) <= lsb / 2
    assert valve.command(1.0) == pytest.approx(valve.null + round(1.0 / lsb) * lsb, abs=1e-9)
    assert valve.command(-100.0) == pytest.approx(1.0)


def test_valve_rounds_to_the_nearest_dac_code_not_down():
    valve = ValveOutput(load().valve)
    null = valve.null
    assert valve.command(0.6 * LSB) == pytest.approx(null + LSB, abs=1e-9)  # truncation gives null
    assert valve.command(0.4 * LSB) == pytest.approx(null, abs=1e-9)
    assert valve.command(-0.6 * LSB) == pytest.approx(null - LSB, abs=1e-9)
    assert valve.command(-0.4 * LSB) == pytest.approx(null, abs=1e-9)
    assert valve.command(2.5 * LSB + 0.1 * LSB) == pytest.approx(null + 3 * LSB, abs=1e-9)
    assert not valve.saturated


def test_the_null_is_the_dac_code_nearest_null_voltage():
    valve = ValveOutput(load().valve)
    assert abs(valve.null - 5.0) <= LSB / 2
    assert valve.command(0.0) == valve.null
    assert valve.command(float("nan")) == valve.null


def test_inside_the_span_is_not_saturated_and_the_edges_are():
    valve = ValveOutput(load("valve.min_voltage=2.0", "valve.max_voltage=8.0").valve)
    assert not valve.saturated  # nothing asked yet (the null is inside the span)
    valve.command(1.0)
    assert not valve.saturated
    valve.command(-50.0)
    assert valve.saturated
    valve.command(0.0)
    assert not valve.saturated
    valve.command(50.0)
    assert valve.saturated


# ============================================================================ limits
def _limits(**kw) -> LimitCheck:
    return LimitCheck(LimitsConfig(**kw))


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_stroke_limit_trips_on_both_sides_of_the_centre(sign):
    lim = _limits(stroke=0.2)
    assert lim.motion(sign * 0.2, 0.0) == ""  # at the limit: still inside
    assert lim.motion(sign * 0.2000001, 0.0) == "stroke"
    assert lim.motion(sign * 0.19, 0.0) == ""


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_angle_limit_trips_on_both_sides_of_upright(sign):
    lim = _limits(angle=0.35)
    assert lim.motion(0.0, sign * 0.35) == ""
    assert lim.motion(0.0, sign * 0.3500001) == "angle"
    assert lim.motion(0.1, sign * 0.34) == ""


@pytest.mark.parametrize("pa,pb", [(8.0e5 + 1, 3e5), (3e5, 8.0e5 + 1), (-1.0e5 - 1, 3e5),
                                   (3e5, -1.0e5 - 1)])
def test_pressure_limit_trips_on_either_chamber_above_max_or_below_min(pa, pb):
    lim = _limits(pressure_min=-1.0e5, pressure_max=8.0e5)
    assert lim.pressure(pa, pb) == "pressure"


def test_pressure_at_the_limits_is_inside():
    lim = _limits(pressure_min=-1.0e5, pressure_max=8.0e5)
    assert lim.pressure(8.0e5, -1.0e5) == "" and lim.pressure(-1.0e5, 8.0e5) == ""
    assert lim.pressure(3e5, 3e5) == ""


@pytest.mark.parametrize("chamber", ["pa", "pb"])
@pytest.mark.parametrize("state", [IDLE, RUNNING])
def test_pressure_limit_trips_the_cycle_in_idle_and_running(chamber, state):
    cyc, _ = _driven() if state == RUNNING else (_cycle(), None)
    cfg = cyc.cfg.limits
    high = {"pa": 3e5, "pb": 3e5, chamber: cfg.pressure_max + 2e4}
    assert cyc.step(_volts(cyc, **high), 1.0) == cyc.valve.null
    assert cyc.state == FAULT and cyc.latch.reason == "pressure"
    assert cyc.latch.values["state_before"] == state


def test_pressure_below_min_trips_the_cycle():
    cyc = _cycle("limits.pressure_min=0.0")  # 0 Pa gauge is 1.0 V: below it the rails are still live
    assert cyc.step(_volts(cyc, pa=-2e4), 0.0) == cyc.valve.null
    assert cyc.state == FAULT and cyc.latch.reason == "pressure"


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_stroke_limit_trips_the_running_cycle_on_both_sides(sign):
    cyc, _ = _driven()
    cyc.step(_volts(cyc, q1=sign * (cyc.cfg.limits.stroke + 0.005), q2=0.02), 1.0)
    assert cyc.state == FAULT and cyc.latch.reason == "stroke"


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_angle_limit_trips_the_running_cycle_on_both_sides(sign):
    cyc, _ = _driven()
    cyc.step(_volts(cyc, q2=sign * cyc.cfg.limits.angle * 1.02), 1.0)
    assert cyc.state == FAULT and cyc.latch.reason == "angle"


def test_motion_limits_do_not_trip_while_idle():
    """IDLE: the pendulum hangs or is being stood up by hand; only the window arms it."""
    cyc = _cycle()
    for _ in range(5):
        assert cyc.step(_volts(cyc, q1=cyc.cfg.limits.stroke + 0.01, q2=0.45), 0.0) == cyc.valve.null
    assert cyc.state == IDLE


def test_latency_at_the_limit_is_tolerated_beyond_it_trips():
    cyc, _ = _driven()
    limit = cyc.cfg.limits.max_latency_ms * 1e-3
    cyc.step(_volts(cyc, q2=0.02), 1.0, lateness=limit)
    assert cyc.state == RUNNING
    cyc.step(_volts(cyc, q2=0.02), 1.0, lateness=limit * 1.001)
    assert cyc.state == FAULT and cyc.latch.reason == "latency"
    v = cyc.latch.values  # the trip says how late, in ms, against the limit
    assert v["late_ms"] == pytest.approx(limit * 1.001e3) and v["limit_ms"] == pytest.approx(limit * 1e3)


# ============================================================================ the capture window
def test_arming_window_leaving_it_restarts_the_hold():
    cyc = _cycle("limits.arm_hold_s=0.1")
    cfg = cyc.cfg
    n = math.ceil(0.1 * cfg.controller.rate_hz)
    for _ in range(n - 1):
        cyc.step(_volts(cyc), 0.0)
    cyc.step(_volts(cyc, q2=cfg.limits.arm_angle * 1.5), 0.0)  # one cycle outside
    for _ in range(n - 1):
        cyc.step(_volts(cyc), 0.0)
        assert cyc.state == IDLE  # 2n - 2 cycles inside, but not n in a row
    cyc.step(_volts(cyc), 0.0)
    assert cyc.state == RUNNING and cyc.arms == 1


def test_arming_window_counts_consecutive_cycles_only():
    w = ArmingWindow(LimitsConfig(arm_hold_s=0.05), 0.01)  # 5 cycles
    for _ in range(4):
        assert not w.update(0.0, 0.0)
    assert not w.update(0.0, 0.5)
    assert w.held == 0
    for _ in range(4):
        assert not w.update(0.0, 0.0)
    assert w.update(0.0, 0.0)
    assert w.update(0.0, 0.0) and w.held == 6  # held longer than arm_hold_s: still held


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_arming_window_ignores_nothing_the_slider_must_be_inside_arm_stroke(sign):
    cyc = _cycle("limits.arm_hold_s=0.05")
    cfg = cyc.cfg
    q1 = sign * (cfg.limits.arm_stroke + 0.01)  # outside the window, inside the stroke limit
    for _ in range(100):
        assert cyc.step(_volts(cyc, q1=q1), 0.0) == cyc.valve.null
    assert cyc.state == IDLE and cyc.arms == 0


def test_arming_window_is_around_the_slider_reference():
    ref, arm = 0.08, 0.03
    w = ArmingWindow(LimitsConfig(arm_stroke=arm, arm_hold_s=0.0), 0.005, slider_reference=ref)
    assert w.inside(ref, 0.0) and w.inside(ref + 0.9 * arm, 0.0) and w.inside(ref - 0.9 * arm, 0.0)
    assert not w.inside(0.0, 0.0)  # the stroke centre is outside a window around 0.08 m
    assert not w.inside(ref + arm, 0.0) and not w.inside(ref - arm, 0.0)  # the edge is outside
    cyc = _cycle(f"controller.slider_reference={ref}", f"limits.arm_stroke={arm}", "limits.arm_hold_s=0")
    cyc.step(_volts(cyc, q1=0.0), 0.0)
    assert cyc.state == IDLE
    cyc.step(_volts(cyc, q1=ref), 0.0)
    assert cyc.state == RUNNING


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_arming_window_needs_the_angle_inside_arm_angle(sign):
    arm = 0.03
    w = ArmingWindow(LimitsConfig(arm_angle=arm, arm_hold_s=0.0), 0.005)
    assert w.inside(0.0, sign * 0.99 * arm)
    assert not w.inside(0.0, sign * arm)  # the edge is outside
    assert not w.inside(0.0, sign * 1.5 * arm)


def test_zero_arm_hold_arms_on_the_first_cycle_inside_the_window_and_never_outside():
    cyc = _cycle("limits.arm_hold_s=0")
    for _ in range(20):
        assert cyc.step(_volts(cyc, q2=cyc.cfg.limits.arm_angle * 1.5), 0.0) == cyc.valve.null
    assert cyc.state == IDLE
    cyc.step(_volts(cyc), 0.0)
    assert cyc.state == RUNNING and cyc.arms == 1


def test_arming_hold_is_arm_hold_s_in_cycles_not_fewer():
    for hold, rate in ((0.5, 200.0), (0.1, 200.0), (0.012, 250.0)):
        need = math.ceil(hold * rate - 1e-9)
        cyc = _cycle(f"limits.arm_hold_s={hold}", f"controller.rate_hz={rate}")
        for k in range(need - 1):
            cyc.step(_volts(cyc), k / rate)
            assert cyc.state == IDLE, (hold, rate, k)
        cyc.step(_volts(cyc), need / rate)
        assert cyc.state == RUNNING, (hold, rate)


# ============================================================================ the trip cycle
TRIPS = {
    "stroke": lambda c: (_volts(c, q1=c.cfg.limits.stroke + 0.01, q2=0.02), 0.0),
    "angle": lambda c: (_volts(c, q2=-c.cfg.limits.angle * 1.02), 0.0),
    "pressure": lambda c: (_volts(c, q2=0.02, pa=c.cfg.limits.pressure_max + 2e4), 0.0),
    "latency": lambda c: (_volts(c, q2=0.02), c.cfg.limits.max_latency_ms * 2e-3),
    "sensor_rail": lambda c: ((0.0, 5.0, *_volts(c)[2:]), 0.0),
}


@pytest.mark.parametrize("reason", sorted(TRIPS))
def test_trip_writes_the_null_in_the_same_cycle_not_the_last_command(reason):
    cyc, last = _driven()
    volts, late = TRIPS[reason](cyc)
    v = cyc.step(volts, 1.25, late)
    assert cyc.state == FAULT and cyc.latch.reason == reason
    assert v == cyc.valve.null != last
    assert cyc.valve_v == cyc.valve.null and cyc.u == 0.0
    assert cyc.latch.t == 1.25 and cyc.latch.values["state_before"] == RUNNING  # when, and from what
    assert cyc.cycles == 3 and cyc.latch.count == 1


def test_trip_called_directly_returns_the_null():
    cyc, last = _driven()
    assert cyc.trip("backend", {"error": "test"}) == cyc.valve.null != last
    assert cyc.valve_v == cyc.valve.null and cyc.u == 0.0 and cyc.state == FAULT


def test_fault_holds_the_null_and_the_first_reason_until_reset():
    cyc, _ = _driven()
    cyc.step(TRIPS["stroke"](cyc)[0], 1.0)
    for k in range(30):  # back inside every limit and the window: still FAULT, still the null
        assert cyc.step(_volts(cyc), 1.0 + k * cyc.period) == cyc.valve.null
    assert cyc.step(TRIPS["angle"](cyc)[0], 2.0) == cyc.valve.null
    assert cyc.state == FAULT and cyc.latch.reason == "stroke" and cyc.latch.count == 1
    cyc.step(_volts(cyc), 2.1)  # back in the window (a reset is refused while a limit is broken)
    assert cyc.reset() and cyc.state == IDLE and not cyc.latch.tripped
    assert not cyc.reset()  # nothing latched: nothing to reset


def test_reset_rearms_only_through_the_window_not_at_once():
    cyc = _cycle("limits.arm_hold_s=0.05")  # 10 cycles
    for _ in range(10):
        cyc.step(_volts(cyc), 0.0)
    assert cyc.state == RUNNING
    cyc.step(TRIPS["stroke"](cyc)[0], 1.0)
    cyc.step(_volts(cyc), 1.5)  # stood back up (a reset is refused while a limit is broken)
    assert cyc.reset()
    for _ in range(9):  # inside the window, but not yet for arm_hold_s
        assert cyc.step(_volts(cyc), 2.0) == cyc.valve.null
        assert cyc.state == IDLE
    cyc.step(_volts(cyc), 2.0)
    assert cyc.state == RUNNING and cyc.arms == 2


@pytest.mark.parametrize("kind", ["kalman", "filtered_derivative"])
def test_reset_reprimes_the_estimator_no_kick_from_the_pose_before_the_fault(kind):
    cyc = _cycle(f"estimator.kind={kind}", "limits.arm_hold_s=100")
    for k in range(50):
        cyc.step(_volts(cyc, q1=0.15, q2=0.2), k * cyc.period)
    cyc.trip("test", {})
    assert cyc.reset()
    cyc.step(_volts(cyc), 1.0)  # hands stood it up: a jump of 0.15 m and 0.2 rad
    assert cyc.x[0] == pytest.approx(0.0, abs=2e-3) and cyc.x[2] == pytest.approx(0.0, abs=2e-3)
    assert abs(cyc.x[1]) < 0.05 and abs(cyc.x[3]) < 0.05, cyc.x  # not 0.15 m / 5 ms = 30 m/s


@pytest.mark.parametrize("kind", ["kalman", "filtered_derivative"])
@pytest.mark.parametrize("state", [IDLE, RUNNING])
def test_non_finite_estimate_trips_and_writes_the_null(kind, state):
    if state == RUNNING:
        cyc, last = _driven(f"estimator.kind={kind}")
    else:
        cyc, last = _cycle(f"estimator.kind={kind}"), None
        cyc.step(_volts(cyc), 0.0)
    # a numerical blow-up inside the estimator (the rails keep the inputs finite)
    if kind == "kalman":
        cyc.estimator.x[:] = [math.nan] * 5
    else:
        cyc.estimator._d2.v = math.inf
    v = cyc.step(_volts(cyc, q2=0.02), 1.0)
    assert cyc.state == FAULT and cyc.latch.reason == "non_finite"
    assert v == cyc.valve.null and v != last


def test_sensor_map_inverts_exactly_with_offsets_and_zeros_on_every_channel():
    """volts -> SI is scale * (volts - offset), the calibration zeros replacing the slider and
    angle offsets; to_volts is its inverse (the simulated rig's sensors use it)."""
    from pendctl.control.sensors import SensorMap, Zeros

    cfg = _config("sensors.pressure_a.offset=0.9", "sensors.pressure_b.offset=1.1",
                  "sensors.slider.scale=0.04", "sensors.angle.scale=0.12", "sensors.pressure_b.scale=2.4e5",
                  "limits.stroke=0.19")  # inside the slider sensor's span at 0.04 m/V
    zeros = Zeros(slider=0.3, angle=-0.2)
    with pytest.raises(AttributeError):
        zeros.slider = 0.0  # type: ignore[misc]  # a calibration, once loaded, is not changed
    m = SensorMap(cfg.sensors, zeros)
    assert (m.q1, m.q2, m.pa, m.pb, m.dp) == (0.0, 0.0, 0.0, 0.0, 0.0)  # before any reading
    m.convert((1.3, 0.8, 2.9, 2.1))
    assert m.q1 == pytest.approx(0.04 * (1.3 - 0.3)) and m.q2 == pytest.approx(0.12 * (0.8 + 0.2))
    assert m.pa == pytest.approx(2.5e5 * (2.9 - 0.9)) and m.pb == pytest.approx(2.4e5 * (2.1 - 1.1))
    assert m.dp == pytest.approx(m.pa - m.pb)
    v = m.to_volts(0.07, -0.03, 4.1e5, 1.2e5)
    assert v == pytest.approx((0.07 / 0.04 + 0.3, -0.03 / 0.12 - 0.2, 4.1e5 / 2.5e5 + 0.9,
                               1.2e5 / 2.4e5 + 1.1))
    m.convert(v)
    assert (m.q1, m.q2, m.pa, m.pb) == pytest.approx((0.07, -0.03, 4.1e5, 1.2e5))


@pytest.mark.parametrize("state", ["slider_rate", "angle_rate", "dp"])
def test_a_single_non_finite_estimate_component_trips(state):
    """Each state the check could drop, non-finite on its own (the filtered-derivative
    estimator with the measurement low-pass lets each be blown up alone)."""
    cyc = _cycle("estimator.kind=filtered_derivative", "estimator.lowpass_hz=30")
    cyc.step(_volts(cyc), 0.0)
    est = cyc.estimator
    if state == "slider_rate":
        est._d1.v = math.inf  # x[1] only
    elif state == "angle_rate":
        est._d2.v = math.inf  # x[3] only
    else:
        est._lp[2].y = math.inf  # dp: x[4] only
    cyc.step(_volts(cyc), cyc.period)
    bad = [i for i, v in enumerate(cyc.x) if not math.isfinite(v)]
    assert bad == {"slider_rate": [1], "angle_rate": [3], "dp": [4]}[state]
    assert cyc.state == FAULT and cyc.latch.reason == "non_finite"


def test_the_first_estimate_is_made_with_the_valve_at_its_null():
    """Before the first command the estimator's model must assume no command (u = 0 V)."""
    from pendctl.control.estimator import KalmanEstimator
    from pendctl.design.kalman import kalman_gain
    from pendctl.model import PlantParams

    cyc = _cycle()
    cyc.step(_volts(cyc, q1=0.01, q2=0.01), 0.0)
    r, cfg = cyc.report, cyc.cfg
    ref = KalmanEstimator(r.Ad, r.Bd, kalman_gain(r.Ad, r.Bd, r.C, cfg.estimator, cyc.period,
                                                  PlantParams.from_config(cfg)))
    s = cyc.sensors
    ref.prime(s.q1, s.q2, s.dp)
    assert cyc.x == pytest.approx(ref.update(s.q1, s.q2, s.dp, 0.0), abs=1e-12)


@pytest.mark.parametrize("channel", [0, 1, 2, 3])
@pytest.mark.parametrize("rail", ["low", "high", "nan"])
def test_sensor_rail_on_any_channel_trips_while_running_including_the_slider(channel, rail):
    cyc, last = _driven()
    c = cyc.cfg.sensors
    chan = getattr(c, CHANNEL_NAMES[channel])
    volts = list(_volts(cyc, q2=0.02))
    volts[channel] = {"low": chan.valid_min, "high": chan.valid_max, "nan": math.nan}[rail]
    assert cyc.step(tuple(volts), 1.0) == cyc.valve.null != last
    assert cyc.state == FAULT and cyc.latch.reason == "sensor_rail"
    assert cyc.latch.values["channel"] == CHANNEL_NAMES[channel]


@pytest.mark.parametrize("channel", [2, 3])
def test_a_pressure_rail_trips_even_while_idle(channel):
    cyc = _cycle()
    volts = list(_volts(cyc))
    volts[channel] = getattr(cyc.cfg.sensors, CHANNEL_NAMES[channel]).valid_min
    assert cyc.step(tuple(volts), 0.0) == cyc.valve.null
    assert cyc.state == FAULT and cyc.latch.values["channel"] == CHANNEL_NAMES[channel]


@pytest.mark.parametrize("channel", [0, 1])
def test_a_pose_rail_while_idle_holds_the_null_and_blocks_arming(channel):
    """IDLE with the slider or the pendulum beyond its sensor (hanging down): not a fault, but
    nothing arms until every channel is live and the window has been held again."""
    cyc = _cycle("limits.arm_hold_s=0.02")  # 4 cycles
    for _ in range(3):
        cyc.step(_volts(cyc), 0.0)
    volts = list(_volts(cyc))
    volts[channel] = getattr(cyc.cfg.sensors, CHANNEL_NAMES[channel]).valid_max
    for _ in range(10):
        assert cyc.step(tuple(volts), 0.0) == cyc.valve.null
        assert cyc.state == IDLE
    for _ in range(3):
        cyc.step(_volts(cyc), 0.0)
        assert cyc.state == IDLE  # the hold starts again from the first live reading
    cyc.step(_volts(cyc), 0.0)
    assert cyc.state == RUNNING


def test_sensor_rail_on_the_slider_trips_while_running():
    cyc, last = _driven()
    volts = list(_volts(cyc, q2=0.02))
    volts[0] = cyc.cfg.sensors.slider.valid_max
    assert cyc.step(tuple(volts), 1.0) == cyc.valve.null != last
    assert cyc.latch.reason == "sensor_rail" and cyc.latch.values["channel"] == "slider"


# ============================================================================ the runner
@pytest.mark.parametrize("exc", [ConversionTimeout("DRDY stuck"), LinkLost("port closed"),
                                 DriverError("generic")], ids=lambda e: e.reason)
@pytest.mark.parametrize("where", ["read", "write"])
def test_a_read_or_write_error_that_is_not_a_bad_frame_trips_at_once(exc, where):
    runner, be = _runner()
    _run_driven(runner, be)
    n = be._n_read if where == "read" else be._n_write
    getattr(be, f"fail_{where}")[n + 1] = exc
    v = runner.tick(1.0)
    assert runner.cycle.state == FAULT and runner.cycle.latch.reason == exc.reason
    assert v == runner.cycle.valve.null
    assert be.calls[-1] == "safe" and be.rig.valve_v == be.null  # the null reached the rig now
    assert runner.errors == 1 and exc.reason in runner.last_error


@pytest.mark.parametrize("exc_type", [FrameCorrupt, LinkTimeout])
@pytest.mark.parametrize("where", ["read", "write"])
def test_bad_frames_are_tolerated_up_to_the_limit_then_trip(exc_type, where):
    runner, be = _runner("limits.max_corrupt_frames=3")
    _run_driven(runner, be)
    driven = be.rig.valve_v
    n = be._n_read if where == "read" else be._n_write
    fails = getattr(be, f"fail_{where}")
    for i in range(1, 4):
        fails[n + i] = exc_type("bad")
    for _ in range(2):
        assert runner.tick(1.0) is None  # tolerated: nothing written, the D/A holds
        assert runner.cycle.state == RUNNING
    if where == "read":
        assert be.rig.valve_v == driven
    assert runner.tick(1.0) == runner.cycle.valve.null
    assert runner.cycle.state == FAULT and runner.cycle.latch.reason == exc_type.reason
    assert runner.cycle.latch.values["bad_frames_in_a_row"] == 3
    assert be.rig.valve_v == be.null


def test_a_fresh_bad_frame_counter_trips_on_exactly_the_limit_and_stays_tripped():
    from pendctl.control.safety import BadFrameCounter

    c = BadFrameCounter(3)
    assert [c.bad() for _ in range(5)] == [False, False, True, True, True]  # past it: still a trip
    assert (c.run, c.total) == (5, 5)


def test_bad_frames_from_the_first_cycle_trip_on_the_limit_and_keep_confirming_the_null():
    cfg = _config("limits.max_corrupt_frames=2")
    be = ScriptedSim(cfg)
    runner = CycleRunner(be, _cycle("limits.max_corrupt_frames=2"))
    be.open()
    be.fail_read.update({n: FrameCorrupt("bad") for n in range(1, 5)})
    assert runner.tick(0.0) is None
    assert runner.tick(0.005) == runner.cycle.valve.null and runner.cycle.state == FAULT
    assert be.calls[-1] == "safe"
    assert runner.tick(0.01) == runner.cycle.valve.null  # still bad: the null confirmed again
    assert be.calls[-1] == "safe" and runner.cycle.latch.count == 1


def test_a_good_cycle_clears_the_bad_frame_run():
    runner, be = _runner("limits.max_corrupt_frames=2")
    _run_driven(runner, be)
    for _ in range(5):
        be.fail_read[be._n_read + 1] = FrameCorrupt("bad")
        assert runner.tick(1.0) is None
        assert runner.tick(1.0) is not None  # a good frame in between: the run starts again
    assert runner.cycle.state == RUNNING and runner.bad_frames.total == 5


def test_a_backend_error_on_the_very_first_cycle_trips_at_time_zero():
    cfg = _config()
    be = ScriptedSim(cfg)
    runner = CycleRunner(be, _cycle())
    be.open()
    be.fail_read[1] = LinkLost("no reply")
    runner.tick(0.0)
    c = runner.cycle
    assert c.state == FAULT and c.latch.reason == "link_lost" and c.latch.t == 0.0
    assert c.latch.values["state_before"] == IDLE


def test_a_safe_that_fails_after_a_trip_still_latches_and_writes_nothing_more():
    runner, be = _runner()
    _run_driven(runner, be)
    be.fail_read[be._n_read + 1] = LinkLost("gone")
    be.fail_safe = LinkLost("gone")
    assert runner.tick(1.0) is None  # nothing more reached the card: the bridge watchdog's job
    assert runner.cycle.state == FAULT and runner.cycle.latch.reason == "link_lost"


def test_the_trip_nulls_the_simulated_valve_in_the_very_cycle_it_happens():
    """End to end in lock step: the rig's valve is driven, the slider crosses the stroke limit,
    and the rig's valve holds the null after that same tick (not one cycle later)."""
    runner, be = _runner()
    _run_driven(runner, be)
    cyc = runner.cycle
    q = be.rig.plant
    q.set_state((cyc.cfg.limits.stroke + 0.01, 0.0, 0.02, 0.0, q.dp))
    v = runner.tick(2.0)
    assert cyc.state == FAULT and cyc.latch.reason == "stroke"
    assert v == cyc.valve.null and be.rig.valve_v == v
    for k in range(20):  # and it stays there, the pendulum falling
        runner.tick(2.0 + k * cyc.period)
        assert be.rig.valve_v == cyc.valve.null


def test_a_link_error_nulls_the_simulated_valve_in_the_same_tick():
    runner, be = _runner()
    _run_driven(runner, be)
    be.fail_read[be._n_read + 1] = ConversionTimeout("DRDY stuck")
    runner.tick(2.0)
    assert be.rig.valve_v == be.null and be.calls[-1] == "safe"


def test_the_flight_recorder_sees_what_the_valve_got_and_how_late_the_cycle_was():
    """The telemetry a trip's recording is made of: the written volts, the state, late_ms."""
    from pendctl.telemetry import COLUMNS, Telemetry

    runner, be = _runner()
    runner.telemetry = Telemetry(100)
    be.rig.plant.set_state((0.0, 0.0, 0.02, 0.0, 0.0))
    v0 = runner.tick(0.0)  # no lateness given: 0 ms
    v1 = runner.tick(0.005, lateness=0.0125)
    rows = runner.telemetry.last()
    col = {c: i for i, c in enumerate(COLUMNS)}
    assert rows[:, col["valve_v"]].tolist() == [v0, v1]
    assert rows[:, col["late_ms"]].tolist() == pytest.approx([0.0, 12.5])
    assert rows[:, col["t_s"]].tolist() == [0.0, 0.005]
    be.fail_read[be._n_read + 1] = FrameCorrupt("bad")
    runner.tick(0.01)
    assert runner.telemetry.count == 2  # a skipped cycle is not a sample


# ============================================================================ ValveGuard
def test_valve_guard_hold_null_writes_only_the_null():
    cfg = load()
    be = ScriptedSim(cfg)
    g = ValveGuard(be, cfg.valve.null_voltage, hold_null=True)
    g.open()
    for v in (8.0, 0.0, 2.5, 10.0):
        g.write(v)
        assert be.rig.valve_v == cfg.valve.null_voltage and g.last_v == cfg.valve.null_voltage


def test_valve_guard_passes_commands_through_without_hold_null_and_remembers_them():
    cfg = load()
    be = ScriptedSim(cfg)
    g = ValveGuard(be, cfg.valve.null_voltage)
    assert g.last_v is None  # nothing written yet
    g.open()
    assert g.last_v == cfg.valve.null_voltage and be.rig.valve_v == cfg.valve.null_voltage
    g.write(7.5)
    assert be.rig.valve_v == 7.5 and g.last_v == 7.5
    g.safe()
    assert be.rig.valve_v == cfg.valve.null_voltage and g.last_v == cfg.valve.null_voltage
    g.write(3.0)
    g.close()
    assert be.rig.valve_v == cfg.valve.null_voltage and g.last_v == cfg.valve.null_voltage
    assert be.calls == ["open", "write", "safe", "write", "close", "safe"]
    assert g.name == be.name and g.simulated is True and g.stats() == be.stats()


def test_a_backend_that_does_not_say_it_is_simulated_is_treated_as_real_hardware():
    class Bare:  # no `simulated` attribute: ValveGuard must not assume a simulated rig
        name = "bare"

        def read(self):
            return (0.0, 0.0, 0.0, 0.0)

    assert ValveGuard(Bare(), 5.0).simulated is False  # type: ignore[arg-type]


def test_bench_path_never_drives_the_simulated_valve_while_the_controller_runs():
    """`pendctl bench` wraps the backend in ValveGuard(hold_null=True): the whole control path
    runs and arms, the rig's valve never leaves the null."""
    sets = ("limits.arm_hold_s=0", "rig.sensors.angle.noise=0")
    cfg = _config(*sets)
    be = ScriptedSim(cfg)
    guard = ValveGuard(be, cfg.valve.null_voltage, hold_null=True)
    runner = CycleRunner(guard, _cycle(*sets))  # type: ignore[arg-type]
    guard.open()
    be.rig.plant.set_state((0.0, 0.0, 0.02, 0.0, 0.0))
    for k in range(3):
        runner.tick(k * runner.cycle.period)
        assert be.rig.valve_v == cfg.valve.null_voltage
    assert runner.cycle.state == RUNNING and abs(runner.cycle.valve_v - cfg.valve.null_voltage) > 1.0


# ============================================================================ the daemon's exit
@pytest.fixture
def daemon_in_process(tmp_path):
    """The real Daemon in this process, lock-step sim, free-run, on a scripted backend."""
    import structlog

    made = []
    interval = sys.getswitchinterval()

    def build(*overrides: str, stop_after: int = 40):
        lc = load_config(CONFIG, [
            f"daemon.socket={tmp_path / 'd.sock'}", f"daemon.flight_recorder_dir={tmp_path / 'fr'}",
            "daemon.realtime.enabled=false", "daemon.free_run=true", "backend.sim.mode=lockstep",
            "daemon.status_interval_s=60", *overrides])
        be = ScriptedSim(lc.config)
        log = io.StringIO()
        d = Daemon(lc, backend=be, log_stream=log)
        be.on_read = lambda n: d.request_stop("test") if n >= stop_after else None
        made.append(d)
        return d, be, log

    yield build
    sys.setswitchinterval(interval)
    structlog.reset_defaults()


def _events(log: io.StringIO) -> list[dict]:
    return [json.loads(line) for line in log.getvalue().splitlines() if line.startswith("{")]


def test_loop_exit_confirms_the_null_with_safe_before_close(daemon_in_process):
    d, be, log = daemon_in_process()
    assert d.run() == 0
    tail = be.calls[len(be.calls) - 1 - be.calls[::-1].index("write"):]  # from the last write on
    assert tail[:3] == ["write", "safe", "close"], be.calls[-6:]
    assert be.rig.valve_v == be.null
    ev = {e["event"]: e for e in _events(log)}
    assert ev["stopped"]["valve_v"] == be.null and ev["stopped"]["sim_valve_v"] == be.null


@pytest.mark.slow
def test_loop_exit_null_failure_is_reported_and_close_still_runs(daemon_in_process):
    d, be, log = daemon_in_process()
    be.fail_safe = LinkLost("gone")
    assert d.run() == 1  # the null was not confirmed: exit 1, no traceback
    assert "close" in be.calls[be.calls.index("safe"):]
    ev = [e for e in _events(log) if e["event"] == "null_not_confirmed"]
    assert [e["step"] for e in ev] == ["safe", "close"] and ev[0]["reason"] == "link_lost"


def test_loop_exit_after_a_trip_with_exit_on_fault_leaves_the_valve_at_null(daemon_in_process):
    d, be, log = daemon_in_process("daemon.exit_on_fault=true", stop_after=200_000)
    be.fail_read[2] = ConversionTimeout("DRDY stuck")  # the second cycle: a trip, then the exit
    assert d.run() == 1 and d.stop_reason.startswith("trip (conversion_timeout)"), d.stop_reason
    trip = [e for e in _events(log) if e["event"] == "trip"]
    assert trip and trip[0]["action"] == "exit" and trip[0]["reason"] == "conversion_timeout"
    assert d.cycle.latch.reason == "conversion_timeout"
    assert be.calls[-3:] == ["safe", "close", "safe"] and be.rig.valve_v == be.null
    assert be.written and all(abs(v - be.null) <= LSB / 2 for v in be.written)  # tripped at once


@pytest.mark.slow
def test_a_trip_without_exit_on_fault_is_reported_as_held_and_a_broken_recorder_does_not_stop_it(
        daemon_in_process, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    d, be, log = daemon_in_process(f"daemon.flight_recorder_dir={blocker}/x", stop_after=2000)
    be.fail_read[2] = ConversionTimeout("DRDY stuck")
    assert d.run() == 0 and d.stop_reason == "test"  # the trip held FAULT; the stop came from us
    ev = _events(log)
    trip = [e for e in ev if e["event"] == "trip"]
    assert trip and trip[0]["action"] == "hold FAULT until pendctl reset"
    failed = [e for e in ev if e["event"] == "flight_recorder_failed"]
    assert failed and failed[0]["error"] == "Not a directory"  # the OS's words, not a repr
    assert be.rig.valve_v == be.null


@pytest.mark.slow
def test_the_daemon_gives_back_the_signal_handlers_it_took(daemon_in_process):
    import signal

    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    d, _, _ = daemon_in_process()
    assert d.run() == 0
    assert {s: signal.getsignal(s) for s in before} == before


@pytest.mark.slow
def test_systemd_is_told_why_the_daemon_stops(daemon_in_process, tmp_path, monkeypatch):
    import socket

    addr = str(tmp_path / "notify.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(addr)
    rx.settimeout(5.0)
    monkeypatch.setenv("NOTIFY_SOCKET", addr)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    try:
        d, _, _ = daemon_in_process()
        assert d.run() == 0
        got = []
        rx.settimeout(0.5)
        try:
            while True:
                got.append(rx.recv(4096).decode())
        except TimeoutError:
            pass
    finally:
        rx.close()
    stopping = [m for m in got if m.startswith("STOPPING=1")]
    assert stopping == ["STOPPING=1\nSTATUS=stopping (test)"], got


def test_a_backend_that_cannot_confirm_the_null_on_open_stops_the_start_with_one_line(daemon_in_process):
    from drivers.base import DeviceMissing
    from pendctl.errors import UserError

    d, be, _ = daemon_in_process()
    be.open = lambda: (_ for _ in ()).throw(LinkLost("no answer"))  # type: ignore[method-assign]
    with pytest.raises(UserError) as e:
        d.run()
    assert "the null was not confirmed, nothing started" in str(e.value) and "link_lost" in str(e.value)
    assert "read" not in be.calls  # the loop never ran
    d, be, _ = daemon_in_process()
    missing = DeviceMissing("pendctl: /dev/port: no such device")
    be.open = lambda: (_ for _ in ()).throw(missing)  # type: ignore[method-assign]
    with pytest.raises(UserError) as e:
        d.run()
    assert e.value is missing  # a user's error already says what is wrong: passed on as it is


@pytest.mark.slow
def test_a_crash_in_the_loop_still_nulls_and_closes_on_the_way_out(daemon_in_process):
    d, be, log = daemon_in_process()
    be.on_read = lambda n: (_ for _ in ()).throw(RuntimeError("bug")) if n == 5 else None
    with pytest.raises(RuntimeError):
        d.run()
    assert d.exit_code == 1
    assert be.calls[-3:] == ["safe", "close", "safe"] and be.rig.valve_v == be.null
    assert any(e["event"] == "loop_crashed" for e in _events(log))


# ============================================================================ the loop, in simulated time
class SimClock:
    """Simulated monotonic time for FixedRateLoop: its sleep advances the clock, and a tick
    can make time jump (a stall), so lateness and skipped slots are exact, not measured."""

    def __init__(self):
        self.t = 100.0
        self.slept = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        assert dt >= 0.0
        self.t += dt
        self.slept += dt


def _loop_run(monkeypatch, n_ticks: int, stall: dict[int, float] | None = None, period: float = 0.01,
              **kw):
    """Run a FixedRateLoop (period 10 ms) for ``n_ticks`` ticks in simulated time; returns the
    (t, lateness) of each tick, the loop, its stats and the watchdog/ready call log."""
    import gc
    import time as time_module

    from pendctl.daemon.loop import FixedRateLoop, LoopStats

    clock = SimClock()
    monkeypatch.setattr(time_module, "sleep", clock.sleep)
    ticks: list[tuple[float, float]] = []
    calls: list[str] = []

    def tick(t: float, late: float) -> None:
        ticks.append((t, late))
        calls.append("tick")
        gc_seen.append(gc.isenabled())
        clock.t += (stall or {}).get(len(ticks), 0.0)  # this tick took that long
        if len(ticks) >= n_ticks:
            loop.request_stop()

    stats = LoopStats(100)
    kw.setdefault("freeze_gc", False)
    loop = FixedRateLoop(period, tick, stats, clock=clock, watchdog=lambda: calls.append("wd"),
                         on_ready=lambda: calls.append("ready"), **kw)
    gc_seen: list[bool] = []
    loop.gc_seen = gc_seen  # type: ignore[attr-defined]
    loop.sim_clock = clock  # type: ignore[attr-defined]
    loop.run()
    return ticks, loop, stats, calls


def test_loop_ticks_on_its_absolute_schedule_and_passes_the_true_lateness(monkeypatch):
    ticks, loop, stats, _ = _loop_run(monkeypatch, 8, stall={4: 0.035})  # tick 4 takes 3.5 periods
    t = [round(x / 0.01, 6) for x, _ in ticks]
    late = [round(x / 0.01, 6) for _, x in ticks]
    # slots 4 and 5 were missed: skipped, not caught up in a burst; slot 6 runs 1.5 periods late
    assert t == [0, 1, 2, 3, 6.5, 7, 8, 9] and late == [0, 0, 0, 0, 2.5, 0, 0, 0]
    assert (stats.overruns, stats.missed, stats.cycles) == (1, 2, 8)
    assert not loop.running and loop.stop_requested


P64 = 1 / 64  # a period whose multiples are exact in binary: lateness lands exactly on a limit


def test_loop_a_cycle_exactly_one_period_late_is_an_overrun(monkeypatch):
    ticks, _, stats, _ = _loop_run(monkeypatch, 4, stall={2: 2 * P64}, period=P64)  # slot 1 takes 2
    assert [x / P64 for _, x in ticks] == [0, 0, 1, 0]  # exactly one period late ...
    assert [t / P64 for t, _ in ticks] == [0, 1, 3, 4]  # ... skips that slot
    assert (stats.overruns, stats.missed) == (1, 1)


def test_loop_a_cycle_exactly_at_the_watchdog_lateness_limit_still_pings(monkeypatch):
    _, loop, _, calls = _loop_run(monkeypatch, 3, stall={1: 1.5 * P64}, period=P64,
                                  watchdog_interval=P64 / 4, watchdog_max_late=P64 / 2)
    # every cycle is due a ping; the second is exactly watchdog_max_late late: it pings too
    assert calls.count("wd") == 3 and loop.watchdogs == 3, calls


def test_loop_records_its_wake_latency_exactly(monkeypatch):
    _, _, stats, _ = _loop_run(monkeypatch, 6, stall={3: 0.014})
    assert stats.wake_min == 0.0 and stats.wake_max == pytest.approx(0.004)
    # compute time is the tick's own duration on the real perf counter: a tick that does
    # nothing takes microseconds (0.5 s of slack for this VM's stalls), never a clock reading
    assert 0.0 <= stats.comp_min <= stats.comp_max < 0.5
    _, _, stats, _ = _loop_run(monkeypatch, 4, free_run=True)
    assert stats.wake_min == stats.wake_max == 0.0  # free run is never late


def test_loop_lateness_under_a_period_is_passed_on_without_skipping(monkeypatch):
    ticks, _, stats, _ = _loop_run(monkeypatch, 4, stall={2: 0.014})  # 0.4 period late
    assert [round(x / 0.01, 6) for x, _ in ticks] == [0, 1, 2.4, 3]
    assert [round(x / 0.01, 6) for _, x in ticks] == [0, 0, 0.4, 0]
    assert (stats.overruns, stats.missed) == (0, 0)


def test_free_run_loop_gives_k_periods_and_no_lateness_whatever_the_clock(monkeypatch):
    ticks, loop, stats, _ = _loop_run(monkeypatch, 5, stall={2: 0.5}, free_run=True)
    assert [round(x / 0.01, 6) for x, _ in ticks] == [0, 1, 2, 3, 4]
    assert [x for _, x in ticks] == [0.0] * 5 and stats.overruns == 0
    assert loop.sim_clock.slept == 0.0  # unpaced: the simulated rig sets the pace, not a sleep
    ticks, loop, _, _ = _loop_run(monkeypatch, 5)
    assert loop.sim_clock.slept == pytest.approx(0.04)  # paced: four periods slept between five


def test_loop_feeds_the_watchdog_on_time_and_never_from_a_late_cycle(monkeypatch):
    _, loop, _, calls = _loop_run(monkeypatch, 9, stall={5: 0.05}, watchdog_interval=0.025,
                                  watchdog_max_late=0.02)
    # slots 0..4 (pings at 0 and 30 ms, ready after the first tick), the 5th tick stalls 50 ms:
    # the next (slot 9, 40 ms late) must not ping; slot 10 on time does, then every 25 ms
    seq = "".join({"tick": "t", "wd": "w", "ready": "r"}[c] for c in calls)
    assert seq == "twr" "t" "t" "tw" "t" "t" "tw" "t" "t", seq
    assert loop.watchdogs == 3


def test_loop_without_a_watchdog_interval_never_pings(monkeypatch):
    _, loop, _, calls = _loop_run(monkeypatch, 5, watchdog_interval=0.0)
    assert "wd" not in calls and loop.watchdogs == 0 and calls.count("ready") == 1


def test_loop_restores_the_garbage_collector_it_froze(monkeypatch):
    import gc

    assert gc.isenabled()
    _, loop, _, _ = _loop_run(monkeypatch, 3, freeze_gc=True)
    assert loop.gc_seen == [False] * 3  # no collector pauses inside the loop
    assert gc.isenabled()  # and it is back on after it
    _, loop, _, _ = _loop_run(monkeypatch, 2, freeze_gc=False)
    assert loop.gc_seen == [True] * 2


def test_a_request_left_when_the_loop_stops_is_answered_not_left_hanging(monkeypatch):
    from pendctl.daemon.loop import LoopNotRunning, _Call

    _, loop, _, _ = _loop_run(monkeypatch, 1)
    c = _Call(lambda: 1)
    loop.commands.append(c)
    loop.stop_requested = True  # stops before its first cycle: the request is never run
    loop.run()
    assert c.done.is_set() and isinstance(c.error, LoopNotRunning) and not loop.commands


# ============================================================================ the PCL-812PG driver
def _card(*overrides: str, polls: int = 2, io_class=None):
    from drivers.pcl812.card import Pcl812Card
    from drivers.sim.emulator import Pcl812Emulator

    cfg = _config(*overrides)
    emu = (io_class or Pcl812Emulator)(cfg, conversion_polls=polls)
    return cfg, emu, Pcl812Card(cfg, emu)


def test_card_takes_a_reading_only_from_exactly_one_result_per_channel():
    """A reply with more (or fewer) conversion results than channels is not a reading."""
    from drivers.sim.emulator import Pcl812Emulator

    class ExtraResult(Pcl812Emulator):
        def run(self, ops):
            res = super().run(ops)
            return [*res, res[-1]] if len(res) == 4 else res

    class NoResult(Pcl812Emulator):
        def run(self, ops):
            res = super().run(ops)
            return [] if len(res) == 4 else res

    _, _, card = _card(io_class=ExtraResult)
    card.open()
    with pytest.raises(ConversionTimeout):
        card.read()
    assert card.reads == 0 and card.timeouts == 1
    cfg, _, card = _card(io_class=NoResult)
    card.open()
    with pytest.raises(ConversionTimeout, match=f"A/D channel {cfg.sensors.slider.channel}:"):
        card.read()  # nothing came back: the first channel is the one that did not convert


def test_card_reselects_the_multiplexer_only_when_the_channel_changes():
    from drivers.pcl812.portio import convert

    _, _, card = _card()
    first = card.convert_op(1)
    again = card.convert_op(1)  # same channel, same gain: no mux/gain write, no settle
    p = card.poll_max
    assert first == convert(card.base, 1, card.gain_code, p, card.settle_us, True, True)
    assert again == convert(card.base, 1, card.gain_code, p, card.settle_us, False, False)
    assert card.convert_op(2) == convert(card.base, 2, card.gain_code, p, card.settle_us, False, True)


def test_card_reads_every_channel_into_its_own_slot():
    """Slider, angle and both chambers differ here (dp != 0): each reading is its own channel's."""
    sets = ("rig.sensors.slider.noise=0", "rig.sensors.angle.noise=0", "rig.sensors.pressure_a.noise=0",
            "rig.sensors.pressure_b.noise=0")
    _, emu, card = _card(*sets)
    card.open()
    emu.rig.plant.set_state((0.07, 0.0, -0.12, 0.0, 2.2e5))
    emu.invalidate()
    got = card.read()
    want = emu.rig.volts()
    assert len(set(want)) == 4  # four different voltages
    assert got == pytest.approx(want, abs=1e-9), (got, want)  # the same codes, every bit of them


def test_card_mux_write_keeps_all_four_channel_bits():
    from drivers.pcl812.portio import MUX, w

    _, _, card = _card("sensors.slider.channel=15")
    assert w(card.base + MUX, 15) in card.ad_ops(15)  # channel 15, not 15 mod 15


def test_card_ignores_bits_above_the_configured_resolution():
    from drivers.sim.emulator import Pcl812Emulator

    class HighBits(Pcl812Emulator):  # a 12-bit converter read as 10 bits: bits 10, 11 set on all
        def run(self, ops):
            return [r | 0xC00 if isinstance(r, int) and r >= 0 else r for r in super().run(ops)]

    from pendctl.model.quantise import adc_volts

    cfg, _, card = _card("sensors.adc_bits=10", io_class=HighBits)
    card.open()
    fs = cfg.sensors.adc_range
    lowest, highest = adc_volts(0, fs, 10), adc_volts(1023, fs, 10)
    assert all(lowest <= v <= highest for v in card.read())


def test_card_names_the_channel_whose_conversion_timed_out():
    from drivers.pcl812.portio import POLL_TIMEOUT
    from drivers.sim.emulator import Pcl812Emulator

    class StuckAt(Pcl812Emulator):  # DRDY stuck from the n-th conversion of a batch on
        stuck_at = 0

        def run(self, ops):
            res = super().run(ops)
            return [*res[: self.stuck_at], POLL_TIMEOUT] if len(res) == 4 else res

    for n in range(4):
        cfg, emu, card = _card("sensors.slider.channel=7", io_class=StuckAt)
        emu.stuck_at = n
        card.open()
        ch = [getattr(cfg.sensors, c).channel for c in ("slider", "angle", "pressure_a", "pressure_b")][n]
        with pytest.raises(ConversionTimeout, match=f"A/D channel {ch}: DRDY"):
            card.read()


@pytest.mark.parametrize("gain", [0, 1, 2, 3, 4])
def test_card_gain_code_divides_the_full_scale_by_a_power_of_two(gain):
    sets = ("rig.sensors.slider.noise=0", "rig.sensors.angle.noise=0", f"backend.pcl812.adc_gain_code={gain}")
    cfg, emu, card = _card(*sets)
    assert card.fs == cfg.sensors.adc_range / 2**gain
    card.open()
    emu.rig.plant.set_state((0.004, 0.0, 0.0, 0.0, 0.0))  # 0.08 V on the slider: inside +-5/16 V
    emu.invalidate()
    # within a step of the rig's own 12-bit sensor model and one of the card at this gain
    assert card.read()[0] == pytest.approx(0.08, abs=10 / 4096 + card.fs / 2048)


def test_card_da_high_nibble_keeps_all_four_bits():
    from drivers.pcl812.portio import DA_HI, DA_LO, w

    _, _, card = _card()
    assert card.da_ops(0xFFF) == [w(card.base + DA_LO[card.dac_channel], 0xFF),
                                  w(card.base + DA_HI[card.dac_channel], 0x0F)]
    assert card.da_ops(0x123) == [w(card.base + DA_LO[card.dac_channel], 0x23),
                                  w(card.base + DA_HI[card.dac_channel], 0x01)]


def test_card_over_an_io_that_does_not_say_it_is_simulated_is_real_hardware():
    from drivers.pcl812.card import Pcl812Card

    assert Pcl812Card(_config(), object()).simulated is False  # type: ignore[arg-type]
    _, _, card = _card()
    assert card.simulated is True  # the emulator says so


def test_card_counts_its_reads_and_writes():
    _, _, card = _card()
    card.open()
    for v in (5.0, 6.0, 7.0):
        card.write(v)
    card.read()
    card.read()
    assert (card.stats()["writes"], card.stats()["reads"]) == (3, 2)


def test_card_clamps_its_own_writes_to_a_narrow_valve_span():
    """The driver clamps on its own too (pendctl safe, bench): never outside [min, max]."""
    _, emu, card = _card("valve.min_voltage=2.0", "valve.max_voltage=8.0")
    card.open()
    for v, want in ((0.0, 2.0), (1.99, 2.0), (-5.0, 2.0), (10.0, 8.0), (8.01, 8.0), (5.0, 5.0)):
        card.write(v)
        emu.run([])  # the posted write has landed
        assert emu.valve_volts() == pytest.approx(want, abs=10 / 4095 / 2 + 1e-9), v


@pytest.mark.parametrize("settle", [0.0, 0.5, 2.0])
def test_card_settles_the_multiplexer_for_any_positive_settle_time_and_only_then(settle):
    from drivers.pcl812.portio import delay

    _, _, card = _card(f"backend.pcl812.settle_us={settle}")
    ops = card.ad_ops(0)
    assert (delay(settle) in ops) == (settle > 0), ops


def test_check_baud_auto_skips_the_check_on_a_link_that_ignores_the_baud_rate(tmp_path):
    """`check_baud: auto` read from a YAML file (a string made at run time, not a literal)."""
    from drivers.pcl812.card import Pcl812Card
    from drivers.sim.emulator import Pcl812Emulator

    class PtyLike(Pcl812Emulator):
        baudrate = 9600  # far too slow, but a pty ignores it
        device = "/dev/pts/9"

        def ignores_baud(self):
            return "a pseudo-terminal"

    text = CONFIG.read_text().replace("check_baud: auto", "check_baud: " + "au" + "to")
    p = tmp_path / "auto.yaml"
    p.write_text(text)
    cfg = load_config(p, ["backend.kind=pcl812"]).config
    assert cfg.backend.pcl812.check_baud == "auto"
    card = Pcl812Card(cfg, PtyLike(cfg))
    card.open()
    assert card.is_open and card.stats()["link_check"] == "skipped: a pseudo-terminal"


def test_card_reports_its_slowest_conversion_not_its_last():
    _, emu, card = _card(polls=5)
    assert card.stats()["max_drdy_polls"] == 0  # nothing converted yet
    card.open()
    card.read()
    slow = card.stats()["max_drdy_polls"]
    emu.conversion_polls = 1
    card.read()
    assert slow >= 5 and card.stats()["max_drdy_polls"] == slow


def test_link_budget_figures_are_the_wire_time_against_half_the_period():
    from drivers.pcl812.protocol import wire_time_s

    _, _, card = _card("controller.rate_hz=200")
    out, back = card.cycle_bytes()
    for baud in (115200, 921600):
        b = card.link_budget(baud)
        wire = wire_time_s(out + back, baud)
        assert b["wire_ms"] == pytest.approx(wire * 1e3) and b["budget_ms"] == pytest.approx(2.5)
        assert b["fits"] == (wire <= 0.0025) and (b["bytes_out"], b["bytes_back"]) == (out, back)


def test_link_too_slow_names_the_budget_and_the_period():
    from drivers.base import LinkTooSlow
    from drivers.sim.emulator import Pcl812Emulator

    class SlowLink(Pcl812Emulator):
        baudrate = 115200
        device = "/dev/ttyS0"

    _, _, card = _card("backend.kind=pcl812", "backend.pcl812.check_baud=true", io_class=SlowLink)
    with pytest.raises(LinkTooSlow) as e:
        card.open()
    assert "over 2.5 ms (0.5 of the 5 ms control period)" in str(e.value)
    # a rate that needs exactly a standard baud rate: that one is suggested, not the next
    _, _, card = _card("backend.kind=pcl812", "backend.pcl812.check_baud=true",
                       f"controller.rate_hz={460800 / (20 * sum(card.cycle_bytes()))!r}", io_class=SlowLink)
    with pytest.raises(LinkTooSlow, match=r"at least 460800 baud \(e\.g\. 460800\)"):
        card.open()
    assert card.link_budget(460800)["fits"]  # exactly the budget fits


# ============================================================================ config validation
def _config_error(*overrides: str) -> str:
    with pytest.raises(ConfigError) as e:
        load_config(CONFIG, list(overrides))
    return str(e.value)


def test_limits_stroke_at_half_the_cylinder_is_refused():
    half = load().plant.stroke / 2
    wide = "sensors.slider.scale=0.06"  # a slider sensor that sees past the end caps
    msg = _config_error(f"limits.stroke={half}", wide)
    assert "limits.stroke" in msg and "end cap" in msg
    assert "limits.stroke" in _config_error(f"limits.stroke={half + 0.01}", wide)
    load(f"limits.stroke={half - 0.001}", wide)  # just short of the end cap: accepted


@pytest.mark.parametrize("ref", [0.16, -0.16, 0.19])
def test_slider_reference_with_its_capture_window_outside_the_stroke_limit_is_refused(ref):
    """The window around the reference must fit inside the trip limit, or arming trips."""
    assert "controller.slider_reference" in _config_error(
        f"controller.slider_reference={ref}", "limits.arm_stroke=0.05", "limits.stroke=0.2")


def test_slider_reference_whose_window_just_fits_is_accepted():
    for ref in (0.125, -0.125):  # 0.125 + 0.0625 == 0.1875 exactly, in binary too
        cfg = load(f"controller.slider_reference={ref}", "limits.arm_stroke=0.0625", "limits.stroke=0.1875")
        assert cfg.controller.slider_reference == ref


@pytest.mark.parametrize("overrides", [("valve.min_voltage=5.5",), ("valve.null_voltage=4.0",
                                                                    "valve.min_voltage=4.5"),
                                       ("valve.max_voltage=4.5",), ("valve.null_voltage=9.0",
                                                                    "valve.max_voltage=8.0")])
def test_null_voltage_outside_the_command_span_is_refused(overrides):
    msg = _config_error(*overrides)
    assert "valve.null_voltage" in msg


def test_the_null_may_sit_exactly_at_its_margin_from_either_end_and_not_beyond():
    """main's rule (issue 8): the null at least 10 % of [min_voltage, max_voltage] from either
    end; exactly on that margin is allowed."""
    for null in (1.0, 9.0):
        assert load(f"valve.null_voltage={null}").valve.null_voltage == null
    for null in (0.99, 9.01):
        assert "valve.null_voltage" in _config_error(f"valve.null_voltage={null}")


def test_schema_default_null_voltage_is_the_valve_mid_position_never_zero():
    assert ValveConfig().null_voltage == 5.0
    assert ValveConfig(min_voltage=0.0, max_voltage=10.0).null_voltage == 5.0
    # a config that leaves the valve section out gets the MPYE-5's null, span and D/A
    d = ValveConfig()
    assert (d.min_voltage, d.max_voltage, d.dac_bits, d.dac_min, d.dac_max) == (0.0, 10.0, 12, 0.0, 10.0)


@pytest.mark.parametrize("section", ["valve", "limits"])
def test_schema_defaults_are_the_shipped_configs_values(section):
    """A config that leaves a key out gets what config/pendulum.yaml documents for it: a
    default that drifted from the documented value would go unnoticed, since every shipped
    config sets every key."""
    from pendctl.config import LimitsConfig, yaml_load

    model = {"valve": ValveConfig, "limits": LimitsConfig}[section]
    shipped = yaml_load(CONFIG.read_text())[section]  # the config loader's YAML (1e5 is a number)
    assert model() == model.model_validate(shipped)


@pytest.mark.parametrize("key,overrides", [
    ("min_voltage", ("valve.min_voltage=5.0", "valve.max_voltage=5.0")),  # an empty span
    ("min_voltage", ("valve.min_voltage=-0.1",)),  # below what the D/A can produce
    ("min_voltage", ("valve.dac_max=8.0",)),  # above it (named as the span [min, max])
    ("dac_bits", ("valve.dac_bits=0",)), ("dac_bits", ("valve.dac_bits=17",)),
])
def test_valve_span_outside_the_dac_or_empty_is_refused_naming_the_key(key, overrides):
    msg = _config_error(*overrides)
    assert f"valve.{key}" in msg, msg


def test_valve_span_equal_to_the_dac_range_and_a_16_bit_dac_are_accepted():
    load("valve.min_voltage=0.0", "valve.max_voltage=10.0")  # the whole D/A range (shipped)
    assert load("valve.dac_bits=16").valve.dac_bits == 16


@pytest.mark.parametrize("dac_min", ["10.0", "10.5"])
def test_an_empty_or_inverted_dac_range_is_named_as_such(dac_min):
    """The one line names the key that is wrong (dac_min against dac_max), not a symptom."""
    assert "valve.dac_min: got" in _config_error(f"valve.dac_min={dac_min}")


@pytest.mark.parametrize("key,overrides", [
    ("arm_angle", ("limits.arm_angle=0.35", "limits.angle=0.35")),  # the window as wide as the trip
    ("arm_angle", ("limits.arm_angle=0.4", "limits.angle=0.35")),  # or wider
    ("arm_stroke", ("limits.arm_stroke=0.2", "limits.stroke=0.2")),
    ("arm_stroke", ("limits.arm_stroke=0.22", "limits.stroke=0.2")),
    ("pressure_min", ("limits.pressure_min=5e5", "limits.pressure_max=5e5")),
    ("pressure_min", ("limits.pressure_min=9e5", "limits.pressure_max=8e5")),  # inverted
    ("angle", ("limits.angle=0.0",)), ("angle", ("limits.angle=1.5708",)),  # inside (0, pi/2)
    ("max_corrupt_frames", ("limits.max_corrupt_frames=0",)), ("stroke", ("limits.stroke=0.0",)),
    ("max_latency_ms", ("limits.max_latency_ms=0.0",)), ("arm_hold_s", ("limits.arm_hold_s=-0.1",)),
])
def test_limits_that_cannot_protect_are_refused_naming_the_key(key, overrides):
    assert f"limits.{key}:" in _config_error(*overrides)


def test_limits_at_their_bounds_are_accepted():
    load("limits.angle=1.5", "limits.arm_angle=0.03")  # just inside pi/2
    load("limits.max_corrupt_frames=1", "limits.arm_hold_s=0.0")


def test_a_config_without_a_valve_section_nulls_at_5_volts(tmp_path):
    import yaml

    data = yaml.safe_load(CONFIG.read_text())
    del data["valve"]
    p = tmp_path / "novalve.yaml"
    p.write_text(yaml.safe_dump(data))
    cfg = load_config(p).config
    cyc = ControlCycle(cfg)
    assert abs(cyc.valve.null - 5.0) <= LSB / 2
    be = SimBackend(cfg)
    be.open()
    assert be.rig.valve_v == 5.0


def test_a_failed_read_trips_at_the_time_of_its_own_tick():
    """The latch records when the read failed, not the previous cycle's time."""
    from drivers.base import DriverError
    from drivers.sim.backend import SimBackend
    from pendctl.control.cycle import ControlCycle
    from pendctl.runner import CycleRunner
    from tests.conftest import load

    cfg = load("backend.sim.mode=lockstep")
    backend = SimBackend(cfg, mode="lockstep")
    cycle = ControlCycle(cfg)
    runner = CycleRunner(backend, cycle)
    backend.open()
    runner.tick(0.0)
    runner.tick(0.005)

    def broken() -> tuple[float, float, float, float]:
        raise DriverError("the card went away")

    backend.read = broken  # a real failure at the contract's boundary
    assert runner.tick(0.010) == cycle.valve.null
    assert cycle.latch.tripped and cycle.latch.t == 0.010
