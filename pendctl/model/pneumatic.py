"""A two-chamber pneumatic drive: the rig's truth where the paper's (1) is its first-order fit.

The slider mechanics (A.1), (A.2), stick friction and end caps are the same code as the
first-order :class:`~pendctl.model.plant.Plant` (:class:`~pendctl.model.plant.SliderPendulum`);
only the piston force differs: F = A (pA - pB) from two chambers of compressible air fed by
the proportional valve.

Chambers (Richer & Hurmuzlu, "A high performance pneumatic force actuator system: Part I",
J. Dyn. Sys. Meas. Control 122(3):416-425, 2000), absolute pressures inside::

    dpA/dt = (R T / VA) a(m_in,A, m_out,A) (m_in,A - m_out,A) - a_w pA A q1' / VA
    dpB/dt = (R T / VB) a(m_in,B, m_out,B) (m_in,B - m_out,B) + a_w pB A q1' / VB
    VA = V0A + A (L/2 + q1),  VB = V0B + A (L/2 - q1)
    a(m_in, m_out) = (a_in m_in + a_out m_out) / (m_in + m_out)

with a_in = 1.4 (charging close to adiabatic), a_out = 1 (discharging close to isothermal)
and a_w = 1.2 on the piston work, their values; V0 is the dead volume of the end caps,
fittings, the valve's ports and the tubing. Chamber A is the one that pushes +q1.

The exponents: Richer & Hurmuzlu's come from a chamber charging (inflow only) or discharging
(outflow only), written a_in m_in - a_out m_out. Applied to a chamber that fills and vents at once (both edges
leak at the null) that form is not mass-consistent: its steady state, a_in m_in = a_out m_out,
has the chamber losing 40 % more mass than it gains at constant pressure, volume and
temperature (4.91 bar gauge at 6 bar where the mass balances at 4.21). Here the exponent
multiplies the NET flow: the chamber as a whole charges or discharges, and its exponent is
the two flows' mix, a_in with only inflow and a_out with only outflow (their model exactly),
1.2 where both are equal. So the pressure stands still exactly where the mass does (the
null's steady state keeps its mass), and the rate is smooth through the null, unlike a
switch on the net flow's sign (which gives the same steady state with a kink in it). The
chamber's temperature stays the model's T: an energy equation with T as a state would refine
the transients, not the steady state (inflow at supply temperature and outflow at chamber
temperature balance when the mass does).

End caps: with the slider pressed on a cap (at the cap, at rest, pushed into it) a sub-step
uses no piston work in any RK4 stage: the shared mechanics lets the stages' velocities grow
into the cap and clamps them afterwards, which must not leak into the pressures.

Valve: a 5/3 proportional spool (FESTO MPYE-5-1/8-HF-010-B). Each of its four metering
edges (P->A, A->R, P->B, B->R) is an orifice with the ISO 6358 flow characteristic
(sonic conductance C, critical pressure ratio b; Sanville's form as ISO 6358 and e.g.
MathWorks' "Orifice ISO 6358 (G)" and MapleSim's "Air Orifice ISO6358" state it)::

    m = C rho0 pu sqrt(T0/T)                                pd/pu <= b        (choked)
    m = C rho0 pu sqrt(T0/T) sqrt(1 - ((pd/pu - b)/(1 - b))^2)   b < pd/pu <= r_lam  (subsonic)
    m = C rho0 pu sqrt(T0/T) k_lam (1 - pd/pu) / (1 - r_lam)     pd/pu > r_lam    (laminar)

The laminar line that ISO 6358 allows near pd/pu = 1 (continuous at r_lam) removes the
subsonic curve's infinite slope there, so fixed-step RK4 stays stable. An edge's C follows
the spool position s in [-1, 1] (s = command / 5 V through second-order spool dynamics at
the catalogue cut-off): C = c_leak + flow_scale C_full share(5 V s) on the side where the
edge opens, c_leak on the other. share() is the catalogue's flow curve (flow at 6 -> 5 bar
against the setpoint voltage, piecewise linear in ``flow_curve``): a low-gain zone of about
+-0.5 V rising gradually (2.7 %/V to 0.2 V, 7 %/V to 0.35 V, 16 %/V to 0.5 V), then 31 %/V
to 1.33 V and about 19 %/V to full stroke. c_leak is the clearance leak of every edge, set by
the catalogue's leakage at the null (both edges of a chamber slightly open); it sets the null
pressure and supply consumption, not the slope. flow_scale is not published: it is calibrated
so that the drive's small-signal fit around the null matches the paper's K (and the dead
volumes its tau; see :mod:`pendctl.model.pneumatic_response` and docs/pneumatic-model.md).

Sources (every :class:`PneumaticParams` default names its own): FESTO MPYE-5 catalogue
(nominal flow 700 l/min for the G1/8-HF, cut-off ~95 Hz, leakage <= 25 l/min, 0-10 V with
5 V mid; sonic conductance printed only for the 1/4 size, C = 6.25 l/(s bar), b = 0.23);
SMC CY1S15 catalogue (piston area 176.7 mm^2, 0.18-0.7 MPa); the paper (supply 6 bar);
ISO 8778 reference atmosphere (20 C, 100 kPa, rho0 = 1.185 kg/m^3); assumptions where said.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import pairwise

from pendctl.config.rig import flow_curve_problem
from pendctl.model.params import PlantParams
from pendctl.model.plant import SliderPendulum

LITRE_PER_MIN = 1.0e-3 / 60.0  # [m^3/s]
L_PER_S_BAR = 1.0e-3 / 1.0e5  # sonic conductance l/(s bar) -> m^3/(s Pa)
# FESTO MPYE-5 catalogue (2006/03, p. 1.5-5): flow at 6 -> 5 bar against the setpoint voltage,
# share of the nominal flow against volts from the 5 V null, read from its graph: about
# 2.7 %/V within 0.2 V, 7 %/V to 0.35 V, 16 %/V to 0.5 V, 31 %/V to 1.33 V, 18-25 %/V beyond
CATALOGUE_FLOW_CURVE = ((0.0, 0.0), (0.2, 0.0054), (0.35, 0.0159), (0.5, 0.0399), (1.33, 0.2972),
                        (3.0, 0.64), (5.0, 1.0))
LAMINAR_STIFF_H = 0.5  # longest sub-step times the fastest chamber relaxation rate
SPOOL_OVERSHOOT = 0.05  # margin on the spool's reach within a hold, fraction of its stroke


@dataclass(frozen=True, slots=True)
class PneumaticParams:
    """The valve, cylinder and air of the simulated rig, SI units (pressures as said)."""

    # paper: "The working pressure is set up to 6 bar" (gauge)
    supply_pressure: float = 6.0e5  # [Pa gauge]
    atmosphere: float = 101_325.0  # exhaust and ambient [Pa absolute] (assumption: sea level)
    temperature: float = 293.15  # supply and chamber air [K] (assumption: 20 C, no heating)
    gas_constant: float = 287.05  # dry air [J/(kg K)]
    reference_density: float = 1.185  # rho0 of ISO 6358 at the ISO 8778 ANR atmosphere [kg/m^3]
    reference_temperature: float = 293.15  # T0 of ISO 6358 [K]
    # estimate: the catalogue prints C = 6.25 l/(s bar) for the MPYE-5-1/4 only; scaled by the
    # nominal flows (700 l/min for the 1/8-HF against 1400 l/min), C = 3.1 l/(s bar); with
    # b = 0.23 it gives 756 l/min ANR at 6 -> 5 bar, inside the catalogue's 700 l/min +-10 %
    sonic_conductance: float = 3.1 * L_PER_S_BAR  # each edge at full spool stroke [m^3/(s Pa)]
    critical_ratio: float = 0.23  # b of ISO 6358 (catalogue, MPYE-5-1/4)
    laminar_ratio: float = 0.995  # r_lam, ISO 6358's laminar region above it (0.995-0.999)
    # catalogue: "leakage up to 25 l/min" with the spool centred: total supply consumption; the
    # model gives each edge the same clearance leak, at the null and closing (assumption)
    null_leakage: float = 25.0 * LITRE_PER_MIN  # [m^3/s ANR]
    # catalogue: each metering edge's opening against the command from the null, the flow
    # curve at 6 -> 5 bar (FESTO MPYE-5, 2006/03, p. 1.5-5) read as (volts, share of nominal)
    flow_curve: tuple[tuple[float, float], ...] = CATALOGUE_FLOW_CURVE
    # calibrated: the catalogue curve's scale on this rig (the valve's tolerance, supply line
    # and fittings); pneumatic_response.calibrate sets it for the paper's K = 1.1e5 Pa/V
    flow_scale: float = 0.733
    spool_full_scale: float = 5.0  # command from the null to full stroke [V] (catalogue: 0-10 V, 5 V mid)
    spool_cutoff_hz: float = 95.0  # catalogue: cut-off at full stroke, G1/8 size [Hz]
    spool_damping: float = 0.7  # assumption: second-order spool, damping ratio
    spool_order: int = 2  # 2: second-order spool at the cut-off; 1: first-order lag
    piston_area: float = 176.7e-6  # SMC CY1S15 catalogue [m^2] (the paper rounds to 1.8e-4)
    # not published: end cap, fittings, the valve's port and the tubing, per side; calibrated
    # so that the small-signal fit gives the paper's tau = 0.12 s (tau goes as the chamber
    # volume: the air spring against the viscous friction b). 50.5 cm^3 is about 1.5 m of
    # 6 mm bore tube (42 cm^3) and 8 cm^3 of ports: the paper's valve sits on the bench
    dead_volume_a: float = 50.5e-6  # [m^3]
    dead_volume_b: float = 50.5e-6  # [m^3]
    polytropic_in: float = 1.4  # a_in, Richer & Hurmuzlu (2000): the inflow's share of the exponent
    polytropic_out: float = 1.0  # a_out, Richer & Hurmuzlu (2000): the outflow's
    polytropic_work: float = 1.2  # a on the piston work term, Richer & Hurmuzlu (2000)

    def __post_init__(self) -> None:
        checks = (
            ("supply_pressure", self.supply_pressure > 0.0, "> 0 (gauge)"),
            ("atmosphere", self.atmosphere > 0.0, "> 0"),
            ("temperature", self.temperature > 0.0, "> 0 K"),
            ("sonic_conductance", self.sonic_conductance > 0.0, "> 0"),
            ("critical_ratio", 0.0 < self.critical_ratio < self.laminar_ratio, "in (0, laminar_ratio)"),
            ("laminar_ratio", self.laminar_ratio < 1.0, "< 1"),
            ("null_leakage", self.null_leakage > 0.0, "> 0"),
            ("flow_scale", math.isfinite(self.flow_scale) and self.flow_scale > 0.0, "> 0"),
            ("spool_full_scale", self.spool_full_scale > 0.0, "> 0 V"),
            ("spool_cutoff_hz", self.spool_cutoff_hz > 0.0, "> 0 Hz"),
            ("spool_damping", self.spool_damping > 0.0, "> 0"),
            ("spool_order", self.spool_order in (1, 2), "1 or 2"),
            ("piston_area", self.piston_area > 0.0, "> 0"),
            ("dead_volume_a", self.dead_volume_a > 0.0, "> 0"),
            ("dead_volume_b", self.dead_volume_b > 0.0, "> 0"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"{name}: got {getattr(self, name)!r}, expected {expected}")
        curve = tuple((float(v), float(q)) for v, q in self.flow_curve)
        problem = flow_curve_problem(curve, self.spool_full_scale)
        if problem:
            raise ValueError(f"flow_curve: {problem}")
        object.__setattr__(self, "flow_curve", curve)

    @property
    def supply_absolute(self) -> float:
        return self.supply_pressure + self.atmosphere


def flow_function(r: float, b: float, r_lam: float) -> float:
    """ISO 6358's m / (C rho0 pu sqrt(T0/T)) at pressure ratio r = pd/pu in [0, 1]."""
    if r <= b:
        return 1.0
    if r <= r_lam:
        y = (r - b) / (1.0 - b)
        return math.sqrt(1.0 - y * y)
    y = (r_lam - b) / (1.0 - b)
    return math.sqrt(1.0 - y * y) * (1.0 - r) / (1.0 - r_lam)


