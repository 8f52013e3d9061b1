"""Friction compensation (issue 11): the goal rows, the null outside RUNNING, the bound.

The goal, in simulated time after a 0.5 rad/s flick: calm (|angle| < 0.25 deg to the end)
within 3 s, residual <= 0.2 deg over the 60 s after it, valve std <= 0.5 V, for true Coulomb
friction 0-10 N (breakaway 1.5x) with the controller designed for 3 N. The rows the shipped
controller and kind stick do not meet are xfail(strict) with the figures `benchmarks/bench_sim.py`
printed, and a second test holds each row to what it does achieve, so a regression shows
and so does a fix. The compensator writes nothing outside RUNNING (the cycle calls it only
there and resets it on every arm, trip and reset), and its output is bounded whatever it is fed.
"""

from __future__ import annotations

import functools
import math
import subprocess
import sys

import numpy as np
import pytest

from drivers.sim.backend import SimBackend
from pendctl.config import FRICTION_KINDS, load_config
from pendctl.control.cycle import ControlCycle
from pendctl.control.friction import CoulombFeedforward, Dither, FrictionCompensator, Knocker
from pendctl.control.safety import FAULT, IDLE, RUNNING
from pendctl.runner import CycleRunner
from pendctl.simulate import simulate
from tests.conftest import CONFIG, ROOT, load

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_sim import (
    CALM_WITHIN_S,
    MISMATCHED,
    RESIDUAL_DEG,
    VALVE_STD_V,
    GoalOutcome,
    friction_sets,
    goal_case,
    kind_sets,
    worst,
)

FC = "controller.friction_compensation."
SHIPPED = load().controller.friction_compensation.kind  # the default under test
# issue 11's table compares the kinds on their own: without issue 18's chatter governor (kind
# none is then plain LQR, PLAIN). The shipped controller (stick + governor): test_shipped_goal_row
NO_GOV = "controller.governor.enabled=false"
KIND_SETS = {  # each kind at parameters that make it act (and the largest bound)
    "none": [FC + "limit_share=0.5"],
    "coulomb": [FC + "kind=coulomb", FC + "coulomb.force=1000", FC + "limit_share=0.5"],
    "dither": [FC + "kind=dither", FC + "dither.amplitude=5", FC + "limit_share=0.5"],
    "knocker": [FC + "kind=knocker", FC + "knocker.amplitude=5", FC + "limit_share=0.5"],
    "stick": [FC + "kind=stick", FC + "stick.boost=10", FC + "stick.kick_gain=10", FC + "limit_share=0.5"],
}
assert set(KIND_SETS) == set(FRICTION_KINDS)


@functools.cache
def _goal(fc: float, dw: float, drive: str = "first_order", kind: str = "none"):
    """One goal run (cached: the goal and the bound tests share it); kind none is plain LQR.

    The governor off: the kind's own effect (issue 11's table). ``shipped``: the shipped
    controller as it is, the kind and the governor of the config (issue 18)."""
    gov = [] if kind == "shipped" else [NO_GOV, *kind_sets(kind)]
    return goal_case([*friction_sets(fc), f"rig.drive={drive}", *gov], dw=dw, seed=1, after_s=60.0)


def _unmet(measured: str):
    return pytest.mark.xfail(strict=True, reason=f"issue 11's goal not met: {measured}")


