"""The valve-chatter trip (limits.max_valve_swings in limits.valve_swing_window_s).

A loop that has lost its margin on the rig it meets slams the valve between its rails while
the angle still looks held: the plain LQR (the shipped controller before issue 18,
conftest.PLAIN) on the pneumatic drive with 5 ms of I/O delay swung 0-10 V forty times a
second, and on the first-order drive with 35-50 ms of delay five to ten times a second with
the pendulum swinging 3-15 deg. Nothing else tripped on either. These tests pin the rule's
edges, that it trips those two rigs under that loop in simulated time through the one control
path (the batch sweep engine included), that a healthy recovery never comes near it, and what
the shipped controller (stick compensation and the chatter governor) does on the same rigs:
it keeps the valve off the rails, and holds the pneumatic one.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pendctl.config import LimitsConfig, load_config
from pendctl.control.cycle import ControlCycle
from pendctl.control.safety import RAIL_BAND, ValveSwingWatch
from pendctl.errors import ConfigError
from pendctl.simulate import simulate
from tests.conftest import PLAIN

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "pendulum.yaml"
LO, HI = 0.0, 10.0
LOW, HIGH, MID = 0.2, 9.8, 5.0  # inside the low band, inside the high band, neither


def watch(limit: int = 4, window: float = 1.0) -> ValveSwingWatch:
    return ValveSwingWatch(limit, window, LO, HI)


def swings_of(v: np.ndarray, lo: float = LO, hi: float = HI) -> int:
    """Rail-to-rail swings in a valve trace, counted independently of ValveSwingWatch."""
    band = RAIL_BAND * (hi - lo)
    side = np.where(v <= lo + band, -1, np.where(v >= hi - band, 1, 0))
    touched = side[side != 0]
    return int(np.count_nonzero(touched[1:] != touched[:-1])) if touched.size else 0


# ---------------------------------------------------------------------- the rule
def test_a_swing_is_reaching_the_other_rail_and_the_first_rail_is_none():
    w = watch(limit=1)
    assert not w.command(LOW, 0.0)  # the first rail since the clear: no swing
    assert not w.command(MID, 0.01)  # between the rails: nothing
    assert not w.command(LOW, 0.02)  # the same rail again: no swing
    assert not w.command(HIGH, 0.03)  # one swing: not more than the limit of 1
    assert w.command(LOW, 0.04)  # the second within the window trips


def test_the_band_is_five_percent_of_the_span_either_side():
    band = RAIL_BAND * (HI - LO)
    assert band == pytest.approx(0.5)
    w = watch(limit=1)
    for t, v in enumerate((LO + band, HI - band, LO + band)):  # on the band's edge counts
        tripped = w.command(v, t * 0.01)
    assert tripped
    w = watch(limit=1)
    for t, v in enumerate((math.nextafter(LO + band, HI), math.nextafter(HI - band, LO)) * 3):
        assert not w.command(v, t * 0.01)  # just inside the span: never a rail


def test_the_limit_is_more_than_max_valve_swings_in_the_window_edge_inclusive():
    w = watch(limit=4, window=1.0)
    assert not w.command(LOW, 0.0)
    for i, t in enumerate((0.1, 0.2, 0.3, 0.4)):  # 4 swings: not more than 4
        assert not w.command(HIGH if i % 2 == 0 else LOW, t)
    assert w.command(HIGH, 1.1)  # the 5th, exactly one window after the 1st (0.1 s): trips
    w = watch(limit=4, window=1.0)
    w.command(LOW, 0.0)
    for i, t in enumerate((0.1, 0.2, 0.3, 0.4)):
        w.command(HIGH if i % 2 == 0 else LOW, t)
    assert not w.command(HIGH, math.nextafter(1.1, 2.0))  # just past the window: the 1st fell out


def test_a_fresh_watch_has_touched_no_rail_yet():
    """The first rail after construction is no swing, whichever rail it is (as after a clear)."""
    w = watch(limit=1)
    assert not w.command(HIGH, 0.0)  # first rail: no swing
    assert not w.command(LOW, 0.01)  # one swing: not more than 1
    assert w.command(HIGH, 0.02)


def test_between_the_rails_is_no_rail_whichever_was_touched_last():
    w = watch(limit=1)
    for k in range(50):  # high, middle, high, middle, ...: never the other rail
        assert not w.command(HIGH if k % 2 == 0 else MID, k * 0.005)
    w = watch(limit=1)
    for k in range(50):
        assert not w.command(LOW if k % 2 == 0 else MID, k * 0.005)


def test_the_band_is_a_share_of_the_span_not_of_the_top_voltage():
    """A 1-9 V valve span: the bands are 0.4 V wide, [1, 1.4] and [8.6, 9]."""
    w = ValveSwingWatch(1, 1.0, 1.0, 9.0)
    assert not w.command(math.nextafter(1.4, 9.0), 0.0)  # just above the low band: no rail
    assert not w.command(8.6, 0.01)  # the high band's edge: a rail (the first)
    assert not w.command(math.nextafter(1.4, 9.0), 0.02)
    assert not w.command(1.4, 0.03)  # the low band's edge: a swing (1)
    assert w.command(8.6, 0.04)  # a second one: trips


def test_slow_swings_never_trip_and_clear_forgets_the_rail():
    w = watch(limit=2, window=1.0)
    w.command(LOW, 0.0)
    for k in range(1, 40):  # one swing a second, for ever: 1 in any window
        assert not w.command(HIGH if k % 2 else LOW, k * 1.0)
    w = watch(limit=1)
    w.command(LOW, 0.0)
    w.command(HIGH, 0.01)
    w.clear()
    assert not w.command(LOW, 0.02)  # first rail after the clear
    assert not w.command(HIGH, 0.03)


# ---------------------------------------------------------------------- config
def test_the_defaults_are_four_swings_in_one_second():
    """Every healthy recovery measured made none (test below); the slowest chatter measured
    made five a second. config/pendulum.yaml does not set them: these are what runs."""
    fields = LimitsConfig.model_fields
    assert fields["max_valve_swings"].default == 4
    assert fields["valve_swing_window_s"].default == 1.0
    cfg = load_config(CONFIG).config
    assert (cfg.limits.max_valve_swings, cfg.limits.valve_swing_window_s) == (4, 1.0)


@pytest.mark.parametrize("sets,needle", [
    (["limits.max_valve_swings=0"], "limits.max_valve_swings"),
    (["limits.max_valve_swings=10001"], "limits.max_valve_swings"),
    (["limits.max_valve_swings=2.5"], "limits.max_valve_swings"),
    (["limits.valve_swing_window_s=0"], "limits.valve_swing_window_s"),
    (["limits.valve_swing_window_s=60.5"], "limits.valve_swing_window_s"),
    (["limits.valve_swing_window_s=nan"], "limits.valve_swing_window_s"),
    (["limits.max_valve_swings=200"],
     "limits.max_valve_swings: got 200, expected fewer than the 200 periods in "
     "limits.valve_swing_window_s 1 s at controller.rate_hz 200"),
    (["limits.valve_swing_window_s=0.02"], "got 4, expected fewer than the 4 periods"),
    (["limits.max_valve_swings=500"], "got 500, expected fewer than the 200 periods"),
    (["controller.rate_hz=1000", "limits.max_valve_swings=10", "limits.valve_swing_window_s=0.0105"],
     "got 10, expected fewer than the 10 periods"),
])
def test_bad_values_are_one_line_naming_the_key(sets, needle):
    with pytest.raises(ConfigError) as e:
        load_config(CONFIG, sets)
    line = str(e.value)
    assert needle in line and "\n" not in line, line


def test_the_largest_limit_that_can_still_fire_is_accepted():
    """A swing on every period: limit + 1 swings span limit periods. One period fewer than the
    window holds fires for sure; a limit of the window's periods would fire only with the last
    swing exactly on the window's edge, a float comparison, so it is refused."""
    for sets, limit in ((["limits.max_valve_swings=199"], 199),
                        (["controller.rate_hz=1000", "limits.max_valve_swings=9",
                          "limits.valve_swing_window_s=0.0105"], 9),
                        (["limits.valve_swing_window_s=0.02", "limits.max_valve_swings=3"], 3)):
        cfg = load_config(CONFIG, sets).config
        assert cfg.limits.max_valve_swings == limit
        period, window = 1.0 / cfg.controller.rate_hz, cfg.limits.valve_swing_window_s
        w = ValveSwingWatch(limit, window, 0.0, 10.0)
        fired = [w.command(LOW if k % 2 else HIGH, k * period) for k in range(limit + 2)]
        assert fired.index(True) == limit + 1, fired  # the swing every period fires it


