"""Margins of the same controller on the rig's own linearisation (``rig:``, the simulated truth). Pure.

`pendctl design`'s margins are the loop's on the design model (``plant:``). The rig may differ:
its own parameters, an I/O delay, a valve spool, and the two-chamber pneumatic drive. Here the
controller is the one that runs (gain K, the Kalman filter or filtered derivatives designed on
``plant:``, fed the commanded u), and the plant is the rig linearised:

- first-order drive: (A.3)/(A.4) on the rig's own m1, m2, L, J, g, b, A, tau, K (null keys:
  plant:'s), with ``rig.spool_cutoff_hz`` as a first-order lag ahead of (1) when set
  (what :class:`drivers.sim.rig.SimRig` simulates);
- pneumatic drive: :func:`pendctl.model.linear.linearise_pneumatic` of the rig's
  :class:`~pendctl.model.pneumatic.PneumaticPlant` at rest at the null (slider at
  controller.slider_reference, friction off), its spool (order ``rig.pneumatic.spool_order``)
  among its states;
- the rig's sensor scales (rig.sensors.*.scale against sensors.*.scale) in the measurement;
- ``rig.delay_s`` a pure delay at the plant input, any fraction of a period: the ZOH with a
  fractional input delay, the commands on their way as states (as
  :func:`pendctl.design.margins.delayed_closed_loop`).

The margins are then :func:`pendctl.design.margins.frequency_margins` of that loop (the delay
margin is the delay that may be ADDED to rig.delay_s), each checked by closed-loop eigenvalues as
the design's are. Linear analysis only: :func:`large_signal` says which large-signal limit bounds
the command (the valve's flow-gain region on the pneumatic drive, controller.output_limit, the
valve's rails, and the chatter watch that trips past them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from pendctl.config import CHANNELS, Config
from pendctl.design import margins as mg
from pendctl.design.lqr import discretise
from pendctl.model import PlantParams, PneumaticParams, PneumaticPlant, linearise
from pendctl.model.linear import PNEUMATIC_STATES, linearise_pneumatic

LINEAR_KEYS = ("m1", "m2", "L", "J", "g", "b", "A", "tau", "K")  # the rig keys in (A.3)/(A.4)
FLOW_GAIN_RATIO = 2.0  # the flow-gain region: the edges' flow gain within this factor of the null's


@dataclass(frozen=True)
class TruthModel:
    """The rig's continuous linearisation u -> y = [q1, q2, dp], its input delay, and what it is."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    delay_s: float
    states: tuple[str, ...]
    description: str
    plant: PneumaticPlant | None = None  # the pneumatic drive, for its edges (large_signal)


def sensor_ratios(cfg: Config) -> tuple[float, ...]:
    """Per channel (CHANNELS' order), what the controller reads per unit of the truth: its scale
    over the rig's (volts = value / rig scale + offset, read back as controller scale x volts)."""
    return tuple(getattr(cfg.sensors, name).scale / cfg.rig.sensors.truth(name, cfg.sensors)[0]
                 for name in CHANNELS)


def rig_differs(cfg: Config) -> bool:
    """Whether the rig's linearisation differs from the design model's (friction, stroke, the stop
    and the sensors' offsets and noise have no linear part; rig.supply_pressure and rig.pneumatic
    only matter when pneumatic)."""
    rig = cfg.rig
    if rig.drive != "first_order" or rig.delay_s > 0.0 or rig.spool_cutoff_hz is not None:
        return True
    if any(r != 1.0 for r in sensor_ratios(cfg)):
        return True
    return any(getattr(rig, k) is not None and getattr(rig, k) != getattr(cfg.plant, k) for k in LINEAR_KEYS)


def pneumatic_params(cfg: Config) -> PneumaticParams:
    """rig.pneumatic as the simulated rig builds it (drivers.sim.rig.build_plant; a test holds them equal)."""
    given = cfg.rig.pneumatic.given()
    if cfg.rig.spool_cutoff_hz is not None:
        given["spool_cutoff_hz"] = cfg.rig.spool_cutoff_hz
    return PneumaticParams(supply_pressure=cfg.rig.supply_pressure, **given)


