"""The daemon in a subprocess on the simulated rig, driven through its socket and the CLI.

Every wait is bounded and generous: this VM stalls for several milliseconds at
a time, so nothing here asserts a tight timing.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import sys
import threading
import time

import numpy as np
import pytest

from pendctl.daemon.client import Client
from pendctl.telemetry import COLUMNS, STATE_CODES, read_csv
from tests.daemon_helpers import (
    CONFIG,
    LSB,
    NULL_V,
    RELAXED,
    DaemonProc,
    NotifyListener,
    assert_stopped_at_null,
    pendctl,
)

# ============================================================================ tests
# Lock step, for the tests of behaviour: the rig advances one period per read and the loop runs
# unpaced (daemon.free_run: t = k * period, lateness 0), real time off (an unpaced loop at
# SCHED_FIFO would starve the machine). A VM stall (50-200 ms here) pauses the daemon and changes
# nothing: what these tests see is the simulated-time run. The telemetry ring holds 65 s of
# simulated time (flight_recorder_s + 5 s), about a second of wall time at this speed, so a
# record stream never falls behind it.
LOCKSTEP = ("backend.sim.mode=lockstep", "daemon.free_run=true", "daemon.realtime.enabled=false",
            "daemon.flight_recorder_s=60")


def _stream(sock: str, seconds: float, rows: list, end: dict) -> None:
    """A `record` stream, every row into ``rows``, its closing part into ``end``."""
    with Client(sock, 10.0) as c:
        for part in c.stream("record", timeout=30.0, duration=seconds):
            rows.extend(part.get("rows", []))
            if part.get("end"):
                end.update(part)


def _wait_rows(rows: list, t_sim: float, what: str) -> float:
    """Until the stream has reached simulated time ``t_sim``; where it is."""
    end = time.monotonic() + 60
    while not (rows and rows[-1][0] >= t_sim):
        assert time.monotonic() < end, f"the record stream did not reach {what} (t {t_sim:g} s)"
        time.sleep(0.002)
    return rows[-1][0]


@pytest.mark.slow
def test_arms_holds_10s_with_flicks_then_pendctl_stop(tmp_path):
    """In lock step: a flick through the CLI, then 10 s of simulated time with four more 2 s
    apart through the socket, every cycle of those streamed by `record`; no stall can trip it
    or move the pendulum."""
    angle, state = COLUMNS.index("angle_rad"), COLUMNS.index("state")
    with DaemonProc(tmp_path, *LOCKSTEP) as d:
        d.wait_socket()
        st = d.wait_state("RUNNING", 20)  # upright at rest: held in the window, it arms
        assert st["cycle"]["arms"] == 1
        r = d.cli("flick", "0.3")  # through the CLI once (seconds of simulated time go by) ...
        assert r.returncode == 0, r.stderr
        assert "added +0.3 rad/s" in r.stdout
        rows: list = []
        end: dict = {}
        th = threading.Thread(target=_stream, args=(d.sock, 120.0, rows, end), daemon=True)
        th.start()
        sent = [_wait_rows(rows, 0.0, "its first row")]
        for i, dw in enumerate((-0.4, 0.5, -0.3, 0.4)):  # ... then through the socket, 2 s apart
            if i:
                sent.append(_wait_rows(rows, sent[-1] + 2.0, "the next flick"))
            rep = d.ask("flick", dw=dw)
            assert rep["ok"], rep
        t0 = sent[0]
        _wait_rows(rows, max(sent[-1] + 2.0, t0 + 10.0), "10 s after the first flick")
        st = d.status()
        assert st["state"] == "RUNNING" and st["trip"] is None  # ... and it held
        th.join(60)
        assert end and end["dropped"] == 0, end
        data = np.array(rows)
        t = data[:, 0]
        assert bool((np.diff(t) > 0).all()) and t[-1] - t[0] >= 10.0
        assert (data[:, state] == STATE_CODES["RUNNING"]).all()  # every cycle of it
        for lo, hi in itertools.pairwise([*sent, t[-1]]):  # each flick lands after it was sent
            peak = np.abs(data[(t >= lo) & (t < hi), angle]).max()
            assert math.degrees(peak) > 0.2, (lo, math.degrees(peak))  # the flicks did move it
        assert math.degrees(np.abs(data[:, angle]).max()) < 5.0
        loop = st["loop"]
        assert loop["cycles"] > 2000  # 10 s of 200 Hz
        for key in ("wake_ms", "compute_us"):
            assert set(loop[key]) == {"min", "p50", "p99", "max"}
            assert 0 <= loop[key]["min"] <= loop[key]["p50"] <= loop[key]["p99"] <= loop[key]["max"]
        assert loop["wake_ms"]["max"] == 0.0 and loop["overruns"] == 0  # free run: never late
        assert "overruns" in loop and "missed_periods" in loop
        assert st["config"] == str(CONFIG) and st["backend"]["simulated"] is True
        assert st["realtime"] and all("applied" in s for s in st["realtime"])  # logged either way
        human = d.cli("status")
        assert human.returncode == 0 and "state RUNNING" in human.stdout and "wake latency" in human.stdout
        stop = d.cli("stop")
        assert stop.returncode == 0, stop.stderr
        assert "stopped" in stop.stdout
        assert d.wait(30) == 0
    assert_stopped_at_null(d, "pendctl stop")
    events = [e["event"] for e in d.events()]
    assert events.count("flick") == 5
    assert "loop_stats" in events  # at most one a status interval, never per cycle
    assert events.count("loop_stats") <= d.event("stopped")["cycles"] / 200 + 2


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.slow
def test_signal_is_a_controlled_stop(tmp_path, sig):
    with DaemonProc(tmp_path, *RELAXED) as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        d.p.send_signal(sig)
        assert d.wait(30) == 0
    assert_stopped_at_null(d, sig.name)


@pytest.mark.slow
def test_socket_is_owner_only_and_a_second_daemon_is_refused(tmp_path):
    with DaemonProc(tmp_path, *RELAXED) as d:
        d.wait_socket()
        assert os.stat(d.sock).st_mode & 0o777 == 0o600
        r = pendctl("start", "--config", str(CONFIG), "--set", f"daemon.socket={d.sock}",
                    "--set", f"daemon.flight_recorder_dir={tmp_path}")
        assert r.returncode == 2
        err = r.stderr.strip().splitlines()
        assert "already running" in err[-1] and "Traceback" not in r.stderr
        assert d.status()["state"] in ("IDLE", "RUNNING")  # the first one is untouched
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0


@pytest.mark.slow
@pytest.mark.serial
def test_trip_latches_records_and_reset_rearms_only_inside_the_window(tmp_path):
    with DaemonProc(tmp_path, "limits.stroke=0.06", *RELAXED) as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        time.sleep(1.5)  # some history for the recorder
        assert d.ask("flick", dw=2.0)["ok"]  # the slider must run past 60 mm to catch it
        st = d.wait_state("FAULT", 10)
        trip = st["trip"]
        assert trip["reason"] in ("stroke", "angle"), trip
        assert trip["values"]["state_before"] == "RUNNING"
        assert abs(st["cycle"]["valve_v"] - NULL_V) <= LSB / 2  # the null's D/A code, and held
        # the flight recorder wrote the last seconds before the trip
        end = time.monotonic() + 10
        while not list(d.frdir.glob("trip-*.csv")) and time.monotonic() < end:
            time.sleep(0.05)
        files = list(d.frdir.glob("trip-*.csv"))
        assert len(files) == 1, d.stderr()[-2000:]
        data = read_csv(files[0])
        assert list(data) == list(COLUMNS)
        assert len(data["t_s"]) >= 200  # seconds of history at 200 Hz
        assert STATE_CODES["RUNNING"] in data["state"] and data["state"][-1] == STATE_CODES["FAULT"]
        assert d.event("trip")["reason"] == trip["reason"]
        # it stays latched: no re-arm by itself
        time.sleep(1.0)
        assert d.status()["state"] == "FAULT"
        # reset while the pendulum lies fallen: refused with one line saying what to fix (it
        # could not hold: the angle reads past its rail), the fault stays latched, no new trip
        r = d.cli("reset")
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "refused" in r.stderr and "angle" in r.stderr and "stand the pendulum up" in r.stderr
        st = d.status()
        assert st["state"] == "FAULT" and st["cycle"]["trips"] == 1
        assert st["cycle"]["reset_refusal"]  # status says so too
        # a person stands it back upright (sim-only test aid), then resets: re-armed through
        # the capture window (the reset over the socket, at once: stood up at rest with the
        # valve at its null it leaves the capture window in about 1.4 s, less than `pendctl
        # reset` takes under load)
        assert d.ask("sim_upright")["ok"]
        rep = d.ask("reset")
        assert rep["ok"] and rep["reset"], rep
        st = d.wait_state("RUNNING", 15)
        assert st["cycle"]["arms"] == 2
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0
    assert_stopped_at_null(d, "SIGTERM")


@pytest.mark.serial
@pytest.mark.slow
def test_exit_on_fault_exits_nonzero_at_null(tmp_path):
    with DaemonProc(tmp_path, "limits.stroke=0.06", "daemon.exit_on_fault=true", *RELAXED) as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        assert d.ask("flick", dw=2.0)["ok"]
        assert d.wait(30) == 1
    ev = d.event("stopped")
    assert ev["exit_code"] == 1 and "exit_on_fault" in ev["reason"]
    assert ev["valve_v"] == NULL_V and ev["sim_valve_v"] == NULL_V
    assert len(list(d.frdir.glob("trip-*.csv"))) == 1


@pytest.mark.slow
def test_record_streams_the_simulate_csv_format_and_plot_reads_it(tmp_path):
    with DaemonProc(tmp_path, *LOCKSTEP) as d:  # in real time a stall could rail the valve
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        out = tmp_path / "run.csv"
        r = d.cli("record", "--duration", "1.5", "--out", str(out))
        assert r.returncode == 0, r.stderr
        assert "recorded 300 samples" in r.stdout
        data = read_csv(out)
        assert list(data) == list(COLUMNS)  # the header simulate --out writes
        t = data["t_s"]
        assert len(t) == 300 and bool((np.diff(t) > 0).all())
        assert (data["state"] == STATE_CODES["RUNNING"]).all()
        assert abs(data["valve_v"] - NULL_V).max() < 5.0
        png = tmp_path / "fig.png"
        p = pendctl("plot", str(out), "-o", str(png))
        assert p.returncode == 0, p.stderr
        assert png.stat().st_size > 1000
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0


# ---------------------------------------------------------------------------- sd_notify
@pytest.mark.parametrize("abstract", [False, True], ids=["path", "abstract"])
@pytest.mark.slow
@pytest.mark.serial
def test_sd_notify_ready_watchdog_pace_stall_and_stopping(tmp_path, abstract):
    addr = f"@pendctl-test-{os.getpid()}-{time.monotonic_ns()}" if abstract else str(tmp_path / "notify")
    lis = NotifyListener(addr)
    env = {**os.environ, "NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "400000"}  # ping every 0.2 s
    env.pop("WATCHDOG_PID", None)
    with DaemonProc(tmp_path, *RELAXED, env=env) as d:
        end = time.monotonic() + 30
        while not lis.times("READY=1") and time.monotonic() < end:
            lis.pump(0.1)
        assert lis.times("READY=1"), lis.messages
        assert lis.first("MAINPID=") == f"MAINPID={d.p.pid}"
        lis.pump(3.0)
        t_ready = lis.times("READY=1")[0]
        pings = [t for t in lis.times("WATCHDOG=1") if t > t_ready + 0.5]
        # 2.5 s at one ping per 0.2 s is about 12; generous bounds for a VM that stalls
        assert 5 <= len(pings) <= 20, pings
        # the loop stalls (SIGSTOP): no WATCHDOG until it runs again
        os.kill(d.p.pid, signal.SIGSTOP)
        try:
            t_stop = time.monotonic()
            lis.pump(1.5)
        finally:
            os.kill(d.p.pid, signal.SIGCONT)
        during = [t for t in lis.times("WATCHDOG=1") if t_stop + 0.1 < t < t_stop + 1.5]
        assert during == [], "WATCHDOG=1 sent while the loop was stopped"
        lis.pump(1.5)
        assert [t for t in lis.times("WATCHDOG=1") if t > t_stop + 1.5], "no WATCHDOG after SIGCONT"
        assert lis.first("STATUS=") is not None
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0
        lis.pump(0.3)
    assert lis.times("STOPPING=1"), lis.messages[-5:]
    assert d.event("stopped")["valve_v"] == NULL_V
    lis.sock.close()


# ---------------------------------------------------------------------------- flick on hardware
HARDWARE_STANDIN = r"""
import sys
import threading
from drivers.sim.backend import SimBackend
from pendctl.config import load_config
from pendctl.daemon.supervisor import Daemon