# ---------------------------------------------------------------------- the goal rows
# Measured (seed 1, both signs, 60 s; benchmarks/bench_sim.py prints seeds 1-3): plain LQR (the
# shipped default) meets the goal at 0 N on both drives (residual 0.07 deg, valve std 0.19 V);
# 5 N leaves a 0.64 deg limit cycle (0.79 on the pneumatic drive), 10 N 1.28 deg and 0.64 V
# (pneumatic: 1.54 deg, 0.52 V). Kind stick, the best, cuts those by 38-43 % and meets 0 N too.
@pytest.mark.slow
@pytest.mark.parametrize("kind,fc,drive", [
    ("none", 0.0, "first_order"),
    pytest.param("none", 5.0, "first_order", marks=_unmet("residual 0.64 deg, never calm to 0.25 deg")),
    pytest.param("none", 10.0, "first_order", marks=_unmet("residual 1.28 deg, valve std 0.64 V")),
    ("none", 0.0, "pneumatic"),
    pytest.param("none", 5.0, "pneumatic", marks=_unmet("residual 0.79 deg on the pneumatic drive")),
    pytest.param("none", 10.0, "pneumatic", marks=_unmet("residual 1.54 deg, valve std 0.52 V, pneumatic")),
    ("stick", 0.0, "first_order"),
    pytest.param("stick", 5.0, "first_order", marks=_unmet("stick: residual 0.40 deg")),
    pytest.param("stick", 10.0, "first_order", marks=_unmet("stick: residual 0.79 deg, valve 0.65 V")),
    ("stick", 0.0, "pneumatic"),
    pytest.param("stick", 5.0, "pneumatic", marks=_unmet("stick: residual 0.46 deg, pneumatic")),
    pytest.param("stick", 10.0, "pneumatic", marks=_unmet("stick: 0.87 deg, 0.61 V, pneumatic")),
])
@pytest.mark.parametrize("dw", [0.5, -0.5])
def test_goal_row(kind, fc, drive, dw):
    o = _goal(fc, dw, drive, kind)
    assert o.trip is None
    assert o.calm_s <= CALM_WITHIN_S, o
    assert o.residual_deg <= RESIDUAL_DEG, o
    assert o.valve_std_v <= VALVE_STD_V, o


# The shipped controller (issue 18: kind stick and the chatter governor) on the rows the kinds
# meet: 0 N. (On the pneumatic drive after a -0.5 rad/s flick, seed 1, the first governor, which
# contracted on any content above 4 Hz, left a 0.215 deg residual against stick alone's 0.094; the
# governor that contracts only on 4 reversals in 0.3 s does not act there, and the row is met.)
@pytest.mark.slow
@pytest.mark.parametrize("drive,dw", [
    ("first_order", 0.5), ("first_order", -0.5), ("pneumatic", 0.5), ("pneumatic", -0.5),
])
def test_shipped_goal_row(drive, dw):
    o = _goal(0.0, dw, drive, "shipped")
    assert o.trip is None
    assert o.calm_s <= CALM_WITHIN_S, o
    assert o.residual_deg <= RESIDUAL_DEG, o
    assert o.valve_std_v <= VALVE_STD_V, o


# what each row does achieve (bench_sim's figures with a margin): it holds, the limit cycle and
# the valve no larger; stick's cycle about 0.6 of plain's
ACHIEVED = {  # (kind, fc, drive): (residual max [deg], valve std max [V])
    ("none", 0.0, "first_order"): (0.1, 0.3),
    ("none", 5.0, "first_order"): (0.85, 0.5),
    ("none", 10.0, "first_order"): (1.6, 0.8),
    ("none", 0.0, "pneumatic"): (0.1, 0.3),
    ("none", 5.0, "pneumatic"): (1.0, 0.5),
    ("none", 10.0, "pneumatic"): (1.9, 0.7),
    ("stick", 0.0, "first_order"): (0.1, 0.3),
    ("stick", 2.0, "first_order"): (0.22, 0.3),
    ("stick", 5.0, "first_order"): (0.5, 0.5),
    ("stick", 10.0, "first_order"): (0.95, 0.8),
    ("stick", 0.0, "pneumatic"): (0.1, 0.3),
    ("stick", 5.0, "pneumatic"): (0.6, 0.5),
    ("stick", 10.0, "pneumatic"): (1.1, 0.7),
}


@pytest.mark.slow
@pytest.mark.parametrize("kind,fc,drive", list(ACHIEVED))
@pytest.mark.parametrize("dw", [0.5, -0.5])
def test_each_row_holds_within_what_it_achieves(kind, fc, drive, dw):
    o = _goal(fc, dw, drive, kind)
    residual, valve = ACHIEVED[(kind, fc, drive)]
    assert o.trip is None and o.max_slider_m < load().limits.stroke
    assert o.residual_deg <= residual, o
    assert o.valve_std_v <= valve, o


# ---------------------------------------------------------------------- stroke use
@pytest.mark.slow
@pytest.mark.parametrize("fc", [0.0, 5.0, 10.0])
@pytest.mark.parametrize("dw", [1.0, -1.0])
def test_a_1_rad_s_flick_is_recovered_inside_the_stroke(fc, dw):
    o = goal_case(friction_sets(fc), dw=dw, seed=1, after_s=10.0)
    assert o.trip is None
    assert o.max_slider_m < 0.75 * load().limits.stroke, o  # the trip is at 0.2 m
    assert o.residual_deg < 2.0, o


