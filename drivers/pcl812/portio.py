"""Port I/O for the PCL-812PG: ``inb``/``outb`` plus a batch of one cycle's operations.

A batch is a sequence of ops, each a 4-tuple ``(kind, port, a, b)``:

    (WRITE, port, value, 0)      outb(port, value)
    (READ,  port, 0, 0)          inb(port) -> one result (0..255)
    (POLL,  port, mask, tries)   inb(port) until (value & mask) == 0, at most ``tries``
                                 times -> one result: the tries used (1..tries), or
                                 POLL_TIMEOUT (-1); the rest of the batch is skipped
    (DELAY, 0, microseconds, 0)  a busy wait (the multiplexer settle)

Two compound ops carry a whole register sequence in one op, so that a serial
bridge frame stays small; every executor expands them into exactly the register
accesses the generic ops would make (:func:`execute`):

    (CONVERT, base, sel, tries)  one software-triggered A/D conversion, Comedi's order:
                                 [mode <- 1] [mux <- ch, gain <- g, settle] clear <- 0,
                                 trigger <- 0xff, poll base+5 until DRDY (bit 4) is 0 at
                                 most ``tries`` times, high = inb(base+5), low = inb(base+4)
                                 -> one result: the 12-bit code | min(polls, 14) << 12, or
                                 POLL_TIMEOUT and the rest of the batch is skipped.
                                 ``sel`` (see :func:`convert`): bits 3..0 channel, 6..4 gain
                                 code, bit 7 write mux and gain, bit 8 write mode first,
                                 bits 24..9 the settle in microseconds.
    (DAC, base, channel, code)   D/A ``channel`` (1, 2) <- 12-bit ``code``: low byte, then
                                 the high nibble (the output changes on the high write).

``run(ops)`` executes a batch and returns the results of its READ and POLL ops in
order. ``post(ops)`` may return before the batch has executed (the serial bridge
sends it without waiting); it is executed before any later batch, and a failure
is reported by a later call. Two transports implement this: :class:`DevPort`
(here) and :class:`drivers.pcl812.bridge.SerialBridge`; the register-level
emulator (:mod:`drivers.sim.emulator`) implements it too.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import struct
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

from drivers.base import DeviceMissing, DriverError, PermissionRefused

WRITE, READ, POLL, DELAY, CONVERT, DAC = 1, 2, 3, 4, 5, 6
POLL_TIMEOUT = -1
Op = tuple[int, int, int, int]

# PCL-812PG register offsets from the base address (docs/hardware.md), for the compound ops
AD_LO, AD_HI, CLEAR, GAIN, MUX, MODE, TRIGGER = 4, 5, 8, 9, 10, 11, 12
DA_LO = {1: 4, 2: 6}
DA_HI = {1: 5, 2: 7}
DRDY = 0x10  # offset 5 bit 4: 1 = busy, 0 = conversion done
MODE_SOFT_TRIGGER = 1
SEL_SELECT, SEL_MODE, SETTLE_SHIFT = 0x80, 0x100, 9
CONVERT_POLLS_MAX = 14  # the poll count a CONVERT result carries saturates here (0xffff stays free)


def w(port: int, value: int) -> Op:
    return (WRITE, port, value & 0xFF, 0)


def r(port: int) -> Op:
    return (READ, port, 0, 0)


def poll(port: int, mask: int, tries: int) -> Op:
    return (POLL, port, mask & 0xFF, tries)


def delay(us: float) -> Op:
    return (DELAY, 0, max(0, min(0xFFFF, int(us + 0.999))), 0)


def convert(base: int, channel: int, gain: int, tries: int, settle_us: float = 0.0,
            mode: bool = False, select: bool = True) -> Op:
    """One conversion of ``channel`` at gain code ``gain``, at most ``tries`` DRDY polls.

    ``mode``: write the software-trigger mode first; ``select``: write the multiplexer
    and the gain, then settle ``settle_us`` (rounded up, as :func:`delay`).
    """
    sel = (channel & 0x0F) | (gain & 0x07) << 4
    if select:
        sel |= SEL_SELECT | delay(settle_us)[2] << SETTLE_SHIFT
    if mode:
        sel |= SEL_MODE
    return (CONVERT, base, sel, max(1, min(0xFFFF, tries)))


def dac(base: int, channel: int, code: int) -> Op:
    return (DAC, base, 1 if channel == 1 else 2, code & 0x0FFF)


@runtime_checkable
class PortIO(Protocol):
    def open(self) -> None: ...

    def close(self) -> None: ...

    def inb(self, port: int) -> int: ...

    def outb(self, port: int, value: int) -> None: ...

    def run(self, ops: Sequence[Op]) -> list[int]: ...

    def post(self, ops: Sequence[Op]) -> None: ...

    def stats(self) -> dict[str, Any]: ...


def busy_wait_us(us: int) -> None:
    """Spin for ``us`` microseconds (a sleep would cost a scheduler round trip)."""
    end = time.perf_counter_ns() + us * 1000
    while time.perf_counter_ns() < end:
        pass


def execute(inb: Callable[[int], int], outb: Callable[[int, int], None], ops: Sequence[Op],
            wait_us: Callable[[int], None] = busy_wait_us) -> list[int]:
    """Run a batch against a pair of port functions; shared by every executor."""
    out: list[int] = []
    for kind, port, a, b in ops:
        if kind == WRITE:
            outb(port, a)
        elif kind == READ:
            out.append(inb(port))
        elif kind == POLL:
            for i in range(1, b + 1):
                if not inb(port) & a:
                    out.append(i)
                    break
            else:
                out.append(POLL_TIMEOUT)
                return out  # the card never became ready: the rest is meaningless
        elif kind == CONVERT:
            if a & SEL_MODE:
                outb(port + MODE, MODE_SOFT_TRIGGER)
            if a & SEL_SELECT:
                outb(port + MUX, a & 0x0F)
                outb(port + GAIN, (a >> 4) & 0x07)
                settle = a >> SETTLE_SHIFT
                if settle:
                    wait_us(settle)
            outb(port + CLEAR, 0)
            outb(port + TRIGGER, 0xFF)
            hi_port = port + AD_HI
            polls = 0
            while polls < b:
                polls += 1
                if not inb(hi_port) & DRDY:
                    break
            else:
                out.append(POLL_TIMEOUT)
                return out  # as POLL: the card never became ready
            hi = inb(hi_port)
            lo = inb(port + AD_LO)
            out.append(((hi & 0x0F) << 8 | lo) | min(polls, CONVERT_POLLS_MAX) << 12)
        elif kind == DAC:
            outb(port + DA_LO[a], b & 0xFF)
            outb(port + DA_HI[a], (b >> 8) & 0x0F)
        elif kind == DELAY:
            wait_us(a)
        else:
            raise ValueError(f"unknown port op kind {kind}")
    return out


class DeviceBusy(DeviceMissing):
    """Another process drives the same card (it holds the device's lock)."""

    reason = "device_busy"


_FLOCK = "hhxxxxqqi4x"  # struct flock on Linux (64-bit off_t): type, whence, start, len, pid
CARD_SPAN = 16  # the PCL-812PG's I/O ports: base .. base + 15


def lock_ports(fd: int, device: str, base: int | None, span: int = CARD_SPAN) -> None:
    """An exclusive POSIX record lock on the card's ports in ``device`` (bytes base .. base +
    span - 1 of /dev/port; the whole file when ``base`` is None). Keyed by the device's inode
    and the base address, so it needs no lock folder and holds for every process on the
    machine, whatever its socket; the kernel releases it when the holder dies. POSIX locks
    belong to a process: the daemon opens the device once."""
    start, length = (0, 0) if base is None else (base, span)
    arg = struct.pack(_FLOCK, fcntl.F_WRLCK, os.SEEK_SET, start, length, 0)
    try:
        fcntl.fcntl(fd, fcntl.F_SETLK, arg)
    except OSError as exc:
        if exc.errno not in (errno.EACCES, errno.EAGAIN):
            raise DeviceMissing(f"pendctl: {device}: cannot lock the card's ports "
                                f"({os.strerror(exc.errno or 0)})") from None
        pid = 0
        with contextlib.suppress(OSError):
            pid = struct.unpack(_FLOCK, fcntl.fcntl(fd, fcntl.F_GETLK, arg))[4]
        where = "the whole device" if base is None else f"the card at 0x{base:x}"
        who = f"pid {pid}" if pid > 0 else "another process"
        raise DeviceBusy(f"pendctl: {device}: {where} is in use by {who} (another pendctl daemon, "
                         "bench or safe?); stop it first") from None


def open_error(exc: OSError, device: str, what: str = "port I/O device") -> DriverError:
    """An OSError from opening ``device`` as the typed, one-line driver error."""
    if exc.errno in (errno.EACCES, errno.EPERM):
        return PermissionRefused(
            f"pendctl: {device}: permission refused ({os.strerror(exc.errno)}): port I/O through "
            "/dev/port needs CAP_SYS_RAWIO (run as root, or grant it: setcap cap_sys_rawio+ep), "
            "and a kernel without lockdown")
    if exc.errno in (errno.ENOENT, errno.ENODEV, errno.ENXIO, errno.ENOTDIR):
        return DeviceMissing(f"pendctl: {device}: no such {what} ({os.strerror(exc.errno)}); "
                             "check backend.pcl812.device (for /dev/port: CONFIG_DEVPORT)")
    return DeviceMissing(f"pendctl: {device}: cannot open {what} "
                         f"({os.strerror(exc.errno) if exc.errno else exc})")


class DevPort:
    """``/dev/port``: the file offset is the port; one byte read or written is one inb/outb.

    Opened unbuffered with ``os.open``; ``os.pread(fd, 1, port)`` and
    ``os.pwrite(fd, b, port)``, one syscall per access. A regular file works the
    same way, which is how the tests exercise it. Opening locks the card's ports
    (:func:`lock_ports`): a second process on the same card is refused, naming the pid.
    """

    name = "devport"

    def __init__(self, device: str = "/dev/port", base: int | None = None):
        self.device = device
        self.base = base  # the card's ports are locked (lock_ports); None: the whole device
        self._fd: int | None = None
        self.batches = 0
        self.accesses = 0

    def open(self) -> None:
        if self._fd is not None:
            return
        try:
            self._fd = os.open(self.device, os.O_RDWR | getattr(os, "O_CLOEXEC", 0))
        except IsADirectoryError:
            raise DeviceMissing(f"pendctl: {self.device}: is a directory, expected the port I/O "
                                "device (/dev/port)") from None
        except OSError as exc:
            raise open_error(exc, self.device) from None
        try:
            lock_ports(self._fd, self.device, self.base)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def _need(self) -> int:
        if self._fd is None:
            raise DriverError(f"{self.device}: not open")
        return self._fd

    def inb(self, port: int) -> int:
        self.accesses += 1
        try:
            b = os.pread(self._need(), 1, port)
        except OSError as exc:
            raise DriverError(f"{self.device}: inb(0x{port:x}) failed: {exc.strerror}") from None
        if len(b) != 1:
            raise DriverError(f"{self.device}: inb(0x{port:x}) read nothing (beyond the end?)")
        return b[0]

    def outb(self, port: int, value: int) -> None:
        self.accesses += 1
        try:
            n = os.pwrite(self._need(), bytes((value & 0xFF,)), port)
        except OSError as exc:
            raise DriverError(f"{self.device}: outb(0x{port:x}) failed: {exc.strerror}") from None
        if n != 1:
            raise DriverError(f"{self.device}: outb(0x{port:x}) wrote {n} bytes")

    def run(self, ops: Sequence[Op]) -> list[int]:
        self.batches += 1
        return execute(self.inb, self.outb, ops)

    post = run  # local port I/O: the write has happened when the call returns

    def stats(self) -> dict[str, Any]:
        return {"transport": self.name, "device": self.device, "batches": self.batches,
                "accesses": self.accesses}
