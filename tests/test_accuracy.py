"""The fixed-step plant against a tight-tolerance scipy solve_ivp, in closed loop."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from drivers.sim.backend import SimBackend
from drivers.sim.rig import SimRig
from pendctl.model import Plant
from pendctl.simulate import simulate
from tests.conftest import PLAIN, load


class ReferencePlant(Plant):
    """Same equations, integrated by an adaptive solver to rtol 1e-11 over each hold."""

    __slots__ = ()

    def advance(self, duration: float, volts: float) -> None:
        u = self.valve_input(volts)

        def rhs(_t, s):
            return self.derivative(s[2], s[1], s[3], s[4], 0.0, u)[:5]

        sol = solve_ivp(rhs, (0.0, duration), [self.q1, self.v1, self.q2, self.w2, self.dp],
                        method="DOP853", rtol=1e-11, atol=1e-13)
        self.q1, self.v1, self.q2, self.w2, self.dp = sol.y[:, -1]
        self.t += duration


@pytest.mark.parametrize("rate", [200.0, 1000.0])
@pytest.mark.slow
def test_fixed_step_within_1e4_rad_of_solve_ivp_over_5s_closed_loop(rate):
    # stick friction off; 16-bit converters and no noise so both loops see the same numbers. The
    # plain LQR controller (PLAIN): the shipped stick compensator switches on the slider's velocity
    # and the governor on the command, which turns the integrators' 1e-15 differences into
    # different switching instants; this test measures the integrator, under a smooth command
    cfg = load(*PLAIN, "plant.friction.model=none", f"controller.rate_hz={rate}", "sensors.adc_bits=16",
               "valve.dac_bits=16", "rig.sensors.slider.noise=0", "rig.sensors.angle.noise=0",
               "rig.sensors.pressure_a.noise=0", "rig.sensors.pressure_b.noise=0",
               "limits.arm_hold_s=0")
    fixed = simulate(cfg, 5.0, [(0.2, 0.5), (2.5, -0.8)])
    rig = SimRig(cfg)
    ref_plant = ReferencePlant(rig.plant.params)
    rig.plant = ref_plant
    backend = SimBackend(cfg, rig=rig, mode="lockstep")
    reference = simulate(cfg, 5.0, [(0.2, 0.5), (2.5, -0.8)], backend=backend)
    err = np.abs(fixed.column("angle_rad") - reference.column("angle_rad"))
    assert np.abs(reference.column("angle_rad")).max() > 0.01  # it really moved
    assert err.max() < 1e-4, err.max()
