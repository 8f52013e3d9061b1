"""The PCL-812PG at register level, as Comedi's ``pcl812`` driver drives it.

A/D, per channel (software trigger, polled):
    mode <- 1 (software trigger)            only when not already set
    mux  <- channel, gain <- code, settle   only when the channel or gain changed
    clear (offset 8) <- 0
    trigger (offset 12) <- 0xff
    poll offset 5 until bit 4 (DRDY, active low) is 0, at most ``drdy_poll_max`` times
    high = inb(5); low = inb(4)             reading the low byte sets DRDY busy again
    code = ((high & 0x0f) << 8) | low       offset binary: 0 = -FS, 2048 = 0 V
D/A: low byte, then high nibble (the output changes on the high write), straight binary.

All four channels are one batch (one round trip over the serial bridge); the D/A
write is a posted batch. The valve null is written on :meth:`open` before any
read, and on :meth:`safe` and :meth:`close`: 0 V is full flow on this valve.

The cycle's batches use the compound ops (``convert``, ``dac``: one op per
conversion or D/A write, a few bytes on the wire) that every executor expands
into exactly the register sequence above; :meth:`ad_ops` and :meth:`da_ops` are
the same sequences as generic register ops. Over a serial bridge :meth:`open`
checks that a cycle's frames fit in ``LINK_BUDGET`` of the control period at
``backend.pcl812.baudrate`` (``backend.pcl812.check_baud``), and refuses to run if not.
"""

from __future__ import annotations

import math
from typing import Any

from drivers.base import ConversionTimeout, DriverError, LinkTooSlow
from drivers.pcl812.portio import (  # the register offsets from the base address (docs/hardware.md)
    AD_HI,
    AD_LO,
    CLEAR,
    DA_HI,
    DA_LO,
    DRDY,
    GAIN,
    MODE,
    MODE_SOFT_TRIGGER,
    MUX,
    POLL_TIMEOUT,
    TRIGGER,
    Op,
    PortIO,
    convert,
    dac,
    delay,
    poll,
    r,
    w,
)
from drivers.pcl812.protocol import reply_bytes, request_bytes, wire_time_s
from pendctl.config import CHANNELS, Config
from pendctl.model.quantise import adc_volts, dac_code, dac_volts

LINK_BUDGET = 0.5  # a cycle's frames may take at most this fraction of the control period on the wire
STANDARD_BAUDS = (230400, 460800, 921600, 1000000, 1500000, 2000000, 3000000, 4000000)


