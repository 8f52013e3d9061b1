"""HIL scenarios 2-8: faults on the rig, the link and the daemon, each ending at the valve's null.

Every claim about the valve and the rig is read from simdaq's record (see tests/hil.py):
cycles are counted in the D/A writes simdaq received, so a scheduling stall of this VM does
not change a count.

Two kinds of test. Those about behaviour (a wire break, DRDY stuck, corrupt replies) run in
lock step (``hil.lockstep()``): the rig advances one period per read, the
daemon runs unpaced, and a VM stall (50-200 ms here, at random) pauses the pair and changes
nothing. Those about real time (the link going silent, the cable pulled, simdaq or the daemon
killed, the daemon stalled), and the stroke limit (a person stands the pendulum up and resets at
a person's pace while nothing controls it), run in real time, and every timing claim is about what the daemon
and simdaq did with the stalls they got: a watchdog null comes no sooner than its timeout after
the last frame and no later than that plus simdaq's own stall as its record shows it; a trip
before the fault was injected must be one a stall explains (``ensure_running``).
"""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from drivers.factory import make_backend
from pendctl.config import load_config
from tests.conftest import PLAIN
from tests.hil import (
    HIL,
    LSB,
    NULL_V,
    PERIOD,
    at_null,
    ensure_running,
    hil_run,
    pendctl,
    stall_trip,
    wait_for,
)

STROKE = 0.2  # limits.stroke in config/hil.yaml [m]
MAX_LATENCY_S = 0.150  # limits.max_latency_ms
MAX_BAD = 3  # limits.max_corrupt_frames
# the real-time tests run alone under pytest-xdist (tests/conftest.py): their bounds are wall
# clock, measured with the machine's other core free for simdaq and the relay
REALTIME = pytest.mark.serial


@pytest.fixture
def hil(tmp_path, request):
    with hil_run(tmp_path, request.node, budget_s=90) as h:
        yield h


def settle(seconds: float = 0.5) -> None:
    time.sleep(seconds)


def valve_holds_null(sd, rec, after_row) -> None:
    """From the trip on, the D/A got nothing but the null, and holds it now."""
    later = rec.dac_after(after_row)
    assert all(at_null(r["valve_v"]) for r in later), [r["valve_v"] for r in later
                                                       if not at_null(r["valve_v"])]
    assert at_null(sd.truth()["valve_v"])


