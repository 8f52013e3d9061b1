"""Bring-up through the daemon: `pendctl start` (bring-up mode), `pendctl excite`, `pendctl identify`
on what it recorded; and on `pendctl simdaq` (HIL), where a wire break ends an experiment.

Real processes, real sockets and ptys. The identification runs use the simulated rig in lock
step with the daemon's loop free-running (simulated time); the abort and the wire break run in
real time, asserting outcomes (states, the null from simdaq's record), never tight timings.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import pytest

from pendctl.config import load_config
from pendctl.daemon.requests import check
from pendctl.ident.identify import identify
from tests.daemon_helpers import CONFIG, NULL_V, RELAXED, DaemonProc, one_line_exit_2, pendctl
from tests.hil import HIL, at_null, hil_run, wait_for

LSB = 10.0 / 4095
BRING_UP = ("ident.bring_up=true", "rig.rod=down", *RELAXED)
FREE = ("backend.sim.mode=lockstep", "daemon.free_run=true", "daemon.realtime.enabled=false")


def excite(d: DaemonProc, name: str, out, *extra: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return d.cli("excite", "--config", str(CONFIG), "--experiment", name, "--out", str(out), "--yes", *extra,
                 timeout=timeout)


@pytest.mark.slow
def test_excite_without_a_terminal_or_yes_is_one_line_and_starts_nothing(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pendctl", "excite", "--config", str(CONFIG), "--experiment",
                        "drive", "--out", str(tmp_path / "x.csv"), "--socket", str(tmp_path / "none.sock")],
                       stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60)
    line = one_line_exit_2(r, "--experiment drive needs the rig in this state", "--yes",
                           "the pendulum removed, or its rod turned down on the hub")
    assert "none.sock" not in line and not (tmp_path / "x.csv").exists()


def test_the_excite_request_checks_its_field():
    assert check({"cmd": "excite", "experiment": "swing"}) == ({"experiment": "swing"}, "")
    assert check({"cmd": "excite"})[1] == "excite: experiment: missing, expected one of drive, friction, " \
                                          "swing, steps"
    for bad in ("Drive", "", 1, None, ["drive"], "x" * 100):
        assert check({"cmd": "excite", "experiment": bad})[1].startswith("experiment: got "), bad


@pytest.mark.slow
@pytest.mark.serial
def test_daemon_end_to_end_excite_and_identify(tmp_path):
    """pendctl start (lock step, free run, bring-up), every experiment excited, identified. The
    simulated rod hangs swinging from 0.1 rad (no pivot friction keeps it swinging)."""
    with DaemonProc(tmp_path, *BRING_UP, *FREE, "rig.initial_angle=0.1") as d:
        d.wait_socket()
        d.wait_loop()
        st = d.status()
        assert st["state"] == "IDLE" and "bring-up daemon" in st["cycle"]["armable"]
        paths = []
        for name in ("steps", "friction", "drive", "swing"):
            out = tmp_path / f"{name}.csv"
            r = excite(d, name, out)
            assert r.returncode == 0, r.stderr
            assert f"{name} done:" in r.stdout and "IDLE at the null" in r.stdout, r.stdout
            paths.append(str(out))
            st = d.status()
            assert st["state"] == "IDLE" and st["cycle"]["valve_v"] == pytest.approx(NULL_V, abs=LSB)
            assert st["cycle"]["experiment"] is None and st["cycle"]["trips"] == 0
        r = pendctl("identify", *paths, "--config", str(CONFIG), "--json")
        assert r.returncode == 0, r.stderr
        doc = json.loads(r.stdout)
        plant = load_config(CONFIG).config.plant  # rig: inherits plant: here, so this is the truth
        for key, want, tol in (("plant.tau", plant.tau, 0.10), ("plant.K", plant.K, 0.10),
                               ("plant.b", plant.b, 0.15),
                               ("plant.friction.coulomb", plant.friction.coulomb, 0.20),
                               ("plant.L", plant.L, 0.02)):
            assert abs(doc["chosen"][key]["value"] / want - 1) <= tol, (key, doc["chosen"][key])
        assert doc["design"]["identified"]["stable"]
        ended = [e for e in d.events() if e.get("event") == "experiment_ended"]
        assert [e["outcome"] for e in ended] == ["done"] * 4
        assert all(e["valve_v"] == pytest.approx(NULL_V, abs=LSB) for e in ended)
        assert "Traceback" not in d.stderr()


@pytest.mark.serial
@pytest.mark.slow
def test_a_balancing_daemon_refuses_experiments_in_one_line(tmp_path):
    with DaemonProc(tmp_path, *RELAXED) as d:
        d.wait_socket()
        d.wait_loop()
        d.wait_state("RUNNING")
        r = excite(d, "drive", tmp_path / "x.csv")
        one_line_exit_2(r, "excite: refused", "ident.bring_up")
        assert d.status()["state"] == "RUNNING"


def _stream_header(sock_path: str, name: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(20)
    s.connect(sock_path)
    s.sendall(json.dumps({"cmd": "excite", "experiment": name}).encode() + b"\n")
    buf = b""
    while b"\n" not in buf:
        buf += s.recv(65536)
    head = json.loads(buf.split(b"\n", 1)[0])
    assert head.get("ok") and head["experiment"] == name, head
    return s


@pytest.mark.serial
@pytest.mark.slow
def test_a_client_gone_ends_the_experiment_at_the_null_and_one_at_a_time(tmp_path):
    """Real time: a second request is refused while one runs; closing the first (Ctrl-C on
    pendctl excite) ends it, IDLE at the null."""
    with DaemonProc(tmp_path, *BRING_UP) as d:
        d.wait_socket()
        d.wait_loop()
        s = _stream_header(d.sock, "drive")
        st = wait_for(lambda: (lambda x: x if x["cycle"]["experiment"] else None)(d.status()), 10,
                      "the experiment in the status")
        assert st["state"] == "RUNNING" and st["cycle"]["experiment"]["name"] == "drive"
        second = d.ask("excite", experiment="steps")
        assert second["ok"] is False and "the drive experiment is running" in second["error"], second
        s.close()
        st = wait_for(lambda: (lambda x: x if x["state"] == "IDLE" else None)(d.status()), 10,
                      "IDLE after the client went away")
        assert st["cycle"]["valve_v"] == pytest.approx(NULL_V, abs=LSB) and st["cycle"]["trips"] == 0
        ev = wait_for(lambda: [e for e in d.events() if e.get("event") == "experiment_ended"], 10,
                      "the experiment_ended event")
        assert ev[-1]["outcome"] == "aborted: its client went away"


# ---------------------------------------------------------------------------- HIL
@pytest.fixture
def hil(tmp_path, request):
    with hil_run(tmp_path, request.node, budget_s=150) as h:
        yield h


HIL_SIMDAQ = ("--set", "rig.rod=down")  # the simulated card's rig: the rod turned down


@pytest.mark.slow
def test_hil_steps_identify_as_on_the_card(hil, tmp_path):
    """The steps experiment over the serial bridge to simdaq (lock step), identified."""
    sd = hil.simdaq(*HIL_SIMDAQ, lockstep=True, watchdog_ms=5000)
    d = hil.daemon(sd.path, "ident.bring_up=true", "daemon.free_run=true", "daemon.realtime.enabled=false",
                   "backend.pcl812.link_timeout_s=2.0")
    d.wait_socket()
    out = tmp_path / "steps.csv"
    r = d.cli("excite", "--config", str(HIL), "--experiment", "steps", "--out", str(out), "--yes",
              timeout=120)
    assert r.returncode == 0, r.stderr
    result = identify([str(out)], load_config(HIL).config)
    plant = load_config(HIL).config.plant
    for key, want in (("plant.tau", plant.tau), ("plant.K", plant.K)):
        assert abs(result.chosen[key].value / want - 1) <= 0.10, (key, result.chosen[key].value, want)
    assert at_null(sd.truth()["valve_v"])


@pytest.mark.slow
@pytest.mark.serial
def test_hil_a_wire_break_during_an_experiment_ends_it_with_the_null(hil, tmp_path):
    sd = hil.simdaq(*HIL_SIMDAQ)
    d = hil.daemon(sd.path, "ident.bring_up=true", "ident.drive.duration_s=20")
    d.wait_socket()
    out = tmp_path / "drive.csv"
    proc = subprocess.Popen([sys.executable, "-m", "pendctl", "excite", "--config", str(HIL), "--socket",
                             d.sock, "--experiment", "drive", "--out", str(out), "--yes"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: d.status()["cycle"]["experiment"], 30, "the drive experiment running")
        time.sleep(2.0)  # into the excitation: the valve is driven
        sd.ctl(cmd="break", channel="pressure_a")  # the transducer's wire at the + rail
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, (proc.returncode, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "drive ended by a trip: sensor_rail" in lines[0], err
    assert "valve at null, FAULT latched" in lines[0]
    st = d.status()
    assert st["state"] == "FAULT" and st["trip"]["values"]["experiment"] == "drive"
    time.sleep(0.3)
    rec = sd.record()
    brk = rec.events("break pressure_a")[-1]
    driven = [r for r in rec.dac_rows() if r["t"] < brk["t"] and not at_null(r["valve_v"])]
    assert len(driven) > 100  # the experiment drove the valve before the break
    n = rec.cycles_to_null(brk)
    assert 1 <= n <= 2, n  # the read after the break sees the rail
    assert all(at_null(r["valve_v"]) for r in rec.dac_after(brk)[n - 1:])
    assert at_null(sd.truth()["valve_v"])
    assert out.exists() and out.stat().st_size > 1000  # what was recorded, written all the same
    print(f"HIL wire break during drive: the null {n} D/A write(s) after the break; "
          f"{len(driven)} driven writes before it")
