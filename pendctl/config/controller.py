"""``controller:``: rate, kind, LQR weights, PD gains, explicit gain."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, get_args

import numpy as np
from pydantic import Field, field_validator, model_validator

from pendctl.config.base import GAIN_UNITS, Section, between

# LQR weights (Q entries, R) at most 1e12 in magnitude: Bryson's rule gives 400 for 5 cm and
# 2.5e-11 for 2 bar; past 1e12 the Riccati solvers lose every digit of the smaller weights
WEIGHT_MAX = 1.0e12
# acceptable maxima [1e-9, 1e9] in SI units (1 nm .. 1 GPa): Q_ii = 1/max^2 stays inside WEIGHT_MAX
StateMax = Annotated[float, between(1.0e-9, 1.0e9)]
# gains [-1e6, 1e6] in V per SI unit: 1e6 V/m is the whole 10 V span for 10 um of slider
Gain = Annotated[float, between(-1.0e6, 1.0e6)]


def _matrix_problem(value: Any) -> str:
    """Why ``value`` is no 5-diagonal or 5x5 symmetric PSD matrix of finite numbers ('' if it is)."""
    rows = value if isinstance(value, list) else None
    if rows is None:
        return f"got a {type(value).__name__}, expected 5 diagonal values or a 5x5 list of lists"
    nested = any(isinstance(r, list) for r in rows)
    entries = [(f"[{i}][{j}]", x) for i, r in enumerate(rows) for j, x in
               enumerate(r if isinstance(r, list) else [r])] if nested else \
        [(f"[{i}]", x) for i, x in enumerate(rows)]
    for where, x in entries:
        if isinstance(x, bool) or not isinstance(x, int | float):
            return f"got a {type(x).__name__} at {where}, expected numbers"
        if not math.isfinite(x):
            return f"got {x} at {where}, expected finite numbers"
        if abs(x) > WEIGHT_MAX:
            return f"got {x:g} at {where}, expected |entries| <= {WEIGHT_MAX:g}"
    if nested and not (len(rows) == 5 and all(isinstance(r, list) and len(r) == 5 for r in rows)):
        return f"got {len(rows)} rows of lengths {[len(r) if isinstance(r, list) else 1 for r in rows]}, " \
               "expected 5 diagonal values or 5x5"
    if not nested and len(rows) != 5:
        return f"got shape ({len(rows)},), expected 5 diagonal values or 5x5"
    q = np.asarray(rows, dtype=float)
    q = np.diag(q) if q.ndim == 1 else q
    if not np.allclose(q, q.T):
        return "got an asymmetric matrix, expected symmetric"
    if np.min(np.linalg.eigvalsh(q)) < -1e-12 * max(1.0, np.max(np.abs(q))):
        return "got a matrix with a negative eigenvalue, expected PSD"
    return ""


class TargetsConfig(Section):
    """Design to a specification: `pendctl design` tunes state_max (slider, slider rate, angle,
    angle rate) and input_max to these (pendctl/design/spec.py); null: not a target. The controller
    runs the weights above until the tuned ones are kept. Margins: the loop as run (Kalman filter
    in it) at the plant input; calm: the lock-step rig made of the design model (plant:)."""

    # phase margin at least [deg], (0, 90)
    phase_margin_min_deg: Annotated[float, Field(gt=0.0, lt=90.0)] | None = None
    # delay margin at least [s], (0, 0.25]: the pendulum's unstable time constant is 135 ms
    delay_margin_min_s: Annotated[float, between(0.0, 0.25, lo_open=True)] | None = None
    # peak sensitivity Ms = 1 / min|1 + L| at most, (1, 10]: Ms 2 is a modulus margin of 0.5
    peak_sensitivity_max: Annotated[float, between(1.0, 10.0, lo_open=True)] | None = None
    # gain crossover of the loop as run at least / at most [Hz], (0, 1000]; below half rate_hz
    crossover_min_hz: Annotated[float, between(0.0, 1000.0, lo_open=True)] | None = None
    crossover_max_hz: Annotated[float, between(0.0, 1000.0, lo_open=True)] | None = None
    # calm (|angle| < 0.5 deg to the end) at most this long after the flick [s], (0, 10]: the
    # flick at 2 s of a 12 s run, as `pendctl simulate --duration 12 --flick 2:<flick>`
    calm_max_s: Annotated[float, between(0.0, 10.0, lo_open=True)] | None = None
    # the valve command's std in the calm that follows at most [V], (0, 5]: from the same run
    valve_std_max_v: Annotated[float, between(0.0, 5.0, lo_open=True)] | None = None
    flick: Annotated[float, between(0.0, 5.0, lo_open=True)] = 0.5  # the calm time's flick [rad/s], (0, 5]
    # designs the search may try, [1, 1000]; each one simulation (~0.4 s) when calm_max_s is set
    evaluations: Annotated[int, Field(ge=1, le=1000)] = 80

    @model_validator(mode="after")
    def _band(self) -> TargetsConfig:
        lo, hi = self.crossover_min_hz, self.crossover_max_hz
        if lo is not None and hi is not None and lo > hi:
            raise ValueError(f"crossover_min_hz: got {lo}, expected at most crossover_max_hz ({hi})")
        return self

    def any(self) -> bool:
        return any(getattr(self, k) is not None for k in (
            "phase_margin_min_deg", "delay_margin_min_s", "peak_sensitivity_max", "crossover_min_hz",
            "crossover_max_hz", "calm_max_s", "valve_std_max_v"))


class LqrConfig(Section):
    """LQR weights. Default: Bryson's rule from acceptable maxima, Q_ii = 1/max_i^2."""

    # acceptable maxima [m, m/s, rad, rad/s, Pa]
    state_max: list[StateMax] = Field(default_factory=lambda: [0.08, 0.4, 0.016, 1.2, 1.6e5])
    # acceptable valve excursion from null (0, 10 V]: the whole command span at most
    input_max: Annotated[float, between(0.0, 10.0, lo_open=True)] = 1.1
    Q: list[float] | list[list[float]] | None = None  # explicit Q (5 diagonal or 5x5); wins
    R: Annotated[float, between(1.0 / WEIGHT_MAX, WEIGHT_MAX)] | None = None  # explicit R [1/V^2]
    targets: TargetsConfig | None = None  # closed-loop targets `pendctl design` tunes the weights to

    @field_validator("Q", mode="before")
    @classmethod
    def _q_checked_whole(cls, value: Any) -> Any:
        """Checked as one value before the union sees it: an inf is one error, not one per branch."""
        if value is not None:
            why = _matrix_problem(value)
            if why:
                raise ValueError(why)
        return value

    @model_validator(mode="after")
    def _shapes(self) -> LqrConfig:
        if len(self.state_max) != 5:
            raise ValueError(
                f"state_max: got {len(self.state_max)} values, expected 5 (one per state)"
            )
        if self.targets is not None and (self.Q is not None or self.R is not None):
            raise ValueError("targets: got targets with an explicit Q or R, expected state_max and "
                             "input_max (the weights the targets tune)")
        return self

    def q_matrix(self) -> np.ndarray:
        if self.Q is not None:
            q = np.asarray(self.Q, dtype=float)
            return np.diag(q) if q.ndim == 1 else q
        return np.diag(1.0 / np.asarray(self.state_max) ** 2)

    def r_matrix(self) -> np.ndarray:
        r = self.R if self.R is not None else 1.0 / self.input_max**2
        return np.array([[r]])


