"""Issue 18's goal for the shipped controller: one config, both drives, the worst corner of each row.

`python benchmarks/robust_default.py` runs every case of every row (delays 0-15 ms, supply 4-7 bar,
the spool at half its cut-off, m2, L and K +-30 %, Coulomb friction 0-5 N; flicks of +-0.5 and
+-1.0 rad/s; two noise seeds) and prints each row's worst case; its ``WORST`` table holds them,
and these tests run that corner through the one control path in simulated time: no trip, no
fall, and on each drive's nominal rig calm (|angle| < 0.25 deg to the end) within 1.5 s of the
flick, within 3 s at 10 ms of delay. The row the shipped controller does not meet is a strict
xfail with its figure: docs/robust-default.md says why it is past what this loop can do.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

from robust_default import CONFIG, WORST, run_one  # noqa: E402

CALM_BY = {"nominal": 1.5, "delay 10 ms": 3.0}
# measured (benchmarks/robust_default.py): the governed loop holds the pendulum, but a 0.3-0.7 deg
# limit cycle stays (the valve's gain past 0.4 V times 10 ms is past the loop's ~24 ms gain-delay
# product); no setting of the governor or the LQR weights tried calms it under 0.25 deg
UNMET = {("pneumatic", "delay 10 ms")}


def _id(corner) -> str:
    drive, row, _, seed, dw = corner
    return f"{drive}-{row}-seed{seed}-{dw:+g}".replace(" ", "_")


@pytest.mark.slow
@pytest.mark.parametrize("corner", WORST, ids=[_id(c) for c in WORST])
def test_the_worst_corner_of_each_row_holds(corner):
    drive, _, sets, seed, dw = corner
    r = run_one((str(CONFIG), [f"rig.drive={drive}", *sets], dw, seed))
    assert r["trip"] is None, r
    assert not r["fell"], r
    assert r["max_angle_deg"] < 10.0 and r["max_slider_mm"] < 200.0, r


CALM = [c for c in WORST if c[1] in CALM_BY]


@pytest.mark.slow
@pytest.mark.parametrize("corner", [
    pytest.param(c, marks=pytest.mark.xfail(strict=True, reason="a residual cycle: docs/robust-default.md"))
    if (c[0], c[1]) in UNMET else c for c in CALM], ids=[_id(c) for c in CALM])
def test_the_nominal_and_10_ms_rigs_calm_in_time(corner):
    drive, row, sets, seed, dw = corner
    r = run_one((str(CONFIG), [f"rig.drive={drive}", *sets], dw, seed))
    assert r["calm_s"] is not None and r["calm_s"] <= CALM_BY[row], r


def test_the_shipped_config_sets_nothing_the_corners_rely_on():
    """The corners vary rig: only; the controller is the file's (no --set on controller:)."""
    for _, _, sets, _, _ in WORST:
        assert all(s.startswith("rig.") for s in sets)


# the ends of the pneumatic model's plausible calibrations (docs/pneumatic-model.md): each
# assumption moved, flow_scale and the dead volumes recalibrated to the paper's tau and K
CALIBRATIONS = {
    "isothermal-work": ("rig.pneumatic.polytropic_work=1.0", "rig.pneumatic.flow_scale=0.629",
                        "rig.pneumatic.dead_volume_a=36.9e-6", "rig.pneumatic.dead_volume_b=36.9e-6"),
    "adiabatic-work": ("rig.pneumatic.polytropic_work=1.4", "rig.pneumatic.flow_scale=0.838",
                       "rig.pneumatic.dead_volume_a=64.1e-6", "rig.pneumatic.dead_volume_b=64.1e-6"),
    "leak-5-l-min": ("rig.pneumatic.null_leakage=8.33e-5", "rig.pneumatic.flow_scale=0.647",
                     "rig.pneumatic.dead_volume_a=41.0e-6", "rig.pneumatic.dead_volume_b=41.0e-6"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CALIBRATIONS))
def test_the_delayed_pneumatic_rig_holds_across_the_model_s_plausible_calibrations(name):
    r = run_one((str(CONFIG), ["rig.drive=pneumatic", "rig.delay_s=0.015", *CALIBRATIONS[name]], 1.0, 1))
    assert r["trip"] is None and not r["fell"], r
