"""The systemd unit: `systemd-analyze verify` passes and `security --offline=true` rates it <= 2.0."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from tests.test_install import installed_copy, unit_keys

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed")


@needs_analyze
def test_systemd_analyze_verify(tmp_path):
    r = subprocess.run([ANALYZE, "verify", str(installed_copy(tmp_path))], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "pendctl.service" not in r.stderr, r.stderr  # no warnings about our unit


@needs_analyze
def test_systemd_analyze_security_offline_at_most_2(tmp_path):
    r = subprocess.run([ANALYZE, "security", "--offline=true", str(installed_copy(tmp_path))],
                       capture_output=True, text=True, timeout=120)
    if "--offline" in r.stderr and "unrecognized" in r.stderr:
        pytest.skip(f"this systemd-analyze has no --offline: {r.stderr.strip()}")
    m = re.search(r"Overall exposure level for pendctl\.service: (\d+\.\d+)", r.stdout)
    assert m, r.stdout[-2000:] + r.stderr
    level = float(m.group(1))
    print(f"systemd-analyze security --offline=true: exposure {level}")
    assert level <= 2.0


def test_unit_says_what_the_issue_asks():
    keys = unit_keys()
    assert keys["Type"] == ["notify"]
    assert keys["ExecStart"][0].endswith("pendctl start --config /etc/pendctl/pendctl.yaml")
    assert "pendctl stop" in keys["ExecStop"][0]
    assert "pendctl safe" in keys["ExecStopPost"][0]
    assert keys["Restart"] == ["on-failure"] and "StartLimitBurst" in keys
    assert keys["RuntimeDirectory"] == ["pendctl"] and keys["PrivateNetwork"] == ["yes"]
    caps = set(keys["CapabilityBoundingSet"][0].split())
    assert caps == set(keys["AmbientCapabilities"][0].split()) == {"CAP_SYS_RAWIO", "CAP_SYS_NICE",
                                                                   "CAP_IPC_LOCK"}
    assert keys["DevicePolicy"] == ["closed"] and any("/dev/port" in v for v in keys["DeviceAllow"])
    assert "WatchdogSec" in keys and "RestrictRealtime" not in keys  # the loop needs SCHED_FIFO


def test_the_daemon_does_not_load_scipy_modules_it_never_uses():
    """scipy.optimize, scipy.signal and friends cost the daemon ~45 MB it locks in memory
    (mlockall) and never uses: the start path (config, preflight, the daemon, the sim rig) must
    not import them. A fresh interpreter, so other tests' imports do not count."""
    import sys
    from pathlib import Path

    code = (
        "import sys\n"
        "from pendctl.config import load_config\n"
        "from pendctl.preflight import preflight\n"
        "from pendctl.daemon.supervisor import Daemon\n"
        "from drivers.factory import make_backend\n"
        "lc = load_config('config/pendulum.yaml')\n"
        "preflight(lc, host=False)\n"
        "make_backend(lc.config)\n"
        "print(' '.join(sorted(m for m in sys.modules if m.startswith('scipy.'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parent.parent, check=True).stdout.split()
    heavy = [m for m in out if m.split(".")[1] in ("optimize", "signal", "stats", "integrate",
                                                   "interpolate", "sparse", "spatial", "ndimage")]
    assert not heavy, heavy


@pytest.mark.slow
def test_the_lazy_fit_is_the_function_whichever_import_came_first():
    """The lazy names of pendctl.model must not be shadowed by a submodule of the same name
    (CI once found ``from pendctl.model import fit_first_order`` handing back a module)."""
    import sys
    from pathlib import Path

    code = (
        "import pendctl.model.pneumatic_response\n"
        "from pendctl.model import FirstOrderFit, fit_first_order\n"
        "assert callable(fit_first_order) and isinstance(FirstOrderFit, type), fit_first_order\n"
    )
    subprocess.run([sys.executable, "-c", code], timeout=120, check=True,
                   cwd=Path(__file__).resolve().parent.parent)
