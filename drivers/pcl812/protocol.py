"""The serial bridge's frames: one cycle's register ops in a request, their results in a reply.

Frame (little endian)::

    0      magic 0xA5
    1      type: 0x01 request, 0x02 posted request (the sender does not wait), 0x81 reply
    2..3   sequence number (u16, wraps); a reply carries its request's
    4..5   payload length N (u16, <= MAX_PAYLOAD)
    6      header check: (sum of bytes 1..5) & 0xff ^ 0x5a (resynchronises on a false magic)
    7..    payload, N bytes
    7+N    CRC-32 (zlib/binascii) of bytes 1 .. 6+N, u32

Request payload, ops one after another (kind byte first):
    0x01 write  port u16, value u8
    0x02 read   port u16
    0x03 poll   port u16, mask u8, tries u16     (until inb & mask == 0)
    0x04 delay  microseconds u16
    0x05 convert base u16, tries u16, settle_us u16, count u8, then count x sel u8
                 count bits 6..0 = n (1..127) conversions, bit 7 = write mode <- 1 before the
                 first; sel bits 3..0 channel, 6..4 gain code, bit 7 = write mux and gain and
                 settle first. The bridge expands each into Comedi's register sequence
                 (drivers.pcl812.portio.execute): the card sees exactly the generic ops' accesses.
    0x06 dac    base u16, value u16: bits 11..0 code, bit 12 = channel 2 (else 1); low byte
                 then high nibble
Reply payload: status u8 (0 ok, 1 a poll timed out and the batch stopped there,
2 bad request), then one u16 per READ/POLL/CONVERT result (0xffff = a poll timed out;
a conversion's result is its 12-bit code | min(DRDY polls, 14) << 12).

A steady-state cycle (4 conversions, 1 posted D/A write) is 39 bytes out and 32 back
(:meth:`drivers.pcl812.card.Pcl812Card.cycle_bytes`); at 8N1 that is 0.77 ms at 921600 baud, 6.2 ms at 115200.

Anything that fails these checks is :class:`drivers.base.FrameCorrupt`.
"""

from __future__ import annotations

import struct
from binascii import crc32
from collections.abc import Sequence

from drivers.base import FrameCorrupt
from drivers.pcl812.portio import (
    CONVERT,
    DAC,
    DELAY,
    POLL,
    POLL_TIMEOUT,
    READ,
    SEL_MODE,
    SEL_SELECT,
    SETTLE_SHIFT,
    WRITE,
    Op,
)

MAGIC = 0xA5
REQUEST, POSTED, REPLY = 0x01, 0x02, 0x81
TYPES = frozenset((REQUEST, POSTED, REPLY))
STATUS_OK, STATUS_POLL_TIMEOUT, STATUS_BAD_REQUEST = 0, 1, 2
HEADER = 7
CRC_LEN = 4
OVERHEAD = HEADER + CRC_LEN
MAX_PAYLOAD = 2048

_HDR = struct.Struct("<BBHH")
_CRC = struct.Struct("<I")
_W = struct.Struct("<BHB")
_R = struct.Struct("<BH")
_P = struct.Struct("<BHBH")
_D = struct.Struct("<BH")
_C = struct.Struct("<BHHHB")  # convert run header; the sel bytes follow
_A = struct.Struct("<BHH")  # dac
RUN_MAX = 0x7F


def _hcheck(b: bytes | bytearray, start: int = 0) -> int:
    return ((b[start + 1] + b[start + 2] + b[start + 3] + b[start + 4] + b[start + 5]) & 0xFF) ^ 0x5A


def encode_frame(kind: int, seq: int, payload: bytes) -> bytes:
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes, the limit is {MAX_PAYLOAD}")
    head = _HDR.pack(MAGIC, kind, seq & 0xFFFF, len(payload))
    body = head + bytes((_hcheck(head),)) + payload
    return body + _CRC.pack(crc32(memoryview(body)[1:]))


_op_cache: dict[tuple[Op, ...], bytes] = {}


