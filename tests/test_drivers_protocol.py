"""Bridge frames, and the pyserial transport over a real pseudo-terminal.

The peer on the other end of the pty is either a scripted one (it answers each
request with a crafted frame: a wrong CRC, a wrong sequence number, half a
frame, nothing) or the real simdaq server running in a thread.
"""

from __future__ import annotations

import contextlib
import os
import select
import struct
import threading
import time
import tty

import pytest

from drivers.base import DeviceMissing, FrameCorrupt, LinkLost, LinkTimeout
from drivers.pcl812.bridge import SerialBridge
from drivers.pcl812.card import Pcl812Card
from drivers.pcl812.portio import POLL_TIMEOUT, delay, poll, r, w
from drivers.pcl812.protocol import (
    OVERHEAD,
    POSTED,
    REPLY,
    REQUEST,
    FrameReader,
    decode_frame,
    decode_ops,
    decode_reply,
    encode_frame,
    encode_ops,
    encode_reply,
)

OPS = [w(0x22B, 1), w(0x22A, 3), delay(2), w(0x228, 0), w(0x22C, 0xFF), poll(0x225, 0x10, 200),
       r(0x225), r(0x224)]


# ----------------------------------------------------------------------------- frames
def test_ops_round_trip():
    assert decode_ops(encode_ops(OPS)) == OPS


def test_frame_round_trip_and_reply():
    f = encode_frame(REQUEST, 0x1234, encode_ops(OPS))
    kind, seq, payload = decode_frame(f)
    assert (kind, seq, decode_ops(payload)) == (REQUEST, 0x1234, OPS)
    kind, seq, payload = decode_frame(encode_reply(7, 1, [3, 0x18, POLL_TIMEOUT]))
    assert kind == REPLY and seq == 7
    assert decode_reply(payload) == (1, [3, 0x18, POLL_TIMEOUT])


def test_crc_error_is_frame_corrupt():
    f = bytearray(encode_frame(REQUEST, 1, encode_ops(OPS)))
    f[10] ^= 0x01
    with pytest.raises(FrameCorrupt, match="CRC"):
        decode_frame(bytes(f))


def test_short_frame_is_frame_corrupt():
    f = encode_frame(REQUEST, 1, encode_ops(OPS))
    with pytest.raises(FrameCorrupt, match="short"):
        decode_frame(f[:-3])
    with pytest.raises(FrameCorrupt, match="short"):
        decode_frame(f[: OVERHEAD - 1])
    with pytest.raises(FrameCorrupt, match="short"):
        decode_reply(b"")


def test_malformed_request_payload():
    with pytest.raises(FrameCorrupt, match="unknown op"):
        decode_ops(b"\x09\x00\x00")
    with pytest.raises(FrameCorrupt, match="cut short"):
        decode_ops(b"\x01\x20")


def test_reader_resynchronises_after_garbage_and_a_crc_error():
    good = encode_frame(REPLY, 5, b"\x00")
    bad = bytearray(encode_frame(REPLY, 4, b"\x00\x01\x02"))
    bad[-1] ^= 0xFF
    rd = FrameReader()
    stream = b"\xa5\x00junk\xa5" + bytes(bad) + good
    for i in range(len(stream)):  # byte by byte, as a slow link delivers it
        rd.feed(stream[i : i + 1])
    frames, errors = [], 0
    while True:
        try:
            f = rd.next_frame()
        except FrameCorrupt:
            errors += 1
            continue
        if f is None:
            break
        frames.append(f)
    assert errors == 1
    assert frames == [(REPLY, 5, b"\x00")]
    assert rd.pending == 0


# ----------------------------------------------------------------------------- scripted pty peer
class ScriptedPeer:
    """Reads requests from a pty master; answers each with ``script(kind, seq, payload)`` bytes."""

    def __init__(self, script):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.script = script
        self.stop = False
        self.seen: list[tuple[int, int]] = []
        self.th = threading.Thread(target=self._loop, daemon=True)
        self.th.start()

    def _loop(self):
        rd = FrameReader()
        while not self.stop:
            if not select.select([self.master], [], [], 0.01)[0]:
                continue
            try:
                rd.feed(os.read(self.master, 4096))
            except OSError:
                return
            while (f := rd.next_frame()) is not None:
                self.seen.append((f[0], f[1]))
                out = self.script(*f)
                if out:
                    os.write(self.master, out)

    def close(self):
        self.stop = True
        self.th.join(2)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


@pytest.fixture
def peer():
    made = []

    def start(script):
        p = ScriptedPeer(script)
        made.append(p)
        return p

    yield start
    for p in made:
        p.close()


def bridge(path, timeout=0.1):
    b = SerialBridge(path, 115200, timeout)
    b.open()
    return b


def test_good_reply_over_a_real_pty(peer):
    p = peer(lambda kind, seq, payload: encode_reply(seq, 0, [3, 0x08, 0x00]))
    b = bridge(p.path)
    assert b.run(OPS) == [3, 0x08, 0x00]
    assert b.stats()["round_trips"] == 1
    b.close()


def test_crc_error_over_the_pty(peer):
    def script(kind, seq, payload):
        f = bytearray(encode_reply(seq, 0, [1]))
        f[-2] ^= 0x55
        return bytes(f)

    b = bridge(peer(script).path)
    with pytest.raises(FrameCorrupt, match="CRC"):
        b.run([r(0x225)])
    assert b.stats()["corrupt"] == 1


def test_wrong_sequence_over_the_pty(peer):
    b = bridge(peer(lambda kind, seq, payload: encode_reply(seq + 100, 0, [1])).path)
    with pytest.raises(FrameCorrupt, match="out of sequence"):
        b.run([r(0x225)])
    assert b.stats()["out_of_sequence"] == 1


