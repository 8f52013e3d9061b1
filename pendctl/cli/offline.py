"""Offline commands: check-config, design, simulate, plot."""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from pendctl.config import EXPERIMENTS, GAIN_UNITS, STATE_NAMES, load_config
from pendctl.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    from pendctl.cli.main import config_args

    p = sub.add_parser("check-config", help="validate a config as `start` would and print a summary")
    config_args(p)
    p.add_argument("--no-host-checks", action="store_true",
                   help="skip the checks of this machine (calibration file, socket and recorder "
                        "folders): for a config written for another PC")
    p.set_defaults(func=cmd_check_config)

    p = sub.add_parser("design", help="open-loop analysis, the LQR gain and the loop's stability margins")
    config_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="PNG",
                   help="Bode and Nyquist plots of the loop with the margins marked (needs matplotlib)")
    p.add_argument("--write", metavar="YAML", help="with controller.lqr.targets: write the tuned weights as "
                   "a config fragment (include: it)")
    p.set_defaults(func=cmd_design)

    p = sub.add_parser("simulate", help="offline closed-loop simulation (simulated time)")
    config_args(p)
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds (default 10)")
    p.add_argument("--flick", action="append", default=[], metavar="T:DW",
                   help="at T s add DW rad/s to the pendulum (repeatable)")
    p.add_argument("--out", metavar="CSV", help="write one row per control period")
    p.add_argument("--plot", metavar="PNG", help="plot slider and angle (needs matplotlib)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--experiment", choices=EXPERIMENTS, default=None,
                   help="run this bring-up experiment (pendctl excite's) instead of balancing, the rig in "
                        "its state (rod turned down: rig.rod=down); --out writes what excite records")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("plot", help="plot a CSV from simulate --out or record")
    p.add_argument("csv", metavar="CSV")
    p.add_argument("-o", "--output", required=True, metavar="PNG")
    p.add_argument("--title", default=None)
    p.set_defaults(func=cmd_plot)


def cmd_check_config(args: argparse.Namespace) -> int:
    from pendctl.preflight import preflight

    lc = load_config(args.config, args.overrides)
    pf = preflight(lc, host=not args.no_host_checks)
    c = lc.config
    print(f"config ok: {lc.path}")
    print(f"  plant: m1={c.plant.m1} kg m2={c.plant.m2} kg L={c.plant.L} m b={c.plant.b} N s/m "
          f"A={c.plant.A} m^2 tau={c.plant.tau} s K={c.plant.K:g} Pa/V; friction "
          f"{c.plant.friction.model} (Fc={c.plant.friction.coulomb} N, Fs={c.plant.friction.static} N)")
    zmax = np.abs(pf.report.poles_closed).max()
    print(f"  controller: {c.controller.kind} at {c.controller.rate_hz:g} Hz, estimator "
          f"{c.estimator.kind}; gain {'explicit' if c.controller.gain else 'designed'}, closed loop "
          f"{'stable' if pf.report.stable else 'UNSTABLE'} (|z|max {zmax:.4f})")
    print(f"  valve: null {c.valve.null_voltage} V, written as D/A code {pf.null_code} = {pf.null_v:.4f} V "
          f"({c.valve.dac_bits} bits over [{c.valve.dac_min:g}, {c.valve.dac_max:g}] V); commands in "
          f"[{c.valve.min_voltage}, {c.valve.max_voltage}] V")
    print(f"  limits: stroke +-{c.limits.stroke} m, angle +-{math.degrees(c.limits.angle):.1f} deg, "
          f"latency {c.limits.max_latency_ms} ms")
    backend = c.backend.kind
    if backend == "pcl812":
        backend += f" via {c.backend.pcl812.transport} {c.backend.pcl812.device} " \
                   f"@0x{c.backend.pcl812.base_address:x}"
    else:
        backend += f" ({c.backend.sim.mode}, {pf.sim_substeps} integration sub-steps a period)"
    print(f"  backend: {backend}")
    print(f"  telemetry: {pf.telemetry_rows} rows ({pf.telemetry_bytes / 2**20:.1f} MiB) for "
          f"{c.daemon.flight_recorder_s:g} s of flight recording")
    if pf.host_checked:
        cal = "none (offsets from the config)" if pf.zeros is None else \
            f"slider {pf.zeros.slider:+.4f} V, angle {pf.zeros.angle:+.4f} V"
        print(f"  this machine: socket {pf.socket} ({pf.socket_note}); flight recorder "
              f"{pf.recorder_dir} ({pf.recorder_note}); calibration {cal}")
    else:
        print("  this machine: not checked (--no-host-checks): calibration file, socket and recorder "
              "folders")
    return 0