# ---------------------------------------------------------------------------- 2. stroke limit
@REALTIME
@pytest.mark.slow
def test_stroke_limit_trips_within_a_cycle_and_reset_rearms_in_the_window(hil):
    """In real time (not lock step): a person stands the pendulum up and resets while the
    valve is at its null; in lock step the rig would fall in the simulated seconds a reset takes."""
    sd, d = hil.running()
    settle(1.0)
    for _ in range(3):
        ensure_running(sd, d)
        # offline (pendctl simulate, config/hil.yaml as shipped): 2.4 rad/s runs the slider past
        # 0.2 m with the angle near 1 deg, the middle of the 2.0-2.8 rad/s that do with it under
        # 10 deg. Not more: the chatter governor contracts on the slam a big flick starts with, and
        # from 3 rad/s the pendulum reaches the 20 deg angle limit first (the plain LQR held
        # 3 rad/s to the stroke limit at 3 deg)
        sd.ctl(cmd="flick", dw=2.4)
        st = d.wait_state("FAULT", 10)
        if st["trip"]["reason"] != "stroke" and stall_trip(st, sd):
            continue  # a stall tripped it first: stand it up, reset, flick again
        break
    assert st["trip"]["reason"] == "stroke", st["trip"]
    settle(0.5)
    rec = sd.record()
    flick = rec.events("flick")[-1]
    cross = next((r for r in rec.rows[flick["i"]:] if abs(r["slider_m"]) > STROKE), None)
    assert cross is not None, f"the record shows no slider past {STROKE} m after the flick"
    n = rec.cycles_to_null(cross)
    # the first read after the rig crossed sees it, unless the crossing was within the sensor's
    # noise and quantisation of the limit: then the next one does
    assert 1 <= n <= 2, n
    null_row = rec.dac_after(cross)[n - 1]
    before = rec.rows[cross["i"] - 1]
    print(f"stroke trip: {n} cycle(s) after the first sample past the limit; the crossing fell between "
          f"t_sim {before['t_sim_s']:.4f} and {cross['t_sim_s']:.4f} s, the null at "
          f"{null_row['t_sim_s']:.4f} s ({(null_row['t_sim_s'] - before['t_sim_s']) / PERIOD:.2f} periods "
          f"after the last sample inside); |angle| there {abs(cross['angle_rad']):.3f} rad")
    assert abs(cross["angle_rad"]) < 0.3  # a stroke trip, the pendulum still up
    valve_holds_null(sd, rec, null_row)
    # latched: the rig falls, the daemon stays in FAULT and the valve at null
    settle(1.0)
    assert d.status()["state"] == "FAULT"
    # a reset while the pendulum lies fallen could not hold: refused in one line saying what to
    # fix, the fault stays latched
    r = d.cli("reset")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, (r.returncode, r.stdout, r.stderr)
    assert "refused" in r.stderr, r.stderr
    t_reset = time.monotonic()
    end = t_reset + 1.5
    while time.monotonic() < end:
        assert d.status()["state"] == "FAULT"
        time.sleep(0.05)
    rec = sd.record()
    assert all(at_null(x["valve_v"]) for x in rec.dac_rows(t_reset))
    # hands stand it back upright. simdaq answers once it has, before the daemon's next read, so
    # every cycle that read the fallen pendulum is over: the state now is final for those reads
    # (before, a read in flight could trip sensor_rail after this status said IDLE)
    sd.ctl(cmd="upright")
    t_up = time.monotonic()
    # at once (over the socket: the CLI is the fallen case's above): a FAULT from the fallen
    # pendulum (a rail, or the refused reset) cleared, or nothing to clear
    d.reset()
    st = d.wait_state("RUNNING", 15)
    assert st["cycle"]["arms"] == 2
    settle(1.0)
    rec = sd.record()
    driven = [x for x in rec.dac_rows(t_up) if not at_null(x["valve_v"])]
    assert len(driven) > 50  # the controller drives the valve again ...
    held = rec.window(driven[0]["t"], driven[-1]["t"])
    assert max(abs(x["angle_rad"]) for x in held) < 0.05  # ... and holds it up
    st = d.status()
    assert st["state"] == "RUNNING" or stall_trip(st, sd), st["trip"]  # (unless a stall tripped it)


@pytest.mark.slow
def test_upright_is_answered_after_the_controllers_next_read(hil):
    """The cause of the race above: simdaq stands the pendulum up between two of the
    controller's cycles, just before its next read, and answers only then."""
    sd = hil.simdaq(lockstep=True, watchdog_ms=2000)
    t = sd.ctl(cmd="upright")["t_sim_s"]  # nobody on the link: at once
    assert t == 0.0
    be = make_backend(load_config(HIL, [f"backend.pcl812.device={sd.path}",  # lock step's deadline
                                        "backend.pcl812.link_timeout_s=1.0"]).config)
    be.open()
    try:
        sd.ctl(cmd="flick", dw=3.0)
        for _ in range(60):  # 0.3 s simulated, the valve at its null: falling
            be.read()
            be.write(NULL_V)
        fallen = sd.truth()["truth"]["angle_rad"]
        assert abs(fallen) > 0.3, fallen
        reply: dict = {}
        th = threading.Thread(target=lambda: reply.update(sd.ctl(cmd="upright")), daemon=True)
        th.start()
        time.sleep(0.3)
        assert th.is_alive() and not reply  # a controller on the link: not before its next read
        assert sd.truth()["truth"]["angle_rad"] == fallen
        volts = be.read()  # that read already sees it upright
        th.join(5)
        assert reply["ok"] and reply["t_sim_s"] == sd.truth()["truth"]["t_s"]
        assert abs(volts[1]) < 0.02 and abs(volts[0]) < 0.02, volts  # angle, slider at the zero
        rows = sd.record().rows
        ups = [i for i, r in enumerate(rows) if r["event"] == "upright"]
        assert ups, "simdaq's record has no upright row"
        up = ups[0]
        assert rows[up + 1]["t_sim_s"] == rows[up]["t_sim_s"] and rows[up + 1]["event"] == ""
    finally:
        be.close()


