"""The stick-slip prediction of `pendctl design` (pendctl/design/stick_slip.py) against the
simulated rig: the limit cycle is the breakaway force over the force the stuck loop builds per
degree of the pendulum's divergence."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from pendctl.cli.main import main
from pendctl.design import design
from pendctl.design.stick_slip import stuck_phase
from pendctl.model import PlantParams
from pendctl.simulate import simulate
from tests.conftest import CONFIG, PLAIN, ROOT, load

sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_stick_slip import measured_deg, predicted_deg

# Measured ratios (benchmarks/bench_stick_slip.py: measured / predicted, seed 1, both signs,
# 30 s): plain LQR 1.03-1.04 at 2/5/10 N; two other weightings 0.94-0.97; the filtered
# derivative 1.05/0.99 at 2/5 N (at 10 N it falls: 4.1 deg predicted, past what design
# vouches for); the pneumatic drive 1.13/0.98/0.80 (its valve's gain grows with the command, the
# catalogue's flow curve; 1.34/1.30/1.25 on the earlier fine-metering edge); kind stick
# 1.07/0.80/0.74 (no pull-back). Every row on the pre-issue-18 controller (PLAIN: kind none, no
# governor) with its own change on top: the prediction is of the plain LQR loop (kind stick: the
# boosted one), and the governor is not in it
NO_GOV = "controller.governor.enabled=false"


@pytest.mark.slow
@pytest.mark.parametrize("sets,fcs,lo,hi", [
    ([*PLAIN], (2.0, 5.0, 10.0), 0.97, 1.08),
    ([*PLAIN, "estimator.kind=filtered_derivative"], (2.0, 5.0), 0.95, 1.10),
    ([*PLAIN, "controller.lqr.input_max=0.6"], (2.0, 5.0, 10.0), 0.90, 1.05),
    ([*PLAIN, "controller.lqr.state_max=[0.08,0.4,0.008,1.2,1.6e5]"], (2.0, 5.0, 10.0), 0.90, 1.05),
    ([*PLAIN, "rig.drive=pneumatic"], (2.0, 5.0, 10.0), 0.75, 1.20),
    ([NO_GOV, "controller.friction_compensation.kind=stick"], (2.0, 5.0, 10.0), 0.68, 1.12),
], ids=["plain", "filtered-derivative", "input_max-0.6", "angle-weight-x2", "pneumatic", "stick"])
@pytest.mark.slow
def test_the_prediction_is_the_residual_the_rig_shows(sets, fcs, lo, hi):
    for fc in fcs:
        ratio = measured_deg(sets, fc) / predicted_deg(sets, fc)
        assert lo <= ratio <= hi, (sets, fc, ratio)


# the rig's slider held (a breakaway it never reaches, a stiff bristle), no sensor noise, armed at once
HELD = ["rig.friction.coulomb=1000.0", "rig.friction.static=1000.0", "rig.friction.stiffness=1.0e6",
        "rig.initial_angle=2e-5", "limits.arm_hold_s=0.0",
        *(f"rig.sensors.{ch}.noise=0" for ch in ("slider", "angle", "pressure_a", "pressure_b"))]


# Measured force per degree of e on the held rig, over |e| 0.3-3 deg, against the prediction:
# plain 11.76-12.39 (12.24), stick 16.67-17.42 (17.18), filtered derivative 3.45-3.87 (3.65),
# input_max 0.6 7.11-7.48 (7.33)
@pytest.mark.parametrize("sets", [[*PLAIN], [NO_GOV, "controller.friction_compensation.kind=stick"],
                                  [*PLAIN, "estimator.kind=filtered_derivative"],
                                  [*PLAIN, "controller.lqr.input_max=0.6"]],
                         ids=["plain", "stick", "filtered-derivative", "input_max-0.6"])
def test_on_a_held_slider_the_loop_builds_the_predicted_force_per_degree(sets):
    """The prediction's core, checked apart from any limit cycle: the nonlinear rig with its
    slider held, through the one control path; the piston force over e while the mode dominates."""
    cfg = load(*HELD, *sets)
    r = simulate(cfg, 2.0, [])
    p = PlantParams.from_config(cfg)
    w0 = math.sqrt(p.m2 * p.g * p.L / (p.J + p.m2 * p.L ** 2))  # apart from pendulum_rate, on purpose
    t, q, dp = r.column("t_s"), r.column("angle_rad"), r.column("dp_pa")
    e = q + np.gradient(q, t) / w0
    mode = (np.abs(e) > math.radians(0.3)) & (np.abs(e) < math.radians(3.0))
    assert mode.sum() > 40  # 0.2 s of it
    assert r.summary()["max_slider_m"] < 2e-4  # held
    per_deg = np.abs(p.A * dp[mode] / np.degrees(e[mode]))
    predicted = 1.0 / math.degrees(stuck_phase(cfg, design(cfg)).divergence_per_newton)
    assert per_deg.min() > 0.93 * predicted and per_deg.max() < 1.07 * predicted, (per_deg, predicted)
    # and the pendulum diverges at its own rate: the stuck loop cannot act on it
    rate = np.polyfit(t[mode], np.log(np.abs(e[mode])), 1)[0]
    assert rate == pytest.approx(w0, rel=0.03)


@pytest.mark.slow
def test_the_cycle_scales_with_the_breakaway_and_shrinks_with_the_angle_gain():
    """On plain LQR (PLAIN; the shipped stick kind since issue 18 is the boosted case below)."""
    cfg = load(*PLAIN)
    base = stuck_phase(cfg, design(cfg))
    assert base.boost == 0.0
    doubled = load(*PLAIN, "plant.friction.static=9.0")
    d = stuck_phase(doubled, design(doubled))
    assert d.divergence_per_newton == pytest.approx(base.divergence_per_newton, rel=1e-9)
    assert d.limit_cycle_rad == pytest.approx(2 * base.limit_cycle_rad, rel=1e-9)
    k = [float(x) for x in design(cfg).K.ravel()]
    stiffer = load(*PLAIN, f"controller.gain=[{k[0]},{k[1]},{2 * k[2]},{2 * k[3]},{k[4]}]")
    assert stuck_phase(stiffer, design(stiffer)).divergence_per_newton < 0.8 * base.divergence_per_newton
    boosted = load(*PLAIN, "controller.friction_compensation.kind=stick")
    b = stuck_phase(boosted, design(boosted))
    assert b.boost == 1.0 and b.divergence_per_newton < 0.8 * base.divergence_per_newton


def test_no_stick_friction_no_cycle():
    cfg = load("plant.friction.model=none")
    s = stuck_phase(cfg, design(cfg))
    assert s.breakaway_n is None and s.limit_cycle_rad is None
    assert s.to_json()["limit_cycle_deg"] is None


def test_with_no_feedback_only_the_pendulums_pull_is_held():
    """Gain 0: the friction holds the pendulum's own pull m2 L w0^2 q2, with q2 = e / 2 on the mode."""
    cfg = load("controller.gain=[0,0,0,0,0]")
    s = stuck_phase(cfg, design(cfg))
    p = PlantParams.from_config(cfg)
    assert s.divergence_per_newton == pytest.approx(2.0 / (p.m2 * p.g), rel=1e-6)  # L w0^2 = g here (J 0)


