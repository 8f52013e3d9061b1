"""The plant: linearisation against the derivation and a finite-difference Jacobian."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pendctl.model import Plant, PlantParams, linearise
from tests.conftest import load


def params(*overrides):
    return PlantParams.from_config(load("plant.friction.model=none", *overrides))


def jacobian(p: PlantParams, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Central differences of the nonlinear right-hand side at upright rest, u = 0."""
    plant = Plant(p)

    def f(x, u):
        _, v1, q2, w2, dp = x
        d = plant.derivative(q2, v1, w2, dp, 0.0, u)
        return np.array(d[:5])

    x0 = np.zeros(5)
    A = np.zeros((5, 5))
    for j in range(5):
        h = eps * (1e5 if j == 4 else 1.0)  # dp is in pascals
        e = np.zeros(5)
        e[j] = h
        A[:, j] = (f(x0 + e, 0.0) - f(x0 - e, 0.0)) / (2 * h)
    B = ((f(x0, eps) - f(x0, -eps)) / (2 * eps)).reshape(5, 1)
    return A, B


def test_linearisation_matches_the_derivation_in_hardware_md():
    p = params()
    A, B, C = linearise(p)
    m1, m2, L, b, g, area, tau, K = p.m1, p.m2, p.L, p.b, p.g, p.A, p.tau, p.K
    expected = np.array([
        [0, 1, 0, 0, 0],
        [0, -b / m1, m2 * g / m1, 0, area / m1],
        [0, 0, 0, 1, 0],
        [0, -b / (m1 * L), g * (m1 + m2) / (m1 * L), 0, area / (m1 * L)],
        [0, 0, 0, 0, -1 / tau],
    ])
    np.testing.assert_allclose(A, expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(B.ravel(), [0, 0, 0, 0, K / tau])
    np.testing.assert_array_equal(C, [[1, 0, 0, 0, 0], [0, 0, 1, 0, 0], [0, 0, 0, 0, 1]])


def test_open_loop_poles_are_the_papers():
    A, _, _ = linearise(params())
    poles = np.sort(np.linalg.eigvals(A).real)
    np.testing.assert_allclose(poles, [-43.4, -8.33, -7.35, 0.0, 7.40], atol=0.02)


@pytest.mark.parametrize("inertia", [0.0, 4e-4])
def test_linearisation_matches_finite_difference_jacobian(inertia):
    p = params(f"plant.J={inertia}")
    A, B, _ = linearise(p)
    A_fd, B_fd = jacobian(p)
    np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(m1=st.floats(0.5, 5), m2=st.floats(0.01, 0.5), L=st.floats(0.05, 1.0), b=st.floats(0, 200))
@pytest.mark.slow
def test_linearisation_matches_jacobian_for_any_plausible_plant(m1, m2, L, b):
    p = params(f"plant.m1={m1}", f"plant.m2={m2}", f"plant.L={L}", f"plant.b={b}")
    A, _, _ = linearise(p)
    A_fd, _ = jacobian(p)
    np.testing.assert_allclose(A, A_fd, rtol=1e-5, atol=1e-7)


def test_upright_rest_is_an_equilibrium_and_the_valve_null_holds_it():
    plant = Plant(PlantParams.from_config(load()))
    plant.advance(2.0, 5.0)
    assert plant.state() == (0.0, 0.0, 0.0, 0.0, 0.0)


def test_zero_volts_is_full_flow_not_safe():
    """0 V drives dp to -5 V * K: the reason every stop writes the null instead."""
    p = PlantParams.from_config(load())
    plant = Plant(p)
    plant.advance(1.0, 0.0)
    assert plant.dp == pytest.approx(-5.0 * p.K * (1 - math.exp(-1.0 / p.tau)), rel=1e-6)


def test_command_is_clamped_to_the_valve_range():
    plant = Plant(PlantParams.from_config(load("plant.friction.model=none")))
    assert plant.valve_input(25.0) == pytest.approx(5.0)
    assert plant.valve_input(-3.0) == pytest.approx(-5.0)


def test_stick_friction_holds_below_breakaway_and_slides_above():
    p = PlantParams.from_config(load("plant.friction.coulomb=5", "plant.friction.static=8",
                                     "plant.m2=1e-6"))  # a negligible pendulum
    # a force below breakaway: dp with dp*A = 6 N < Fs = 8 N, held by the matching command
    def held(force):
        dp = force / p.A
        return dp, p.null_voltage + dp / p.K  # K u = dp: the valve lag keeps dp constant

    plant = Plant(p)
    dp, volts = held(6.0)
    plant.set_state((0, 0, 0, 0, dp))
    plant.advance(0.5, volts)
    assert abs(plant.q1) < 1e-4  # stuck: moved only the bristle deflection
    plant2 = Plant(p)
    dp, volts = held(12.0)  # 12 N > 8 N breakaway
    plant2.set_state((0, 0, 0, 0, dp))
    plant2.advance(0.5, volts)
    assert plant2.q1 > 1e-3  # it slides
    # terminal velocity where F = Fc + b v
    assert plant2.v1 == pytest.approx((12.0 - 5.0) / p.b, rel=0.02)


def test_stiff_friction_substeps_keep_the_stuck_mode_stable():
    p = PlantParams.from_config(load("plant.friction.stiffness=1e7"))
    plant = Plant(p, max_step=1e-3)
    assert plant.max_step * math.sqrt(1e7 / (p.m1 + p.m2)) <= 0.25 + 1e-12
    plant.set_state((0, 0.01, 0, 0, 0))
    plant.advance(1.0, 5.0)
    assert all(math.isfinite(v) for v in plant.state())
    assert abs(plant.v1) < 1e-3


def test_end_caps_stop_the_slider():
    p = PlantParams.from_config(load("plant.friction.model=none"))
    plant = Plant(p)
    plant.set_state((0.2, 2.0, 0, 0, 0))
    plant.advance(0.5, 5.0)
    assert plant.q1 <= p.stroke / 2 + 1e-12
