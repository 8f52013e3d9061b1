"""Bring-up identification on simulated rigs whose truth the test knows, in simulated time.

The experiments run through the one control path (pendctl.simulate.simulate_experiment: the
daemon's CycleRunner and ControlCycle on the lock-step rig) with sensor noise and 12-bit
quantisation on (the rig's defaults), and `pendctl identify` fits their recordings. The daemon
path (pendctl start, pendctl excite, HIL) is tests/test_ident_daemon.py's.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.backend import SimBackend
from pendctl.cli.main import main
from pendctl.config import load_config
from pendctl.control.cycle import ControlCycle
from pendctl.control.safety import FAULT, IDLE, RUNNING
from pendctl.ident.experiments import make_experiment, simulated_rig_state
from pendctl.ident.fragment import MARK
from pendctl.ident.identify import identify
from pendctl.model import PlantParams, PneumaticParams
from pendctl.model.pneumatic_response import small_signal_fit
from pendctl.runner import CycleRunner
from pendctl.simulate import simulate, simulate_experiment
from pendctl.telemetry import COLUMNS, EXPERIMENT_CODES, Telemetry, read_csv, write_csv

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "pendulum.yaml"
NULL_V = load_config(CONFIG).config.valve.quantised_null()[1]


def experiment_config(name: str, *sets: str):
    base = load_config(CONFIG, list(sets)).config
    return load_config(CONFIG, [*simulated_rig_state(base, name), *sets]).config


def run_experiment(name: str, *sets: str):
    cfg = experiment_config(name, *sets)
    return cfg, simulate_experiment(cfg, make_experiment(cfg, name))


def record(tmp: Path, name: str, *sets: str, tag: str = "") -> Path:
    """The experiment on the rig ``sets`` describes, written as `pendctl excite` writes it; it
    must run to its end without a trip, the slider well inside the stroke limit."""
    cfg, run = run_experiment(name, *sets)
    assert run.outcome == "done" and run.trip is None, run.trip
    assert run.slider_max_m < 0.9 * cfg.limits.stroke, run.slider_max_m
    path = tmp / f"{tag}{name}.csv"
    write_csv(path, run.rows)
    return path


def cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def one_line_2(capsys, *argv: str) -> str:
    code, _, err = cli(capsys, *argv)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, (code, err)
    return lines[0]


# ---------------------------------------------------------------------- the cycle runs them
def test_the_noise_and_quantisation_the_accuracy_tests_run_with_are_on():
    cfg = load_config(CONFIG).config
    assert cfg.sensors.adc_bits == 12
    assert min(getattr(cfg.rig.sensors, ch).noise for ch in ("slider", "angle", "pressure_a",
                                                            "pressure_b")) >= 1e-3


def test_an_experiment_runs_from_idle_to_idle_at_the_null_in_the_cycle():
    cfg, run = run_experiment("steps", "ident.steps.duration_s=3")
    state, code = run.column("state"), run.column("experiment")
    assert state[0] == 1 and code[0] == EXPERIMENT_CODES["steps"]  # its first row: RUNNING it
    assert run.outcome == "done" and state[-1] == 0 and code[-1] == 0  # its last: IDLE
    assert run.column("valve_v")[-1] == NULL_V
    assert np.count_nonzero(code) >= 3.0 * cfg.controller.rate_hz  # every row of it, none dropped
    assert np.all(np.diff(run.column("t_s")) > 0)
    assert set(np.unique(run.column("excite_v"))) <= {-0.2, 0.0, 0.2}


def test_a_bring_up_cycle_never_arms_the_feedback_and_a_balancing_one_refuses_experiments():
    cfg = load_config(CONFIG, ["ident.bring_up=true", "limits.arm_hold_s=0.1"]).config
    r = simulate(cfg, 2.0)  # upright at rest, inside the capture window throughout
    assert r.extra["armed_at_s"] is None and (r.column("state") == 0).all()
    balancing = load_config(CONFIG).config
    cycle = ControlCycle(balancing)
    runner = CycleRunner(SimBackend(balancing, mode="lockstep"), cycle)
    runner.tick(0.0)
    assert "ident.bring_up" in cycle.start_experiment(make_experiment(balancing, "drive"))
    assert cycle.state == IDLE and cycle.experiment is None


def _runner(cfg) -> tuple[ControlCycle, CycleRunner, SimBackend]:
    cycle = ControlCycle(cfg)
    backend = SimBackend(cfg, mode="lockstep")
    runner = CycleRunner(backend, cycle, Telemetry(16))
    backend.open()
    runner.tick(0.0)
    return cycle, runner, backend


def test_start_is_refused_while_one_runs_and_from_fault():
    cfg = experiment_config("drive")
    cycle, _, _ = _runner(cfg)
    assert cycle.start_experiment(make_experiment(cfg, "drive")) == ""
    assert "drive experiment is running" in cycle.start_experiment(make_experiment(cfg, "steps"))
    cycle.trip("test", {})
    assert cycle.experiment is None and cycle.state == FAULT
    assert "expected IDLE (pendctl reset first)" in cycle.start_experiment(make_experiment(cfg, "steps"))


@pytest.mark.parametrize("name,channel,trips", [
    ("drive", 1, False),  # the pendulum removed: the angle channel is not watched
    ("drive", 2, True),  # a pressure transducer is
    ("drive", 0, True),  # and the slider
    ("swing", 1, True),  # the swing watches the angle
])
def test_which_rails_end_an_experiment(name, channel, trips):
    cfg = experiment_config(name)
    cycle, runner, backend = _runner(cfg)
    exp = make_experiment(cfg, name)
    assert cycle.start_experiment(exp) == ""
    for k in range(1, 50):
        runner.tick(k * cycle.period)
    backend.rig.broken[channel] = cfg.sensors.adc_range  # a wire broken to the + rail
    for k in range(50, 100):
        runner.tick(k * cycle.period)
    if trips:
        assert cycle.state == FAULT and exp.outcome == "trip: sensor_rail"
        assert cycle.latch.values["experiment"] == name and backend.rig.valve_v == NULL_V
    else:
        assert cycle.state == RUNNING and exp.outcome == "" and cycle.latch.count == 0


def test_a_trip_ends_an_experiment_with_the_null():
    # no position loop and a long +1 V step: the slider runs to the stroke limit
    cfg, run = run_experiment("steps", "ident.steps.loop.kp=0", "ident.steps.loop.kd=0",
                              "ident.steps.amplitude_v=1.0", "ident.steps.period_s=60")
    assert run.outcome == "trip: stroke" and run.trip["reason"] == "stroke"
    assert run.column("state")[-1] == 2 and run.column("valve_v")[-1] == NULL_V
    assert abs(run.rig.valve_v - 5.0) < 10.0 / 4095  # the simulated valve, after the backend's close
    assert abs(run.column("slider_m")[-2]) <= cfg.limits.stroke < abs(run.column("slider_m")[-1])


@pytest.mark.parametrize("drive", ["first_order", "pneumatic"])
@pytest.mark.slow
def test_no_experiment_trips_a_stroke_limit_on_the_nominal_rig(drive):
    for name in ("drive", "friction", "steps", "swing"):
        cfg, run = run_experiment(name, f"rig.drive={drive}")
        assert run.outcome == "done", (name, run.trip)
        assert run.slider_max_m < 0.6 * cfg.limits.stroke, (name, run.slider_max_m)


# ---------------------------------------------------------------------- accuracy on known rigs
FIRST_ORDER = {
    "nominal": [],
    "slow-soft": ["rig.K=77000.0", "rig.tau=0.24", "rig.b=40.0", "rig.L=0.25", "rig.friction.coulomb=5.0",
                  "rig.friction.static=7.0"],
    "fast-stiff-noisy": ["rig.K=150000.0", "rig.tau=0.08", "rig.b=90.0", "rig.L=0.12", "rig.m1=2.0",
                         "rig.friction.coulomb=1.5", "rig.friction.static=2.5", "rig.seed=7",
                         "rig.sensors.slider.noise=0.002", "rig.sensors.pressure_a.noise=0.004",
                         "rig.sensors.pressure_b.noise=0.004", "rig.sensors.angle.noise=0.002"],
}
PNEUMATIC = {
    "6 bar": ["rig.drive=pneumatic"],
    "4 bar": ["rig.drive=pneumatic", "rig.supply_pressure=4.0e5", "rig.L=0.3", "rig.friction.coulomb=4.0",
              "rig.friction.static=6.0", "rig.seed=3"],
}


def truth(sets: list[str]) -> dict[str, float]:
    """The rig's own values; on the pneumatic rig, (1) is its own small-signal fit."""
    cfg = load_config(CONFIG, sets).config
    p = cfg.rig.truth_plant(cfg.plant)
    out = {"plant.tau": p.tau, "plant.K": p.K, "plant.b": p.b, "plant.friction.coulomb": p.friction.coulomb,
           "plant.L": p.L}
    if cfg.rig.drive == "pneumatic":
        pn = PneumaticParams(supply_pressure=cfg.rig.supply_pressure, **cfg.rig.pneumatic.given())
        fit = small_signal_fit(PlantParams.from_rig(cfg), pn)
        out["plant.tau"], out["plant.K"] = fit.tau, fit.K
    return out


