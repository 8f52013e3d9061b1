"""`pendctl simdaq` as a separate process on a pty; the pcl812 backend through it; `pendctl safe`.

Every wait on a child process has a timeout. Timings are never asserted
tightly: this VM stalls for milliseconds at random.
"""

from __future__ import annotations

import csv
import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivers.base import ConversionTimeout, LinkTimeout, LinkTooSlow
from drivers.factory import make_backend
from pendctl.cli.main import main
from pendctl.config import load_config
from pendctl.control.sensors import SensorMap
from tests.conftest import CONFIG, ROOT, json_line_request

BRIDGE = ROOT / "config" / "bridge.yaml"
WAIT = 20.0  # generous bound for a child to start or stop


class SimDaqProc:
    def __init__(self, tmp: Path, *args: str):
        self.sock = tmp / "simdaq.sock"
        self.rec = tmp / "record.csv"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "pendctl", "simdaq", "--config", str(BRIDGE),
             "--control", str(self.sock), "--record-out", str(self.rec), *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        if not select.select([self.proc.stdout], [], [], WAIT)[0]:
            self.kill()
            pytest.fail("simdaq printed no path")
        self.path = self.proc.stdout.readline().strip()
        assert self.path.startswith("/dev/"), self.path

    def ctl(self, **msg):
        return json_line_request(self.sock, msg, 5.0)

    def overrides(self, *extra: str) -> list[str]:
        return [f"backend.pcl812.device={self.path}", "backend.pcl812.link_timeout_s=0.2", *extra]

    def backend(self, *extra: str):
        return make_backend(load_config(BRIDGE, self.overrides(*extra)).config)

    def terminate(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(WAIT)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail("simdaq did not exit on SIGTERM")

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(WAIT)


@pytest.fixture
def simdaq(tmp_path):
    made = []

    def start(*args: str) -> SimDaqProc:
        s = SimDaqProc(tmp_path, *args)
        made.append(s)
        return s

    yield start
    for s in made:
        s.kill()
        s.proc.stdout.close()
        s.proc.stderr.close()


def run_cli(*args: str, timeout: float = WAIT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pendctl", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_one_cycle_through_simdaq_and_the_record(simdaq):
    sd = simdaq("--lockstep", "--watchdog-ms", "60000")
    be = make_backend(load_config(BRIDGE, sd.overrides()).config)
    be.open()
    v = be.read()
    smap = SensorMap(load_config(BRIDGE).config.sensors)
    assert smap.rail_fault(v) == -1
    smap.convert(v)
    assert abs(smap.q1) < 0.005 and abs(smap.q2) < 0.005 and abs(smap.dp) < 5e3
    be.write(7.0)
    be.read()  # one round trip, which also collects the posted write's ack
    s = be.stats()
    assert s["round_trips"] == 3 and s["acks"] == 1 and s["corrupt"] == 0
    rec = sd.ctl(cmd="record", last=10)
    assert rec["valve_now"] == pytest.approx(7.0, abs=0.003)
    assert rec["valve_max"] == pytest.approx(7.0, abs=0.003)
    assert rec["truth"]["t_s"] == pytest.approx(0.005)  # lock-step: one period per read batch
    be.close()
    assert sd.ctl(cmd="truth")["valve_v"] == pytest.approx(5.0, abs=0.003)
    assert sd.terminate() == 0
    rows = list(csv.DictReader(sd.rec.open()))
    assert rows and {"t_wall_s", "valve_v", "angle_rad", "slider_m"} <= set(rows[0])
    assert any(abs(float(r["valve_v"]) - 7.0) < 0.003 for r in rows)


def test_watchdog_nulls_the_dac_after_silence(simdaq):
    watchdog_s = 0.05
    sd = simdaq("--watchdog-ms", f"{watchdog_s * 1e3:g}")
    be = sd.backend()
    be.open()
    be.read()
    be.write(8.5)
    t_sent = time.monotonic()  # the last frame left after this: the watchdog counts from later
    be.read()
    t_answered = time.monotonic()  # ... and arrived before this
    # now say nothing, not even on the control socket (a request would wake its loop early):
    # the bridge must put the valve at null on its own
    time.sleep(watchdog_s + 0.5)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        rec = sd.ctl(cmd="record", last=2000)
        if rec["watchdog_nulls"]:
            break
        time.sleep(0.05)
    assert rec["watchdog_nulls"] == 1  # once: it stays at null until a frame comes
    # when, in CLOCK_MONOTONIC (simdaq's record is t0_monotonic-based): not early, and not
    # ten times late either; the slack covers this VM's 50-200 ms stalls
    t_null = sd.ctl(cmd="stats")["t0_monotonic"] + next(
        (row[0] for row in rec["samples"] if row[-1] == "watchdog"), math.nan)
    assert t_answered + 0.9 * watchdog_s <= t_null <= t_sent + watchdog_s + 0.3, (
        t_null - t_sent, t_null - t_answered)
    assert rec["valve_now"] == pytest.approx(5.0, abs=0.003)
    assert rec["valve_max"] == pytest.approx(8.5, abs=0.003)
    assert any(row[-1] == "watchdog" for row in rec["samples"])
    be.close()


@pytest.mark.slow
def test_dac_holds_after_a_kill_and_pendctl_safe_nulls_it(simdaq):
    sd = simdaq("--watchdog-ms", "60000")  # a bridge whose watchdog would not save us
    killer = (
        "import os, signal, sys\n"
        "from drivers.factory import make_backend\n"
        "from pendctl.config import load_config\n"
        f"b = make_backend(load_config({str(BRIDGE)!r}, {sd.overrides()!r}).config)\n"
        "b.open(); b.read(); b.write(9.0); b.read()\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    p = subprocess.run([sys.executable, "-c", killer], cwd=ROOT, timeout=WAIT, capture_output=True)
    assert p.returncode == -signal.SIGKILL, p.stderr
    assert sd.ctl(cmd="truth")["valve_v"] == pytest.approx(9.0, abs=0.003)  # the card holds it
    args = ["safe", "--config", str(BRIDGE)]
    for o in sd.overrides():
        args += ["--set", o]
    r = run_cli(*args)
    assert r.returncode == 0, r.stderr
    assert "valve at null" in r.stdout
    assert sd.ctl(cmd="truth")["valve_v"] == pytest.approx(5.0, abs=0.003)


@pytest.mark.slow
def test_safe_works_over_a_link_too_slow_for_the_loop(simdaq):
    sd = simdaq()
    slow = sd.overrides("backend.pcl812.baudrate=9600", "backend.pcl812.check_baud=true")
    be = make_backend(load_config(BRIDGE, slow).config)
    with pytest.raises(LinkTooSlow):
        be.open()  # the loop refuses a 9600 baud link ...
    args = ["safe", "--config", str(BRIDGE)]
    for o in slow:
        args += ["--set", o]
    r = run_cli(*args)
    assert r.returncode == 0, r.stderr  # ... but the null still goes through
    assert sd.ctl(cmd="truth")["valve_v"] == pytest.approx(5.0, abs=0.003)


@pytest.mark.slow
def test_safe_fails_loudly_when_the_link_is_silent(simdaq):
    sd = simdaq("--silence")
    args = ["safe", "--config", str(BRIDGE)]
    for o in sd.overrides("backend.pcl812.link_timeout_s=0.05"):
        args += ["--set", o]
    r = run_cli(*args)
    assert r.returncode == 1
    assert r.stderr.count("\n") == 1 and "NOT" in r.stderr and "link_timeout" in r.stderr


@pytest.mark.slow
def test_faults_at_run_time(simdaq):
    sd = simdaq("--lockstep", "--watchdog-ms", "60000")
    cfg = load_config(BRIDGE, sd.overrides("backend.pcl812.drdy_poll_max=20")).config
    be = make_backend(cfg)
    be.open()
    smap = SensorMap(cfg.sensors)
    assert smap.rail_fault(be.read()) == -1
    sd.ctl(cmd="break", channel="angle")
    v = be.read()
    assert smap.rail_fault(v) == 1 and v[1] > 4.99
    sd.ctl(cmd="unbreak")
    assert smap.rail_fault(be.read()) == -1
    sd.ctl(cmd="drdy_stuck", on=True)
    with pytest.raises(ConversionTimeout):
        be.read()
    sd.ctl(cmd="drdy_stuck", on=False)
    be.read()
    sd.ctl(cmd="silence", seconds=0.5)
    with pytest.raises(LinkTimeout):
        be.read()
    time.sleep(0.6)
    be.read()
    w0 = sd.ctl(cmd="truth")["truth"]["angle_rate_rads"]
    sd.ctl(cmd="flick", dw=0.5)
    assert sd.ctl(cmd="truth")["truth"]["angle_rate_rads"] == pytest.approx(w0 + 0.5)
    st = sd.ctl(cmd="stats")
    assert st["dropped"] >= 1 and st["mode"] == "lockstep"
    be.close()


@pytest.mark.slow
def test_calibrate_refuses_a_broken_wire(simdaq, tmp_path):
    sd = simdaq("--lockstep", "--break", "slider=-5")
    args = ["calibrate", "--config", str(BRIDGE), "--seconds", "0.1",
            "--set", f"sensors.calibration_file={tmp_path / 'zeros.yaml'}"]
    for o in sd.overrides():
        args += ["--set", o]
    r = run_cli(*args)
    assert r.returncode == 2
    assert "broken wire" in r.stderr and r.stderr.count("\n") == 1
    assert not (tmp_path / "zeros.yaml").exists()


@pytest.mark.slow
def test_simdaq_user_errors():
    r = run_cli("simdaq", "--config", str(BRIDGE), "--link", "/dev/no-such-tty")
    assert r.returncode == 2 and "no such serial device" in r.stderr
    r = run_cli("simdaq", "--config", str(BRIDGE), "--break", "elbow")
    assert r.returncode == 2 and "channel" in r.stderr


@pytest.mark.slow
def test_safe_on_the_sim_backend():
    r = run_cli("safe", "--config", str(CONFIG))
    assert r.returncode == 0 and "valve at null (5 V) via sim" in r.stdout


def test_missing_tty_is_one_line_exit_2(capsys):
    rc = main(["safe", "--config", str(BRIDGE), "--set", "backend.pcl812.device=/dev/pts/nope"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "/dev/pts/nope" in err


@pytest.mark.slow
def test_sigint_exits_cleanly(simdaq):
    sd = simdaq()
    sd.proc.send_signal(signal.SIGINT)
    assert sd.proc.wait(WAIT) == 0
    assert sd.rec.exists()
    assert not os.path.exists(sd.sock)  # the control socket is removed


@pytest.mark.slow
def test_corrupt_and_latency_flags(simdaq):
    from drivers.base import Backend, FrameCorrupt

    sd = simdaq("--lockstep", "--corrupt", "1", "--latency-ms", "150", "--watchdog-ms", "60000")
    be = sd.backend("backend.pcl812.link_timeout_s=1.0")
    assert isinstance(be, Backend)
    with pytest.raises(FrameCorrupt):
        be.open()  # the first reply (open's null) arrives corrupted
    be = sd.backend("backend.pcl812.link_timeout_s=0.05")
    with pytest.raises(LinkTimeout):
        be.open()  # 150 ms late against a 50 ms deadline
    sd.ctl(cmd="latency", ms=0)
    time.sleep(0.3)
    be = sd.backend("backend.pcl812.link_timeout_s=1.0")
    be.open()  # the late reply is flushed at open (or skipped as late); the link carries on
    be.read()
    st = sd.ctl(cmd="stats")
    assert st["corrupted_replies"] == 1
    be.close()
