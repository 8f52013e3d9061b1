"""Design to a specification (controller.lqr.targets, pendctl/design/spec.py) and the bring-up
rule: the identified redesign of README's example is within 10 % of the better of the paper's
design and the truth-matched one, on the example's rig, in simulated time."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pendctl.config import load_config
from pendctl.design import design
from pendctl.design.spec import WRITE_MARK, design_rig, figures, redesign, tune
from pendctl.ident.identify import identify
from pendctl.model import PlantParams, PneumaticParams
from pendctl.model.pneumatic_response import small_signal_fit
from pendctl.simulate import simulate
from tests.test_ident import cli, record

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "pendulum.yaml"


def sets_args(*sets: str) -> list[str]:
    return [a for s in sets for a in ("--set", s)]


# ---------------------------------------------------------------------- the schema
T = "controller.lqr.targets."


@pytest.mark.parametrize("value,needle", [
    ("{phase_margin_min_deg: 120}", T + "phase_margin_min_deg: got 120, expected a value in (0, 90)"),
    ("{delay_margin_min_s: 0}", "controller.lqr.targets.delay_margin_min_s: got 0"),
    ("{peak_sensitivity_max: 0.5}", "controller.lqr.targets.peak_sensitivity_max: got 0.5"),
    ("{crossover_min_hz: 9, crossover_max_hz: 5}", T + "crossover_min_hz: got 9.0, expected at most "
                                                       "crossover_max_hz"),
    ("{crossover_max_hz: 150}", T + "crossover_max_hz: got 150.0, expected below half rate_hz"),
    ("{calm_max_s: 11}", "controller.lqr.targets.calm_max_s: got 11"),
    ("{evaluations: 0}", "controller.lqr.targets.evaluations: got 0"),
    ("{calm_mx_s: 1}", "did you mean 'calm_max_s'?"),
])
def test_a_bad_target_is_one_line_naming_the_key(capsys, value, needle):
    code, _, err = cli(capsys, "design", "--config", str(CONFIG), "--set", f"controller.lqr.targets={value}")
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and needle in lines[0], err


@pytest.mark.parametrize("extra,needle", [
    ("controller.lqr.R=1.0", "controller.lqr.targets: got targets with an explicit Q or R"),
    ("controller.kind=pd", "expected kind lqr and gain null"),
])
def test_targets_need_the_weights_they_tune(capsys, extra, needle):
    code, _, err = cli(capsys, "design", "--config", str(CONFIG), "--set",
                       "controller.lqr.targets={calm_max_s: 1}", "--set", extra)
    assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err


def test_the_shipped_config_has_no_targets_and_its_gain_is_untouched(capsys):
    cfg = load_config(CONFIG).config
    assert cfg.controller.lqr.targets is None
    code, out, _ = cli(capsys, "design", "--config", str(CONFIG), "--json")
    doc = json.loads(out)
    assert code == 0 and "targets" not in doc
    assert doc["K"] == design(cfg).K.ravel().tolist()  # bit-identical
    # targets declared: the gain the controller runs is still the config's weights' own
    with_t = load_config(CONFIG, ["controller.lqr.targets={phase_margin_min_deg: 30}"]).config
    assert np.array_equal(design(with_t).K, design(cfg).K)


def test_design_rig_is_the_design_model():
    cfg = load_config(CONFIG, ["rig.drive=pneumatic", "rig.K=2.0e5", "rig.delay_s=0.01",
                               "rig.sensors.slider.offset=0.1", "ident.bring_up=true"]).config
    rig = design_rig(cfg)
    assert rig.rig.drive == "first_order" and rig.rig.K is None and rig.rig.delay_s == 0.0
    assert rig.rig.sensors.slider.offset is None and not rig.ident.bring_up
    assert rig.rig.truth_plant(rig.plant) == cfg.plant


# ---------------------------------------------------------------------- tuning
def test_targets_already_met_keep_the_weights():
    cfg = load_config(CONFIG, ["controller.lqr.targets={phase_margin_min_deg: 40, "
                               "delay_margin_min_s: 0.015}"]).config
    t = tune(cfg)
    assert t.met and t.evaluations == 1
    assert t.state_max == cfg.controller.lqr.state_max and t.input_max == cfg.controller.lqr.input_max


def test_a_met_target_is_written_as_a_fragment_that_design_then_runs(tmp_path, capsys):
    frag = tmp_path / "tuned.yaml"
    target = ["controller.lqr.targets={phase_margin_min_deg: 60, crossover_max_hz: 7.0, evaluations: 40}"]
    code, out, err = cli(capsys, "design", "--config", str(CONFIG), *sets_args(*target), "--write", str(frag))
    assert code == 0 and "every target met" in out and err == "", (out, err)
    assert frag.read_text().startswith(WRITE_MARK)
    kept = load_config(CONFIG, [f"include={frag}"]).config
    fig = figures(kept)
    assert fig.phase_deg >= 60 and fig.crossover_hz <= 7.0
    assert kept.controller.lqr.state_max != load_config(CONFIG).config.controller.lqr.state_max
    # --write refuses a file it did not write, and the config
    other = tmp_path / "notes.yaml"
    other.write_text("# mine\n")
    code, _, err = cli(capsys, "design", "--config", str(CONFIG), *sets_args(*target), "--write", str(other))
    assert code == 2 and "is not a fragment pendctl design wrote" in err and other.read_text() == "# mine\n"


def test_a_target_that_cannot_be_met_says_which_and_the_best_value_reached(capsys):
    code, out, err = cli(capsys, "design", "--config", str(CONFIG),
                         "--set", "controller.lqr.targets={phase_margin_min_deg: 85, evaluations: 12}")
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1, err
    assert lines[0].startswith("pendctl design: target not met: controller.lqr.targets.phase_margin_min_deg: "
                               "wanted at least 85 deg, best reached "), lines[0]
    assert "(in 12 designs)" in lines[0]
    best = float(lines[0].split("best reached ")[1].split(" deg")[0])
    assert 56.4 < best < 85  # it improved on the given weights' 56.4 deg, and says how far it got
    assert "NOT MET phase_margin_min_deg" in out


def test_calm_time_is_simulated_on_the_design_model():
    cfg = load_config(CONFIG, ["controller.lqr.targets={calm_max_s: 2.0, valve_std_max_v: 1.0}"]).config
    t = tune(cfg)
    assert t.met and t.figures.simulated and t.figures.calm_s is not None and t.figures.calm_s <= 2.0
    # the same figure as simulate on a config whose rig is its plant
    s = simulate(design_rig(cfg), 12.0, [(2.0, 0.5)]).summary()
    assert s["settle_s"] == t.figures.calm_s and s["valve_std_v"] == t.figures.valve_std_v


# ---------------------------------------------------------------------- the bring-up rule
# README "Bring-up on a real rig": the pneumatic drive at 4 bar, the slider pot 0.1 V off zero
# (sensors.slider.offset: the zero pendctl calibrate finds)
EXAMPLE = ["rig.drive=pneumatic", "rig.supply_pressure=4.0e5", "rig.sensors.slider.offset=0.1",
           "sensors.slider.offset=0.1"]
RULE = 0.10


@pytest.mark.slow
def test_the_identified_redesign_of_the_bring_up_example_meets_the_10_percent_rule(tmp_path):
    paths = [str(record(tmp_path, n, *EXAMPLE)) for n in ("steps", "drive", "friction", "swing")]
    before = load_config(CONFIG, EXAMPLE).config
    ident = identify(paths, before).sets()
    rd = redesign(before, load_config(CONFIG, [*EXAMPLE, *ident]).config)
    pn = PneumaticParams(supply_pressure=before.rig.supply_pressure, **before.rig.pneumatic.given())
    fit = small_signal_fit(PlantParams.from_rig(before), pn)

    def balance(sets: list[str]) -> dict:
        s = simulate(load_config(CONFIG, [*EXAMPLE, *sets]).config, 12.0, [(2.0, 0.5)]).summary()
        return s

    runs = {"paper": balance([]), "truth-matched": balance([f"plant.tau={fit.tau}", f"plant.K={fit.K}"]),
            "identified, old": balance(ident), "identified, new": balance([*ident, *rd.sets()])}
    print({n: (s["settle_s"], s["valve_std_v"]) for n, s in runs.items()}, rd.sets())
    new = runs["identified, new"]
    assert not new["fell"] and new["settle_s"] is not None and new["valve_std_v"] is not None, new
    for key in ("settle_s", "valve_std_v"):
        ref = [runs[n][key] for n in ("paper", "truth-matched") if runs[n][key] is not None]
        assert ref, (key, runs)
        assert new[key] <= (1.0 + RULE) * min(ref), (key, new[key], min(ref))
    assert rd.tuned.met, [c.line() for c in rd.tuned.unmet]


@pytest.mark.slow
def test_identify_writes_the_redesign_and_keep_weights_writes_the_plant_only(tmp_path, capsys):
    csvs = [str(record(tmp_path, n)) for n in ("steps", "friction", "swing")]  # the nominal rig
    frag = tmp_path / "identified.yaml"
    code, out, _ = cli(capsys, "identify", *csvs, "--config", str(CONFIG), "--write", str(frag))
    assert code == 0 and "redesign (pendctl/design/spec.py)" in out and "calm_max_s <=" in out, out
    text = frag.read_text()
    for key in ("state_max:", "input_max:", "pressure_noise:"):
        assert key in text, key
    kept = load_config(CONFIG, [f"include={frag}"]).config
    base = load_config(CONFIG).config
    assert kept.plant != base.plant
    # what identify printed as the identified design is what design runs with the fragment
    code, js, _ = cli(capsys, "identify", *csvs, "--config", str(CONFIG), "--json")
    doc = json.loads(js)
    assert np.allclose(design(kept).K.ravel(), doc["design"]["identified"]["K"], rtol=1e-9)
    assert doc["redesign"]["sets"] and doc["redesign"]["met"] in (True, False)
    plain = tmp_path / "plain.yaml"
    code, out, _ = cli(capsys, "identify", *csvs, "--config", str(CONFIG), "--write", str(plain),
                       "--keep-weights")
    assert code == 0 and "redesign" not in out
    only = load_config(CONFIG, [f"include={plain}"]).config
    assert only.controller == base.controller and only.estimator == base.estimator
    assert only.plant == kept.plant