# ---------------------------------------------------------------------- robustness
def test_the_shipped_controller_does_not_depend_on_the_friction_it_was_designed_for():
    """Tuned for 3 N or not: plant.friction changes neither gain, filter nor compensator."""
    cycles = [ControlCycle(load(f"plant.friction.coulomb={fc}", f"plant.friction.static={1.5 * fc}"))
              for fc in (0.0, 3.0, 10.0)]
    for c in cycles[1:]:
        assert np.array_equal(c.report.K, cycles[0].report.K)
        assert c.estimator._rows == cycles[0].estimator._rows
        assert c.friction.kind == cycles[0].friction.kind == SHIPPED
    runs = [simulate(load(f"plant.friction.coulomb={fc}", f"plant.friction.static={1.5 * fc}",
                          *friction_sets(5.0)), 6.0, [(2.0, 0.5)]) for fc in (0.0, 10.0)]
    assert np.array_equal(runs[0].rows, runs[1].rows)  # the 5 N rig meets the same controller


def _flicks(sets: list[str], kind: str) -> GoalOutcome:
    """Both flick signs on one rig, 10 s after the flick, seed 1: the worst of the goal's figures."""
    return worst([goal_case([*sets, NO_GOV, *kind_sets(kind)], dw=dw, after_s=10.0) for dw in (0.5, -0.5)])


def _hurts(o: GoalOutcome, plain: GoalOutcome) -> bool:
    """Worse than plain LQR on a rig: a trip it did not have, or a larger limit cycle or valve."""
    return ((o.trip is not None and plain.trip is None) or o.residual_deg > 1.05 * plain.residual_deg
            or o.valve_std_v > 1.05 * plain.valve_std_v)


@pytest.mark.slow
def test_the_default_is_the_kind_the_issue_picks():
    """Issue 11's rule: the kind meeting the goal best on the nominal rig (most rows of 0, 5, 10 N
    met, then the quietest valve) among those not worse than plain LQR on any mismatched rig.

    With the shipped parameters coulomb (3 N) is worse everywhere, dither and knocker raise the
    valve's std on every rig for at most a few hundredths of a degree: that rule picks plain LQR
    (the kinds on their own, no governor). Issue 18 overrode it: the shipped kind is stick,
    because its goal of 0.25 deg calm needs stick (plain LQR's stick-slip cycle on the nominal
    friction is 0.37 deg; docs/robust-default.md).
    """
    rows = [friction_sets(fc) for fc in (0.0, 5.0, 10.0)]
    plain_on = {label: _flicks(rig, "none") for label, rig in MISMATCHED}
    score = {}
    for kind in FRICTION_KINDS:
        if kind != "none" and any(_hurts(_flicks(rig, kind), plain_on[label]) for label, rig in MISMATCHED):
            continue
        nominal = [_flicks(row, kind) for row in rows]
        score[kind] = (sum(o.meets() for o in nominal), -max(o.valve_std_v for o in nominal))
    assert "none" in score
    assert max(score, key=score.__getitem__) == "none", score  # issue 11's pick
    assert SHIPPED == "stick"  # issue 18's


# ---------------------------------------------------------------------- the null outside RUNNING
def _volts(cyc, q1=0.0, q2=0.0):
    return cyc.sensors.to_volts(q1, q2, 3e5, 3e5)


@pytest.mark.parametrize("kind", FRICTION_KINDS)
def test_the_compensator_writes_nothing_but_the_null_outside_running(kind):
    # the synthetic angle below swings the command between the rails faster than any loop
    # would: the valve-chatter trip is let be here at 199 swings a second, a swing on every
    # period (tests/test_valve_chatter.py has it)
    cfg = load(*KIND_SETS[kind], "limits.arm_hold_s=0.1", "limits.max_valve_swings=199")
    cyc = ControlCycle(cfg)
    null = cyc.valve.null
    for i in range(100):  # IDLE, held outside the capture window, moving
        assert cyc.step(_volts(cyc, q1=0.001 * i, q2=0.1), 0.005 * i) == null
    assert cyc.state == IDLE and cyc.friction.last == 0.0
    commands = []
    for i in range(200):  # armed: the compensator acts (a slowly moving slider, for coulomb)
        commands.append(cyc.step(_volts(cyc, q1=1e-4 * i, q2=0.002 * math.sin(i / 7)), 1.0 + 0.005 * i))
    assert cyc.state == RUNNING
    if kind != "none":
        assert max(abs(cyc.friction.last), *(abs(v - null) for v in commands)) > 0.1
    assert cyc.step(_volts(cyc, q2=0.4), 2.0) == null  # fallen: the trip writes the null at once
    assert cyc.state == FAULT and cyc.friction.last == 0.0
    for i in range(50):  # FAULT: the null, whatever the sensors say
        assert cyc.step(_volts(cyc, q2=0.01 * math.sin(i)), 2.1 + 0.005 * i) == null
    assert cyc.reset() and cyc.state == IDLE
    for i in range(10):  # IDLE again, inside the window but not yet held long enough
        assert cyc.step(_volts(cyc), 3.0 + 0.005 * i) == null
    assert cyc.friction.last == 0.0


