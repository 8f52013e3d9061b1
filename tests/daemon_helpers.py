"""The daemon in a subprocess, for the daemon test files: `pendctl start` with its socket and
flight recorder in the test's tmp folder, its JSON events, and the CLI beside it.

Every wait is bounded and generous: this VM stalls for several milliseconds at a time.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from pendctl.daemon.client import Client, request
from pendctl.errors import UserError

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "pendulum.yaml"
NULL_V = 5.0  # valve.null_voltage in config/pendulum.yaml
LSB = 10.0 / 4095  # one D/A step: the cycle writes the code nearest the null (5.0012 V)
# this VM stalls for several ms (docs/hardware.md): keep the latency trip out of the way of the
# tests that are not about it, so a stall does not drop the pendulum mid-test
RELAXED = ("limits.max_latency_ms=150",)


def pendctl(*args: str, timeout: float = 60.0, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pendctl", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env)


class DaemonProc:
    """`pendctl start` in a subprocess with its socket and flight recorder in ``tmp``."""

    def __init__(self, tmp: Path, *sets: str, env: dict | None = None, argv: list[str] | None = None,
                 name: str = "daemon", sock: str | None = None,
                 preexec_fn: Callable[[], None] | None = None, frdir: Path | str | None = None):
        self.tmp = tmp
        self.sock = sock or str(tmp / "s.sock")
        self.frdir = tmp / "flight"
        self.err_path = tmp / f"{name}.stderr"
        self.out_path = tmp / f"{name}.stdout"
        self.frdir = Path(frdir) if frdir is not None else self.frdir
        overrides = [f"daemon.socket={self.sock}", f"daemon.flight_recorder_dir={self.frdir}", *sets]
        cmd = argv or [sys.executable, "-m", "pendctl", "start", "--config", str(CONFIG)]
        for o in overrides:
            cmd += ["--set", o]
        self._err = open(self.err_path, "w")  # noqa: SIM115 - closed in close()
        self._out = open(self.out_path, "w")  # noqa: SIM115
        self.p = subprocess.Popen(cmd, stdout=self._out, stderr=self._err, cwd=ROOT,
                                  env=env if env is not None else os.environ.copy(),
                                  preexec_fn=preexec_fn)

    # ---------------------------------------------------------------- lifecycle
    def __enter__(self) -> DaemonProc:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self.p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.p.pid, signal.SIGCONT)
                self.p.kill()
            self.p.wait(10)
        self._err.close()
        self._out.close()

    def wait(self, timeout: float = 30.0) -> int:
        return self.p.wait(timeout)

    def wait_socket(self, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.p.poll() is not None:
                raise AssertionError(f"daemon exited {self.p.returncode}: {self.stderr()[-2000:]}")
            try:
                request(self.sock, "status", timeout=2.0)
                return
            except UserError:
                time.sleep(0.05)
        raise AssertionError(f"no socket after {timeout} s: {self.stderr()[-2000:]}")

    # ---------------------------------------------------------------- talking
    def status(self) -> dict:
        return request(self.sock, "status", timeout=5.0)

    def ask(self, cmd: str, **args) -> dict:
        with Client(self.sock, 5.0) as c:
            c.send(cmd, **args)
            return c.receive(cmd)

    def wait_loop(self, timeout: float = 20.0) -> dict:
        """The socket answers before the loop's first cycle; streams are refused until then."""
        end = time.monotonic() + timeout
        st: dict = {}
        while time.monotonic() < end:
            st = self.status()
            if st["loop"]["cycles"] > 0:
                return st
            time.sleep(0.05)
        raise AssertionError(f"no control cycle after {timeout} s: {st.get('loop')}")

    def wait_state(self, state: str, timeout: float = 20.0) -> dict:
        end = time.monotonic() + timeout
        st: dict = {}
        while time.monotonic() < end:
            st = self.status()
            if st["state"] == state:
                return st
            time.sleep(0.05)
        raise AssertionError(f"state {st.get('state')} after {timeout} s, expected {state}; "
                             f"trip {st.get('trip')}")

    def cli(self, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
        return pendctl(*args, "--socket", self.sock, timeout=timeout)

    # ---------------------------------------------------------------- output
    def stderr(self) -> str:
        return self.err_path.read_text()

    def events(self) -> list[dict]:
        out = []
        for line in self.stderr().splitlines():
            with contextlib.suppress(ValueError):
                out.append(json.loads(line))
        return out

    def event(self, name: str) -> dict:
        found = [e for e in self.events() if e.get("event") == name]
        assert found, f"no {name!r} event in: {self.stderr()[-2000:]}"
        return found[-1]


def assert_stopped_at_null(d: DaemonProc, reason: str) -> None:
    ev = d.event("stopped")
    assert ev["exit_code"] == 0
    assert reason in ev["reason"]
    assert ev["valve_v"] == NULL_V  # the last command the daemon wrote
    assert ev["sim_valve_v"] == NULL_V  # what the simulated valve really holds
    assert not os.path.exists(d.sock)  # socket removed on the way out
    assert "Traceback" not in d.stderr()


class NotifyListener:
    """A real AF_UNIX datagram socket standing in for systemd's notify socket."""

    def __init__(self, address: str):
        self.address = address
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + address[1:] if address.startswith("@") else address)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def times(self, key: str) -> list[float]:
        return [t for t, m in self.messages if key in m.split("\n")]

    def first(self, prefix: str) -> str | None:
        for _, m in self.messages:
            for line in m.split("\n"):
                if line.startswith(prefix):
                    return line
        return None


def one_line_exit_2(r: subprocess.CompletedProcess, *needles: str) -> str:
    """A user error as promised: exit 2 and exactly one line on stderr, no traceback."""
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def raw_exchange(path: str, data: bytes, timeout: float = 5.0, want: int | None = None,
                 linger: float = 0.3) -> list[bytes]:
    """Send ``data`` on a fresh connection; the lines received until the daemon closes it,
    ``timeout`` passes, or ``want`` lines have come and ``linger`` more seconds brought no more."""
    buf = bytearray()
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(path)
        s.sendall(data)
        end = time.monotonic() + timeout
        with contextlib.suppress(TimeoutError, ConnectionResetError):
            while time.monotonic() < end:
                if want is not None and buf.count(b"\n") >= want:
                    end = min(end, time.monotonic() + linger)
                s.settimeout(max(0.01, end - time.monotonic()))
                chunk = s.recv(1 << 16)
                if not chunk:
                    break
                buf += chunk
    return bytes(buf).splitlines()
