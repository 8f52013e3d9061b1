"""LQR design: Riccati equations hold, the loop is stable, the JSON has what it promises."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg

from pendctl.design import controllability, design, discrete_lqr, discretise
from pendctl.design.lqr import DesignError, continuous_lqr
from tests.conftest import CONFIG, LONG_CONFIG, load


def test_discrete_gain_satisfies_the_discrete_riccati_equation(cfg):
    r = design(cfg)
    Ad, Bd, Q, R, K = r.Ad, r.Bd, r.Q, r.R, r.K
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    residual = Ad.T @ P @ Ad - P - Ad.T @ P @ Bd @ np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad) + Q
    assert np.max(np.abs(residual)) <= 1e-8 * np.max(np.abs(P))
    np.testing.assert_allclose(K, np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad), rtol=1e-9)


def test_closed_loop_is_stable_inside_the_unit_circle(cfg):
    r = design(cfg)
    assert np.all(np.abs(r.poles_closed) < 1.0)
    assert r.stable
    # continuous equivalents are in the left half plane
    assert np.all(r.poles_closed_continuous.real < 0)


def test_continuous_gain_satisfies_the_care(cfg):
    r = design(cfg)
    K, S = continuous_lqr(r.A, r.B, r.Q, r.R)
    res = r.A.T @ S + S @ r.A - S @ r.B @ np.linalg.solve(r.R, r.B.T @ S) + r.Q
    assert np.max(np.abs(res)) <= 1e-8 * np.max(np.abs(S))
    assert np.all(np.linalg.eigvals(r.A - r.B @ K).real < 0)


def test_zoh_discretisation_is_the_matrix_exponential(cfg):
    r = design(cfg)
    T = 1.0 / r.rate_hz
    M = np.zeros((6, 6))
    M[:5, :5], M[:5, 5:] = r.A, r.B
    E = scipy.linalg.expm(M * T)
    np.testing.assert_allclose(r.Ad, E[:5, :5], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(r.Bd, E[:5, 5:], rtol=1e-9, atol=1e-12)


def test_discretisation_agrees_with_scipy_signal_cont2discrete(cfg):
    import scipy.signal

    r = design(cfg)
    T = 1.0 / r.rate_hz
    Ad, Bd, *_ = scipy.signal.cont2discrete((r.A, r.B, r.C, np.zeros((3, 1))), T, "zoh")
    np.testing.assert_allclose(r.Ad, Ad, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(r.Bd, Bd, rtol=1e-12, atol=1e-14)


def test_the_pair_is_controllable(cfg):
    r = design(cfg)
    assert r.controllable["rank"] == 5 and r.controllable["controllable"]
    assert controllability(r.A, r.B)["rank"] == 5


def test_bryson_weights_are_the_inverse_squared_maxima(cfg):
    r = design(cfg)
    np.testing.assert_allclose(np.diag(r.Q), 1 / np.array(cfg.controller.lqr.state_max) ** 2)
    assert r.R[0, 0] == pytest.approx(1 / cfg.controller.lqr.input_max ** 2)


def test_explicit_gain_replaces_the_design():
    r = design(load("controller.gain=[1,2,3,4,5]"))
    assert r.source == "explicit"
    np.testing.assert_array_equal(r.K.ravel(), [1, 2, 3, 4, 5])


def test_explicit_q_wins_over_state_max():
    r = design(load("controller.lqr.Q=[1,0,100,0,0]", "controller.lqr.R=0.5"))
    np.testing.assert_array_equal(np.diag(r.Q), [1, 0, 100, 0, 0])
    assert r.R[0, 0] == 0.5


def test_shapes_are_checked_with_the_matrix_named():
    A = np.eye(5)
    with pytest.raises(DesignError, match="Bd"):
        discrete_lqr(A, np.ones((4, 1)), np.eye(5), np.eye(1))


def test_long_pendulum_config_is_redesigned_and_stable():
    short = design(load())
    long_ = design(load(path=LONG_CONFIG))
    assert long_.stable
    assert not np.allclose(short.K, long_.K)
    Ad, _ = discretise(long_.A, long_.B, 1 / long_.rate_hz)
    np.testing.assert_allclose(Ad, long_.Ad)


@pytest.mark.slow
def test_design_json_has_the_promised_keys():
    out = subprocess.run([sys.executable, "-m", "pendctl", "design", "--config", str(CONFIG), "--json"],
                         capture_output=True, text=True, timeout=60, check=True)
    doc = json.loads(out.stdout)
    for key in ("A", "B", "C", "Ad", "Bd", "Q", "R", "K", "rate_hz", "poles_open", "poles_closed",
                "controllable", "margins"):
        assert key in doc, key
    assert np.array(doc["A"]).shape == (5, 5)
    assert len(doc["K"]) == 5
    assert all(abs(complex(*z)) < 1 for z in doc["poles_closed"])


@pytest.mark.slow
def test_design_text_names_the_gain_units():
    out = subprocess.run([sys.executable, "-m", "pendctl", "design", "--config", str(CONFIG)],
                         capture_output=True, text=True, timeout=60, check=True)
    for unit in ("V/m", "V/(m/s)", "V/rad", "V/(rad/s)", "V/Pa"):
        assert unit in out.stdout
