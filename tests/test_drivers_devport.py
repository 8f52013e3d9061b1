"""The /dev/port transport, against a regular file standing in for /dev/port.

A regular file has exactly /dev/port's addressing (one byte at offset = port),
so the byte layout the driver produces is checked for real; what a file cannot
show is a card's behaviour (DRDY, double buffering): the emulator tests do that.

Permission refusal: /dev/port refuses an open without CAP_SYS_RAWIO with EPERM.
We cannot drop that capability here, so the mapping is exercised with a real
EACCES from the kernel: a read-only sysctl file opened for writing is refused
even to root (sysctl checks its own mode bits), and for a non-root user a
chmod 000 file is refused too. Both reach the same errno branch the CAP_SYS_RAWIO
refusal takes; EPERM itself is checked through the mapping function.
"""

from __future__ import annotations

import errno
import os

import pytest

from drivers.base import ConversionTimeout, DeviceMissing, PermissionRefused
from drivers.factory import make_backend
from drivers.pcl812.card import Pcl812Card
from drivers.pcl812.portio import DevPort, open_error, poll, r, w
from pendctl.cli.main import main
from pendctl.model.quantise import dac_code
from tests.conftest import CONFIG, load

BASE = 0x220
REFUSING = "/proc/sys/kernel/osrelease"  # mode 0444: O_RDWR is EACCES, for root too


@pytest.fixture
def port_file(tmp_path):
    p = tmp_path / "port"
    p.write_bytes(bytes(0x400))
    return p


def devport_cfg(path, *extra):
    return load("backend.kind=pcl812", "backend.pcl812.transport=devport",
                f"backend.pcl812.device={path}", *extra)


def test_one_byte_at_offset_port(port_file):
    io = DevPort(str(port_file))
    io.open()
    io.outb(0x22B, 0x01)
    io.outb(0x3FF, 0xAB)
    assert io.inb(0x22B) == 1
    data = port_file.read_bytes()
    assert data[0x22B] == 1 and data[0x3FF] == 0xAB
    assert sum(data) == 1 + 0xAB  # nothing else touched
    assert io.run([w(0x100, 7), r(0x100), poll(0x100, 0x08, 3)]) == [7, 1]
    assert io.run([poll(0x100, 0x04, 3), r(0x100)]) == [-1]  # bit 2 of 7 never clears
    io.close()


def test_card_over_the_port_file(port_file):
    cfg = devport_cfg(port_file)
    card = make_backend(cfg)
    assert isinstance(card, Pcl812Card) and isinstance(card.io, DevPort)
    card.open()
    null = dac_code(5.0, 0.0, 10.0, 12)
    data = port_file.read_bytes()
    assert (data[BASE + 4], data[BASE + 5]) == (null & 0xFF, null >> 8)
    # a file is not a card: offset 5 still holds the D/A high nibble (bit 4 clear, "ready"),
    # so the A/D reads back that byte pair as a code
    v = card.read()
    assert v[0] == pytest.approx((null - 2048) * 10.0 / 4096 - 0.0, abs=1e-9)
    data = port_file.read_bytes()
    assert data[BASE + 11] == 1  # software trigger mode
    assert data[BASE + 10] == 3 and data[BASE + 9] == 0  # last channel muxed, gain 0
    assert data[BASE + 12] == 0xFF and data[BASE + 8] == 0
    card.write(10.0)
    data = port_file.read_bytes()
    assert (data[BASE + 4], data[BASE + 5]) == (0xFF, 0x0F)
    card.close()
    data = port_file.read_bytes()
    assert (data[BASE + 4], data[BASE + 5]) == (null & 0xFF, null >> 8)


def test_busy_drdy_in_the_file_times_out(port_file):
    cfg = devport_cfg(port_file, "backend.pcl812.drdy_poll_max=5", "backend.pcl812.dac_channel=2")
    card = make_backend(cfg)
    card.open()
    fd = os.open(port_file, os.O_RDWR)
    os.pwrite(fd, bytes((0x1F,)), BASE + 5)
    os.close(fd)
    with pytest.raises(ConversionTimeout):
        card.read()
    assert card.io.stats()["accesses"] < 40  # bounded: a handful of writes and 5 polls
    card.close()


def test_missing_device():
    io = DevPort("/nonexistent/port")
    with pytest.raises(DeviceMissing, match="/nonexistent/port: no such"):
        io.open()


def test_directory_is_not_a_device(tmp_path):
    with pytest.raises(DeviceMissing, match="is a directory"):
        DevPort(str(tmp_path)).open()


def test_eacces_from_the_kernel_is_permission_refused(tmp_path):
    if os.geteuid() == 0:
        path = REFUSING
        try:
            os.close(os.open(path, os.O_RDWR))
            pytest.skip(f"{path} opened read-write here: no EACCES source for root")
        except PermissionError:
            pass
        except OSError as exc:  # e.g. a read-only /proc/sys in a container: EROFS
            pytest.skip(f"{path}: {exc}")
    else:
        f = tmp_path / "port"
        f.write_bytes(bytes(16))
        f.chmod(0)
        path = str(f)
    with pytest.raises(PermissionRefused) as ei:
        DevPort(path).open()
    msg = str(ei.value)
    assert path in msg and "CAP_SYS_RAWIO" in msg and "\n" not in msg


def test_eperm_maps_to_permission_refused_too():
    exc = open_error(OSError(errno.EPERM, "Operation not permitted"), "/dev/port")
    assert isinstance(exc, PermissionRefused) and "CAP_SYS_RAWIO" in str(exc)
    assert isinstance(open_error(OSError(errno.ENOENT, "x"), "/dev/port"), DeviceMissing)


def test_cli_safe_on_a_refused_port_is_one_line_exit_2(capsys):
    if os.geteuid() != 0:
        pytest.skip("the refusing path used here is only refused for writing; see the test above")
    rc = main(["safe", "--config", str(CONFIG), "--set", "backend.kind=pcl812",
               "--set", f"backend.pcl812.device={REFUSING}"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "CAP_SYS_RAWIO" in err and REFUSING in err


def test_cli_safe_on_the_port_file(capsys, port_file):
    rc = main(["safe", "--config", str(CONFIG), "--set", "backend.kind=pcl812",
               "--set", f"backend.pcl812.device={port_file}"])
    assert rc == 0
    assert "valve at null (5 V)" in capsys.readouterr().out
    data = port_file.read_bytes()
    null = dac_code(5.0, 0.0, 10.0, 12)
    assert (data[BASE + 4], data[BASE + 5]) == (null & 0xFF, null >> 8)