class PdConfig(Section):
    """The paper's first try: PD on the angle alone (the slider drifts away)."""

    kp: Gain = 60.0  # [V/rad]
    kd: Gain = 6.0  # [V/(rad/s)]


class CoulombCompensationConfig(Section):
    """kind coulomb: the Coulomb force fed forward in the sign of the estimated slider velocity."""

    force: Annotated[float, between(0.0, 1000.0)] = 3.0  # compensated force [N], as plant.friction
    # tanh smoothing band of the sign [m/s], [10 um/s, 10 m/s]: narrower chatters on sensor noise
    velocity_band: Annotated[float, between(1.0e-5, 10.0)] = 0.01


class DitherCompensationConfig(Section):
    """kind dither: a periodic signal on the valve command, to keep the slider off its stiction."""

    # [V], (0, 5]: half the 0-10 V span at most (root.py: also within limit_share of valve:)
    amplitude: Annotated[float, between(0.0, 5.0, lo_open=True)] = 0.5
    # [Hz], [1, 1000]: above the loop's ~7 Hz crossover to be dither at all (below half
    # controller.rate_hz, checked below: the D/A cannot write a faster one)
    frequency_hz: Annotated[float, between(1.0, 1000.0)] = 20.0
    waveform: Literal["sine", "square"] = "sine"