def truth_model(cfg: Config) -> TruthModel:
    """The rig linearised about upright at the slider reference, its I/O delay apart."""
    rig = cfg.rig
    params = PlantParams.from_rig(cfg)
    params = replace(params, friction=replace(params.friction, enabled=False), angle_stop=math.inf)
    delay = f", {rig.delay_s * 1e3:g} ms I/O delay" if rig.delay_s > 0.0 else ", no I/O delay"
    ratios = sensor_ratios(cfg)
    wrong = [f"{name} x{r:.4g}" for name, r in zip(CHANNELS, ratios, strict=True) if r != 1.0]
    if wrong:
        delay += f", sensors read {', '.join(wrong)}"
    own = [k for k in LINEAR_KEYS if getattr(rig, k) is not None and getattr(rig, k) != getattr(cfg.plant, k)]
    keys = f" with rig.{{{', '.join(own)}}}" if own else ""
    if rig.drive == "pneumatic":
        pn = pneumatic_params(cfg)
        plant = PneumaticPlant(params, pn)
        A, B, C = linearise_pneumatic(plant, q1=cfg.controller.slider_reference)
        states = PNEUMATIC_STATES
        if pn.spool_order == 1:  # the first-order spool leaves spool' a state of no dynamics: drop it
            keep = [i for i, s in enumerate(states) if s != "spool'"]
            A, B, C = A[np.ix_(keep, keep)], B[keep], C[:, keep]
            states = tuple(states[i] for i in keep)
        spool = f"spool {pn.spool_cutoff_hz:g} Hz {'second' if pn.spool_order == 2 else 'first'} order"
        C = C.copy()  # y = [q1, q2, pA - pB] as the controller reads them
        C[0] *= ratios[0]
        C[1] *= ratios[1]
        C[2, states.index("pA")] *= ratios[2]
        C[2, states.index("pB")] *= ratios[3]
        text = (f"pneumatic drive{keys} at {rig.supply_pressure / 1e5:g} bar, linearised at the null "
                f"(slider at {cfg.controller.slider_reference:g} m, friction off), {spool}{delay}")
        return TruthModel(A, B, C, rig.delay_s, states, text, plant)
    A, B, C = linearise(params)
    states = ("q1", "q1'", "q2", "q2'", "dp")
    # as the controller reads them: pA, pB = mean +- dp/2, so dp reads (ra + rb)/2 dp (+ a constant)
    C = np.diag([ratios[0], ratios[1], 0.5 * (ratios[2] + ratios[3])]) @ C
    spool = "ideal spool"
    if rig.spool_cutoff_hz is not None:  # a first-order lag ahead of (1): s' = wc (u - s), (1) fed s
        wc = 2.0 * math.pi * rig.spool_cutoff_hz
        n = A.shape[0]
        Aa = np.zeros((n + 1, n + 1))
        Aa[:n, :n], Aa[:n, n:], Aa[n, n] = A, B, -wc
        Ba = np.zeros((n + 1, 1))
        Ba[n, 0] = wc
        A, B, C = Aa, Ba, np.hstack([C, np.zeros((C.shape[0], 1))])
        states = (*states, "spool")
        spool = f"spool lag {rig.spool_cutoff_hz:g} Hz"
    return TruthModel(A, B, C, rig.delay_s, states, f"first-order drive{keys}, {spool}{delay}")


def delayed_plant(A: np.ndarray, B: np.ndarray, C: np.ndarray, period: float,
                  delay_s: float) -> mg.StateSpace:
    """The continuous plant ZOH-sampled with its input delayed by delay_s (any fraction of a period).

    tau = d T + theta: x[k+1] = Ad x[k] + G0 v[k-d] + G1 v[k-d-1] (as
    :func:`~pendctl.design.margins.delayed_closed_loop`), the commands v[k-1] .. v[k-D] states.
    """
    d = math.floor(delay_s / period + 1e-12)
    theta = max(0.0, delay_s - d * period)
    if theta < 1e-12 * period:
        theta = 0.0
    Ad, _ = discretise(A, B, period)
    phi_rest, G0 = discretise(A, B, period - theta)
    _, Gth = discretise(A, B, theta) if theta > 0.0 else (None, np.zeros_like(B))
    G1 = phi_rest @ Gth
    n = A.shape[0]
    D = d + (1 if theta > 0.0 else 0)  # the delay line's length
    Az, Bz = np.zeros((n + D, n + D)), np.zeros((n + D, 1))
    Az[:n, :n] = Ad
    for j, G in ((d, G0), (d + 1, G1)):  # v[k-j] enters through G
        if j == 0:
            Bz[:n] += G
        elif j <= D:
            Az[:n, n + j - 1:n + j] += G
    if D:
        Bz[n, 0] = 1.0
        for j in range(1, D):
            Az[n + j, n + j - 1] = 1.0
    Cz = np.hstack([C, np.zeros((C.shape[0], D))])
    return mg.StateSpace(Az, Bz, Cz, np.zeros((C.shape[0], 1)), period)


@dataclass
class TruthReport:
    """The loop as run on the rig's linearisation, its margins and their eigenvalue check."""

    model: TruthModel
    loop: mg.Margins
    check: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return {"rig": self.model.description, "states": list(self.model.states),
                "rig_delay_s": self.model.delay_s,
                "loop_as_run": {**self.loop.to_json(), "eigen_check": self.check}}


