"""A register-level emulator of the PCL-812PG over a :class:`SimRig`.

It answers ``inb``/``outb`` at the card's 16 ports as the card would (docs/hardware.md):

- A/D: mode (11), multiplexer (10), gain (9), clear (8), software trigger (12).
  The trigger samples the input (sample and hold) and starts a conversion; DRDY
  (offset 5 bit 4, active low) reads busy for ``conversion_polls`` reads of the
  high byte (the ~33 us conversion, counted in polls rather than in wall time so
  tests are deterministic), then ready; reading the low byte sets it busy again.
  A trigger with the mode register not at software trigger converts nothing.
  Offset binary, full scale ``adc_range / 2**gain``, clipped at the rails.
- D/A: double-buffered; the low byte is latched, the output changes when the high
  nibble is written, and it holds its last value (after a daemon is killed the
  rig keeps the last command: what ``pendctl safe`` is for).
- Ports outside the card read 0xff (a floating ISA bus) and ignore writes.

It implements :class:`drivers.pcl812.portio.PortIO` so the card driver runs
straight on it, and keeps an operation trace ``("out"|"in", offset, value)``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from drivers.pcl812.portio import Op, execute
from drivers.sim.rig import SimRig
from pendctl.config import CHANNELS, Config
from pendctl.model.quantise import adc_code, dac_code, dac_volts


class Pcl812Emulator:
    name = "emulator"
    simulated = True

    def __init__(self, cfg: Config, rig: SimRig | None = None, conversion_polls: int = 2,
                 trace: bool = False, on_dac: Callable[[int, int, float], None] | None = None):
        p = cfg.backend.pcl812
        self.cfg = cfg
        self.rig = rig if rig is not None else SimRig(cfg)
        self.base = p.base_address
        self.fs = cfg.sensors.adc_range
        self.bits = cfg.sensors.adc_bits
        self.index = {getattr(cfg.sensors, n).channel: i for i, n in enumerate(CHANNELS)}
        self.valve_channel = p.dac_channel
        v = cfg.valve
        self._dac = (v.dac_min, v.dac_max, v.dac_bits)
        self.null = v.null_voltage
        self.conversion_polls = max(0, conversion_polls)
        self.trace: list[tuple[str, int, int]] | None = [] if trace else None
        self.on_dac = on_dac
        # registers
        self.mode = 0
        self.mux = 0
        self.gain = 0
        self.busy = True  # DRDY bit: True = 1 = busy
        self._polls_left = 0
        self._converting = False
        self.latch = 2048  # the converted code
        null = dac_code(self.rig.valve_v, *self._dac)
        self.dac_low = {1: null & 0xFF, 2: 0}
        self.dac_out = {1: null, 2: 0}  # codes at the two outputs
        if self.valve_channel == 2:
            self.dac_low[2], self.dac_out[2] = null & 0xFF, null
        # faults
        self.drdy_stuck = False
        self._volts: tuple[float, ...] | None = None
        self.conversions = 0
        self.accesses = 0

    # ------------------------------------------------------------------ the rig side
    def invalidate(self) -> None:
        """The rig moved (or a fault changed): the next trigger samples afresh."""
        self._volts = None

    def advance(self, dt: float) -> None:
        self.rig.advance(dt)
        self._volts = None

    def input_volts(self, channel: int) -> float:
        i = self.index.get(channel)
        if i is None:
            return 0.0  # an unwired input reads 0 V
        if self._volts is None:
            self._volts = self.rig.volts()
        return self._volts[i]

    def valve_volts(self) -> float:
        return dac_volts(self.dac_out[self.valve_channel], *self._dac)

    def write_null(self) -> None:
        """What the bridge's watchdog does: the null on the valve's D/A, low then high."""
        code = dac_code(self.null, *self._dac)
        lo, hi = (4, 5) if self.valve_channel == 1 else (6, 7)
        self.outb(self.base + lo, code & 0xFF)
        self.outb(self.base + hi, code >> 8)

    # ------------------------------------------------------------------ ports
    def inb(self, port: int) -> int:
        self.accesses += 1
        off = port - self.base
        if not 0 <= off < 16:
            return 0xFF
        if off == 5:
            if self._converting:
                if self._polls_left > 0:
                    self._polls_left -= 1
                else:
                    self._converting = False
                    self.busy = False
            busy = self.busy or self.drdy_stuck
            val = (0x10 if busy else 0) | ((self.latch >> 8) & 0x0F)
        elif off == 4:
            val = self.latch & 0xFF
            self.busy = True  # reading the low byte sets DRDY back to busy
        else:
            val = 0  # counters and digital inputs: nothing wired
        if self.trace is not None:
            self.trace.append(("in", off, val))
        return val

    def outb(self, port: int, value: int) -> None:
        self.accesses += 1
        off = port - self.base
        if not 0 <= off < 16:
            return
        value &= 0xFF
        if self.trace is not None:
            self.trace.append(("out", off, value))
        if off == 11:
            self.mode = value & 0x07
        elif off == 10:
            self.mux = value & 0x0F
        elif off == 9:
            self.gain = min(value & 0x07, 4)
        elif off == 8:
            self.busy = True  # clear the end-of-conversion flag
        elif off == 12:
            if self.mode == 1:
                fs = self.fs / (1 << self.gain)
                self.latch = adc_code(self.input_volts(self.mux), fs, self.bits)
                self.busy = True
                self._converting = True
                self._polls_left = self.conversion_polls
                self.conversions += 1
        elif off in (4, 6):
            self.dac_low[1 if off == 4 else 2] = value
        elif off in (5, 7):
            ch = 1 if off == 5 else 2
            code = ((value & 0x0F) << 8) | self.dac_low[ch]
            self.dac_out[ch] = code
            if ch == self.valve_channel:
                volts = dac_volts(code, *self._dac)
                self.rig.apply_valve(volts)
                if self.on_dac is not None:
                    self.on_dac(ch, code, volts)

    # ------------------------------------------------------------------ PortIO
    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def run(self, ops: Sequence[Op]) -> list[int]:
        return execute(self.inb, self.outb, ops, self._wait)

    post = run

    def _wait(self, us: int) -> None:
        if self.trace is not None:
            self.trace.append(("delay", 0, us))

    def stats(self) -> dict[str, Any]:
        return {"transport": self.name, "accesses": self.accesses, "conversions": self.conversions}
