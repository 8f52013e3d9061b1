"""The pneumatic drive with I/O delay: the chatter, and controller.output_limit that bounds it.

These study the plain LQR (conftest.PLAIN: no friction compensation, no governor), the shipped
controller before issue 18, and the fixed bound that was its fix on this drive. The shipped
controller no longer uses a fixed bound: its chatter governor (controller.governor) bounds the
feedback only while the command oscillates, down to a 1 V floor, and the stick compensator's
share is added outside any bound (docs/robust-default.md "Why a fixed bound cannot serve both
drives"; tests/test_valve_chatter.py has the shipped controller on these rigs).

All in simulated time (pendctl.simulate, lock-step): the same control path as the daemon.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from drivers.sim.rig import build_plant
from pendctl.config import load_config
from pendctl.control.cycle import ControlCycle
from pendctl.design import design, discretise
from pendctl.design import margins as mg
from pendctl.model import PlantParams, linearise
from pendctl.model.linear import linearise_pneumatic
from pendctl.simulate import simulate
from pendctl.telemetry import STATE_CODES
from tests.conftest import CONFIG, PLAIN, ROOT

PNEUMATIC = ["rig.drive=pneumatic", "rig.friction.coulomb=0.0", "rig.friction.static=0.0"]
DAC_LSB = 10.0 / 4095


def _valve_after(sets: list[str], flick: float = 0.5, duration: float = 4.0, after: float = 2.5):
    cfg = load_config(CONFIG, [*PLAIN, *PNEUMATIC, *sets]).config
    r = simulate(cfg, duration, [(1.0, flick)])
    t, v = r.column("t_s"), r.column("valve_v")
    return r, v[t >= after]


@pytest.mark.slow
def test_pneumatic_with_5_ms_delay_chatters_unbounded_and_is_quiet_with_output_limit():
    """The reported case: 5 ms of I/O delay, a 0.5 rad/s flick. Unbounded, the valve swings
    rail to rail (the valve_chatter trip stops it; with the trip off it runs on); bounded to
    1.5 V about the null it stays quiet and the pendulum up, no trip."""
    r, _ = _valve_after(["rig.delay_s=0.005"])
    assert r.trip is not None and r.trip["reason"] == "valve_chatter"
    r0, v0 = _valve_after(["rig.delay_s=0.005", "limits.max_valve_swings=199"])
    assert r0.trip is None
    assert v0.std() > 3.0 and v0.min() < 0.5 and v0.max() > 9.5  # 0-10 V, the chatter
    r1, v1 = _valve_after(["rig.delay_s=0.005", "controller.output_limit=1.5"])
    assert r1.trip is None
    # on the catalogue flow curve 1.5 V still opens an edge to a third of its flow: the valve
    # cycles inside the bound (std 1.38 V measured; it was < 1 V on the old fine-metering
    # edge), the pendulum stays up
    assert np.abs(v1 - 5.0).max() <= 1.5 + DAC_LSB
    assert np.abs(r1.column("angle_rad")).max() < np.radians(5.0)


@pytest.mark.parametrize("sets", [
    ["rig.delay_s=0.01"],  # unbounded: the stroke trip
    ["rig.spool_cutoff_hz=60"],
    ["rig.pneumatic.dead_volume_a=2.525e-5", "rig.pneumatic.dead_volume_b=2.525e-5"],
])
def test_the_bound_holds_the_nearby_pneumatic_rigs_after_a_1_rad_s_flick(sets):
    r, v = _valve_after([*sets, "controller.output_limit=1.5"], flick=-1.0)
    assert r.trip is None
    # the pendulum up (< 1.2 deg measured after 2.5 s); the valve cycles inside the bound on the
    # catalogue curve (std 1.1-1.4 V measured, < 1 V on the old fine-metering edge)
    assert np.abs(v - 5.0).max() <= 1.5 + DAC_LSB
    assert np.abs(r.column("angle_rad")[r.column("t_s") >= 2.5]).max() < np.radians(2.0)


def test_the_valve_never_leaves_the_bound_while_running():
    """On the plain loop the bound is the valve's: a compensator's share (stick's pulses) would be
    added outside it, and a governor would bound the feedback tighter than the flick needs."""
    cfg = load_config(CONFIG, [*PLAIN, *PNEUMATIC, "rig.delay_s=0.005", "controller.output_limit=1.5"]).config
    r = simulate(cfg, 3.0, [(1.0, 1.0)])
    on = r.column("state") == STATE_CODES["RUNNING"]
    assert on.sum() > 100
    dev = np.abs(r.column("valve_v")[on] - cfg.valve.null_voltage)
    assert dev.max() <= 1.5 + DAC_LSB
    assert dev.max() >= 1.5 - DAC_LSB  # the flick drives it to the bound


def test_output_limit_null_leaves_the_command_bit_identical():
    """The default (null) is no bound on the plain loop's feedback: the same command for the same
    estimate (the shipped controller's governor and stick compensator act outside the feedback)."""
    a = ControlCycle(load_config(CONFIG, list(PLAIN)).config).feedback
    b = ControlCycle(load_config(CONFIG, [*PLAIN, "controller.output_limit=5"]).config).feedback
    c = ControlCycle(load_config(CONFIG, [*PLAIN, "controller.output_limit=0.5"]).config).feedback
    for x in ([0.01, 0.02, 0.003, 0.05, 1e3], [0.0, 0.0, 0.2, 1.0, 0.0], [0.0, 0.0, -0.2, -1.0, 0.0]):
        u = a.update(x)
        assert b.update(x) == u if abs(u) <= 5 else abs(b.update(x)) == 5
        assert c.update(x) == max(-0.5, min(0.5, u))


@pytest.mark.parametrize("value", ["0", "-1", "5.5", "abc"])
@pytest.mark.slow
def test_output_limit_bad_values_are_one_line(value):
    r = subprocess.run([sys.executable, "-m", "pendctl", "check-config", "--config", str(CONFIG),
                        "--set", f"controller.output_limit={value}"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "controller.output_limit" in lines[0], lines[0]


def test_linearised_pneumatic_drive_matches_the_design_model_in_small_signal():
    """Around the null the drive is the paper's (1): the chatter is large-signal, not a margin."""
    cfg = load_config(CONFIG, ["rig.drive=pneumatic", "rig.friction.model=none"]).config
    A, B, C = linearise_pneumatic(build_plant(cfg))
    Ad_, Bd_, Cd_ = linearise(PlantParams.from_config(cfg))
    for f in (0.5, 2.0, 10.0):
        s = 2j * np.pi * f
        truth = (C @ np.linalg.solve(s * np.eye(8) - A, B))[2, 0]
        model = (Cd_ @ np.linalg.solve(s * np.eye(5) - Ad_, Bd_))[2, 0]
        assert abs(abs(truth) / abs(model) - 1.0) < 0.1, f
    # the shipped loop on that truth, 10 ms of delay (two periods) in front of it: still stable
    report = design(cfg)
    ctrl = mg.controller_model(cfg, report)
    Ad, Bd = discretise(A, B, ctrl.period)
    n = Ad.shape[0]
    Az = np.zeros((n + 2, n + 2))
    Az[:n, :n], Az[:n, n + 1:] = Ad, Bd
    Az[n + 1, n] = 1.0
    Bz = np.zeros((n + 2, 1))
    Bz[n, 0] = 1.0
    plant = mg.StateSpace(Az, Bz, np.hstack([C, np.zeros((3, 2))]), np.zeros((3, 1)), ctrl.period)
    m = mg.frequency_margins(mg.series(ctrl, plant))
    assert m.stable and 1.5 < m.gain_upper < 3.0  # 2.06: stable, but far below the edge's 20x