# ---------------------------------------------------------------------------- 3. wire break
@pytest.mark.slow
def test_angle_wire_break_trips_within_two_cycles(hil):
    sd, d = hil.lockstep()
    sd.wait_sim(1.0)
    sd.ctl(cmd="break", channel="angle")  # the input at the +rail
    st = d.wait_state("FAULT", 10)
    assert st["trip"]["reason"] == "sensor_rail" and st["trip"]["values"]["channel"] == "angle", st["trip"]
    rec = sd.record()
    brk = rec.events("break angle")[-1]
    n = rec.cycles_to_null(brk)
    # the next read sees the rail and that cycle writes the null; the write of a cycle whose
    # read came just before the break is the one allowed before it
    assert 1 <= n <= 2, n
    print(f"wire break: the null {n} D/A write(s) after the break")
    valve_holds_null(sd, rec, rec.dac_after(brk)[n - 1])


# ---------------------------------------------------------------------------- 3b. valve chatter
PNEUMATIC_5MS = ("--set", "rig.drive=pneumatic", "--set", "rig.delay_s=0.005")  # simdaq's truth


@pytest.mark.slow
def test_a_loop_slamming_the_valve_on_a_delayed_pneumatic_rig_trips_at_the_null(hil):
    """The truth the daemon has not met before: the pneumatic drive with 5 ms of I/O delay. The
    plain LQR (the controller before issue 18, tests/conftest.PLAIN, set on the daemon's side)
    slams 0-10 V there (40 swings a second); the daemon trips valve_chatter on the fifth swing
    within a second, says so in status and in one trip event, and writes the null."""
    sd, d = hil.lockstep(*PLAIN, simdaq_args=PNEUMATIC_5MS)
    t = sd.wait_sim(1.0)
    sd.ctl(cmd="flick", dw=0.5)
    st = d.wait_state("FAULT", 20)
    assert st["trip"]["reason"] == "valve_chatter", st["trip"]
    assert st["trip"]["values"]["swings"] == 5 and st["trip"]["values"]["window_s"] == 1.0
    rec = sd.record()
    flick = rec.events("flick")[-1]
    assert flick["t_sim_s"] - t < 0.1
    tripped = next(r for r in rec.dac_after(flick) if at_null(r["valve_v"]))
    assert tripped["t_sim_s"] - flick["t_sim_s"] < 1.0  # within a second of simulated time
    swung = [r["valve_v"] for r in rec.dac_after(flick) if r["t_sim_s"] < tripped["t_sim_s"]]
    assert min(swung) < 0.5 and max(swung) > 9.5  # it did slam between the rails
    valve_holds_null(sd, rec, tripped)
    r = d.cli("stop")
    assert r.returncode == 0, r.stderr
    assert d.wait(15) == 0
    trips = [e for e in d.events() if e.get("event") == "trip"]
    assert [e["reason"] for e in trips] == ["valve_chatter"], trips
    assert at_null(sd.truth()["valve_v"])


@pytest.mark.slow
def test_the_shipped_controller_holds_the_delayed_pneumatic_rig_after_the_same_flick(hil):
    """Issue 18's goal across the process boundary: the same simdaq truth (pneumatic, 5 ms) and
    the same flick, the daemon on config/hil.yaml as shipped (stick compensation, the chatter
    governor). It holds: no trip, the valve driven (not at its null, not slamming rail to rail)
    and the pendulum up for 8 simulated seconds after the flick. Lock step: a VM stall pauses
    both processes and changes nothing."""
    sd, d = hil.lockstep(simdaq_args=PNEUMATIC_5MS)
    t = sd.wait_sim(1.0)
    sd.ctl(cmd="flick", dw=0.5)
    sd.wait_sim(t + 8.0, timeout=60)
    st = d.status()
    assert st["state"] == "RUNNING", st["trip"]
    assert st["cycle"]["arms"] == 1
    rec = sd.record()
    flick = rec.events("flick")[-1]
    assert flick["t_sim_s"] - t < 0.1
    after = rec.sim_window(flick["t_sim_s"], t + 8.0)
    dac = [r["valve_v"] for r in after if r["dac"]]
    assert len(dac) > 1000, len(dac)  # 8 s at 200 Hz, every cycle drove the valve ...
    assert not all(at_null(v) for v in dac)
    # the flick's first cycles may reach a rail (the governor acts only once the command has
    # oscillated); from a second after it the command stays off the rails
    calm = [r["valve_v"] for r in after if r["dac"] and r["t_sim_s"] > flick["t_sim_s"] + 1.0]
    # the flick's swing is a few degrees (docs/robust-default.md: 3-4.5 deg at 15 ms); the angle
    # limit is 20 deg, the stroke limit 0.2 m
    peak = max(abs(r["angle_rad"]) for r in after)
    late = [r for r in after if r["t_sim_s"] > flick["t_sim_s"] + 4.0]
    print(f"shipped, pneumatic 5 ms: peak |angle| {peak:.3f} rad after the flick, "
          f"{max(abs(r['angle_rad']) for r in late):.4f} rad from 4 s on, slider "
          f"{max(abs(r['slider_m']) for r in after):.3f} m; valve {min(dac):.2f}-{max(dac):.2f} V, "
          f"{min(calm):.2f}-{max(calm):.2f} V from 1 s on")
    assert min(calm) > 0.5 and max(calm) < 9.5, (min(calm), max(calm))  # ... and does not slam it
    assert peak < 0.15, peak
    assert max(abs(r["angle_rad"]) for r in late) < 0.05
    assert max(abs(r["slider_m"]) for r in after) < 0.15
    trips = [e for e in d.events() if e.get("event") == "trip"]
    assert trips == [], trips


