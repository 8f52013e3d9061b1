"""The two-chamber pneumatic drive: its physics, its accuracy, and its fit to the paper's (1)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from pendctl.model import (
    FirstOrderFit,
    Plant,
    PlantParams,
    PneumaticParams,
    PneumaticPlant,
    fit_first_order,
)
from pendctl.model.first_order_fit import first_order_response
from pendctl.model.pneumatic import (
    LITRE_PER_MIN,
    expm2,
    flow_function,
    null_equilibrium,
    orifice_mass_flow,
)
from pendctl.model.pneumatic_response import (
    CALIBRATION_LEVELS,
    air_spring_hz,
    calibrate,
    make_drive,
    small_signal_fit,
    steady_state,
    step_experiment,
)
from tests.conftest import PLAIN, load

PN = PneumaticParams()
RHO0 = PN.reference_density


def params(*overrides) -> PlantParams:
    return PlantParams.from_config(load(*overrides))


def frictionless() -> PlantParams:
    return params("plant.friction.model=none")


def full_state(plant: PneumaticPlant) -> list[float]:
    return [plant.q1, plant.v1, plant.q2, plant.w2, plant.z, plant.pa_abs, plant.pb_abs,
            plant.spool, plant.spool_rate]


# ---------------------------------------------------------------- orifices (ISO 6358)
def test_choked_and_subsonic_flow_follow_iso_6358():
    c, pu = 3.1e-8, 7.0e5
    choked = c * RHO0 * pu  # T = T0: sqrt(T0 / T) = 1
    for pd in (1.0e5, 0.5e5, 0.23 * pu):  # at and below the critical ratio b = 0.23: no dependence on pd
        assert orifice_mass_flow(c, pu, pd, PN) == pytest.approx(choked, rel=1e-12)
    for r in (0.3, 0.5, 0.8, 0.99):
        expected = choked * math.sqrt(1.0 - ((r - 0.23) / 0.77) ** 2)
        assert orifice_mass_flow(c, pu, r * pu, PN) == pytest.approx(expected, rel=1e-12)
    # hotter upstream air: sqrt(T0 / T) less mass for the same conductance
    hot = replace(PN, temperature=2 * PN.reference_temperature)
    assert orifice_mass_flow(c, pu, 1e5, hot) == pytest.approx(choked / math.sqrt(2.0), rel=1e-12)


def test_laminar_region_is_continuous_linear_and_zero_at_equal_pressures():
    b, rl = PN.critical_ratio, PN.laminar_ratio
    below, above = flow_function(rl - 1e-12, b, rl), flow_function(rl + 1e-12, b, rl)
    assert above == pytest.approx(below, rel=1e-6)
    assert flow_function(1.0, b, rl) == 0.0
    r1, r2 = rl + 0.001, rl + 0.003  # linear in (1 - r) up to r = 1: a finite slope, stiffness bounded
    assert flow_function(r1, b, rl) / flow_function(r2, b, rl) == pytest.approx((1 - r1) / (1 - r2))
    # reverse flow is the mirror image
    assert orifice_mass_flow(1e-8, 2e5, 5e5, PN) == -orifice_mass_flow(1e-8, 5e5, 2e5, PN)


def test_catalogue_nominal_flow_and_null_leakage():
    """The catalogue curve at flow_scale 1: 700 l/min +-10 % at 6 -> 5 bar gauge at full stroke,
    about 20 % of it at 1 V; the rig's edges are that times flow_scale, plus the leak; 25 l/min
    at the null, where the chambers balance their mass flows (4.21 bar gauge at 6 bar)."""
    atm = PN.atmosphere
    catalogue = PneumaticPlant(frictionless(), replace(PN, flow_scale=1.0))
    rig = PneumaticPlant(frictionless())
    pc, leak = null_equilibrium(PN)

    def lpm(c):
        return orifice_mass_flow(c, 6e5 + atm, 5e5 + atm, PN) / RHO0 / LITRE_PER_MIN

    full = lpm(catalogue.edge_conductance(1.0) - leak)
    assert 630 <= full <= 770, full
    assert lpm(catalogue.edge_conductance(1.0 / 5.0) - leak) / full == pytest.approx(0.195, abs=0.01)
    assert lpm(catalogue.edge_conductance(0.1 / 5.0) - leak) / full == pytest.approx(0.0027, rel=0.01)
    for s in (0.01, 0.1, 0.3, 0.7, 1.0):
        assert rig.edge_conductance(s) - leak == pytest.approx(
            PN.flow_scale * (catalogue.edge_conductance(s) - leak), rel=1e-12)
    for s in (0.0, -0.2, -1.0):  # an edge closing stays at its leak
        assert rig.edge_conductance(s) == leak
    supply = 2 * orifice_mass_flow(leak, PN.supply_absolute, pc, PN) / RHO0
    assert supply == pytest.approx(PN.null_leakage, rel=1e-9)
    assert pc - atm == pytest.approx(4.21e5, abs=0.01e5)
    assert rig.null_pressure == pytest.approx(pc - atm)
    # the null: no pressure rate, and no mass lost either (in = out on each chamber)
    ra, rb = rig.pressure_rates(0.0, 0.0, pc, pc, 0.0)
    assert abs(ra) < 1e-3 and abs(rb) < 1e-3
    m_in, m_out = orifice_mass_flow(leak, PN.supply_absolute, pc, PN), orifice_mass_flow(leak, pc, atm, PN)
    assert m_in == pytest.approx(m_out, rel=1e-9)


def test_flow_curve_is_validated_and_used_as_given():
    with pytest.raises(ValueError, match="flow_curve"):
        PneumaticParams(flow_curve=((0.0, 0.0), (5.0, 0.9)))
    with pytest.raises(ValueError, match="flow_curve"):
        PneumaticParams(flow_curve=((0.0, 0.0), (2.0, 0.5), (1.0, 0.6), (5.0, 1.0)))
    with pytest.raises(ValueError, match="flow_curve"):
        PneumaticParams(flow_curve=((0.0, 0.0), (2.0, 0.5), (3.0, 0.4), (5.0, 1.0)))
    linear = PneumaticPlant(frictionless(), replace(PN, flow_curve=[[0, 0], [5, 1]]))
    leak = null_equilibrium(PN)[1]
    full = PN.flow_scale * PN.sonic_conductance
    for s in (0.1, 0.5, 0.9):
        assert linear.edge_conductance(s) == pytest.approx(leak + s * full, rel=1e-12)


def test_inline_chamber_rates_equal_the_equations_written_from_the_orifice_formula():
    """Richer & Hurmuzlu's chamber equations, from orifice_mass_flow, against the fast inline
    closure, over random states including chambers above the supply and below atmosphere."""
    rng = np.random.default_rng(7)
    plant = PneumaticPlant(frictionless())
    ps, pr = PN.supply_absolute, PN.atmosphere
    rt = PN.gas_constant * PN.temperature
    for _ in range(400):
        q1, v1 = rng.uniform(-0.25, 0.25), rng.uniform(-2, 2)
        pa, pb = rng.uniform(0.7 * pr, 1.1 * ps, 2)
        x = rng.uniform(-1.2, 1.2)
        gp, gm = plant.edge_conductance(x), plant.edge_conductance(-x)
        va, vb = plant.volumes(q1)

        def rate(pc, vol, g_in, g_out, sign, v1=v1):
            m_in = orifice_mass_flow(g_in, ps, pc, PN)
            m_out = orifice_mass_flow(g_out, pc, pr, PN)
            # what flows in and what flows out, whichever edge it goes through
            inflow, outflow = max(m_in, 0.0) + max(-m_out, 0.0), max(-m_in, 0.0) + max(m_out, 0.0)
            # the net flow at the exponent of the flows' mix: a_in alone charging, a_out alone
            # discharging, zero where the mass balances
            mix = (PN.polytropic_in * inflow + PN.polytropic_out * outflow) / (inflow + outflow)
            net = mix * (inflow - outflow)
            return (rt * net - sign * PN.polytropic_work * pc * PN.piston_area * v1) / vol

        expected = (rate(pa, va, gp, gm, 1.0), rate(pb, vb, gm, gp, -1.0))
        got = plant.pressure_rates(q1, v1, pa, pb, x)
        np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-6)


# ---------------------------------------------------------------- conservation laws
def test_isothermal_chambers_conserve_mass():
    """With every polytropic index 1: d(p V)/dt = R T (m_in - m_out), pointwise."""
    iso = replace(PN, polytropic_in=1.0, polytropic_out=1.0, polytropic_work=1.0)
    plant = PneumaticPlant(frictionless(), iso)
    rng = np.random.default_rng(3)
    rt = iso.gas_constant * iso.temperature
    for _ in range(200):
        q1, v1 = rng.uniform(-0.24, 0.24), rng.uniform(-1.5, 1.5)
        pa, pb = rng.uniform(1.2e5, 6.8e5, 2)
        x = rng.uniform(-1, 1)
        ra, rb = plant.pressure_rates(q1, v1, pa, pb, x)
        va, vb = plant.volumes(q1)
        gp, gm = plant.edge_conductance(x), plant.edge_conductance(-x)
        ps, pr = iso.supply_absolute, iso.atmosphere
        ma = orifice_mass_flow(gp, ps, pa, iso) - orifice_mass_flow(gm, pa, pr, iso)
        mb = orifice_mass_flow(gm, ps, pb, iso) - orifice_mass_flow(gp, pb, pr, iso)
        area = iso.piston_area
        assert va * ra + pa * area * v1 == pytest.approx(rt * ma, rel=1e-9, abs=1e-9)
        assert vb * rb - pb * area * v1 == pytest.approx(rt * mb, rel=1e-9, abs=1e-9)


def mechanical_energy(plant: PneumaticPlant) -> float:
    p = plant.params
    m11, m22, m12 = p.m1 + p.m2, p.m2 * p.L**2 + p.J, -p.m2 * p.L * math.cos(plant.q2)
    kinetic = 0.5 * m11 * plant.v1**2 + m12 * plant.v1 * plant.w2 + 0.5 * m22 * plant.w2**2
    return kinetic + p.m2 * p.g * p.L * math.cos(plant.q2)


def test_closed_valve_air_spring_conserves_energy_and_rings_at_its_frequency():
    """No flow (a leak-free valve at the null), no friction, b = 0: slider, pendulum and the two
    polytropic air springs exchange energy, E = T + V + sum p V / (a - 1), and nothing is lost."""
    sealed = replace(PN, null_leakage=1e-18)
    plant = PneumaticPlant(params("plant.friction.model=none", "plant.b=0"), sealed, max_step=2.5e-4)
    plant.set_state((0.0, 0.3, math.pi, 0.0, 0.0))

    def energy():
        va, vb = plant.volumes(plant.q1)
        gas = (plant.pa_abs * va + plant.pb_abs * vb) / (sealed.polytropic_work - 1.0)
        return mechanical_energy(plant) + gas

    e0 = energy()
    t, q = [], []
    for k in range(3000):
        plant.advance(1e-3, 5.0)
        t.append((k + 1) * 1e-3)
        q.append(plant.q1)
        assert abs(energy() - e0) < 1e-7 * abs(e0)
    swing = 0.5 * plant.params.m1 * 0.3**2
    assert max(abs(v) for v in q) > 0.01 and swing > 0  # it really moved
    # frequency from the upward zero crossings of the slider against the linear air spring
    q = np.array(q)
    ups = np.nonzero((q[:-1] < 0) & (q[1:] >= 0))[0]
    measured = (len(ups) - 1) / (t[ups[-1]] - t[ups[0]])
    # the pendulum hangs on the carriage and swings with it, a second mode: 5 % covers the coupling
    assert measured == pytest.approx(air_spring_hz(plant), rel=0.05)


def test_air_spring_frequency_is_plausible_and_stiffens_toward_the_ends():
    plant = PneumaticPlant(frictionless())
    mid = air_spring_hz(plant)
    assert 2.0 <= mid <= 4.0  # docs/pneumatic-model.md: 2.59 Hz at mid-stroke, 6 bar
    assert air_spring_hz(plant, 0.2) > mid
    assert air_spring_hz(plant, 0.2) == pytest.approx(air_spring_hz(plant, -0.2))


def test_null_command_holds_still_without_drift():
    """Symmetric leaks at the null: equal chamber pressures wherever the slider is, no force."""
    for q0 in (0.0, 0.15, -0.2):
        plant = PneumaticPlant(frictionless())
        plant.set_state((q0, 0.0, math.pi, 0.0, 0.0))
        plant.advance(10.0, 5.0)
        assert abs(plant.q1 - q0) < 1e-9
        assert abs(plant.dp) < 1e-3
        assert abs(plant.pa - plant.null_pressure) < 1e-3


def test_state_pressures_and_transducers():
    plant = PneumaticPlant(frictionless())
    plant.set_state((0.1, 0.0, 0.0, 0.0, 2.0e5))
    assert plant.dp == pytest.approx(2.0e5)
    assert plant.pa - plant.pb == pytest.approx(2.0e5)
    assert 0.5 * (plant.pa + plant.pb) == pytest.approx(plant.null_pressure)
    assert plant.state() == (0.1, 0.0, 0.0, 0.0, pytest.approx(2.0e5))
    plant.set_state((0, 0, 0, 0, 0), mean_pressure=3.0e5)
    assert plant.pa == pytest.approx(3.0e5) and plant.pb == pytest.approx(3.0e5)
    first = Plant(frictionless(), mean_pressure=3.0e5)
    first.set_state((0, 0, 0, 0, 1.0e5))
    assert (first.pa, first.pb) == (3.5e5, 2.5e5)


def test_zero_volts_is_full_flow_and_the_command_is_clamped():
    plant = PneumaticPlant(frictionless())
    assert plant.valve_input(25.0) == pytest.approx(5.0)
    plant.set_state((0.0, 0.0, math.pi, 0.0, 0.0))
    plant.advance(0.3, 0.0)  # full flow one way: chamber B towards supply, A to exhaust
    assert plant.spool == pytest.approx(-1.0, abs=1e-3)
    assert plant.dp < -4.5e5
    assert plant.q1 == -plant.params.stroke / 2  # on the end cap


def test_spool_follows_the_command_at_the_catalogue_cut_off():
    plant = PneumaticPlant(frictionless())
    w = 2 * math.pi * PN.spool_cutoff_hz
    m = ((0.0, 1.0), (-w * w, -2 * PN.spool_damping * w))
    for dt in (1e-4, 1e-3, 5e-3):
        np.testing.assert_allclose(expm2(m, dt), expm(np.array(m) * dt).ravel(), atol=1e-13)
    np.testing.assert_allclose(expm2(((-w, 0.0), (0.0, 0.0)), 1e-3),
                               [math.exp(-w * 1e-3), 0, 0, 1], atol=1e-15)
    plant.set_state((0.0, 0.0, math.pi, 0.0, 0.0))
    plant.advance(0.05, 5.5)
    assert plant.spool == pytest.approx(0.1, rel=1e-4)


def test_parameters_are_validated_by_name():
    with pytest.raises(ValueError, match="flow_scale"):
        PneumaticParams(flow_scale=0.0)
    with pytest.raises(ValueError, match="dead_volume_b"):
        PneumaticParams(dead_volume_b=0.0)
    with pytest.raises(ValueError, match="null_leakage"):
        PneumaticPlant(frictionless(), PneumaticParams(null_leakage=1.0))


# ---------------------------------------------------------------- shared mechanics
def test_mechanics_are_the_first_order_plants_code():
    """Same accel code object, and the same trajectory when both drives push with one force:
    Plant with dp pinned by the matching command, the pneumatic plant with chambers so large
    and a valve so tight that the pressures cannot move; stick friction and the end cap in it."""
    p = params("plant.friction.coulomb=5", "plant.friction.static=8")
    first = Plant(p)
    huge = replace(PN, null_leakage=1e-18, dead_volume_a=1e6, dead_volume_b=1e6)
    pneu = PneumaticPlant(p, huge)
    assert first._accel.__code__ is pneu._accel.__code__
    force = 10.0  # above breakaway: slides to the end cap at (F - Fc) / b
    dp_first = force / p.A
    first.set_state((0.1, 0.0, 0.05, 0.0, dp_first))
    pneu.set_state((0.1, 0.0, 0.05, 0.0, force / huge.piston_area))
    volts = p.null_voltage + dp_first / p.K  # (1) holds dp exactly: K u - dp = 0
    for _ in range(3000):
        first.advance(1e-3, volts)
        pneu.advance(1e-3, p.null_voltage)
        assert pneu.q1 == pytest.approx(first.q1, abs=1e-9)
        assert pneu.q2 == pytest.approx(first.q2, abs=1e-8)
    assert first.q1 == p.stroke / 2 and pneu.q1 == p.stroke / 2


def test_stick_friction_holds_the_pneumatic_slider_below_breakaway():
    p = params("plant.friction.coulomb=5", "plant.friction.static=8", "plant.m2=1e-6")
    for force, moves in ((6.0, False), (12.0, True)):
        plant = PneumaticPlant(p, replace(PN, null_leakage=1e-18, dead_volume_a=1.0, dead_volume_b=1.0))
        plant.set_state((0.0, 0.0, 0.0, 0.0, force / PN.piston_area))
        plant.advance(0.5, p.null_voltage)
        assert (abs(plant.q1) > 1e-3) == moves


# ---------------------------------------------------------------- accuracy
def reference_advance(plant: PneumaticPlant, s: list[float], volts: float, dt: float) -> list[float]:
    u = plant.valve_input(volts)
    sol = solve_ivp(lambda _t, y: plant.derivative(y, u), (0.0, dt), s, method="DOP853",
                    rtol=1e-11, atol=1e-10)
    return list(sol.y[:, -1])


def replay_against_reference(fixed: PneumaticPlant, ref: PneumaticPlant, q0: float,
                             volts, dt: float) -> np.ndarray:
    """Largest |fixed - reference| per state over holds of ``volts``, from rest at q0 with the
    pendulum hanging (stable without a loop); the reference has no end caps: stay off them."""
    fixed.set_state((q0, 0.0, math.pi, 0.0, 0.0))
    s = full_state(fixed)
    err = np.zeros(9)
    for v in volts:
        fixed.advance(dt, v)
        s = reference_advance(ref, s, v, dt)
        err = np.maximum(err, np.abs(np.array(full_state(fixed)) - s))
        assert abs(s[0]) < fixed.params.stroke / 2
    return err


CASES = {
    # name: (friction, hold, start q1, command spread [V], seconds)
    "mid-stroke, +-1.5 V": ("none", "loop", 0.0, 1.5, 2.0),
    "near the end cap, friction on": ("reset_integrator", "loop", 0.22, 1.2, 2.0),
    "blocked, full commands": ("none", "blocked", 0.0, 5.0, 2.0),
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.slow
def test_fixed_step_rk4_within_bounds_of_solve_ivp(name):
    """1 kHz holds of random commands, RK4 at the plant's own sub-steps against DOP853 at
    rtol 1e-11 on the full right-hand side (the spool integrated too, not solved exactly)."""
    friction, hold, q0, spread, seconds = CASES[name]
    p = params(f"plant.friction.model={friction}")
    rng = np.random.default_rng(11)
    hold_s = 0.05 if hold != "blocked" else 0.1
    levels = 5.0 + rng.uniform(-spread, spread, round(seconds / hold_s))
    if hold == "blocked":
        levels = 5.0 + rng.choice([-5.0, 5.0, -2.0, 2.0, 0.3], levels.size)
    volts = np.repeat(levels, round(hold_s * 1000))
    err = replay_against_reference(make_drive(p, PN, hold), make_drive(p, PN, hold), q0, volts, 1e-3)
    assert err[0] < 5e-5, err[0]  # slider [m]
    assert err[2] < 2e-4, err[2]  # pendulum [rad]
    assert max(err[5], err[6]) < 500.0, err[5:7]  # chambers [Pa], of a 0.3-12 bar swing
    assert err[7] < 1e-9  # the spool, solved exactly


# ---------------------------------------------------------------- fit of (1)
def test_fit_recovers_a_known_first_order_response():
    rng = np.random.default_rng(5)
    dt = 1e-3
    u = np.repeat(rng.choice([-0.3, 0.0, 0.2, 0.4], 40), 200)
    dp = first_order_response(u, dt, 0.12, 1.1e5, dp0=1e3)
    fit = fit_first_order(u, dp + rng.normal(0, 300, u.size), dt)
    assert isinstance(fit, FirstOrderFit)
    assert fit.tau == pytest.approx(0.12, rel=0.01)
    assert abs(fit.K / 1.1e5 - 1) < 0.01
    assert fit.vaf > 0.99
    shifted = fit_first_order(u + 0.05, dp, dt, fit_offset=True)
    assert shifted.u0 == pytest.approx(0.05, abs=1e-6)
    assert abs(shifted.K / 1.1e5 - 1) < 1e-6
    with pytest.raises(ValueError, match="never changes"):
        fit_first_order(np.zeros(100), dp[:100], dt)


def test_step_experiment_on_the_first_order_plant_returns_its_own_tau_and_k():
    p = frictionless()
    fit = small_signal_fit(p, None, "loop")
    assert fit.tau == pytest.approx(p.tau, rel=1e-6)
    assert abs(fit.K / p.K - 1) < 1e-6


def test_pneumatic_small_signal_fit_is_the_papers_drive_at_the_null():
    """Around the null at mid-stroke, 6 bar, the slider in a position loop (issue 10's
    `steps` experiment), stick friction off: with calibrate()'s small square wave the fit is
    the paper's tau 0.12 s and K 1.1e5 Pa/V (its calibration); with the experiment's default
    +-0.2 V the loop's kick takes the command into the catalogue curve's steeper segments
    (0.2-0.5 V): more gain, faster."""
    p = frictionless()
    fit = small_signal_fit(p, PN, "loop", levels=CALIBRATION_LEVELS)
    assert fit.tau == pytest.approx(p.tau, rel=0.01)
    assert abs(fit.K / p.K - 1) < 0.01
    assert fit.vaf > 0.999  # (1) describes the small-signal drive well
    tiny = small_signal_fit(p, PN, "loop", levels=(0.01, -0.01))  # the slope at the null itself
    assert tiny.tau == pytest.approx(fit.tau, rel=0.01)
    assert abs(tiny.K / fit.K - 1) < 0.01
    wide = small_signal_fit(p, PN, "loop")
    assert wide.K > 1.2 * fit.K and wide.tau < fit.tau  # measured: 1.43e5 Pa/V, 0.086 s
    rec = step_experiment(make_drive(p, PN, "loop"))
    assert np.abs(rec.q1).max() < 0.05  # the loop held the slider near the centre
    assert np.all(rec.pa > 0) and np.all(rec.pb > 0)


@pytest.mark.slow
def test_supply_pressure_stiffens_the_air_spring_and_raises_the_pressure_gain():
    """Higher supply: shorter tau (the air spring stiffens with pressure) in the loop hold, and
    a larger blocked-carriage pressure gain K; the loop's K (set by volumetric flow through
    the viscous friction, dp = b v / A) moves the other way, and only a little."""
    p = frictionless()
    loop = [small_signal_fit(p, replace(PN, supply_pressure=bar * 1e5), "loop") for bar in (4, 6, 7)]
    blocked = [small_signal_fit(p, replace(PN, supply_pressure=bar * 1e5), "blocked") for bar in (4, 6, 7)]
    assert loop[0].tau > loop[1].tau > loop[2].tau
    assert blocked[0].K < blocked[1].K < blocked[2].K
    assert all(abs(f.K / loop[1].K - 1) < 0.3 for f in loop)


def test_large_commands_saturate_flow_and_pressure():
    plant = PneumaticPlant(frictionless())
    p = plant.params
    small, _ = steady_state(plant, 0.1)
    assert small == pytest.approx(p.K * 0.1, rel=0.1)  # (1) near the null
    dp5, v5 = steady_state(plant, 5.0)
    _, v3 = steady_state(plant, 3.0)
    assert dp5 < PN.supply_pressure and dp5 > 0.9 * PN.supply_pressure  # bounded by the supply
    assert v5 - v3 < 0.05 * v5  # the velocity saturates; (1) would add 67 %
    blocked, _ = steady_state(plant, 2.0, blocked=True)
    # the closed edges keep their null leak: a clamped carriage holds a little under the supply
    assert 0.99 * PN.supply_pressure < blocked < PN.supply_pressure  # measured: 5.96e5 Pa


@pytest.mark.slow
def test_calibrate_finds_dead_volume_and_flow_scale_for_a_target():
    p = frictionless()
    pn, fit = calibrate(p, replace(PN, flow_scale=0.4, dead_volume_a=20e-6, dead_volume_b=20e-6))
    assert fit.tau == pytest.approx(p.tau, rel=0.01)
    assert abs(fit.K / p.K - 1) < 0.01
    assert pn.flow_scale == pytest.approx(PN.flow_scale, rel=0.02)  # the shipped defaults are it
    assert pn.dead_volume_a == pytest.approx(PN.dead_volume_a, rel=0.03)


class ReferencePneumatic(PneumaticPlant):
    """Same equations, each hold integrated by DOP853 at rtol 1e-11 (spool included)."""

    __slots__ = ()

    def advance(self, duration: float, volts: float) -> None:
        s = reference_advance(self, full_state(self), volts, duration)
        (self.q1, self.v1, self.q2, self.w2, self.z, self.pa_abs, self.pb_abs,
         self.spool, self.spool_rate) = s
        self.t += duration


# The LQR and Kalman weights shipped before issue 9's margin retune: at 200 Hz on this rig they
# limit-cycle with the valve slamming 0-10 V; the retuned controller holds with a quiet valve.
PRE_RETUNE = ("controller.lqr.state_max=[0.05,0.5,0.01,0.5,2.0e5]", "controller.lqr.input_max=2.0",
              "estimator.kalman.force_noise=2.0", "estimator.kalman.torque_noise=0.005",
              "estimator.kalman.pressure_noise=2.0e3", "estimator.kalman.slider_noise=2.0e-4",
              "estimator.kalman.angle_noise=5.0e-4", "estimator.kalman.dp_noise=2.0e3")


def _closed_loop(rate: float, cls=PneumaticPlant, overrides: tuple[str, ...] = ()):
    from drivers.sim.backend import SimBackend
    from drivers.sim.rig import SimRig
    from pendctl.simulate import simulate

    cfg = load("plant.friction.model=none", f"controller.rate_hz={rate}", "sensors.adc_bits=16",
               "valve.dac_bits=16", "rig.sensors.slider.noise=0", "rig.sensors.angle.noise=0",
               "rig.sensors.pressure_a.noise=0", "rig.sensors.pressure_b.noise=0",
               "limits.arm_hold_s=0", *overrides)
    rig = SimRig(cfg)
    rig.plant = cls(rig.plant.params)
    rig.plant.set_state((0.0, 0.0, 0.0, 0.0, 0.0))
    return simulate(cfg, 3.0, [(0.2, 0.5)], backend=SimBackend(cfg, rig=rig, mode="lockstep"))


@pytest.mark.slow
def test_closed_loop_on_the_pneumatic_rig_within_1e4_rad_of_solve_ivp():
    """The shipped controller at 1 kHz through pendctl.simulate on a rig whose plant is the
    pneumatic drive, against the same rig with the reference integrator (friction off,
    16-bit converters, no noise)."""
    fixed, reference = _closed_loop(1000.0), _closed_loop(1000.0, ReferencePneumatic)
    assert np.abs(reference.column("angle_rad")).max() > 0.01  # it really moved
    err = np.abs(fixed.column("angle_rad") - reference.column("angle_rad"))
    assert err.max() < 1e-4, err.max()


@pytest.mark.slow
def test_bang_bang_valve_record_replayed_within_bounds_of_solve_ivp():
    """At 200 Hz the pre-retune loop limit-cycles on this rig with the valve slamming 0-10 V
    (a closed-loop comparison there measures the loop's sensitivity, an A/D step flipping,
    not the integrator): replay that valve record open loop, 5 ms holds, through both, the
    pendulum hanging (upright it would fall without the loop)."""
    # the valve-chatter trip would stop that loop within a second: 199 swings in 1 s (a swing on
    # every period at 200 Hz) lets it run here, the record is the point. The plain LQR
    # (conftest.PLAIN): the shipped chatter governor would bound that limit cycle to its 1 V
    # floor (a 4-6 V record, ptp 3.3 V), no bang-bang record to replay
    rec = _closed_loop(200.0, overrides=(*PLAIN, *PRE_RETUNE, "limits.max_valve_swings=199"))
    volts = rec.column("valve_v")
    assert np.ptp(volts[rec.column("t_s") > 1.0]) > 9.0  # it is the slamming record
    p = frictionless()
    err = replay_against_reference(PneumaticPlant(p), PneumaticPlant(p), 0.0, volts, 5e-3)
    # wide open most of the time: the laminar stiffness and the kinks of the opening law bite
    # (measured here on the plain loop's record: 4.0e-5 m, 3.3e-4 rad, 153 Pa)
    assert err[0] < 2e-4, err[0]
    assert err[2] < 5e-4, err[2]
    assert max(err[5], err[6]) < 500.0, err[5:7]
