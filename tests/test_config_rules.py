"""The valve and limit rules of the config schema, pinned at their exact edges.

Pure model construction (no subprocess, no YAML): fast enough to be the test selection of the
config.valve and config.limits mutation targets (tools/mutation/targets.toml). Each range is
checked on both sides of each end (the end itself, and the nearest float past it), and a refusal
must come from the key's own range (the pydantic error's location is the key), not from some
later check that happens to refuse the same value: that is the line the user reads.
"""

from __future__ import annotations

import math

import pytest
from pydantic import BaseModel, ValidationError

from pendctl.config import LimitsConfig, ValveConfig
from pendctl.errors import ConfigError
from pendctl.model.quantise import dac_code, dac_volts
from tests.conftest import load

LSB_12 = 10.0 / 4095  # one code of a 12-bit D/A over 0-10 V: the null's tolerance, written out


def up(x: float) -> float:
    return math.nextafter(x, math.inf)


def down(x: float) -> float:
    return math.nextafter(x, -math.inf)


def the_error(model: type[BaseModel], **values) -> dict:
    """The one error constructing ``model`` from ``values`` raises."""
    with pytest.raises(ValidationError) as e:
        model(**values)
    errors = e.value.errors()
    assert len(errors) == 1, errors
    return errors[0]


def range_error(model: type[BaseModel], **values) -> tuple[tuple, str]:
    """(location, pydantic error type) of the one error: ``((key,), "less_than_equal")`` for a
    key's own range."""
    err = the_error(model, **values)
    return err["loc"], err["type"]


def rule_error(model: type[BaseModel], **values) -> str:
    """The message of the cross-key rule (the model validator) that refuses ``values``."""
    err = the_error(model, **values)
    assert (err["loc"], err["type"]) == ((), "value_error"), err
    return err["msg"]


# ============================================================================ valve
VOLT_KEYS = ("null_voltage", "min_voltage", "max_voltage", "dac_min", "dac_max")
FULL_RANGE = {"min_voltage": 0.0, "max_voltage": 10.0, "dac_min": 0.0, "dac_max": 10.0}


@pytest.mark.parametrize("key", VOLT_KEYS)
def test_every_valve_voltage_is_refused_just_outside_0_to_10_V(key):
    """[0, 10] V: the PCL-812PG D/A's widest jumper range and the MPYE's command range."""
    assert range_error(ValveConfig, **{key: down(0.0)}) == ((key,), "greater_than_equal")
    assert range_error(ValveConfig, **{key: up(10.0)}) == ((key,), "less_than_equal")
    assert range_error(ValveConfig, **{key: -0.5}) == ((key,), "greater_than_equal")
    assert range_error(ValveConfig, **{key: 10.5}) == ((key,), "less_than_equal")


def test_a_valve_span_and_dac_range_of_exactly_0_to_10_V_are_accepted():
    v = ValveConfig(null_voltage=5.0, **FULL_RANGE)  # explicit: pydantic does not validate defaults
    assert (v.min_voltage, v.max_voltage, v.dac_min, v.dac_max) == (0.0, 10.0, 0.0, 10.0)


def test_the_null_margin_is_ten_percent_of_the_span_measured_from_its_own_ends():
    """A 2..10 V span: 10 % of its 8 V width is 0.8 V, so the null lies in [2.8, 9.2] V (the
    margin is a fraction of max - min, not of max + min or of the D/A range)."""
    for null in (2.8, 9.2):
        assert ValveConfig(min_voltage=2.0, null_voltage=null).null_voltage == null
    for null in (2.79, 9.21):
        msg = rule_error(ValveConfig, min_voltage=2.0, null_voltage=null)
        assert msg.startswith(f"Value error, null_voltage: got {null}, expected within [2.8, 9.2] V"), msg


def test_an_empty_or_reversed_command_span_is_refused_naming_min_voltage():
    for lo, hi in ((5.0, 5.0), (6.0, 4.0)):
        msg = rule_error(ValveConfig, min_voltage=lo, max_voltage=hi)
        assert f"min_voltage: got {lo}, expected < max_voltage ({hi})" in msg, msg


def test_an_empty_or_reversed_dac_range_is_refused_naming_dac_min():
    # dac [10, 0] with the span [0, 10]: the reversed range, not the span check, names the fault
    for lo, hi in ((10.0, 10.0), (10.0, 0.0)):
        msg = rule_error(ValveConfig, dac_min=lo, dac_max=hi)
        assert f"dac_min: got {lo}, expected < dac_max ({hi})" in msg, msg


def on_code(code: int, bits: int) -> float:
    """The volts a ``bits``-bit D/A over 0-10 V writes for ``code``: a null it writes exactly."""
    return code * 10.0 / ((1 << bits) - 1)