def test_after_a_reset_the_knocker_and_the_dither_start_from_rest():
    cyc = ControlCycle(load(*KIND_SETS["dither"], "limits.arm_hold_s=0"))
    cyc.step(_volts(cyc), 0.0)
    assert cyc.state == RUNNING and cyc.friction.last == 0.0  # sin(0): no kick at the arming
    cyc.step(_volts(cyc), 0.005)
    assert cyc.friction.last != 0.0
    cyc.trip("test", {})
    assert cyc.reset()
    cyc.step(_volts(cyc), 1.0)
    assert cyc.state == RUNNING and cyc.friction.last == 0.0
    knocker = Knocker(1.0, 0.005, 0.025, 0.005)
    assert knocker.step([0.0] * 5, 3.0) == 0.0  # no direction known yet: no pulse
    for _ in range(4):
        knocker.step([0.0] * 5, 3.0)
    assert knocker.step([0.0] * 5, 4.0) == 1.0  # the command rose since the last pulse
    knocker.reset()
    assert knocker.step([0.0] * 5, 9.0) == 0.0


# ---------------------------------------------------------------------- the bound
EXTREME_X = [[0.0] * 5, [math.nan] * 5, [math.inf] * 5, [-math.inf] * 5,
             [1e300, -1e300, 1e300, -1e300, 1e300], [0.0, 1e-300, 0.45, 50.0, 1e6]]
EXTREME_U = [0.0, math.nan, math.inf, -math.inf, 1e12, -1e12, 5e-324]


@pytest.mark.parametrize("kind", FRICTION_KINDS)
def test_the_output_never_leaves_its_bound_whatever_it_is_fed(kind):
    cfg = load(*KIND_SETS[kind])
    comp = ControlCycle(cfg).friction
    limit = comp.limit
    assert limit == pytest.approx(0.5 * (cfg.valve.max_voltage - cfg.valve.min_voltage))
    for _ in range(3):
        for x in EXTREME_X:
            for u in EXTREME_U:
                out = comp.update(list(x), u)
                assert math.isfinite(out) and abs(out) <= limit, (x, u, out)


def test_the_bound_clips_an_over_large_kind_and_a_nan_is_zero():
    comp = FrictionCompensator(CoulombFeedforward(1000.0, 0.01, 0.3), limit=1.0, name="coulomb")
    assert comp.update([0.0, 10.0, 0.0, 0.0, 0.0], 0.0) == 1.0
    assert comp.update([0.0, -10.0, 0.0, 0.0, 0.0], 0.0) == -1.0
    assert comp.update([0.0, math.nan, 0.0, 0.0, 0.0], 0.0) == 0.0
    dither = Dither(1.0, 25.0, square=False, period=0.005)
    out = [dither.step([0.0] * 5, 0.0) for _ in range(8)]  # 25 Hz at 200 Hz: 8 steps a cycle
    assert out[0] == 0.0 and out[2] == pytest.approx(1.0) and out[6] == pytest.approx(-1.0)
    assert dither.step([0.0] * 5, 0.0) == pytest.approx(0.0, abs=1e-9)  # back at phase 0


