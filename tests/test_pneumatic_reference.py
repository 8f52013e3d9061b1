"""An independent check of the pneumatic drive: the two chambers written again from the equations.

The reference below shares nothing with pendctl/model/pneumatic.py but the parameter values
(PneumaticParams, PlantParams): its own ISO 6358 orifice (choked, subsonic, the laminar line
near equal pressures), its own reading of the catalogue flow curve (numpy.interp), its own
null equilibrium and leak, Richer & Hurmuzlu's chambers with the net flow's exponent taken
from the in/out mix, the spool as a second-order ODE, the slider and pendulum from (A.1),
(A.2) as a mass matrix, all integrated by scipy's DOP853 at rtol 1e-11. On an end cap the
slider is held: the chambers' volumes fixed and no piston work.

Against it, PneumaticPlant.advance at its own 1 ms holds and sub-steps: valve steps small and
large, both signs, the slider free and pressed on a cap; the small-signal fit of issue 10's
steps experiment; the null's mass balance; and the cap's pressures against the step length.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from pendctl.model import PlantParams, PneumaticParams, PneumaticPlant, fit_first_order
from pendctl.model.pneumatic_response import CALIBRATION_LEVELS
from tests.conftest import load

PN = PneumaticParams()
P = PlantParams.from_config(load("plant.friction.model=none"))


class Reference:
    """Two chambers, four ISO 6358 edges on the catalogue curve, spool, slider and pendulum."""

    def __init__(self, pn: PneumaticParams, p: PlantParams):
        self.pn, self.p = pn, p
        self.ps, self.pr = pn.supply_pressure + pn.atmosphere, pn.atmosphere
        self.rho = pn.reference_density * math.sqrt(pn.reference_temperature / pn.temperature)
        self.rt = pn.gas_constant * pn.temperature
        self.volts = np.array([v for v, _ in pn.flow_curve])
        self.share = np.array([q for _, q in pn.flow_curve])
        self.full = pn.sonic_conductance * pn.flow_scale
        self.half = p.stroke / 2
        # the null: a chamber between two equal leaks settles where mass in = mass out
        self.p_null = brentq(lambda pc: self.flow(1.0, self.ps, pc) - self.flow(1.0, pc, self.pr),
                             self.pr * 1.0001, self.ps * 0.9999, xtol=1e-9, rtol=1e-15)
        # the catalogue leakage is the supply's consumption through both chambers' P edges
        self.leak = pn.null_leakage * pn.reference_density / (2.0 * self.flow(1.0, self.ps, self.p_null))
        w = 2.0 * math.pi * pn.spool_cutoff_hz
        self.w, self.zeta = w, pn.spool_damping

    def flow(self, c: float, pu: float, pd: float) -> float:
        """ISO 6358 mass flow [kg/s] from pu to pd through sonic conductance c, either way."""
        if pd > pu:
            return -self.flow(c, pd, pu)
        b, rl = self.pn.critical_ratio, self.pn.laminar_ratio
        r = pd / pu
        choked = c * self.rho * pu
        if r <= b:
            return choked
        if r <= rl:
            return choked * math.sqrt(1.0 - ((r - b) / (1.0 - b)) ** 2)
        at_rl = math.sqrt(1.0 - ((rl - b) / (1.0 - b)) ** 2)
        return choked * at_rl * (1.0 - r) / (1.0 - rl)

    def edge(self, s: float) -> float:
        """An edge opened by spool position s (fraction of stroke): leak, plus the curve."""
        opening = np.interp(s * self.pn.spool_full_scale, self.volts, self.share) if s > 0 else 0.0
        return self.leak + self.full * float(opening)

    def chamber_rate(self, pc: float, vol: float, dvol: float, g_supply: float, g_exhaust: float) -> float:
        """dp/dt [Pa/s] of a chamber at pc, volume vol changing at dvol [m^3/s]."""
        f_s = self.flow(g_supply, self.ps, pc)  # into the chamber from the supply
        f_e = self.flow(g_exhaust, pc, self.pr)  # out of it to the exhaust
        m_in = max(f_s, 0.0) + max(-f_e, 0.0)
        m_out = max(-f_s, 0.0) + max(f_e, 0.0)
        a = (self.pn.polytropic_in * m_in + self.pn.polytropic_out * m_out) / (m_in + m_out)
        return (self.rt * a * (m_in - m_out) - self.pn.polytropic_work * pc * dvol) / vol

    def on_cap(self, q1: float, v1: float, force: float) -> bool:
        return abs(q1) >= self.half - 1e-12 and v1 == 0.0 and force * q1 > 0.0

    def rhs(self, y: np.ndarray, u: float, held: bool) -> list[float]:
        q1, v1, q2, w2, pa, pb, x, xd = y
        p, pn = self.p, self.pn
        area = pn.piston_area
        force = area * (pa - pb)
        if held:  # pressed on the cap: no motion, the pendulum left out (it does not act on air)
            v1, a1, a2 = 0.0, 0.0, 0.0
        else:
            m11, m22, m12 = p.m1 + p.m2, p.m2 * p.L**2 + p.J, -p.m2 * p.L * math.cos(q2)
            f1 = force - p.b * v1 - p.m2 * p.L * w2**2 * math.sin(q2)
            f2 = p.m2 * p.g * p.L * math.sin(q2)
            a1, a2 = np.linalg.solve([[m11, m12], [m12, m22]], [f1, f2])
        va = pn.dead_volume_a + area * (self.half + q1)
        vb = pn.dead_volume_b + area * (self.half - q1)
        gp, gm = self.edge(x), self.edge(-x)  # P->A and B->R, A->R and P->B
        c = max(-1.0, min(1.0, u / pn.spool_full_scale))
        return [v1, a1, w2, 0.0 if held else a2,
                self.chamber_rate(pa, va, area * v1, gp, gm),
                self.chamber_rate(pb, vb, -area * v1, gm, gp),
                xd, self.w**2 * (c - x) - 2.0 * self.zeta * self.w * xd]

    def run(self, y0: list[float], u: float, t_end: float, t_eval: np.ndarray,
            held: bool = False) -> np.ndarray:
        atol = [1e-12, 1e-12, 1e-12, 1e-12, 1e-4, 1e-4, 1e-13, 1e-10]
        sol = solve_ivp(lambda _t, y: self.rhs(y, u, held), (0.0, t_end), y0, method="DOP853",
                        t_eval=t_eval, rtol=1e-11, atol=atol, max_step=2e-4)
        assert sol.success, sol.message
        return sol.y


REF = Reference(PN, P)


def test_reference_null_and_leak_are_the_plants():
    plant = PneumaticPlant(P, PN)
    assert plant.null_pressure + PN.atmosphere == pytest.approx(REF.p_null, rel=1e-12)
    assert plant.edge_conductance(0.0) == pytest.approx(REF.leak, rel=1e-10)
    for s in (0.01, 0.05, 0.1, 0.3, 0.9):
        assert plant.edge_conductance(s) == pytest.approx(REF.edge(s), rel=1e-12)


STEPS = {
    # name: (command from the null [V], start q1 [m], seconds)
    "+0.1 V": (0.1, 0.0, 0.5),
    "-0.1 V": (-0.1, 0.0, 0.5),
    "+0.5 V": (0.5, 0.0, 0.3),
    "-0.5 V": (-0.5, 0.0, 0.3),
    "+2 V": (2.0, 0.0, 0.15),
    "-2 V": (-2.0, 0.0, 0.15),
    "+5 V": (5.0, -0.1, 0.12),
    "-5 V": (-5.0, 0.1, 0.12),
}


@pytest.mark.parametrize("name", list(STEPS))
def test_valve_steps_with_the_slider_free_agree_with_the_reference(name):
    """From rest at the null, pendulum hanging, one valve step held at 1 kHz: both chambers
    within 50 Pa of the reference at every millisecond (of a 0.05-4 bar swing), the slider
    within 10 um (measured: 0.004 Pa at 0.1 V, 2.3 Pa at 0.5 V, 36 Pa at 2 V, 6 Pa at 5 V)."""
    u, q0, seconds = STEPS[name]
    n = round(seconds * 1000)
    plant = PneumaticPlant(P, PN)
    plant.set_state((q0, 0.0, math.pi, 0.0, 0.0))
    got = np.empty((3, n))
    for k in range(n):
        plant.advance(1e-3, P.null_voltage + u)
        got[:, k] = (plant.pa_abs, plant.pb_abs, plant.q1)
    t = np.arange(1, n + 1) * 1e-3
    y = REF.run([q0, 0.0, math.pi, 0.0, REF.p_null, REF.p_null, 0.0, 0.0], u, t[-1], t)
    assert np.abs(y[0]).max() < REF.half  # free all the way: off the caps
    dpa, dpb = np.abs(got[0] - y[4]).max(), np.abs(got[1] - y[5]).max()
    swing = max(np.ptp(y[4]), np.ptp(y[5]))
    print(name, f"chambers within {dpa:.3g} / {dpb:.3g} Pa of a {swing:.3g} Pa swing, "
          f"slider {np.abs(got[2] - y[0]).max():.2g} m")
    assert max(dpa, dpb) < 50.0, (dpa, dpb)
    assert swing > 5e3  # the step really moved the chambers
    assert np.abs(got[2] - y[0]).max() < 1e-5


@pytest.mark.parametrize("u", [0.3, 1.0, 5.0, -0.3, -1.0, -5.0])
def test_valve_steps_with_the_slider_on_an_end_cap_agree_with_the_reference(u):
    """The slider resting on the cap that the step pushes it into: the chambers charge and
    vent at fixed volumes, no piston work, within 20 Pa of the reference (measured: 0.8 Pa at
    0.3 V, 11 Pa at 1 V, 13 Pa at 5 V: RK4's 1 ms steps on the fast charge)."""
    q0 = math.copysign(REF.half, u)
    n = 500
    plant = PneumaticPlant(P, PN)
    plant.set_state((q0, 0.0, math.pi, 0.0, 0.0))
    got = np.empty((2, n))
    for k in range(n):
        plant.advance(1e-3, P.null_voltage + u)
        got[:, k] = (plant.pa_abs, plant.pb_abs)
        assert plant.q1 == q0
    t = np.arange(1, n + 1) * 1e-3
    y = REF.run([q0, 0.0, math.pi, 0.0, REF.p_null, REF.p_null, 0.0, 0.0], u, t[-1], t, held=True)
    err = max(np.abs(got[0] - y[4]).max(), np.abs(got[1] - y[5]).max())
    print(u, f"on the cap: chambers within {err:.3g} Pa, dp {got[0, -1] - got[1, -1]:.6g} Pa")
    assert err < 20.0, err


def _reference_step_experiment(levels: tuple[float, float], kp: float = 20.0, kd: float = 2.0,
                               period: float = 2.0, duration: float = 8.0) -> tuple[np.ndarray, ...]:
    """Issue 10's steps experiment on the reference: the square wave plus a PD position loop
    about the centre, the loop continuous (the plant's runs at 1 kHz with a zero-order hold)."""
    t_all, u_all, dp_all = [], [], []
    y0 = [0.0, 0.0, math.pi, 0.0, REF.p_null, REF.p_null, 0.0, 0.0]
    half = period / 2
    for k in range(round(duration / half)):
        step = levels[k % 2]
        t = np.arange(0.0, half, 1e-3)

        def rhs(_t, y, step=step):
            u = step - kp * y[0] - kd * y[1]
            return REF.rhs(y, u, False)

        sol = solve_ivp(rhs, (0.0, half), y0, method="DOP853", t_eval=t, rtol=1e-9,
                        atol=[1e-11, 1e-11, 1e-11, 1e-11, 1e-3, 1e-3, 1e-12, 1e-9], max_step=2e-3)
        assert sol.success
        y = sol.y
        t_all.append(t + k * half)
        u_all.append(step - kp * y[0] - kd * y[1])
        dp_all.append(y[4] - y[5])
        end = solve_ivp(rhs, (t[-1], half), y[:, -1], method="DOP853", rtol=1e-9,
                        atol=[1e-11, 1e-11, 1e-11, 1e-11, 1e-3, 1e-3, 1e-12, 1e-9])
        y0 = end.y[:, -1]
    return np.concatenate(t_all), np.concatenate(u_all), np.concatenate(dp_all)


def test_reference_confirms_the_small_signal_fit():
    """(1) fitted to the reference's steps experiment at calibrate()'s square wave is the
    paper's tau 0.12 s and K 1.1e5 Pa/V within 3 %, as the plant's is."""
    _, u, dp = _reference_step_experiment(CALIBRATION_LEVELS)
    fit = fit_first_order(u, dp, 1e-3)
    print(f"reference: tau {fit.tau:.4f} s, K {fit.K:.4g} Pa/V, VAF {fit.vaf:.5f}")
    assert fit.tau == pytest.approx(P.tau, rel=0.03)
    assert abs(fit.K / P.K - 1.0) < 0.03
    assert fit.vaf > 0.999


def test_the_null_equilibrium_conserves_mass():
    """At the null the pressure is still exactly where the mass is: chambers started off it
    (both at 3 bar gauge, then both at 5.5, mid-stroke: no force, the slider stays) settle where each
    one's inflow equals its outflow, 4.21 bar gauge at 6 bar, and not where a_in m_in = a_out
    m_out (4.91 bar: 40 % more mass out than in, at constant pressure, volume and temperature)."""
    g = REF.leak
    for start in (3.0e5, 5.5e5):
        plant = PneumaticPlant(P, PN)
        plant.set_state((0.0, 0.0, math.pi, 0.0, 0.0), mean_pressure=start)
        for _ in range(40):
            plant.advance(0.5, P.null_voltage)
        assert abs(plant.q1) < 1e-12
        for pc in (plant.pa_abs, plant.pb_abs):
            m_in, m_out = REF.flow(g, REF.ps, pc), REF.flow(g, pc, REF.pr)
            assert abs(m_in - m_out) < 1e-9 * m_in, (start, m_in, m_out)
            assert pc == pytest.approx(REF.p_null, abs=1e-3)
    assert plant.null_pressure == pytest.approx(4.206e5, abs=0.001e5)
    ra, rb = plant.pressure_rates(0.0, 0.0, REF.p_null, REF.p_null, 0.0)
    assert abs(ra) < 1e-6 and abs(rb) < 1e-6


@pytest.mark.parametrize("u", [0.5, -0.5, 1.0, -1.0])
def test_end_cap_pressures_do_not_depend_on_the_step_length(u):
    """The slider driven into a cap and held there 1 s: dp at 1 ms and at 0.1 ms sub-steps
    within 1 Pa (measured 0.05 Pa; the piston work of clamped velocities made it 2.3e3-1.2e4
    Pa low at 1 ms, and the impact's sub-step without its split left 33 Pa at 0.5 V)."""
    dps = []
    for h in (1e-3, 1e-4):
        plant = PneumaticPlant(P, PN, max_step=h)
        plant.set_state((math.copysign(0.2, u), 0.0, math.pi, 0.0, 0.0))
        for _ in range(1000):
            plant.advance(1e-3, P.null_voltage + u)
        assert abs(plant.q1) == REF.half
        dps.append(plant.dp)
    assert abs(dps[0] - dps[1]) < 1.0, dps
