"""Hardware-in-the-loop helpers: `pendctl simdaq` and `pendctl start` in two processes over a pty.

- :class:`SimDaqProc`: the simulated PCL-812PG and rig (config/hil.yaml), its control socket
  and its record: the only source the HIL tests believe about the valve and the rig.
- :class:`DaemonProc`: the real daemon on the pcl812 backend over the serial bridge, socket
  and flight recorder in the test's tmp folder.
- :class:`Relay`: a null-modem cable in a process: two ptys with bytes copied between them
  (simdaq on one end, the daemon on the other); SIGKILL it and the cable is pulled.
- :class:`Hil`: owns the processes of one test and tears them down, bounded in time; the
  ``hil_logs`` it sets on the test item lets tests/conftest.py append the processes' logs to
  a failure report.

Every wait is bounded. Nothing asserts a tight timing: this VM stalls for several ms at a
time (docs/hardware.md); counts of cycles come from simdaq's record, which stalls do not change.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from pendctl.model.quantise import dac_code, dac_volts
from tests.conftest import json_line_request

ROOT = Path(__file__).resolve().parent.parent
HIL = ROOT / "config" / "hil.yaml"
PERIOD = 1 / 200.0  # controller.rate_hz in config/hil.yaml
NULL_V = dac_volts(dac_code(5.0, 0.0, 10.0, 12), 0.0, 10.0, 12)  # the null's D/A code, in volts
LSB = 10.0 / 4095
LINK_TIMEOUT_S = 0.05  # backend.pcl812.link_timeout_s in config/hil.yaml
# the stroke limit (0.2 m) to the slider's rail (4.95 V = 0.2475 m) is 47.5 mm: at the 1-2 m/s a
# big flick gives, 25-50 ms, so only a stall of several periods carries the slider across it
SLIDER_RAIL_M = 4.95 * 0.05 - 1e-3  # sensors.slider valid_max x scale, less the sensor's noise
SKIPPED_PERIODS = 4
OVERLOADED = 10  # overruns in one short real-time test (idle, this VM has about 5 a minute)
WAIT = 30.0  # generous bound for a child to start, answer or stop
# Lock step, for the tests of behaviour: simdaq advances the rig one control period per read and
# the daemon runs unpaced (daemon.free_run: t = k * period, lateness 0, so no latency or overrun
# trip), real time off (an unpaced loop at SCHED_FIFO would starve the machine); the wall-clock
# limits a stall could still reach are set far out of its way: the bridge's reply deadline to its
# most (1 s, three in a row to trip) and simdaq's watchdog to 5 s. A VM stall then pauses both
# processes and changes nothing: the run is the simulated-time one.
LOCKSTEP_SETS = ("daemon.free_run=true", "daemon.realtime.enabled=false",
                 "backend.pcl812.link_timeout_s=1.0")
LOCKSTEP_WATCHDOG_MS = 5000.0
FIELDS = ("t_wall_s", "t_sim_s", "valve_v", "slider_m", "angle_rad", "dp_pa", "event")


def pendctl(*args: str, timeout: float = WAIT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pendctl", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def at_null(volts: float) -> bool:
    return abs(volts - NULL_V) <= LSB / 2


def _tail(path: Path, n: int = 40) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as exc:
        return f"({path}: {exc.strerror})"
    return "\n".join(lines[-n:])


def _read_line(stream: Any, timeout: float) -> str:
    if not select.select([stream], [], [], timeout)[0]:
        return ""
    return stream.readline().strip()


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def _stop_proc(p: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 10.0) -> None:
    """SIGCONT (it may be stopped), ``sig``, wait; SIGKILL if it does not go in time."""
    if p.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.kill(p.pid, signal.SIGCONT)
        p.send_signal(sig)
    try:
        p.wait(timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(timeout)


# ============================================================================ the record
class Record:
    """simdaq's record rows as dicts (t_wall_s made CLOCK_MONOTONIC), with the cycle view.

    A row is written on every frame that triggers a conversion (a read: the rig's state as
    the A/D sampled it), on every D/A write, on events (flick, break, watchdog, upright) and,
    in real time, every 10 ms without a read. A D/A row is the one that does not advance the
    simulated clock and carries no event: one per daemon cycle while it drives the valve.
    """

    def __init__(self, doc: dict[str, Any], t0: float):
        self.doc = doc
        self.rows = [dict(zip(FIELDS, r, strict=True)) for r in doc["samples"]]
        for r in self.rows:
            r["t"] = r["t_wall_s"] + t0
        prev = None
        for i, r in enumerate(self.rows):
            r["i"] = i
            r["dac"] = prev is not None and r["event"] == "" and r["t_sim_s"] == prev["t_sim_s"]
            prev = r

    def __len__(self) -> int:
        return len(self.rows)

    def dac_rows(self, after: float = -1e300) -> list[dict[str, Any]]:
        """D/A rows later than monotonic time ``after``."""
        return [r for r in self.rows if r["dac"] and r["t"] > after]

    def dac_after(self, row: dict[str, Any]) -> list[dict[str, Any]]:
        """D/A rows after ``row`` (by position, not time)."""
        return [r for r in self.rows[row["i"] + 1:] if r["dac"]]

    def cycles_to_null(self, row: dict[str, Any]) -> int:
        """Daemon cycles after ``row`` until the valve got the null, counted in D/A writes
        (1: the very next write was the null). 0 if no null was written after it."""
        for n, r in enumerate(self.dac_after(row), 1):
            if at_null(r["valve_v"]):
                return n
        return 0

    def events(self, name: str) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["event"].startswith(name)]

    def window(self, t_from: float, t_to: float) -> list[dict[str, Any]]:
        return [r for r in self.rows if t_from <= r["t"] < t_to]

    def max_gap(self, t_from: float, t_to: float) -> float:
        """The longest wall-clock gap between two rows in [t_from, t_to]: in real time simdaq
        writes a row at least every 10 ms, so a longer gap is simdaq itself stalled."""
        t = [r["t"] for r in self.rows if t_from <= r["t"] <= t_to]
        return max((b - a for a, b in itertools.pairwise(t)), default=0.0)

    def sim_window(self, t_from: float, t_to: float) -> list[dict[str, Any]]:
        """Rows by simulated time (the clock of a lock-step run)."""
        return [r for r in self.rows if t_from <= r["t_sim_s"] < t_to]


# ============================================================================ simdaq
class SimDaqProc:
    """`pendctl simdaq` on a pty (or ``--link`` a device), control socket and record in ``tmp``."""

    def __init__(self, tmp: Path, *args: str, watchdog_ms: float = 250.0, lockstep: bool = False,
                 link: str | None = None, name: str = "simdaq"):
        self.tmp = tmp
        self.sock = str(tmp / f"{name}.sock")
        self.rec_path = tmp / f"{name}-record.json"
        self.err_path = tmp / f"{name}.stderr"
        cmd = [sys.executable, "-m", "pendctl", "simdaq", "--config", str(HIL), "--control", self.sock,
               "--record-out", str(self.rec_path), "--watchdog-ms", f"{watchdog_ms:g}", "--seed", "1"]
        if lockstep:
            cmd.append("--lockstep")
        if link:
            cmd += ["--link", link]
        self._err = open(self.err_path, "w")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen([*cmd, *args], stdout=subprocess.PIPE, stderr=self._err, text=True,
                                     cwd=ROOT)
        self.path = _read_line(self.proc.stdout, WAIT)
        if not self.path.startswith("/dev/"):
            self.close()
            raise AssertionError(f"simdaq printed no device path (got {self.path!r}): "
                                 f"{_tail(self.err_path)}")
        self.t0 = self.ctl(cmd="stats")["t0_monotonic"]

    def ctl(self, timeout: float = 10.0, **msg: Any) -> dict[str, Any]:
        """One control command; its reply (asserted ok)."""
        return json_line_request(self.sock, msg, timeout)

    def truth(self) -> dict[str, Any]:
        """The rig now: ``truth`` (t_s, slider_m, angle_rad, ...) and ``valve_v`` at the D/A."""
        return self.ctl(cmd="truth")

    def sim_time(self) -> float:
        return self.truth()["truth"]["t_s"]

    def wait_sim(self, t_sim: float, timeout: float = WAIT) -> float:
        """Until the rig's simulated clock reaches ``t_sim`` (lock step: the daemon's reads
        drive it); the time it reached. Bounded in wall time."""
        return wait_for(lambda: (t := self.sim_time()) >= t_sim and t, timeout,
                        f"simulated time {t_sim:g} s", every=0.005)

    def record(self, last: int = 20000) -> Record:
        return Record(self.ctl(cmd="record", last=last), self.t0)

    def stats(self) -> dict[str, Any]:
        return self.ctl(cmd="stats")

    def rss_kb(self) -> int:
        return _rss_kb(self.proc.pid)

    def close(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(Exception):
                self.ctl(timeout=2.0, cmd="quit")
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                _stop_proc(self.proc)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._err.close()

    def logs(self) -> str:
        return f"--- simdaq ({self.path}) stderr:\n{_tail(self.err_path)}"


# ============================================================================ the daemon
class DaemonProc:
    """`pendctl start --config config/hil.yaml` on ``device``, socket and recorder in ``tmp``."""

    def __init__(self, tmp: Path, device: str, *sets: str, name: str = "daemon"):
        self.tmp = tmp
        self.sock = str(tmp / f"{name}.sock")
        self.frdir = tmp / f"{name}-flight"
        self.err_path = tmp / f"{name}.stderr"
        self.out_path = tmp / f"{name}.stdout"
        self.sets = [f"backend.pcl812.device={device}", f"daemon.socket={self.sock}",
                     f"daemon.flight_recorder_dir={self.frdir}", *sets]
        cmd = [sys.executable, "-m", "pendctl", "start", "--config", str(HIL)]
        for o in self.sets:
            cmd += ["--set", o]
        self._err = open(self.err_path, "w")  # noqa: SIM115 - closed in close()
        self._out = open(self.out_path, "w")  # noqa: SIM115
        self.p = subprocess.Popen(cmd, stdout=self._out, stderr=self._err, cwd=ROOT)

    @property
    def pid(self) -> int:
        return self.p.pid

    def request(self, cmd: str, timeout: float = 10.0, **args: Any) -> dict[str, Any]:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(timeout)
            s.connect(self.sock)
            s.sendall(json.dumps({"cmd": cmd, **args}).encode() + b"\n")
            buf = bytearray()
            while not buf.endswith(b"\n"):
                chunk = s.recv(1 << 20)
                if not chunk:
                    raise AssertionError(f"daemon closed the socket on {cmd}")
                buf += chunk
        return json.loads(buf)

    def status(self) -> dict[str, Any]:
        st = self.request("status")
        assert st.get("ok"), st
        return st

    def reset(self) -> dict[str, Any]:
        """`reset` over the socket: a few ms, where `pendctl reset` takes a second or more on a
        loaded machine, and a pendulum stood up at rest with the valve at its null leaves the
        capture window in about 1.4 s (the unstable pole, 7.4 rad/s, from the null's D/A step)."""
        r = self.request("reset")
        assert r.get("ok") and (r.get("reset") or r.get("state") != "FAULT"), r
        return r

    def wait_socket(self, timeout: float = WAIT) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.p.poll() is not None:
                raise AssertionError(f"daemon exited {self.p.returncode}: {_tail(self.err_path)}")
            try:
                self.status()
                return
            except OSError:
                time.sleep(0.05)
        raise AssertionError(f"no daemon socket after {timeout} s: {_tail(self.err_path)}")

    def wait_state(self, state: str, timeout: float = WAIT) -> dict[str, Any]:
        end = time.monotonic() + timeout
        st: dict[str, Any] = {}
        while time.monotonic() < end:
            st = self.status()
            if st["state"] == state:
                return st
            time.sleep(0.02)
        raise AssertionError(f"daemon state {st.get('state')} after {timeout} s, expected {state}; "
                             f"trip {st.get('trip')}")

    def cli(self, *args: str, timeout: float = WAIT) -> subprocess.CompletedProcess:
        return pendctl(*args, "--socket", self.sock, timeout=timeout)

    def wait(self, timeout: float = WAIT) -> int:
        return self.p.wait(timeout)

    def rss_kb(self) -> int:
        return _rss_kb(self.p.pid)

    def events(self) -> list[dict[str, Any]]:
        out = []
        for line in self.err_path.read_text(errors="replace").splitlines():
            with contextlib.suppress(ValueError):
                ev = json.loads(line)
                if isinstance(ev, dict):
                    out.append(ev)
        return out

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def close(self) -> None:
        _stop_proc(self.p)
        self._err.close()
        self._out.close()

    def logs(self) -> str:
        return f"--- daemon (pid {self.p.pid}, exit {self.p.poll()}) stderr:\n{_tail(self.err_path)}"


# ============================================================================ a cable
RELAY = r"""
import os, select, signal, sys, tty
a_m, a_s = os.openpty(); b_m, b_s = os.openpty()
for fd in (a_s, b_s):
    tty.setraw(fd)
print(os.ttyname(a_s), os.ttyname(b_s), flush=True)
n = {a_m: 0, b_m: 0}
peer = {a_m: b_m, b_m: a_m}
stop = False
def _stop(*_):
    global stop
    stop = True
signal.signal(signal.SIGTERM, _stop)
while not stop:
    try:
        ready = select.select([a_m, b_m], [], [], 0.05)[0]
    except InterruptedError:
        continue
    for fd in ready:
        try:
            data = os.read(fd, 65536)
        except OSError:
            continue
        n[fd] += len(data)
        view = memoryview(data)
        while view:
            try:
                view = view[os.write(peer[fd], view):]
            except BlockingIOError:
                select.select([], [peer[fd]], [], 0.01)
print(n[a_m], n[b_m], flush=True)
"""


class Relay:
    """Two ptys joined like a null-modem cable; counts the bytes each way.

    ``a`` is for simdaq (``--link``), ``b`` for the daemon; :meth:`pull` (SIGKILL) closes
    both ptys at once, as a pulled cable or a dead USB adapter does.
    """

    def __init__(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", RELAY], stdout=subprocess.PIPE, text=True)
        line = _read_line(self.proc.stdout, WAIT)
        assert line, "the relay printed no ptys"
        self.a, self.b = line.split()

    def pull(self) -> None:
        self.proc.kill()
        self.proc.wait(WAIT)

    def stop(self) -> tuple[int, int]:
        """SIGTERM: bytes (from simdaq's side, from the daemon's side)."""
        self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=WAIT)
        a, b = out.split()
        return int(a), int(b)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(WAIT)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


# ============================================================================ one test's rig
class Hil:
    """The processes of one HIL test; :meth:`close` tears them all down, bounded in time."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.sims: list[SimDaqProc] = []
        self.daemons: list[DaemonProc] = []
        self.relays: list[Relay] = []

    def simdaq(self, *args: str, **kw: Any) -> SimDaqProc:
        sd = SimDaqProc(self.tmp, *args, name=f"simdaq{len(self.sims)}", **kw)
        self.sims.append(sd)
        return sd

    def daemon(self, device: str, *sets: str) -> DaemonProc:
        d = DaemonProc(self.tmp, device, *sets, name=f"daemon{len(self.daemons)}")
        self.daemons.append(d)
        return d

    def relay(self) -> Relay:
        r = Relay()
        self.relays.append(r)
        return r

    def running(self, *sets: str, simdaq_args: tuple[str, ...] = (), **simdaq_kw: Any,
                ) -> tuple[SimDaqProc, DaemonProc]:
        """simdaq, then the daemon on its pty, balancing (RUNNING, read from the daemon)."""
        sd = self.simdaq(*simdaq_args, **simdaq_kw)
        d = self.daemon(sd.path, *sets)
        d.wait_socket()
        d.wait_state("RUNNING")
        return sd, d

    def lockstep(self, *sets: str, **simdaq_kw: Any) -> tuple[SimDaqProc, DaemonProc]:
        """:meth:`running` in lock step (:data:`LOCKSTEP_SETS`): for tests of behaviour."""
        simdaq_kw.setdefault("watchdog_ms", LOCKSTEP_WATCHDOG_MS)
        return self.running(*LOCKSTEP_SETS, *sets, lockstep=True, **simdaq_kw)

    def logs(self) -> str:
        parts = [d.logs() for d in self.daemons] + [s.logs() for s in self.sims]
        return "\n".join(parts)

    def close(self) -> None:
        for d in self.daemons:  # the daemon first: the valve to null while the rig still answers
            d.close()
        for s in self.sims:
            s.close()
        for r in self.relays:
            r.close()


def stall_trip(st: dict[str, Any], sd: SimDaqProc) -> str:
    """What VM stall explains the trip in daemon status ``st`` ('' if none does).

    In real time this VM stalls 50-200 ms at random. The daemon must trip ``latency`` on a
    cycle later than its limit, and the trip carries the lateness it saw: explained when that
    exceeds the limit. A bridge timeout run (``link_timeout``) is explained when simdaq's record
    shows simdaq itself stalled for at least two reply deadlines around the trip; the slider at
    its rail while RUNNING (not the stroke trip first) when it got there SKIPPED_PERIODS periods
    or more after the daemon's last D/A write; the pendulum lost (angle, stroke) or an
    ``overruns`` trip when the loop overran OVERLOADED times or more.
    """
    trip = st.get("trip") or {}
    v = trip.get("values") or {}
    if trip.get("reason") == "latency" and v.get("late_ms", 0.0) > v.get("limit_ms", float("inf")):
        return f"latency trip: late {v['late_ms']:.0f} ms > limit {v['limit_ms']:.0f} ms"
    overruns = st.get("loop", {}).get("overruns", 0)
    if trip.get("reason") == "overruns" or \
            (trip.get("reason") in ("angle", "stroke") and overruns >= OVERLOADED):
        # not one stall but a machine too loaded to hold the rate (compute p50 above the period
        # was seen with two busy processes and two test suites beside it): control degrades and
        # the pendulum falls, or the daemon says it cannot hold the rate
        return f"{trip['reason']} trip after {overruns} overruns: the loop did not hold its rate"
    now = time.monotonic()
    around = now - st["uptime_s"] + trip.get("t", 0.0) - 2.0  # the daemon's loop clock, roughly
    if trip.get("reason") == "link_timeout":
        gap = sd.record().max_gap(around, now)
        if gap >= 2 * LINK_TIMEOUT_S:
            return f"link_timeout trip: simdaq stalled {gap * 1e3:.0f} ms"
    if trip.get("reason") == "sensor_rail" and v.get("channel") == "slider" \
            and v.get("state_before") == "RUNNING":
        # a stall held the valve while the rig ran on in real time: the slider went from inside
        # the stroke limit to the sensor's rail between two of the daemon's cycles
        rows = sd.record().window(around, now)
        rail = next((r for r in rows if abs(r["slider_m"]) >= SLIDER_RAIL_M), None)
        dac = [r for r in rows[: rows.index(rail)] if r["dac"]] if rail else []
        if dac and rail["t"] - dac[-1]["t"] >= SKIPPED_PERIODS * PERIOD:
            return (f"slider rail trip: the slider reached its rail {(rail['t'] - dac[-1]['t']) * 1e3:.0f} "
                    "ms after the daemon's last D/A write (a stall)")
    return ""


def ensure_running(sd: SimDaqProc, d: DaemonProc, attempts: int = 3) -> list[str]:
    """RUNNING, right before a real-time test injects its fault; the stalls it met on the way.

    A trip that a VM stall explains (:func:`stall_trip`) is the daemon doing its job with the
    stall it got: recover as a person would (stand the pendulum up, reset) and go on. Any other
    trip fails the test.
    """
    stalls: list[str] = []
    for _ in range(attempts):
        st = d.status()
        if st["state"] == "RUNNING":
            return stalls
        if st["state"] == "FAULT":
            why = stall_trip(st, sd)
            assert why, f"a trip no VM stall explains: {st['trip']}"
            stalls.append(why)
            print(f"(a VM stall before the fault was injected: {why}; stood up and reset)")
            sd.ctl(cmd="upright")
            d.reset()
        d.wait_state("RUNNING")
    raise AssertionError(f"not RUNNING after {attempts} recoveries from stalls: {stalls}")


class Overtime(Exception):
    """A HIL test ran past its time budget (a hang somewhere: the logs say where)."""


@contextlib.contextmanager
def hil_run(tmp: Path, item: Any = None, budget_s: float = 120.0) -> Iterator[Hil]:
    """The processes of one test, torn down at the end; the test fails after ``budget_s``."""
    h = Hil(tmp)
    if item is not None:
        item.hil_logs = h.logs

    def _overtime(signum: int, frame: Any) -> None:
        raise Overtime(f"HIL test over its {budget_s:g} s budget")

    old = signal.signal(signal.SIGALRM, _overtime)
    signal.setitimer(signal.ITIMER_REAL, budget_s)
    try:
        yield h
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        h.close()


def wait_for(pred: Any, timeout: float, what: str, every: float = 0.01) -> Any:
    """Poll ``pred()`` until it returns something truthy; bounded."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(every)
    raise AssertionError(f"{what}: not within {timeout:g} s")
