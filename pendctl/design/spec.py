"""Design to a specification: the LQR's Bryson weights tuned to closed-loop targets.

``controller.lqr.targets`` (pendctl/config/controller.py) declares what the loop must do:
a phase margin and a delay margin at least, a peak sensitivity Ms at most, the gain crossover
inside a band, and a calm time after a flick at most. :func:`tune` searches the log-scaled
``state_max`` (slider, slider rate, angle, angle rate) and ``input_max`` with scipy's
Nelder-Mead from the config's own weights, within a bounded number of designs, and stops at
the first design that meets every target (the nearest to the weights it was given, since it
starts from them). A target it cannot meet is reported with the best value reached.

The figures are the loop as run (pendctl/design/margins.py: the Kalman filter in it, broken
at the plant input) and, for the calm time, a simulation of the lock-step rig made of the
DESIGN model (:func:`design_rig`: the config's plant as the rig, its first-order drive, no
delay), since that is all a design knows. ``dp``'s weight stays as given: with LQR only the
ratios of the weights matter, and on this model the pressure weight moves the gain least.

:func:`reference_targets` are the closed-loop figures of a config's own design on its own
model: `pendctl identify` redesigns to them on the identified plant, so a rig whose drive is
3x slower and 2x stronger than the paper's keeps the closed loop the lab had, not weights in
volts and pascals that no longer mean the same (README "Bring-up on a real rig").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize

from pendctl.config import Config
from pendctl.design.lqr import DesignError, design
from pendctl.design.margins import frequency_margins, loop_as_run

TUNED = (0, 1, 2, 3)  # the state_max entries tuned (dp's stays); input_max is tuned too
SPAN_DECADES = 1.5  # each weight within 10^+-1.5 of the one given
STEP_DECADES = 0.25  # the first simplex's steps
FLICK_AT_S = 2.0  # the Fig. 4 flick's time [s] (`--flick 2:0.5`)
RUN_S = 12.0  # the calm-time simulation's length [s], as README's bring-up example
UNSTABLE_COST = 1.0e3
SIMULATED = ("calm_max_s", "valve_std_max_v")  # the targets a simulation measures


@dataclass(frozen=True)
class Figures:
    """What the targets are checked against, of one design. None: none exists / not simulated."""

    stable: bool
    phase_deg: float | None = None
    delay_s: float | None = None
    ms: float | None = None
    crossover_hz: float | None = None
    calm_s: float | None = None  # None with simulated: never calm (or fell) within the run
    valve_std_v: float | None = None
    simulated: bool = False

    def value(self, name: str) -> float | None:
        return getattr(self, name)

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ("stable", "phase_deg", "delay_s", "ms", "crossover_hz",
                                                "calm_s", "valve_std_v", "simulated")}


# (targets key, Figures attribute, "min"/"max", unit, format scale)
TARGETS = (
    ("phase_margin_min_deg", "phase_deg", "min", "deg", 1.0),
    ("delay_margin_min_s", "delay_s", "min", "ms", 1e3),
    ("peak_sensitivity_max", "ms", "max", "", 1.0),
    ("crossover_min_hz", "crossover_hz", "min", "Hz", 1.0),
    ("crossover_max_hz", "crossover_hz", "max", "Hz", 1.0),
    ("calm_max_s", "calm_s", "max", "s", 1.0),
    ("valve_std_max_v", "valve_std_v", "max", "V", 1.0),
)


@dataclass(frozen=True)
class Check:
    key: str  # controller.lqr.targets.<key>
    bound: float
    kind: str  # "min" or "max"
    value: float | None  # the design's figure (None: none exists, or never calm)
    unit: str
    scale: float

    @property
    def met(self) -> bool:
        if self.value is None:
            return False
        return self.value >= self.bound if self.kind == "min" else self.value <= self.bound

    def violation(self) -> float:
        """How far the figure misses the bound, relative to it (0 when met)."""
        if self.value is None:  # never calm: worse than calm at the end of the run
            return (RUN_S - FLICK_AT_S) / abs(self.bound) if self.key in SIMULATED else 1.0
        miss = self.bound - self.value if self.kind == "min" else self.value - self.bound
        return max(0.0, miss / abs(self.bound))

    def fmt(self, x: float | None) -> str:
        if x is None:
            return "never calm" if self.key in SIMULATED else "none"
        return f"{x * self.scale:.4g}{' ' + self.unit if self.unit else ''}"

    def line(self) -> str:
        op = ">=" if self.kind == "min" else "<="
        return f"{self.key} {op} {self.fmt(self.bound)}: {self.fmt(self.value)}"


def active(targets: Any) -> list[tuple[str, str, str, str, float]]:
    return [t for t in TARGETS if getattr(targets, t[0]) is not None]


def checks(targets: Any, fig: Figures) -> list[Check]:
    return [Check(key, getattr(targets, key), kind, fig.value(attr) if fig.stable else None, unit, scale)
            for key, attr, kind, unit, scale in active(targets)]


# ---------------------------------------------------------------------- configs
def with_weights(cfg: Config, state_max: list[float], input_max: float) -> Config:
    """``cfg`` with these Bryson maxima (unvalidated copy: the tuner keeps them in range)."""
    ctl = cfg.controller
    lqr = ctl.lqr.model_copy(update={"state_max": [float(s) for s in state_max],
                                     "input_max": float(input_max)})
    return cfg.model_copy(update={"controller": ctl.model_copy(update={"lqr": lqr})})


def design_rig(cfg: Config) -> Config:
    """``cfg`` with its rig made of its design model: every plant key and sensor scaling
    inherited from plant: and sensors:, the first-order drive (1), no delay, no spool; the
    pendulum upright at the centre, the feedback armed (no bring-up), simulated in lock-step.
    The sensor noise and the seed stay the config's."""
    rig = cfg.rig
    sensors = rig.sensors.model_copy(update={
        ch: getattr(rig.sensors, ch).model_copy(update={"scale": None, "offset": None})
        for ch in ("slider", "angle", "pressure_a", "pressure_b")})
    update: dict[str, Any] = {k: None for k in ("m1", "m2", "L", "J", "g", "b", "A", "tau", "K", "stroke",
                                                "friction")}
    update.update(drive="first_order", delay_s=0.0, spool_cutoff_hz=None, rod="up", initial_angle=0.0,
                  initial_slider=0.0, sensors=sensors)
    backend = cfg.backend.model_copy(update={"kind": "sim", "sim": cfg.backend.sim.model_copy(
        update={"mode": "lockstep"})})
    sens = cfg.sensors.model_copy(update={"calibration_file": None}) \
        if "calibration_file" in type(cfg.sensors).model_fields else cfg.sensors
    return cfg.model_copy(update={"rig": rig.model_copy(update=update), "backend": backend,
                                  "ident": cfg.ident.model_copy(update={"bring_up": False}),
                                  "sensors": sens})


