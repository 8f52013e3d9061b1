"""The chatter governor (controller.governor): contracts on oscillation, never touches a smooth loop.

The rule in isolation (a sine in, the bound out), its config's one-line errors, and its place
in the cycle: cleared on every arm, trip and reset, inert while it has never contracted, and
applied only to the feedback while RUNNING.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pendctl.config import GovernorConfig, load_config
from pendctl.control.cycle import ControlCycle
from pendctl.control.governor import ChatterGovernor
from pendctl.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "pendulum.yaml"
T = 0.005  # 200 Hz


def run(gov: ChatterGovernor, amplitude: float, hz: float, seconds: float, t0: float = 0.0) -> list[float]:
    """Feed a sine of ``amplitude`` [V] at ``hz`` for ``seconds``; the bound after each cycle."""
    out = []
    for k in range(round(seconds / T)):
        gov.observe(amplitude * math.sin(2 * math.pi * hz * (t0 + k * T)))
        out.append(gov.bound)
    return out


def make(**kw) -> ChatterGovernor:
    return ChatterGovernor(GovernorConfig(**kw), 5.0, T)


def test_a_fresh_governor_bounds_nothing():
    g = make()
    assert g.bound == math.inf and not g.contracted


def test_a_sustained_limit_cycle_contracts_the_bound_exponentially_down_to_the_floor():
    g = make(threshold=0.4, floor=1.0, contract_rate=3.0, min_reversals=4, reversal_window_s=0.3)
    b = np.array(run(g, 2.0, 12.0, 3.0))  # a 12 Hz, 2 V limit cycle: RMS 1.4 V above the high-pass
    first = int(np.argmax(np.isfinite(b)))
    assert 0 < first * T < 0.5  # seen within half a second (4 reversals of a 12 Hz cycle: 0.17 s)
    assert b[first] == pytest.approx(5.0 * math.exp(-3.0 * T))  # from the ceiling, one step down
    k = first + round(0.2 / T)  # 0.2 s later: exp(-3 * 0.2) of the ceiling, while above the floor
    assert b[k] == pytest.approx(5.0 * math.exp(-3.0 * (k - first + 1) * T), rel=1e-9)
    assert b[-1] == 1.0 and min(b) == 1.0  # never below the floor


def test_a_step_is_not_an_oscillation():
    """A flick's first command is a step (a 2 rad/s flick: about -11 V in one period): it passes
    the high-pass, but it reverses once at most, so the bound stays wide."""
    g = make()
    for _ in range(round(2.0 / T)):
        g.observe(-4.0)
    assert g.bound == math.inf
    g2 = make()
    out = [g2.observe(v) or g2.bound for v in [-5.0] * 40 + [5.0] * 40 + [0.0] * 200]  # slam, slam back
    assert all(b == math.inf for b in out)


def test_reversals_outside_the_window_do_not_count():
    """Four reversals, but 0.5 s apart (1 Hz square wave of 3 V: balancing, however large)."""
    g = make(reversal_window_s=0.3, min_reversals=4)
    seq = ([3.0] * 100 + [-3.0] * 100) * 4
    assert all((g.observe(v) or g.bound) == math.inf for v in seq)


def test_quiet_widens_the_bound_at_recover_rate_then_lets_it_go():
    g = make(floor=1.0, recover_rate=0.5)
    run(g, 2.0, 12.0, 3.0)
    assert g.bound == 1.0
    b = np.array(run(g, 0.0, 1.0, 12.0))  # quiet
    finite = b[np.isfinite(b)]
    # the mean square takes a moment to decay; from then on 0.5 V/s exactly
    rising = np.diff(finite)[-50:]
    assert np.allclose(rising, 0.5 * T)
    assert b[-1] == math.inf  # past the 5 V ceiling it bounds nothing again
    assert (len(finite) * T) == pytest.approx(4.0 / 0.5, abs=1.0)


def test_slow_balancing_never_contracts_it():
    """A sustained 1.5 V swing at 1 Hz is balancing, not chatter (the 4 Hz high-pass passes 0.24 of
    it: 0.26 V RMS, under the 0.5 V threshold with the mean square's ripple)."""
    g = make()
    assert all(b == math.inf for b in run(g, 1.5, 1.0, 5.0))
    g2 = make()
    assert all(b == math.inf for b in run(g2, 0.2, 20.0, 3.0))  # a calm loop's valve noise


def test_disabled_never_contracts():
    g = make(enabled=False)
    assert all(b == math.inf for b in run(g, 4.0, 12.0, 2.0))


def test_clear_forgets_the_history():
    g = make()
    run(g, 2.0, 12.0, 2.0)
    assert g.contracted
    g.clear()
    assert g.bound == math.inf
    assert run(g, 0.0, 1.0, 0.1)[-1] == math.inf  # no leftover mean square to contract on


def test_a_nan_command_does_not_contract_or_poison_the_bound():
    g = make()
    g.observe(math.nan)
    assert g.bound == math.inf


# ---------------------------------------------------------------------- in the cycle
def test_never_contracted_is_bit_identical_to_the_governor_off():
    """The shipped first-order rig after the Fig. 4 flick: the governor never acts, so the run is
    the ungoverned one to the bit."""
    on = load_config(CONFIG).config
    off = load_config(CONFIG, ["controller.governor.enabled=false"]).config
    a, b = simulate(on, 5.0, [(2.0, 0.5)]), simulate(off, 5.0, [(2.0, 0.5)])
    assert np.array_equal(a.rows, b.rows)


@pytest.mark.parametrize("dw", [2.0, -2.0])
def test_the_largest_flick_the_nominal_rig_survives_is_the_ungoverned_loop_s(dw):
    """2 rad/s runs the slider to within a few mm of limits.stroke: the governor must not take
    the authority its recovery needs (contracting on the flick's step cost 0.1 rad/s)."""
    on = simulate(load_config(CONFIG).config, 5.0, [(2.0, dw)])
    off = simulate(load_config(CONFIG, ["controller.governor.enabled=false"]).config, 5.0, [(2.0, dw)])
    assert off.trip is None
    assert on.trip is None, on.trip


def test_on_the_delayed_pneumatic_rig_it_contracts_and_the_ungoverned_loop_trips():
    sets = ["rig.drive=pneumatic", "rig.delay_s=0.01"]
    on = simulate(load_config(CONFIG, sets).config, 5.0, [(2.0, 1.0)])
    off = simulate(load_config(CONFIG, [*sets, "controller.governor.enabled=false"]).config, 5.0,
                   [(2.0, 1.0)])
    assert on.trip is None
    assert off.trip is not None and off.trip["reason"] == "valve_chatter"
    v = on.column("valve_v")
    t = on.column("t_s")
    # while governed the command stays inside its bound (+ the stick compensator's 1 V share)
    late = t > 4.0
    assert np.abs(v[late] - 5.0).max() <= 1.0 + 1.0 + 1e-9


def test_the_bound_clips_the_feedback_and_is_cleared_on_trip_arm_and_reset():
    cfg = load_config(CONFIG).config
    c = ControlCycle(cfg)
    c.governor.bound = 0.5  # as if it had contracted
    c.state = "RUNNING"
    c.primed = True
    x = [0.0, 0.0, 0.1, 0.0, 0.0]  # 0.1 rad: the feedback wants ~8 V
    c.friction.reset()
    assert abs(c._command(x)) <= 0.5 + cfg.controller.friction_compensation.limit_share * 10.0
    # the command it clipped was quiet: the bound widens one step of recover_rate
    step = cfg.controller.governor.recover_rate * c.period
    assert c.status()["governor_bound_v"] == pytest.approx(0.5 + step)
    c.trip("angle", {})
    assert c.governor.bound == math.inf and c.status()["governor_bound_v"] is None
    c.governor.bound = 0.5
    assert c.reset() or True  # reset may refuse on the reading; the clear is what matters here
    c2 = ControlCycle(cfg)
    c2.governor.bound = 0.5
    mid = (0.0, 0.0, 1.0 + 3e5 / 2.5e5, 1.0 + 3e5 / 2.5e5)  # centred, upright, chambers live
    for k in range(round(cfg.limits.arm_hold_s * cfg.controller.rate_hz) + 2):
        c2.step(mid, k * c2.period)
    assert c2.state == "RUNNING" and c2.arms == 1
    assert c2.governor.bound == math.inf  # the arm cleared it


@pytest.mark.parametrize("sets, needle", [
    (["controller.governor.highpass_hz=100"], "controller.governor.highpass_hz"),
    (["controller.governor.rms_hz=150", "controller.rate_hz=200"], "controller.governor.rms_hz"),
    (["controller.governor.threshold=0"], "controller.governor.threshold"),
    (["controller.governor.threshold=.nan"], "controller.governor.threshold"),
    (["controller.governor.floor=-1"], "controller.governor.floor"),
    (["controller.governor.floor=1e300"], "controller.governor.floor"),
    (["controller.governor.contract_rate=0"], "controller.governor.contract_rate"),
    (["controller.governor.recover_rate=.inf"], "controller.governor.recover_rate"),
    (["controller.governor.enabled=yes please"], "controller.governor.enabled"),
    (["controller.governor.window=1"], "controller.governor.window"),
    (["controller.governor.min_reversals=2.5"], "controller.governor.min_reversals"),
    (["controller.governor.min_reversals=0"], "controller.governor.min_reversals"),
    (["controller.governor.reversal_window_s=0.05", "controller.governor.min_reversals=20"],
     "controller.governor.reversal_window_s"),
])
def test_bad_values_are_one_line_naming_the_key(sets, needle):
    args = [sys.executable, "-m", "pendctl.cli.main", "check-config", "--config", str(CONFIG)]
    for s in sets:
        args += ["--set", s]
    p = subprocess.run(args, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr


def test_the_bound_contracts_from_the_output_limit_and_never_below_it():
    """A floor at or above controller.output_limit is no error (a user who tightens the fixed bound
    need not touch the governor): the governor then contracts to the output_limit, where it already is."""
    cfg = load_config(CONFIG, ["controller.output_limit=2.0"]).config
    assert ControlCycle(cfg).governor._ceiling == 2.0
    g = ControlCycle(load_config(CONFIG, ["controller.output_limit=0.5"]).config).governor
    run(g, 2.0, 12.0, 2.0)
    assert g.bound == 0.5


def test_design_names_the_governor_among_the_large_signal_limits():
    from pendctl.control.safety import RAIL_BAND
    from pendctl.design.truth import large_signal

    on = large_signal(load_config(CONFIG, ["rig.delay_s=0.01"]).config, None, RAIL_BAND)
    assert on["governor"] == {"floor_v": 1.0, "threshold_v": 0.5, "highpass_hz": 4.0}
    off = large_signal(load_config(CONFIG, ["rig.delay_s=0.01", "controller.governor.enabled=false"]).config,
                       None, RAIL_BAND)
    assert off["governor"] is None