def encode_ops(ops: Sequence[Op]) -> bytes:
    """The request payload for a batch (memoised: a cycle's batch repeats every cycle)."""
    key = tuple(ops)
    hit = _op_cache.get(key)
    if hit is not None:
        return hit
    parts = []
    i, n = 0, len(key)
    while i < n:
        kind, port, a, b = key[i]
        i += 1
        if kind == CONVERT:
            # consecutive conversions on one card with one poll bound and one settle: one run
            settle = a >> SETTLE_SHIFT if a & SEL_SELECT else None
            sels = [a & 0xFF]
            while i < n and len(sels) < RUN_MAX:
                k2, p2, a2, b2 = key[i]
                if k2 != CONVERT or p2 != port or b2 != b or a2 & SEL_MODE:
                    break
                if a2 & SEL_SELECT:
                    s2 = a2 >> SETTLE_SHIFT
                    if settle is None:
                        settle = s2
                    elif s2 != settle:
                        break
                sels.append(a2 & 0xFF)
                i += 1
            count = len(sels) | (0x80 if a & SEL_MODE else 0)
            parts.append(_C.pack(CONVERT, port, min(b, 0xFFFF), settle or 0, count) + bytes(sels))
        elif kind == DAC:
            parts.append(_A.pack(DAC, port, (b & 0x0FFF) | (0x1000 if a == 2 else 0)))
        elif kind == WRITE:
            parts.append(_W.pack(WRITE, port, a & 0xFF))
        elif kind == READ:
            parts.append(_R.pack(READ, port))
        elif kind == POLL:
            parts.append(_P.pack(POLL, port, a & 0xFF, min(b, 0xFFFF)))
        elif kind == DELAY:
            parts.append(_D.pack(DELAY, min(a, 0xFFFF)))
        else:
            raise ValueError(f"unknown port op kind {kind}")
    out = b"".join(parts)
    if len(_op_cache) < 256:
        _op_cache[key] = out
    return out


_decode_cache: dict[bytes, list[Op]] = {}


def decode_ops(payload: bytes) -> list[Op]:
    """A request payload -> ops; a malformed one is FrameCorrupt (the bridge answers STATUS_BAD_REQUEST)."""
    hit = _decode_cache.get(payload)
    if hit is not None:
        return hit
    ops: list[Op] = []
    i, n = 0, len(payload)
    try:
        while i < n:
            kind = payload[i]
            if kind == WRITE:
                _, port, v = _W.unpack_from(payload, i)
                ops.append((WRITE, port, v, 0))
                i += _W.size
            elif kind == READ:
                _, port = _R.unpack_from(payload, i)
                ops.append((READ, port, 0, 0))
                i += _R.size
            elif kind == POLL:
                _, port, mask, tries = _P.unpack_from(payload, i)
                ops.append((POLL, port, mask, tries))
                i += _P.size
            elif kind == DELAY:
                _, us = _D.unpack_from(payload, i)
                ops.append((DELAY, 0, us, 0))
                i += _D.size
            elif kind == CONVERT:
                _, port, tries, settle, count = _C.unpack_from(payload, i)
                i += _C.size
                m = count & RUN_MAX
                if m == 0 or i + m > n:
                    raise FrameCorrupt(f"bad request: convert op at byte {i - _C.size} "
                                       + ("of no conversions" if m == 0 else "cut short"))
                first = SEL_MODE if count & 0x80 else 0
                for sel in payload[i : i + m]:
                    a = sel | (settle << SETTLE_SHIFT if sel & SEL_SELECT else 0) | first
                    ops.append((CONVERT, port, a, tries))
                    first = 0
                i += m
            elif kind == DAC:
                _, port, v = _A.unpack_from(payload, i)
                if v >> 13:
                    raise FrameCorrupt(f"bad request: dac op at byte {i}: value 0x{v:04x}")
                ops.append((DAC, port, 2 if v & 0x1000 else 1, v & 0x0FFF))
                i += _A.size
            else:
                raise FrameCorrupt(f"bad request: unknown op kind 0x{kind:02x} at byte {i}")
    except struct.error:
        raise FrameCorrupt(f"bad request: op at byte {i} cut short") from None
    if len(_decode_cache) < 256:
        _decode_cache[bytes(payload)] = ops
    return ops


def encode_reply(seq: int, status: int, results: Sequence[int]) -> bytes:
    vals = [0xFFFF if v == POLL_TIMEOUT else v & 0xFFFF for v in results]
    return encode_frame(REPLY, seq, struct.pack(f"<B{len(vals)}H", status, *vals))