TOLERANCE = {"plant.tau": 0.10, "plant.K": 0.10, "plant.b": 0.15, "plant.friction.coulomb": 0.20,
             "plant.L": 0.02}


@pytest.mark.slow
@pytest.mark.parametrize("rig", [*FIRST_ORDER, *PNEUMATIC])
def test_identify_recovers_the_rig_within_the_issues_tolerances(tmp_path, rig):
    sets = FIRST_ORDER[rig] if rig in FIRST_ORDER else PNEUMATIC[rig]
    paths = [str(record(tmp_path, n, *sets)) for n in ("steps", "drive", "friction", "swing")]
    result = identify(paths, load_config(CONFIG).config)  # identified against the design config
    want = truth(sets)
    errors = {k: result.chosen[k].value / v - 1.0 for k, v in want.items()}
    print(rig, {k: f"{100 * e:+.1f} %" for k, e in errors.items()},
          {k: f"{e.vaf:.4f}" for k, e in result.chosen.items() if e.vaf is not None})
    for key, err in errors.items():
        assert abs(err) <= TOLERANCE[key], (rig, key, result.chosen[key].value, want[key])
    assert result.chosen["plant.tau"].experiment == "steps"  # written from steps, drive beside it
    drive = {e.key: e for e in result.others if e.experiment == "drive"}
    # first-order rigs: one K for every command. The pneumatic drive's valve follows the
    # catalogue's flow curve, whose gain grows with the command (2.7 %/V at the null, 7-16 %/V
    # from 0.2 to 0.5 V), so the drive's +-0.3 V PRBS and the steps' square wave see different
    # K: measured -33 % at 6 bar (the old fine-metering edge, flat to 1.25 V, agreed to 15 %)
    bound = 0.15 if rig in FIRST_ORDER else 0.45
    print(rig, "drive K", drive["plant.K"].value, "steps truth", want["plant.K"])
    assert abs(drive["plant.K"].value / want["plant.K"] - 1.0) <= bound
    fs = result.chosen["plant.friction.static"]
    assert fs.value >= result.chosen["plant.friction.coulomb"].value
    for f in result.fits:
        # (1) fits the pneumatic drive's PRBS less well: +-0.3 V spans the catalogue curve's
        # first three segments (measured VAF 0.816 at 6 bar; over 0.9 on the old linear edge)
        floor = 0.75 if rig in PNEUMATIC and f.experiment == "drive" else 0.9
        assert f.vaf is not None and f.vaf > floor, (f.source, f.vaf)
    # the interval is real: it contains the value, and it is finite
    for e in result.chosen.values():
        assert e.low <= e.value <= e.high and math.isfinite(e.low) and math.isfinite(e.high)


