"""kind stick (issue 11): the angle feedback raised while the slider is stuck, a pull-back at breakaway.

Plain LQR's limit cycle (README "Friction compensation"): the slider creeps, sticks with the
piston force near +Fc, and the pendulum drifts while the feedback swings the force through the
whole stiction band to -Fs. While the slider is stuck it cannot move, so extra angle gain
cannot destabilise a slide; it builds the breakaway force sooner. The unit tests pin the
switch's rules; the closed-loop ones (simulated time, the one path) hold the kind to what
`benchmarks/bench_sim.py --kinds none,stick` measured, and keep the goal rows it does not meet
as strict xfails with the figures.
"""

from __future__ import annotations

import functools
import math
import sys

import pytest

from pendctl.config import load_config
from pendctl.config.controller import StickCompensationConfig
from pendctl.control.cycle import ControlCycle
from pendctl.control.friction import StickSwitch
from tests.conftest import CONFIG, PLAIN, ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_sim import (
    MISMATCHED,
    VALVE_STD_V,
    friction_sets,
    goal_case,
    kind_sets,
    worst,
)

T = 0.005  # 200 Hz
GAIN = [-12.0, -32.0, 80.0, 7.5, 4.0e-5]  # a feedback K of the shipped shape (SI)
AREA = 1.8e-4
STILL, PUSHED = 0.0, 2.0 * 0.5 / AREA  # dp [Pa]: no force; 2 x the 0.5 N gate


def switch(**kw) -> StickSwitch:
    c = StickCompensationConfig(**{"output_cutoff_hz": 0.0, **kw})
    return StickSwitch(c, GAIN, AREA, T)


def x(q1=0.0, q2=0.0, w2=0.0, dp=STILL) -> list[float]:
    return [q1, 0.0, q2, w2, dp]


# ---------------------------------------------------------------------- the switch
def test_a_still_slider_with_no_force_on_it_is_balanced_not_stuck():
    s = switch()
    assert all(s.step(x(q2=0.01), 0.0) == 0.0 for _ in range(100))


def test_stuck_after_hold_periods_inside_the_band_with_the_force_past_the_gate():
    s = switch(boost=1.0)
    hold = round(0.05 / T)  # hold_s 0.05: 10 periods
    outs = [s.step(x(q1=1e-4, q2=0.01, dp=PUSHED), 0.0) for _ in range(hold + 1)]
    assert outs[:hold] == [0.0] * hold  # the anchoring sample, then hold - 1 inside: not yet
    assert outs[hold] == pytest.approx(-GAIN[2] * 0.01, rel=1e-12)  # boost 1 x K[q2] x q2 (w2 = 0)


def test_the_extra_gains_are_boost_times_the_feedbacks_own():
    for boost in (0.5, 2.0):
        s = switch(boost=boost, rate_cutoff_hz=99.0)
        for _ in range(11):
            out = s.step(x(q2=0.0, w2=1.0, dp=PUSHED), 0.0)
        a = math.exp(-2 * math.pi * 99.0 * T)
        w_lp = 1.0 - a ** 11  # the rate's low-pass after 11 samples of 1.0 from rest
        assert out == pytest.approx(-boost * GAIN[3] * w_lp, rel=1e-9)