def _design_or_error(lc):
    from pendctl.preflight import checked_design

    return checked_design(lc)


def _fmt_poles(poles) -> str:
    out = []
    for z in sorted(np.asarray(poles, dtype=complex), key=lambda z: (z.real, z.imag)):
        out.append(f"{z.real:.4g}{z.imag:+.4g}j" if abs(z.imag) > 1e-9 else f"{z.real:.4g}")
    return ", ".join(out)


def cmd_design(args: argparse.Namespace) -> int:
    from pendctl.design.margins import margins
    from pendctl.design.stick_slip import stuck_phase

    lc = load_config(args.config, args.overrides)
    r = _design_or_error(lc)
    if args.plot:
        _writable(args.plot, "--plot")
    tuned = _tuned(lc, args)
    m = margins(lc.config, r)
    stuck = stuck_phase(lc.config, r)
    truth, limits = _truth(lc.config, r)
    if args.plot:
        from pendctl.plot_margins import plot_margins

        plot_margins(m, args.plot, title=f"pendctl design: {lc.path.name}")
    if args.json:
        print(json.dumps({**r.to_json(), "margins": m.to_json(),
                          "truth": None if truth is None else {**truth.to_json(), "large_signal": limits},
                          "stick_slip": None if stuck is None or not r.stable else stuck.to_json(),
                          **({} if tuned is None else {"targets": tuned.to_json()})},
                         default=float))
        for c in [] if tuned is None else tuned.unmet:
            print(f"pendctl design: {tuned.unmet_line(c)}", file=sys.stderr)
        return 0 if tuned is None or tuned.met else 1
    c = r.controllable
    print(f"open-loop poles [rad/s]: {_fmt_poles(r.poles_open)}")
    print(f"controllable: {'yes' if c['controllable'] else 'NO'} (rank {c['rank']}/5, condition "
          f"{c['condition']:.3g}; {c['condition_scaled']:.3g} in Bryson-scaled states)")
    print(f"gain ({r.source}, discrete at {r.rate_hz:g} Hz), u = -K (x - x_ref):")
    for name, unit, k in zip(STATE_NAMES, GAIN_UNITS, r.K.ravel(), strict=True):
        print(f"  K[{name}] = {k: .6g} {unit}")
    if r.K_continuous is not None:
        print("continuous LQR gain: " + ", ".join(f"{k:.6g}" for k in r.K_continuous.ravel()))
    print(f"closed-loop poles, discrete |z|max {np.abs(r.poles_closed).max():.4f}: "
          f"{_fmt_poles(r.poles_closed)}")
    print(f"closed-loop poles, continuous equivalent ln(z)/T [rad/s]: "
          f"{_fmt_poles(r.poles_closed_continuous)}")
    _print_margins(m)
    if truth is not None:
        _print_truth(m, truth, limits)
    _print_stick_slip(stuck, r.stable, lc.config.limits.angle)
    if args.plot:
        print(f"wrote {args.plot}")
    if not r.stable:
        print("WARNING: the closed loop is unstable with this gain", file=sys.stderr)
    if tuned is None:
        return 0
    from pendctl.design.spec import report_lines

    for line in report_lines(tuned, args.write):
        print(line)
    for c in tuned.unmet:
        print(f"pendctl design: {tuned.unmet_line(c)}", file=sys.stderr)
    return 0 if tuned.met else 1


def _tuned(lc, args):
    """controller.lqr.targets: the weights tuned to them (pendctl/design/spec.py), else None."""
    targets = lc.config.controller.lqr.targets
    if targets is None or not targets.any():
        if args.write:
            raise UserError("pendctl design: --write: the config declares no controller.lqr.targets; "
                            "there are no tuned weights to write")
        return None
    from pendctl.design.spec import tune, write_fragment

    if args.write:
        _writable(args.write, "--write")
    tuned = tune(lc.config)
    if args.write:
        write_fragment(args.write, tuned, lc.path)
    return tuned


