"""``valve:``: the proportional valve's command range, null and D/A.

The null is the one safe output (0 V is full flow one way), so it is held to
more than its own range: it must sit well inside the command span, and the
voltage the D/A really produces for it must be the null to within one 12-bit
step (a 1-bit D/A would write 10 V for a 5 V null).
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, model_validator

from pendctl.config.base import Section, between

# [0, 10 V]: the PCL-812PG D/A is straight binary, 0-5 V or 0-10 V by jumper (an external
# reference at most 10 V), and the FESTO MPYE takes a 0-10 V command (docs/hardware.md)
Volts = Annotated[float, between(0.0, 10.0)]
NULL_MARGIN = 0.10  # the null at least this fraction of the span from either end of it
NULL_TOLERANCE_V = 10.0 / 4095  # one LSB of a 12-bit D/A over 0-10 V (2.44 mV)


class ValveConfig(Section):
    null_voltage: Volts = 5.0  # command with the spool centred, no flow [V]
    min_voltage: Volts = 0.0  # lowest command the D/A may send [V]
    max_voltage: Volts = 10.0  # highest command the D/A may send [V]
    # [8, 16] bits: no D/A coarser than 8 bits drives a proportional valve; the PCL-812PG has 12
    dac_bits: Annotated[int, Field(ge=8, le=16)] = 12
    dac_min: Volts = 0.0  # D/A output at code 0 [V]
    dac_max: Volts = 10.0  # D/A output at full code [V] (0-10 V jumper)

    @model_validator(mode="after")
    def _ordered(self) -> ValveConfig:
        if not self.min_voltage < self.max_voltage:
            raise ValueError(
                f"min_voltage: got {self.min_voltage}, expected < max_voltage ({self.max_voltage})"
            )
        if not self.dac_min < self.dac_max:
            raise ValueError(f"dac_min: got {self.dac_min}, expected < dac_max ({self.dac_max})")
        if self.min_voltage < self.dac_min or self.max_voltage > self.dac_max:
            raise ValueError(
                f"min_voltage: got [{self.min_voltage}, {self.max_voltage}], expected inside "
                f"the D/A range [{self.dac_min}, {self.dac_max}]"
            )
        margin = NULL_MARGIN * (self.max_voltage - self.min_voltage)
        lo, hi = self.min_voltage + margin, self.max_voltage - margin
        if not lo <= self.null_voltage <= hi:
            raise ValueError(
                f"null_voltage: got {self.null_voltage}, expected within [{lo:g}, {hi:g}] V: at least "
                f"{NULL_MARGIN:.0%} of [min_voltage, max_voltage] = [{self.min_voltage:g}, "
                f"{self.max_voltage:g}] from either end (a null at a rail is full flow)"
            )
        code, written = self.quantised_null()
        if abs(written - self.null_voltage) > NULL_TOLERANCE_V:
            raise ValueError(
                f"null_voltage: got {self.null_voltage}, but the {self.dac_bits}-bit D/A over "
                f"[{self.dac_min:g}, {self.dac_max:g}] V writes code {code} = {written:.4f} V for it, "
                f"expected within {NULL_TOLERANCE_V * 1e3:.2f} mV (one 12-bit step): set dac_bits, "
                "dac_min/dac_max to the card's, or null_voltage to a voltage the D/A can produce"
            )
        return self

    def quantised_null(self) -> tuple[int, float]:
        """(D/A code, volts) the card writes for the null.

        The straight-binary rounding of pendctl.model.quantise.dac_code, which this package
        cannot import (pendctl.model imports pendctl.config); preflight checks that the
        control path's ValveOutput writes the same volts.
        """
        top = (1 << self.dac_bits) - 1
        code = int((self.null_voltage - self.dac_min) * top / (self.dac_max - self.dac_min) + 0.5)
        code = min(max(code, 0), top)
        return code, self.dac_min + code * (self.dac_max - self.dac_min) / top
