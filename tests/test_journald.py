"""Logs under systemd: journald's native protocol received on a real AF_UNIX datagram socket
standing in for /run/systemd/journal/socket, the ``<N>`` priority prefix when that socket
refuses, and a real daemon whose stderr ``$JOURNAL_STREAM`` names (no systemd is booted)."""

from __future__ import annotations

import json
import os
import socket
import struct
import time
from pathlib import Path

import pytest
import structlog

from pendctl.daemon.logs import JOURNAL_SOCKET, LogWriter, get_logger, native_datagram
from tests.daemon_helpers import RELAXED, DaemonProc


def parse_native(data: bytes) -> dict[str, str]:
    """systemd's native protocol, read as journald reads it."""
    out: dict[str, str] = {}
    i = 0
    while i < len(data):
        nl = data.index(b"\n", i)
        line = data[i:nl]
        if b"=" in line:
            key, value = line.split(b"=", 1)
            i = nl + 1
        else:  # KEY\n <u64 le length> value \n
            key = line
            (n,) = struct.unpack("<Q", data[nl + 1:nl + 9])
            value = data[nl + 9:nl + 9 + n]
            assert data[nl + 9 + n:nl + 10 + n] == b"\n"
            i = nl + 10 + n
        out[key.decode()] = value.decode()
    return out


@pytest.fixture
def journal(tmp_path, monkeypatch):
    """A stream $JOURNAL_STREAM names, and a datagram socket bound where journald's would be."""
    stream = open(tmp_path / "stderr", "w")  # noqa: SIM115 - closed below
    st = os.fstat(stream.fileno())
    monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "journal.socket")
    rx.bind(path)
    rx.settimeout(5.0)
    yield stream, rx, path
    rx.close()
    stream.close()
    structlog.reset_defaults()


def _log_three(writer: LogWriter) -> None:
    writer.start()
    log = get_logger()
    log.error("trip", reason="stroke", values={"slider_m": 0.07}, t_s=1.5, valve_v=5.0)
    log.warning("reset_refused", fault="stroke", why="slider at 70 mm\nstill past the stroke")
    log.info("loop_stats", cycles=200, wake_p99_ms=0.1, free=True)
    writer.close()


def test_events_go_to_the_journal_socket_with_priority_and_fields(journal):
    stream, rx, path = journal
    w = LogWriter(stream, journal_socket=path)
    assert w.journal == "native"
    _log_three(w)
    got = [parse_native(rx.recv(65536)) for _ in range(3)]
    trip, refused, stats = got
    assert trip["PRIORITY"] == "3" and refused["PRIORITY"] == "4" and stats["PRIORITY"] == "6"
    assert all(g["SYSLOG_IDENTIFIER"] == "pendctl" for g in got)
    assert trip["PENDCTL_EVENT"] == "trip" and trip["PENDCTL_REASON"] == "stroke"
    assert trip["PENDCTL_T_S"] == "1.5" and "PENDCTL_VALUES" not in trip  # scalars only
    assert stats["PENDCTL_FREE"] == "true"
    assert json.loads(trip["MESSAGE"])["values"] == {"slider_m": 0.07}  # the JSON line as before
    assert refused["PENDCTL_WHY"] == "slider at 70 mm\nstill past the stroke"  # the binary form
    stream.flush()
    assert Path(stream.name).read_text() == ""  # nothing doubled on stderr


def test_a_refusing_journal_socket_falls_back_to_the_priority_prefix(journal, tmp_path):
    stream, _rx, _ = journal
    w = LogWriter(stream, journal_socket=str(tmp_path / "nobody-listens"))
    _log_three(w)
    assert w.journal == "prefix"
    lines = Path(stream.name).read_text().splitlines()
    assert [ln[:3] for ln in lines] == ["<3>", "<4>", "<6>"], lines
    assert json.loads(lines[0][3:])["event"] == "trip"  # journald strips <N>: MESSAGE is the JSON


def test_outside_the_journal_lines_are_plain(tmp_path, monkeypatch):
    monkeypatch.setenv("JOURNAL_STREAM", "1:2")  # another file's
    with open(tmp_path / "stderr", "w") as stream:
        w = LogWriter(stream)
        assert w.journal == ""
        _log_three(w)
    structlog.reset_defaults()
    lines = (tmp_path / "stderr").read_text().splitlines()
    assert len(lines) == 3 and all(ln.startswith("{") for ln in lines)


def test_a_long_value_is_one_datagram_with_its_length():
    data = native_datagram({"MESSAGE": "a\nb", "PRIORITY": "3"})
    assert data == b"MESSAGE\n" + struct.pack("<Q", 3) + b"a\nb\n" + b"PRIORITY=3\n"


@pytest.mark.skipif(os.path.exists(JOURNAL_SOCKET), reason="a journald runs here: the daemon would "
                    "log to it, not to the stderr this test reads")
@pytest.mark.slow
def test_a_daemon_under_journal_stream_prefixes_every_line_with_its_priority(tmp_path):
    """What `journalctl -u pendctl -p warning` selects: here a trip (<3>) and a refused reset (<4>)
    among the info lines (<6>). No journald socket on this machine: the daemon takes the prefix."""
    err = tmp_path / "daemon.stderr"
    err.touch()
    st = os.stat(err)  # DaemonProc reopens it with "w": same file, same inode
    env = {**os.environ, "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
    with DaemonProc(tmp_path, *RELAXED, "limits.stroke=0.06", env=env) as d:
        d.wait_socket()
        d.wait_state("RUNNING")
        d.ask("flick", dw=3.0)
        d.wait_state("FAULT")
        time.sleep(0.5)  # the pendulum lies past the stroke: a reset is refused
        assert not d.ask("reset")["ok"]
        d.ask("stop")
        d.wait(30)
        assert os.stat(err).st_ino == st.st_ino
        lines = err.read_text().splitlines()
    assert lines and all(ln[:1] == "<" and ln[2] == ">" for ln in lines), lines[:5]
    events = [(int(ln[1]), json.loads(ln[3:])["event"]) for ln in lines]
    warning_or_worse = {e for p, e in events if p <= 4}
    assert {"trip", "reset_refused"} <= warning_or_worse, events
    assert (6, "starting") in events and (6, "stopped") in events
    assert "state" not in warning_or_worse  # an ordinary state change is info
