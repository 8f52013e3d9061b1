"""The daemon used as a hostile user would (issue 8): every way out writes the null, one
daemon per card, a socket that always answers stop, and the operator's view of a fault.

Real parts throughout: the daemon in a subprocess, real AF_UNIX sockets, real signals, a real
pty (simdaq) and a regular file standing in for /dev/port. A full disk is a real 8 kB tmpfs
(root only: skipped elsewhere) and a file-size limit is RLIMIT_FSIZE set in the child.
Every wait is bounded and generous: this VM stalls for 50-200 ms at a time.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pendctl.config import load_config
from pendctl.control.cycle import ControlCycle
from pendctl.control.safety import FAULT, IDLE, RUNNING
from pendctl.daemon.client import Client
from pendctl.daemon.lock import holder
from pendctl.daemon.requests import FIELDS
from pendctl.daemon.server import IDLE_S, MAX_CLIENTS, RESERVED, ControlServer
from pendctl.errors import UserError
from tests.daemon_helpers import (
    CONFIG,
    NULL_V,
    RELAXED,
    DaemonProc,
    NotifyListener,
    one_line_exit_2,
    pendctl,
    raw_exchange,
)

FALL = ("limits.stroke=0.06",)  # a 2 rad/s flick runs the slider past 60 mm: a stroke trip


def stopped_once_at_null(d: DaemonProc, reason: str) -> dict:
    """One ``stopped`` event, the valve (the daemon's command and the simulated valve) at the
    null, the socket and its lock file gone, no traceback."""
    stops = [e for e in d.events() if e.get("event") == "stopped"]
    assert len(stops) == 1, d.stderr()[-2000:]
    ev = stops[0]
    assert reason in ev["reason"], ev
    assert ev["valve_v"] == NULL_V and ev["sim_valve_v"] == NULL_V, ev
    assert not os.path.exists(d.sock) and not os.path.exists(d.sock + ".lock")
    assert "Traceback" not in d.stderr()
    return ev


def wait_for(pred, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = pred()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"not within {timeout} s: {what}")


def trip_by_flick(d: DaemonProc, history_s: float = 0.0) -> dict:
    d.wait_socket()
    d.wait_state("RUNNING", 20)
    time.sleep(history_s)  # telemetry for the flight recorder
    assert d.ask("flick", dw=2.0)["ok"]
    return d.wait_state("FAULT", 15)


# ============================================================================ 1. signals
CLEAN = ("SIGHUP", "SIGINT", "SIGTERM")
STOPS = (*CLEAN, "SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGALRM", "SIGABRT", "SIGVTALRM", "SIGXCPU",
         "SIGRTMIN")


@pytest.mark.parametrize("name", STOPS)
@pytest.mark.slow
def test_every_terminating_signal_is_a_controlled_stop_at_null(tmp_path, name):
    sig = getattr(signal, name)
    addr = str(tmp_path / "notify")
    lis = NotifyListener(addr)
    env = {**os.environ, "NOTIFY_SOCKET": addr}
    with DaemonProc(tmp_path, *RELAXED, env=env) as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)  # the valve is being driven
        os.kill(d.p.pid, sig)
        rc = d.wait(30)
    lis.pump(0.3)
    lis.sock.close()
    # systemd counts HUP/INT/TERM deaths as clean: exit 0; any other signal 128 + n
    assert rc == (0 if name in CLEAN else 128 + sig), d.stderr()[-1500:]
    ev = stopped_once_at_null(d, name)
    assert ev["signal"] == name and ev["exit_code"] == rc
    assert lis.times("STOPPING=1"), lis.messages[-5:]


@pytest.mark.slow
def test_sigpipe_does_not_stop_the_daemon_where_it_is_ignored(tmp_path):
    """CPython ignores SIGPIPE (a client gone is an EPIPE): it must not stop a balancing loop."""
    with DaemonProc(tmp_path, *RELAXED) as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        os.kill(d.p.pid, signal.SIGPIPE)
        time.sleep(1.0)
        assert d.p.poll() is None and d.status()["state"] == "RUNNING"
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0
    stopped_once_at_null(d, "SIGTERM")


DEFAULT_PIPE = r"""
import signal, sys
signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # started by a parent that wants SIGPIPE to kill
from pendctl.cli.main import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_sigpipe_is_a_controlled_stop_where_it_would_kill(tmp_path):
    argv = [sys.executable, "-c", DEFAULT_PIPE, "start", "--config", str(CONFIG)]
    with DaemonProc(tmp_path, *RELAXED, argv=argv) as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        # a client that goes away mid-reply must not be taken for this signal (MSG_NOSIGNAL)
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(d.sock)
            s.sendall(b'{"cmd": "record", "duration": 5}\n')
        time.sleep(0.5)
        assert d.p.poll() is None, d.stderr()[-1500:]
        os.kill(d.p.pid, signal.SIGPIPE)
        assert d.wait(30) == 0
    assert stopped_once_at_null(d, "SIGPIPE")["signal"] == "SIGPIPE"


# ============================================================================ 2. recorder
def _no_tmp_left(folder: Path) -> None:
    left = [p.name for p in folder.iterdir() if ".tmp" in p.name]  # pendctl.outfile's
    assert left == [], left
    for p in folder.glob("trip-*.csv"):  # whatever is there is whole
        assert p.stat().st_size > 0


@pytest.fixture
def full_disk(tmp_path):
    """An 8 kB tmpfs: a trip's recording (about 150 kB) fills it (root only)."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root here")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8k", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"mount refused: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.slow
def test_full_disk_still_gives_the_trip_event_exit_on_fault_and_no_tmp_file(tmp_path, full_disk):
    with DaemonProc(tmp_path, *FALL, *RELAXED, "daemon.exit_on_fault=true", frdir=full_disk) as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        assert d.ask("flick", dw=2.0)["ok"]
        assert d.wait(30) == 1
    names = [e["event"] for e in d.events()]
    assert "trip" in names and names.count("flight_recorder_failed") == 1, names
    assert names.index("trip") < names.index("flight_recorder_failed")
    failed = d.event("flight_recorder_failed")
    assert "space" in failed["error"].lower(), failed
    ev = d.event("stopped")
    assert ev["exit_code"] == 1 and "exit_on_fault" in ev["reason"]
    assert ev["valve_v"] == NULL_V and ev["sim_valve_v"] == NULL_V
    _no_tmp_left(full_disk)


def _fsize_limit() -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (16 * 1024, 16 * 1024))


@pytest.mark.slow
def test_file_size_limit_still_gives_the_trip_event_and_holds_fault(tmp_path):
    """RLIMIT_FSIZE in the child (the boundary any user can set): the write fails with EFBIG."""
    with DaemonProc(tmp_path, *FALL, *RELAXED, preexec_fn=_fsize_limit) as d:
        st = trip_by_flick(d, history_s=2.0)  # 2 s of rows: about 40 kB, over the 16 kB limit
        assert st["trip"]["reason"] in ("stroke", "angle")
        wait_for(lambda: any(e.get("event") == "flight_recorder_failed" for e in d.events()), 10,
                 "flight_recorder_failed")
        assert "too large" in d.event("flight_recorder_failed")["error"].lower()
        assert d.event("trip")["reason"] == st["trip"]["reason"]
        st = d.status()
        assert st["state"] == "FAULT" and st["cycle"]["valve_v"] == pytest.approx(NULL_V, abs=2e-3)
        _no_tmp_left(d.frdir)
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0
    stopped_once_at_null(d, "SIGTERM")


NUL_AFTER_START = r"""
import sys
from pathlib import Path
from pendctl.config import load_config
from pendctl.daemon.supervisor import Daemon


class NulRecorderPath(Daemon):
    def _build(self):
        super()._build()
        # the folder passed the start check; now a path the OS refuses with ValueError (a NUL),
        # the recorder failure that is not an OSError
        self.recorder.directory = Path(str(self.recorder.directory) + "\0bad")


lc = load_config(sys.argv[1], [a for a in sys.argv[2:] if a != "--set"])
sys.exit(NulRecorderPath(lc).run())
"""


@pytest.mark.slow
def test_a_recorder_failure_that_is_not_an_oserror_still_gives_trip_and_exit(tmp_path):
    argv = [sys.executable, "-c", NUL_AFTER_START, str(CONFIG)]
    with DaemonProc(tmp_path, *FALL, *RELAXED, "daemon.exit_on_fault=true", argv=argv) as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        assert d.ask("flick", dw=2.0)["ok"]
        assert d.wait(30) == 1
    assert d.event("trip")["reason"] in ("stroke", "angle")
    assert "null byte" in d.event("flight_recorder_failed")["error"]
    ev = d.event("stopped")
    assert ev["exit_code"] == 1 and ev["sim_valve_v"] == NULL_V
    assert "Traceback" not in d.stderr()


@pytest.mark.parametrize("kind", ["file", "under_a_file"])
@pytest.mark.slow
def test_a_bad_recorder_folder_is_refused_at_start(tmp_path, kind):
    f = tmp_path / "afile"
    f.write_text("x")
    folder = f if kind == "file" else f / "rec"
    sock = tmp_path / "s.sock"
    r = pendctl("start", "--config", str(CONFIG), "--set", f"daemon.socket={sock}",
                "--set", f"daemon.flight_recorder_dir={folder}")
    one_line_exit_2(r, "daemon.flight_recorder_dir", str(f))
    assert not sock.exists() and not Path(str(sock) + ".lock").exists()


# ============================================================================ 3. one daemon per card
@pytest.mark.slow
def test_a_second_start_beside_a_stopped_daemon_is_refused_and_leaves_its_socket(tmp_path):
    with DaemonProc(tmp_path, *RELAXED) as d:
        d.wait_socket()
        ino = os.stat(d.sock).st_ino
        os.kill(d.p.pid, signal.SIGSTOP)  # alive, answers nobody: not a stale socket
        try:
            r = pendctl("start", "--config", str(CONFIG), "--set", f"daemon.socket={d.sock}",
                        "--set", f"daemon.flight_recorder_dir={tmp_path / 'fr2'}")
            line = one_line_exit_2(r, "already running", f"pid {d.p.pid}")
            assert "starting" not in r.stderr
            assert os.stat(d.sock).st_ino == ino  # the first one's socket, untouched
        finally:
            os.kill(d.p.pid, signal.SIGCONT)
        assert d.status()["pid"] == d.p.pid, line
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0


@pytest.mark.slow
def test_a_killed_daemons_leftovers_do_not_block_a_new_start(tmp_path):
    with DaemonProc(tmp_path, *RELAXED) as d:
        d.wait_socket()
        d.p.kill()
        d.wait(10)
    assert os.path.exists(d.sock) and os.path.exists(d.sock + ".lock")  # left behind by -9
    assert holder(d.sock) is None  # ... but nobody holds the lock
    with DaemonProc(tmp_path, *RELAXED, name="second") as d2:
        d2.wait_socket()
        assert d2.status()["pid"] == d2.p.pid
        assert holder(d2.sock) == d2.p.pid
        r = d2.cli("stop")
        assert r.returncode == 0, r.stderr
        assert d2.wait(30) == 0
    assert not os.path.exists(d2.sock + ".lock")


@pytest.mark.slow
def test_two_daemons_on_one_serial_bridge_the_second_refuses(tmp_path, simdaq_thread):
    pty = simdaq_thread[2]
    # simdaq runs in this test's process on a 2-core VM, with the second daemon starting beside
    # it: generous link and latency bounds, so that only interference could upset the first
    bridge = ("backend.kind=pcl812", "backend.pcl812.transport=serial", f"backend.pcl812.device={pty}",
              "backend.pcl812.link_timeout_s=0.1", "limits.max_latency_ms=250")
    with DaemonProc(tmp_path, *bridge) as d1:
        d1.wait_socket()
        d1.wait_state("RUNNING", 20)
        with DaemonProc(tmp_path, *bridge, name="second",
                        sock=str(tmp_path / "s2.sock")) as d2:
            assert d2.wait(30) == 2
            err = d2.stderr().strip().splitlines()
        assert len(err) == 1 and pty in err[0] and f"pid {d1.p.pid}" in err[0], err
        assert not os.path.exists(d2.sock)
        time.sleep(0.5)
        st = d1.status()
        assert st["state"] == "RUNNING", st["trip"]
        b = st["backend"]
        assert b["out_of_sequence"] == 0 and b["corrupt"] == 0, b  # nobody else on the line
        d1.p.send_signal(signal.SIGTERM)
        assert d1.wait(30) == 0


@pytest.mark.slow
def test_two_daemons_on_one_devport_card_the_second_refuses(tmp_path):
    port = tmp_path / "port"  # a regular file standing in for /dev/port
    port.write_bytes(bytes(4096))
    card = ("backend.kind=pcl812", "backend.pcl812.transport=devport", f"backend.pcl812.device={port}")
    with DaemonProc(tmp_path, *card) as d1:
        d1.wait_socket()
        r = _start(tmp_path, *card, f"daemon.socket={tmp_path / 's2.sock'}")
        one_line_exit_2(r, str(port), "0x220", f"pid {d1.p.pid}")
        # the lock is the card's ports, not the whole device: a card at another base starts
        with DaemonProc(tmp_path, *card, "backend.pcl812.base_address=0x300", name="other",
                        sock=str(tmp_path / "s3.sock")) as d3:
            d3.wait_socket()
            d3.p.send_signal(signal.SIGTERM)
            assert d3.wait(30) == 0
        d1.p.send_signal(signal.SIGTERM)
        assert d1.wait(30) == 0


# ============================================================================ 4. the socket
@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """One daemon for the request-class tests (each leaves it as it found it)."""
    tmp = tmp_path_factory.mktemp("hostile")
    d = DaemonProc(tmp, *RELAXED)
    try:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        yield d
    finally:
        if d.p.poll() is None:
            d.p.send_signal(signal.SIGTERM)
            d.wait(30)
        d.close()


def _one_reply(d: DaemonProc, data: bytes) -> dict:
    lines = raw_exchange(d.sock, data, timeout=5.0, want=1)
    assert len(lines) == 1, lines[:3]
    assert len(lines[0]) < 400, lines[0][:400]  # never the whole value echoed back
    reply = json.loads(lines[0])
    assert reply["ok"] is False, reply
    return reply


BAD_LINES = {
    "empty": b"\n",
    "blank": b"   \t \n",
    "not_json": b"{\n",
    "a_list": b"[]\n",
    "a_string": b'"status"\n',
    "a_number": b"1\n",
    "cmd_not_a_string": b'{"cmd": 5}\n',
    "cmd_a_list": b'{"cmd": ["stop"]}\n',
    "cmd_huge": b'{"cmd": "' + b"x" * 50000 + b'"}\n',
    "nested_30000": b"[" * 30000 + b"]" * 30000 + b"\n",
    "nested_in_cmd": b'{"cmd": "status", "x": ' + b"[" * 20000 + b"]" * 20000 + b"}\n",
    "digits_5000": b'{"cmd": "flick", "dw": ' + b"7" * 5000 + b"}\n",
    "bad_utf8": b'{"cmd": "\xff\xfe"}\n',
    "too_long": b'{"cmd": "status", "x": "' + b"y" * 70000 + b'"}\n',
}


@pytest.mark.parametrize("name", list(BAD_LINES))
@pytest.mark.slow
def test_every_bad_line_gets_one_ok_false_line(shared, name):
    t0 = time.monotonic()
    reply = _one_reply(shared, BAD_LINES[name])
    assert time.monotonic() - t0 < 4.0
    assert reply["error"] and "internal error" not in reply["error"]
    assert shared.status()["state"] == "RUNNING"
    log = shared.stderr()
    assert "Traceback" not in log and "socket_handler_failed" not in log


WORST = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf, "1e300": 1e300, "-1e300": -1e300,
         "true": True, "false": False, "null": None, "string": "0.5", "list": [0.5],
         "object": {"v": 0.5}, "int_4000_digits": 10 ** 4000, "-int_4000_digits": -(10 ** 4000)}
OUT_OF_RANGE = {("flick", "dw"): [50.5, -51, 10 ** 30], ("record", "duration"): [0, -1, 86401]}
FIELD_CASES = [(cmd, key, name, v) for cmd, spec in FIELDS.items() for key in spec
               for name, v in WORST.items()]
FIELD_CASES += [(cmd, key, repr(v), v) for (cmd, key), vals in OUT_OF_RANGE.items() for v in vals]
EXTRA_CASES = [(cmd, name, v) for cmd in FIELDS for name, v in (("int", 1), ("nan", math.nan),
                                                                ("int_4000_digits", 10 ** 4000))]


@pytest.mark.parametrize("cmd,key,name,value", FIELD_CASES,
                         ids=[f"{c}-{k}-{n}" for c, k, n, _ in FIELD_CASES])
@pytest.mark.slow
def test_every_field_refuses_its_worst_values_naming_it(shared, cmd, key, name, value):
    reply = _one_reply(shared, json.dumps({"cmd": cmd, key: value}).encode() + b"\n")
    assert reply["error"].startswith(f"{key}:"), reply
    assert shared.status()["state"] == "RUNNING"


@pytest.mark.parametrize("cmd,name,value", EXTRA_CASES, ids=[f"{c}-{n}" for c, n, _ in EXTRA_CASES])
def test_an_unknown_field_is_refused_for_every_cmd(shared, cmd, name, value):
    reply = _one_reply(shared, json.dumps({"cmd": cmd, "bogus": value}).encode() + b"\n")
    assert "unknown field 'bogus'" in reply["error"], reply
    assert shared.p.poll() is None and shared.status()["state"] == "RUNNING"  # stop did not stop


@pytest.mark.parametrize("cmd", ["flick", "record"])
def test_a_missing_field_is_named(shared, cmd):
    key = next(iter(FIELDS[cmd]))
    reply = _one_reply(shared, json.dumps({"cmd": cmd}).encode() + b"\n")
    assert reply["error"].startswith(f"{cmd}: {key}: missing"), reply


@pytest.mark.slow
def test_an_idle_connection_is_closed_with_a_reason(shared):
    t0 = time.monotonic()
    lines = raw_exchange(shared.sock, b"", timeout=IDLE_S + 10)
    took = time.monotonic() - t0
    assert IDLE_S - 0.5 <= took < IDLE_S + 8, took
    assert len(lines) == 1 and "no request within" in json.loads(lines[0])["error"], lines


@pytest.mark.slow
def test_a_record_client_that_stops_reading_is_dropped(shared):
    before = shared.status()["socket"]
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(shared.sock)
        s.sendall(b'{"cmd": "record", "duration": 3600}\n')  # ... and never reads
        st = wait_for(lambda: (lambda x: x if x["socket"]["dropped"] > before["dropped"] else None)(
            shared.status()), 90, "the stalled record client dropped")
        assert st["socket"]["clients"] <= before["clients"]  # its slot is free again
    ev = [e for e in shared.events() if e.get("event") == "client_dropped"]
    assert ev and "could not be sent" in ev[-1]["reason"], ev


class Crowd:
    """Connections that send nothing, reopened as fast as the daemon closes them."""

    def __init__(self, path: str, n: int):
        self.path, self.n = path, n
        self.socks: list[socket.socket] = []
        self.stop = threading.Event()
        for _ in range(n):
            self.socks.append(self._open())
        self.thread = threading.Thread(target=self._keep, daemon=True)

    def _open(self) -> socket.socket:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(self.path)
        s.setblocking(False)
        return s

    def _keep(self) -> None:
        import select

        while not self.stop.is_set():
            ready, _, _ = select.select(self.socks, [], [], 0.05)
            for s in ready:
                with contextlib.suppress(OSError):
                    if s.recv(65536):
                        continue  # the daemon's "closed" line; the EOF comes next
                self.socks.remove(s)
                s.close()
                with contextlib.suppress(OSError):
                    self.socks.append(self._open())

    def __enter__(self) -> Crowd:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(2)
        for s in self.socks:
            s.close()


@pytest.mark.slow
def test_sixteen_idle_connections_do_not_lock_out_status_reset_or_stop(tmp_path):
    with DaemonProc(tmp_path, *RELAXED) as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        with Crowd(d.sock, MAX_CLIENTS):
            time.sleep(0.3)
            assert d.status()["socket"]["clients"] == MAX_CLIENTS
            r = d.cli("status")
            assert r.returncode == 0 and "state RUNNING" in r.stdout, r.stderr
            r = d.cli("reset")
            assert r.returncode == 0 and "nothing to reset" in r.stdout, r.stderr
            r = d.cli("flick", "0.1")  # not a one-shot command: refused honestly
            one_line_exit_2(r, "too many clients")
            r = d.cli("stop")
            assert r.returncode == 0 and "SIGTERM" not in r.stdout, r.stdout + r.stderr
            assert d.wait(30) == 0
    stopped_once_at_null(d, "pendctl stop")


@pytest.mark.slow
def test_a_full_house_says_too_many_clients_and_stop_falls_back_to_sigterm(tmp_path):
    with DaemonProc(tmp_path, *RELAXED) as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        # four more than fit keep the backlog busy: a slot that frees goes to one of them
        with Crowd(d.sock, MAX_CLIENTS + RESERVED + 4):
            time.sleep(0.3)
            with pytest.raises(UserError) as e:
                Client(d.sock, 5.0).connect().request("status")
            assert "too many clients" in str(e.value) and "Broken pipe" not in str(e.value)
            r = d.cli("status")
            one_line_exit_2(r, "too many clients")
            r = d.cli("stop")
            assert r.returncode == 0, r.stderr
            assert "sent SIGTERM" in r.stdout and "too many clients" in r.stdout, r.stdout
            assert d.wait(30) == 0
    stopped_once_at_null(d, "SIGTERM")


def test_stop_always_gets_its_reply_before_the_daemon_goes(tmp_path):
    with DaemonProc(tmp_path, *RELAXED) as d:
        d.wait_socket()
        lines = raw_exchange(d.sock, b'{"cmd": "stop"}\n', timeout=10.0)
        assert len(lines) == 1 and json.loads(lines[0])["stopping"] is True, lines
        assert d.wait(30) == 0


# ============================================================================ 5. overruns
def test_sustained_overruns_trip_a_single_stall_does_not():
    """Simulated time: the cycle sees the lateness the loop measured."""
    cfg = load_config(CONFIG, ["limits.arm_hold_s=0", "limits.max_latency_ms=250"]).config
    cyc = ControlCycle(cfg)
    T = cyc.period
    upright = cyc.sensors.to_volts(0.0, 0.0, 3e5, 3e5)
    cyc.step(upright, 0.0)
    assert cyc.state == RUNNING
    k = 1
    cyc.step(upright, k * T, lateness=0.2)  # one stall of 200 ms (under 250): one overrun
    for k in range(2, 2000):
        cyc.step(upright, k * T, lateness=(T if k % 150 == 0 else 0.0))  # rare ones, 0.75 s apart
    assert cyc.state == RUNNING, cyc.latch.reason
    n = cyc.overruns.limit  # max_overrun_fraction of the window's periods: 50 at 200 Hz
    assert n == 50
    k += round(cfg.limits.overrun_window_s / T) + 1  # the rare ones out of the window
    for j in range(n + 1):  # a rate it cannot hold: every other cycle a period late
        k += 2
        cyc.step(upright, k * T, lateness=T * 1.1)
        if j < n:
            assert cyc.state == RUNNING, j
    assert cyc.state == FAULT and cyc.latch.reason == "overruns"
    assert "overran" in cyc.reset_refusal()
    for _ in range(3):
        k += 1
        cyc.step(upright, k * T, lateness=T)
    assert not cyc.reset()  # still overrunning: a reset would not hold
    k += round(2 * cfg.limits.overrun_window_s / T)
    cyc.step(upright, k * T)
    assert cyc.reset_refusal() == "" and cyc.reset() and cyc.state == IDLE


def _stall_often(pid: int, seconds: float, stop: threading.Event) -> None:
    """A loop that cannot keep its rate, made by the scheduler: 8 ms stalls with 4 ms between
    them (each wakes the 200 Hz loop over a period late: an overrun in about every 2.4 periods,
    far under the 150 ms latency trip). A loaded VM stretches the 4 ms gaps, so the test sets
    max_overrun_fraction to 0.12 (24 a second), 3.5 times under the 83 a second it makes when
    quiet: at the default 0.25 a load of 4-6 thinned them under the limit before the reset."""
    end = time.monotonic() + seconds
    while time.monotonic() < end and not stop.is_set():
        os.kill(pid, signal.SIGSTOP)
        time.sleep(0.008)
        os.kill(pid, signal.SIGCONT)
        time.sleep(0.004)


@pytest.mark.slow
def test_sustained_overruns_trip_and_reset_is_refused_while_they_last(tmp_path):
    with DaemonProc(tmp_path, *RELAXED, "limits.max_overrun_fraction=0.12") as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        stop = threading.Event()
        staller = threading.Thread(target=_stall_often, args=(d.p.pid, 20.0, stop), daemon=True)
        staller.start()
        try:
            st = d.wait_state("FAULT", 15)
            trip = st["trip"]
            # a loaded VM can stretch one 8 ms stall past the latency limit: then the daemon
            # tripped on the stall it really got, and the reset must still be refused below,
            # since the overruns go on
            assert trip["reason"] == "overruns" or (
                trip["reason"] == "latency" and trip["values"]["late_ms"] > 150), trip
            assert st["cycle"]["valve_v"] == pytest.approx(NULL_V, abs=2e-3)
            assert d.ask("sim_upright")["ok"]  # nothing else in the way of a reset
            r = d.ask("reset")
            assert r["ok"] is False and "overran" in r["error"] and "controller.rate_hz" in r["error"], r
        finally:
            stop.set()
            staller.join(5)
            os.kill(d.p.pid, signal.SIGCONT)
        assert d.status()["state"] == "FAULT"
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0
    stopped_once_at_null(d, "SIGTERM")


# ============================================================================ 6. operator's view
@pytest.mark.slow
def test_fault_shows_live_sensors_and_the_capture_window(tmp_path):
    from pendctl.cli.daemon import format_status
    from pendctl.daemon.monitor import format_line

    with DaemonProc(tmp_path, *FALL, *RELAXED, "limits.arm_hold_s=1.0") as d:
        st = trip_by_flick(d)
        at_trip = st["trip"]["values"]
        time.sleep(1.0)
        st = d.status()
        c = st["cycle"]
        # live: the pendulum has fallen since the trip (it tripped on the stroke, nearly upright)
        assert c["rail"] is not None or abs(c["angle_rad"]) > abs(at_trip.get("angle_rad", 0)) + 0.1
        assert st["window"]["inside"] is False
        assert "outside the capture window" in format_line(st) or c["reset_refusal"]
        assert d.ask("sim_upright")["ok"]
        st = wait_for(lambda: (lambda s: s if s["window"]["inside"] else None)(d.status()), 5,
                      "inside the window while FAULT")
        assert st["state"] == "FAULT" and abs(st["cycle"]["angle_deg"]) < 0.5
        assert "inside the capture window" in format_line(st)
        assert any("inside the capture window" in x for x in format_status(st))
        r = d.ask("reset")  # at once: at the null the pendulum does not stay up for long
        assert r["ok"] and r["reset"], r
        assert d.ask("sim_upright")["ok"]  # it has drifted while we looked: hands hold it again
        st = wait_for(lambda: (lambda s: s if s["state"] == "IDLE" and s["window"]["held_s"] >= 0.2
                               else None)(d.status()), 10, "the window filling")
        held = st["window"]["held_s"]
        assert f"in window {held:.1f} / 1.0 s" in format_line(st), format_line(st)
        assert any(f"in window {held:.1f} / 1.0 s" in x for x in format_status(st))
        d.wait_state("RUNNING", 10)
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0


@pytest.mark.slow
def test_a_pendulum_lying_past_the_sensor_range_is_not_armable_not_a_fault(tmp_path):
    with DaemonProc(tmp_path, "rig.angle_stop=1.5", "rig.initial_angle=1.4", *RELAXED) as d:
        d.wait_socket()
        st = wait_for(lambda: (lambda s: s if s["cycle"]["armable"] else None)(d.status()), 10,
                      "not armable")
        assert st["state"] == "IDLE" and st["cycle"]["rail"]["channel"] == "angle"
        time.sleep(1.5)
        st = d.status()
        assert st["state"] == "IDLE" and st["cycle"]["trips"] == 0  # not a fault ...
        assert "not armable: angle sensor at its rail" in d.cli("status").stdout  # ... but said
        ev = [e for e in d.events() if e.get("event") == "sensor_at_rail"]
        assert len(ev) == 1 and ev[0]["channel"] == "angle", ev  # and logged, once
        assert d.ask("sim_upright")["ok"]  # stood up: it arms through the window
        st = d.wait_state("RUNNING", 10)
        assert st["cycle"]["arms"] == 1
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0


@pytest.mark.slow
def test_reset_is_refused_while_the_link_is_silent(tmp_path, simdaq_thread):
    _, sd, pty = simdaq_thread
    bridge = ("backend.kind=pcl812", "backend.pcl812.transport=serial", f"backend.pcl812.device={pty}")
    with DaemonProc(tmp_path, *bridge, *RELAXED) as d:
        d.wait_socket()
        d.wait_state("RUNNING", 20)
        sd.command({"cmd": "silence", "on": True})
        st = d.wait_state("FAULT", 10)
        assert st["trip"]["reason"].startswith("link"), st["trip"]
        r = d.cli("reset")
        one_line_exit_2(r, "refused", "reads are failing")
        sd.command({"cmd": "silence", "on": False})
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) in (0, 1)


# ============================================================================ 7. start errors
def _start(tmp_path, *sets: str) -> subprocess.CompletedProcess:
    args = ["start", "--config", str(CONFIG), "--set", f"daemon.flight_recorder_dir={tmp_path / 'fr'}"]
    for s in sets:
        args += ["--set", s]
    return pendctl(*args)


@pytest.mark.slow
def test_a_socket_in_a_missing_folder_is_one_line_and_nothing_is_left(tmp_path):
    folder = tmp_path / "no" / "such"
    one_line_exit_2(_start(tmp_path, f"daemon.socket={folder / 's.sock'}"), str(folder),
                    "does not exist")
    assert not (tmp_path / "no").exists()


def test_only_the_default_runtime_folder_is_created(tmp_path):
    folder = tmp_path / "run"
    s = ControlServer(str(folder / "s.sock"), None, dict, None, create_folder=False)
    with pytest.raises(UserError, match="does not exist"):
        s.prepare_folder()
    assert not folder.exists()
    ControlServer(str(folder / "s.sock"), None, dict, None, create_folder=True).prepare_folder()
    assert folder.is_dir()


@pytest.mark.slow
def test_a_socket_someone_else_answers_on_is_refused_and_left_alone(tmp_path):
    path = tmp_path / "s.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as other:
        other.bind(str(path))
        other.listen(1)
        ino = path.stat().st_ino
        one_line_exit_2(_start(tmp_path, f"daemon.socket={path}"), "something answers")
        assert path.stat().st_ino == ino
    assert not Path(str(path) + ".lock").exists()


def test_a_missing_serial_device_is_the_only_line(tmp_path):
    r = _start(tmp_path, f"daemon.socket={tmp_path / 's.sock'}", "backend.kind=pcl812",
               "backend.pcl812.transport=serial", f"backend.pcl812.device={tmp_path / 'ttyNONE'}")
    one_line_exit_2(r, "ttyNONE")
    assert "starting" not in r.stderr
    assert not (tmp_path / "s.sock").exists() and not (tmp_path / "s.sock.lock").exists()


# ============================================================================ 8. the socket file
@pytest.mark.slow
def test_a_deleted_socket_file_is_noticed_and_rebound(tmp_path):
    with DaemonProc(tmp_path, *RELAXED) as d:
        d.wait_socket()
        os.unlink(d.sock)
        wait_for(lambda: os.path.exists(d.sock), 5, "the socket back")
        assert d.status()["socket"]["rebound"] == 1
        ev = d.event("socket_path")
        assert "deleted" in ev["found"] and "rebound" in ev["found"]
        # replaced by a socket nobody serves: noticed too, and replaced
        os.unlink(d.sock)
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as imp:
            imp.bind(d.sock)
            ino = os.stat(d.sock).st_ino
            wait_for(lambda: os.stat(d.sock).st_ino != ino, 5, "the impostor replaced")
        assert d.status()["socket"]["rebound"] == 2
        # the lock file deleted: locked again, so a second start is still refused
        os.unlink(d.sock + ".lock")
        wait_for(lambda: holder(d.sock) == d.p.pid, 5, "the lock file back")
        one_line_exit_2(_start(tmp_path, f"daemon.socket={d.sock}"), "already running")
        d.p.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0
    stopped_once_at_null(d, "SIGTERM")