# ---------------------------------------------------------------------- figures
def calm_figures(cfg: Config, flick: float) -> tuple[float | None, float | None]:
    """(calm time [s] after a ``flick`` rad/s at FLICK_AT_S, valve std [V]) on :func:`design_rig`."""
    from drivers.sim.backend import SimBackend
    from pendctl.simulate import simulate

    rig_cfg = design_rig(cfg)
    r = simulate(rig_cfg, RUN_S, [(FLICK_AT_S, flick)], backend=SimBackend(rig_cfg, mode="lockstep"))
    s = r.summary()
    if s["fell"]:
        return None, None
    return s["settle_s"], s["valve_std_v"]


def figures(cfg: Config, *, calm: bool = False, flick: float = 0.5) -> Figures:
    """The design of ``cfg``, its margins (loop as run) and, with ``calm``, its calm time."""
    r = design(cfg)
    if not r.stable:
        return Figures(stable=False)
    m = frequency_margins(loop_as_run(cfg, r))
    if not m.stable:
        return Figures(stable=False)
    fig = Figures(
        stable=True, phase_deg=None if m.phase_deg is None else abs(m.phase_deg), delay_s=m.delay_s,
        ms=1.0 / m.modulus if m.modulus > 0 else math.inf,
        crossover_hz=None if m.crossover_rad_s is None else m.crossover_rad_s / (2 * math.pi))
    if calm:
        settle, std = calm_figures(cfg, flick)
        fig = Figures(**{**fig.to_json(), "calm_s": settle, "valve_std_v": std, "simulated": True})
    return fig


