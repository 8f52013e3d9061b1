"""Shared fixtures: the repository's configs, loaded and validated."""

from __future__ import annotations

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