# ---------------------------------------------------------------------- on the one path
def _run(sets: list[str], duration: float, dw: float = 0.5):
    cfg = load_config(CONFIG, sets).config
    return simulate(cfg, duration, [(2.0, dw)])


def test_the_pneumatic_rig_with_5_ms_of_delay_trips_within_half_a_second_of_the_flick():
    r = _run([*PLAIN, "rig.drive=pneumatic", "rig.delay_s=0.005"], 4.0)
    assert r.trip is not None and r.trip["reason"] == "valve_chatter", r.trip
    assert 2.0 < r.trip["t_s"] < 2.5
    assert r.trip["values"]["swings"] == 5 and r.trip["values"]["window_s"] == 1.0
    t, v = r.column("t_s"), r.column("valve_v")
    after = t >= r.trip["t_s"]
    null = ControlCycle(load_config(CONFIG).config).valve.null  # the D/A's code nearest 5 V
    assert np.all(v[after] == null)  # the null from then on
    assert swings_of(v[~after]) == 4  # the fifth swing was never written: the null went out instead


def test_a_slow_saturating_oscillation_trips_too():
    """35 ms of delay on the first-order drive, the plain LQR: 3-4 Hz, the pendulum swinging
    3 deg, 10 swings a second; the trip comes before 5 swings, within a second of the flick."""
    r = _run([*PLAIN, "rig.delay_s=0.035"], 4.0)
    assert r.trip is not None and r.trip["reason"] == "valve_chatter", r.trip
    assert 2.0 < r.trip["t_s"] < 3.0


