"""`pendctl scope` against a real daemon on the simulated rig: a frame rendered headless, the
real window under Xvfb (screenshot of the X display), and the lossy stream it reads."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from pendctl.plotting import STATE_SHADE, TRACE_COLOURS, TRIP_COLOUR
from pendctl.telemetry import NCOLS, unpack_rows
from tests.daemon_helpers import RELAXED, ROOT, DaemonProc, one_line_exit_2, pendctl

FALL = ("limits.stroke=0.06",)  # a 3 rad/s flick runs the slider past 60 mm: a stroke trip


def rgb(colour: str) -> np.ndarray:
    from matplotlib.colors import to_rgb

    return np.array(to_rgb(colour)) * 255


def pixels_near(img: np.ndarray, colour: str, tol: float = 40.0) -> int:
    """How many pixels lie within ``tol`` (RGB distance) of ``colour``."""
    return int((np.linalg.norm(img[..., :3].astype(float) - rgb(colour), axis=-1) < tol).sum())


def traces_drawn(img: np.ndarray) -> dict[str, int]:
    return {name: pixels_near(img, TRACE_COLOURS[name]) for name in ("angle", "slider", "valve")}


def trip_again(d: DaemonProc) -> None:
    """Upright, reset, balance a second, flick: a fresh RUNNING span, a trip and FAULT."""
    if d.status()["state"] == "FAULT":
        assert d.ask("sim_upright")["ok"]
        assert d.ask("reset")["ok"]
    d.wait_state("RUNNING")
    time.sleep(1.0)
    d.ask("flick", dw=3.0)
    d.wait_state("FAULT")


@pytest.fixture(scope="module")
def tripped(tmp_path_factory):
    """A daemon on the simulated rig that can fall (a short stroke limit)."""
    with DaemonProc(tmp_path_factory.mktemp("scope"), *RELAXED, *FALL) as d:
        d.wait_socket()
        trip_again(d)
        yield d


@pytest.mark.slow
@pytest.mark.serial
def test_save_renders_a_frame_with_traces_states_and_the_trip(tripped, tmp_path):
    out = tmp_path / "frame.png"
    trip_again(tripped)
    r = tripped.cli("scope", "--save", str(out), "--duration", "1", "--window", "8")
    assert r.returncode == 0, r.stderr
    assert "saved" in r.stdout and "state FAULT" in r.stdout, r.stdout
    from PIL import Image

    img = np.asarray(Image.open(out).convert("RGB"))
    drawn = traces_drawn(img)
    assert all(n > 150 for n in drawn.values()), drawn  # each trace a line across the plot
    assert pixels_near(img, STATE_SHADE["FAULT"], 8) > 10_000  # the FAULT span shaded
    assert pixels_near(img, STATE_SHADE["RUNNING"], 8) > 1_000  # and the RUNNING one before it
    assert pixels_near(img, TRIP_COLOUR, 30) > 100  # the trip's line and its reason


@pytest.mark.slow
def test_without_a_display_it_says_so_in_one_line(tripped):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = subprocess.run([sys.executable, "-m", "pendctl", "scope", "--socket", tripped.sock],
                       capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    one_line_exit_2(r, "no display", "--save")


@pytest.mark.parametrize("args,needle", [(["--window", "0"], "--window"), (["--window", "nan"], "--window"),
                                         (["--duration", "-1"], "--duration"),
                                         (["--save", "/no/such/folder/f.png"], "--save")])
@pytest.mark.slow
def test_bad_flags_are_one_line(args, needle, tmp_path):
    one_line_exit_2(pendctl("scope", "--socket", str(tmp_path / "s.sock"), *args), needle)


@pytest.mark.slow
def test_no_daemon_is_one_line(tmp_path):
    one_line_exit_2(pendctl("scope", "--socket", str(tmp_path / "s.sock"), "--save", str(tmp_path / "f.png")),
                    "no daemon running")


@pytest.mark.slow
@pytest.mark.serial
def test_the_stream_drops_parts_for_a_client_that_does_not_read(tripped):
    """A client that stops reading loses parts (counted in ``dropped``) and keeps its connection:
    nothing queues in the daemon and nobody waits."""
    before = tripped.status()["socket"]["dropped"]
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # full within a second or two
        s.connect(tripped.sock)
        s.sendall(b'{"cmd": "stream", "history": 0}\n')
        time.sleep(6.0)  # not reading
        s.settimeout(10.0)
        buf = b""
        end = time.monotonic() + 20
        parts: list[dict] = []
        while time.monotonic() < end and not any(p.get("dropped") for p in parts):
            buf += s.recv(1 << 16)
            *lines, buf = buf.split(b"\n")
            parts += [json.loads(x) for x in lines if x]
    assert parts[0]["ok"] and parts[0]["lossy"], parts[0]
    dropped = [p["dropped"] for p in parts[1:] if "dropped" in p]
    assert dropped and dropped[-1] > 0, dropped[-5:]
    for p in parts[1:]:
        assert unpack_rows(p["rows_f8"]).shape[1] == NCOLS
    st = tripped.status()
    assert st["socket"]["dropped"] == before  # lost parts, not a dropped client
    assert st["state"] == "FAULT" and st["loop"]["cycles"] > 0


# ---------------------------------------------------------------------- the real window
@contextlib.contextmanager
def xvfb():
    """Xvfb on a free display (-displayfd: the server picks the number and says it)."""
    r, w = os.pipe()
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    try:
        with os.fdopen(r) as f:
            number = f.readline().strip()
        if not number:
            pytest.skip("Xvfb did not start")
        yield f":{number}"
    finally:
        proc.terminate()
        proc.wait(10)


def _gui_reason() -> str:
    if shutil.which("Xvfb") is None:
        return "Xvfb is not installed (apt-get install xvfb; .ci/run installs it as root)"
    try:
        import tkinter  # noqa: F401
    except ImportError:
        return "this Python has no tkinter (python3-tk) for matplotlib's TkAgg window"
    from PIL import features

    if not features.check("xcb"):
        return "Pillow was built without XCB: ImageGrab cannot read the X display"
    return ""


@pytest.mark.skipif(bool(_gui_reason()), reason=_gui_reason() or "-")
@pytest.mark.serial
@pytest.mark.slow
def test_the_window_under_xvfb_draws_the_traces(tripped, tmp_path):
    from PIL import ImageGrab

    with xvfb() as display:
        env = {**os.environ, "DISPLAY": display}
        env.pop("MPLBACKEND", None)
        p = subprocess.Popen([sys.executable, "-m", "pendctl", "scope", "--socket", tripped.sock,
                              "--duration", "30", "--window", "6"], cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            def look(until) -> np.ndarray:
                end = time.monotonic() + 20
                while True:
                    time.sleep(0.5)
                    shot = ImageGrab.grab(xdisplay=display)
                    shot.save(tmp_path / "screen.png")
                    img = np.asarray(shot.convert("RGB"))
                    if until(img) or time.monotonic() > end or p.poll() is not None:
                        return img

            img = look(lambda im: all(n > 150 for n in traces_drawn(im).values()))
            drawn = traces_drawn(img)
            assert all(n > 150 for n in drawn.values()), (drawn, tmp_path / "screen.png")
            trip_again(tripped)  # a trip while the window is open: marked as it happens
            img = look(lambda im: pixels_near(im, TRIP_COLOUR, 30) > 100)
            drawn = traces_drawn(img)
            assert p.poll() is None, p.communicate()
            assert all(n > 150 for n in drawn.values()), (drawn, tmp_path / "screen.png")
            assert pixels_near(img, STATE_SHADE["FAULT"], 8) > 10_000
            assert pixels_near(img, TRIP_COLOUR, 30) > 100
        finally:
            p.terminate()
            _, err = p.communicate(20)
        assert "Traceback" not in err, err


@pytest.mark.skipif(bool(_gui_reason()), reason=_gui_reason() or "-")
@pytest.mark.slow
def test_an_empty_x_screen_has_none_of_the_trace_colours():
    """What the window test rests on: the colours it counts come from the scope, not the screen."""
    from PIL import ImageGrab

    with xvfb() as display:
        img = np.asarray(ImageGrab.grab(xdisplay=display).convert("RGB"))
    assert max(traces_drawn(img).values()) == 0
    assert pixels_near(img, TRIP_COLOUR, 30) == 0