@pytest.mark.slow
def test_a_mismatched_rig_identified_and_redesigned_balances_like_the_matched_design(tmp_path):
    """Truth K -30 %, tau x2. Light friction (1 N / 1.5 N): at the default 3 N the design matched
    to this slower drive limit-cycles at 1.3 deg and never settles, so no settle time to compare."""
    rig = ["rig.K=77000.0", "rig.tau=0.24", "rig.friction.coulomb=1.0", "rig.friction.static=1.5"]
    paths = [str(record(tmp_path, n, *rig)) for n in ("steps", "friction", "swing")]
    result = identify(paths, load_config(CONFIG).config)

    def balance(sets: list[str]) -> dict:
        s = simulate(load_config(CONFIG, [*rig, *sets]).config, 12.0, [(2.0, 0.5)]).summary()
        assert not s["fell"] and s["settle_s"] is not None, s
        return s

    nominal = balance([])  # the design on the paper's values, on the slower rig
    matched = balance(["plant.K=77000.0", "plant.tau=0.24"])
    redesigned = balance(result.sets())
    print({n: (round(s["settle_s"], 3), round(s["valve_std_v"], 3)) for n, s in
           (("nominal design", nominal), ("matched", matched), ("identified", redesigned))})
    for key in ("settle_s", "valve_std_v"):
        assert abs(redesigned[key] / matched[key] - 1.0) <= 0.20, (key, redesigned[key], matched[key])
    assert abs(nominal["valve_std_v"] / matched["valve_std_v"] - 1.0) > 0.20  # the mismatch showed


# ---------------------------------------------------------------------- the CLI
@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("rec")
    return {n: record(tmp, n) for n in ("drive", "steps", "friction", "swing")}


