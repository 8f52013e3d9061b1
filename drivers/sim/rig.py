"""The simulated rig: plant, valve amplifier and sensors as the A/D would see them.

It produces the voltages the real sensors would (scale, offset, noise, 12-bit
steps) so the control path cannot tell it from the card; it also keeps the
truth (where the rig really is) for tests and recordings.
"""

from __future__ import annotations

import numpy as np

from pendctl.config import Config
from pendctl.control.sensors import SensorMap
from pendctl.model import Plant, PlantParams


class SimRig:
    """Plant + sensor models. Time advances only when told (:meth:`advance`)."""

    def __init__(self, cfg: Config):
        sim = cfg.backend.sim
        self.cfg = cfg
        self.plant = Plant(PlantParams.from_config(cfg), max_step=sim.max_step_s)
        self.plant.set_state((sim.initial_slider, 0.0, sim.initial_angle, 0.0, 0.0))
        self.rng = np.random.default_rng(sim.seed)
        self._noise: list[float] = []  # unit normals drawn in blocks: a draw per sample is slow
        self._ni = 0
        self._map = SensorMap(cfg.sensors)  # nominal offsets: the sensors' physics
        n = sim.noise
        self._sigma = (n.slider, n.angle, n.pressure_a, n.pressure_b)
        self._pmean = sim.chamber_mean_pressure
        self._fs = cfg.sensors.adc_range
        self._bits = cfg.sensors.adc_bits
        self._top = (1 << self._bits) - 1
        self._codes_per_volt = (1 << self._bits) / (2.0 * self._fs)  # as pendctl.model.quantise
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
        """Analogue inputs now, noisy, as the A/D quantises them (offset binary, clipped)."""
        p = self.plant
        half = 0.5 * p.dp
        v = self._map.to_volts(p.q1, p.q2, self._pmean + half, self._pmean - half)
        i = self._ni
        if i + 4 > len(self._noise):
            self._noise = self.rng.standard_normal(4096).tolist()
            i = 0
        nz, s = self._noise, self._sigma
        self._ni = i + 4
        fs, top = self._fs, self._top
        k = self._codes_per_volt
        out = []
        for j in range(4):
            code = int((v[j] + nz[i + j] * s[j] + fs) * k + 0.5)
            code = 0 if code < 0 else (top if code > top else code)
            out.append(code / k - fs)
        if self.broken:
            out = [self.broken.get(c, x) for c, x in enumerate(out)]
        return (out[0], out[1], out[2], out[3])

    def truth(self) -> dict[str, float]:
        p = self.plant
        return {"t_s": p.t, "slider_m": p.q1, "slider_v_ms": p.v1, "angle_rad": p.q2,
                "angle_rate_rads": p.w2, "dp_pa": p.dp, "valve_v": self.valve_v}