def test_leaving_the_band_is_a_breakaway_the_force_is_pulled_back_for_kick_s():
    """The force at the first sample out of the band is the breakaway force F_b; for kick_s the
    command takes back kick_gain x (F - kick_ratio x F_b) while that excess keeps F_b's sign."""
    s = switch(kick_gain=0.2, kick_ratio=0.6, kick_s=0.015)  # 3 periods
    for _ in range(11):
        s.step(x(dp=PUSHED), 0.0)  # stuck and gated (q2 = 0: no extra demand)
    forces = [1.0, 0.9, 0.8, 0.7]  # [N], sliding away (each sample out of the last one's band)
    outs = [s.step(x(q1=1e-3 * (k + 1), dp=f / AREA), 0.0) for k, f in enumerate(forces)]
    assert outs[:3] == [pytest.approx(-0.2 * (f - 0.6 * 1.0)) for f in forces[:3]]
    assert outs[3] == 0.0  # the 3 periods are over
    s = switch(kick_gain=0.2, kick_ratio=0.6, kick_s=0.015)
    for _ in range(11):
        s.step(x(dp=PUSHED), 0.0)
    s.step(x(q1=1e-3, dp=1.0 / AREA), 0.0)
    assert s.step(x(q1=2e-3, dp=0.5 / AREA), 0.0) == 0.0  # below 0.6 F_b: nothing to take back
    assert s.step(x(q1=3e-3, dp=-1.0 / AREA), 0.0) == 0.0  # the other sign: not an excess either


def test_no_kick_after_an_ungated_stay():
    s = switch()
    for _ in range(20):
        s.step(x(dp=STILL), 0.0)  # still, no force: balanced
    assert s.step(x(q1=1e-3, dp=PUSHED), 0.0) == 0.0


def test_the_deadband_takes_its_width_off_the_demand():
    s = switch(deadband=0.002)
    for _ in range(11):
        out = s.step(x(q2=0.001, dp=PUSHED), 0.0)
    assert out == 0.0  # inside the deadband
    out = s.step(x(q2=0.005, dp=PUSHED), 0.0)
    assert out == pytest.approx(-GAIN[2] * (0.005 - 0.002), rel=1e-9)


def test_reset_forgets_the_anchor_the_stick_and_the_filters():
    s = StickSwitch(StickCompensationConfig(), GAIN, AREA, T)  # the shipped 20 Hz output filter
    for _ in range(30):
        s.step(x(q2=0.01, w2=0.3, dp=PUSHED), 0.0)
    assert s.step(x(q2=0.01, w2=0.3, dp=PUSHED), 0.0) != 0.0
    s.reset()
    assert s.step(x(q2=0.01, w2=0.3, dp=PUSHED), 0.0) == 0.0  # re-anchored, filters at rest


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e307])
def test_one_bad_estimate_is_forgotten_at_the_next_good_one(bad):
    s = StickSwitch(StickCompensationConfig(), GAIN, AREA, T)  # the shipped 20 Hz output filter
    good = [s.step(x(q2=0.01, w2=0.3, dp=PUSHED), 0.0) for _ in range(40)]
    assert s.step([0.0, 0.0, bad, bad, bad], 0.0) == 0.0
    after = [s.step(x(q2=0.01, w2=0.3, dp=PUSHED), 0.0) for _ in range(40)]
    assert after == good  # from rest again, exactly as the first time


def test_a_tiny_output_corner_is_a_nearly_frozen_filter_not_none():
    """1e-15 Hz passes validation; exp() rounds its pole to 1.0, so the output stays at rest,
    not the unfiltered demand that output_cutoff_hz 0 gives."""
    tiny, off = switch(output_cutoff_hz=1e-15), switch(output_cutoff_hz=0.0)
    for _ in range(20):
        a, b = tiny.step(x(q2=0.01, dp=PUSHED), 0.0), off.step(x(q2=0.01, dp=PUSHED), 0.0)
    assert a == 0.0 and b == pytest.approx(-GAIN[2] * 0.01)


def test_the_cycle_builds_it_from_the_design_gain():
    cfg = load_config(CONFIG, ["controller.friction_compensation.kind=stick"]).config
    cyc = ControlCycle(cfg)
    k = cyc.report.K.ravel()
    kind = cyc.friction._kind
    assert isinstance(kind, StickSwitch) and cyc.friction.kind == "stick"
    assert kind._angle == cfg.controller.friction_compensation.stick.boost * k[2]
    assert kind._rate == cfg.controller.friction_compensation.stick.boost * k[3]


