"""The shipped controller on the pneumatic drive with I/O delay: why it chatters, what bounds it.

    python benchmarks/bench_pneumatic_delay.py               # the tables and the closed-loop grid
    python benchmarks/bench_pneumatic_delay.py --plot docs   # and the figures
    python benchmarks/bench_pneumatic_delay.py --limits null,1.25,1.5,1.75   # the bound's window

1. Small-signal u -> dp and u -> slider of the pneumatic drive (pendctl.model.linear
   linearise_pneumatic, at the null, mid-stroke, friction off; slider free, and held as a
   1e6 kg carriage) against the design model's (1), 0.5-100 Hz.
2. The loop's margins on that linearised truth (the controller as it runs, Kalman filter in it;
   pendctl.design.margins), for the nominal drive, a 60 Hz spool and half the dead volume, with
   0, 5 and 10 ms of I/O delay: the linear loop holds in every case.
3. The large-signal cause: a metering edge's flow gain on the catalogue curve grows from 2.7 %/V
   at the null to 31 %/V past 0.5 V, ~10x the one the small-signal fit (and the design) sees;
   its describing function against the command amplitude, and the upper gain margins of 2.
   And (1) fitted to steps of growing amplitude: the gain a lab identification would see.
4. The closed-loop grid (pendctl.simulate, the one control path): 0.5 and 1 rad/s flicks at
   2 s, both signs, seeds 1-2, 0 and 3 N Coulomb friction, on those rigs, without and with
   controller.output_limit; valve std from 4 s to the end (8 s runs), trips by reason (the
   valve_chatter trip stops the chatter at the null; --set limits.max_valve_swings=199, which
   only a swing on every period would exceed, lets the chatter run to be measured). Prints; not
   a test.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.sim.rig import build_plant  # noqa: E402
from pendctl.config import load_config  # noqa: E402
from pendctl.design import design  # noqa: E402
from pendctl.design import margins as mg  # noqa: E402
from pendctl.design.truth import delayed_plant  # noqa: E402
from pendctl.model import PlantParams, linearise  # noqa: E402
from pendctl.model.linear import linearise_pneumatic  # noqa: E402
from pendctl.model.pneumatic import null_equilibrium  # noqa: E402
from pendctl.model.pneumatic_response import make_drive, small_signal_fit  # noqa: E402
from pendctl.simulate import simulate  # noqa: E402

CONFIG = ROOT / "config" / "pendulum.yaml"
RIGS = {"nominal": [], "spool 60 Hz": ["rig.spool_cutoff_hz=60"],
        "dead volume x0.5": ["rig.pneumatic.dead_volume_a=2.525e-5", "rig.pneumatic.dead_volume_b=2.525e-5"]}
DELAYS = (0.0, 0.005, 0.01)
FREQS = (0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)
FLICKS = (0.5, -0.5, 1.0, -1.0)
RUN_S, STEADY_FROM_S = 8.0, 4.0


def truth(common: list[str], sets: list[str]):
    """(config, linearised pneumatic truth (A, B, C), the plant, the same plant held)."""
    cfg = load_config(CONFIG, ["rig.drive=pneumatic", "rig.friction.model=none", *common, *sets]).config
    plant = build_plant(cfg)
    held = make_drive(plant.params, plant.pneumatic, "blocked")
    return cfg, linearise_pneumatic(plant), plant, linearise_pneumatic(held)


def truth_loop(A, B, C, ctrl: mg.StateSpace, delay_s: float) -> mg.StateSpace:
    """The controller on the continuous truth (A, B, C), ZOH-sampled, the command reaching it
    delay_s later (any fraction of a period: pendctl.design.truth.delayed_plant, what `pendctl
    design` prints for the rig), broken at its input."""
    return mg.series(ctrl, delayed_plant(A, B, C, ctrl.period, delay_s))


def response(A, B, C, f_hz: np.ndarray) -> np.ndarray:
    """y/u at s = j 2 pi f, one row per frequency: [q1, q2, dp]."""
    s = 2j * np.pi * np.asarray(f_hz)
    return np.array([(C @ np.linalg.solve(si * np.eye(A.shape[0]) - A, B))[:, 0] for si in s])


def describing_gain(plant, a: float) -> float:
    """Describing function of a chamber's flow gain, the opening edge less the closing one
    (the leak cancels), relative to its slope at the null, at amplitude a (fraction of stroke)."""
    theta = np.linspace(0.0, 2.0 * math.pi, 2001)[:-1]

    def opening(s: float) -> float:
        return plant.edge_conductance(s) - plant.edge_conductance(-s)

    h = 1e-6
    slope = (opening(h) - opening(-h)) / (2.0 * h)
    first = np.mean([opening(a * math.sin(t)) * math.sin(t) for t in theta]) * 2.0
    return first / (a * slope)


def section_response(common: list[str]) -> dict:
    cfg, (A, B, C), _, (Ah, Bh, Ch) = truth(common, [])
    Ad_, Bd_, Cd_ = linearise(PlantParams.from_config(cfg))
    f = np.array(FREQS)
    free, held, model = response(A, B, C, f), response(Ah, Bh, Ch, f), response(Ad_, Bd_, Cd_, f)
    print("1. u -> dp [Pa/V] and u -> slider [m/V], magnitude / phase [deg], pneumatic truth "
          "(linearised at the null, mid-stroke) against the design model (1)")
    print("| f [Hz] | dp/u free | dp/u held | dp/u design | q1/u free | q1/u design |")
    print("|---|---|---|---|---|---|")
    for i, fi in enumerate(f):
        def c(z: complex, fmt: str = ".3g") -> str:
            return f"{abs(z):{fmt}} / {math.degrees(np.angle(z)):.0f}"
        print(f"| {fi:g} | {c(free[i, 2])} | {c(held[i, 2])} | {c(model[i, 2])} | {c(free[i, 0])} | "
              f"{c(model[i, 0])} |")
    flow = B[7, 0] * A[4, 6] / -A[7, 6] * 2.0  # d(dp)/dt per volt, slider held, at DC spool
    print(f"   high-frequency gain d(dp)/dt per V: truth {flow:.3g} Pa/(V s), design K/tau "
          f"{cfg.plant.K / cfg.plant.tau:.3g} Pa/(V s) (ratio {flow / (cfg.plant.K / cfg.plant.tau):.2f})")
    return {"f": f, "free": free, "held": held, "model": model}


def section_margins(common: list[str]) -> None:
    print("\n2. margins of the loop as it runs on the linearised truth (shipped gain and Kalman filter)")
    print("| rig | I/O delay [ms] | stable | phase margin [deg] @ [Hz] | delay margin left [ms] | "
          "gain margin (lower, upper) | phase crossover [Hz] |")
    print("|---|---|---|---|---|---|---|")
    for name, sets in RIGS.items():
        cfg, (A, B, C), _, _ = truth(common, sets)
        report = design(cfg)
        ctrl = mg.controller_model(cfg, report)
        for d in DELAYS:
            m = mg.frequency_margins(truth_loop(A, B, C, ctrl, d))
            L = m.response  # the phase crossover that sets the upper gain margin: L = -1 / gain_upper
            cross = [i for i in np.nonzero(np.diff(np.sign(L.imag)) != 0)[0] if L.real[i] < 0]
            pc = [] if m.gain_upper is None or not cross else [
                m.w[min(cross, key=lambda i: abs(L.real[i] + 1.0 / m.gain_upper))] / (2 * math.pi)]
            pm = "-" if m.phase_deg is None else f"{m.phase_deg:.1f} @ {m.crossover_rad_s / 2 / math.pi:.2f}"
            dm = "-" if m.delay_s is None else f"{m.delay_s * 1e3:.1f}"
            _, up = mg.eigen_gain_margins(truth_loop(A, B, C, ctrl, d))
            assert m.stable and abs(up - m.gain_upper) < 1e-3 * up, (up, m.gain_upper)  # eigenvalues agree
            gl = "-" if m.gain_lower is None else f"{m.gain_lower:.3f}"
            gu = "-" if m.gain_upper is None else f"{m.gain_upper:.2f}"
            print(f"| {name} | {d * 1e3:g} | {m.stable} | {pm} | {dm} | {gl}, {gu} | "
                  f"{', '.join(f'{x:.1f}' for x in pc) or '-'} |")


def section_edges(common: list[str]) -> dict:
    _, _, plant, _ = truth(common, [])
    pn = plant.pneumatic
    _, leak = null_equilibrium(pn)
    full = pn.sonic_conductance * pn.flow_scale
    amps = np.linspace(0.05, 5.0, 100)
    df = np.array([describing_gain(plant, a / pn.spool_full_scale) for a in amps])
    curve = ", ".join(f"{v:g} V {q:.1%}" for v, q in pn.flow_curve[1:])
    print(f"\n3. metering edge: the catalogue curve (share of the full {full:.3g} m^3/(s Pa)) {curve}; "
          f"leak {leak:.3g} m^3/(s Pa) on every edge")
    dfs = ", ".join(f"{a:g} V {describing_gain(plant, a / pn.spool_full_scale):.2f}"
                    for a in (0.2, 0.5, 1.0, 1.5, 2, 3, 5))
    print(f"   describing function (gain over the small-signal gain) at command amplitude: {dfs}")
    print("   (1) fitted to square-wave steps of growing amplitude (pendctl excite --experiment steps, "
          "pneumatic_response.small_signal_fit), slider in its PD loop / clamped:")
    print("| steps [V] | tau, K loop [s, Pa/V] | K/tau loop [Pa/(V s)] | tau, K clamped | K/tau clamped |")
    print("|---|---|---|---|---|")
    for a in (0.2, 1.0, 1.5, 2.0, 3.0):
        fl, fb = (small_signal_fit(plant.params, pn, hold=h, levels=(a, -a)) for h in ("loop", "blocked"))
        print(f"| +-{a:g} | {fl.tau:.3f}, {fl.K:.3g} | {fl.K / fl.tau:.3g} | {fb.tau:.3f}, {fb.K:.3g} | "
              f"{fb.K / fb.tau:.3g} |")
    return {"amps": amps, "df": df}


def run(common: list[str], sets: list[str], fc: float, flick: float, seed: int):
    friction = [f"rig.friction.coulomb={fc!r}", f"rig.friction.static={1.5 * fc!r}"]
    cfg = load_config(CONFIG, ["rig.drive=pneumatic", *friction, f"rig.seed={seed}", *common, *sets]).config
    return simulate(cfg, RUN_S, [(2.0, flick)])


def section_grid(common: list[str], limits: list[str]) -> None:
    grid = {f"delay {d * 1e3:g} ms": [f"rig.delay_s={d!r}"] for d in DELAYS}
    grid.update(list(RIGS.items())[1:])
    print(f"\n4. closed loop, {RUN_S:g} s, flicks {FLICKS} rad/s at 2 s, seeds 1-2, valve std from "
          f"{STEADY_FROM_S:g} s; worst of 8 per cell: valve std [V] / max angle [deg], trips")
    heads = [f"output_limit {lim}, {fc:g} N" for lim in limits for fc in (0.0, 3.0)]
    print("| rig (pneumatic) | " + " | ".join(heads) + " |")
    print("|---" * (1 + len(heads)) + "|")
    for name, sets in grid.items():
        cells = []
        for lim, fc in itertools.product(limits, (0.0, 3.0)):
            std, ang, trips = 0.0, 0.0, {}
            for flick, seed in itertools.product(FLICKS, (1, 2)):
                r = run(common, [*sets, f"controller.output_limit={lim}"], fc, flick, seed)
                if r.trip is not None:
                    trips[r.trip["reason"]] = trips.get(r.trip["reason"], 0) + 1
                    continue
                t, v = r.column("t_s"), r.column("valve_v")
                std = max(std, float(v[t >= STEADY_FROM_S].std()))
                ang = max(ang, math.degrees(float(np.abs(r.column("angle_rad")).max())))
            tripped = ", ".join(f"{n} {why}" for why, n in trips.items())
            held = f"{std:.2f} / {ang:.2f}" if sum(trips.values()) < len(FLICKS) * 2 else "-"
            cells.append(held + (f", trips: {tripped}" if trips else ""))
        print(f"| {name} | " + " | ".join(cells) + " |")


def plot(out: Path, fr: dict, edges: dict, common: list[str]) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = np.geomspace(0.5, 100.0, 300)
    cfg, (A, B, C), _, (Ah, Bh, Ch) = truth(common, [])
    Ad_, Bd_, Cd_ = linearise(PlantParams.from_config(cfg))
    curves = {"pneumatic, slider free": response(A, B, C, f),
              "pneumatic, slider held": response(Ah, Bh, Ch, f),
              "design model (1)": response(Ad_, Bd_, Cd_, f)}
    fig, ax = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for name, h in curves.items():
        ax[0, 0].loglog(f, np.abs(h[:, 2]), label=name)
        ax[1, 0].semilogx(f, np.degrees(np.unwrap(np.angle(h[:, 2]))), label=name)
        if "held" not in name:
            ax[0, 1].loglog(f, np.abs(h[:, 0]), label=name)
            ax[1, 1].semilogx(f, np.degrees(np.unwrap(np.angle(h[:, 0]))), label=name)
    ax[0, 0].set_ylabel("|dp/u| [Pa/V]")
    ax[1, 0].set_ylabel("phase [deg]")
    ax[0, 1].set_ylabel("|q1/u| [m/V]")
    for a in ax[1]:
        a.set_xlabel("frequency [Hz]")
    for a in ax.ravel():
        a.grid(True, which="both", alpha=0.3)
    ax[0, 0].legend(fontsize=8)
    fig.suptitle("small-signal u -> dp and u -> slider at the null, mid-stroke")
    fig.tight_layout()
    fig.savefig(out / "pneumatic-response.png", dpi=110)

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(edges["amps"], edges["df"])
    ax[0].set_xlabel("command amplitude about the null [V]")
    ax[0].set_ylabel("flow gain / small-signal gain (describing function)")
    ax[0].grid(True, alpha=0.3)
    for lim, label in (("null", "output_limit null (shipped), valve_chatter trip off"),
                       ("1.5", "output_limit 1.5 V")):
        sets = ["rig.delay_s=0.005", f"controller.output_limit={lim}", "limits.max_valve_swings=199"]
        r = run(common, sets, 0.0, 0.5, 1)
        t = r.column("t_s")
        sel = (t > 1.9) & (t < 2.6)
        ax[1].plot(t[sel], r.column("valve_v")[sel], label=label)
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel("valve command [V]")
    ax[1].set_title("pneumatic, 5 ms I/O delay, 0.5 rad/s flick at 2 s")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "pneumatic-chatter.png", dpi=110)
    print(f"\nfigures: {out / 'pneumatic-response.png'}, {out / 'pneumatic-chatter.png'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="an override under every case (repeatable)")
    ap.add_argument("--plot", type=Path, default=None, metavar="DIR", help="write the figures there")
    ap.add_argument("--no-grid", action="store_true", help="skip the closed-loop grid")
    ap.add_argument("--limits", default="null,1.5", help="controller.output_limit values the grid compares")
    args = ap.parse_args()
    common = list(args.sets)
    fr = section_response(common)
    section_margins(common)
    edges = section_edges(common)
    if not args.no_grid:
        section_grid(common, args.limits.split(","))
    if args.plot is not None:
        plot(args.plot, fr, edges, common)


if __name__ == "__main__":
    main()
