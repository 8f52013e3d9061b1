"""``rig:``: the simulated rig, the truth the controller meets.

``plant:`` is the design model: `design`, the controller and the estimator read it and
nothing else. ``rig:`` is what `backend.kind: sim` and `pendctl simdaq` simulate: its own
plant parameters, drive, I/O delay, valve spool, angle stop and sensors. Every plant key
and sensor scaling is optional, null inheriting the design's value, so the two start equal
and a study varies the truth alone (``--set rig.K=1.4e5`` leaves the gain bit-identical).
On the real card (`backend.kind: pcl812` on a rig) this section is unused.
"""

import itertools
import math
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from pendctl.config.base import CHANNELS, Section, between
from pendctl.config.plant import FrictionConfig, PlantConfig
from pendctl.config.sensors import SCALE_MAX, SCALE_MIN, InputVolts, SensorsConfig

# the plant keys a rig may set; the rest of the plant (the valve's voltages) is the card's
PLANT_KEYS = ("m1", "m2", "L", "J", "g", "b", "A", "tau", "K", "stroke", "friction")
# the MPYE-5's command from its 5 V null to full stroke (0-10 V): where a flow curve ends [V]
FULL_STROKE_V = 5.0
# sensor noise at the A/D input, 1 sigma, [0, 1 V]: a fifth of the input range is already no sensor
NoiseVolts = Annotated[float, between(0.0, 1.0)]


def _as_plant(name: str) -> Any:
    """plant.NAME's type with its physical range (declared once, in plant.py), or null."""
    info = PlantConfig.model_fields[name]
    return Annotated[(info.annotation, *info.metadata)] | None


def flow_curve_problem(curve, full_scale: float = 5.0) -> str:
    """What is wrong with a flow curve ((volts from the null, share of nominal flow), ...), or ''."""
    pts = [tuple(pt) for pt in curve]
    if any(len(pt) != 2 for pt in pts):
        return f"got {[list(pt) for pt in pts]}, expected [volts, share] pairs"
    if len(pts) < 2:
        return f"got {len(pts)} point(s), expected at least 2 [volts, share] pairs"
    if not all(math.isfinite(v) and math.isfinite(q) for v, q in pts):
        return f"got {[list(pt) for pt in pts]}, expected finite numbers"
    if pts[0] != (0.0, 0.0):
        return f"got first point {list(pts[0])}, expected [0, 0] (no opening at the null)"
    if pts[-1] != (full_scale, 1.0):
        return (f"got last point {list(pts[-1])}, expected [{full_scale:g}, 1] "
                "(nominal flow at full stroke)")
    for (v0, q0), (v1, q1) in itertools.pairwise(pts):
        if not v1 > v0:
            return f"got {v0:g} V then {v1:g} V, expected the volts to rise strictly"
        if q1 < q0:
            return f"got share {q0:g} then {q1:g} (at {v1:g} V), expected a share that never falls"
    return ""



class RigChannelConfig(Section):
    """One sensor as it really is: volts = value / scale + offset + noise, then the A/D.

    scale and offset null: the controller's (sensors.<channel>), i.e. the reference card
    is what the config says and the pot is zeroed; set them to simulate a wrong card or
    an unzeroed pot (`pendctl calibrate` must find the offset).
    """

    scale: Annotated[float, between(-SCALE_MAX, SCALE_MAX)] | None = None  # [SI unit/V]
    offset: InputVolts | None = None  # volts at SI zero [V]
    noise: NoiseVolts = 1.0e-3  # 1 sigma at the A/D input [V]

    @model_validator(mode="after")
    def _scale_nonzero(self) -> "RigChannelConfig":
        if self.scale is not None and not SCALE_MIN <= abs(self.scale) <= SCALE_MAX:
            raise ValueError(f"scale: got {self.scale}, expected a non-zero SI-per-volt factor with "
                             f"{SCALE_MIN:g} <= |scale| <= {SCALE_MAX:g}")
        return self


class RigPressureChannelConfig(RigChannelConfig):
    noise: NoiseVolts = 2.0e-3  # a pressure transducer's output is noisier than a pot's [V]


class RigSensorsConfig(Section):
    slider: RigChannelConfig = RigChannelConfig()
    angle: RigChannelConfig = RigChannelConfig()
    pressure_a: RigPressureChannelConfig = RigPressureChannelConfig()
    pressure_b: RigPressureChannelConfig = RigPressureChannelConfig()

    def truth(self, name: str, sensors: SensorsConfig) -> tuple[float, float, float]:
        """(scale, offset, noise) of channel ``name`` as the rig has it."""
        mine, nominal = getattr(self, name), getattr(sensors, name)
        return (nominal.scale if mine.scale is None else mine.scale,
                nominal.offset if mine.offset is None else mine.offset, mine.noise)