class Pcl812Card:
    """The DAQ contract on a PCL-812PG reached through a :class:`PortIO`."""

    name = "pcl812"

    def __init__(self, cfg: Config, io: PortIO):
        p = cfg.backend.pcl812
        self.io = io
        self.simulated = bool(getattr(io, "simulated", False))
        self.base = p.base_address
        self.gain_code = p.adc_gain_code
        self.poll_max = p.drdy_poll_max
        self.settle_us = p.settle_us
        self.dac_channel = p.dac_channel
        self.check_baud = p.check_baud
        self.period = 1.0 / cfg.controller.rate_hz
        self.link_check = "not a serial link"
        s = cfg.sensors
        self.channels = tuple(getattr(s, n).channel for n in CHANNELS)
        self.fs = s.adc_range / (1 << p.adc_gain_code)
        self.adc_bits = s.adc_bits
        v = cfg.valve
        self.null = v.null_voltage
        self._vlo, self._vhi = v.min_voltage, v.max_voltage
        self._dac = (v.dac_min, v.dac_max, v.dac_bits)
        self.adc_mask = (1 << self.adc_bits) - 1
        self._mode: int | None = None  # what the card's registers hold, None = unknown
        self._mux: int | None = None
        self._gain: int | None = None
        self.is_open = False
        self.reads = self.writes = self.timeouts = 0
        self.max_polls = 0  # most DRDY polls a conversion took (saturates at 14)
        self.last_code = dac_code(self.null, *self._dac)

    # ----------------------------------------------------------------- op lists
    def ad_ops(self, channel: int) -> list[Op]:
        """One software-triggered conversion; updates the register cache it assumes."""
        b = self.base
        ops: list[Op] = []
        if self._mode != MODE_SOFT_TRIGGER:
            ops.append(w(b + MODE, MODE_SOFT_TRIGGER))
            self._mode = MODE_SOFT_TRIGGER
        if channel != self._mux or self.gain_code != self._gain:
            ops.append(w(b + MUX, channel & 0x0F))
            ops.append(w(b + GAIN, self.gain_code))
            if self.settle_us > 0:
                ops.append(delay(self.settle_us))
            self._mux, self._gain = channel, self.gain_code
        ops += (w(b + CLEAR, 0), w(b + TRIGGER, 0xFF), poll(b + AD_HI, DRDY, self.poll_max),
                r(b + AD_HI), r(b + AD_LO))
        return ops

    def da_ops(self, code: int) -> list[Op]:
        b = self.base
        return [w(b + DA_LO[self.dac_channel], code & 0xFF),
                w(b + DA_HI[self.dac_channel], (code >> 8) & 0x0F)]

    def convert_op(self, channel: int) -> Op:
        """The compound form of :meth:`ad_ops` (the same register accesses, one op)."""
        mode = self._mode != MODE_SOFT_TRIGGER
        select = channel != self._mux or self.gain_code != self._gain
        self._mode, self._mux, self._gain = MODE_SOFT_TRIGGER, channel, self.gain_code
        return convert(self.base, channel, self.gain_code, self.poll_max, self.settle_us, mode, select)

    def read_ops(self) -> list[Op]:
        """One cycle's A/D batch: a conversion per channel."""
        return [self.convert_op(ch) for ch in self.channels]

    def write_ops(self, code: int) -> list[Op]:
        """The compound form of :meth:`da_ops`."""
        return [dac(self.base, self.dac_channel, code)]

    # ----------------------------------------------------------------- link budget
    def cycle_bytes(self) -> tuple[int, int]:
        """(out, back) bytes of a steady-state cycle over the serial bridge: the A/D request
        and the posted D/A write; their replies (the posted write's is an empty ack)."""
        saved = self._mode, self._mux, self._gain
        self._mode, self._mux, self._gain = MODE_SOFT_TRIGGER, self.channels[-1], self.gain_code
        try:
            ops = self.read_ops()
        finally:
            self._mode, self._mux, self._gain = saved
        out = request_bytes(ops) + request_bytes(self.write_ops(0))
        return out, reply_bytes(len(ops)) + reply_bytes(0)

    def link_budget(self, baudrate: float) -> dict[str, Any]:
        out, back = self.cycle_bytes()
        wire = wire_time_s(out + back, baudrate)
        need = wire_time_s(out + back, 1.0) / (LINK_BUDGET * self.period)
        return {"bytes_out": out, "bytes_back": back, "wire_ms": wire * 1e3,
                "budget_ms": LINK_BUDGET * self.period * 1e3, "fits": wire <= LINK_BUDGET * self.period,
                "baud_needed": math.ceil(need)}

    def _check_link(self) -> None:
        """Over a serial bridge: refuse a baud rate at which a cycle's frames cannot keep up."""
        baud = getattr(self.io, "baudrate", None)
        if baud is None:
            return
        why = None
        if self.check_baud == "auto":
            ignores = getattr(self.io, "ignores_baud", None)
            why = ignores() if ignores is not None else None
        elif not self.check_baud:
            why = "backend.pcl812.check_baud is false"
        b = self.link_budget(baud)
        if why:
            self.link_check = f"skipped: {why}"
            return
        if b["fits"]:
            self.link_check = f"ok: {b['wire_ms']:.2f} ms of {b['budget_ms']:.2f} ms"
            return
        rate = next((s for s in STANDARD_BAUDS if s >= b["baud_needed"]), b["baud_needed"])
        self.link_check = "too slow"
        raise LinkTooSlow(
            f"pendctl: backend.pcl812.baudrate: {baud} baud is too slow for {self.io.device}: a cycle "
            f"is {b['bytes_out']} bytes out and {b['bytes_back']} back, {b['wire_ms']:.2f} ms on the "
            f"wire (8N1), over {b['budget_ms']:g} ms ({LINK_BUDGET:g} of the {self.period * 1e3:g} ms "
            f"control period); it needs "
            f"at least {b['baud_needed']} baud (e.g. {rate}), or backend.pcl812.check_baud: false if "
            "the link ignores the baud rate (the valve was set to its null)")

    def code_for(self, volts: float) -> int:
        if not math.isfinite(volts):
            volts = self.null
        volts = self._vhi if volts > self._vhi else (self._vlo if volts < self._vlo else volts)
        return dac_code(volts, *self._dac)

    # ----------------------------------------------------------------- contract
    def open(self) -> None:
        self.io.open()
        self._forget()
        try:
            self.io.run(self.write_ops(self.code_for(self.null)))  # the null before anything else
            self._check_link()
        except BaseException:
            self.io.close()
            raise
        self.last_code = self.code_for(self.null)
        self.is_open = True

    def _forget(self) -> None:
        self._mode = self._mux = self._gain = None

    def read(self) -> tuple[float, float, float, float]:
        ops = self.read_ops()
        try:
            res = self.io.run(ops)
        except DriverError:
            self._forget()  # the batch may have stopped anywhere: rewrite mux and gain next time
            raise
        if len(res) != 4 or POLL_TIMEOUT in res:
            self._forget()
            self.timeouts += 1
            ch = self.channels[max(0, min(len(res) - 1, 3))]
            raise ConversionTimeout(f"A/D channel {ch}: DRDY still busy after {self.poll_max} polls "
                                    f"(card at 0x{self.base:x} missing or stuck?)")
        self.reads += 1
        polls = max(res) >> 12
        if polls > self.max_polls:
            self.max_polls = polls
        fs, bits, m = self.fs, self.adc_bits, self.adc_mask
        return (adc_volts(res[0] & 0x0FFF & m, fs, bits), adc_volts(res[1] & 0x0FFF & m, fs, bits),
                adc_volts(res[2] & 0x0FFF & m, fs, bits), adc_volts(res[3] & 0x0FFF & m, fs, bits))

    def write(self, volts: float) -> None:
        code = self.code_for(volts)
        self.io.post(self.write_ops(code))
        self.last_code = code
        self.writes += 1

    def safe(self) -> None:
        """The null, confirmed (a blocking batch, not a posted one)."""
        code = self.code_for(self.null)
        self.io.run(self.write_ops(code))
        self.last_code = code

    def close(self) -> None:
        try:
            if self.is_open:
                self.safe()
        finally:
            self.is_open = False
            self.io.close()

    def stats(self) -> dict[str, Any]:
        return {"backend": self.name, "base": f"0x{self.base:x}", "reads": self.reads,
                "writes": self.writes, "conversion_timeouts": self.timeouts,
                "dac_volts": dac_volts(self.last_code, *self._dac), "max_drdy_polls": self.max_polls,
                "link_check": self.link_check, **self.io.stats()}