# the largest predicted cycle tests/test_stick_slip.py checked (2.06 deg, the filtered derivative
# at Fs 7.5 N); at 15 N (4.1 deg predicted) that loop lost the pendulum
CHECKED_CYCLE_RAD = math.radians(2.1)


def _print_stick_slip(stuck, stable: bool, angle_limit: float) -> None:
    """The limit cycle plant.friction's breakaway will leave (pendctl.design.stick_slip)."""
    if not stable:
        print("stick-slip: no prediction: the closed loop is unstable")
        return
    if stuck is None:
        print("stick-slip: no prediction: on a stuck slider a mode of the controller outgrows the pendulum")
        return
    boost = f" with kind stick's boost {stuck.boost:g}" if stuck.boost else ""
    per_deg = 1.0 / math.degrees(stuck.divergence_per_newton)
    print(f"stick-slip: on a stuck slider the loop{boost} builds {per_deg:.1f} N of piston force per "
          "degree of the pendulum's divergence q2 + q2'/w0")
    if stuck.breakaway_n is None:
        print("  plant.friction has no stick friction: no limit cycle predicted")
        return
    peak = stuck.limit_cycle_rad
    if peak >= angle_limit:
        print(f"  breakaway plant.friction.static {stuck.breakaway_n:g} N: the pendulum passes limits.angle "
              f"{math.degrees(angle_limit):.1f} deg before the slider breaks away; it trips, not cycles")
        return
    if peak > CHECKED_CYCLE_RAD:
        how = (f"past the {math.degrees(CHECKED_CYCLE_RAD):g} deg it was checked to: a loop with a cycle "
               "this large may lose the pendulum instead")
    elif stuck.boost:
        how = "kind stick's pull-back is not in it: measured 0.74-1.07 of it"
    else:
        how = ("checked on the simulated first-order rig at 200 Hz: plain LQR within 4 %, other weights "
               "and the filtered derivative within 6 %; the pneumatic drive's 25-35 % larger")
    print(f"  breakaway plant.friction.static {stuck.breakaway_n:g} N -> a limit cycle of about "
          f"{math.degrees(peak):.2f} deg peak tilt ({how})")


def _gain(g) -> str:
    return "none" if g is None else f"{g:.3g} ({20 * math.log10(g):+.1f} dB)"


def _margin_rows(loops) -> list[tuple[str, list[str]]]:
    """One margin a line, a column per loop."""
    def cols(f):
        return [f(x) if x.stable else "unstable" for x in loops]

    return [
        ("gain margin, lower", cols(lambda x: _gain(x.gain_lower))),
        ("gain margin, upper", cols(lambda x: _gain(x.gain_upper))),
        ("phase margin", cols(lambda x: "none" if x.phase_deg is None else
                              f"{x.phase_deg:.1f} deg at {x.crossover_rad_s / (2 * math.pi):.2f} Hz")),
        ("delay margin", cols(lambda x: "none" if x.delay_s is None else
                              f"{x.delay_s * 1e3:.1f} ms ({x.delay_samples:.2f} samples)")),
        ("modulus margin min|1+L|", cols(lambda x: f"{x.modulus:.3f} (Ms {1 / x.modulus:.2f}) at "
                                         f"{x.modulus_rad_s / (2 * math.pi):.1f} Hz")),
    ]


def _print_check(side: str, x, c: dict, extra: str = "") -> None:
    if not x.stable:
        print(f"  {side}: the closed loop is unstable; no margins")
        return
    verdict = "eigenvalues agree" if c["agree"] else "EIGENVALUES DISAGREE"
    tau = "none" if c["delay_s"] is None else f"{c['delay_s'] * 1e3:.1f} ms"
    print(f"  {side}: {verdict}: gains {_gain(c['gain_lower'])} .. {_gain(c['gain_upper'])}, "
          f"delay {tau} (ZOH, fractional{extra}), unstable from {c['unstable_at_samples']} added samples")


def _print_margins(m) -> None:
    """Loop as run beside full-state feedback, one margin a line."""
    print(f"stability margins at the plant input ({m.estimator} estimator in the loop as run):")
    print(f"  {'':24} {'loop as run':<28} full state")
    for name, (a, b) in _margin_rows((m.loop, m.full_state)):
        print(f"  {name:24} {a:<28} {b}")
    for side, key, x in (("loop as run", "loop_as_run", m.loop), ("full state", "full_state", m.full_state)):
        _print_check(side, x, m.checks[key])