def orifice_mass_flow(c: float, pu: float, pd: float, p: PneumaticParams) -> float:
    """Mass flow [kg/s] from pressure pu to pd [Pa absolute] through conductance c (signed)."""
    if pd > pu:
        return -orifice_mass_flow(c, pd, pu, p)
    scale = p.reference_density * math.sqrt(p.reference_temperature / p.temperature)
    return c * scale * pu * flow_function(pd / pu, p.critical_ratio, p.laminar_ratio)


def null_equilibrium(p: PneumaticParams) -> tuple[float, float]:
    """(chamber pressure [Pa absolute], leak conductance of each edge [m^3/(s Pa)]) at the null.

    With the spool centred all four edges leak through the same conductance c; a chamber
    settles where its mass flows balance, m_in = m_out (the flows scale with c, so the
    pressure does not depend on it, nor on the polytropic exponents: they multiply the
    net flow), and c then follows from the catalogue leakage: the supply's consumption
    through both chambers.
    """
    from scipy.optimize import brentq  # here: the daemon on a first-order rig never needs it

    ps, pr = p.supply_absolute, p.atmosphere

    def balance(pc):
        return orifice_mass_flow(1.0, ps, pc, p) - orifice_mass_flow(1.0, pc, pr, p)

    pc = brentq(balance, pr * (1 + 1e-9), ps * (1 - 1e-9), xtol=1e-6, rtol=1e-14)
    per_unit = orifice_mass_flow(1.0, ps, pc, p)  # kg/s per unit conductance, one chamber
    return pc, p.null_leakage * p.reference_density / (2.0 * per_unit)