@pytest.mark.parametrize("controller", ["shipped", "plain"])
@pytest.mark.parametrize("drive,fc,dw", [("first_order", 10.0, 1.5),
                                         ("pneumatic", 10.0, -2.5), ("pneumatic", 0.0, 2.5)])
def test_a_healthy_recovery_from_a_large_flick_never_touches_both_rails(drive, fc, dw, controller):
    """The largest flicks the shipped loop recovers, with and without 10 N of friction: not one
    swing, so the limit of 4 has all of its margin; and the plain LQR's, which the limit was set
    on. (With the governor watching the whole command, the stick compensator's pulses at 10 N
    contracted its bound 1.5 s into the run, before the flick, and the 1.5 rad/s flick then fell
    onto the angle trip at 2.29 s with the valve inside 2.8-5.9 V, no rail touched: starved, not
    chattering. It watches the feedback's own command since.)"""
    r = _run([*(PLAIN if controller == "plain" else ()), f"rig.drive={drive}",
              f"rig.friction.coulomb={fc}", f"rig.friction.static={1.5 * fc}"], 5.0, dw)
    assert r.trip is None
    assert swings_of(r.column("valve_v")) == 0


def _dirty(w: ValveSwingWatch) -> None:
    """Two swings on record and the high rail touched last."""
    w.command(LOW, 0.0)
    w.command(HIGH, 0.01)
    w.command(LOW, 0.02)
    w.command(HIGH, 0.03)
    assert w._side == 1 and sum(t > -math.inf for t in w._times) == 3


def _clean(w: ValveSwingWatch) -> bool:
    return w._side == 0 and all(t == -math.inf for t in w._times)