# ---------------------------------------------------------------------- closed loop
# the goal rows and what each row achieves: tests/test_friction_comp.py, beside plain LQR's.
# These study the kind's own effect against plain LQR (PLAIN), so kind stick runs without issue
# 18's chatter governor (NO_GOV); the shipped stick + governor: the flick test below and
# test_friction_comp.test_shipped_goal_row
NO_GOV = "controller.governor.enabled=false"


@functools.cache
def _goal(fc: float, dw: float, drive: str, after_s: float = 60.0):
    return goal_case([*friction_sets(fc), f"rig.drive={drive}", NO_GOV, *kind_sets("stick")], dw=dw,
                     seed=1, after_s=after_s)


@pytest.mark.slow
@pytest.mark.parametrize("dw", [0.5, -0.5])
def test_at_2_n_it_meets_the_goal_where_plain_lqr_does_not(dw):
    """2 N, pneumatic drive: calm in 0.82 s, residual 0.16 deg, valve 0.24 V (seeds 1-3, both
    signs); plain LQR never calms there (0.28 deg at seed 1; 0.32-0.36 on the earlier edge). On
    the first-order drive it meets the goal too, with no margin to pin (0.1999 deg at seed 1:
    README), so that row is held to what it achieves in tests/test_friction_comp.py."""
    o = _goal(2.0, dw, "pneumatic")
    assert o.meets() and o.residual_deg < 0.18, o
    plain = goal_case([*friction_sets(2.0), "rig.drive=pneumatic", *PLAIN], dw=dw, seed=1, after_s=60.0)
    # 0.275 deg on the catalogue-curve drive (0.32-0.36 on the earlier fine-metering edge)
    assert not plain.meets() and plain.residual_deg > 0.25, plain


@pytest.mark.slow
@pytest.mark.parametrize("drive", ["first_order", "pneumatic"])
def test_it_cuts_plain_lqrs_limit_cycle_by_a_quarter_or_more_at_10_n_on_both_drives(drive):
    plain = worst([goal_case([*friction_sets(10.0), f"rig.drive={drive}", *PLAIN], dw=dw, seed=1,
                             after_s=20.0) for dw in (0.5, -0.5)])
    stick = worst([_goal(10.0, dw, drive, 20.0) for dw in (0.5, -0.5)])
    assert stick.residual_deg < 0.75 * plain.residual_deg, (stick, plain)


@pytest.mark.slow
@pytest.mark.parametrize("label,rig", MISMATCHED)
def test_on_the_mismatched_rigs_a_smaller_cycle_and_a_valve_under_the_goal(label, rig):
    """K +-30 %, tau x2, 10 ms delay at the design's 3 N: the residual below plain LQR's on every
    rig; the valve up to 0.05 V louder there (bench: 0.33 against 0.28 V at 10 ms), all under
    the goal's 0.5 V."""
    plain = worst([goal_case([*rig, *PLAIN], dw=dw, seed=1, after_s=10.0) for dw in (0.5, -0.5)])
    stick = worst([goal_case([*rig, NO_GOV, *kind_sets("stick")], dw=dw, seed=1, after_s=10.0)
                   for dw in (0.5, -0.5)])
    assert stick.trip is None
    assert stick.residual_deg < 0.9 * plain.residual_deg, (label, stick, plain)
    assert stick.valve_std_v <= min(VALVE_STD_V, plain.valve_std_v + 0.06), (label, stick, plain)


@pytest.mark.slow
@pytest.mark.parametrize("fc", [0.0, 5.0, 10.0])
@pytest.mark.parametrize("dw", [1.0, -1.0])
def test_a_1_rad_s_flick_is_recovered_inside_the_stroke(fc, dw):
    """With the governor (kind stick as shipped, issue 18): a flick's recovery is not chatter."""
    o = goal_case([*friction_sets(fc), *kind_sets("stick")], dw=dw, seed=1, after_s=10.0)
    assert o.trip is None
    assert o.max_slider_m < 0.75 * load_config(CONFIG).config.limits.stroke, o
    assert o.residual_deg < 1.5, o
