"""The simulated rig is the truth (rig:), plant: the design model; in simulated time.

A --set rig.* changes what the controller meets and never the controller; the rig's
sensors are its own (a wrong card or an unzeroed pot shows, and calibrate finds it); a
command reaches the valve rig.delay_s after it is written; the pendulum falls onto its
stop; and the nominal controller on the issue's mismatched rigs holds or trips cleanly.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
import types
import typing
from dataclasses import replace

import numpy as np
import pytest

from drivers.sim.backend import SimBackend
from drivers.sim.rig import SimRig
from pendctl.cli.main import main
from pendctl.config import RigConfig, load_config
from pendctl.control.cycle import ControlCycle
from pendctl.errors import ConfigError
from pendctl.model import PlantParams, PneumaticParams, PneumaticPlant
from pendctl.simulate import simulate
from tests.conftest import CONFIG, PLAIN, ROOT, load

sys.path.insert(0, str(ROOT / "benchmarks"))
from mismatch_table import cases, run_case

QUIET = [f"rig.sensors.{n}.noise=0.0" for n in ("slider", "angle", "pressure_a", "pressure_b")]
LSB = 10.0 / 4096  # one A/D step at +-5 V, 12 bits [V]
DAC_LSB = 10.0 / 4095  # one D/A step over 0-10 V: the null as the card writes it
FLICK = [(2.0, 0.5)]


# ---------------------------------------------------------------------- truth vs design
@pytest.mark.slow
def test_set_rig_K_changes_the_truth_only():
    nominal, mismatched = load(), load("rig.K=1.43e5")
    c0, c1 = ControlCycle(nominal), ControlCycle(mismatched)
    assert np.array_equal(c0.report.K, c1.report.K)  # the LQR gain, bit for bit
    assert c0.estimator._rows == c1.estimator._rows  # the Kalman map (Ad, Bd and the gain M)
    assert SimRig(mismatched).plant.gain == 1.43e5 and SimRig(nominal).plant.gain == nominal.plant.K
    a0 = simulate(nominal, 4.0, FLICK).column("angle_rad")
    a1 = simulate(mismatched, 4.0, FLICK).column("angle_rad")
    assert np.abs(a1 - a0).max() > 1e-3  # the rig answers differently to the same controller
    # while plant.K is the design: its gain changes (and the rig, inheriting it, too)
    assert not np.array_equal(ControlCycle(load("plant.K=1.43e5")).report.K, c0.report.K)


def test_every_plant_key_of_the_rig_inherits_and_overrides():
    cfg = load()
    assert PlantParams.from_rig(cfg) == replace(PlantParams.from_config(cfg), angle_stop=cfg.rig.angle_stop)
    changed = load("rig.m1=2.0", "rig.m2=0.08", "rig.L=0.2", "rig.J=1e-4", "rig.g=9.79", "rig.b=50",
                   "rig.A=2e-4", "rig.tau=0.2", "rig.K=1e5", "rig.stroke=0.6")
    p = PlantParams.from_rig(changed)
    assert (p.m1, p.m2, p.L, p.J, p.g, p.b, p.A, p.tau, p.K, p.stroke) == \
        (2.0, 0.08, 0.2, 1e-4, 9.79, 50.0, 2e-4, 0.2, 1e5, 0.6)
    assert PlantParams.from_config(changed) == PlantParams.from_config(cfg)  # the design untouched


def test_rig_friction_keys_not_given_stay_the_designs():
    cfg = load("plant.friction.stiffness=2e5", "rig.friction.coulomb=10", "rig.friction.static=15")
    f = PlantParams.from_rig(cfg).friction
    assert (f.coulomb, f.static, f.stiffness) == (10.0, 15.0, 2e5)
    assert PlantParams.from_config(cfg).friction.coulomb == 3.0
    with pytest.raises(ConfigError) as err:  # breakaway below sliding: the merged value is named
        load_config(CONFIG, ["rig.friction.coulomb=10"])
    assert err.value.lines == [f"config error: {CONFIG} with --set rig.friction.coulomb: "
                               "rig.friction.static: got 4.5, expected >= coulomb (10.0): "
                               "breakaway is never below sliding friction"]


@pytest.mark.parametrize("old,new", [("seed=3", "rig.seed"), ("noise.angle=0", "rig.sensors.<channel>.noise"),
                                     ("max_step_s=1e-4", "rig.max_step_s"),
                                     ("initial_angle=0.1", "rig.initial_angle")])
@pytest.mark.slow
def test_a_moved_backend_sim_key_is_one_line_naming_its_new_place(old, new):
    r = subprocess.run([sys.executable, "-m", "pendctl", "check-config", "--config", str(CONFIG),
                        "--no-host-checks", "--set", f"backend.sim.{old}"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    key = old.split("=")[0].split(".")[0]
    assert r.stderr.strip() == f"config error: --set: backend.sim.{key}: moved to {new}: the simulated " \
                               "rig is its own section now"


def _numeric_leaves(model, prefix="rig."):
    """(dotted key, int or float, range metadata) of every numeric key, optional ones included."""
    from pydantic import BaseModel

    for name, info in model.model_fields.items():
        args = typing.get_args(info.annotation) if typing.get_origin(info.annotation) in (
            typing.Union, types.UnionType) else (info.annotation,)
        sub = next((a for a in args if isinstance(a, type) and issubclass(a, BaseModel)), None)
        if sub is not None:
            yield from _numeric_leaves(sub, f"{prefix}{name}.")
            continue
        metas, base = list(info.metadata), None
        for a in args:
            if typing.get_origin(a) is typing.Annotated:
                metas += [x for m in a.__metadata__ for x in getattr(m, "metadata", [m])]
                a = typing.get_args(a)[0]
            if a in (int, float):
                base = a
        if base is not None:
            yield f"{prefix}{name}", base, metas


@pytest.mark.slow
def test_every_numeric_rig_key_has_a_physical_range_and_refuses_past_it():
    """Optional keys included (the schema-wide walk sees only the non-optional ones)."""
    leaves = list(_numeric_leaves(RigConfig))
    assert {"rig.K", "rig.delay_s", "rig.spool_cutoff_hz", "rig.sensors.angle.offset",
            "rig.pneumatic.dead_volume_a", "rig.pneumatic.spool_order"} <= {k for k, _, _ in leaves}
    for key, base, metas in leaves:
        lo = any(getattr(m, a, None) is not None for m in metas for a in ("ge", "gt"))
        hi = any(getattr(m, a, None) is not None for m in metas for a in ("le", "lt"))
        assert lo and hi, key
        with pytest.raises(ConfigError) as err:
            load_config(CONFIG, [f"{key}={10**25 if base is int else 1e30}"])
        line = err.value.lines
        assert len(line) == 1 and f"--set: {key}: got" in line[0] and "expected a value in [" in line[0], line


def test_the_shipped_pneumatic_comments_name_the_models_values():
    """config/pendulum.yaml documents each rig.pneumatic default beside its source."""
    text = CONFIG.read_text().split("\n  pneumatic:\n", 1)[1]
    pn = PneumaticParams()
    # the flow curve is written out: the shipped table is the model's default
    assert tuple(map(tuple, load_config(CONFIG).config.rig.pneumatic.flow_curve)) == pn.flow_curve
    for key in RigConfig.model_fields["pneumatic"].annotation.model_fields:
        if key == "flow_curve":
            continue
        m = re.search(rf"^    {key}: null +# ([0-9.e+-]+)", text, re.M)
        assert m, key
        assert float(m.group(1)) == pytest.approx(getattr(pn, key), rel=2e-3), key


@pytest.mark.parametrize("table,says", [
    ("[[0,0],[5,0.9]]", "expected [5, 1]"),
    ("[[0.1,0],[5,1]]", "expected [0, 0]"),
    ("[[0,0],[2,0.5],[1,0.6],[5,1]]", "rise strictly"),
    ("[[0,0],[2,0.5],[3,0.4],[5,1]]", "never falls"),
    ("[[0,0],[5,1,2]]", "[volts, share] pairs"),
    ("[[0,0],[1,.nan],[5,1]]", "finite"),
])
def test_a_bad_flow_curve_is_one_line_naming_the_key(table, says):
    with pytest.raises(ConfigError) as err:
        load_config(CONFIG, [f"rig.pneumatic.flow_curve={table}"])
    line = err.value.lines
    assert len(line) == 1 and "rig.pneumatic.flow_curve" in line[0] and says in line[0], line


def test_a_flow_curve_given_in_the_config_reaches_the_plant():
    cfg = load("rig.drive=pneumatic", "rig.pneumatic.flow_curve=[[0,0],[1,0.2],[5,1]]",
               "rig.pneumatic.flow_scale=0.9")
    pn = SimRig(cfg).plant.pneumatic
    assert pn.flow_curve == ((0.0, 0.0), (1.0, 0.2), (5.0, 1.0)) and pn.flow_scale == 0.9


def test_rig_drive_pneumatic_builds_the_pneumatic_plant_from_the_rig():
    cfg = load("rig.drive=pneumatic", "rig.supply_pressure=5e5", "rig.spool_cutoff_hz=80",
               "rig.pneumatic.dead_volume_a=6e-5", "rig.K=9e4")
    rig = SimRig(cfg)
    assert isinstance(rig.plant, PneumaticPlant)
    pn = rig.plant.pneumatic
    assert (pn.supply_pressure, pn.spool_cutoff_hz, pn.dead_volume_a) == (5e5, 80.0, 6e-5)
    assert pn.dead_volume_b == PneumaticParams().dead_volume_b
    # the transducers read the chambers, both at the null equilibrium
    pa_v = rig.volts()[2]
    assert pa_v == pytest.approx(rig.plant.pa / cfg.sensors.pressure_a.scale + 1.0, abs=3 * LSB + 0.01)
    s = simulate(cfg, 6.0, FLICK).summary()
    assert not s["fell"], s


# ---------------------------------------------------------------------- the rig's own sensors
def test_the_rigs_sensors_are_not_the_controllers_map():
    cfg = load(*QUIET, "rig.sensors.slider.offset=0.2", "rig.sensors.angle.scale=0.11",
               "rig.initial_angle=0.011")
    cycle = ControlCycle(cfg)
    volts = SimRig(cfg).volts()
    cycle.step(volts, 0.0)
    # truth: slider centred, angle 0.011 rad; the controller, trusting sensors:, reads otherwise
    assert cycle.sensors.q1 == pytest.approx(0.2 * cfg.sensors.slider.scale, abs=LSB * 0.05)
    assert cycle.sensors.q2 == pytest.approx(0.011 / 0.11 * cfg.sensors.angle.scale, abs=LSB * 0.1)
    nominal = ControlCycle(load(*QUIET, "rig.initial_angle=0.011"))
    nominal.step(SimRig(load(*QUIET, "rig.initial_angle=0.011")).volts(), 0.0)
    assert nominal.sensors.q1 == pytest.approx(0.0, abs=LSB * 0.05)
    assert nominal.sensors.q2 == pytest.approx(0.011, abs=LSB * 0.1)


UNZEROED_V = 0.15  # 0.015 rad: inside the capture window, so it arms


def test_calibrate_recovers_an_unzeroed_pot_and_then_the_loop_balances(tmp_path, capsys):
    from pendctl.calibration import load_zeros

    zeros_file = f"sensors.calibration_file={tmp_path / 'zeros.yaml'}"
    sets = [f"rig.sensors.angle.offset={UNZEROED_V}", zeros_file, "backend.sim.mode=lockstep"]
    args = ["calibrate", "--config", str(CONFIG), "--seconds", "2"]
    assert main([*args, *(a for s in sets for a in ("--set", s))]) == 0, capsys.readouterr().err
    lc = load_config(CONFIG, sets)
    z = load_zeros(lc)
    assert lc.config.sensors.angle.offset == 0.0  # the controller's config knew nothing of it
    assert z.angle == pytest.approx(UNZEROED_V, abs=2 * LSB)
    assert z.slider == pytest.approx(0.0, abs=2 * LSB)
    # uncalibrated, the controller balances a pendulum it believes upright at 0.015 rad: the
    # truth must be upright (or the slider accelerates for ever), so the loop settles where the
    # gain's slider term cancels that angle, q1 = -K_q2 / K_q1 * 0.015 rad (about 0.1 m here).
    # That is plain state feedback's equilibrium (PLAIN): the shipped stick compensation doubles
    # the angle gains while the slider sticks, and so settles farther out (0.137 m here)
    blind_cfg = load_config(CONFIG, [*sets, *PLAIN]).config
    blind_cycle = ControlCycle(blind_cfg)
    k = blind_cycle.report.K.ravel()
    blind = simulate(blind_cfg, 12.0, FLICK, cycle=blind_cycle)
    t = blind.column("t_s")
    off = blind.column("slider_m")[t > 8.0].mean()
    wrong = UNZEROED_V * lc.config.sensors.angle.scale
    assert blind.trip is None and off == pytest.approx(-k[2] / k[0] * wrong, rel=0.15), (off, k)
    assert abs(off) > 0.05
    r = simulate(lc.config, 12.0, FLICK, cycle=ControlCycle(lc.config, zeros=z))
    s = r.summary()
    assert not s["fell"], s["trip"]
    assert s["settle_s"] is not None and s["settle_s"] < 2.0, s
    assert abs(r.column("slider_m")[t > 8.0].mean()) < 0.01  # held about the centre


# ---------------------------------------------------------------------- delay and spool
def _step_response(delay: float, spool_hz: float | None, steps: int, write_v: float = 7.0):
    """dp read back from the rig after each lock-step period, a step written at t = 0."""
    sets = [*QUIET, "plant.friction.model=none", f"rig.delay_s={delay!r}"]
    if spool_hz is not None:
        sets.append(f"rig.spool_cutoff_hz={spool_hz!r}")
    cfg = load(*sets)
    backend = SimBackend(cfg, mode="lockstep")
    backend.open()
    backend.read()  # t = 0
    backend.write(write_v)
    out = []
    for _ in range(steps):
        backend.read()
        out.append((backend.rig.t, backend.rig.plant.dp, backend.rig.valve_v))
    return cfg, out


@pytest.mark.parametrize("delay", [0.0, 0.005, 0.0037, 0.0075, 0.0123])
def test_a_command_reaches_the_valve_exactly_delay_s_later(delay):
    cfg, rows = _step_response(delay, None, 6)
    p, null = cfg.plant, cfg.valve.null_voltage
    u = 7.0 - null
    for t, dp, valve in rows:
        if t < delay - 1e-12:
            assert dp == 0.0 and valve == null, (t, dp)
        else:  # (1) from the instant the command arrived: 1 us of error would be 1.8 Pa here
            want = p.K * u * (1.0 - math.exp(-(t - delay) / p.tau))
            assert dp == pytest.approx(want, abs=1e-6 * p.K * u), (t, dp, want)
            assert valve == 7.0
    rig = SimRig(load(f"rig.delay_s={delay!r}"))  # at the rig itself: split at the instant
    rig.apply_valve(7.0)
    rig.advance(delay - 1e-6)
    assert rig.valve_v == (7.0 if delay < 1e-6 else null) and rig.command_v == 7.0
    rig.advance(2e-6)
    assert rig.valve_v == 7.0


def test_commands_written_before_time_moves_supersede_each_other():
    rig = SimRig(load("rig.delay_s=0.01"))
    for v in (9.0, 1.0, 6.5):  # a write storm at one instant: one pending command, the last
        rig.apply_valve(v)
    assert len(rig._pending) == 1
    rig.advance(0.01)
    assert rig.valve_v == 6.5 and rig.truth()["command_v"] == 6.5


def test_the_spool_lag_is_a_first_order_lag_ahead_of_the_drive():
    fc = 40.0
    cfg, rows = _step_response(0.0, fc, 8)
    p = cfg.plant
    ts, u = 1.0 / (2 * math.pi * fc), 2.0
    for t, dp, _ in rows:  # two first-order lags in cascade
        want = p.K * u * (1.0 - (p.tau * math.exp(-t / p.tau) - ts * math.exp(-t / ts)) / (p.tau - ts))
        assert dp == pytest.approx(want, abs=1e-4 * p.K * u), (t, dp, want)
    _, ideal = _step_response(0.0, None, 1)
    assert rows[0][1] < 0.8 * ideal[0][1]  # it really lags


# ---------------------------------------------------------------------- the angle stop
def test_a_pd_run_ends_with_the_pendulum_lying_on_its_stop():
    cfg = load("controller.kind=pd")
    stop = cfg.rig.angle_stop
    backend = SimBackend(cfg, mode="lockstep")
    r = simulate(cfg, 30.0, FLICK, backend=backend)
    s = r.summary()
    assert s["trip"] is not None and s["trip"]["reason"] == "stroke", s["trip"]
    assert s["max_angle_deg"] <= math.degrees(stop) + 1e-9  # 3535 deg before: it spun
    truth = backend.rig.truth()
    assert abs(truth["angle_rad"]) == pytest.approx(stop, abs=1e-9)  # lying on it
    assert truth["angle_rate_rads"] == 0.0
    assert truth["valve_v"] == pytest.approx(cfg.valve.null_voltage, abs=DAC_LSB)
    assert np.all(np.abs(r.column("angle_rad")) <= stop + 1e-12)


def test_without_a_stop_the_pendulum_falls_through():
    cfg = load("controller.kind=pd", "rig.angle_stop=null")
    assert simulate(cfg, 8.0, FLICK).summary()["max_angle_deg"] > 90.0


# ---------------------------------------------------------------------- the mismatch table
# From `python benchmarks/mismatch_table.py` (12 s, flick 0.5 rad/s at 2 s, seed 1, the shipped
# controller: stick compensation and the chatter governor, issue 18), with margin: every case
# held; max angle <= 1.78 deg; settle <= 0.96 s and residual <= 0.33 deg except friction 10 N
# (9.93 s, 0.62 deg: the stick-slip limit cycle). The plain LQR calmed K x0.7, tau x2 and
# friction 5 N only after 7-10 s too; stick compensation brings them under a second.
SLOW_TO_CALM = {"friction 10 N"}
CASES = cases(load())


@pytest.mark.slow
@pytest.mark.parametrize("label,sets", CASES, ids=[c[0] for c in CASES])
def test_the_nominal_controller_on_a_mismatched_rig_holds(label, sets):
    cfg = load(*sets)
    out, r = run_case(cfg, label, 12.0)
    assert r.trip is None, r.trip
    assert out.max_angle_deg < 3.0
    assert out.max_slider_m < 0.8 * cfg.limits.stroke
    if label in SLOW_TO_CALM:
        assert out.residual_deg < 2.5
    else:
        assert out.settle_s is not None and out.settle_s < 2.0, out
        assert out.residual_deg < 1.0
    # the controller was the nominal one all along
    assert r.extra["gain"] == ControlCycle(load()).report.K.ravel().tolist()


def test_a_rig_past_the_delay_margin_falls_by_a_clean_trip():
    """60 ms (12 periods) of delay: the loop cannot hold; the supervisor trips, the valve nulls."""
    cfg = load("rig.delay_s=0.06")
    out, r = run_case(cfg, "delay 60 ms", 6.0)
    assert out.trip in ("angle", "stroke"), r.trip
    null = cfg.valve.null_voltage
    assert out.valve_end_v == pytest.approx(null, abs=DAC_LSB)  # at the valve, not only as written
    assert r.column("valve_v")[-1] == pytest.approx(null, abs=DAC_LSB)
    assert out.max_angle_deg <= math.degrees(cfg.rig.angle_stop) + 1e-9