# ---------------------------------------------------------------------- the search
@dataclass
class Tuned:
    """What :func:`tune` found: the weights, their figures, each target met or not."""

    state_max: list[float]
    input_max: float
    figures: Figures
    checks: list[Check]
    evaluations: int
    start: Figures  # the given weights' figures
    start_checks: list[Check] = field(default_factory=list)
    flick: float = 0.5  # the calm time's flick [rad/s]

    @property
    def met(self) -> bool:
        return all(c.met for c in self.checks)

    @property
    def unmet(self) -> list[Check]:
        return [c for c in self.checks if not c.met]

    def sets(self) -> list[str]:
        """The tuned weights as ``--set`` overrides."""
        return [f"controller.lqr.state_max=[{', '.join(_fmt(s) for s in self.state_max)}]",
                f"controller.lqr.input_max={_fmt(self.input_max)}"]

    def fragment(self) -> str:
        """The YAML to paste under the config (or include:): the tuned weights."""
        return ("controller:\n  lqr:\n"
                f"    state_max: [{', '.join(_fmt(s) for s in self.state_max)}]  # [m, m/s, rad, rad/s, Pa]\n"
                f"    input_max: {_fmt(self.input_max)}  # [V] from the null\n")

    def unmet_line(self, c: Check) -> str:
        op = "at least" if c.kind == "min" else "at most"
        return (f"target not met: controller.lqr.targets.{c.key}: wanted {op} {c.fmt(c.bound)}, best reached "
                f"{c.fmt(c.value)} (in {self.evaluations} designs)")

    def to_json(self) -> dict[str, Any]:
        return {"state_max": self.state_max, "input_max": self.input_max, "met": self.met,
                "evaluations": self.evaluations, "figures": self.figures.to_json(),
                "start": self.start.to_json(),
                "targets": [{"key": c.key, "kind": c.kind, "bound": c.bound, "value": c.value, "met": c.met}
                            for c in self.checks]}


def _fmt(x: float) -> str:
    text = f"{x:.4g}"
    return text if any(c in text for c in ".en") else text + ".0"


def tune(cfg: Config, targets: Any = None, *, evaluations: int | None = None) -> Tuned:
    """The weights nearest ``cfg``'s that meet ``targets`` (default controller.lqr.targets).

    Nelder-Mead over log10 multipliers of state_max[0..3] and input_max, from 0 (the given
    weights), each within +-SPAN_DECADES; at most ``evaluations`` designs (the targets'
    ``evaluations`` unless given), each with one calm-time simulation when a calm target is
    set; it stops at the first design that meets every target. The weights are rounded to 4
    significant digits (as printed and written) and their figures recomputed.
    """
    targets = targets if targets is not None else cfg.controller.lqr.targets
    if targets is None:
        raise ValueError("tune: no targets (controller.lqr.targets is null)")
    budget = evaluations if evaluations is not None else targets.evaluations
    lqr = cfg.controller.lqr
    s0, u0 = np.asarray(lqr.state_max, dtype=float), float(lqr.input_max)
    want_calm = any(getattr(targets, k) is not None for k in SIMULATED)
    cache: dict[tuple, tuple[float, Figures]] = {}
    best: dict[str, Any] = {"cost": math.inf}

    def weights(x: np.ndarray) -> tuple[list[float], float]:
        if not np.any(x):  # the given weights, exactly as given
            return [float(v) for v in s0], u0
        x = np.clip(x, -SPAN_DECADES, SPAN_DECADES)
        s = s0.copy()
        s[list(TUNED)] = s0[list(TUNED)] * 10.0 ** x[:len(TUNED)]
        s = np.clip(s, 1.0e-9, 1.0e9)
        u = float(np.clip(u0 * 10.0 ** x[len(TUNED)], 1.0e-6, 10.0))
        return [float(v) for v in (float(_fmt(v)) for v in s)], float(_fmt(u))

    def evaluate(x: np.ndarray) -> float:
        s, u = weights(np.asarray(x, dtype=float))
        key = (*s, u)
        if key in cache:
            return cache[key][0]
        if len(cache) >= budget:
            raise _Budget
        try:
            fig = figures(with_weights(cfg, s, u), calm=False)
            if fig.stable and want_calm:
                cost_margins = sum(c.violation() for c in checks(targets, fig) if c.key not in SIMULATED)
                # a design far off its margins is not simulated: its calm time cannot save it
                if cost_margins < 0.5:
                    fig = figures(with_weights(cfg, s, u), calm=True, flick=targets.flick)
        except (DesignError, np.linalg.LinAlgError, ValueError):
            fig = Figures(stable=False)
        cs = checks(targets, fig)
        cost = UNSTABLE_COST if not fig.stable else sum(c.violation() ** 2 + c.violation() for c in cs)
        if want_calm and fig.stable and not fig.simulated:
            cost += 1.0  # never simulated: worse than any simulated design near its margins
        cache[key] = (cost, fig)
        if cost < best["cost"]:
            best.update(cost=cost, s=s, u=u, fig=fig)
        if cost == 0.0:
            raise _Met
        return cost

    x0 = np.zeros(len(TUNED) + 1)
    try:
        evaluate(x0)
        start = cache[(*weights(x0)[0], weights(x0)[1])][1]
        simplex = np.vstack([x0] + [x0 + STEP_DECADES * e for e in np.eye(x0.size)])
        scipy.optimize.minimize(evaluate, x0, method="Nelder-Mead",
                                bounds=[(-SPAN_DECADES, SPAN_DECADES)] * x0.size,
                                options={"initial_simplex": simplex, "maxfev": 10 * budget,
                                         "xatol": 1e-3, "fatol": 1e-6})
    except (_Met, _Budget):
        pass
    if "s" not in best:  # no design at all evaluated (a zero budget cannot happen: schema >= 1)
        raise DesignError("tune: no design was evaluated")
    start = cache[(*weights(x0)[0], weights(x0)[1])][1]
    fig: Figures = best["fig"]
    if want_calm and not fig.simulated and fig.stable:
        fig = figures(with_weights(cfg, best["s"], best["u"]), calm=True, flick=targets.flick)
    return Tuned(state_max=best["s"], input_max=best["u"], figures=fig, checks=checks(targets, fig),
                 evaluations=len(cache), start=start, start_checks=checks(targets, start),
                 flick=targets.flick)


