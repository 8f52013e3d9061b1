"""The shipped controller on both drives across issue 18's envelope: the worst case of each row.

    python benchmarks/robust_default.py [--config F] [--set KEY=VALUE]... [--workers N] [--rows R,...]

The controller is the config's, designed on ``plant:`` and never changed; only the truth,
``rig:``, moves. Every row is a set of rig cases on one drive; every case runs four flicks
(+-0.5 and +-1.0 rad/s at 2 s) on two noise seeds through pendctl.simulate (the one control
path, simulated time). A case fails when it trips or falls; it is late when |angle| is not
below CALM_DEG from ``calm_by`` seconds after the flick to the end of the run. Prints one
line per row with its worst case (the seed and flick that gave it). ``--set`` goes under every
case (e.g. a candidate ``controller.output_limit``). tests/test_robust_default.py asserts the
rows' worst corners.
"""

from __future__ import annotations

import argparse
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pendctl.config import load_config  # noqa: E402
from pendctl.simulate import simulate  # noqa: E402

CONFIG = ROOT / "config" / "pendulum.yaml"
CALM_DEG = 0.25
FLICK_T = 2.0
FLICKS = (0.5, -0.5, 1.0, -1.0)
SEEDS = (1, 2)
DURATION = 8.0
DRIVES = ("first_order", "pneumatic")


@dataclass(frozen=True)
class Row:
    name: str
    drive: str
    cases: tuple[tuple[str, ...], ...]  # rig overrides of each case
    calm_by: float | None  # seconds after the flick; None: only no trip, no fall


def rows(drives: tuple[str, ...] = DRIVES) -> list[Row]:
    """Issue 18's goal, row by row, on each drive."""
    out: list[Row] = []
    for d in drives:
        base = (f"rig.drive={d}",)
        pn = d == "pneumatic"
        out.append(Row("nominal", d, (base,), 1.5))
        out.append(Row("delay 10 ms", d, ((*base, "rig.delay_s=0.01"),), 3.0))
        out.append(Row("delay 0-15 ms", d, tuple((*base, f"rig.delay_s={ms / 1000.0!r}")
                                                 for ms in (0, 3, 5, 8, 10, 12, 15)), None))
        if pn:
            out.append(Row("supply 4-7 bar", d, tuple((*base, f"rig.supply_pressure={b * 100000.0!r}")
                                                      for b in (4, 5, 7)), None))
        spool = "rig.spool_cutoff_hz=47.5"
        out.append(Row("spool at half cut-off", d, ((*base, spool),
                                                    (*base, spool, "rig.delay_s=0.01")), None))
        for key in ("m2", "L") + (() if pn else ("K",)):
            out.append(Row(f"{key} +-30 %", d, tuple((*base, f"rig.{key}=x{f}") for f in (0.7, 1.3)),
                           None))
        out.append(Row("Coulomb 0-5 N", d, tuple(
            (*base, f"rig.friction.coulomb={fc!r}", f"rig.friction.static={max(fc * 1.5, fc)!r}")
            for fc in (0.0, 1.0, 3.0, 5.0)), None))
    return out


# The worst case of each row (drive, row, rig overrides, noise seed, flick [rad/s]) as
# `python benchmarks/robust_default.py` found it for the shipped controller (README, docs/robust-default.md):
# tests/test_robust_default.py runs these corners. Rerun the benchmark and update them when the
# controller, the estimator or the rig's model changes.
WORST = (
    ("first_order", "nominal", (), 1, -1.0),
    ("first_order", "delay 10 ms", ("rig.delay_s=0.01",), 2, -0.5),
    ("first_order", "delay 0-15 ms", ("rig.delay_s=0.012",), 1, -0.5),
    ("first_order", "delay 0-15 ms", ("rig.delay_s=0.015",), 1, 1.0),
    ("first_order", "spool at half cut-off", ("rig.spool_cutoff_hz=47.5", "rig.delay_s=0.01"), 2, -1.0),
    ("first_order", "m2 +-30 %", ("rig.m2=x1.3",), 1, 0.5),
    ("first_order", "L +-30 %", ("rig.L=x0.7",), 1, 1.0),
    ("first_order", "K +-30 %", ("rig.K=x0.7",), 1, 0.5),
    ("first_order", "K +-30 %", ("rig.K=x0.7",), 1, -1.0),
    ("first_order", "Coulomb 0-5 N", ("rig.friction.coulomb=5.0", "rig.friction.static=7.5"), 2, 0.5),
    ("pneumatic", "nominal", (), 1, -1.0),
    ("pneumatic", "delay 10 ms", ("rig.delay_s=0.01",), 1, 0.5),
    ("pneumatic", "delay 0-15 ms", ("rig.delay_s=0.008",), 1, 0.5),
    ("pneumatic", "delay 0-15 ms", ("rig.delay_s=0.003",), 1, 1.0),
    ("pneumatic", "delay 0-15 ms", ("rig.delay_s=0.015",), 1, 1.0),
    ("pneumatic", "supply 4-7 bar", ("rig.supply_pressure=400000.0",), 1, 1.0),
    ("pneumatic", "spool at half cut-off", ("rig.spool_cutoff_hz=47.5", "rig.delay_s=0.01"), 1, 1.0),
    ("pneumatic", "m2 +-30 %", ("rig.m2=x0.7",), 2, -1.0),
    ("pneumatic", "L +-30 %", ("rig.L=x1.3",), 2, 1.0),
    ("pneumatic", "Coulomb 0-5 N", ("rig.friction.coulomb=5.0", "rig.friction.static=7.5"), 1, -1.0),
)


