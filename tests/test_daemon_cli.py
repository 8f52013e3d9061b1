"""Every CLI mistake a user can make around the daemon: one line on stderr, exit status 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.daemon_helpers import one_line_exit_2

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "pendulum.yaml"


def pendctl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pendctl", *args], capture_output=True, text=True,
                          timeout=60, cwd=ROOT)


@pytest.mark.parametrize("cmd", [["status"], ["status", "--json"], ["status", "--watch"], ["stop"],
                                 ["reset"], ["flick", "0.5"],
                                 ["record", "--duration", "1", "--out", "OUT"]])
def test_no_daemon_running(tmp_path, cmd):
    sock = str(tmp_path / "nobody.sock")
    cmd = [str(tmp_path / "r.csv") if c == "OUT" else c for c in cmd]
    one_line_exit_2(pendctl(*cmd, "--socket", sock), "no daemon running on", sock)


def test_no_daemon_found_through_the_config(tmp_path):
    sock = tmp_path / "via-config.sock"
    line = one_line_exit_2(pendctl("status", "--config", str(CONFIG), "--set", f"daemon.socket={sock}"))
    assert str(sock) in line


def test_a_stale_socket_file_is_named(tmp_path):
    import socket

    path = str(tmp_path / "stale.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(path)
    s.close()  # the file stays, nobody listens: a daemon killed with -9
    one_line_exit_2(pendctl("status", "--socket", path), "no daemon running", "stale")


@pytest.mark.parametrize("args", [
    ["start"],  # --config is required
    ["start", "--config", str(CONFIG), "--bogus"],
    ["flick", "fast", "--socket", "/tmp/x.sock"],
    ["status", "--watch", "often"],
    ["record", "--out", "x.csv"],  # --duration is required
    ["bench", "--config", str(CONFIG), "--duration", "soon"],
])
def test_bad_flags(args):
    one_line_exit_2(pendctl(*args), "error:")


@pytest.mark.parametrize("cmd", [["start"], ["status"], ["stop"], ["bench", "--duration", "1"]])
@pytest.mark.slow
def test_bad_config(tmp_path, cmd):
    missing = tmp_path / "missing.yaml"
    one_line_exit_2(pendctl(*cmd, "--config", str(missing)), "config error", str(missing))
    one_line_exit_2(pendctl(*cmd, "--config", str(CONFIG), "--set", "controller.rate_hz=-5"),
                    "config error", "controller.rate_hz")


def test_bad_config_value_in_daemon_section(tmp_path):
    one_line_exit_2(pendctl("start", "--config", str(CONFIG), "--set", "daemon.realtime.priority=200"),
                    "daemon.realtime.priority")


@pytest.mark.parametrize("args,needle", [
    (["record", "--duration", "-1", "--out", "x.csv"], "--duration"),
    (["record", "--duration", "nan", "--out", "x.csv"], "--duration"),
    (["status", "--watch", "0"], "--watch"),
    (["stop", "--timeout", "0"], "--timeout"),
    (["flick", "inf"], "flick"),
])
def test_bad_values(tmp_path, args, needle):
    one_line_exit_2(pendctl(*args, "--socket", str(tmp_path / "s.sock")), needle)


def test_record_into_a_missing_folder(tmp_path):
    one_line_exit_2(pendctl("record", "--duration", "1", "--out", str(tmp_path / "no" / "r.csv"),
                            "--socket", str(tmp_path / "s.sock")), "--out", "no such folder")


def test_socket_group_that_does_not_exist(tmp_path):
    r = pendctl("start", "--config", str(CONFIG), "--set", f"daemon.socket={tmp_path / 's.sock'}",
                "--set", "daemon.socket_group=no-such-group-pendctl")
    assert r.returncode == 2
    last = r.stderr.strip().splitlines()[-1]
    assert "daemon.socket_group" in last and "no-such-group-pendctl" in last
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("backend", [["backend.sim.mode=realtime"],
                                     ["backend.kind=pcl812", "backend.pcl812.transport=serial",
                                      "backend.pcl812.device=/dev/null"]])
def test_free_run_is_refused_unless_the_rig_is_simulated_in_lock_step(tmp_path, backend):
    args = ["start", "--config", str(CONFIG), "--set", f"daemon.socket={tmp_path / 's.sock'}",
            "--set", "daemon.free_run=true"]
    for o in backend:
        args += ["--set", o]
    r = pendctl(*args)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert "daemon.free_run" in last and "lockstep" in last
