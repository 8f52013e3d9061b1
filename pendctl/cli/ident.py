"""Bring-up commands: excite (an experiment on the daemon, recorded) and identify (the fits).

``excite`` exits 0 when the experiment ran to its end (the daemon IDLE at the null), 1 when a
trip (the daemon FAULT at the null) or a stop ended it early (what was recorded is written all
the same), 2 for a user error (no confirmation, a refused request, a bad flag).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from pendctl.config import EXPERIMENTS, load_config
from pendctl.errors import UserError


class ExperimentEnded(UserError):
    """A trip or a stop ended the experiment early: exit 1 (the rig's event, not a user error)."""

    exit_status = 1


def register(sub: argparse._SubParsersAction) -> None:
    from pendctl.cli.main import config_args

    p = sub.add_parser("excite", help="run a bring-up experiment on the daemon (bring-up mode, from IDLE) "
                       "and record it")
    config_args(p)
    p.add_argument("--socket", metavar="PATH", help="control socket (default: daemon.socket of --config)")
    p.add_argument("--experiment", required=True, choices=EXPERIMENTS, help="which experiment")
    p.add_argument("--out", required=True, metavar="CSV", help="the recording (record's CSV, with the "
                   "experiment's columns)")
    p.add_argument("--yes", action="store_true", help="the rig is in the experiment's state: no prompt "
                   "(for scripts)")
    p.set_defaults(func=cmd_excite)

    p = sub.add_parser("identify", help="fit tau, K, b, friction and the pendulum length from experiment "
                       "recordings, beside the config's values")
    p.add_argument("csv", nargs="+", metavar="CSV", help="recordings from excite or simulate --experiment")
    config_args(p)
    p.add_argument("--plot", metavar="PNG", help="measured against fitted responses (needs matplotlib)")
    p.add_argument("--write", metavar="YAML", help="write the fitted values as a config fragment "
                   "(include: it; never the --config file)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--keep-weights", action="store_true", help="no redesign: the config's LQR and Kalman "
                   "weights with the fitted plant (by default they are retuned to keep the config's closed "
                   "loop: margins, crossover, calm time; pendctl/design/spec.py)")
    p.set_defaults(func=cmd_identify)


# ---------------------------------------------------------------------- excite
def confirm(name: str, state: str, yes: bool) -> bool:
    """The operator confirms the rig state (or --yes); no terminal and no --yes: a user error."""
    if yes:
        return True
    if not sys.stdin.isatty():
        raise UserError(f"pendctl excite: --experiment {name} needs the rig in this state, confirmed on a "
                        f"terminal (or --yes for scripts): {state}")
    print(f"{name}: {state}.")
    try:
        answer = input("Is the rig in this state? Type yes to start: ")
    except EOFError:
        answer = ""
    return answer.strip().lower() == "yes"


def cmd_excite(args: argparse.Namespace) -> int:
    import numpy as np

    from pendctl.cli.offline import _writable
    from pendctl.daemon.client import Client
    from pendctl.ident.experiments import rig_state
    from pendctl.telemetry import COLUMNS, write_csv

    lc = load_config(args.config, args.overrides)
    path = args.socket or str(lc.resolve(lc.config.daemon.socket))
    _writable(args.out, "--out")
    if not confirm(args.experiment, rig_state(lc.config, args.experiment), args.yes):
        print("pendctl excite: not confirmed; nothing started", file=sys.stderr)
        return 1
    chunks: list[Any] = []
    end: dict[str, Any] = {}
    head: dict[str, Any] = {}
    interrupted = False
    lost = ""
    try:
        with Client(path) as c:
            for part in c.stream("excite", timeout=10.0, experiment=args.experiment):
                if "columns" in part:
                    head = part
                    if list(part["columns"]) != list(COLUMNS):
                        raise UserError(f"pendctl excite: the daemon sends columns {part['columns']}, "
                                        "expected this version's; update pendctl on both sides")
                    print(f"pendctl excite: {args.experiment} started ({part['excitation_s']:g} s of "
                          "excitation after settling); Ctrl-C stops it at the null", flush=True)
                if "rows" in part:
                    chunks.append(np.asarray(part["rows"], dtype=float).reshape(-1, len(COLUMNS)))
                if part.get("end"):
                    end = part
    except KeyboardInterrupt:
        interrupted = True  # the connection closes: the daemon ends the experiment at the null
    except UserError as exc:
        if not head:
            raise  # refused, or no daemon: nothing started
        lost = exc.lines[0].removeprefix("pendctl: ")  # the daemon went away mid-experiment
    rows = np.concatenate(chunks) if chunks else np.empty((0, len(COLUMNS)))
    write_csv(args.out, rows)
    seconds = len(rows) / head["rate_hz"] if head else 0.0
    outcome = end.get("outcome", "interrupted" if interrupted else f"lost: {lost or 'the daemon went away'}")
    if outcome == "done":
        print(f"pendctl excite: {args.experiment} done: {len(rows)} samples ({seconds:.1f} s) in "
              f"{args.out}; the daemon is IDLE at the null")
        return 0
    if interrupted:
        print(f"pendctl excite: {args.experiment} interrupted after {seconds:.1f} s: the daemon ends it at "
              f"the null; {len(rows)} samples in {args.out}", file=sys.stderr)
        return 130
    trip = end.get("trip")
    if trip:
        vals = ", ".join(f"{k}={_short(v)}" for k, v in trip["values"].items() if k != "state_before")
        raise ExperimentEnded(f"pendctl excite: {args.experiment} ended by a trip: {trip['reason']} ({vals}) "
                              f"after {seconds:.1f} s; valve at null, FAULT latched (pendctl reset); "
                              f"{len(rows)} samples in {args.out}")
    raise ExperimentEnded(f"pendctl excite: {args.experiment} {outcome} after {seconds:.1f} s; "
                          f"{len(rows)} samples in {args.out}")


def _short(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)[:40]


# ---------------------------------------------------------------------- identify
def design_summary(lc: Any) -> dict[str, Any]:
    """What `pendctl design` prints for this config: poles, gain, margins of the loop as run
    (from its frequency response; `pendctl design` also checks them by eigenvalues, seconds more)."""
    from pendctl.design.margins import frequency_margins, loop_as_run
    from pendctl.preflight import checked_design

    r = checked_design(lc)
    loop = frequency_margins(loop_as_run(lc.config, r))
    return {"poles_open": r.poles_open, "poles_closed": r.poles_closed_continuous,
            "z_max": float(abs(r.poles_closed).max()), "stable": r.stable, "K": r.K.ravel().tolist(),
            "phase_deg": loop.phase_deg if loop.stable else None,
            "crossover_hz": loop.crossover_rad_s / (2 * math.pi) if loop.stable and loop.crossover_rad_s
            else None,
            "gain_lower": loop.gain_lower if loop.stable else None,
            "gain_upper": loop.gain_upper if loop.stable else None,
            "delay_ms": loop.delay_s * 1e3 if loop.stable and loop.delay_s is not None else None,
            "modulus": loop.modulus if loop.stable else None}


def _design_json(d: dict[str, Any]) -> dict[str, Any]:
    def cplx(v):
        return [[float(z.real), float(z.imag)] for z in v]

    return {**d, "poles_open": cplx(d["poles_open"]), "poles_closed": cplx(d["poles_closed"])}


def cmd_identify(args: argparse.Namespace) -> int:
    from pendctl.cli.offline import _writable
    from pendctl.ident.fragment import fragment_text, write_fragment
    from pendctl.ident.identify import identify

    lc = load_config(args.config, args.overrides)
    if args.plot:
        _writable(args.plot, "--plot")
    if args.write:
        _writable(args.write, "--write")
    result = identify(args.csv, lc.config)
    try:
        new_lc = load_config(lc.path, [*lc.overrides, *result.sets()])
    except UserError as exc:
        raise UserError(f"pendctl identify: the fitted values do not make a valid config with "
                        f"{lc.path}: {exc.lines[0]}") from None
    rd = None if args.keep_weights else _redesign(lc, new_lc)
    if rd is not None:
        new_lc = load_config(lc.path, [*lc.overrides, *result.sets(), *rd.sets()])
    now, new = design_summary(lc), design_summary(new_lc)
    if args.write:
        write_fragment(args.write, fragment_text(result, lc.path, [Path(p).name for p in args.csv],
                                                 () if rd is None else _redesign_keys(rd)), lc.path)
    if args.plot:
        from pendctl.ident.plot import plot_fits

        plot_fits(result.fits, args.plot, f"pendctl identify: {', '.join(Path(p).name for p in args.csv)}")
    if args.json:
        print(json.dumps({**result.to_json(), "design": {"current": _design_json(now),
                                                           "identified": _design_json(new)},
                          "redesign": None if rd is None else {
                              "sets": rd.sets(), "pressure_noise": rd.pressure_noise,
                              "reference": rd.reference.to_json(), **rd.tuned.to_json()},
                          "written": args.write}))
        return 0
    for line in report_lines(result, lc, now, new):
        print(line)
    for line in _redesign_lines(lc, rd):
        print(line)
    if args.write:
        rel = os.path.relpath(os.path.abspath(args.write), lc.path.parent)
        print(f"wrote {args.write}: use it with `include: {rel}` in {lc.path.name}, or "
              f"--set include={args.write}")
    if args.plot:
        print(f"wrote {args.plot}")
    return 0


def _redesign(lc: Any, new_lc: Any) -> Any:
    """The identified plant's design keeping the config's closed loop (pendctl/design/spec.py),
    for a config whose gain is designed from state_max/input_max (else None: nothing to retune)."""
    ctl = lc.config.controller
    if ctl.kind != "lqr" or ctl.gain is not None or ctl.lqr.Q is not None or ctl.lqr.R is not None:
        return None
    from pendctl.design.spec import redesign

    rd = redesign(lc.config, new_lc.config)
    try:
        load_config(lc.path, [*lc.overrides, *rd.sets()])
    except UserError as exc:
        raise UserError(f"pendctl identify: the redesign's weights do not make a valid config with "
                        f"{lc.path}: {exc.lines[0]} (--keep-weights skips the redesign)") from None
    return rd


def _redesign_keys(rd: Any) -> tuple[tuple[str, str, str], ...]:
    t = rd.tuned
    why = "every target met" if t.met else "NOT met: " + ", ".join(c.key for c in t.unmet)
    out = []
    if rd.pressure_noise is not None:
        out.append(("estimator.kalman.pressure_noise", f"{rd.pressure_noise:.6g}",
                    "[Pa] scaled with plant.tau: it enters dp through the lag (redesign)"))
    out.append(("controller.lqr.state_max", "[" + ", ".join(f"{s:.6g}" for s in t.state_max) + "]",
                f"[m, m/s, rad, rad/s, Pa] redesign: tuned to the config's closed loop, {why}"))
    out.append(("controller.lqr.input_max", f"{t.input_max:.6g}", "[V] from the null (redesign)"))
    return tuple(out)


def _redesign_lines(lc: Any, rd: Any) -> list[str]:
    if rd is None:
        return []
    from pendctl.design.spec import FLICK_AT_S

    t, ref = rd.tuned, rd.reference
    k = lc.config.estimator.kalman
    out = [f"redesign (pendctl/design/spec.py): the identified plant keeps {lc.path.name}'s closed loop, not "
           "its weights (--keep-weights: the weights as they are):"]
    if rd.pressure_noise is not None:
        out.append(f"  estimator.kalman.pressure_noise {k.pressure_noise:g} -> {rd.pressure_noise:g} Pa "
                   "(x the identified tau over the config's: it enters through the lag)")
    lqr = lc.config.controller.lqr
    out.append("  controller.lqr.state_max [" + ", ".join(f"{s:g}" for s in lqr.state_max)
               + "] -> [" + ", ".join(f"{s:.4g}" for s in t.state_max) + f"], input_max "
               f"{lqr.input_max:g} -> {t.input_max:.4g} V ({t.evaluations} designs tried)")
    if ref.stable:
        calm = "never" if ref.calm_s is None else f"{ref.calm_s:.3g} s"
        out.append(f"  the config's own design on its own model: phase {_num(ref.phase_deg, 'deg')}, delay "
                   f"{_num(None if ref.delay_s is None else ref.delay_s * 1e3, 'ms')}, Ms {_num(ref.ms)}, "
                   f"crossover {_num(ref.crossover_hz, 'Hz')}, calm {calm} after a 0.5 rad/s flick at "
                   f"{FLICK_AT_S:g} s, valve std {_num(ref.valve_std_v, 'V')}")
    for c in t.checks:
        out.append(f"  {'met    ' if c.met else 'NOT MET'} {c.line()}")
    for c in t.unmet:
        out.append(f"  {t.unmet_line(c)}: compare the designs on the rig before you keep one")
    return out


def _num(v: float | None, unit: str = "") -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.4g}{' ' + unit if unit else ''}"