def _resolve(cfg_path: Path, sets: list[str]) -> list[str]:
    """``rig.KEY=xF`` -> rig.KEY = F times plant's KEY."""
    plant = load_config(cfg_path).config.plant
    out = []
    for s in sets:
        key, _, val = s.partition("=")
        if val.startswith("x"):
            val = repr(getattr(plant, key.split(".")[-1]) * float(val[1:]))
        out.append(f"{key}={val}")
    return out


def run_one(args: tuple[str, list[str], float, int]) -> dict:
    cfg_path, sets, dw, seed = args
    cfg = load_config(cfg_path, [*_resolve(Path(cfg_path), sets), f"rig.seed={seed}"]).config
    r = simulate(cfg, DURATION, [(FLICK_T, dw)])
    s = r.summary()
    t = r.column("t_s")
    a = np.abs(np.degrees(r.column("angle_rad")))
    bad = np.nonzero((t >= FLICK_T) & (a >= CALM_DEG))[0]
    calm = 0.0 if bad.size == 0 else (None if bad[-1] == len(t) - 1 else float(t[bad[-1] + 1] - FLICK_T))
    tail = t >= t[-1] - 2.0
    return {"trip": None if s["trip"] is None else s["trip"]["reason"], "fell": s["fell"],
            "calm_s": calm, "max_angle_deg": s["max_angle_deg"],
            "max_slider_mm": s["max_slider_m"] * 1e3, "residual_deg": float(a[tail].max()),
            "valve_std_v": s["valve_std_v"]}


def evaluate(cfg_path: Path, common: list[str], chosen: list[Row], workers: int) -> list[dict]:
    jobs, index = [], []
    for i, row in enumerate(chosen):
        for case in row.cases:
            for seed in SEEDS:
                for dw in FLICKS:
                    jobs.append((str(cfg_path), [*common, *case], dw, seed))
                    index.append((i, case, seed, dw))
    with ProcessPoolExecutor(workers) as pool:
        results = list(pool.map(run_one, jobs, chunksize=2))
    report = []
    for i, row in enumerate(chosen):
        mine = [(idx, res) for idx, res in zip(index, results, strict=True) if idx[0] == i]

        def badness(item, row=row):
            res = item[1]
            if res["fell"]:
                return (2, res["max_angle_deg"])
            calm = math.inf if res["calm_s"] is None else res["calm_s"]
            return (1 if row.calm_by is not None and calm > row.calm_by else 0, calm)
        (_, case, seed, dw), worst = max(mine, key=badness)
        ok = not worst["fell"] and (row.calm_by is None or (worst["calm_s"] is not None
                                                             and worst["calm_s"] <= row.calm_by))
        report.append({"row": row.name, "drive": row.drive, "ok": ok, "calm_by": row.calm_by,
                       "case": [c for c in case if not c.startswith("rig.drive")], "seed": seed,
                       "flick": dw, "n": len(mine), "falls": sum(r["fell"] for _, r in mine), **worst})
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=CONFIG)
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--drives", default=",".join(DRIVES))
    args = ap.parse_args()
    chosen = rows(tuple(args.drives.split(",")))
    rep = evaluate(args.config, args.sets, chosen, args.workers)
    print(f"shipped controller ({args.config.name}{', ' + ', '.join(args.sets) if args.sets else ''}); "
          f"flicks {FLICKS} rad/s at {FLICK_T:g} s, seeds {SEEDS}, {DURATION:g} s; calm: |angle| < "
          f"{CALM_DEG} deg to the end")
    print("| drive | row | goal | worst case | seed, flick | outcome | calm [s] | max angle [deg] "
          "| max slider [mm] | residual [deg] | falls |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rep:
        goal = "no fall" + (f", calm <= {r['calm_by']:g} s" if r["calm_by"] else "")
        out = "FELL" + (f" ({r['trip']})" if r["trip"] else "") if r["fell"] else "held"
        calm = "never" if r["calm_s"] is None else f"{r['calm_s']:.2f}"
        print(f"| {r['drive']} | {r['row']} | {goal} | {' '.join(r['case']) or 'nominal'} | "
              f"{r['seed']}, {r['flick']:+g} | {out}{'' if r['ok'] else ' MISSED'} | {calm} | "
              f"{r['max_angle_deg']:.2f} | {r['max_slider_mm']:.1f} | {r['residual_deg']:.3f} | "
              f"{r['falls']}/{r['n']} |")


if __name__ == "__main__":
    main()