class RigPneumaticConfig(Section):
    """The pneumatic drive's valve, cylinder and air (pendctl/model/pneumatic.py).

    Every key null: the model's value, whose source (catalogue, paper, assumption) its
    docstring and PneumaticParams name; the shipped configs repeat them in comments. SI
    units: sonic conductance in m^3/(s Pa) (1 l/(s bar) = 1e-8), pressures absolute.
    """

    # ambient and exhaust [Pa absolute], [50, 110 kPa]: sea level to 5500 m
    atmosphere: Annotated[float, between(5.0e4, 1.1e5)] | None = None
    # air temperature [K], [-30, 80 C]: past the MPYE-5's 0-50 C ambient either way
    temperature: Annotated[float, between(243.15, 353.15)] | None = None
    # each metering edge at full stroke [m^3/(s Pa)], [0.01, 100 l/(s bar)]: M5 valves to 1" ones
    sonic_conductance: Annotated[float, between(1.0e-10, 1.0e-6)] | None = None
    # ISO 6358 critical pressure ratio b, [0.01, 0.6]: real valves 0.1-0.5, an ideal nozzle 0.528
    critical_ratio: Annotated[float, between(0.01, 0.6)] | None = None
    # ISO 6358 laminar region above this ratio, [0.9, 0.9999] (always above critical_ratio)
    laminar_ratio: Annotated[float, between(0.9, 0.9999)] | None = None
    # supply consumption with the spool centred [m^3/s ANR], [0.006, 60 l/min]: the MPYE-5's
    # catalogue 25 l/min is its maximum (pendctl check-config: below the valve's full flow)
    null_leakage: Annotated[float, between(1.0e-7, 1.0e-3)] | None = None
    # each metering edge's opening: [[volts from the null, share of nominal flow], ...], piecewise
    # linear; from [0, 0] to [5, 1] (full stroke), volts rising, share never falling (the
    # catalogue's curve is PneumaticParams' default, pendctl/model/pneumatic.py)
    flow_curve: list[list[float]] | None = None
    # the curve's scale on this rig, [0.1, 3]: past 3 this is another valve size
    flow_scale: Annotated[float, between(0.1, 3.0)] | None = None
    spool_damping: Annotated[float, between(0.05, 5.0)] | None = None  # second-order spool's zeta
    spool_order: Annotated[int, Field(ge=1, le=2)] | None = None  # 2: second order; 1: a lag
    # [m^2]: as plant.A (rig.A is the first-order drive's force per pascal, this the cylinder's)
    piston_area: _as_plant("A") = None
    # end cap, fittings, valve port and tubing per side [m^3], [0.1 cm^3, 10 l]
    dead_volume_a: Annotated[float, between(1.0e-7, 1.0e-2)] | None = None
    dead_volume_b: Annotated[float, between(1.0e-7, 1.0e-2)] | None = None
    # polytropic exponents, [1.0, 1.4]: isothermal .. adiabatic air
    polytropic_in: Annotated[float, between(1.0, 1.4)] | None = None
    polytropic_out: Annotated[float, between(1.0, 1.4)] | None = None
    polytropic_work: Annotated[float, between(1.0, 1.4)] | None = None

    @model_validator(mode="after")
    def _curve(self) -> "RigPneumaticConfig":
        if self.flow_curve is not None:
            problem = flow_curve_problem(self.flow_curve, FULL_STROKE_V)
            if problem:
                raise ValueError(f"flow_curve: {problem}")
        return self

    def given(self) -> dict[str, Any]:
        """The keys set (not null), by PneumaticParams' names."""
        return {k: v for k, v in self.model_dump().items() if v is not None}


