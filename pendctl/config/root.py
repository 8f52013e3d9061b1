"""The whole config and the rules that span sections."""

from __future__ import annotations

import math
from typing import Any

from pydantic import model_validator

from pendctl.config.backend import MAX_SUBSTEPS, BackendConfig
from pendctl.config.base import Section
from pendctl.config.controller import ControllerConfig
from pendctl.config.daemon import DaemonConfig
from pendctl.config.estimator import EstimatorConfig
from pendctl.config.ident import RECORD_MAX_BYTES, RECORD_ROW_BYTES, IdentConfig, settle_max_s
from pendctl.config.limits import MAX_BLIND_S, MAX_LATENCY_MS, LimitsConfig
from pendctl.config.plant import PlantConfig
from pendctl.config.rig import RigConfig, inherit_friction
from pendctl.config.sensors import SensorsConfig
from pendctl.config.valve import ValveConfig

LATENCY_PERIODS = 50  # the latency trip at most this many control periods late


def stroke_problem(limit: float, sensors: SensorsConfig, zero: float | None = None) -> str:
    """Why the slider sensor cannot see the stroke trip point ('' if it can).

    A trip point outside what the pot reports without a rail fault is never reached as a
    value: the sensor rail trips instead, or (wired past its end) nothing does.
    """
    lo, hi = sensors.slider.span(zero)
    if -limit > lo and limit < hi:
        return ""
    offset = f"calibrated zero {zero:g} V" if zero is not None else f"offset {sensors.slider.offset:g} V"
    return (f"limits.stroke: got {limit}, expected inside the slider sensor's measurable span "
            f"[{lo:.4g}, {hi:.4g}] m (sensors.slider: scale {sensors.slider.scale:g} m/V x "
            f"(valid_min..valid_max - {offset})): the pot must see the trip point")


class Config(Section):
    plant: PlantConfig
    valve: ValveConfig = ValveConfig()
    sensors: SensorsConfig = SensorsConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    controller: ControllerConfig = ControllerConfig()
    limits: LimitsConfig = LimitsConfig()
    backend: BackendConfig = BackendConfig()
    daemon: DaemonConfig = DaemonConfig()
    rig: RigConfig = RigConfig()  # the simulated rig (the truth); plant: is the design model
    ident: IdentConfig = IdentConfig()  # the bring-up experiments (pendctl excite, identify)

    @model_validator(mode="before")
    @classmethod
    def _rig_friction_over_plant(cls, data: Any) -> Any:
        return inherit_friction(data)

    @model_validator(mode="after")
    def _cross_section(self) -> Config:
        lim, period = self.limits, 1.0 / self.controller.rate_hz
        half = self.plant.stroke / 2
        if lim.stroke >= half:
            raise ValueError(
                f"limits.stroke: got {lim.stroke}, expected < plant.stroke/2 ({half}): "
                "the trip must come before the end cap"
            )
        why = stroke_problem(lim.stroke, self.sensors)
        if why:
            raise ValueError(why)
        if abs(self.controller.slider_reference) + lim.arm_stroke > lim.stroke:
            raise ValueError(
                f"controller.slider_reference: got {self.controller.slider_reference}, "
                "expected inside the stroke limit with the capture window around it"
            )
        lo_ms, hi_ms = period * 1e3, min(MAX_LATENCY_MS, LATENCY_PERIODS * period * 1e3)
        if not lo_ms <= lim.max_latency_ms <= hi_ms:
            raise ValueError(
                f"limits.max_latency_ms: got {lim.max_latency_ms}, expected within [{lo_ms:g}, "
                f"{hi_ms:g}] ms at controller.rate_hz {self.controller.rate_hz:g}: at least one period "
                f"and at most {LATENCY_PERIODS} periods or {MAX_LATENCY_MS:g} ms (the pendulum's "
                "unstable time constant is 135 ms)"
            )
        if lim.max_corrupt_frames * period > MAX_BLIND_S + 1e-12:
            raise ValueError(
                f"limits.max_corrupt_frames: got {lim.max_corrupt_frames}, expected at most "
                f"{int(MAX_BLIND_S / period + 1e-9)} at controller.rate_hz {self.controller.rate_hz:g} "
                f"(that many blind cycles in a row is {MAX_BLIND_S * 1e3:g} ms without control)"
            )
        periods = math.floor(lim.valve_swing_window_s * self.controller.rate_hz + 1e-9)
        if lim.max_valve_swings >= periods:
            raise ValueError(
                f"limits.max_valve_swings: got {lim.max_valve_swings}, expected fewer than the "
                f"{periods} periods in limits.valve_swing_window_s {lim.valve_swing_window_s:g} s at "
                f"controller.rate_hz {self.controller.rate_hz:g} (a swing takes at least one period: "
                "more would need one every period, the last exactly on the window's edge)"
            )
        fc, valve = self.controller.friction_compensation, self.valve
        bound = fc.limit_share * (valve.max_voltage - valve.min_voltage)
        if fc.amplitude() > bound + 1e-12:
            raise ValueError(
                f"controller.friction_compensation.{fc.kind}.amplitude: got {fc.amplitude()}, expected "
                f"at most limit_share x (valve.max_voltage - valve.min_voltage) = {bound:g} V (the "
                "compensator's bound; a larger one is clipped)"
            )
        rig = self.rig
        if rig.max_step_s * MAX_SUBSTEPS < period * (1 - 1e-9):
            raise ValueError(
                f"rig.max_step_s: got {rig.max_step_s}, expected >= {period / MAX_SUBSTEPS:g} s "
                f"at controller.rate_hz {self.controller.rate_hz:g} (at most {MAX_SUBSTEPS} "
                "integration sub-steps a period)"
            )
        rig_half = (rig.stroke if rig.stroke is not None else self.plant.stroke) / 2
        if abs(rig.initial_slider) > rig_half:
            raise ValueError(
                f"rig.initial_slider: got {rig.initial_slider}, expected within "
                f"+-rig.stroke/2 ({rig_half}): inside the cylinder"
            )
        _check_ident(self)
        return self