def test_a_controller_mode_faster_than_the_pendulum_gives_no_prediction():
    cfg = load("controller.gain=[-12,-32,83,7.5,1e-2]")  # a dp gain 250x the design's
    assert stuck_phase(cfg, design(cfg)) is None


def _design(*sets: str, json_out: bool = False) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "pendctl", "design", "--config", str(CONFIG)]
    args += ["--json"] if json_out else []
    for s in sets:
        args += ["--set", s]
    return subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=60)


@pytest.mark.slow
def test_pendctl_design_prints_and_serialises_the_prediction():
    """Plain LQR's prediction (PLAIN: the shipped stick kind adds its boost, stick_boost 1)."""
    r = _design(*PLAIN, "plant.friction.static=6.0", json_out=True)
    assert r.returncode == 0, r.stderr
    j = json.loads(r.stdout)["stick_slip"]
    assert j["breakaway_n"] == 6.0 and j["stick_boost"] == 0.0
    assert j["limit_cycle_deg"] == pytest.approx(6.0 * j["divergence_deg_per_newton"], rel=1e-9)
    text = _design(*PLAIN, "plant.friction.static=6.0")
    assert text.returncode == 0, text.stderr
    line = next(x for x in text.stdout.splitlines() if "-> a limit cycle of about" in x)
    assert f"plant.friction.static 6 N -> a limit cycle of about {j['limit_cycle_deg']:.2f} deg" in line
    assert "checked on the simulated first-order rig" in line
    per_deg = 1.0 / j["divergence_deg_per_newton"]
    assert f"builds {per_deg:.1f} N of piston force per degree" in text.stdout


@pytest.mark.parametrize("sets,says", [
    (["plant.friction.model=none"], "no stick friction: no limit cycle predicted"),
    (["controller.kind=pd"], "stick-slip: no prediction: the closed loop is unstable"),
    (["controller.gain=[-12,-32,83,7.5,1e-2]"], "no prediction"),
    (["plant.friction.static=200"], "past the 2.1 deg it was checked to"),
    (["plant.friction.static=400"], "passes limits.angle 20.1 deg before the slider breaks away"),
    (["controller.friction_compensation.kind=stick"], "kind stick's pull-back is not in it"),
])
@pytest.mark.slow
def test_pendctl_design_says_where_the_prediction_does_not_hold(sets, says, capsys):
    """In this process (the same main() the command runs; the process boundary is tested above)."""
    assert main(["design", "--config", str(CONFIG), *(a for s in sets for a in ("--set", s))]) == 0
    assert says in capsys.readouterr().out