class RigConfig(Section):
    """The simulated rig. Plant keys null: plant:'s value (the design model's)."""

    m1: _as_plant("m1") = None  # slider mass [kg]
    m2: _as_plant("m2") = None  # pendulum mass [kg]
    L: _as_plant("L") = None  # pivot to centre of gravity [m]
    J: _as_plant("J") = None  # inertia about the centre of gravity [kg m^2]
    g: _as_plant("g") = None  # gravity [m/s^2]
    b: _as_plant("b") = None  # viscous friction [N s/m]
    A: _as_plant("A") = None  # piston area [m^2]
    tau: _as_plant("tau") = None  # pressure lag of the first-order drive [s]
    K: _as_plant("K") = None  # pressure gain of the first-order drive [Pa/V]
    # end cap to end cap [m]; a rig shorter than limits.stroke meets its end caps before the trip
    stroke: _as_plant("stroke") = None
    # stick friction; keys not given are plant.friction's, model included (a study sets only
    # coulomb and static; on a plant with friction.model none, set rig.friction.model too)
    friction: FrictionConfig | None = None
    # first_order: the paper's (1), tau dp' + dp = K u, with this section's tau and K;
    # pneumatic: two air chambers fed through the valve's orifices (pendctl/model/pneumatic.py,
    # calibrated to (1) at 6 bar), with supply_pressure, spool_cutoff_hz and pneumatic: below
    drive: Literal["first_order", "pneumatic"] = "first_order"
    # supply pressure, gauge [Pa]: 6 bar in the paper; [1, 10 bar]: the cylinder needs 1.8 bar to
    # move, the MPYE-5 is rated 0-10 bar. The pneumatic drive's; first_order ignores it
    supply_pressure: Annotated[float, between(1.0e5, 1.0e6)] = 6.0e5
    # (pA + pB)/2 the first-order drive's transducers read, gauge [Pa], [0, 2 MPa] as
    # limits.pressure_max: (1) has no chambers, so this is their assumed mean (half the supply);
    # the pneumatic drive computes both chambers
    chamber_mean_pressure: Annotated[float, between(0.0, 2.0e6)] = 3.0e5
    # I/O and computation delay [s]: a command written at rig time t reaches the valve at
    # t + delay_s (any fraction of a period). [0, 250 ms]: the latency trip's ceiling, past the
    # pendulum's 135 ms unstable time constant
    delay_s: Annotated[float, between(0.0, 0.25)] = 0.0
    # the valve spool's cut-off [Hz]. first_order: a first-order lag ahead of (1), null = ideal
    # (the paper's identified (1) already holds the valve); pneumatic: its spool model's, null =
    # the MPYE-5-1/8's catalogue ~95 Hz. [1 Hz, 10 kHz]: past 10 kHz no loop here tells it from ideal
    spool_cutoff_hz: Annotated[float, between(1.0, 1.0e4)] | None = None
    pneumatic: RigPneumaticConfig = RigPneumaticConfig()
    # the pendulum falls onto a stop at |angle| = angle_stop [rad] and lies there (inelastic);
    # null: no stop, it spins. [0.01, pi/2]: horizontal at most. Best beyond limits.angle (the
    # trip first) and inside the angle pot's span (the fallen pendulum reads as a value)
    angle_stop: Annotated[float, between(0.01, math.pi / 2)] | None = 0.45
    # the pendulum's rod on its hub: up (as balanced), or down: turned half a turn on the hub for
    # the bring-up experiments (pendctl/config/ident.py), so it hangs at pi from upright while the
    # angle pot, unmoved, reads its angle from hanging. down: initial_angle is from hanging, and
    # angle_stop does not apply (the hanging rod swings clear of the stop)
    rod: Literal["up", "down"] = "up"
    # noise seed, None draws a fresh one; numpy takes a non-negative integer (64 bits is plenty)
    seed: Annotated[int, Field(ge=0, le=2**64 - 1)] | None = 1
    initial_angle: Annotated[float, between(-math.pi, math.pi)] = 0.0  # [rad], inside the stop
    # from stroke centre [m]; root.py: inside the cylinder, |x| <= stroke/2
    initial_slider: Annotated[float, between(-2.5, 2.5)] = 0.0
    # longest integration sub-step [s], [1 us, 10 ms]: 10 ms is a tenth of the pendulum's 135 ms
    # unstable time constant (root.py: also at least period / MAX_SUBSTEPS)
    max_step_s: Annotated[float, between(1.0e-6, 1.0e-2)] = 1.0e-3
    sensors: RigSensorsConfig = RigSensorsConfig()

    @model_validator(mode="after")
    def _inside_the_stop(self) -> "RigConfig":
        if self.rod == "up" and self.angle_stop is not None and abs(self.initial_angle) > self.angle_stop:
            raise ValueError(f"initial_angle: got {self.initial_angle}, expected within +-angle_stop "
                             f"({self.angle_stop}): the pendulum starts on this side of its stop")
        return self

    def truth_plant(self, design: PlantConfig) -> PlantConfig:
        """The rig's plant: the design's with every key this section sets replaced."""
        return design.model_copy(update={k: getattr(self, k) for k in PLANT_KEYS
                                         if getattr(self, k) is not None})


def inherit_friction(data: Any) -> Any:
    """Raw config: rig.friction keys not given taken from plant.friction, not the schema defaults.

    So ``--set rig.friction.coulomb=10 --set rig.friction.static=15`` keeps the design's
    stiffness, damping and model.
    """
    if not isinstance(data, dict):
        return data
    rig, plant = data.get("rig"), data.get("plant")
    if not (isinstance(rig, dict) and isinstance(rig.get("friction"), dict) and isinstance(plant, dict)
            and isinstance(plant.get("friction"), dict)):
        return data
    return {**data, "rig": {**rig, "friction": {**plant["friction"], **rig["friction"]}}}


assert set(CHANNELS) == set(RigSensorsConfig.model_fields)  # one truth per controller channel
