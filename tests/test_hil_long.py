"""HIL long runs: lock-step (deterministic, in CI) and a real-time soak (on demand: -m soak).

Lock-step: simdaq --lockstep advances the rig one control period per read batch and the
daemon runs its loop free (daemon.free_run: no sleep, t = k * period, lateness 0), so the
pair runs as fast as the two processes can trade frames; flicks land at scheduled
*simulated* times (the test watches simdaq's clock), so the run is the same every time.
"""

from __future__ import annotations

import math
import os
import random
import time

import pytest

from tests.hil import PERIOD, Record, at_null, hil_run

LOCKSTEP_S = float(os.environ.get("PENDCTL_HIL_LOCKSTEP_S", "600"))  # simulated seconds
SOAK_S = float(os.environ.get("PENDCTL_HIL_SOAK_S", "180"))  # wall seconds
ANGLE_BOUND = math.radians(5.0)


def flick_schedule(duration: float, seed: int = 5) -> list[tuple[float, float]]:
    """(t, dw): a flick every 3-6 s, 0.2-0.6 rad/s either way, from a fixed seed."""
    rng = random.Random(seed)
    out, t = [], 2.0
    while t < duration - 3.0:
        out.append((t, rng.choice((-1, 1)) * rng.uniform(0.2, 0.6)))
        t += rng.uniform(3.0, 6.0)
    return out


@pytest.fixture
def hil(tmp_path, request):
    # a hang detector, not a timing claim: 600 simulated s take 35 s here idle, 300 s on a
    # machine loaded to a load average of 13 (the pair trades two pty round trips a cycle)
    with hil_run(tmp_path, request.node, budget_s=max(1.5 * LOCKSTEP_S, SOAK_S + 120.0, 300.0)) as h:
        yield h


@pytest.mark.slow
def test_lockstep_10_minutes_with_random_flicks(hil):
    sd, d = hil.lockstep()  # a stalled simdaq must not count here: tests/hil.py LOCKSTEP_SETS
    rss0 = d.rss_kb(), sd.rss_kb()
    schedule = flick_schedule(LOCKSTEP_S)
    w0 = time.monotonic()
    t_sim = sd.sim_time()
    flicked = 0
    while t_sim < LOCKSTEP_S:  # flicks at their simulated times, give or take a few periods
        if flicked < len(schedule) and t_sim >= schedule[flicked][0]:
            sd.ctl(cmd="flick", dw=schedule[flicked][1])
            flicked += 1
        time.sleep(0.02)  # every 0.3 s simulated: polled faster, simdaq slows the pair down
        t_sim = sd.sim_time()
    wall = time.monotonic() - w0
    st = d.status()
    rss1 = d.rss_kb(), sd.rss_kb()
    doc = sd.record(20000).doc
    stats = sd.stats()
    print(f"lock-step: {t_sim:.0f} s simulated in {wall:.1f} s wall ({t_sim / wall:.1f}x), "
          f"{st['loop']['cycles']} cycles, {flicked} flicks, trips {st['cycle']['trips']}, "
          f"bad frames {st['runner']['bad_frames_total']}; max |angle| "
          f"{math.degrees(doc['angle_max_abs']):.2f} deg, max |slider| {doc['slider_max_abs'] * 1e3:.1f} "
          f"mm, valve {doc['valve_min']:.2f}..{doc['valve_max']:.2f} V; RSS daemon {rss0[0]} -> "
          f"{rss1[0]} kB, simdaq {rss0[1]} -> {rss1[1]} kB")
    assert st["state"] == "RUNNING" and st["cycle"]["trips"] == 0, st["trip"]
    assert flicked == len(schedule) and flicked >= LOCKSTEP_S / 6 - 1
    # lock-step: exactly one period of rig per daemon read (the first read excepted)
    assert stats["mode"] == "lockstep"
    assert abs(stats["t_sim_s"] - (stats["requests"] - 1) * PERIOD) < 1.0, stats
    # where the rig went, over every read and write of the run (simdaq's run-long extremes)
    assert doc["angle_max_abs"] < ANGLE_BOUND
    assert doc["slider_max_abs"] < 0.15
    # the last 20000 rows: a D/A write every cycle, the valve driven (not held at the null)
    dac = Record(doc, sd.t0).dac_rows()
    driven = sum(not at_null(r["valve_v"]) for r in dac)
    assert len(dac) > 9000 and driven > 0.5 * len(dac), (len(dac), driven)
    assert doc["valve_min"] >= 0.0 and doc["valve_max"] <= 10.0
    assert doc["watchdog_nulls"] == 0
    assert rss1[0] < rss0[0] + 20_000  # no per-cycle growth: 20 MB is far below 120000 cycles' worth


