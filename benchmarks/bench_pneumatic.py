"""The pneumatic drive: simulation speed beside the first-order plant, and what it adds beyond (1).

    python benchmarks/bench_pneumatic.py            # speed and the tables
    python benchmarks/bench_pneumatic.py --speed    # speed only

Speed: the shipped controller in closed loop at 1 kHz through pendctl.simulate (the one
control path), a 0.5 rad/s flick at 2 s, 30 s runs, best of 3, on the simulated rig with
its plant swapped for the pneumatic one; the first-order Plant measured in the same run.
Then each plant alone, replaying the valve commands that run recorded. The issue makes
the pneumatic rig the default only at >= 50x real time at 1 kHz.

Tables: the drive's small-signal fit of (1) by how the slider is held, by supply
pressure and by slider position; the blocked-valve air spring; the steady state under
large commands (flow saturation) against (1).
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.sim.backend import SimBackend  # noqa: E402
from drivers.sim.rig import SimRig  # noqa: E402
from pendctl.config import load_config  # noqa: E402
from pendctl.model import Plant, PlantParams  # noqa: E402
from pendctl.model.pneumatic import PneumaticParams, PneumaticPlant  # noqa: E402
from pendctl.model.pneumatic_response import (  # noqa: E402
    CALIBRATION_LEVELS,
    HOLDS,
    air_spring_hz,
    calibrate,
    small_signal_fit,
    steady_state,
)
from pendctl.simulate import simulate  # noqa: E402

CONFIG = ROOT / "config" / "pendulum.yaml"
RUN_S = 30.0
FLICK = [(2.0, 0.5)]


def _rig(cfg, drive: str) -> SimBackend:
    rig = SimRig(cfg)
    if drive == "pneumatic":
        plant = PneumaticPlant(rig.plant.params, max_step=cfg.rig.max_step_s)
        plant.set_state(rig.plant.state())
        rig.plant = plant
    return SimBackend(cfg, rig=rig, mode="lockstep")


def _plant_alone(cls, params: PlantParams, volts: list[float], period: float) -> float:
    """Wall microseconds per control period for the plant alone, replaying ``volts``."""
    best = float("inf")
    for _ in range(3):
        plant = cls(params)
        plant.set_state((0.0, 0.0, 0.0, 0.0, 0.0))
        t0 = time.perf_counter()
        for v in volts:
            plant.advance(period, v)
        best = min(best, (time.perf_counter() - t0) / len(volts) * 1e6)
    return best


def speed() -> None:
    print(f"closed loop at 1 kHz, shipped controller, {RUN_S:.0f} s with a 0.5 rad/s flick, best of 3")
    print(f"{'friction':>9} {'drive':>12} {'x real time':>12} {'us/period':>10} {'plant alone us':>15} "
          f"{'settle [s]':>11} {'max angle':>10}")
    for friction in ("none", "reset_integrator"):
        cfg = load_config(CONFIG, ["controller.rate_hz=1000", f"plant.friction.model={friction}",
                                   "backend.sim.mode=lockstep"]).config
        params = PlantParams.from_config(cfg)
        period = 1.0 / cfg.controller.rate_hz
        for drive, cls in (("first_order", Plant), ("pneumatic", PneumaticPlant)):
            best, result = 0.0, None
            for _ in range(3):
                r = simulate(cfg, RUN_S, FLICK, backend=_rig(cfg, drive))
                if r.summary()["realtime_factor"] > best:
                    best, result = r.summary()["realtime_factor"], r
            s = result.summary()
            alone = _plant_alone(cls, params, result.column("valve_v").tolist(), period)
            settle = "never" if s["settle_s"] is None else f"{s['settle_s']:.2f}"
            print(f"{friction:>9} {drive:>12} {best:12.0f} {1e6 / (best * 1000):10.1f} {alone:15.1f} "
                  f"{settle:>11} {s['max_angle_deg']:9.2f}d")


def tables() -> None:
    cfg = load_config(CONFIG, ["plant.friction.model=none"]).config
    p = PlantParams.from_config(cfg)
    p_fric = PlantParams.from_config(load_config(CONFIG).config)
    pn = PneumaticParams()
    print("\nsmall-signal fit of (1), +-0.05 V (calibrate's) and +-0.2 V square waves (2 s period, 8 s) at "
          "mid-stroke, 6 bar;"
          f" the paper: tau = {p.tau} s, K = {p.K:.3g} Pa/V")
    print(f"{'hold':>8} {'friction':>9} {'tau [s]':>8} {'K [Pa/V]':>9} {'tau/0.12':>9} {'K/1.1e5':>8} "
          f"{'VAF':>7}")
    for hold in HOLDS:
        for fric, params in (("off", p), ("on", p_fric)):
            if hold == "blocked" and fric == "on":
                continue
            for levels in (CALIBRATION_LEVELS, (0.2, -0.2)):
                f = small_signal_fit(params, pn, hold, levels=levels)
                print(f"{hold:>8} {fric:>9} {f.tau:8.3f} {f.K:9.3g} {f.tau / p.tau:9.2f} {f.K / p.K:8.2f} "
                      f"{f.vaf:7.4f}  +-{levels[0]:g} V")
    print(f"\nby supply pressure (gauge), mid-stroke, friction off, +-{CALIBRATION_LEVELS[0]:g} V")
    print(f"{'supply':>7} {'loop tau':>9} {'loop K':>9} {'blocked tau':>12} {'blocked K':>10} "
          f"{'null p':>7} {'air spring':>11}")
    for bar in (4, 5, 6, 7):
        q = replace(pn, supply_pressure=bar * 1e5)
        fl = small_signal_fit(p, q, "loop", levels=CALIBRATION_LEVELS)
        fb = small_signal_fit(p, q, "blocked", levels=CALIBRATION_LEVELS)
        plant = PneumaticPlant(p, q)
        print(f"{bar:5d} b {fl.tau:9.3f} {fl.K:9.3g} {fb.tau:12.3f} {fb.K:10.3g} "
              f"{plant.null_pressure / 1e5:5.2f} b {air_spring_hz(plant):8.2f} Hz")
    print("\nby slider position (loop hold), one-sided 0.2 V steps, friction off")
    print(f"{'q1 [m]':>7} {'+step tau':>10} {'+step K':>9} {'-step tau':>10} {'-step K':>9} "
          f"{'air spring':>11}")
    plant = PneumaticPlant(p, pn)
    for q in (-0.23, -0.2, -0.1, 0.0, 0.1, 0.2, 0.23):
        fp = small_signal_fit(p, pn, q_ref=q, levels=(0.2, 0.0))
        fm = small_signal_fit(p, pn, q_ref=q, levels=(0.0, -0.2))
        print(f"{q:7.2f} {fp.tau:10.3f} {fp.K:9.3g} {fm.tau:10.3f} {fm.K:9.3g} "
              f"{air_spring_hz(plant, q):8.2f} Hz")
    print("\nsteady state under a held command (flow saturation): slider free against b, or blocked")
    print(f"{'u [V]':>6} {'dp free':>9} {'v free':>8} {'dp (1)':>8} {'v (1)':>8} {'dp blocked':>11}")
    for u in (0.1, 0.25, 0.5, 1.0, 1.25, 1.5, 2.0, 3.0, 5.0):
        dpf, vf = steady_state(plant, u)
        dpb, _ = steady_state(plant, u, blocked=True)
        v_first = p.K * u * p.A / p.b
        print(f"{u:6.2f} {dpf / 1e5:7.2f} b {vf:4.2f} m/s {p.K * u / 1e5:6.2f} b {v_first:4.2f} m/s "
              f"{dpb / 1e5:9.2f} b")
    t0 = time.perf_counter()
    q, fit = calibrate(p, replace(pn, flow_scale=0.4, dead_volume_a=20e-6, dead_volume_b=20e-6))
    print(f"\ncalibrate() from flow_scale 0.4, dead volumes 20 cm^3: flow_scale {q.flow_scale:.4f}, "
          f"dead volume {q.dead_volume_a * 1e6:.1f} cm^3 -> tau {fit.tau:.4f} s, K {fit.K:.4g} Pa/V "
          f"({time.perf_counter() - t0:.1f} s; square wave +-{CALIBRATION_LEVELS[0]:g} V)")


if __name__ == "__main__":
    speed()
    if "--speed" not in sys.argv:
        tables()