# ---------------------------------------------------------------------------- 4. DRDY stuck
@pytest.mark.slow
def test_drdy_stuck_is_a_typed_timeout_a_trip_and_no_hang(hil):
    sd, d = hil.lockstep()
    sd.wait_sim(1.0)
    sd.ctl(cmd="drdy_stuck", on=True)
    st = d.wait_state("FAULT", 10)
    assert st["trip"]["reason"] == "conversion_timeout", st["trip"]
    assert "DRDY" in st["trip"]["values"]["error"]
    rec = sd.record()
    after = rec.dac_after(rec.events("drdy_stuck on")[-1])  # by position: lock step has no wall clock
    n = next((i for i, r in enumerate(after, 1) if at_null(r["valve_v"])), None)
    assert n is not None, f"no null among the {len(after)} D/A writes after the fault"
    # the trip cycle writes the null (a confirmed safe()); the write of a cycle whose read came
    # just before the command is the one allowed before it
    assert n <= 2, n
    print(f"DRDY stuck: the null {n} D/A write(s) after the fault")
    valve_holds_null(sd, rec, after[n - 1])
    # no hang: the loop keeps cycling (each read a bounded timeout) and answers
    c0 = d.status()["loop"]["cycles"]
    settle(0.5)
    st = d.status()
    assert st["loop"]["cycles"] > c0 + 20 and st["state"] == "FAULT"
    assert st["backend"]["conversion_timeouts"] >= 1
    r = d.cli("stop")
    assert r.returncode == 0, r.stderr
    assert d.wait(15) == 0
    assert at_null(sd.truth()["valve_v"])


# ---------------------------------------------------------------------------- 5. link lost
WATCHDOG_S = 0.1  # simdaq --watchdog-ms in the link tests
POLL_S = 0.01  # simdaq's serve loop looks at the watchdog at least this often


def _watchdog_null(sd, t_after: float):
    """The record, simdaq's last watchdog row after ``t_after``, the last D/A write before it,
    and simdaq's own longest stall in between (the gap its record shows)."""
    rec = sd.record()
    wd = [r for r in rec.events("watchdog") if r["t"] > t_after]
    assert wd, "simdaq's watchdog did not null the valve"
    last_dac = [r for r in rec.rows[: wd[-1]["i"]] if r["dac"]][-1]
    return rec, wd[-1], last_dac, rec.max_gap(last_dac["t"], wd[-1]["t"])


def assert_watchdog_in_time(wd, last_dac, stall: float) -> float:
    """The bridge's watchdog nulled no sooner than its timeout after the last D/A write (the
    last frame came no sooner than that write), and no later than its timeout after the last
    frame, which came within a timeout of that write (else the watchdog had fired then), plus
    simdaq's poll period and its own stall. The quiet time, for the report."""
    quiet = wd["t"] - last_dac["t"]
    assert quiet >= WATCHDOG_S - 1e-3, quiet  # never early
    assert quiet <= 2 * WATCHDOG_S + POLL_S + stall + 0.01, (quiet, stall)
    return quiet


