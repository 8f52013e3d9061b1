"""The direct simulated backend: volts in, volts out, same contract as the card.

``lockstep``: each :meth:`read` after the first advances the rig by exactly one
control period (deterministic, as fast as the CPU allows).
``realtime``: each :meth:`read` advances the rig to the monotonic clock.
"""

from __future__ import annotations

import time
from typing import Any

from drivers.sim.rig import SimRig
from pendctl.config import Config


class SimBackend:
    name = "sim"
    simulated = True

    def __init__(self, cfg: Config, rig: SimRig | None = None, mode: str | None = None,
                 clock=time.monotonic):
        self.rig = rig if rig is not None else SimRig(cfg)
        self.mode = mode or cfg.backend.sim.mode
        self.period = 1.0 / cfg.controller.rate_hz
        self.null = cfg.valve.null_voltage
        self._clock = clock
        self._t_wall: float | None = None
        self._started = False
        self.reads = 0
        self.writes = 0
        self.is_open = False

    def open(self) -> None:
        self.rig.apply_valve(self.null)  # the null before anything else
        self.is_open = True
        self._started = False

    def read(self) -> tuple[float, float, float, float]:
        if self.mode == "lockstep":
            if self._started:
                self.rig.advance(self.period)
            self._started = True
        else:
            now = self._clock()
            if self._t_wall is not None:
                self.rig.advance(min(now - self._t_wall, 1.0))  # a long stall: at most 1 s
            self._t_wall = now
        self.reads += 1
        return self.rig.volts()

    def write(self, volts: float) -> None:
        self.writes += 1
        self.rig.apply_valve(volts)

    def safe(self) -> None:
        self.rig.apply_valve(self.null)

    def close(self) -> None:
        self.safe()
        self.is_open = False

    def flick(self, dw: float) -> None:
        self.rig.flick(dw)

    def stats(self) -> dict[str, Any]:
        return {"backend": self.name, "mode": self.mode, "reads": self.reads,
                "writes": self.writes, "t_sim_s": self.rig.t}
