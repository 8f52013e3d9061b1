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
"""

from __future__ import annotations

import math
from typing import Any

from drivers.base import ConversionTimeout, DriverError
from drivers.pcl812.portio import POLL_TIMEOUT, Op, PortIO, delay, poll, r, w
from pendctl.config import CHANNELS, Config
from pendctl.model.quantise import adc_volts, dac_code, dac_volts

# register offsets from the base address (HARDWARE.md)
AD_LO, AD_HI, CLEAR, GAIN, MUX, MODE, TRIGGER = 4, 5, 8, 9, 10, 11, 12
DA_LO = {1: 4, 2: 6}
DA_HI = {1: 5, 2: 7}
DRDY = 0x10  # offset 5 bit 4: 1 = busy, 0 = conversion done
MODE_SOFT_TRIGGER = 1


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
            self.io.run(self.da_ops(self.code_for(self.null)))  # the null before anything else
        except BaseException:
            self.io.close()
            raise
        self.last_code = self.code_for(self.null)
        self.is_open = True

    def _forget(self) -> None:
        self._mode = self._mux = self._gain = None

    def read(self) -> tuple[float, float, float, float]:
        ops: list[Op] = []
        for ch in self.channels:
            ops += self.ad_ops(ch)
        try:
            res = self.io.run(ops)
        except DriverError:
            self._forget()  # the batch may have stopped anywhere: rewrite mux and gain next time
            raise
        if len(res) != 12 or POLL_TIMEOUT in res[0::3]:
            self._forget()
            self.timeouts += 1
            ch = self.channels[min(len(res) // 3, 3)]
            raise ConversionTimeout(f"A/D channel {ch}: DRDY still busy after {self.poll_max} polls "
                                    f"(card at 0x{self.base:x} missing or stuck?)")
        self.reads += 1
        fs, bits, m = self.fs, self.adc_bits, self.adc_mask
        return (adc_volts((((res[1] & 0x0F) << 8) | res[2]) & m, fs, bits),
                adc_volts((((res[4] & 0x0F) << 8) | res[5]) & m, fs, bits),
                adc_volts((((res[7] & 0x0F) << 8) | res[8]) & m, fs, bits),
                adc_volts((((res[10] & 0x0F) << 8) | res[11]) & m, fs, bits))

    def write(self, volts: float) -> None:
        code = self.code_for(volts)
        self.io.post(self.da_ops(code))
        self.last_code = code
        self.writes += 1

    def safe(self) -> None:
        """The null, confirmed (a blocking batch, not a posted one)."""
        code = self.code_for(self.null)
        self.io.run(self.da_ops(code))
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
                "dac_volts": dac_volts(self.last_code, *self._dac), **self.io.stats()}