@pytest.mark.soak
@pytest.mark.slow  # so the fast tier's -m "not slow" (which replaces addopts' -m) leaves it out too
@pytest.mark.serial  # real time: alone under xdist
def test_realtime_soak(hil):
    """A few minutes in real time with flicks; prints trips, overruns and latency figures."""
    sd, d = hil.running(watchdog_ms=100)
    schedule = flick_schedule(SOAK_S, seed=11)
    w0 = time.monotonic()
    flicked = 0
    rss0 = d.rss_kb()
    while time.monotonic() - w0 < SOAK_S:
        t = time.monotonic() - w0
        if flicked < len(schedule) and t >= schedule[flicked][0]:
            sd.ctl(cmd="flick", dw=schedule[flicked][1])
            flicked += 1
        time.sleep(0.05)
    st = d.status()
    doc = sd.record(1).doc
    loop = st["loop"]
    w, c = loop.get("wake_ms", {}), loop.get("compute_us", {})
    print(f"\nsoak: {SOAK_S:.0f} s real time, {loop['cycles']} cycles, {flicked} flicks, trips "
          f"{st['cycle']['trips']} ({st['trip']}), overruns {loop['overruns']} (missed periods "
          f"{loop['missed_periods']}), bad frames {st['runner']['bad_frames_total']}, bridge "
          f"timeouts {st['backend'].get('timeouts')}, watchdog nulls {doc['watchdog_nulls']}")
    print(f"soak: wake latency [ms] (last {loop['window']} cycles) p50 {w.get('p50', 0):.3f} p99 "
          f"{w.get('p99', 0):.3f}, run max {w.get('max', 0):.1f}; compute [us] p50 {c.get('p50', 0):.0f} "
          f"p99 {c.get('p99', 0):.0f} max {c.get('max', 0):.0f}; bridge max wait "
          f"{st['backend'].get('max_wait_ms')} ms")
    print(f"soak: max |angle| {math.degrees(doc['angle_max_abs']):.2f} deg, max |slider| "
          f"{doc['slider_max_abs'] * 1e3:.1f} mm, valve {doc['valve_min']:.2f}..{doc['valve_max']:.2f} V; "
          f"RSS {rss0} -> {d.rss_kb()} kB")
    assert st["cycle"]["trips"] == 0, st["trip"]


def test_free_run_loop_ticks_k_periods_never_late():
    """daemon.free_run: no sleep, t = k * period, lateness 0, even when a tick takes long."""
    from pendctl.daemon.loop import FixedRateLoop, LoopStats

    seen: list[tuple[float, float]] = []
    loop: FixedRateLoop

    def tick(t: float, late: float) -> None:
        seen.append((t, late))
        if len(seen) == 3:
            time.sleep(0.05)  # ten periods: a paced loop would count an overrun here
        if len(seen) == 50:
            loop.request_stop()

    loop = FixedRateLoop(PERIOD, tick, LoopStats(64), freeze_gc=False, free_run=True)
    loop.run()
    assert [round(t / PERIOD, 6) for t, _ in seen] == list(range(50))
    assert all(late == 0.0 for _, late in seen)
    assert loop.stats.overruns == 0 and loop.stats.missed == 0


def test_free_run_is_never_late_by_even_an_ulp():
    """t0 + k * period with t0 = now - k * period is now give or take an ulp: a rounding up
    made the loop sleep, and a VM stall in that sleep came back as lateness (main: 77 overruns
    and a 13.5 ms wake in 8 s of a lock-step daemon, once a latency trip). 20000 cycles here gave
    about 20 nonzero values before the fix."""
    from pendctl.daemon.loop import FixedRateLoop, LoopStats

    lates: list[float] = []
    loop: FixedRateLoop

    def tick(t: float, late: float) -> None:
        lates.append(late)
        if len(lates) == 20000:
            loop.request_stop()

    loop = FixedRateLoop(PERIOD, tick, LoopStats(64), freeze_gc=False, free_run=True)
    loop.run()
    assert [x for x in lates if x != 0.0] == []
    assert loop.stats.overruns == 0 and loop.stats.wake_max == 0.0