def report_lines(result: Any, lc: Any, now: dict[str, Any], new: dict[str, Any]) -> list[str]:
    from pendctl.cli.offline import _fmt_poles
    from pendctl.ident.identify import config_value

    cfg = lc.config
    out = [f"identified from {', '.join(sorted({f.source for f in result.fits}))} against {lc.path}",
           f"  {'key':26} {'identified':>12} {'95 % interval':>23} {'config':>11} {'change':>8} "
           f"{'VAF held out':>12}  from"]
    for key, e in result.chosen.items():
        cur = config_value(cfg, key)
        change = f"{100 * (e.value / cur - 1):+.1f} %" if cur else "-"
        vaf = "-" if e.vaf is None else f"{100 * e.vaf:.1f} %"
        out.append(f"  {key:26} {_num(e.value):>12} {_num(e.low) + ' .. ' + _num(e.high):>23} "
                   f"{_num(cur):>11} {change:>8} {vaf:>12}  {e.experiment}: {e.source} [{e.unit}]")
    if result.others:
        out.append("measured, not written:")
        for e in result.others:
            note = f" ({e.note})" if e.note else ""
            out.append(f"  {e.label:40} {_num(e.value, e.unit):>14} ({_num(e.low)} .. {_num(e.high)})  "
                       f"{e.experiment}: {e.source}{note}")
    out.append("intervals: 95 %, from each fit's Jacobian with the residuals' autocorrelation counted "
               "(the breakaway force: t over the restarts); VAF on held-out data:")
    for f in result.fits:
        out.append(f"  {f.source} ({f.experiment}): {f.held_out}")
    for n in result.notes:
        out.append(f"note: {n}")
    out.append("design with the identified values (pendctl design), now -> identified:")
    out.append(f"  open-loop poles [rad/s]: {_fmt_poles(now['poles_open'])}")
    out.append(f"                        -> {_fmt_poles(new['poles_open'])}")
    out.append("  gain K: " + ", ".join(f"{a:.4g}" for a in now["K"]))
    out.append("       -> " + ", ".join(f"{a:.4g}" for a in new["K"]))
    out.append(f"  closed loop |z|max {now['z_max']:.4f} -> {new['z_max']:.4f} "
               f"({'stable' if new['stable'] else 'UNSTABLE'}); continuous poles "
               f"{_fmt_poles(new['poles_closed'])}")

    def margin(d: dict[str, Any]) -> str:
        if d["phase_deg"] is None:
            return "unstable: no margins"
        up = "none" if d["gain_upper"] is None else f"{d['gain_upper']:.3g}"
        return (f"phase {d['phase_deg']:.1f} deg at {_num(d['crossover_hz'], 'Hz')}, gain "
                f"{_num(d['gain_lower'])} .. {up}, delay {_num(d['delay_ms'], 'ms')}, "
                f"min|1+L| {_num(d['modulus'])}")

    out.append(f"  margins (loop as run): {margin(now)}")
    out.append(f"                      -> {margin(new)}")
    return out