def stop_without_link(d) -> None:
    """`pendctl stop` with the link gone: the daemon exits 1, says it could not confirm the null
    (one event, no traceback), within a bounded time."""
    r = d.cli("stop")
    assert r.returncode == 0, r.stderr
    assert d.wait(15) == 1
    assert "Traceback" not in d.stderr()
    ev = [e for e in d.events() if e.get("event") == "null_not_confirmed"]
    assert ev and ev[0]["reason"] == "link_lost", ev


@REALTIME
@pytest.mark.slow
def test_link_silent_daemon_trips_after_its_count_and_the_bridge_watchdog_nulls(hil):
    sd, d = hil.running(watchdog_ms=WATCHDOG_S * 1e3)
    settle()
    ensure_running(sd, d)
    sd.ctl(cmd="silence", on=True)
    t1 = time.monotonic()
    st = d.wait_state("FAULT", 10)
    # every read from here on misses its reply: no cycle steps, so no stall can make this
    # anything but the run of timeouts
    assert st["trip"]["reason"] == "link_timeout", st["trip"]
    assert st["trip"]["values"]["bad_frames_in_a_row"] == MAX_BAD  # the configured count
    wait_for(lambda: at_null(sd.truth()["valve_v"]), 5, "the valve at null")
    rec, wd, last_dac, stall = _watchdog_null(sd, t1 - 1.0)
    quiet = assert_watchdog_in_time(wd, last_dac, stall)
    print(f"link silent: watchdog null {quiet * 1e3:.0f} ms after the last D/A write "
          f"({(wd['t'] - t1) * 1e3:.0f} ms after the silence began; timeout {WATCHDOG_S * 1e3:.0f} ms, "
          f"simdaq's longest stall meanwhile {stall * 1e3:.0f} ms); daemon tripped after {MAX_BAD} "
          "missed replies")
    assert all(at_null(r["valve_v"]) for r in rec.rows[wd["i"]:])
    sd.ctl(cmd="silence", on=False)  # the link back: the daemon holds FAULT, writes the null
    settle(0.3)
    assert d.status()["state"] == "FAULT"
    assert at_null(sd.truth()["valve_v"])


@REALTIME
@pytest.mark.slow
def test_cable_pulled_daemon_trips_and_the_bridge_watchdog_nulls(hil):
    relay = hil.relay()  # a null-modem cable between two ptys
    sd = hil.simdaq(link=relay.a, watchdog_ms=WATCHDOG_S * 1e3)
    d = hil.daemon(relay.b)
    d.wait_socket()
    d.wait_state("RUNNING")
    settle(1.0)
    ensure_running(sd, d)
    relay.pull()
    t_pull = time.monotonic()
    st = d.wait_state("FAULT", 10)
    assert st["trip"]["reason"] in ("link_lost", "link_timeout"), st["trip"]
    if st["trip"]["reason"] == "link_timeout":
        assert st["trip"]["values"]["bad_frames_in_a_row"] == MAX_BAD
    wait_for(lambda: at_null(sd.truth()["valve_v"]), 5, "the valve at null")
    _, wd, last_dac, stall = _watchdog_null(sd, t_pull - 1.0)
    quiet = assert_watchdog_in_time(wd, last_dac, stall)
    print(f"cable pulled: daemon trip {st['trip']['reason']}; watchdog null {quiet * 1e3:.0f} ms after "
          f"the last D/A write (simdaq's longest stall meanwhile {stall * 1e3:.0f} ms)")
    # no hang: the loop still runs (each cycle fails fast) and the daemon stops cleanly
    c0 = d.status()["loop"]["cycles"]
    settle(0.3)
    assert d.status()["loop"]["cycles"] > c0
    stop_without_link(d)