def polytropic_net(m_in: float, m_out: float, a_in: float, a_out: float) -> float:
    """a (m_in - m_out): the chamber's net mass flow [kg/s] times its polytropic exponent, the
    inflow's a_in and the outflow's a_out weighted by their shares (m_in, m_out >= 0).

    One edge open (Richer & Hurmuzlu's experiments): a_in m_in or -a_out m_out, their model.
    Both open: zero exactly where the mass balances, so a steady chamber keeps its mass.
    """
    total = m_in + m_out
    if total <= 0.0:
        return 0.0
    return (a_in * m_in + a_out * m_out) * (m_in - m_out) / total


def expm2(m: tuple[tuple[float, float], tuple[float, float]], dt: float) -> tuple[float, float, float, float]:
    """exp(m dt) of a real 2x2 matrix, flattened row by row: e^s (cosh d I + sinh(d)/d (A - s I))
    with A = m dt, s = tr(A)/2, d^2 = s^2 - det(A) (cos and sin where d^2 < 0)."""
    a, b, c, d = m[0][0] * dt, m[0][1] * dt, m[1][0] * dt, m[1][1] * dt
    s = 0.5 * (a + d)
    q = s * s - (a * d - b * c)
    r = math.sqrt(abs(q))
    if r < 1e-6:
        ch, sh = 1.0 + 0.5 * q, 1.0 + q / 6.0
    elif q > 0.0:
        ch, sh = math.cosh(r), math.sinh(r) / r
    else:
        ch, sh = math.cos(r), math.sin(r) / r
    e = math.exp(s)
    return (e * (ch + sh * (a - s)), e * sh * b, e * sh * c, e * (ch + sh * (d - s)))