class _Met(Exception):
    """Every target met: the search ends."""


class _Budget(Exception):
    """The designs allowed are used up."""


# ---------------------------------------------------------------------- the bring-up rule
# the identified redesign keeps the closed loop of the design it replaces, within these
REFERENCE_SLACK = {"phase": 0.9, "delay": 0.9, "ms": 1.1, "crossover": (0.8, 1.25), "calm": 1.0,
                   "valve_std": 1.1}


def reference_targets(cfg: Config) -> Any:
    """The closed loop ``cfg``'s own design has on its own model, as targets (with slack)."""
    from pendctl.config.controller import TargetsConfig

    fig = figures(cfg, calm=True, flick=0.5)
    sl = REFERENCE_SLACK
    keep = {}
    if fig.stable and fig.phase_deg is not None:
        keep["phase_margin_min_deg"] = sl["phase"] * fig.phase_deg
    if fig.stable and fig.delay_s is not None:
        keep["delay_margin_min_s"] = sl["delay"] * fig.delay_s
    if fig.stable and fig.ms is not None and math.isfinite(fig.ms):
        keep["peak_sensitivity_max"] = sl["ms"] * fig.ms
    if fig.stable and fig.crossover_hz is not None:
        keep["crossover_min_hz"] = sl["crossover"][0] * fig.crossover_hz
        keep["crossover_max_hz"] = sl["crossover"][1] * fig.crossover_hz
    if fig.calm_s is not None:
        keep["calm_max_s"] = min(max(sl["calm"] * fig.calm_s, 0.05), 10.0)
    if fig.valve_std_v is not None:
        keep["valve_std_max_v"] = min(max(sl["valve_std"] * fig.valve_std_v, 1e-3), 5.0)
    return TargetsConfig(**keep), fig


@dataclass
class Redesign:
    """`pendctl identify`'s redesign: what it keeps (the targets), what it sets, what it found."""

    targets: Any  # TargetsConfig: the replaced design's closed loop, with REFERENCE_SLACK
    reference: Figures  # that closed loop's figures, on the config's own model
    pressure_noise: float | None  # estimator.kalman.pressure_noise scaled with tau (None: kept)
    tuned: Tuned

    def sets(self) -> list[str]:
        out = [] if self.pressure_noise is None else \
            [f"estimator.kalman.pressure_noise={_fmt(self.pressure_noise)}"]
        return out + self.tuned.sets()