class KnockerCompensationConfig(Section):
    """kind knocker (Hagglund 2002): short pulses in the direction the command has moved."""

    amplitude: Annotated[float, between(0.0, 5.0, lo_open=True)] = 1.0  # pulse height [V], as dither
    # pulse length [s], [0.1 ms, 1 s], at least one control period (checked below)
    width_s: Annotated[float, between(1.0e-4, 1.0)] = 0.005
    # time from pulse to pulse [s], [0.1 ms, 10 s], longer than width_s (checked below)
    interval_s: Annotated[float, between(1.0e-4, 10.0)] = 0.025


class StickCompensationConfig(Section):
    """kind stick: the angle feedback doubled while the slider is stuck, and a pull-back at breakaway.

    Stuck: the slider estimate stayed inside +-band for hold_s while the piston force passed
    force_gate at some time in that spell (a slider at rest with no force on it is balanced, not
    stuck). A stuck slider cannot move, so the extra angle gain cannot destabilise a slide: it
    only builds the breakaway force sooner, with less drift. At the breakaway (the first sample
    out of the band) the force is pulled back toward kick_ratio x the force it broke away at,
    for kick_s, so the valve takes back the (Fs - Fc) excess at once instead of through tau.
    """

    # slider band [m], [10 um, 5 mm]: a few A/D steps (0.12 mm on the 12-bit, +-0.25 m pot) and
    # the bristle's pre-sliding travel (Fs/k, 0.15 mm at 15 N)
    band: Annotated[float, between(1.0e-5, 5.0e-3)] = 3.0e-4
    # time inside the band before stuck [s], [0, 1]: whole periods (rounded, at least one)
    hold_s: Annotated[float, between(0.0, 1.0)] = 0.05
    # piston force A dp that makes a still slider stuck [N], [0, 100]
    force_gate: Annotated[float, between(0.0, 100.0)] = 0.5
    # while stuck, the angle and angle-rate gains are (1 + boost) times the feedback's own, [0, 10]
    boost: Annotated[float, between(0.0, 10.0)] = 1.0
    # the rate for the extra rate gain low-passed at this corner [Hz], (0, 100] (below half
    # rate_hz, checked below): the estimate's noise
    rate_cutoff_hz: Annotated[float, between(0.0, 100.0, lo_open=True)] = 8.0
    # stuck-phase deadband on the extra (angle + rate) demand, in angle [rad], [0, 0.05]
    deadband: Annotated[float, between(0.0, 0.05)] = 0.0
    # pull-back at breakaway [V/N], [0, 10]; 0: none
    kick_gain: Annotated[float, between(0.0, 10.0)] = 0.2
    # pulled back toward this share of the breakaway force, [0, 1]
    kick_ratio: Annotated[float, between(0.0, 1.0)] = 0.6
    # pull-back length [s], [0, 1]: whole periods (rounded)
    kick_s: Annotated[float, between(0.0, 1.0)] = 0.03
    # the whole output low-passed at this corner [Hz], [0, 1000] (below half rate_hz); 0: not
    # filtered. Above the pressure lag's 1.3 Hz corner the valve's voltage moves the force little
    # and only adds valve std (and sound)
    output_cutoff_hz: Annotated[float, between(0.0, 1000.0)] = 20.0


FrictionKind = Literal["none", "coulomb", "dither", "knocker", "stick"]
FRICTION_KINDS: tuple[str, ...] = get_args(FrictionKind)
# keys of the feed-forward this section was before it had kinds: one line saying where they went
RETIRED_FRICTION_KEYS = {
    "enabled": f"kind ({' | '.join(FRICTION_KINDS)}): enabled: true is kind: coulomb",
    "force": "coulomb.force",
    "velocity_band": "coulomb.velocity_band",
}


