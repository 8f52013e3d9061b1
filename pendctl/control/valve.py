"""The valve command: null + u, clamped to [min, max], quantised to D/A steps."""

from __future__ import annotations

from pendctl.config import ValveConfig
from pendctl.model.quantise import dac_code, dac_volts


class ValveOutput:
    """Every voltage it returns is one the D/A can produce and inside [min, max]."""

    __slots__ = ("_bits", "_hi", "_lo", "_lsb", "_vmin_dac", "null", "saturated")

    def __init__(self, cfg: ValveConfig):
        self._bits = cfg.dac_bits
        self._vmin_dac = cfg.dac_min
        self._lsb = (cfg.dac_max - cfg.dac_min) / ((1 << cfg.dac_bits) - 1)
        lo = dac_code(cfg.min_voltage, cfg.dac_min, cfg.dac_max, cfg.dac_bits)
        hi = dac_code(cfg.max_voltage, cfg.dac_min, cfg.dac_max, cfg.dac_bits)
        # never round outside the configured span
        if dac_volts(lo, cfg.dac_min, cfg.dac_max, cfg.dac_bits) < cfg.min_voltage - 1e-12:
            lo += 1
        if dac_volts(hi, cfg.dac_min, cfg.dac_max, cfg.dac_bits) > cfg.max_voltage + 1e-12:
            hi -= 1
        self._lo, self._hi = lo, hi
        self.null = self.volts(cfg.null_voltage)
        self.saturated = False

    def volts(self, wanted: float) -> float:
        """Nearest producible voltage inside the span; NaN goes to the null's code."""
        if wanted != wanted:  # NaN: never let it reach the D/A
            wanted = self.null
        pos = (wanted - self._vmin_dac) / self._lsb + 0.5  # clamp as a float: inf never reaches int()
        sat = False
        if pos < self._lo:
            code, sat = self._lo, True
        elif pos >= self._hi + 1:
            code, sat = self._hi, True
        else:
            code = int(pos)
        self.saturated = sat
        return self._vmin_dac + code * self._lsb

    def command(self, u: float) -> float:
        return self.volts(self.null + u)
