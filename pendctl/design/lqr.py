"""LQR design on the linearised 5-state model, with scipy's Riccati solvers.

Shapes are checked with the matrix named in the error (python-control's habit),
so a wrong Q from a config or a notebook fails with a clear message.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg

from pendctl.config import GAIN_UNITS, STATE_NAMES, Config
from pendctl.model import PlantParams, linearise


class DesignError(ValueError):
    """The weights or the model give no usable design (e.g. a non-stabilisable pair)."""


def _check(name: str, m: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    m = np.atleast_2d(np.asarray(m, dtype=float))
    if m.shape != shape:
        raise DesignError(f"{name}: got shape {m.shape}, expected {shape}")
    if not np.all(np.isfinite(m)):
        raise DesignError(f"{name}: got a non-finite entry")
    return m


def controllability(A: np.ndarray, B: np.ndarray, scale: np.ndarray | None = None) -> dict:
    """Rank and condition number of [B AB ... A^(n-1)B], optionally in scaled states."""
    n = A.shape[0]
    if scale is not None:
        T = np.diag(1.0 / np.asarray(scale, dtype=float))
        A, B = T @ A @ np.linalg.inv(T), T @ B
    blocks = [B]
    for _ in range(n - 1):
        blocks.append(A @ blocks[-1])
    ctrb = np.hstack(blocks)
    sv = np.linalg.svd(ctrb, compute_uv=False)
    tol = max(ctrb.shape) * np.finfo(float).eps * sv[0]
    rank = int(np.sum(sv > tol))
    return {"rank": rank, "condition": float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")}


def continuous_lqr(A, B, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """K (1x5) and the Riccati solution S for u = -K x minimising ∫ x'Qx + u'Ru."""
    n = A.shape[0]
    A = _check("A", A, (n, n))
    B = _check("B", B, (n, 1))
    Q = _check("Q", Q, (n, n))
    R = _check("R", R, (1, 1))
    try:
        S = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"continuous Riccati equation has no stabilising solution: {exc}") from None
    return np.linalg.solve(R, B.T @ S), S


def discretise(A, B, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation at period T (the D/A holds the command).

    The matrix exponential of [[A, B], [0, 0]] T, exactly what
    ``scipy.signal.cont2discrete(..., "zoh")`` computes (a test checks they agree);
    importing scipy.signal costs the daemon about 50 MB of resident memory.
    """
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M * T)
    return E[:n, :n], E[:n, n:]


def discrete_lqr(Ad, Bd, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """K (1x5) and P for u[k] = -K x[k] minimising Σ x'Qx + u'Ru."""
    n = Ad.shape[0]
    Ad = _check("Ad", Ad, (n, n))
    Bd = _check("Bd", Bd, (n, 1))
    Q = _check("Q", Q, (n, n))
    R = _check("R", R, (1, 1))
    try:
        P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"discrete Riccati equation has no stabilising solution: {exc}") from None
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    return K, P


@dataclass
class DesignReport:
    """Everything `pendctl design` prints; also the gain the controller runs."""

    rate_hz: float
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Ad: np.ndarray
    Bd: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    K: np.ndarray  # the gain in use, 1x5, u = -K (x - x_ref)
    K_continuous: np.ndarray | None
    source: str  # "lqr", "explicit", "pd"
    poles_open: np.ndarray
    poles_closed: np.ndarray  # discrete, z-plane
    controllable: dict = field(default_factory=dict)

    @property
    def poles_closed_continuous(self) -> np.ndarray:
        """ln z / T: the continuous-time equivalents of the discrete closed-loop poles."""
        return np.log(self.poles_closed.astype(complex)) * self.rate_hz

    @property
    def stable(self) -> bool:
        return bool(np.all(np.abs(self.poles_closed) < 1.0))

    def to_json(self) -> dict[str, Any]:
        def cplx(v: np.ndarray) -> list:
            return [[float(z.real), float(z.imag)] for z in np.asarray(v, dtype=complex)]

        return {
            "rate_hz": self.rate_hz,
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "C": self.C.tolist(),
            "Ad": self.Ad.tolist(),
            "Bd": self.Bd.tolist(),
            "Q": self.Q.tolist(),
            "R": self.R.tolist(),
            "K": self.K.ravel().tolist(),
            "K_units": list(GAIN_UNITS),
            "K_continuous": None if self.K_continuous is None else self.K_continuous.ravel().tolist(),
            "gain_source": self.source,
            "states": list(STATE_NAMES),
            "poles_open": cplx(self.poles_open),
            "poles_closed": cplx(self.poles_closed),
            "poles_closed_continuous": cplx(self.poles_closed_continuous),
            "stable": self.stable,
            "controllable": self.controllable,
        }


def design(cfg: Config) -> DesignReport:
    """The gain the controller will run, and the analysis around it."""
    params = PlantParams.from_config(cfg)
    A, B, C = linearise(params)
    ctl = cfg.controller
    T = 1.0 / ctl.rate_hz
    Ad, Bd = discretise(A, B, T)
    Q, R = ctl.lqr.q_matrix(), ctl.lqr.r_matrix()
    ctrb = controllability(A, B)
    ctrb_scaled = controllability(A, B, scale=ctl.lqr.state_max)
    K_c = None
    if ctl.gain is not None:
        K, source = np.array([ctl.gain], dtype=float), "explicit"
    elif ctl.kind == "pd":
        K, source = np.array([[0.0, 0.0, ctl.pd.kp, ctl.pd.kd, 0.0]]), "pd"
    else:
        K, _ = discrete_lqr(Ad, Bd, Q, R)
        K_c, _ = continuous_lqr(A, B, Q, R)
        source = "lqr"
    return DesignReport(
        rate_hz=ctl.rate_hz, A=A, B=B, C=C, Ad=Ad, Bd=Bd, Q=Q, R=R, K=K, K_continuous=K_c,
        source=source,
        poles_open=np.linalg.eigvals(A),
        poles_closed=np.linalg.eigvals(Ad - Bd @ K),
        controllable={
            "rank": ctrb["rank"],
            "condition": ctrb["condition"],
            "condition_scaled": ctrb_scaled["condition"],
            "controllable": ctrb["rank"] == A.shape[0],
        },
    )
