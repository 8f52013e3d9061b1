"""Margins of the controller as run on the rig's own linearisation (pendctl.design.truth)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from drivers.sim.rig import build_plant
from pendctl.control.safety import RAIL_BAND
from pendctl.design import design
from pendctl.design import margins as mg
from pendctl.design import truth as tr
from tests.conftest import CONFIG, load

T = 1 / 200.0


def _both(*sets):
    cfg = load(*sets)
    r = design(cfg)
    return cfg, r, mg.margins(cfg, r).loop, tr.truth_margins(cfg, r)


@pytest.mark.parametrize("sets", [(), ("rig.K=1.1e5", "rig.m2=0.06"),
                                  ("estimator.kind=filtered_derivative",)])
def test_a_rig_equal_to_the_design_model_has_the_design_margins(sets):
    cfg, r, design_m, t = _both(*sets)
    assert not tr.rig_differs(cfg)
    m = t.loop
    for key in ("gain_lower", "gain_upper", "phase_deg", "crossover_rad_s", "delay_s", "modulus"):
        assert getattr(m, key) == pytest.approx(getattr(design_m, key), rel=1e-9), key
    assert t.check["agree"]
    # and the sampled truth is the design's ZOH plant itself
    p = tr.delayed_plant(t.model.A, t.model.B, t.model.C, T, 0.0)
    np.testing.assert_allclose(p.A, r.Ad, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(p.B, r.Bd, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("delay", [2 * T, 0.01, 0.0123])
def test_a_rig_delay_takes_itself_off_the_delay_margin(delay):
    cfg, _, design_m, t = _both(f"rig.delay_s={delay!r}")
    assert tr.rig_differs(cfg)
    m = t.loop
    assert m.stable and t.check["agree"]
    # a delay is a phase lag w D: the margin left is the design's less D, within a sample's resolution
    assert m.delay_s == pytest.approx(design_m.delay_s - delay, abs=T)
    if abs(delay / T - round(delay / T)) < 1e-9:  # whole samples: exactly z^-d
        assert m.delay_s == pytest.approx(design_m.delay_s - delay, rel=1e-6)
        assert m.crossover_rad_s == pytest.approx(design_m.crossover_rad_s, rel=1e-6)
    # the eigenvalue check: unstable from the first whole sample past the margin left
    assert t.check["unstable_at_samples"] == math.floor(m.delay_s / T) + 1
    assert abs(t.check["delay_s"] - m.delay_s) < T
    # a delay leaves the low-frequency (lower) gain margin nearly where it was, and cuts the upper one
    assert m.gain_lower == pytest.approx(design_m.gain_lower, rel=0.01)
    assert m.gain_upper < design_m.gain_upper


@pytest.mark.parametrize("delay", [0.0, T, 0.0123])
def test_the_delayed_plant_closes_on_the_eigenvalues_of_the_delayed_closed_loop(delay):
    # two constructions of the same loop: the delay line in the plant (frequency response) and in
    # the closed loop (margins' eigenvalue check); equal up to delay-line states at z = 0
    cfg = load("rig.spool_cutoff_hz=40")
    r = design(cfg)
    model = tr.truth_model(cfg)
    ctrl = mg.controller_model(cfg, r)
    loop = mg.series(ctrl, tr.delayed_plant(model.A, model.B, model.C, T, delay))
    a = np.sort_complex(mg.closed_loop_poles(loop))
    closed = mg.delayed_closed_loop((model.A, model.B), model.C, ctrl, T, delay)
    b = np.sort_complex(np.linalg.eigvals(closed))
    a, b = a[np.abs(a) > 1e-9], b[np.abs(b) > 1e-9]
    np.testing.assert_allclose(a, b, atol=1e-8)


def test_a_first_order_spool_is_a_lag_ahead_of_the_drive_and_costs_margin():
    _, _, design_m, t = _both("rig.spool_cutoff_hz=40")
    same = tr.truth_model(load())
    A0, B0, C0 = same.A, same.B, same.C
    A, B, C = t.model.A, t.model.B, t.model.C
    wc = 2 * math.pi * 40
    for s in (1j * 3.0, 1j * 40.0, 1j * 300.0):
        want = C0 @ np.linalg.solve(s * np.eye(5) - A0, B0) * wc / (s + wc)
        np.testing.assert_allclose(C @ np.linalg.solve(s * np.eye(6) - A, B), want, rtol=1e-9)
    assert t.check["agree"] and t.loop.phase_deg < design_m.phase_deg and t.loop.delay_s < design_m.delay_s


@pytest.mark.parametrize("sets", [(), ("rig.delay_s=0.005",), ("rig.pneumatic.spool_order=1",),
                                  ("rig.supply_pressure=4e5",)])
def test_the_pneumatic_drive_at_the_null_has_finite_margins_the_eigenvalues_confirm(sets):
    cfg, _, _, t = _both("rig.drive=pneumatic", *sets)
    m = t.loop
    assert m.stable and t.check["agree"], (t.to_json(), t.check)
    for v in (m.gain_lower, m.gain_upper, m.phase_deg, m.delay_s, m.modulus):
        assert v is not None and math.isfinite(v) and v > 0
    assert 0 < m.gain_lower < 1 < m.gain_upper
    assert t.model.states[-1] == ("spool" if "rig.pneumatic.spool_order=1" in sets else "spool'")
    # the drive linearised is the one the simulated rig runs
    assert tr.pneumatic_params(cfg) == build_plant(cfg).pneumatic


def test_the_flow_gain_region_is_read_from_the_drives_own_valve():
    class Drive:  # rate of dp = x + 3 x^3 (per unit stroke): slope 1 + 9 x^2 is twice the null's at x = 1/3
        class pneumatic:
            spool_full_scale, atmosphere = 5.0, 1.0e5
        null_pressure = 4.0e5

        @staticmethod
        def pressure_rates(q1, v1, pa, pb, x):
            return 0.5 * (x + 3 * x**3), -0.5 * (x + 3 * x**3)

    reg = tr.flow_gain_region(Drive())
    assert reg["upper_v"] == pytest.approx(5 / 3, abs=2e-3)
    assert reg["lower_v"] == pytest.approx(-5 / 3, abs=2e-3)
    assert reg["max_gain_ratio"] == pytest.approx(10.0, rel=1e-3)
    assert reg["null_gain_pa_s_v"] == pytest.approx(1 / 5, rel=1e-6)
    # the shipped drive's: a region inside the valve's range, the gain at the null about (1)'s K/tau
    cfg = load("rig.drive=pneumatic")
    reg = tr.flow_gain_region(tr.truth_model(cfg).plant)
    assert 0 < reg["upper_v"] < 5 and -5 < reg["lower_v"] < 0 and reg["max_gain_ratio"] > 2
    assert reg["null_gain_pa_s_v"] == pytest.approx(cfg.plant.K / cfg.plant.tau, rel=0.5)


def test_the_large_signal_bound_is_the_tightest_of_region_output_limit_and_rails():
    cfg = load("rig.drive=pneumatic")
    model = tr.truth_model(cfg)
    ls = tr.large_signal(cfg, model, RAIL_BAND)
    assert ls["bound"] == "the valve's flow-gain region" and ls["bound_v"] < 5
    cw = ls["chatter_watch"]
    assert (cw["max_valve_swings"], cw["valve_swing_window_s"]) == (cfg.limits.max_valve_swings,
                                                                    cfg.limits.valve_swing_window_s)
    assert (cw["low_v"], cw["high_v"]) == pytest.approx((0.5, 9.5))
    # the catalogue flow curve's region (issue 18's pneumatic model): within 2x the null's gain
    # to 0.20 V only, so a 0.5 V output_limit no longer binds; 0.15 V does
    assert ls["bound_v"] == pytest.approx(0.201, abs=0.005)
    wide = load("rig.drive=pneumatic", "controller.output_limit=0.5")
    assert tr.large_signal(wide, model, RAIL_BAND)["bound"] == "the valve's flow-gain region"
    tight = load("rig.drive=pneumatic", "controller.output_limit=0.15")
    assert tr.large_signal(tight, model, RAIL_BAND)["bound"] == "controller.output_limit"
    first = load("rig.delay_s=0.01")
    ls = tr.large_signal(first, tr.truth_model(first), RAIL_BAND)
    assert ls["flow_gain_region"] is None and ls["bound"] == "the valve's rails" and ls["bound_v"] == 5.0


def _design(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pendctl", "design", "--config", str(CONFIG), *args],
                          capture_output=True, text=True, timeout=120)


def test_design_prints_the_rigs_margins_only_when_the_rig_differs():
    same = _design()
    assert same.returncode == 0, same.stderr
    assert "rig's own linearisation" not in same.stdout and "large-signal" not in same.stdout
    out = _design("--set", "rig.drive=pneumatic", "--set", "rig.delay_s=0.005")
    assert out.returncode == 0, out.stderr
    block = out.stdout[out.stdout.index("margins on the rig's own linearisation"):]
    for needle in ("pneumatic drive", "5 ms I/O delay", "gain margin, upper", "phase margin", "delay margin",
                   "modulus margin", "rig: eigenvalues agree", "on top of rig.delay_s 5 ms",
                   "flow gain stays within 2x", "controller.output_limit null", "the command is bounded by",
                   "chatter watch: valve_chatter trips past 4"):
        assert needle in block, needle
    assert json.loads(_design("--json").stdout)["truth"] is None
    doc = json.loads(_design("--json", "--set", "rig.delay_s=0.01").stdout)["truth"]
    cfg = load("rig.delay_s=0.01")
    want = tr.truth_margins(cfg, design(cfg)).loop
    got = doc["loop_as_run"]
    for key in ("gain_lower", "gain_upper", "phase_deg", "delay_s", "modulus"):
        assert got[key] == pytest.approx(getattr(want, key), rel=1e-9), key
    assert got["eigen_check"]["agree"] is True and doc["rig_delay_s"] == 0.01
    assert doc["large_signal"]["bound"] == "the valve's rails"


@pytest.mark.parametrize("drive", ["first_order", "pneumatic"])
def test_rig_sensor_scales_are_in_the_loop_and_a_common_one_is_a_loop_gain(drive):
    # every channel reading 1.25x the truth is L -> 1.25 L: the gain margins divide by 1.25
    base = ("rig.drive=" + drive,)
    wrong = (*base, "rig.sensors.slider.scale=0.04", "rig.sensors.angle.scale=0.08",
             "rig.sensors.pressure_a.scale=2e5", "rig.sensors.pressure_b.scale=2e5")
    assert tr.rig_differs(load(*wrong)) and tr.sensor_ratios(load(*wrong)) == pytest.approx((1.25,) * 4)
    _, _, _, ref = _both(*base)
    _, _, _, t = _both(*wrong)
    assert t.check["agree"] and "sensors read slider x1.25" in t.model.description
    assert t.loop.gain_lower == pytest.approx(ref.loop.gain_lower / 1.25, rel=1e-6)
    assert t.loop.gain_upper == pytest.approx(ref.loop.gain_upper / 1.25, rel=1e-6)