class PneumaticPlant(SliderPendulum):
    """Slider and pendulum driven by two air chambers and a proportional spool valve.

    The public surface matches :class:`~pendctl.model.plant.Plant`: t, q1, v1, q2, w2, dp,
    z, pa and pb (gauge [Pa]), ``advance(duration, volts)`` under a zero-order hold,
    ``set_state``, ``flick``, ``state()``, ``max_step``; plus ``spool`` (position, fraction
    of full stroke) and ``spool_rate`` [1/s].
    """

    __slots__ = (
        "_area",
        "_edge",
        "_edges",
        "_hold",
        "_lam_rate",
        "_leak",
        "_phi_cache",
        "_rates",
        "_spool_m",
        "_stiff_bound",
        "null_pressure",
        "pa_abs",
        "pb_abs",
        "pneumatic",
        "spool",
        "spool_rate",
    )

    def __init__(self, params: PlantParams, pneumatic: PneumaticParams | None = None,
                 max_step: float = 1e-3):
        super().__init__(params, max_step)
        pn = pneumatic if pneumatic is not None else PneumaticParams()
        self.pneumatic = pn
        self._area = pn.piston_area
        pc, leak = null_equilibrium(pn)
        self._leak = leak
        self.null_pressure = pc - pn.atmosphere  # gauge [Pa]
        if leak >= pn.sonic_conductance * pn.flow_scale:
            raise ValueError(f"null_leakage: got {pn.null_leakage!r} m^3/s, expected a leak "
                             "smaller than the valve's full flow (leak < sonic_conductance)")
        self._edge, self._edges = self._make_edge()
        self._rates = self._make_rates()
        # fastest chamber relaxation per unit conductance over volume (laminar slope, a_in)
        y = (pn.laminar_ratio - pn.critical_ratio) / (1.0 - pn.critical_ratio)
        k_lam = math.sqrt(1.0 - y * y) / (1.0 - pn.laminar_ratio)
        rho = pn.reference_density * math.sqrt(pn.reference_temperature / pn.temperature)
        self._lam_rate = (max(pn.polytropic_in, pn.polytropic_out) * pn.gas_constant
                          * pn.temperature * rho * k_lam)
        w = 2.0 * math.pi * pn.spool_cutoff_hz
        if pn.spool_order == 2:
            self._spool_m = ((0.0, 1.0), (-w * w, -2.0 * pn.spool_damping * w))
        else:
            self._spool_m = ((-w, 0.0), (0.0, 0.0))
        self._stiff_bound = self._lam_rate / min(pn.dead_volume_a, pn.dead_volume_b)
        self._hold = (-1.0, 1)  # (duration, mechanical sub-steps) of the last hold
        self._phi_cache: tuple = (-1.0, (), ())  # (h, exp(M h/2), exp(M h)) of the last sub-step
        self.spool = self.spool_rate = 0.0
        self.pa_abs = self.pb_abs = pc

    # ------------------------------------------------------------------ state
    @property
    def pa(self) -> float:
        """Chamber A, gauge [Pa], as its transducer reads it."""
        return self.pa_abs - self.pneumatic.atmosphere

    @property
    def pb(self) -> float:
        return self.pb_abs - self.pneumatic.atmosphere

    @property
    def dp(self) -> float:
        """pA - pB [Pa]: the paper's x5."""
        return self.pa_abs - self.pb_abs

    def state(self) -> tuple[float, float, float, float, float]:
        """The paper's five states [q1, q1', q2, q2', dp]."""
        return (self.q1, self.v1, self.q2, self.w2, self.pa_abs - self.pb_abs)

    def set_state(self, x: tuple[float, ...] | list[float], z: float = 0.0,
                  mean_pressure: float | None = None, spool: float = 0.0) -> None:
        """q1, v1, q2, w2 from x, and the chambers at mean +- x5/2 (gauge mean [Pa]; None =
        the null equilibrium); the spool at rest at ``spool``."""
        self.q1, self.v1, self.q2, self.w2, dp = (float(v) for v in x[:5])
        mean = (self.null_pressure if mean_pressure is None else mean_pressure) + self.pneumatic.atmosphere
        self.pa_abs, self.pb_abs = mean + 0.5 * dp, mean - 0.5 * dp
        self.z = z
        self.spool, self.spool_rate = float(spool), 0.0

    def volumes(self, q1: float) -> tuple[float, float]:
        """Chamber volumes [m^3] at slider position q1, dead volumes included."""
        pn, half = self.pneumatic, self._half_stroke
        return (pn.dead_volume_a + self._area * (half + q1),
                pn.dead_volume_b + self._area * (half - q1))

    def edge_conductance(self, s: float) -> float:
        """Sonic conductance [m^3/(s Pa)] of a metering edge opened by spool position s."""
        return self._edge(s)

    def pressure_rates(self, q1: float, v1: float, pa_abs: float, pb_abs: float,
                       spool: float) -> tuple[float, float]:
        """(dpA/dt, dpB/dt) [Pa/s] with the spool at ``spool`` (fraction of full stroke)."""
        gp, gm = self._edges(spool)
        return self._rates(q1, v1, pa_abs, pb_abs, gp, gm)

    def derivative(self, s: tuple[float, ...] | list[float], u: float) -> tuple[float, ...]:
        """d/dt of [q1, v1, q2, w2, z, pA, pB, spool, spool_rate] at command u = V - null:
        the whole right-hand side, for a reference integrator (advance() solves the spool
        exactly instead)."""
        q1, v1, q2, w2, z, pa, pb, x, xd = s
        a1, a2, zdot = self._accel(q2, v1, w2, self._area * (pa - pb), z)
        dpa, dpb = self.pressure_rates(q1, v1, pa, pb, x)
        c = self._command(u)
        (m00, m01), (m10, m11) = self._spool_m
        return (v1, a1, w2, a2, zdot, dpa, dpb, m00 * (x - c) + m01 * xd, m10 * (x - c) + m11 * xd)

    # ------------------------------------------------------------------ model pieces
    def _command(self, u: float) -> float:
        c = u / self.pneumatic.spool_full_scale
        return 1.0 if c > 1.0 else (-1.0 if c < -1.0 else c)

    def _make_edge(self):
        """Conductance of an edge against its signed opening s: the leak c at and below
        the null, c plus the flow curve's share of the full conductance above it."""
        from bisect import bisect_right

        pn = self.pneumatic
        leak, cfull = self._leak, pn.sonic_conductance * pn.flow_scale
        xs = [v / pn.spool_full_scale for v, _ in pn.flow_curve]
        ys = [cfull * q for _, q in pn.flow_curve]
        slopes = [(y1 - y0) / (x1 - x0)
                  for (x0, x1), (y0, y1) in zip(pairwise(xs), pairwise(ys), strict=True)]
        x1 = xs[1]
        s1 = slopes[0]
        top = leak + cfull

        def opening(s):
            if s < x1:  # the first segment: the small-signal path
                return leak + s1 * s
            if s >= 1.0:
                return top
            i = bisect_right(xs, s) - 1
            return leak + ys[i] + slopes[i] * (s - xs[i])

        def edge(s):
            return opening(s) if s > 0.0 else leak

        def edges(x):
            """(P->A and B->R, A->R and P->B) at spool position x: one call for all four."""
            if x > 0.0:
                return opening(x), leak
            if x < 0.0:
                return leak, opening(-x)
            return leak, leak
        return edge, edges

    def _make_rates(self):
        """The chamber equations as one closure over constants, the usual flow directions
        (supply -> chamber -> exhaust) inline; the reverse ones (a chamber above the supply
        or below the atmosphere) go through :func:`orifice_mass_flow`."""
        pn = self.pneumatic
        ps, pr = pn.supply_absolute, pn.atmosphere
        b, rl = pn.critical_ratio, pn.laminar_ratio
        ib = 1.0 / (1.0 - b)
        yl = (rl - b) * ib
        kl = math.sqrt(1.0 - yl * yl) / (1.0 - rl)
        rho = pn.reference_density * math.sqrt(pn.reference_temperature / pn.temperature)
        rt = pn.gas_constant * pn.temperature
        ain, aout, aw = pn.polytropic_in, pn.polytropic_out, pn.polytropic_work
        fill_scale = rt * rho * ps  # R T m / C at a choked supply edge
        vent_scale = rt * rho  # R T m / (C pu) at a choked exhaust edge
        inv_ps = 1.0 / ps
        area, half = self._area, self._half_stroke
        va0, vb0 = pn.dead_volume_a + area * half, pn.dead_volume_b + area * half
        sqrt = math.sqrt

        def reverse(pc, g_in, g_out):
            """R T a (m_in - m_out) for a chamber outside [atmosphere, supply]: edges that flow
            backwards count on the other side."""
            f_in = orifice_mass_flow(g_in, ps, pc, pn)
            f_out = orifice_mass_flow(g_out, pc, pr, pn)
            m_in = (f_in if f_in > 0.0 else 0.0) + (-f_out if f_out < 0.0 else 0.0)
            m_out = (-f_in if f_in < 0.0 else 0.0) + (f_out if f_out > 0.0 else 0.0)
            return rt * polytropic_net(m_in, m_out, ain, aout)

        def net(pc, g_in, g_out):
            """R T a (m_in - m_out) of a chamber at pc filling through g_in and venting
            through g_out: ISO 6358 on both edges, with the laminar line; the exponent is
            the flows' mix (:func:`polytropic_net`)."""
            if not pr <= pc <= ps:
                return reverse(pc, g_in, g_out)
            r = pc * inv_ps  # supply edge
            if r <= b:
                mi = g_in * fill_scale
            elif r <= rl:
                y = (r - b) * ib
                mi = g_in * fill_scale * sqrt(1.0 - y * y)
            else:
                mi = g_in * fill_scale * kl * (1.0 - r)
            r = pr / pc  # exhaust edge
            if r <= b:
                mo = g_out * vent_scale * pc
            elif r <= rl:
                y = (r - b) * ib
                mo = g_out * vent_scale * pc * sqrt(1.0 - y * y)
            else:
                mo = g_out * vent_scale * pc * kl * (1.0 - r)
            total = mi + mo
            if total <= 0.0:
                return 0.0
            return (ain * mi + aout * mo) * (mi - mo) / total

        def rates(q1, v1, pa, pb, gp, gm):
            """(dpA/dt, dpB/dt): A fills through gp and vents through gm, B the other way."""
            work = area * v1
            return ((net(pa, gp, gm) - aw * pa * work) / (va0 + area * q1),
                    (net(pb, gm, gp) + aw * pb * work) / (vb0 - area * q1))
        return rates

    def _spool_transition(self, h: float) -> tuple:
        """exp(M h/2) and exp(M h) of the spool's error dynamics, cached per sub-step length."""
        got = self._phi_cache
        if got[0] != h:
            got = self._phi_cache = (h, expm2(self._spool_m, 0.5 * h), expm2(self._spool_m, h))
        return got[1], got[2]

    def _pressure_substeps(self, duration: float, g: float) -> int:
        """Sub-steps that keep h times the fastest chamber relaxation rate (the laminar
        slope of an edge of conductance g, over the smallest volume the slider can reach
        in this hold) within LAMINAR_STIFF_H."""
        va, vb = self.volumes(self.q1)
        vmin = min(va, vb) - self._area * abs(self.v1) * duration
        vfloor = min(self.pneumatic.dead_volume_a, self.pneumatic.dead_volume_b)
        rate = self._lam_rate * g / (vmin if vmin > vfloor else vfloor)
        return max(1, math.ceil(duration * rate / LAMINAR_STIFF_H - 1e-9))

    # ------------------------------------------------------------------ integration
    def _step(self, s: tuple, x: float, xd: float, c: float, h: float) -> tuple:
        """One RK4 sub-step of length h from s = (q1, v1, q2, w2, z, pa, pb), the spool at
        (x, xd) heading for c; no piston work if it starts pressed on a cap. The slow path
        (impacts only) of the loop in :meth:`advance`, same stages, then the clips."""
        q1, v1, q2, w2, z, pa, pb = s
        accel, rates, edges, area = self._accel, self._rates, self._edges, self._area
        end = self._half_stroke
        m = self._spool_m
        e = x - c
        p00, p01, _, _ = expm2(m, 0.5 * h)
        f00, f01, _, _ = expm2(m, h)
        g0, gm, g1 = edges(x), edges(c + p00 * e + p01 * xd), edges(c + f00 * e + f01 * xd)
        hh, h6 = 0.5 * h, h / 6.0
        a1, b1, c1 = accel(q2, v1, w2, area * (pa - pb), z)
        w = 0.0 if (q1 >= end or q1 <= -end) and v1 == 0.0 and a1 * q1 > 0.0 else 1.0
        ra1, rb1 = rates(q1, v1, pa, pb, *g0)
        v2, w2b = v1 + hh * a1, w2 + hh * b1
        pa2, pb2 = pa + hh * ra1, pb + hh * rb1
        a2, b2, c2 = accel(q2 + hh * w2, v2, w2b, area * (pa2 - pb2), z + hh * c1)
        ra2, rb2 = rates(q1 + hh * v1, w * v2, pa2, pb2, *gm)
        v3, w3 = v1 + hh * a2, w2 + hh * b2
        pa3, pb3 = pa + hh * ra2, pb + hh * rb2
        a3, b3, c3 = accel(q2 + hh * w2b, v3, w3, area * (pa3 - pb3), z + hh * c2)
        ra3, rb3 = rates(q1 + w * hh * v2, w * v3, pa3, pb3, *gm)
        v4, w4 = v1 + h * a3, w2 + h * b3
        pa4, pb4 = pa + h * ra3, pb + h * rb3
        a4, b4, c4 = accel(q2 + h * w3, v4, w4, area * (pa4 - pb4), z + h * c3)
        ra4, rb4 = rates(q1 + w * h * v3, w * v4, pa4, pb4, *g1)
        q1 += h6 * (v1 + 2.0 * (v2 + v3) + v4)
        v1 += h6 * (a1 + 2.0 * (a2 + a3) + a4)
        q2 += h6 * (w2 + 2.0 * (w2b + w3) + w4)
        w2 += h6 * (b1 + 2.0 * (b2 + b3) + b4)
        pa += h6 * (ra1 + 2.0 * (ra2 + ra3) + ra4)
        pb += h6 * (rb1 + 2.0 * (rb2 + rb3) + rb4)
        if self.friction_on:
            z0 = self._z0
            z += h6 * (c1 + 2.0 * (c2 + c3) + c4)
            z = z0 if z > z0 else (-z0 if z < -z0 else z)
        if q1 > end or q1 < -end:
            q1, v1 = self._end_stop(q1, v1)
        return q1, v1, q2, w2, z, pa, pb

    def _split_at_cap(self, start: tuple, q1_past: float, c: float, h: float) -> tuple:
        """The chamber pressures (pa, pb) of a sub-step in which the slider reached a cap,
        redone in two parts: free up to the moment it got there (linear in position between
        the sub-step's ends), stopped on it after, so the pressures see the piston's work up
        to the cap and none past it. The mechanics keep the whole sub-step's result, clamped,
        as the first-order drive's do (the shared SliderPendulum code)."""
        q1, x, xd = start[0], start[7], start[8]
        cap = self._half_stroke if q1_past > 0.0 else -self._half_stroke
        f = (cap - q1) / (q1_past - q1)
        f = 0.0 if f < 0.0 else (1.0 if f > 1.0 else f)
        s = self._step(start[:7], x, xd, c, f * h)
        q1, v1 = s[0], s[1]
        if -self._half_stroke < q1 < self._half_stroke:  # the linear estimate fell just short
            q1 = cap
        if v1 * q1 > 0.0:
            v1 = 0.0
        e = x - c
        f00, f01, f10, f11 = expm2(self._spool_m, f * h)
        x, xd = c + f00 * e + f01 * xd, f10 * e + f11 * xd
        return self._step((q1, v1, *s[2:]), x, xd, c, (1.0 - f) * h)[5:]

    def advance(self, duration: float, volts: float) -> None:
        """Hold the valve command for ``duration`` seconds (zero-order hold).

        RK4 on the mechanics and the chamber pressures; the spool, linear under a held
        command, is solved exactly and fed to the stages as a known function of time."""
        if duration <= 0.0:
            return
        c = self._command(self.valve_input(volts))
        if duration != self._hold[0]:
            self._hold = (duration, self._substeps(duration))
        n = self._hold[1]
        x = self.spool
        # the widest opening this hold reaches (the spool overshoots a step by < 5 %)
        reach = (abs(x) if abs(x) > abs(c) else abs(c)) + SPOOL_OVERSHOOT
        g = self._edge(reach if reach < 1.0 else 1.0)
        if duration * g * self._stiff_bound > LAMINAR_STIFF_H:  # else one step is short enough
            n = max(n, self._pressure_substeps(duration, g))
        h = duration / n
        hh = 0.5 * h
        h6 = h / 6.0
        (p00, p01, _, _), (f00, f01, f10, f11) = self._spool_transition(h)
        accel, rates, edges = self._accel, self._rates, self._edges
        area = self._area
        clip = self.friction_on
        z0 = self._z0
        end, stop = self._half_stroke, self._angle_stop
        q1, v1, q2, w2, z = self.q1, self.v1, self.q2, self.w2, self.z
        pa, pb = self.pa_abs, self.pb_abs
        xd = self.spool_rate
        g1p, g1m = edges(x)
        for _ in range(n):
            start = (q1, v1, q2, w2, z, pa, pb, x, xd)
            e = x - c
            xm = c + p00 * e + p01 * xd
            x, xd = c + f00 * e + f01 * xd, f10 * e + f11 * xd
            gmp, gmm = edges(xm)
            g0p, g0m = g1p, g1m
            g1p, g1m = edges(x)
            a1, b1, c1 = accel(q2, v1, w2, area * (pa - pb), z)
            # pressed on an end cap: the piston stands still through the sub-step whatever the
            # stages' velocities (the mechanics clamps them afterwards), so no piston work
            m = 0.0 if (q1 >= end or q1 <= -end) and v1 == 0.0 and a1 * q1 > 0.0 else 1.0
            ra1, rb1 = rates(q1, v1, pa, pb, g0p, g0m)
            v2, w2b = v1 + hh * a1, w2 + hh * b1
            pa2, pb2 = pa + hh * ra1, pb + hh * rb1
            a2, b2, c2 = accel(q2 + hh * w2, v2, w2b, area * (pa2 - pb2), z + hh * c1)
            ra2, rb2 = rates(q1 + hh * v1, m * v2, pa2, pb2, gmp, gmm)
            v3, w3 = v1 + hh * a2, w2 + hh * b2
            pa3, pb3 = pa + hh * ra2, pb + hh * rb2
            a3, b3, c3 = accel(q2 + hh * w2b, v3, w3, area * (pa3 - pb3), z + hh * c2)
            ra3, rb3 = rates(q1 + m * hh * v2, m * v3, pa3, pb3, gmp, gmm)
            v4, w4 = v1 + h * a3, w2 + h * b3
            pa4, pb4 = pa + h * ra3, pb + h * rb3
            a4, b4, c4 = accel(q2 + h * w3, v4, w4, area * (pa4 - pb4), z + h * c3)
            ra4, rb4 = rates(q1 + m * h * v3, m * v4, pa4, pb4, g1p, g1m)
            q1 += h6 * (v1 + 2.0 * (v2 + v3) + v4)
            v1 += h6 * (a1 + 2.0 * (a2 + a3) + a4)
            q2 += h6 * (w2 + 2.0 * (w2b + w3) + w4)
            w2 += h6 * (b1 + 2.0 * (b2 + b3) + b4)
            pa += h6 * (ra1 + 2.0 * (ra2 + ra3) + ra4)
            pb += h6 * (rb1 + 2.0 * (rb2 + rb3) + rb4)
            if clip:
                z += h6 * (c1 + 2.0 * (c2 + c3) + c4)
                z = z0 if z > z0 else (-z0 if z < -z0 else z)
            if q1 > end or q1 < -end:
                if m == 1.0 and -end < start[0] < end:  # it hit the cap within this sub-step
                    pa, pb = self._split_at_cap(start, q1, c, h)
                q1, v1 = self._end_stop(q1, v1)
            if q2 > stop or q2 < -stop:
                q2, w2 = self._pendulum_stop(q2, w2)
        self.q1, self.v1, self.q2, self.w2, self.z = q1, v1, q2, w2, z
        self.pa_abs, self.pb_abs = pa, pb
        self.spool, self.spool_rate = x, xd
        self.t += duration
