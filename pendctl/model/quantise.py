"""A/D and D/A code conversion, shared by the simulated rig and the PCL-812PG driver.

The PCL-812PG A/D is bipolar offset binary (code 0 = -FS, 2048 = 0 V,
4095 = +FS - 1 LSB); its D/A is straight binary over [dac_min, dac_max].
"""

from __future__ import annotations


def adc_code(volts: float, full_scale: float, bits: int = 12) -> int:
    """Volts at the input -> the code the converter latches (clipped at the rails)."""
    n = 1 << bits
    code = int((volts + full_scale) * n / (2.0 * full_scale) + 0.5)  # round half up
    return 0 if code < 0 else (n - 1 if code > n - 1 else code)


def adc_volts(code: int, full_scale: float, bits: int = 12) -> float:
    """A/D code -> volts at the input."""
    return code * (2.0 * full_scale) / (1 << bits) - full_scale


def adc_quantise(volts: float, full_scale: float, bits: int = 12) -> float:
    return adc_volts(adc_code(volts, full_scale, bits), full_scale, bits)


def dac_code(volts: float, vmin: float, vmax: float, bits: int = 12) -> int:
    """Volts wanted at the D/A output -> nearest straight-binary code (clipped)."""
    top = (1 << bits) - 1
    code = int((volts - vmin) * top / (vmax - vmin) + 0.5)
    return 0 if code < 0 else (top if code > top else code)


def dac_volts(code: int, vmin: float, vmax: float, bits: int = 12) -> float:
    return vmin + code * (vmax - vmin) / ((1 << bits) - 1)
