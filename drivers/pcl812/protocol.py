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
Reply payload: status u8 (0 ok, 1 a poll timed out and the batch stopped there,
2 bad request), then one u16 per READ/POLL result (a poll's 0xffff = timed out).

Anything that fails these checks is :class:`drivers.base.FrameCorrupt`.
"""

from __future__ import annotations

import struct
from binascii import crc32
from collections.abc import Sequence

from drivers.base import FrameCorrupt
from drivers.pcl812.portio import DELAY, POLL, POLL_TIMEOUT, READ, WRITE, Op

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
    for kind, port, a, b in key:
        if kind == WRITE:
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