def test_short_reply_over_the_pty(peer):
    b = bridge(peer(lambda kind, seq, payload: encode_reply(seq, 0, [1, 2, 3])[:9]).path, 0.3)
    with pytest.raises(FrameCorrupt, match="short frame"):
        b.run([r(0x225)])
    assert b.stats()["short"] == 1


def test_no_reply_is_a_link_timeout_and_the_late_one_is_skipped(peer):
    held = []

    first = []

    def script(kind, seq, payload):
        if not first:
            first.append(seq)
            held.append(encode_reply(seq, 0, [0xEE]))
            return None
        return b"".join(held) + encode_reply(seq, 0, [0x42])  # the late reply first

    b = bridge(peer(script).path, 0.3)
    t0 = time.monotonic()
    with pytest.raises(LinkTimeout):
        b.run([r(0x225)])
    assert time.monotonic() - t0 < 2.0  # bounded (loosely: this VM stalls)
    assert b.run([r(0x225)]) == [0x42]
    s = b.stats()
    assert s["timeouts"] == 1 and s["late"] == 1


class StalledBridge(SerialBridge):
    """Descheduled right after sending, past its deadline (a VM stall, a SIGSTOP)."""

    def _send(self, *args, **kwargs):
        super()._send(*args, **kwargs)
        time.sleep(0.1)


def test_a_reply_waiting_in_the_buffer_after_a_stall_is_not_a_timeout(peer):
    p = peer(lambda kind, seq, payload: encode_reply(seq, 0, [0x42]))
    b = StalledBridge(p.path, 115200, 0.02)  # the 100 ms stall is past the 20 ms deadline
    b.open()
    assert b.run([r(0x225)]) == [0x42]
    assert b.stats()["timeouts"] == 0
    b.close()


def test_posted_write_ack_is_collected_with_the_next_request(peer):
    p = peer(lambda kind, seq, payload: encode_reply(seq, 0, [] if kind == POSTED else [9]))
    b = bridge(p.path)
    b.post([w(0x224, 0), w(0x225, 8)])
    assert b.run([r(0x225)]) == [9]
    s = b.stats()
    assert (s["posted"], s["acks"], s["round_trips"]) == (1, 1, 1)
    assert [k for k, _ in p.seen] == [POSTED, REQUEST]


def test_a_posted_write_never_acknowledged_is_reported(peer):
    b = bridge(peer(lambda kind, seq, payload: None if kind == POSTED else
                    encode_reply(seq, 0, [9])).path)
    b.post([w(0x224, 0), w(0x225, 8)])
    with pytest.raises(FrameCorrupt, match="not acknowledged"):
        b.run([r(0x225)])
    assert b.run([r(0x225)]) == [9]  # and the link carries on


def test_an_echoing_tty_is_named(peer):
    p = peer(lambda kind, seq, payload: encode_frame(kind, seq, payload))
    b = bridge(p.path)
    with pytest.raises(FrameCorrupt, match="echoing"):
        b.run([r(0x225)])


def test_link_lost_when_the_other_side_goes(peer):
    p = peer(lambda kind, seq, payload: None)
    b = bridge(p.path, 1.0)
    p.close()  # master and our slave fd closed: the tty hangs up
    t0 = time.monotonic()
    with pytest.raises(LinkLost):
        b.run([r(0x225)])
    assert time.monotonic() - t0 < 2.0


def test_missing_tty_is_device_missing():
    b = SerialBridge("/dev/pts/does-not-exist")
    with pytest.raises(DeviceMissing, match="no such serial device"):
        b.open()


def test_a_regular_file_is_not_a_serial_device(tmp_path):
    f = tmp_path / "notatty"
    f.write_bytes(b"")
    with pytest.raises(DeviceMissing, match=r"not a usable serial device|cannot open"):
        SerialBridge(str(f)).open()


# ----------------------------------------------------------------------------- the real server


def test_card_round_trip_through_simdaq_on_a_pty(simdaq_thread):
    cfg, sd, path = simdaq_thread
    card = Pcl812Card(cfg, SerialBridge(path, 115200, 0.2))
    card.open()
    v = card.read()
    assert v[2] == pytest.approx(2.2, abs=0.02) and v[3] == pytest.approx(2.2, abs=0.02)
    for _ in range(20):
        card.read()
        card.write(6.0)
    card.read()  # collects the last posted write's ack (the bridge answers in order)
    s = card.stats()
    assert s["round_trips"] == 1 + 22  # open's null, then exactly one per read; writes are posted
    assert s["acks"] == 20 and s["posted"] == 20 and s["corrupt"] == 0
    assert sd.emu.valve_volts() == pytest.approx(6.0, abs=0.003)
    assert sd.rig.t == pytest.approx(21 / cfg.controller.rate_hz)  # lock-step: one period per read
    card.close()
    assert sd.emu.valve_volts() == pytest.approx(5.0, abs=0.003)


def test_corrupt_reply_from_simdaq_then_recovery(simdaq_thread):
    cfg, sd, path = simdaq_thread
    card = Pcl812Card(cfg, SerialBridge(path, 115200, 0.2))
    card.open()
    sd.command({"cmd": "corrupt", "count": 1})
    with pytest.raises(FrameCorrupt):
        card.read()
    card.read()
    assert card.stats()["corrupt"] == 1
    card.close()


def test_wire_format_is_little_endian():
    f = encode_frame(REQUEST, 0x0102, b"\x02\x25\x02")
    assert f[0] == 0xA5 and f[1] == REQUEST and f[2:4] == b"\x02\x01"
    assert struct.unpack_from("<H", f, 4)[0] == 3