def _truth(cfg, r):
    """(the loop as run on the rig's linearisation, its large-signal limits), or (None, None)
    when the rig's linearisation is the design model's."""
    from pendctl.control.safety import RAIL_BAND
    from pendctl.design.truth import large_signal, rig_differs, truth_margins

    if not rig_differs(cfg):
        return None, None
    t = truth_margins(cfg, r)
    return t, large_signal(cfg, t.model, RAIL_BAND)


def _print_truth(m, t, limits: dict) -> None:
    """The same controller on the rig (rig:, the simulated truth) beside the design model."""
    delay = t.model.delay_s
    print(f"margins on the rig's own linearisation, the same controller as run (rig: {t.model.description}):")
    print(f"  {'':24} {'design model (plant:)':<28} rig")
    for name, (a, b) in _margin_rows((m.loop, t.loop)):
        if name == "delay margin" and delay > 0.0 and t.loop.stable:
            b += f" on top of rig.delay_s {delay * 1e3:g} ms"
        print(f"  {name:24} {a:<28} {b}")
    _print_check("rig", t.loop, t.check, f", on top of rig.delay_s {delay * 1e3:g} ms" if delay > 0.0 else "")
    print("  large-signal limits on the command (the margins above are linear and do not see them):")
    parts = []
    region = limits["flow_gain_region"]
    if region is not None:
        lo, hi = region["lower_v"], region["upper_v"]
        span = ("over the whole stroke" if lo is None and hi is None else
                f"for {'the low rail' if lo is None else f'{lo:+.2f} V'} .. "
                f"{'the high rail' if hi is None else f'{hi:+.2f} V'} about the null")
        parts.append(f"the valve's flow gain stays within {region['ratio']:g}x of its null slope {span} "
                     f"(up to {region['max_gain_ratio']:.1f}x past it)")
    ol = limits["output_limit_v"]
    parts.append("controller.output_limit null (no bound)" if ol is None else
                 f"controller.output_limit +-{ol:g} V")
    lo, hi = limits["rails_v"]
    parts.append(f"the valve's rails {lo:+g} .. {hi:+g} V")
    print(f"    {'; '.join(parts)}")
    verdict = f"    the command is bounded by {limits['bound']}: +-{limits['bound_v']:.2f} V about the null"
    if region is not None and limits["bound"] == "the valve's flow-gain region" and t.loop.stable:
        up = t.loop.gain_upper
        if up is not None and region["max_gain_ratio"] > up:
            verdict += (f"; past it the flow gain (up to {region['max_gain_ratio']:.1f}x) exceeds the rig's "
                        f"upper gain margin {up:.3g}: a command that leaves it can chatter")
    print(verdict)
    g = limits.get("governor")
    if g is not None:
        print(f"    controller.governor: while the command's RMS above {g['highpass_hz']:g} Hz passes "
              f"{g['threshold_v']:g} V, the feedback's bound contracts to +-{g['floor_v']:g} V, and widens "
              "again when it is quiet (docs/robust-default.md)")
    cw = limits["chatter_watch"]
    print(f"    chatter watch: valve_chatter trips past {cw['max_valve_swings']} rail-to-rail swings (from "
          f"below {cw['low_v']:g} V to above {cw['high_v']:g} V) in {cw['valve_swing_window_s']:g} s")