def test_simulate_experiment_writes_what_excite_records(tmp_path, capsys):
    out = tmp_path / "s.csv"
    code, text, _ = cli(capsys, "simulate", "--config", str(CONFIG), "--experiment", "steps", "--out",
                        str(out), "--set", "ident.steps.duration_s=3", "--json")
    summary = json.loads(text)
    assert code == 0 and summary["outcome"] == "done" and summary["rig_state"][1] == "rig.rod=down"
    data = read_csv(out)
    assert list(data) == list(COLUMNS)
    assert math.isclose(data["valve_v"][-1], NULL_V, abs_tol=1e-6)  # the CSV's 9 digits
    assert set(np.unique(data["experiment"])) == {0, 4}
    assert "--duration is not for an experiment" in one_line_2(
        capsys, "simulate", "--config", str(CONFIG), "--experiment", "swing", "--duration", "3")


@pytest.mark.slow
def test_identify_prints_the_table_the_design_and_writes_an_includable_fragment(tmp_path, recordings, capsys):
    frag = tmp_path / "identified.yaml"
    code, out, _ = cli(capsys, "identify", *map(str, recordings.values()), "--config", str(CONFIG),
                       "--write", str(frag), "--plot", str(tmp_path / "fit.png"))
    assert code == 0
    for needle in ("plant.tau", "plant.K", "plant.b", "plant.friction.coulomb", "plant.friction.static",
                   "plant.L", "95 % interval", "VAF held out", "margins (loop as run)", "gain K:"):
        assert needle in out, needle
    assert (tmp_path / "fit.png").stat().st_size > 10_000
    text = frag.read_text()
    assert text.startswith(MARK)
    # include: and --set include= give the same config, with the fitted values
    cfg_file = tmp_path / "lab.yaml"
    cfg_file.write_text(CONFIG.read_text() + f"\ninclude: {frag.name}\n")
    a = load_config(cfg_file).config
    b = load_config(CONFIG, [f"include={frag}"]).config
    assert a.plant == b.plant and a.plant != load_config(CONFIG).config.plant
    code, js, _ = cli(capsys, "identify", *map(str, recordings.values()), "--config", str(CONFIG), "--json")
    doc = json.loads(js)
    for key, e in doc["chosen"].items():
        node = b
        for part in key.split("."):
            node = getattr(node, part)
        assert math.isclose(node, e["value"], rel_tol=1e-4), key
    # what identify said design would give is what design gives with the fragment
    code, dj, _ = cli(capsys, "design", "--config", str(CONFIG), "--set", f"include={frag}", "--json")
    assert np.allclose(json.loads(dj)["K"], doc["design"]["identified"]["K"], rtol=1e-4)


@pytest.mark.slow
def test_write_never_overwrites_the_config_or_a_file_it_did_not_write(tmp_path, recordings, capsys):
    cfg_file = tmp_path / "lab.yaml"
    cfg_file.write_text(CONFIG.read_text())
    before = cfg_file.read_bytes()
    csv = str(recordings["swing"])
    assert "is the config file" in one_line_2(capsys, "identify", csv, "--config", str(cfg_file),
                                              "--write", str(cfg_file))
    mine = tmp_path / "notes.yaml"
    mine.write_text("# my own notes\nplant: {}\n")
    assert "is not a fragment pendctl identify wrote" in one_line_2(
        capsys, "identify", csv, "--config", str(cfg_file), "--write", str(mine))
    assert cfg_file.read_bytes() == before and mine.read_text().startswith("# my own notes")
    frag = tmp_path / "f.yaml"
    for _ in range(2):  # a fragment it wrote, it may rewrite
        assert cli(capsys, "identify", csv, "--config", str(cfg_file), "--write", str(frag))[0] == 0
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left


def _rows(path: Path) -> tuple[str, list[str]]:
    lines = path.read_text().splitlines()
    return lines[0], lines[1:]


