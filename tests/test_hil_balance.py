"""HIL scenario 1: the daemon balances the simulated rig over the serial bridge for 15 s of flicks.

Everything asserted about the valve and the rig comes from simdaq's record (what the D/A
received, where the rig was), not from the daemon's status.
"""

from __future__ import annotations

import math
import time

import pytest

from tests.hil import hil_run

FLICKS = (0.5, -0.5, 0.6, -0.6, 0.5)  # rad/s, 3 s apart
SPACING_S = 3.0
CALM_AFTER_S = 2.0  # README: calm 1.3 s after a 0.5 rad/s flick at worst, in simulated time
CALM_DEG = 0.5  # README's "calm": |angle| below 0.5 deg
BOUND_DEG = 5.0  # these flicks peak near 1.5 deg here; the angle limit is 20 deg


@pytest.fixture
def hil(tmp_path, request):
    with hil_run(tmp_path, request.node, budget_s=90) as h:
        yield h


def test_balance_15s_with_flicks(hil):
    sd, d = hil.running()
    t_start = time.monotonic()
    for i, dw in enumerate(FLICKS):
        while time.monotonic() < t_start + 0.5 + SPACING_S * i:
            time.sleep(0.01)
        sd.ctl(cmd="flick", dw=dw)
    while time.monotonic() < t_start + 0.5 + SPACING_S * len(FLICKS):
        time.sleep(0.05)
    st = d.status()
    assert st["state"] == "RUNNING" and st["cycle"]["trips"] == 0, st["trip"]
    rec = sd.record()
    doc = rec.doc
    # every command the D/A received (tracked by simdaq on each write, not sampled)
    assert doc["valve_min"] >= 0.0 and doc["valve_max"] <= 10.0, (doc["valve_min"], doc["valve_max"])
    assert doc["watchdog_nulls"] == 0  # the link never went quiet long enough
    run = rec.window(t_start, t_start + 1e9)
    assert run[0]["t"] < t_start + 0.1, "the record does not reach back to the start of the run"
    assert max(abs(r["angle_rad"]) for r in run) < math.radians(BOUND_DEG)
    assert max(abs(r["slider_m"]) for r in run) < 0.15  # the stroke limit is 0.2 m
    flicks = rec.events("flick")
    assert len(flicks) == len(FLICKS)
    for f in flicks:
        w = rec.window(f["t"], f["t"] + SPACING_S)
        peak = max(abs(r["angle_rad"]) for r in w)
        late = [abs(r["angle_rad"]) for r in w if r["t"] >= f["t"] + CALM_AFTER_S]
        assert late and math.degrees(max(late)) < CALM_DEG, (math.degrees(peak), math.degrees(max(late)))
        assert peak > math.radians(0.5)  # the flick did move it
        # the controller drove the valve all along: D/A writes every cycle, not the null
        dac = [r for r in w if r["dac"]]
        assert len(dac) > 0.5 * SPACING_S * 200, len(dac)
    print(f"balance: {len(rec.dac_rows(t_start))} D/A writes in {SPACING_S * len(FLICKS):g} s, valve "
          f"{doc['valve_min']:.2f}..{doc['valve_max']:.2f} V, peak |angle| "
          f"{math.degrees(max(abs(r['angle_rad']) for r in run)):.2f} deg, overruns "
          f"{st['loop']['overruns']}, bad frames {st['runner']['bad_frames_total']}")