class NotSimulated(SimBackend):
    # the simulated rig behind a backend that says it is real hardware: the daemon
    # must treat it as it treats the card
    name = "pcl812-standin"
    simulated = False


lc = load_config(sys.argv[1], [a for a in sys.argv[2:] if a != "--set"])
sys.exit(Daemon(lc, backend=NotSimulated(lc.config)).run())
"""


@pytest.mark.slow
def test_flick_on_a_non_simulated_backend_is_refused_with_one_line(tmp_path):
    argv = [sys.executable, "-c", HARDWARE_STANDIN, str(CONFIG)]  # DaemonProc adds the --set pairs
    with DaemonProc(tmp_path, argv=argv) as d:
        d.wait_socket()
        r = d.cli("flick", "0.5")
        assert r.returncode == 2
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "simulated rig" in lines[0] and "pcl812-standin" in lines[0], r.stderr
        assert d.ask("sim_upright")["ok"] is False
        assert d.status()["backend"]["simulated"] is False
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0


@pytest.mark.slow
def test_realtime_required_but_refused_is_one_line_exit_2_at_null(tmp_path):
    cpu = (os.cpu_count() or 1) + 7  # a CPU that does not exist: affinity is refused
    with DaemonProc(tmp_path, f"daemon.realtime.cpu={cpu}", "daemon.realtime.required=true") as d:
        assert d.wait(60) == 2
        err = d.stderr().strip().splitlines()
    assert err[-1].startswith("pendctl: real-time required") and "affinity" in err[-1], err[-3:]
    assert "Traceback" not in d.stderr()
    refused = [e for e in d.events() if e.get("event") == "realtime" and e.get("applied") is False]
    assert refused and refused[0]["step"] == "affinity"
    assert not os.path.exists(d.sock)


def test_math_is_finite_in_status(tmp_path):
    """Status JSON is strict JSON (no NaN), even before the first cycle has run."""
    with DaemonProc(tmp_path, *RELAXED) as d:
        d.wait_socket()
        with Client(d.sock) as c:
            c.send("status")
            assert c.sock is not None
            raw = b""
            while not raw.endswith(b"\n"):
                raw += c.sock.recv(65536)
        json.loads(raw, parse_constant=lambda s: pytest.fail(f"non-JSON constant {s}"))
        assert math.isfinite(json.loads(raw)["uptime_s"])
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0