class FrictionCompensationConfig(Section):
    """Added to the state feedback's command while RUNNING (never outside it), bounded by limit_share.

    README "Friction compensation" tabulates each kind on 0-10 N of Coulomb friction.
    """

    kind: FrictionKind = "none"
    # the compensator's output at most this share of the valve command span (valve.max_voltage -
    # valve.min_voltage) either way, (0, 0.5]: never more than half of it (+-2.5 V on 0-10 V)
    limit_share: Annotated[float, between(0.0, 0.5, lo_open=True)] = 0.1
    coulomb: CoulombCompensationConfig = CoulombCompensationConfig()
    dither: DitherCompensationConfig = DitherCompensationConfig()
    knocker: KnockerCompensationConfig = KnockerCompensationConfig()
    stick: StickCompensationConfig = StickCompensationConfig()

    @model_validator(mode="before")
    @classmethod
    def _retired_keys(cls, data: Any) -> Any:
        if isinstance(data, dict):
            for key, where in RETIRED_FRICTION_KEYS.items():
                if key in data:
                    raise ValueError(f"{key}: got a key that has moved, expected {where}")
        return data

    def amplitude(self) -> float:
        """The kind's largest output before the bound [V] (0 for the kinds without one)."""
        if self.kind == "dither":
            return self.dither.amplitude
        if self.kind == "knocker":
            return self.knocker.amplitude
        return 0.0


class GovernorConfig(Section):
    """The chatter governor: the feedback's bound contracts while the valve command oscillates.

    A loop designed on the paper's (1) tolerates a drive gain g over the design's for an I/O
    delay of about 24 ms / g (its margins: 24 ms at g 1, 12 at 2, 6 at 4); a proportional valve
    past its fine-metering zone has 5-10x the null's flow gain, so with a few ms of delay a large
    command is a limit cycle. A static bound small enough for that leaves too little for a flick
    on a linear drive. The governor keeps the bound wide while the command is smooth and
    contracts it while the command's content above highpass_hz stays above threshold, down to
    floor; it widens again at recover_rate once the command is quiet. pendctl/control/governor.py
    """

    enabled: bool = True
    # the high-pass that separates oscillation from balancing [Hz], [0.5, 50] (below half rate_hz,
    # checked below): a flick's recovery is 1-3 Hz, the delayed loop's limit cycle 6-20 Hz
    highpass_hz: Annotated[float, between(0.5, 50.0)] = 4.0
    # the corner of the high-passed command's mean square [Hz], [0.1, 20] (below half rate_hz):
    # how quickly the governor sees an oscillation start and end
    rms_hz: Annotated[float, between(0.1, 20.0)] = 1.5
    # RMS of the high-passed command above which the bound contracts [V], (0, 5]: a calm loop's
    # valve noise is ~0.2 V RMS, a limit cycle's 1-3 V
    threshold: Annotated[float, between(0.0, 5.0, lo_open=True)] = 0.5
    # the narrowest bound [V from the null], (0, 5]: what the pendulum needs to stay up with delay
    floor: Annotated[float, between(0.0, 5.0, lo_open=True)] = 1.0
    # contraction while oscillating [1/s], (0, 100]: the bound falls as exp(-contract_rate t)
    contract_rate: Annotated[float, between(0.0, 100.0, lo_open=True)] = 6.0
    # recovery while quiet [V/s], (0, 100]
    recover_rate: Annotated[float, between(0.0, 100.0, lo_open=True)] = 0.3
    # an oscillation, not a step: the high-passed command has swung from past -threshold to past
    # +threshold (or back) at least min_reversals times within reversal_window_s, [1, 50]; a large
    # flick's slam to a rail and back is 1-2
    min_reversals: Annotated[int, Field(ge=1, le=50)] = 4
    # [s], [0.05, 5]: a 6-20 Hz limit cycle reverses every 25-80 ms, a flick's recovery every 150-300 ms
    reversal_window_s: Annotated[float, between(0.05, 5.0)] = 0.3


