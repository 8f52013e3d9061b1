"""The simulated rig: plant, valve amplifier and sensors as the A/D would see them.

It produces the voltages the real sensors would (scale, offset, noise, 12-bit
steps) so the control path cannot tell it from the card; it also keeps the
truth (where the rig really is) for tests and recordings.
"""

from __future__ import annotations

import random

from pendctl.config import Config
from pendctl.control.sensors import SensorMap
from pendctl.model import Plant, PlantParams
from pendctl.model.quantise import adc_quantise


class SimRig:
    """Plant + sensor models. Time advances only when told (:meth:`advance`)."""

    def __init__(self, cfg: Config):
        sim = cfg.backend.sim
        self.cfg = cfg
        self.plant = Plant(PlantParams.from_config(cfg), max_step=sim.max_step_s)
        self.plant.set_state((sim.initial_slider, 0.0, sim.initial_angle, 0.0, 0.0))
        self.rng = random.Random(sim.seed)
        self._map = SensorMap(cfg.sensors)  # nominal offsets: the sensors' physics
        n = sim.noise
        self._sigma = (n.slider, n.angle, n.pressure_a, n.pressure_b)
        self._pmean = sim.chamber_mean_pressure
        self._fs = cfg.sensors.adc_range
        self._bits = cfg.sensors.adc_bits
        self.valve_v = cfg.valve.null_voltage  # what the valve amplifier receives
        self.broken: dict[int, float] = {}  # channel index -> forced volts (wire break)

    @property
    def t(self) -> float:
        return self.plant.t

    def apply_valve(self, volts: float) -> None:
        self.valve_v = volts

    def advance(self, duration: float) -> None:
        self.plant.advance(duration, self.valve_v)

    def flick(self, dw: float) -> None:
        self.plant.flick(dw)

    def volts(self) -> tuple[float, float, float, float]:
        """Analogue inputs now, noisy, as the A/D quantises them."""
        p = self.plant
        half = 0.5 * p.dp
        v = self._map.to_volts(p.q1, p.q2, self._pmean + half, self._pmean - half)
        g, s, fs, bits = self.rng.gauss, self._sigma, self._fs, self._bits
        out = (
            adc_quantise(v[0] + g(0.0, s[0]), fs, bits),
            adc_quantise(v[1] + g(0.0, s[1]), fs, bits),
            adc_quantise(v[2] + g(0.0, s[2]), fs, bits),
            adc_quantise(v[3] + g(0.0, s[3]), fs, bits),
        )
        if self.broken:
            out = tuple(self.broken.get(i, x) for i, x in enumerate(out))
        return out

    def truth(self) -> dict[str, float]:
        p = self.plant
        return {"t_s": p.t, "slider_m": p.q1, "slider_v_ms": p.v1, "angle_rad": p.q2,
                "angle_rate_rads": p.w2, "dp_pa": p.dp, "valve_v": self.valve_v}
