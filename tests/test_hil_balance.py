"""HIL scenario 1: the daemon balances the simulated rig over the serial bridge through 15 s of
flicks, in lock step, and does what the offline simulation of the same flicks does.

Lock step (tests/hil.py, LOCKSTEP_SETS): the rig advances one control period per read and the
daemon runs unpaced, so a VM stall pauses the pair and cannot change the outcome; every time
here is simulated. Everything asserted about the valve and the rig comes from simdaq's record
(what the D/A received, where the rig was), not from the daemon's status.

The calm bound is not a number tuned on a quiet machine: the test simulates the very flicks
the rig got (their simulated times from the record) offline, with pendctl's own closed loop on
the lock-step sim backend, for several noise seeds, and bounds the HIL residual by the worst
of those plus a margin for what differs (the noise draws; a flick landing between the read and
the D/A write of a cycle, which offline flicks cannot).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from pendctl.config import load_config
from pendctl.simulate import CALM_RAD, simulate
from tests.hil import HIL, PERIOD, hil_run

FLICKS = (0.5, -0.5, 0.6, -0.6, 0.5)  # rad/s, one every SPACING_S of simulated time
SPACING_S = 3.0
FIRST_S = 1.0  # the first flick, simulated seconds after the start (armed at 0.5 s)
CALM_AFTER_S = 2.0  # README: calm 1.3 s after a 0.5 rad/s flick at worst, in simulated time
SEEDS = (1, 2, 3, 4)  # the offline reference's noise seeds (simdaq's rig draws its own)
# HIL residual <= offline worst over SEEDS + this. Offline, these flicks leave 0.14-0.19 deg
# (seeds 1-6, both signs, the flicks shifted 0-5 periods: per flick a spread of at most 0.015
# deg over seeds); the HIL is one more noise draw. In 5 runs here (2 under load) it exceeded the
# offline worst of SEEDS by at most 0.010 deg; 0.05 deg is five times that.
MARGIN_DEG = 0.05
BOUND_DEG = 5.0  # these flicks peak near 1.5 deg; the angle limit is 20 deg


@pytest.fixture
def hil(tmp_path, request):
    with hil_run(tmp_path, request.node, budget_s=120) as h:
        yield h


def offline(flicks: list[tuple[float, float]], t_end: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(t, |angle|) of config/hil.yaml's closed loop in simulated time, the same flicks."""
    base = load_config(HIL).config
    key = "rig.seed" if hasattr(base, "rig") else "backend.sim.seed"  # main moved it to rig:
    cfg = load_config(HIL, [f"{key}={seed}"]).config
    r = simulate(cfg, t_end, flicks)
    assert r.trip is None, r.trip
    return r.column("t_s"), np.abs(r.column("angle_rad"))


def residuals(t: np.ndarray, a: np.ndarray, flick_t: list[float]) -> list[float]:
    """Per flick: max |angle| from CALM_AFTER_S after it to the next flick (or the end) [rad]."""
    ends = [*flick_t[1:], t[-1] + PERIOD]
    return [float(a[(t >= f + CALM_AFTER_S) & (t < e)].max()) for f, e in zip(flick_t, ends, strict=True)]


@pytest.mark.slow
def test_balance_15s_with_flicks(hil):
    sd, d = hil.lockstep()
    t_next = FIRST_S
    for dw in FLICKS:  # each at least SPACING_S after the last one landed (a stall only delays)
        sd.wait_sim(t_next)
        sd.ctl(cmd="flick", dw=dw)
        t_next = sd.sim_time() + SPACING_S
    t_end = sd.wait_sim(t_next)
    st = d.status()
    assert st["state"] == "RUNNING" and st["cycle"]["trips"] == 0, st["trip"]
    rec = sd.record()
    doc = rec.doc
    # every command the D/A received (tracked by simdaq on each write, not sampled)
    assert doc["valve_min"] >= 0.0 and doc["valve_max"] <= 10.0, (doc["valve_min"], doc["valve_max"])
    assert doc["watchdog_nulls"] == 0
    assert rec.rows[0]["t_sim_s"] == 0.0, "the record does not reach back to the start of the run"
    run = rec.sim_window(0.0, t_end)
    assert max(abs(r["angle_rad"]) for r in run) < math.radians(BOUND_DEG)
    assert max(abs(r["slider_m"]) for r in run) < 0.15  # the stroke limit is 0.2 m
    flicks = rec.events("flick")
    assert len(flicks) == len(FLICKS)
    flick_t = [f["t_sim_s"] for f in flicks]
    assert all(b - a >= SPACING_S - PERIOD for a, b in itertools.pairwise(flick_t))
    # the rig's reads: |angle| as sampled (a D/A row repeats the read's rig state)
    reads = [r for r in run if not r["dac"]]
    t = np.array([r["t_sim_s"] for r in reads])
    a = np.abs(np.array([r["angle_rad"] for r in reads]))
    hil_res = residuals(t, a, flick_t)
    for f, (ft, peak_w) in enumerate(zip(flick_t, [a[(t >= x) & (t < x + SPACING_S)].max() for x in flick_t],
                                         strict=True)):
        assert peak_w > math.radians(0.5), (f, math.degrees(peak_w))  # the flick did move it
        # the controller drove the valve every cycle: one D/A write per period, none at a rail
        dac = [r for r in rec.sim_window(ft, ft + SPACING_S) if r["dac"]]
        assert len(dac) >= round(SPACING_S / PERIOD) - 2, len(dac)
    # the same flicks offline, in simulated time: the reference the HIL must match
    ref = [residuals(*offline(list(zip(flick_t, FLICKS, strict=True)), t_end, s), flick_t) for s in SEEDS]
    worst = np.max(ref, axis=0)
    print(f"balance (lock step): HIL residual [deg] {' '.join(f'{math.degrees(x):.3f}' for x in hil_res)}; "
          f"offline worst of seeds {SEEDS} {' '.join(f'{math.degrees(x):.3f}' for x in worst)}; "
          f"flicks at {' '.join(f'{x:.3f}' for x in flick_t)} s; {len(rec.dac_rows())} D/A writes; "
          f"valve {doc['valve_min']:.2f}..{doc['valve_max']:.2f} V; bad frames "
          f"{st['runner']['bad_frames_total']}")
    assert max(worst) < CALM_RAD  # README's "calm" holds offline for these flicks ...
    for f, (h, w) in enumerate(zip(hil_res, worst, strict=True)):  # ... and the HIL does as well
        assert h <= w + math.radians(MARGIN_DEG), (f, math.degrees(h), math.degrees(w))
