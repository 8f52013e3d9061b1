"""Linearisation (A.3)/(A.4) about the upright equilibrium, derived from (A.1), (A.2), (1), (2).

The paper's printed (A.3) has a stray sixth entry in its first row; this is the
derivation instead, generalised to a pendulum inertia J about its centre of
gravity (J = 0 gives the paper's matrix exactly).
"""

from __future__ import annotations

import numpy as np

from pendctl.model.params import PlantParams


def linearise(p: PlantParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (A, B, C) with x = [q1, q1', q2, q2', dp], u = V - null, y = [q1, q2, dp]."""
    m11 = p.m1 + p.m2
    m22 = p.m2 * p.L**2 + p.J
    m12 = p.m2 * p.L  # magnitude of the coupling term -m2 L cos(q2) at q2 = 0
    det = m11 * m22 - m12**2
    # q1'' = (m22 (F - b q1') + m12 * m2 L g q2) / det, q2'' = (m12 (F - b q1') + m11 m2 L g q2) / det
    grav = p.m2 * p.L * p.g
    A = np.zeros((5, 5))
    A[0, 1] = 1.0
    A[1, 1] = -m22 * p.b / det
    A[1, 2] = m12 * grav / det
    A[1, 4] = m22 * p.A / det
    A[2, 3] = 1.0
    A[3, 1] = -m12 * p.b / det
    A[3, 2] = m11 * grav / det
    A[3, 4] = m12 * p.A / det
    A[4, 4] = -1.0 / p.tau
    B = np.zeros((5, 1))
    B[4, 0] = p.K / p.tau
    C = np.zeros((3, 5))
    C[0, 0] = C[1, 2] = C[2, 4] = 1.0
    return A, B, C


# the pneumatic drive's states, in PneumaticPlant.derivative's order without the friction z
PNEUMATIC_STATES = ("q1", "q1'", "q2", "q2'", "pA", "pB", "spool", "spool'")
_PN_INDEX = (0, 1, 2, 3, 5, 6, 7, 8)  # of derivative()'s [q1, v1, q2, w2, z, pA, pB, x, x']
_PN_STEP = (1e-6, 1e-6, 1e-7, 1e-6, 0.0, 1.0, 1.0, 1e-6, 1e-3)  # central-difference steps, SI


def linearise_pneumatic(plant, q1: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of a :class:`~pendctl.model.pneumatic.PneumaticPlant` about rest at the null:
    slider at q1, pendulum upright, both chambers at the null pressure, spool centred.

    x = PNEUMATIC_STATES (absolute chamber pressures), u = V - null, y = [q1, q2, pA - pB]: the
    small-signal truth the controller meets on that drive (central differences of its own
    right-hand side; build the plant with friction off, stick friction has no linearisation).
    """
    p0 = plant.null_pressure + plant.pneumatic.atmosphere
    s0 = np.array([q1, 0.0, 0.0, 0.0, 0.0, p0, p0, 0.0, 0.0])
    n = len(_PN_INDEX)
    A, B = np.zeros((n, n)), np.zeros((n, 1))
    idx = list(_PN_INDEX)

    def f(s: np.ndarray, u: float) -> np.ndarray:
        return np.asarray(plant.derivative(tuple(s), u))[idx]

    for j, i in enumerate(_PN_INDEX):
        h = _PN_STEP[i]
        sp, sm = s0.copy(), s0.copy()
        sp[i] += h
        sm[i] -= h
        A[:, j] = (f(sp, 0.0) - f(sm, 0.0)) / (2.0 * h)
    du = 1e-4  # [V], well inside the flow curve's first segment (+-0.2 V)
    B[:, 0] = (f(s0, du) - f(s0, -du)) / (2.0 * du)
    C = np.zeros((3, n))
    C[0, 0] = C[1, 2] = 1.0
    C[2, 4], C[2, 5] = 1.0, -1.0
    return A, B, C
