"""The Kalman gain's Riccati design (pendctl.design.kalman): its process-noise floor is a named key."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg

from pendctl.config import load_config
from pendctl.design import design
from pendctl.design.kalman import kalman_gain, process_noise
from pendctl.design.margins import margins
from pendctl.errors import ConfigError
from pendctl.model import PlantParams
from pendctl.preflight import preflight
from tests.conftest import CONFIG, load


def _gain(cfg):
    r = design(cfg)
    T = 1 / r.rate_hz
    return r, kalman_gain(r.Ad, r.Bd, r.C, cfg.estimator, T, PlantParams.from_config(cfg))


@pytest.mark.parametrize("floor", ["0", "1e-12", "1e-9"])
def test_the_gain_solves_the_filter_riccati_equation_with_the_floor_it_names(floor):
    cfg = load(f"estimator.kalman.riccati_floor={floor}")
    r, M = _gain(cfg)
    k, T = cfg.estimator.kalman, 1 / r.rate_hz
    Qd = process_noise(r.Ad, cfg.estimator, T, PlantParams.from_config(cfg))
    Rd = np.diag([k.slider_noise**2, k.angle_noise**2, k.dp_noise**2])
    P = scipy.linalg.solve_discrete_are(r.Ad.T, r.C.T, Qd, Rd)
    A, C = r.Ad, r.C
    res = A @ P @ A.T - P - A @ P @ C.T @ np.linalg.solve(C @ P @ C.T + Rd, C @ P @ A.T) + Qd
    d = np.sqrt(np.diag(P))
    assert np.abs(res / np.outer(d, d)).max() < 1e-8
    np.testing.assert_allclose(M, P @ r.C.T @ np.linalg.inv(r.C @ P @ r.C.T + Rd), rtol=1e-12)
    assert np.abs(np.linalg.eigvals((np.eye(5) - M @ r.C) @ r.Ad)).max() < 1.0
    # the floor is the named fraction of trace(Qd) on every diagonal, nothing else
    raw = process_noise(r.Ad, load("estimator.kalman.riccati_floor=0").estimator, T,
                        PlantParams.from_config(cfg))
    np.testing.assert_allclose(Qd - raw, np.eye(5) * float(floor) * np.trace(raw), rtol=1e-9,
                               atol=4 * np.finfo(float).eps * np.trace(raw))  # dp's Pa^2 rounds
    assert np.linalg.matrix_rank(raw) == 3  # force, torque, dp: no noise of the positions' own


def test_the_shipped_floor_is_1e_12_and_its_effect_on_the_margins_is_the_documented_one():
    # config/pendulum.yaml: 1e-12 -> PM 56.4 deg at 6.64 Hz, 23.6 ms; 0 -> 56.4 deg at 6.18 Hz, 25.4 ms
    assert load().estimator.kalman.riccati_floor == 1e-12
    for floor, hz, ms in (("1e-12", 6.64, 23.6), ("0", 6.18, 25.4)):
        cfg = load(f"estimator.kalman.riccati_floor={floor}")
        rep = margins(cfg, design(cfg))
        m = rep.loop
        assert m.phase_deg == pytest.approx(56.4, abs=0.05)
        assert m.crossover_rad_s / (2 * math.pi) == pytest.approx(hz, abs=0.005)
        assert m.delay_s * 1e3 == pytest.approx(ms, abs=0.05)
        assert rep.checks["loop_as_run"]["agree"]


def test_weights_the_solver_cannot_take_are_a_one_line_config_error():
    # noise weights at the corners of their ranges, 12-20 decades apart: scipy's Riccati solver
    # gives no stabilising filter with or without the floor; preflight names the keys
    sets = ["estimator.kalman.force_noise=1e-6", "estimator.kalman.torque_noise=1e-9",
            "estimator.kalman.pressure_noise=1e-3", "estimator.kalman.slider_noise=1e-9",
            "estimator.kalman.angle_noise=1e-9", "estimator.kalman.dp_noise=1e-3"]
    for floor in ("0", "1e-12"):
        lc = load_config(CONFIG, [*sets, f"estimator.kalman.riccati_floor={floor}"])
        with pytest.raises(ConfigError) as exc:
            preflight(lc, daemon=False)
        text = str(exc.value)
        assert "\n" not in text and "the Kalman gain failed" in text and "estimator.kalman" in text


def test_the_design_never_imports_the_controller():
    code = ("import sys, pendctl.design.margins, pendctl.design.kalman; "
            "bad = [m for m in sys.modules if m.startswith('pendctl.control')]; "
            "sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