class ControllerConfig(Section):
    # control loop rate [Hz], [20, 2000]: below ~20 Hz the loop cannot stabilise the 7.4 rad/s
    # unstable pole through the 8.3 rad/s valve lag (a period would be a third of the pole's time
    # constant); above 2 kHz a Python loop cannot keep up (1457 overruns in 3 s at 20 kHz)
    rate_hz: Annotated[float, between(20.0, 2000.0)] = 200.0
    kind: Literal["lqr", "pd"] = "lqr"
    lqr: LqrConfig = LqrConfig()
    pd: PdConfig = PdConfig()
    gain: list[Gain] | None = None  # explicit K, 5 SI numbers; replaces the LQR design
    # slider set-point from stroke centre [m], [-2.5, 2.5]: half the longest stroke (also inside
    # limits.stroke with the capture window around it, checked across sections)
    slider_reference: Annotated[float, between(-2.5, 2.5)] = 0.0
    # bound on the feedback's command from the null [V], (0, 5]; null = none (the valve's rails).
    # For a valve whose flow gain grows past a fine-metering region around the null: the design
    # model (1) is its small-signal fit, and a loop that drives it past that region meets a flow
    # gain ~20x the model's and chatters rail to rail (README "The pneumatic drive and I/O
    # delay"). The estimator is fed the bounded command, the one the valve gets
    output_limit: Annotated[float, between(0.0, 5.0, lo_open=True)] | None = None
    friction_compensation: FrictionCompensationConfig = FrictionCompensationConfig()
    governor: GovernorConfig = GovernorConfig()

    @model_validator(mode="after")
    def _gain_len(self) -> ControllerConfig:
        if self.gain is not None and len(self.gain) != 5:
            raise ValueError(
                f"gain: got {len(self.gain)} values, expected 5 "
                f"({', '.join(GAIN_UNITS)})"
            )
        return self

    @model_validator(mode="after")
    def _targets_fit(self) -> ControllerConfig:
        t = self.lqr.targets
        if t is None:
            return self
        for key in ("crossover_min_hz", "crossover_max_hz"):
            hz = getattr(t, key)
            if hz is not None and hz >= 0.5 * self.rate_hz:
                raise ValueError(f"lqr.targets.{key}: got {hz}, expected below half rate_hz "
                                 f"({0.5 * self.rate_hz:g} Hz): no crossover lies past Nyquist")
        if self.kind != "lqr" or self.gain is not None:
            raise ValueError("lqr.targets: got targets, expected kind lqr and gain null (the targets "
                             "tune the LQR weights)")
        return self

    @model_validator(mode="after")
    def _friction_timing(self) -> ControllerConfig:
        """What the loop rate allows the compensator: a dither below Nyquist, pulses of whole periods."""
        fc, period = self.friction_compensation, 1.0 / self.rate_hz
        if fc.kind == "dither" and fc.dither.frequency_hz >= 0.5 * self.rate_hz:
            raise ValueError(f"friction_compensation.dither.frequency_hz: got {fc.dither.frequency_hz}, "
                             f"expected below half rate_hz ({0.5 * self.rate_hz:g} Hz): the D/A writes "
                             "once a period")
        st = fc.stick
        for name in ("rate_cutoff_hz", "output_cutoff_hz"):
            hz = getattr(st, name)
            if fc.kind == "stick" and hz >= 0.5 * self.rate_hz:
                raise ValueError(f"friction_compensation.stick.{name}: got {hz}, expected below half "
                                 f"rate_hz ({0.5 * self.rate_hz:g} Hz): a filter sampled once a period")
        gov = self.governor
        for name in ("highpass_hz", "rms_hz"):
            hz = getattr(gov, name)
            if gov.enabled and hz >= 0.5 * self.rate_hz:
                raise ValueError(f"governor.{name}: got {hz}, expected below half rate_hz "
                                 f"({0.5 * self.rate_hz:g} Hz): a filter sampled once a period")
        if gov.enabled and gov.reversal_window_s * self.rate_hz < gov.min_reversals * (1 - 1e-9):
            raise ValueError(f"governor.reversal_window_s: got {gov.reversal_window_s}, expected at least "
                             f"min_reversals ({gov.min_reversals}) periods at rate_hz {self.rate_hz:g}: a "
                             "command reverses at most once a period, so the governor could never act")
        k = fc.knocker
        if fc.kind == "knocker" and not period * (1 - 1e-9) <= k.width_s < k.interval_s:
            raise ValueError(f"friction_compensation.knocker.width_s: got {k.width_s}, expected at least "
                             f"one period ({period:g} s at rate_hz {self.rate_hz:g}) and below interval_s "
                             f"({k.interval_s})")
        return self
