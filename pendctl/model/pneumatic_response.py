"""What the pneumatic drive does beyond (1): its small-signal fit, air spring, saturation. Pure.

The calibration experiment is the one a lab can run on the assembled rig, and the one
``pendctl excite --experiment steps`` runs (issue 10): the pendulum hanging, the slider
held at a set point by a simple PD position loop, small square-wave steps added to the
valve command, the command sent and both chamber pressures recorded at the control rate;
(1) is then fitted to (command, pA - pB) with :func:`~pendctl.model.first_order_fit.fit_first_order`.
The loop's gains hardly matter (it is slow beside the pressure dynamics); two other holds
are here to show how much the answer depends on the hold: ``free`` (no loop, the slider
drifts with the steps) and ``blocked`` (the carriage clamped, modelled as a 1e6 kg slider).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

from pendctl.model.first_order_fit import FirstOrderFit, fit_first_order
from pendctl.model.params import PlantParams
from pendctl.model.plant import Plant
from pendctl.model.pneumatic import PneumaticParams, PneumaticPlant

HOLDS = ("loop", "free", "blocked")
# calibrate()'s square wave [V from the null]: the loop's kick at each switch doubles it, so the
# command stays within +-0.1 V, inside the catalogue curve's first segment (+-0.2 V): the fit
# is then the slope at the null, which is what the paper's K pins (0.01-0.1 V agree to 1 %)
CALIBRATION_LEVELS = (0.05, -0.05)
BLOCKED_MASS = 1.0e6  # [kg]: a clamped carriage


@dataclass(frozen=True, slots=True)
class StepRecord:
    t: np.ndarray  # [s]
    u: np.ndarray  # command from the null, held over each sample [V]
    dp: np.ndarray  # pA - pB at each sample [Pa]
    pa: np.ndarray  # gauge [Pa]
    pb: np.ndarray  # gauge [Pa]
    q1: np.ndarray  # [m]


def make_drive(params: PlantParams, pneumatic: PneumaticParams | None, hold: str = "loop",
               max_step: float = 1e-3) -> Plant | PneumaticPlant:
    """The first-order Plant (``pneumatic`` None) or the pneumatic one, held as ``hold`` says."""
    if hold not in HOLDS:
        raise ValueError(f"hold: got {hold!r}, expected one of {HOLDS}")
    if hold == "blocked":
        params = replace(params, m1=BLOCKED_MASS, friction=replace(params.friction, enabled=False))
    if pneumatic is None:
        return Plant(params, max_step=max_step)
    return PneumaticPlant(params, pneumatic, max_step=max_step)


def step_experiment(plant: Plant | PneumaticPlant, levels: tuple[float, float] = (0.2, -0.2),
                    period: float = 2.0, duration: float = 8.0, rate_hz: float = 1000.0,
                    kp: float = 20.0, kd: float = 2.0, q_ref: float = 0.0) -> StepRecord:
    """A square wave between ``levels`` [V from the null] added to the valve command, the
    slider in a PD position loop (kp [V/m], kd [V s/m]; 0, 0 leaves it free) about ``q_ref``,
    the pendulum hanging, sampled at ``rate_hz``."""
    dt = 1.0 / rate_hz
    n = round(duration * rate_hz)
    null = plant.null
    plant.set_state((q_ref, 0.0, math.pi, 0.0, 0.0))
    out = np.empty((6, n))
    for k in range(n):
        t = k * dt
        step = levels[0] if (t // (0.5 * period)) % 2 == 0 else levels[1]
        volts = null + step - kp * (plant.q1 - q_ref) - kd * plant.v1
        out[:, k] = (t, plant.valve_input(volts), plant.dp, plant.pa, plant.pb, plant.q1)
        plant.advance(dt, volts)
    return StepRecord(*out)


def small_signal_fit(params: PlantParams, pneumatic: PneumaticParams | None, hold: str = "loop",
                     q_ref: float = 0.0, levels: tuple[float, float] = (0.2, -0.2),
                     **kw) -> FirstOrderFit:
    """tau and K of (1) fitted to :func:`step_experiment` on the drive held as ``hold``."""
    plant = make_drive(params, pneumatic, hold)
    gains = {"kp": 0.0, "kd": 0.0} if hold != "loop" else {}
    rec = step_experiment(plant, levels=levels, q_ref=q_ref, **{**gains, **kw})
    return fit_first_order(rec.u, rec.dp, float(rec.t[1] - rec.t[0]))


def calibrate(params: PlantParams, pneumatic: PneumaticParams, tau: float | None = None,
              K: float | None = None, rtol: float = 0.01, max_iter: int = 8,
              levels: tuple[float, float] = CALIBRATION_LEVELS) -> tuple[PneumaticParams, FirstOrderFit]:
    """The dead volumes and flow scale that make the drive's small-signal fit (``loop``
    hold, friction off) equal (tau, K) (default: the design model's).

    Fixed-point on the drive's own scaling: K goes as the flow scale (the catalogue curve's
    slope at the null times it), tau as the total chamber volume (the air spring against
    the viscous friction b, tau ~ b V / (2 a p A^2)); both dead volumes move by the same amount.
    """
    tau = params.tau if tau is None else tau
    K = params.K if K is None else K
    params = replace(params, friction=replace(params.friction, enabled=False))
    pn = pneumatic
    swept = pn.piston_area * params.stroke / 2
    fit = small_signal_fit(params, pn, levels=levels)
    for _ in range(max_iter):
        if abs(fit.tau / tau - 1.0) <= rtol and abs(fit.K / K - 1.0) <= rtol:
            break
        grow = (pn.dead_volume_a + swept) * (tau / fit.tau - 1.0)
        floor = 0.05 * swept
        pn = replace(pn, flow_scale=pn.flow_scale * K / fit.K,
                     dead_volume_a=max(floor, pn.dead_volume_a + grow),
                     dead_volume_b=max(floor, pn.dead_volume_b + grow))
        fit = small_signal_fit(params, pn, levels=levels)
    return pn, fit


def air_spring_hz(plant: PneumaticPlant, q1: float = 0.0) -> float:
    """Natural frequency [Hz] of the slider on its air spring, valve closed, chambers at
    the null pressure: k = a A^2 (pA/VA + pB/VB) on the carriage and pendulum mass."""
    pn = plant.pneumatic
    p = plant.null_pressure + pn.atmosphere
    va, vb = plant.volumes(q1)
    k = pn.polytropic_work * pn.piston_area**2 * (p / va + p / vb)
    return math.sqrt(k / (plant.params.m1 + plant.params.m2)) / (2.0 * math.pi)


def steady_state(plant: PneumaticPlant, u: float, blocked: bool = False) -> tuple[float, float]:
    """(dp [Pa], slider velocity [m/s]) the drive settles to under a constant command u [V
    from the null]: the slider at its terminal velocity against viscous friction b (and the
    Coulomb force when friction is on), or clamped. The chamber rates vanish where
    R T a (m_in - m_out) = +-a_w p A v, whatever the volumes, so this is algebraic."""
    pn = plant.pneumatic
    x = plant._command(u)
    patm = pn.atmosphere
    b = plant.params.b
    fc = plant.params.friction.coulomb if plant.friction_on else 0.0
    scale = pn.supply_absolute

    def residual(s):
        pa, pb, v = s[0] * scale, s[1] * scale, (0.0 if blocked else s[2])
        ra, rb = plant.pressure_rates(0.0, v, pa, pb, x)
        r = [ra / 1e6, rb / 1e6]
        if not blocked:
            ff = fc * math.tanh(v / 1e-4)
            r.append((pn.piston_area * (pa - pb) - b * v - ff) / 10.0)
        return r

    p0 = (plant.null_pressure + patm) / scale
    lo = [patm / scale, patm / scale] + ([] if blocked else [-50.0])
    hi = [1.0, 1.0] + ([] if blocked else [50.0])
    s0 = [p0, p0] + ([] if blocked else [0.0])
    sol = least_squares(residual, s0, bounds=(lo, hi), xtol=1e-14, ftol=1e-14, gtol=1e-14)
    dp = (sol.x[0] - sol.x[1]) * scale
    return dp, (0.0 if blocked else float(sol.x[2]))
