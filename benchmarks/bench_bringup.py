"""README's bring-up example, redesigned: the figures of "Bring-up on a real rig". Prints; not a test.

    python benchmarks/bench_bringup.py [--keep DIR]

The rig is the pneumatic drive at 4 bar with the slider pot 0.1 V off zero (its zero known to
the controller, as `pendctl calibrate` finds it). The four experiments run on it in simulated
time (pendctl simulate --experiment's path), `pendctl identify` fits them, and four designs
balance on the same rig for 12 s with the Fig. 4 flick (`--flick 2:0.5`):

- ``paper``: config/pendulum.yaml as shipped (the paper's plant);
- ``truth-matched``: plant.tau and plant.K set to the rig's own small-signal fit (the rest of the
  rig is the config's plant), the config's weights;
- ``identified, old``: the identified plant with the config's weights (`identify --keep-weights`);
- ``identified, new``: what `identify --write` writes: the identified plant and the redesign
  (pendctl/design/spec.py: the Kalman pressure_noise scaled with tau, the LQR weights tuned to
  the config's own closed loop).

The rule (issue 18): the new one within 10 % of the better of paper and truth-matched, in calm
time and in valve std. tests/test_spec.py checks it.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pendctl.config import load_config  # noqa: E402
from pendctl.design.spec import redesign  # noqa: E402
from pendctl.ident.experiments import make_experiment, simulated_rig_state  # noqa: E402
from pendctl.ident.identify import identify  # noqa: E402
from pendctl.model import PlantParams, PneumaticParams  # noqa: E402
from pendctl.model.pneumatic_response import small_signal_fit  # noqa: E402
from pendctl.simulate import simulate, simulate_experiment  # noqa: E402
from pendctl.telemetry import write_csv  # noqa: E402

CONFIG = ROOT / "config" / "pendulum.yaml"
# README's example rig; sensors.slider.offset: the zero `pendctl calibrate` writes to zeros.yaml
RIG = ["rig.drive=pneumatic", "rig.supply_pressure=4.0e5", "rig.sensors.slider.offset=0.1",
       "sensors.slider.offset=0.1"]
EXPERIMENTS = ("steps", "drive", "friction", "swing")
FLICK = [(2.0, 0.5)]
RULE = 0.10


def record(folder: Path, rig: list[str]) -> list[str]:
    paths = []
    for name in EXPERIMENTS:
        base = load_config(CONFIG, rig).config
        cfg = load_config(CONFIG, [*simulated_rig_state(base, name), *rig]).config
        run = simulate_experiment(cfg, make_experiment(cfg, name))
        if run.outcome != "done":
            raise SystemExit(f"{name}: {run.outcome}")
        path = folder / f"{name}.csv"
        write_csv(path, run.rows)
        paths.append(str(path))
    return paths


def truth_sets(rig: list[str]) -> list[str]:
    cfg = load_config(CONFIG, rig).config
    pn = PneumaticParams(supply_pressure=cfg.rig.supply_pressure, **cfg.rig.pneumatic.given())
    fit = small_signal_fit(PlantParams.from_rig(cfg), pn)
    return [f"plant.tau={fit.tau!r}", f"plant.K={fit.K!r}"]


def designs(paths: list[str], rig: list[str]) -> dict[str, list[str]]:
    """name -> the --set list of each design (on top of the rig's)."""
    before = load_config(CONFIG, rig).config
    ident = identify(paths, before).sets()
    rd = redesign(before, load_config(CONFIG, [*rig, *ident]).config)
    return {"paper": [], "truth-matched": truth_sets(rig), "identified, old": ident,
            "identified, new": [*ident, *rd.sets()]}


def balance(rig: list[str], sets: list[str]) -> dict:
    return simulate(load_config(CONFIG, [*rig, *sets]).config, 12.0, FLICK).summary()


def rule(results: dict[str, dict]) -> list[str]:
    """Where the new redesign misses the 10 % rule ('' entries: none)."""
    misses = []
    new = results["identified, new"]
    for key in ("settle_s", "valve_std_v"):
        ref = [results[n][key] for n in ("paper", "truth-matched") if results[n][key] is not None]
        if new[key] is None or (ref and new[key] > (1.0 + RULE) * min(ref)):
            misses.append(f"{key}: {new[key]} against the better {min(ref) if ref else None}")
    return misses


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", metavar="DIR", help="write the recordings here (default: a temporary folder)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-bringup-") as tmp:
        folder = Path(args.keep) if args.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        paths = record(folder, RIG)
        sets = designs(paths, RIG)
    results = {name: balance(RIG, s) for name, s in sets.items()}
    print(f"README bring-up example ({' '.join(RIG[:3])}), 12 s, flick 2:0.5:")
    print(f"  {'design':18} {'calm after':>10} {'valve std':>10}  gain K")
    for name, s in results.items():
        calm = "never" if s["settle_s"] is None else f"{s['settle_s']:.2f} s"
        std = "-" if s["valve_std_v"] is None else f"{s['valve_std_v']:.3f} V"
        print(f"  {name:18} {calm:>10} {std:>10}  {', '.join(f'{k:.4g}' for k in s['gain'])}"
              + ("  FELL" if s["fell"] else ""))
    print("  identified, new: " + " ".join(f"--set {x}" for x in sets["identified, new"][6:]))
    misses = rule(results)
    print(f"  10 % rule (new within 10 % of the better of paper and truth-matched): "
          f"{'met' if not misses else 'MISSED: ' + '; '.join(misses)}  ({time.perf_counter() - t0:.0f} s)")
    return 0 if not misses else 1


if __name__ == "__main__":
    sys.exit(main())
