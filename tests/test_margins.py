"""Stability margins of the loop as it runs: frequency response against closed-loop eigenvalues."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg

from pendctl.control.cycle import ControlCycle
from pendctl.design import design
from pendctl.design.kalman import kalman_gain
from pendctl.design.margins import (
    StateSpace,
    closed_loop_poles,
    controller_model,
    delayed_closed_loop,
    eigen_delay_margin,
    eigen_delay_samples,
    eigen_gain_margins,
    frequency_margins,
    full_state_controller,
    loop_as_run,
    loop_full_state,
    margins,
)
from pendctl.model import PlantParams
from tests.conftest import CONFIG, LONG_CONFIG, load

# the shipped loop, the long pendulum's own, the filtered derivative with and without a
# low-pass, and two detuned Kalman filters: margins must agree on each, not only the default
VARIANTS = [
    ((), CONFIG),
    ((), LONG_CONFIG),
    (("estimator.kind=filtered_derivative",), CONFIG),
    (("estimator.kind=filtered_derivative", "estimator.lowpass_hz=40"), CONFIG),
    (("estimator.kalman.pressure_noise=2.0e5",), CONFIG),
    (("estimator.kalman.torque_noise=0.05", "controller.lqr.input_max=3"), CONFIG),
]
IDS = ["default", "long", "fd", "fd-lowpass", "kalman-ltr", "kalman-stiff"]


def _setup(overrides, path):
    cfg = load(*overrides, path=path)
    return cfg, design(cfg)


def _run_cycle_controller(cfg, ys: np.ndarray) -> np.ndarray:
    """-u from the estimator and feedback objects ControlCycle builds, fed ys (one row a cycle)."""
    cycle = ControlCycle(cfg)
    est, fb = cycle.estimator, cycle.feedback
    est.prime(*ys[0])
    u = fb.update(list(est.x))  # the LTI's state holds x_hat[-1]; its command goes with it
    out = []
    for y in ys[1:]:
        u = fb.update(est.update(*y, u))
        out.append(-u)
    return np.array(out)


def _run_model(ctrl: StateSpace, s0: np.ndarray, ys: np.ndarray) -> np.ndarray:
    s, out = s0.copy(), []
    for y in ys[1:]:
        out.append((ctrl.C @ s + ctrl.D @ y)[0])
        s = ctrl.A @ s + ctrl.B @ y
    return np.array(out)


@pytest.mark.parametrize("overrides,path", VARIANTS, ids=IDS)
def test_the_controller_model_is_the_controller_the_cycle_runs(overrides, path):
    cfg, r = _setup(overrides, path)
    rng = np.random.default_rng(7)
    ys = rng.normal(size=(300, 3)) * [0.01, 0.02, 2.0e4]
    q1, q2, dp = ys[0]
    if cfg.estimator.kind == "kalman":
        s0 = np.array([q1, 0.0, q2, 0.0, dp])  # x_hat[-1], as prime() leaves it
    else:
        s0 = np.array([q1, q2, dp, 0.0, 0.0])  # low-pass outputs, then derivative states
    got = _run_model(controller_model(cfg, r), s0, ys)
    want = _run_cycle_controller(cfg, ys)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


def test_loop_poles_are_the_lqr_poles_and_the_estimator_poles(cfg):
    # separation: the loop as run closes on eig(Ad - Bd K) and eig((I - M C) Ad)
    r = design(cfg)
    M = kalman_gain(r.Ad, r.Bd, r.C, cfg.estimator, 1 / r.rate_hz, PlantParams.from_config(cfg))
    want = np.concatenate([np.linalg.eigvals(r.Ad - r.Bd @ r.K),
                           np.linalg.eigvals((np.eye(5) - M @ r.C) @ r.Ad)])
    got = closed_loop_poles(loop_as_run(cfg, r))
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(want), atol=1e-8)


def _tf(A, B, C, D, z: complex) -> np.ndarray:
    return C @ np.linalg.solve(z * np.eye(A.shape[0]) - A, B) + D


@pytest.mark.parametrize("overrides,path", VARIANTS, ids=IDS)
def test_the_loop_response_is_controller_times_plant(overrides, path):
    # L(z) = C_ctrl(z) P(z), each transfer matrix evaluated on its own
    cfg, r = _setup(overrides, path)
    ctrl, loop = controller_model(cfg, r), loop_as_run(cfg, r)
    w = np.geomspace(0.05, math.pi * r.rate_hz, 40)
    want = [(_tf(ctrl.A, ctrl.B, ctrl.C, ctrl.D, z) @ _tf(r.Ad, r.Bd, r.C, 0.0, z))[0, 0]
            for z in np.exp(1j * w / r.rate_hz)]
    np.testing.assert_allclose(loop.response(w), want, rtol=1e-9)
    full = [_tf(r.Ad, r.Bd, r.K, 0.0, z)[0, 0] for z in np.exp(1j * w / r.rate_hz)]
    np.testing.assert_allclose(loop_full_state(r).response(w), full, rtol=1e-9)


@pytest.mark.parametrize("overrides,path", VARIANTS, ids=IDS)
@pytest.mark.parametrize("which", ["as_run", "full_state"])
def test_gain_margins_are_where_the_eigenvalues_cross_the_unit_circle(overrides, path, which):
    cfg, r = _setup(overrides, path)
    loop = loop_as_run(cfg, r) if which == "as_run" else loop_full_state(r)
    m = frequency_margins(loop)
    assert m.stable
    lo, up = eigen_gain_margins(loop)
    assert m.gain_lower == pytest.approx(lo, rel=1e-6)
    assert (m.gain_upper is None and up is None) or m.gain_upper == pytest.approx(up, rel=1e-6)
    assert 0 < m.gain_lower < 1 < (m.gain_upper or math.inf)  # conditionally stable
    for g in (m.gain_lower, m.gain_upper):
        if g is not None:
            rho = np.abs(closed_loop_poles(loop, g)).max()
            assert rho == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("overrides,path", VARIANTS, ids=IDS)
@pytest.mark.parametrize("which", ["as_run", "full_state"])
@pytest.mark.slow
def test_delay_margin_is_where_a_delayed_loop_goes_unstable(overrides, path, which):
    cfg, r = _setup(overrides, path)
    T = 1 / r.rate_hz
    if which == "as_run":
        loop, ctrl, C = loop_as_run(cfg, r), controller_model(cfg, r), r.C
    else:
        loop, ctrl, C = loop_full_state(r), full_state_controller(r), np.eye(5)
    m = frequency_margins(loop)
    # whole samples are an exact phase lag z^-d: unstable from the first whole sample past the margin
    d = eigen_delay_samples((r.A, r.B), C, ctrl, T)
    assert d == math.floor(m.delay_s / T) + 1, (m.delay_s / T, d)
    # a fractional delay through the modified-z discretisation: within one sample
    tau = eigen_delay_margin((r.A, r.B), C, ctrl, T)
    assert abs(tau - m.delay_s) < T, (tau, m.delay_s)
    # and the eigenvalue leaves the circle near the crossover frequency
    z = np.linalg.eigvals(delayed_closed_loop((r.A, r.B), C, ctrl, T, tau * (1 + 1e-6)))
    crit = z[np.argmax(np.abs(z))]
    assert abs(crit) == pytest.approx(1.0, abs=1e-4)
    assert abs(np.angle(crit)) / T == pytest.approx(m.crossover_rad_s, rel=0.1)
    # phase margin and delay margin describe the same crossing: PM = w_c tau
    assert math.radians(m.phase_deg) == pytest.approx(m.crossover_rad_s * m.delay_s, rel=1e-9)


def test_a_zero_delay_and_unit_gain_are_the_undelayed_loop(cfg):
    r = design(cfg)
    ctrl, loop = controller_model(cfg, r), loop_as_run(cfg, r)
    A0 = delayed_closed_loop((r.A, r.B), r.C, ctrl, 1 / r.rate_hz, 0.0)
    got = np.linalg.eigvals(A0)
    want = closed_loop_poles(loop)
    # the delay line adds one state, the unused v[k-1], at z = 0
    np.testing.assert_allclose(np.sort(np.abs(got))[1:], np.sort(np.abs(want)), atol=1e-9)


def test_discrete_lqr_return_difference_bounds_the_full_state_margins(cfg):
    # Discrete LQR: (1 + L)* (R + B'PB) (1 + L) = R + G* Q G with G = (zI - A)^-1 B, so
    # |1 + L| >= rho = sqrt(R / (R + B'PB)) on the unit circle: less than the continuous
    # guarantee of 1, and with it gain margins 1/(1 + rho) .. 1/(1 - rho), PM >= 2 asin(rho/2)
    r = design(cfg)
    P = scipy.linalg.solve_discrete_are(r.Ad, r.Bd, r.Q, r.R)
    R = r.R[0, 0]
    bpb = (r.Bd.T @ P @ r.Bd)[0, 0]
    rho = math.sqrt(R / (R + bpb))
    loop = loop_full_state(r)
    w = np.geomspace(0.01, math.pi * r.rate_hz, 200)
    z = np.exp(1j * w / r.rate_hz)
    G = np.linalg.solve(z[:, None, None] * np.eye(5) - r.Ad, np.broadcast_to(r.Bd, (w.size, 5, 1)))
    lhs = np.abs(1 + loop.response(w)) ** 2 * (R + bpb)
    rhs = R + np.einsum("kio,ij,kjo->k", G.conj(), r.Q, G).real
    np.testing.assert_allclose(lhs, rhs, rtol=1e-8)
    m = frequency_margins(loop)
    assert m.modulus >= rho * (1 - 1e-9)
    assert m.gain_lower <= 1 / (1 + rho) and (m.gain_upper is None or m.gain_upper >= 1 / (1 - rho))
    assert m.phase_deg >= math.degrees(2 * math.asin(rho / 2))
    assert rho < 1  # the discrete loop has no -6 dB / +inf / 60 deg guarantee


def test_continuous_lqr_has_the_textbook_margins(cfg):
    # where they apply: continuous, every state measured, |1 + L(jw)| >= 1
    r = design(cfg)
    loop = StateSpace(r.A, r.B, r.K_continuous, np.zeros((1, 1)), None)
    m = frequency_margins(loop)
    assert m.stable
    assert m.modulus >= 1 - 1e-9
    assert m.phase_deg >= 60.0
    assert m.gain_lower <= 0.5 and m.gain_upper is None  # -6 dB .. +inf


@pytest.mark.parametrize("path", sorted(CONFIG.parent.glob("*.yaml")), ids=lambda p: p.stem)
@pytest.mark.slow
def test_every_shipped_controller_meets_the_margin_goal(path):
    # issue 9: on the loop as run, phase margin >= 50 deg and delay margin >= 20 ms
    cfg = load(path=path)
    rep = margins(cfg, design(cfg))
    m = rep.loop
    assert m.phase_deg >= 50.0, m.to_json()
    assert m.delay_s >= 0.020, m.to_json()
    assert rep.checks["loop_as_run"]["agree"] and rep.checks["full_state"]["agree"]
    assert rep.checks["loop_as_run"]["unstable_at_samples"] >= 5  # 4 added samples at 200 Hz hold


@pytest.mark.parametrize("overrides", [("controller.kind=pd",), ("controller.gain=[0,0,1,0,0]",)])
def test_an_unstable_loop_reports_no_margins(overrides):
    cfg = load(*overrides)
    rep = margins(cfg, design(cfg))
    assert not rep.loop.stable and rep.loop.phase_deg is None and rep.loop.delay_s is None
    assert rep.loop.gain_lower is None and not rep.checks["loop_as_run"]["agree"]


def _pendctl(*args: str, pre: str = "pass") -> subprocess.CompletedProcess:
    code = f"import sys; {pre}; from pendctl.cli.main import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.slow
def test_design_prints_and_serialises_the_margins():
    out = _pendctl("design", "--config", str(CONFIG))
    assert out.returncode == 0, out.stderr
    for needle in ("phase margin", "delay margin", "gain margin", "modulus margin", "loop as run",
                   "full state", "eigenvalues agree"):
        assert needle in out.stdout, needle
    doc = json.loads(_pendctl("design", "--config", str(CONFIG), "--json").stdout)
    m = doc["margins"]
    cfg = load()
    want = margins(cfg, design(cfg))
    for side, ref in (("loop_as_run", want.loop), ("full_state", want.full_state)):
        for key in ("gain_lower", "gain_upper", "phase_deg", "crossover_hz", "delay_s", "delay_samples",
                    "modulus"):
            assert key in m[side], key
        assert m[side]["phase_deg"] == pytest.approx(ref.phase_deg)
        assert m[side]["delay_s"] == pytest.approx(ref.delay_s)
        assert m[side]["eigen_check"]["agree"] is True


@pytest.mark.slow
def test_design_plot_writes_bode_and_nyquist(tmp_path):
    png = tmp_path / "bode.png"
    out = _pendctl("design", "--config", str(CONFIG), "--plot", str(png))
    assert out.returncode == 0, out.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 30_000


@pytest.mark.slow
def test_design_plot_without_matplotlib_is_one_line(tmp_path):
    out = _pendctl("design", "--config", str(CONFIG), "--plot", str(tmp_path / "x.png"),
                   pre="sys.modules['matplotlib'] = None")
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "matplotlib" in out.stderr and "Traceback" not in out.stderr
    out = _pendctl("design", "--config", str(CONFIG), "--plot", "/nonexistent-dir/x.png")
    assert out.returncode == 2 and "--plot" in out.stderr and out.stderr.count("\n") == 1