def cmd_simulate(args: argparse.Namespace) -> int:
    from pendctl.preflight import preflight
    from pendctl.simulate import parse_flick, simulate
    from pendctl.telemetry import write_csv

    if args.experiment:
        return _simulate_experiment(args)
    args.duration = 10.0 if args.duration is None else args.duration
    lc = load_config(args.config, args.overrides)
    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise UserError(f"pendctl: --duration: got {args.duration}, expected a positive number of seconds")
    flicks = [parse_flick(f) for f in args.flick]
    for text, (t, _) in zip(args.flick, flicks, strict=True):
        if t >= args.duration:
            raise UserError(f"pendctl: --flick {text}: at {t:g} s, expected a time before the end of "
                            f"the run (--duration {args.duration:g} s)")
    pf = preflight(lc, daemon=False)
    result = simulate(lc.config, args.duration, flicks, cycle=pf.cycle)
    trips = [(result.trip["t_s"], result.trip["reason"])] if result.trip else None
    if args.out:
        _writable(args.out, "--out")
        write_csv(args.out, result.rows, trips)
    if args.plot:
        from pendctl.plotting import plot_run

        _writable(args.plot, "--plot")
        plot_run({n: result.column(n) for n in ("t_s", "slider_m", "angle_rad", "valve_v", "state")},
                 args.plot, title=f"pendctl simulate: {lc.path.name}", flicks=flicks, trips=trips)
    s = result.summary()
    if args.json:
        print(json.dumps(s))
    else:
        settle = "never" if s["settle_s"] is None else f"{s['settle_s']:.2f} s"
        print(f"simulated {s['duration_s']:.2f} s at {lc.config.controller.rate_hz:g} Hz "
              f"({s['realtime_factor']:.0f}x real time): max |angle| {s['max_angle_deg']:.2f} deg, "
              f"max |slider| {s['max_slider_m'] * 1e3:.1f} mm, calm after {settle}, "
              f"{'FELL' if s['fell'] else 'held'}"
              + (f" (trip: {s['trip']['reason']} at {s['trip']['t_s']:.2f} s)" if s["trip"] else ""))
    return 0


def _simulate_experiment(args: argparse.Namespace) -> int:
    """The experiment through the one control path on the lock-step rig, in the rig state its
    confirmation names: a bring-up daemon (ident.bring_up), the rod turned down on its hub
    (rig.rod=down) and, for the swing, released from ident.swing.release_angle. --set wins."""
    from pendctl.ident.experiments import make_experiment, simulated_rig_state
    from pendctl.preflight import preflight
    from pendctl.simulate import simulate_experiment
    from pendctl.telemetry import write_csv

    name = args.experiment
    for flag, given in (("--duration", args.duration is not None), ("--flick", bool(args.flick)),
                        ("--plot", bool(args.plot))):
        if given:
            raise UserError(f"pendctl: simulate --experiment {name}: {flag} is not for an experiment (its "
                            f"length and excitation are ident.{name}'s; plot the CSV with pendctl plot)")
    state = simulated_rig_state(load_config(args.config, args.overrides).config, name)
    lc = load_config(args.config, [*state, *args.overrides])
    if args.out:
        _writable(args.out, "--out")
    pf = preflight(lc, daemon=False)
    run = simulate_experiment(lc.config, make_experiment(lc.config, name), cycle=pf.cycle)
    if args.out:
        write_csv(args.out, run.rows)
    seconds = len(run.rows) * pf.cycle.period
    summary = {"experiment": name, "outcome": run.outcome, "trip": run.trip, "samples": len(run.rows),
               "duration_s": seconds, "realtime_factor": seconds / run.wall_s if run.wall_s > 0 else None,
               "max_slider_m": run.slider_max_m, "rig_state": state, "out": args.out}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"simulated {name} ({' '.join(state[1:])}): {run.outcome} after {seconds:.2f} s "
              f"({summary['realtime_factor']:.0f}x real time), {len(run.rows)} samples, max |slider| "
              f"{run.slider_max_m * 1e3:.1f} mm" + (f"; wrote {args.out}" if args.out else ""))
    return 0 if run.outcome == "done" else 1


def _writable(path: str, flag: str) -> None:
    import os

    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise UserError(f"pendctl: {flag} {path}: no such folder {folder}")
    if os.path.isdir(path):
        raise UserError(f"pendctl: {flag} {path}: is a directory, expected a file name")


def cmd_plot(args: argparse.Namespace) -> int:
    from pendctl.plotting import plot_run
    from pendctl.telemetry import read_csv, read_trips

    try:
        data = read_csv(args.csv)
        trips = read_trips(args.csv)
    except FileNotFoundError:
        raise UserError(f"pendctl: plot: {args.csv}: no such file") from None
    except (ValueError, OSError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        why = " ".join(why.split())[:200]
        raise UserError(f"pendctl: plot: {args.csv}: {why}, expected a pendctl CSV") from None
    _writable(args.output, "-o")
    plot_run(data, args.output, title=args.title or args.csv, trips=trips)
    print(f"wrote {args.output}")
    return 0