@pytest.fixture
def bad(tmp_path, recordings) -> dict[str, Path]:
    """Files identify must refuse, each for one reason."""
    out = {}
    header, drive = _rows(recordings["drive"])
    _, steps = _rows(recordings["steps"])
    p = tmp_path / "text.csv"
    p.write_text("hello,world\n1,2\n")
    out["text"] = p
    p = tmp_path / "binary.csv"
    p.write_bytes(b"t_s,slider_m\x00\x01\x02")
    out["binary"] = p
    p = tmp_path / "fifo.csv"
    os.mkfifo(p)
    out["fifo"] = p
    p = tmp_path / "old.csv"
    p.write_text(",".join(COLUMNS[:12]) + "\n" + "".join(",".join(r.split(",")[:12]) + "\n" for r in drive))
    out["old"] = p
    p = tmp_path / "balancing.csv"
    write_csv(p, simulate(load_config(CONFIG).config, 1.0).rows)
    out["balancing"] = p
    p = tmp_path / "two.csv"
    p.write_text(header + "\n" + "\n".join(drive + steps) + "\n")
    out["two"] = p
    p = tmp_path / "gaps.csv"
    p.write_text(header + "\n" + "\n".join(drive[:1000] + drive[1100:]) + "\n")
    out["gaps"] = p
    p = tmp_path / "short.csv"
    p.write_text(header + "\n" + "\n".join(drive[:250]) + "\n")
    out["short"] = p
    i = COLUMNS.index("valve_v")
    sat = [",".join("10" if j == i and k % 20 == 0 else x for j, x in enumerate(r.split(",")))
           for k, r in enumerate(drive)]
    p = tmp_path / "saturated.csv"
    p.write_text(header + "\n" + "\n".join(sat) + "\n")
    out["saturated"] = p
    return out


WHY = {"text": "missing column(s)", "binary": "binary data", "fifo": "not a regular file",
       "old": "no experiment column", "balancing": "no experiment samples", "two": "more than one experiment",
       "gaps": "gaps in the time column", "short": "too short", "saturated": "saturated",
       "directory": "is a directory", "missing": "no such file"}


@pytest.mark.parametrize("case", list(WHY))
def test_bad_data_is_one_line_naming_the_file_and_what_is_missing(tmp_path, bad, case, capsys):
    path = {"directory": tmp_path, "missing": tmp_path / "none.csv"}.get(case) or bad[case]
    line = one_line_2(capsys, "identify", str(path), "--config", str(CONFIG))
    assert line.startswith(f"pendctl identify: {path}: ") and WHY[case] in line, line


@pytest.mark.parametrize("name,sets,why", [
    ("steps", ["ident.steps.amplitude_v=0.001"], "no excitation"),
    ("swing", ["rig.initial_angle=0.0"], "no swing"),
])
@pytest.mark.slow
def test_an_experiment_that_did_not_excite_is_refused(tmp_path, capsys, name, sets, why):
    cfg = load_config(CONFIG, [*simulated_rig_state(load_config(CONFIG).config, name), *sets]).config
    run = simulate_experiment(cfg, make_experiment(cfg, name))
    path = tmp_path / "x.csv"
    write_csv(path, run.rows)
    assert why in one_line_2(capsys, "identify", str(path), "--config", str(CONFIG))


@pytest.mark.slow
def test_an_old_csv_still_reads_and_plots(tmp_path, recordings, capsys):
    _, drive = _rows(recordings["drive"])
    old = tmp_path / "old.csv"
    old.write_text(",".join(COLUMNS[:12]) + "\n" + "".join(",".join(r.split(",")[:12]) + "\n" for r in drive))
    assert list(read_csv(old)) == list(COLUMNS[:12])
    assert cli(capsys, "plot", str(old), "-o", str(tmp_path / "old.png"))[0] == 0


# ---------------------------------------------------------------------- config
@pytest.mark.parametrize("sets,needle", [
    (["ident.friction.amplitude_m=0.19"], "expected at most 0.75 x limits.stroke"),
    (["ident.drive.bit_s=0.001"], "expected at least one control period"),
    (["controller.rate_hz=100", "ident.drive.f_max_hz=60"], "below half of controller.rate_hz (50)"),
    (["ident.steps.loop.derivative_cutoff_hz=150"], "ident.steps.loop.derivative_cutoff_hz: got 150"),
    (["controller.rate_hz=2000", "ident.drive.duration_s=300"], "at most 64 MiB"),
    (["rig.rod=sideways"], "rig.rod: got 'sideways'"),
    (["include=[]"], "include: got [], expected a file name"),
])
def test_ident_config_cross_checks_are_one_line(capsys, sets, needle):
    argv = ["check-config", "--config", str(CONFIG), "--no-host-checks"]
    for s in sets:
        argv += ["--set", s]
    assert needle in one_line_2(capsys, *argv)


def test_a_bad_key_in_an_included_fragment_blames_the_fragment(tmp_path, capsys):
    frag = tmp_path / "f.yaml"
    frag.write_text("plant:\n  tau: 20\n")
    line = one_line_2(capsys, "check-config", "--config", str(CONFIG), "--no-host-checks", "--set",
                      f"include={frag}")
    assert line.startswith(f"config error: {frag}: plant.tau: got 20"), line
