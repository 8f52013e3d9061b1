"""HIL scenario 9: user errors at `pendctl start`: one line, exit 2, and the rig's valve never
leaves the null (simdaq runs alongside and its record says what its D/A received: nothing).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.hil import HIL, ROOT, at_null, hil_run

# mode 0444: O_RDWR is EACCES even for root (as tests/test_drivers_devport.py uses it)
REFUSING = "/proc/sys/kernel/osrelease"


@pytest.fixture
def hil(tmp_path, request):
    with hil_run(tmp_path, request.node, budget_s=60) as h:
        yield h


def _refusing_path() -> str | None:
    if os.geteuid() != 0:
        return None  # the tmp file made unreadable below stands in
    try:
        os.close(os.open(REFUSING, os.O_RDWR))
    except PermissionError:
        return REFUSING
    except OSError:
        return None
    return None


def _case(name: str, tmp, sd_path: str) -> tuple[list[str], str]:
    """--set overrides for the case, and a phrase its one line must carry."""
    if name == "no_such_tty":
        return ["backend.pcl812.device=/dev/pts/nope"], "no such serial device"
    if name == "not_a_tty":
        f = tmp / "not-a-tty"
        f.write_bytes(b"")
        return [f"backend.pcl812.device={f}"], "not a usable serial device"
    if name == "devport_refused":
        path = _refusing_path()
        if path is None:
            if os.geteuid() == 0:
                pytest.skip(f"{REFUSING} opened read-write here: no EACCES source for root")
            f = tmp / "port"
            f.write_bytes(bytes(0x400))
            f.chmod(0)
            path = str(f)
        return ["backend.pcl812.transport=devport", f"backend.pcl812.device={path}"], "CAP_SYS_RAWIO"
    if name == "bridge_silent":
        return [f"backend.pcl812.device={sd_path}"], "null was not confirmed"
    if name == "bad_value":
        return [f"backend.pcl812.device={sd_path}", "limits.stroke=0.3"], "limits.stroke"
    if name == "unknown_key":
        return [f"backend.pcl812.device={sd_path}", "backend.pcl812.baud=9600"], "backend.pcl812.baud"
    raise AssertionError(name)


@pytest.mark.parametrize("name", ["no_such_tty", "not_a_tty", "devport_refused", "bridge_silent",
                                  "bad_value", "unknown_key"])
@pytest.mark.slow
def test_user_error_is_one_line_exit_2_and_the_valve_never_leaves_null(hil, tmp_path, name):
    sd = hil.simdaq(*(["--silence"] if name == "bridge_silent" else []))
    sets, phrase = _case(name, tmp_path, sd.path)
    sets += [f"daemon.socket={tmp_path / 'd.sock'}", f"daemon.flight_recorder_dir={tmp_path / 'fr'}"]
    cmd = [sys.executable, "-m", "pendctl", "start", "--config", str(HIL)]
    for o in sets:
        cmd += ["--set", o]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=ROOT)
    # the daemon's log events are JSON lines on stderr; the error is the one plain line
    plain = []
    for line in r.stderr.splitlines():
        try:
            json.loads(line)
        except ValueError:
            plain.append(line)
    assert r.returncode == 2, r.stderr
    assert len(plain) == 1 and phrase in plain[0], r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "d.sock").exists()
    rec = sd.record()
    if name == "bridge_silent":
        # the daemon sent its null (the first thing it does) and heard nothing back; simdaq
        # dropped the frame unexecuted, so its D/A never moved either
        assert sd.stats()["dropped"] >= 1
    assert rec.doc["dac_writes"] == 0 and at_null(rec.doc["valve_now"])
    assert at_null(rec.doc["valve_min"]) and at_null(rec.doc["valve_max"])
    print(f"{name}: {plain[0]}")