@REALTIME
@pytest.mark.slow
def test_a_reply_into_a_pulled_cable_is_lost_and_simdaq_runs_on(hil):
    """CI once saw simdaq die of EIO in the cable test: the cable was pulled between a request
    and its reply. Here the reply waits 3 s (--latency-ms) and the cable is pulled 1 s in:
    the card loses the reply and runs on, as a card does. simdaq, single-threaded, cannot be
    asked while it waits; a try whose frame had not reached it by the pull is made again."""
    from drivers.pcl812.protocol import READ, REQUEST, encode_frame, encode_ops

    for _ in range(3):
        relay = hil.relay()
        sd = hil.simdaq("--latency-ms", "3000", link=relay.a)
        fd = os.open(relay.b, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, encode_frame(REQUEST, 1, encode_ops([(READ, 0x220, 0, 0)])))
            time.sleep(1.0)
            relay.pull()
        finally:
            os.close(fd)
        st = wait_for(lambda sd=sd: sd.ctl(cmd="stats"), 10, "simdaq answering after the pull")
        if st["requests"] == 1:
            break
    assert st["requests"] == 1, "the request never reached simdaq before the pull, 3 times"
    assert sd.proc.poll() is None and st["replies_lost"] == 1, st
    assert sd.ctl(cmd="truth")["valve_v"] == pytest.approx(5.0, abs=0.01)  # still answering


@REALTIME
@pytest.mark.slow
def test_simdaq_killed_daemon_trips_and_stops_cleanly(hil):
    sd, d = hil.running()
    settle()
    ensure_running(sd, d)
    sd.proc.kill()  # the bridge dies: its pty closes under the daemon
    sd.proc.wait(10)
    st = d.wait_state("FAULT", 10)
    assert st["trip"]["reason"] in ("link_lost", "link_timeout"), st["trip"]
    if st["trip"]["reason"] == "link_timeout":
        assert st["trip"]["values"]["bad_frames_in_a_row"] == MAX_BAD
    print(f"simdaq killed: daemon trip {st['trip']['reason']}: {st['trip']['values'].get('error')}")
    stop_without_link(d)


# ---------------------------------------------------------------------------- 6. SIGKILL
@REALTIME
@pytest.mark.slow
def test_daemon_sigkill_dac_holds_then_pendctl_safe_nulls(hil):
    sd, d = hil.running(watchdog_ms=60000)  # a card without a watchdog, as the PCL-812PG is
    settle()
    for _ in range(3):  # the valve working hard when the daemon dies
        ensure_running(sd, d)
        sd.ctl(cmd="flick", dw=0.6)
        try:
            wait_for(lambda: abs(sd.truth()["valve_v"] - NULL_V) > 0.5, 2,
                     "a valve command away from the null", every=0.002)
        except AssertionError:
            if d.status()["state"] == "FAULT":
                continue  # a stall tripped it first (ensure_running checks which, and recovers)
            raise
        os.kill(d.pid, signal.SIGKILL)
        break
    assert d.wait(10) == -signal.SIGKILL
    t_kill = time.monotonic()
    held = sd.truth()["valve_v"]
    assert abs(held - NULL_V) > 0.1, held
    settle(1.0)
    rec = sd.record()
    assert sd.truth()["valve_v"] == held  # the D/A holds the last command, as the card does
    assert rec.dac_rows(t_kill) == [] and rec.doc["watchdog_nulls"] == 0
    args = ["safe", "--config", str(HIL), "--set", f"backend.pcl812.device={sd.path}"]
    r = pendctl(*args)
    assert r.returncode == 0, r.stderr
    assert "valve at null" in r.stdout
    assert at_null(sd.truth()["valve_v"])
    print(f"SIGKILL: the D/A held {held:.3f} V for 1 s until pendctl safe nulled it")


# ---------------------------------------------------------------------------- 7. stalls
SHORT_STALL_S = 0.02  # far under the latency limit and the watchdog