def _check_ident(cfg: Config) -> None:
    """The experiments against the loop rate and the stroke limit."""
    ident, rate, stroke = cfg.ident, cfg.controller.rate_hz, cfg.limits.stroke
    room = 0.75 * stroke
    if ident.friction.amplitude(stroke) > room:
        raise ValueError(
            f"ident.friction.amplitude_m: got {ident.friction.amplitude_m}, expected at most 0.75 x "
            f"limits.stroke ({room:g} m): room for the loop's tracking error before the stroke trip")
    if ident.drive.bit_s * rate < 1.0 - 1e-9:
        raise ValueError(f"ident.drive.bit_s: got {ident.drive.bit_s}, expected at least one control "
                         f"period ({1.0 / rate:g} s at controller.rate_hz {rate:g})")
    if not ident.drive.f_min_hz < ident.drive.f_max_hz < rate / 2:
        raise ValueError(f"ident.drive.f_max_hz: got {ident.drive.f_max_hz}, expected above f_min_hz "
                         f"({ident.drive.f_min_hz}) and below half of controller.rate_hz ({rate / 2:g})")
    for name, loop in ident.loops().items():
        if loop.cutoff_hz(rate) >= rate / 2:
            raise ValueError(f"ident.{name}.loop.derivative_cutoff_hz: got {loop.derivative_cutoff_hz}, "
                             f"expected below half of controller.rate_hz ({rate / 2:g})")
    name, seconds = ident.longest_s(max(settle_max_s(lp, stroke) for lp in ident.loops().values()), stroke)
    rows = seconds * rate
    if rows * RECORD_ROW_BYTES > RECORD_MAX_BYTES:
        longest = RECORD_MAX_BYTES / RECORD_ROW_BYTES / rate
        raise ValueError(f"ident.{name}: got {seconds:.0f} s of experiment (settling included), "
                         f"expected at most {longest:.0f} s at controller.rate_hz {rate:g} (its record, "
                         f"held in memory, at most {RECORD_MAX_BYTES >> 20} MiB)")