def test_dac_bits_is_8_to_16():
    """No D/A coarser than 8 bits drives a proportional valve (the null is checked separately)."""
    assert ValveConfig(dac_bits=8, null_voltage=on_code(128, 8)).dac_bits == 8
    assert ValveConfig(dac_bits=16, null_voltage=on_code(32768, 16)).dac_bits == 16
    # 7 and 17 bits refused as bit counts, even with a null those D/As write exactly
    assert range_error(ValveConfig, dac_bits=7, null_voltage=on_code(64, 7)) == (
        ("dac_bits",), "greater_than_equal")
    assert range_error(ValveConfig, dac_bits=17, null_voltage=on_code(65536, 17)) == (
        ("dac_bits",), "less_than_equal")


def test_the_written_null_may_be_off_by_up_to_one_12_bit_step_and_no_more():
    """An 8-bit D/A writes code 128 = 5.0196 V; a null just inside one 12-bit step (2.442 mV)
    below it is accepted, just outside refused. The edges sit 1e-4 of a step from the tolerance:
    closer than a 4094- or 4096-step tolerance (0.03 % away)."""
    written = on_code(128, 8)
    inside = ValveConfig(dac_bits=8, null_voltage=written - LSB_12 * (1 - 1e-4))
    assert inside.quantised_null() == (128, written)
    msg = rule_error(ValveConfig, dac_bits=8, null_voltage=written - LSB_12 * (1 + 1e-4))
    assert "writes code 128 = 5.0196 V for it, expected within 2.44 mV (one 12-bit step)" in msg, msg


def test_a_written_null_exactly_one_12_bit_step_off_is_accepted():
    """'Within one step' includes the step: a null of exactly 10/4095 V on an 8-bit D/A (a
    4.9 mV command span) is written as code 0 = 0 V, exactly one 12-bit step off (in floats too)."""
    v = ValveConfig(dac_bits=8, min_voltage=0.0, max_voltage=2 * LSB_12, null_voltage=LSB_12)
    code, written = v.quantised_null()
    assert (code, written) == (0, 0.0) and abs(written - v.null_voltage) == LSB_12


def test_a_null_the_dac_writes_far_off_is_refused():
    msg = rule_error(ValveConfig, dac_bits=8, null_voltage=5.0)  # code 128 = 5.0196 V: 19.6 mV off
    assert "writes code 128 = 5.0196 V" in msg, msg


@pytest.mark.parametrize("span,null", [
    ((0.0, 1e-5), 5e-6),  # half a 16-bit step above dac_min: code 0
    ((10.0 - 1e-5, 10.0), 10.0 - 5e-6),  # half a step below dac_max: the top code
    ((0.0, 10.0), 5.0),
])
def test_the_quantised_null_is_the_cards_rounding_down_to_code_0_and_up_to_the_top(span, null):
    """quantised_null repeats pendctl.model.quantise.dac_code (config cannot import it) at both
    ends of the code range, where the clamp to [0, top] acts."""
    v = ValveConfig(dac_bits=16, min_voltage=span[0], max_voltage=span[1], null_voltage=null)
    code = dac_code(null, v.dac_min, v.dac_max, 16)
    assert v.quantised_null() == (code, dac_volts(code, v.dac_min, v.dac_max, 16))
    assert code in (0, 32768, 65535)


def test_the_valve_defaults_pass_their_own_ranges():
    """pydantic does not validate defaults: a default outside its range would go unnoticed."""
    assert ValveConfig.model_validate(ValveConfig().model_dump()) == ValveConfig()


# ============================================================================ limits
# key: (lower end, lower end open?, upper end, upper end open?, other keys a value there needs);
# the refusal must be the key's own range even where a later rule would refuse it too (stroke 0
# is also narrower than arm_stroke, arm_stroke 2.5 + 1 ulp wider than any stroke)
LIMIT_RANGES = {
    "stroke": (0.0, True, 2.5, False, {"arm_stroke": 1e-10}),
    "angle": (0.0, True, math.pi / 2, True, {"arm_angle": 1e-10}),
    "pressure_min": (-1.05e5, False, 2.0e6, False, {"pressure_max": 2.0e6}),
    "pressure_max": (-1.05e5, False, 2.0e6, False, {"pressure_min": -1.05e5}),
    "max_latency_ms": (0.0, True, 250.0, False, {}),
    "max_corrupt_frames": (1, False, 50, False, {}),
    "arm_angle": (0.0, True, 1.0, False, {"angle": 1.2}),
    "arm_stroke": (0.0, True, 2.5, False, {"stroke": 2.5}),
    "arm_hold_s": (0.0, False, 600.0, False, {}),
    "max_overrun_fraction": (0.0, True, 1.0, False, {}),
    "overrun_window_s": (0.0, True, 60.0, False, {}),
    "max_valve_swings": (1, False, 10000, False, {"valve_swing_window_s": 60.0}),
    "valve_swing_window_s": (0.0, True, 60.0, False, {"max_valve_swings": 1}),
}