@REALTIME
@pytest.mark.slow
def test_stall_longer_than_the_limit_trips_a_shorter_one_does_not(hil):
    sd, d = hil.running(watchdog_ms=250)
    settle()
    ensure_running(sd, d)
    # short stalls. This VM adds its own at random: what the daemon did with the stalls it got
    # must fit them. A trip here must be a latency trip whose lateness exceeds the limit (so the
    # VM added far more than our 20 ms); a watchdog null must come 250 ms after a D/A write.
    t_short = time.monotonic()
    for _ in range(3):
        os.kill(d.pid, signal.SIGSTOP)
        time.sleep(SHORT_STALL_S)
        os.kill(d.pid, signal.SIGCONT)
        settle(0.4)
    st = d.status()
    rec = sd.record()
    for wd in [r for r in rec.events("watchdog") if r["t"] > t_short]:
        last_dac = [r for r in rec.rows[: wd["i"]] if r["dac"]][-1]
        assert wd["t"] - last_dac["t"] >= 0.25 - 1e-3, "a watchdog null without 250 ms of quiet"
    stalls = ensure_running(sd, d)  # asserts any trip was a stall's, recovers from it
    if not stalls:
        assert st["state"] == "RUNNING" and st["cycle"]["trips"] == 0, st["trip"]
    # a long stall: 400 ms; simdaq's watchdog (now 100 ms) nulls the valve while the daemon is
    # stopped, and the first cycle after SIGCONT trips on its lateness
    sd.ctl(cmd="watchdog", ms=100)
    t_stop = time.monotonic()
    os.kill(d.pid, signal.SIGSTOP)
    try:
        time.sleep(0.4)
    finally:
        os.kill(d.pid, signal.SIGCONT)
    st = d.wait_state("FAULT", 10)
    assert st["trip"]["reason"] == "latency", st["trip"]
    late = st["trip"]["values"]["late_ms"]
    assert late > MAX_LATENCY_S * 1e3
    rec = sd.record()
    wd = [r for r in rec.events("watchdog") if r["t"] > t_stop]
    assert wd, "the bridge's watchdog did not null the valve during the stall"
    last_dac = [r for r in rec.rows[: wd[0]["i"]] if r["dac"]][-1]
    stall = rec.max_gap(last_dac["t"], wd[0]["t"])
    assert 0.1 - 1e-3 <= wd[0]["t"] - last_dac["t"] <= 2 * 0.1 + POLL_S + stall + 0.01
    # after SIGCONT at most one stale command (a cycle stopped between its read and its write
    # completes that write) before the trip's null
    after = rec.dac_after(wd[0])
    n = next((i for i, r in enumerate(after, 1) if at_null(r["valve_v"])), None)
    assert n is not None, f"no null among the {len(after)} D/A writes after the fault"
    assert n <= 2, [r["valve_v"] for r in after[:n]]
    valve_holds_null(sd, rec, after[n - 1])
    met = f" (VM stalls met: {stalls})" if stalls else ""
    print(f"stall: 3 x {SHORT_STALL_S * 1e3:.0f} ms no trip{met}; "
          f"400 ms -> latency trip (late {late:.0f} ms), watchdog null {(wd[0]['t'] - t_stop) * 1e3:.0f} ms "
          f"into the stall, the null {n} D/A write(s) after it")


# ---------------------------------------------------------------------------- 8. corrupt replies
@pytest.mark.slow
def test_corrupt_replies_counted_tolerated_then_a_trip(hil):
    sd, d = hil.lockstep()
    sd.wait_sim(1.0)
    st0 = d.status()
    sd.ctl(cmd="corrupt", count=MAX_BAD - 1)  # one short of a trip
    t_c = time.monotonic()
    settle(1.0)
    st = d.status()
    assert st["state"] == "RUNNING" and st["cycle"]["trips"] == 0, st["trip"]
    crc = st["backend"]["corrupt"] - st0["backend"]["corrupt"]
    bad = st["runner"]["bad_frames_total"] - st0["runner"]["bad_frames_total"]
    assert crc == MAX_BAD - 1, crc  # each caught by its CRC ...
    assert bad == MAX_BAD - 1, bad  # ... and counted a bad cycle each (lock step: no stray timeout)
    assert sd.stats()["corrupted_replies"] == MAX_BAD - 1
    rec = sd.record()
    driven = [r for r in rec.dac_rows(t_c) if not at_null(r["valve_v"])]
    assert len(driven) > 100  # the controller drove on through them
    # a run of MAX_BAD: the trip
    sd.ctl(cmd="corrupt", count=1000)
    st = d.wait_state("FAULT", 10)
    assert st["trip"]["reason"] == "frame_corrupt", st["trip"]
    assert st["trip"]["values"]["bad_frames_in_a_row"] == MAX_BAD
    sd.ctl(cmd="corrupt", count=0)
    settle(0.3)
    # the trip's safe() reached the D/A (only its reply was corrupted); FAULT writes the null
    assert at_null(sd.truth()["valve_v"])
    assert d.status()["state"] == "FAULT"
    print(f"corrupt: {MAX_BAD - 1} tolerated (counted {bad}), {MAX_BAD} in a row tripped; "
          f"valve {sd.truth()['valve_v']:.4f} V (null {NULL_V:.4f}, LSB {LSB * 1e3:.2f} mV)")