@pytest.mark.parametrize("kind", ["coulomb", "dither", "knocker", "stick"])
def test_with_the_pendulum_fallen_the_supervisor_trips_and_the_slider_stops(kind):
    """The compensator at its largest cannot keep the slider going: the trip nulls the valve."""
    cfg = load(*KIND_SETS[kind])
    backend = SimBackend(cfg, mode="lockstep")
    cyc = ControlCycle(cfg)
    runner = CycleRunner(backend, cyc)
    backend.open()
    period, rig = cyc.period, backend.rig
    written, t_trip = [], None
    for k in range(int(6.0 / period)):
        written.append(runner.tick(k * period))
        if k == int(2.0 / period):
            rig.flick(4.0)  # knocked over
        if t_trip is None and cyc.state == FAULT:
            t_trip = k
    # the pendulum's angle limit, or first the stroke (coulomb at 1000 N and the bound +-5 V is a
    # relay on the velocity's sign) or the valve slamming between its rails: either way the
    # supervisor, within the cycle
    assert cyc.latch.reason in ("angle", "stroke", "valve_chatter") and t_trip is not None
    assert all(v == cyc.valve.null for v in written[t_trip:])
    # before it, compensator at its largest on top of the feedback: still inside what the clamp allows
    lo, hi = cfg.valve.min_voltage, cfg.valve.max_voltage
    assert all(lo <= v <= hi for v in written), (min(written), max(written))
    assert max(abs(v - cyc.valve.null) for v in written[:t_trip]) > 1.0  # it ran: large commands
    assert abs(rig.plant.q2) >= cfg.limits.angle  # lying on its stop
    assert abs(rig.plant.v1) < 1e-3  # the slider has stopped: nothing pushes it any more


# ---------------------------------------------------------------------- config
@pytest.mark.parametrize("sets,needle", [
    ([FC + "enabled=true"], "friction_compensation.enabled: got a key that has moved, expected kind "
                            "(none | coulomb | dither | knocker | stick)"),
    ([FC + "force=3"], "friction_compensation.force: got a key that has moved, expected coulomb.force"),
    ([FC + "kind=dither", FC + "dither.amplitude=1.5"], "dither.amplitude: got 1.5, expected at most"),
    ([FC + "kind=dither", FC + "dither.frequency_hz=100"], "expected below half rate_hz (100 Hz)"),
    ([FC + "kind=knocker", FC + "knocker.width_s=0.001"], "expected at least one period (0.005 s"),
    ([FC + "kind=knocker", FC + "knocker.interval_s=0.005"], "and below interval_s (0.005)"),
    ([FC + "limit_share=0.6"], "limit_share: got 0.6, expected a value in (0, 0.5]"),
    ([FC + "kind=lugre"], "expected 'none', 'coulomb', 'dither', 'knocker' or 'stick'"),
    ([FC + "kind=stick", FC + "stick.rate_cutoff_hz=100"], "stick.rate_cutoff_hz: got 100.0, expected below "
                                                           "half rate_hz (100 Hz)"),
    ([FC + "kind=stick", FC + "stick.output_cutoff_hz=150"], "stick.output_cutoff_hz: got 150.0"),
    ([FC + "stick.boost=-1"], "stick.boost: got -1, expected a value in [0, 10]"),
    ([FC + "stick.band=0"], "stick.band: got 0, expected a value in [1e-05, 0.005]"),
    ([FC + "stick.kick_ratio=1.5"], "stick.kick_ratio: got 1.5, expected a value in [0, 1]"),
    ([FC + "coulomb.force=-1"], "coulomb.force: got -1, expected a value in [0, 1000]"),
    ([FC + "coulomb.velocity_band=0"], "coulomb.velocity_band: got 0, expected a value in [1e-05, 10]"),
    ([FC + "dither.waveform=triangle"], "dither.waveform: got 'triangle', expected 'sine' or 'square'"),
])
@pytest.mark.slow
def test_a_bad_compensator_is_one_line_exit_2(sets, needle):
    r = subprocess.run([sys.executable, "-m", "pendctl", "check-config", "--config", str(CONFIG),
                        *(a for s in sets for a in ("--set", s))], capture_output=True, text=True,
                       timeout=60)
    lines = [x for x in r.stderr.splitlines() if x]
    assert r.returncode == 2 and len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_every_shipped_config_has_the_kinds_block():
    """Issue 18: every shipped config runs kind stick with the chatter governor on (the 0.25 deg
    calm goal needs stick: plain LQR's stick-slip cycle is 0.37 deg; docs/robust-default.md)."""
    for path in sorted((ROOT / "config").glob("*.yaml")):
        ctl = load_config(path).config.controller
        fc = ctl.friction_compensation
        assert fc.kind == "stick", path
        assert ctl.governor.enabled, path