def truth_margins(cfg: Config, report, model: TruthModel | None = None) -> TruthReport:
    """Margins of the controller as it runs (report's K, the estimator designed on plant:) on the rig."""
    model = truth_model(cfg) if model is None else model
    T = 1.0 / report.rate_hz
    ctrl = mg.controller_model(cfg, report)
    loop = mg.series(ctrl, delayed_plant(model.A, model.B, model.C, T, model.delay_s))
    m = mg.frequency_margins(loop)
    check = mg.eigen_check(m, loop, ctrl, model.C, (model.A, model.B), T, base_delay_s=model.delay_s)
    return TruthReport(model, m, check)


# ---------------------------------------------------------------- large-signal limits
def flow_gain_region(plant: PneumaticPlant, ratio: float = FLOW_GAIN_RATIO, points: int = 5001,
                     q1: float = 0.0) -> dict[str, Any]:
    """The command range about the null over which the valve's flow gain stays within ``ratio``
    of its slope at the null, read from the drive's own valve (its public pressure_rates, which
    go through its edges, edge_conductance, and the ISO 6358 flow function).

    The flow gain at spool position x: d/dx of d(pA - pB)/dt with the slider at rest at q1 and
    both chambers at the null pressure, by central differences on a grid of the spool's
    stroke; the region ends at the first x, either side, where it leaves [null / ratio,
    null * ratio]. Volts = x * spool_full_scale.
    """
    pn = plant.pneumatic
    p0 = plant.null_pressure + pn.atmosphere
    h = 0.5 / (points - 1)

    def rate(x: float) -> float:
        ra, rb = plant.pressure_rates(q1, 0.0, p0, p0, x)
        return ra - rb

    def slope(x: float) -> float:
        return (rate(x + h) - rate(x - h)) / (2.0 * h)

    null = slope(0.0)
    out: dict[str, Any] = {"ratio": ratio, "null_gain_pa_s_v": null / pn.spool_full_scale}
    xs = np.linspace(0.0, 1.0 - h, points)
    for sign, key in ((1.0, "upper_v"), (-1.0, "lower_v")):
        out[key] = None
        for xi in xs[1:]:
            if not null / ratio <= slope(sign * xi) <= null * ratio:
                out[key] = float(sign * xi * pn.spool_full_scale)
                break
    # the largest gain anywhere on the stroke, over the null's
    out["max_gain_ratio"] = max(slope(x) for x in np.linspace(-1.0 + h, 1.0 - h, 801)) / null
    return out


def large_signal(cfg: Config, model: TruthModel | None, rail_band: float) -> dict[str, Any]:
    """Which large-signal limit bounds the command: the valve's flow-gain region (pneumatic drive),
    controller.output_limit, the valve's rails; and the chatter watch (limits.max_valve_swings in
    limits.valve_swing_window_s, a swing from within rail_band of the span of one rail to the other).

    ``rail_band`` is pendctl.control.safety.RAIL_BAND, given by the caller (the design does not
    import the controller)."""
    v, lim = cfg.valve, cfg.limits
    rails = (v.min_voltage - v.null_voltage, v.max_voltage - v.null_voltage)
    bounds: list[tuple[float, str]] = [(min(-rails[0], rails[1]), "the valve's rails")]
    out: dict[str, Any] = {"rails_v": list(rails), "output_limit_v": cfg.controller.output_limit,
                           "flow_gain_region": None}
    if cfg.controller.output_limit is not None:
        bounds.append((cfg.controller.output_limit, "controller.output_limit"))
    if model is not None and model.plant is not None:
        region = flow_gain_region(model.plant)
        out["flow_gain_region"] = region
        ends = [abs(e) for e in (region["lower_v"], region["upper_v"]) if e is not None]
        if ends:
            bounds.append((min(ends), "the valve's flow-gain region"))
    amp, name = min(bounds, key=lambda b: b[0])
    out["bound_v"], out["bound"] = amp, name
    gov = cfg.controller.governor
    # the controller's own adaptive bound: the command is bounded to gov.floor only while it oscillates
    out["governor"] = ({"floor_v": gov.floor, "threshold_v": gov.threshold, "highpass_hz": gov.highpass_hz}
                       if gov.enabled else None)
    span = v.max_voltage - v.min_voltage
    out["chatter_watch"] = {"max_valve_swings": lim.max_valve_swings,
                            "valve_swing_window_s": lim.valve_swing_window_s,
                            "rail_band": rail_band,
                            "low_v": v.min_voltage + rail_band * span,
                            "high_v": v.max_voltage - rail_band * span}
    return out
