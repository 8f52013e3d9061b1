"""Shared fixtures: the repository's configs, loaded and validated."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import pytest

from pendctl.config import load_config

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "pendulum.yaml"
LONG_CONFIG = ROOT / "config" / "long-pendulum.yaml"
# The controller before issue 18 made stick compensation and the chatter governor the shipped
# default: plain LQR state feedback. Tests that study that loop (its stick-slip cycle, its chatter,
# the batch engine's mirror of it, an integrator's accuracy under a smooth command) name it.
PLAIN = ("controller.friction_compensation.kind=none", "controller.governor.enabled=false")


@pytest.fixture
def cfg():
    return load_config(CONFIG).config


def load(*overrides: str, path: Path = CONFIG):
    return load_config(path, list(overrides)).config


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A failed HIL test's report carries its processes' logs (tests/hil.py sets ``hil_logs``)."""
    outcome = yield
    rep = outcome.get_result()
    dump = getattr(item, "hil_logs", None)
    if dump is not None and rep.failed:
        rep.sections.append((f"HIL process logs ({rep.when})", dump()))


@pytest.fixture
def simdaq_thread():
    """simdaq's server in a thread, lock-step, on a real pty: (config, SimDaq, pty path)."""
    import threading

    from drivers.sim.simdaq import SimDaq

    cfg = load("backend.kind=pcl812", "backend.pcl812.transport=serial")
    sd = SimDaq(cfg, lockstep=True, watchdog_s=10.0)
    path = sd.open_link()
    th = threading.Thread(target=sd.serve, daemon=True)
    th.start()
    yield cfg, sd, path
    sd.stop = True
    th.join(2)
    sd.close()


def json_line_request(path: str, msg: dict, timeout: float = 10.0) -> dict:
    """One JSON-lines request on a Unix socket (simdaq's control socket); its reply, asserted ok."""
    import json
    import socket

    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(str(path))
        s.sendall(json.dumps(msg).encode() + b"\n")
        buf = bytearray()
        while not buf.endswith(b"\n"):
            chunk = s.recv(1 << 20)
            if not chunk:
                break
            buf += chunk
    out = json.loads(buf)
    assert out.get("ok"), out
    return out


# ---------------------------------------------------------------------------- tiers and workers
# README's test command runs the suite on pytest-xdist workers. A test marked ``serial`` (the
# real-time HIL tests, and the daemon tests that need a real-time daemon not to trip or a CLI to
# answer within its timeout: their bounds are wall clock, and a second CPU-bound worker beside
# them is a load they were not measured under) runs alone: it takes an exclusive lock every
# other test takes shared, so while it runs the other workers wait between two tests. A
# turnstile (the gate) keeps the shared takers from starving it. Without xdist (plain
# `pytest`, the mutation runs) nothing is locked.
def _lock(path: Path, mode: int):
    import fcntl

    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    fcntl.flock(fd, mode)
    return fd


def _unlock(fd: int) -> None:
    import fcntl

    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    import fcntl

    run = getattr(item.config, "workerinput", {}).get("testrunuid")
    if run is None:  # not an xdist worker
        yield
        return
    base = Path(tempfile.gettempdir()) / f"pendctl-pytest-{run}"
    gate = _lock(base.with_suffix(".gate"), fcntl.LOCK_EX)
    if item.get_closest_marker("serial"):
        cores = _lock(base.with_suffix(".cores"), fcntl.LOCK_EX)  # alone: the gate stays shut
        try:
            yield
        finally:
            _unlock(cores)
            _unlock(gate)
        return
    cores = _lock(base.with_suffix(".cores"), fcntl.LOCK_SH)
    _unlock(gate)
    try:
        yield
    finally:
        _unlock(cores)


def pytest_collection_modifyitems(config, items):
    """On workers, the ``slow`` tests first (they are the long ones): no worker is left with a
    minute-long test while the others have finished. The order is the same on every worker
    (xdist requires it); a plain run keeps the files' order."""
    if hasattr(config, "workerinput"):
        items.sort(key=lambda it: it.get_closest_marker("slow") is None)  # stable: files' order kept


def pytest_sessionfinish(session):
    """``PENDCTL_MODULES_LOG=FILE``: append the pendctl and drivers modules this test process
    imported (tools/fast_tier.py checks the fast tier reaches every one)."""
    out = os.environ.get("PENDCTL_MODULES_LOG")
    if not out:
        return
    mods = sorted(m for m in sys.modules if m.split(".")[0] in ("pendctl", "drivers"))
    with open(out, "a") as f:
        f.write("".join(m + "\n" for m in mods))