def decode_reply(payload: bytes) -> tuple[int, list[int]]:
    if len(payload) < 1 or (len(payload) - 1) % 2:
        raise FrameCorrupt(f"short frame: reply payload of {len(payload)} bytes")
    vals = list(struct.unpack_from(f"<{(len(payload) - 1) // 2}H", payload, 1))
    status = payload[0]
    if status == STATUS_POLL_TIMEOUT and vals and vals[-1] == 0xFFFF:
        vals[-1] = POLL_TIMEOUT
    return status, vals


def request_bytes(ops: Sequence[Op]) -> int:
    """The wire size of the request frame that carries ``ops``."""
    return OVERHEAD + len(encode_ops(ops))


def reply_bytes(results: int) -> int:
    """The wire size of a reply frame with ``results`` values (a posted write's ack: 0)."""
    return OVERHEAD + 1 + 2 * results


def wire_time_s(nbytes: int, baudrate: float, bits_per_byte: int = 10) -> float:
    """Seconds ``nbytes`` take on a UART at ``baudrate`` (8N1: start + 8 data + stop = 10 bits)."""
    return nbytes * bits_per_byte / baudrate


def decode_frame(buf: bytes) -> tuple[int, int, bytes]:
    """One complete frame -> (type, seq, payload); every defect is FrameCorrupt."""
    if len(buf) < OVERHEAD:
        raise FrameCorrupt(f"short frame: {len(buf)} bytes, a frame has at least {OVERHEAD}")
    if buf[0] != MAGIC:
        raise FrameCorrupt(f"bad frame: magic 0x{buf[0]:02x}, expected 0x{MAGIC:02x}")
    _, kind, seq, n = _HDR.unpack_from(buf)
    if buf[6] != _hcheck(buf) or kind not in TYPES or n > MAX_PAYLOAD:
        raise FrameCorrupt("bad frame: header check failed")
    if len(buf) < OVERHEAD + n:
        raise FrameCorrupt(f"short frame: {len(buf)} bytes, the header promises {OVERHEAD + n}")
    if len(buf) > OVERHEAD + n:
        raise FrameCorrupt(f"bad frame: {len(buf) - OVERHEAD - n} bytes after the CRC")
    end = HEADER + n
    (crc,) = _CRC.unpack_from(buf, end)
    if crc != crc32(buf[1:end]):
        raise FrameCorrupt(f"CRC error in frame seq {seq}")
    return kind, seq, bytes(buf[HEADER:end])


class FrameReader:
    """A byte stream -> frames. Hunts for the magic, checks the header, then the CRC.

    :meth:`next_frame` returns a frame, or None until one is complete; a CRC
    failure raises FrameCorrupt after dropping one byte, so the stream
    resynchronises on the next good frame. :attr:`pending` is the number of
    bytes held of an incomplete frame (a timeout with bytes pending is a short frame).
    """

    __slots__ = ("buf", "skipped")

    def __init__(self) -> None:
        self.buf = bytearray()
        self.skipped = 0

    def feed(self, data: bytes) -> None:
        self.buf += data

    @property
    def pending(self) -> int:
        return len(self.buf)

    def clear(self) -> None:
        self.skipped += len(self.buf)
        self.buf.clear()

    def next_frame(self) -> tuple[int, int, bytes] | None:
        buf = self.buf
        while True:
            if not buf:
                return None
            if buf[0] != MAGIC:
                i = buf.find(MAGIC)
                drop = len(buf) if i < 0 else i
                self.skipped += drop
                del buf[:drop]
                continue
            if len(buf) < HEADER:
                return None
            _, kind, seq, n = _HDR.unpack_from(buf)
            if buf[6] != _hcheck(buf) or kind not in TYPES or n > MAX_PAYLOAD:
                self.skipped += 1
                del buf[:1]  # a false magic: look further
                continue
            end = HEADER + n
            if len(buf) < end + CRC_LEN:
                return None
            (crc,) = _CRC.unpack_from(buf, end)
            if crc != crc32(buf[1:end]):
                self.skipped += 1
                del buf[:1]
                raise FrameCorrupt(f"CRC error in a frame with seq {seq}")
            payload = bytes(buf[HEADER:end])
            del buf[: end + CRC_LEN]
            return kind, seq, payload