def redesign(before: Config, after: Config) -> Redesign:
    """The design for the identified plant (``after``) that keeps ``before``'s closed loop.

    Two weights are declared in the drive's own terms and stop meaning the same on another
    drive. The Kalman filter's ``pressure_noise`` enters through the lag (dp' gets it / tau,
    pendctl/control/estimator.py): on a 3x slower drive the filter would assume a 3x smaller
    pressure disturbance, trust its dp model, and the loop as run lose phase (README example:
    56 -> 48 deg, a stick-slip cycle of 1 deg and no calm). It is scaled by tau_after/tau_before,
    which keeps the disturbance rate. Then the LQR's Bryson weights are tuned (:func:`tune`)
    to ``before``'s own figures (:func:`reference_targets`), or to ``after``'s
    controller.lqr.targets when it declares them.
    """
    targets, ref = reference_targets(before)
    if after.controller.lqr.targets is not None and after.controller.lqr.targets.any():
        targets = after.controller.lqr.targets
    noise = None
    if after.estimator.kind == "kalman" and after.plant.tau != before.plant.tau:
        k = after.estimator.kalman
        if k.pressure_noise == before.estimator.kalman.pressure_noise:  # a value set for after: kept
            noise = float(_fmt(float(np.clip(k.pressure_noise * after.plant.tau / before.plant.tau,
                                             1.0e-3, 1.0e7))))
            kal = k.model_copy(update={"pressure_noise": noise})
            est = after.estimator.model_copy(update={"kalman": kal})
            after = after.model_copy(update={"estimator": est})
    return Redesign(targets=targets, reference=ref, pressure_noise=noise, tuned=tune(after, targets))


# ---------------------------------------------------------------------- what design prints
WRITE_MARK = "# pendctl design: tuned weights"


def report_lines(t: Tuned, write: str | None = None) -> list[str]:
    """`pendctl design`'s lines for a tuned design: the weights, each target, how to keep them."""
    state = ", ".join(_fmt(s) for s in t.state_max)
    out = [f"design to targets (controller.lqr.targets, {t.evaluations} designs tried): "
           f"{'every target met' if t.met else f'{len(t.unmet)} of {len(t.checks)} targets NOT met'}",
           f"  tuned weights: state_max [{state}] [m, m/s, rad, rad/s, Pa], input_max {_fmt(t.input_max)} V"]
    for c, c0 in zip(t.checks, t.start_checks, strict=True):
        out.append(f"  {'met    ' if c.met else 'NOT MET'} {c.line()} "
                   f"(the given weights: {c0.fmt(c0.value)})")
    if t.figures.simulated:
        out.append(f"  calm time and valve std: a {t.flick:g} rad/s flick at {FLICK_AT_S:g} s of a "
                   f"{RUN_S:g} s "
                   "run on the design model as the rig (plant:, first-order drive, no delay)")
    if write:
        out.append(f"  wrote {write}: keep the weights with `include: {write}` in the config, or "
                   f"--set include={write}")
    elif t.met and t.evaluations == 1:
        out.append("  the config's own weights meet every target: nothing to change")
    else:
        near = "" if t.met else " (the nearest it reached: check it before you keep it)"
        out.append(f"  keep them{near}: add this to the config (or write it with --write FILE, include: it):")
        out += ["    " + line for line in t.fragment().splitlines()]
    return out


def write_fragment(path: str, t: Tuned, config: Any) -> None:
    """The tuned weights as an include:-able fragment, atomically; never over the config
    or over a file that is not such a fragment (its first line :data:`WRITE_MARK`)."""
    import os
    from pathlib import Path

    from pendctl.errors import UserError
    from pendctl.outfile import write_text

    p, where = Path(path), f"pendctl design: --write {path}"
    if p.exists() and config is not None and os.path.exists(config) and os.path.samefile(p, config):
        raise UserError(f"{where}: is the config file (--config); expected a fragment of its own")
    if p.is_dir():
        raise UserError(f"{where}: is a directory, expected a file name")
    if not p.parent.is_dir():
        raise UserError(f"{where}: no such folder {p.parent}")
    if p.exists():
        try:
            with open(p, encoding="utf-8", errors="replace") as f:
                first = f.readline(200)
        except OSError as exc:
            raise UserError(f"{where}: cannot read it ({exc.strerror}) to check it is a fragment") from None
        if not first.startswith(WRITE_MARK):
            raise UserError(f"{where}: exists and is not a fragment pendctl design wrote (its first line is "
                            f"not {WRITE_MARK!r}); choose another name, the file is left alone")
    met = "every target met" if t.met else "NOT met: " + ", ".join(c.key for c in t.unmet)
    text = (f"{WRITE_MARK} (controller.lqr.targets: {met})\n"
            "# use: `include: <this file>` in the config (its keys win), or --set include=<this file>\n"
            + "".join(f"# {c.line()}\n" for c in t.checks) + t.fragment())
    try:
        write_text(p, text)
    except OSError as exc:
        raise UserError(f"{where}: cannot write ({exc.strerror})") from None
