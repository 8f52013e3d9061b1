"""Per-cycle parts: valve clamp and quantisation, estimators, the safety latch and arming."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pendctl.control.cycle import ControlCycle
from pendctl.control.estimator import FilteredDerivative
from pendctl.control.safety import FAULT, IDLE, RUNNING, BadFrameCounter, FaultLatch
from pendctl.control.sensors import SensorMap, Zeros
from pendctl.control.valve import ValveOutput
from pendctl.model.quantise import adc_code, adc_volts, dac_code, dac_volts
from tests.conftest import load


@given(st.floats(allow_nan=True, allow_infinity=True))
@pytest.mark.slow
def test_valve_output_is_always_a_dac_step_inside_the_span(u):
    cfg = load()
    valve = ValveOutput(cfg.valve)
    v = valve.command(u)
    assert cfg.valve.min_voltage <= v <= cfg.valve.max_voltage
    code = dac_code(v, cfg.valve.dac_min, cfg.valve.dac_max)
    assert dac_volts(code, cfg.valve.dac_min, cfg.valve.dac_max) == pytest.approx(v, abs=1e-12)


def test_nan_command_goes_to_the_null_never_zero():
    valve = ValveOutput(load().valve)
    assert valve.command(float("nan")) == valve.null
    assert abs(valve.null - 5.0) <= 10 / 4095


def test_narrow_valve_span_is_respected():
    valve = ValveOutput(load("valve.min_voltage=2.0", "valve.max_voltage=8.0").valve)
    assert valve.command(-100) >= 2.0 and valve.command(100) <= 8.0 and valve.saturated


def test_adc_offset_binary_matches_the_card():
    assert adc_code(-5.0, 5.0) == 0
    assert adc_code(0.0, 5.0) == 2048
    assert adc_code(5.0, 5.0) == 4095  # clipped at +FS - 1 LSB
    assert adc_volts(2048, 5.0) == 0.0
    assert adc_volts(4095, 5.0) == pytest.approx(5.0 - 10 / 4096)


def test_sensor_map_round_trips_and_dp_is_the_difference():
    m = SensorMap(load().sensors)
    v = m.to_volts(0.1, -0.05, 4e5, 1e5)
    m.convert(v)
    assert (m.q1, m.q2, m.pa, m.pb) == pytest.approx((0.1, -0.05, 4e5, 1e5))
    assert m.dp == pytest.approx(3e5)
    assert m.rail_fault(v) == -1


@pytest.mark.parametrize("channel,volts", [(0, 5.0), (1, -5.0), (2, 0.0), (3, 4.99), (1, float("nan"))])
def test_rail_readings_are_faults(channel, volts):
    m = SensorMap(load().sensors)
    v = list(m.to_volts(0, 0, 3e5, 3e5))
    v[channel] = volts
    assert m.rail_fault(tuple(v)) == channel


def test_calibration_zeros_replace_the_offsets():
    m = SensorMap(load().sensors, Zeros(slider=0.2, angle=-0.1))
    m.convert((0.2, -0.1, 1.0, 1.0))
    assert m.q1 == 0.0 and m.q2 == 0.0


def test_filtered_derivative_of_a_ramp_converges_to_its_slope():
    d = FilteredDerivative(20.0, 0.005)
    d.prime(0.0)
    for k in range(1, 200):
        v = d.update(0.3 * k * 0.005)
    assert v == pytest.approx(0.3, rel=1e-6)


def _cycle(*overrides):
    cfg = load(*overrides)
    return cfg, ControlCycle(cfg)


def _volts(cyc, q1=0.0, q2=0.0):
    return cyc.sensors.to_volts(q1, q2, 3e5, 3e5)


def test_cycle_arms_after_hold_and_trips_and_latches_on_stroke():
    cfg, cyc = _cycle("limits.arm_hold_s=0.1")
    n_hold = math.ceil(0.1 * cfg.controller.rate_hz)
    for _ in range(n_hold - 1):
        assert cyc.step(_volts(cyc), 0.0) == cyc.valve.null and cyc.state == IDLE
    cyc.step(_volts(cyc), 0.0)
    assert cyc.state == RUNNING
    assert cyc.step(_volts(cyc, q1=cfg.limits.stroke + 0.01), 1.0) == cyc.valve.null
    assert cyc.state == FAULT and cyc.latch.reason == "stroke"
    # latched: back inside the limits changes nothing
    for _ in range(50):
        assert cyc.step(_volts(cyc), 2.0) == cyc.valve.null
    assert cyc.state == FAULT
    # reset re-arms only through the window
    assert cyc.reset() and cyc.state == IDLE
    for _ in range(n_hold):
        cyc.step(_volts(cyc, q2=0.1), 3.0)  # outside the capture window
    assert cyc.state == IDLE
    for _ in range(n_hold):
        cyc.step(_volts(cyc), 4.0)
    assert cyc.state == RUNNING


def test_latency_trips_only_while_running():
    cfg, cyc = _cycle("limits.arm_hold_s=0")
    late = (cfg.limits.max_latency_ms + 1) * 1e-3
    cyc.step(_volts(cyc), 0.0)
    assert cyc.state == RUNNING
    cyc.step(_volts(cyc), 0.0, lateness=late)
    assert cyc.state == FAULT and cyc.latch.reason == "latency"


def test_a_rail_trips_while_running_or_on_a_pressure_channel_and_is_not_armable_in_idle():
    _, cyc = _cycle("limits.arm_hold_s=0.05")
    v = list(_volts(cyc))
    v[1] = 5.0  # the angle at its rail in IDLE: a fallen pendulum or a broken wire
    for _ in range(100):
        assert cyc.step(tuple(v), 0.0) == cyc.valve.null
    assert cyc.state == IDLE and not cyc.latch.tripped  # not a fault ...
    assert "angle sensor at its rail" in cyc.armable()  # ... but not armable, and said so
    assert cyc.status()["rail"]["channel"] == "angle"
    for _ in range(20):  # live again: the window arms as usual
        cyc.step(_volts(cyc), 0.0)
    assert cyc.state == RUNNING and cyc.status()["rail"] is None
    cyc.step(tuple(v), 0.0)  # while RUNNING a rail trips at once
    assert cyc.latch.reason == "sensor_rail" and cyc.latch.values["channel"] == "angle"
    _, cyc = _cycle()
    p = list(_volts(cyc))
    p[2] = 10.0  # a pressure transducer at its rail is a wire in any state
    assert cyc.step(tuple(p), 0.0) == cyc.valve.null
    assert cyc.latch.reason == "sensor_rail" and cyc.latch.values["channel"] == "pressure_a"


def test_angle_limit_trips():
    cfg, cyc = _cycle("limits.arm_hold_s=0")
    cyc.step(_volts(cyc), 0.0)
    cyc.step(_volts(cyc, q2=cfg.limits.angle * 1.01), 0.0)
    assert cyc.latch.reason == "angle"


def test_arming_is_bumpless():
    _, cyc = _cycle("limits.arm_hold_s=0.5", "estimator.kind=filtered_derivative")
    for _ in range(200):
        v = cyc.step(_volts(cyc, q1=0.01, q2=0.005), 0.0)
    # steady input, estimator primed and converged: the first command has no derivative kick
    assert cyc.state == RUNNING
    assert abs(cyc.x[1]) < 1e-3 and abs(cyc.x[3]) < 1e-3
    assert abs(v - cyc.valve.null) < 5.0


def test_fault_latch_first_trip_wins():
    latch = FaultLatch()
    assert latch.trip("stroke", {"a": 1}, 1.0)
    assert not latch.trip("angle", {}, 2.0)
    assert latch.reason == "stroke" and latch.count == 1
    latch.reset()
    assert not latch.tripped


def test_bad_frame_counter_needs_a_run():
    c = BadFrameCounter(3)
    assert not c.bad() and not c.bad()
    c.good()
    assert not c.bad() and not c.bad() and c.bad()
    assert c.total == 5


def test_kalman_and_derivative_estimators_agree_on_a_slow_ramp():
    for kind in ("kalman", "filtered_derivative"):
        _, cyc = _cycle(f"estimator.kind={kind}", "limits.arm_hold_s=100")
        T = cyc.period
        for k in range(400):
            cyc.step(_volts(cyc, q2=0.002 * math.sin(2 * math.pi * 0.5 * k * T)), k * T)
        expected = 0.002 * 2 * math.pi * 0.5 * math.cos(2 * math.pi * 0.5 * 399 * T)
        assert cyc.x[3] == pytest.approx(expected, abs=2e-3), kind
        assert np.isfinite(cyc.x).all()