def test_every_way_into_and_out_of_running_starts_counting_afresh():
    """A trip, a reset, an arm and an experiment's start each forget the swings before them:
    the count is about one stretch of RUNNING (end_experiment goes to IDLE without a clear, so
    the next start must clear)."""
    cyc = ControlCycle(load_config(CONFIG, ["limits.arm_hold_s=0"]).config)
    volts = cyc.sensors.to_volts(0.0, 0.0, 3e5, 3e5)
    cyc.step(volts, 0.0)  # held in the window for 0 s: armed at once
    assert cyc.state == "RUNNING" and _clean(cyc.swings)  # the arming command is near the null
    _dirty(cyc.swings)
    cyc.trip("test", {})
    assert _clean(cyc.swings)
    _dirty(cyc.swings)
    assert cyc.reset() and _clean(cyc.swings)
    _dirty(cyc.swings)
    cyc.step(volts, 0.1)  # IDLE -> RUNNING through the window
    assert cyc.state == "RUNNING" and _clean(cyc.swings)

    from pendctl.ident.experiments import Experiment

    cyc = ControlCycle(load_config(CONFIG, ["ident.bring_up=true"]).config)
    cyc.step(volts, 0.0)
    _dirty(cyc.swings)
    exp = Experiment("drive", cyc.period, 0.0, np.zeros(400), watch_angle=False)
    assert cyc.start_experiment(exp) == "" and cyc.state == "RUNNING"
    assert _clean(cyc.swings)


@pytest.mark.slow
def test_the_batch_sweep_engine_trips_where_the_one_path_does():
    from tests.test_sweep import _batch_against_one_path

    """On the plain LQR, as the batch mirrors it (_batch_against_one_path runs conftest.PLAIN)."""
    seen = _batch_against_one_path([], BATCH_GRID, duration=3.5, flicks=((1.0, 0.5),))
    assert seen["valve_chatter"] >= 3, seen


BATCH_GRID = ["rig.delay_s=0.03:0.045:4", "rig.K=x0.9:1.3:2"]


@pytest.mark.parametrize("dw", [0.5, -0.5, 1.0])
def test_the_shipped_controller_holds_the_pneumatic_rig_with_5_ms_of_delay(dw):
    """The rig the plain loop chatters on within 0.15 s of the flick (above): the shipped
    controller holds it with the valve off both rails (measured: |angle| <= 2.7 deg, 0.27-1.12
    deg in the last second, the residual cycle docs/robust-default.md describes; valve std
    0.7-0.9 V from 4 s: the governor's 1 V floor)."""
    r = _run(["rig.drive=pneumatic", "rig.delay_s=0.005"], 6.0, dw)
    assert r.trip is None, r.trip
    assert swings_of(r.column("valve_v")) == 0
    angle = np.abs(r.column("angle_rad"))
    assert angle.max() < math.radians(4.0)
    assert angle[r.column("t_s") >= 5.0].max() < math.radians(1.5)


def _case_sets(coords: tuple[float, float]) -> list[str]:
    delay, k = coords
    return [f"rig.delay_s={delay}", f"rig.K={k * load_config(CONFIG).config.plant.K}"]


@pytest.mark.parametrize("sets,flick", [
    (["rig.delay_s=0.035"], (2.0, 0.5)),
    (["rig.delay_s=0.035"], (2.0, -0.5)),
    *[(_case_sets((d, k)), (1.0, 0.5)) for d in np.linspace(0.03, 0.045, 4) for k in (0.9, 1.3)],
])
def test_the_shipped_controller_past_its_delay_margin_holds_or_ends_at_the_null(sets, flick):
    """The first-order rigs the plain loop chatters on (above, and the batch grid): 30-45 ms of
    delay, past the design's 24 ms delay margin, where no linear controller of this crossover
    holds for sure. There the loop oscillates at 3-4 Hz, as slowly as a flick's recovery: the
    governor, which contracts only on 4 reversals in 0.3 s (a step or a recovery is not chatter),
    leaves it alone, and the supervisor ends it as it ends the plain loop's: valve_chatter (or a
    fall onto the angle or stroke trip), and the valve at the null from that cycle on. A run
    that holds has not fallen. (An earlier governor that contracted on any content above 4 Hz kept
    these valves off the rails, but it contracted on every flick's step too and cost the short
    pendulum its largest flicks: docs/robust-default.md.)"""
    r = simulate(load_config(CONFIG, sets).config, 3.5 if flick[0] == 1.0 else 4.0, [flick])
    t, v = r.column("t_s"), r.column("valve_v")
    if r.trip is None:
        assert not r.summary()["fell"]
        return
    assert r.trip["reason"] in ("valve_chatter", "angle", "stroke"), r.trip
    after = t >= r.trip["t_s"]
    null = ControlCycle(load_config(CONFIG).config).valve.null
    assert after.any() and np.all(v[after] == null)