# (key, value, other keys that value needs): each end of each range, or the float just inside
# an open end (a positive limit as small as the range allows: 1e-9 where a capture window must
# fit inside it)
ACCEPTED = [
    ("stroke", 1e-9, {"arm_stroke": 1e-10}), ("stroke", 2.5, {}),
    ("angle", 1e-9, {"arm_angle": 1e-10}), ("angle", down(math.pi / 2), {}),
    ("pressure_min", -1.05e5, {}), ("pressure_min", down(2.0e6), {"pressure_max": 2.0e6}),
    ("pressure_max", up(-1.05e5), {"pressure_min": -1.05e5}), ("pressure_max", 2.0e6, {}),
    ("max_latency_ms", up(0.0), {}), ("max_latency_ms", 250.0, {}),
    ("max_corrupt_frames", 1, {}), ("max_corrupt_frames", 50, {}),
    ("arm_angle", up(0.0), {}), ("arm_angle", 1.0, {"angle": 1.2}),
    ("arm_stroke", up(0.0), {}), ("arm_stroke", down(2.5), {"stroke": 2.5}),
    ("arm_hold_s", 0.0, {}), ("arm_hold_s", 600.0, {}),
    ("max_overrun_fraction", up(0.0), {}), ("max_overrun_fraction", 1.0, {}),
    ("overrun_window_s", up(0.0), {}), ("overrun_window_s", 60.0, {}),
    ("max_valve_swings", 1, {}), ("max_valve_swings", 10000, {}),
    ("valve_swing_window_s", up(0.0), {}), ("valve_swing_window_s", 60.0, {}),
]


@pytest.mark.parametrize("key,value,others", ACCEPTED)
def test_each_limit_is_accepted_at_its_closed_ends_and_just_inside_its_open_ones(key, value, others):
    assert getattr(LimitsConfig(**{key: value}, **others), key) == value


def past(edge: float, lower: bool) -> float:
    """The nearest value outside a closed end: one integer or one float step."""
    if isinstance(edge, int):
        return edge - 1 if lower else edge + 1
    return down(edge) if lower else up(edge)


@pytest.mark.parametrize("key", LIMIT_RANGES)
def test_each_limit_is_refused_by_its_own_range_at_its_open_ends_and_just_past_its_closed_ones(key):
    lo, lo_open, hi, hi_open, others = LIMIT_RANGES[key]
    below = lo if lo_open else past(lo, True)
    above = hi if hi_open else past(hi, False)
    assert range_error(LimitsConfig, **{key: below}, **others) == (
        (key,), "greater_than" if lo_open else "greater_than_equal")
    assert range_error(LimitsConfig, **{key: above}, **others) == (
        (key,), "less_than" if hi_open else "less_than_equal")


def test_the_latency_and_blind_time_caps_are_250_ms():
    """MAX_LATENCY_MS, MAX_BLIND_S: a cycle 250 ms late (about twice the pendulum's 135 ms
    unstable time constant) or 250 ms of corrupt frames has lost the pendulum already."""
    assert LimitsConfig(max_latency_ms=250.0).max_latency_ms == 250.0
    assert range_error(LimitsConfig, max_latency_ms=250.5) == (("max_latency_ms",), "less_than_equal")
    # 100 Hz: 25 corrupt frames in a row are 250 ms blind, 26 are too many
    assert load("controller.rate_hz=100", "limits.max_corrupt_frames=25").limits.max_corrupt_frames == 25
    with pytest.raises(ConfigError) as e:
        load("controller.rate_hz=100", "limits.max_corrupt_frames=26")
    assert ("limits.max_corrupt_frames: got 26, expected at most 25 at controller.rate_hz 100 "
            "(that many blind cycles in a row is 250 ms without control)") in str(e.value)


def test_the_overrun_trip_defaults_are_a_quarter_of_the_periods_in_one_second():
    """A config that leaves them out gets 25 % in 1 s (config/pendulum.yaml does not set them,
    so these are what the shipped rig runs with). 25 % trips a loop whose cycle takes 1.5
    periods (it overruns one period in 3) and lets the serial bridge's measured 5 % balance;
    1 s at 200 Hz is 50 overruns, so one stall (one overrun, however long: max_latency_ms
    catches it) never trips, and a PC that cannot hold the rate is stopped within a second. A
    fraction above 1 could never be exceeded (no trip at all); a longer window lets a failing
    loop run on longer."""
    fields = LimitsConfig.model_fields
    assert fields["max_overrun_fraction"].default == 0.25
    assert fields["overrun_window_s"].default == 1.0


def test_the_limits_defaults_pass_their_own_ranges():
    """pydantic does not validate defaults: a default outside its range would go unnoticed."""
    assert LimitsConfig.model_validate(LimitsConfig().model_dump()) == LimitsConfig()
