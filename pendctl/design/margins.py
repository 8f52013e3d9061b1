"""Stability margins of the discrete loop as it runs, broken at the plant input. Pure.

The controller is what :class:`~pendctl.control.cycle.ControlCycle` runs: the
estimator (steady-state Kalman current estimator, or filtered derivatives) and
u = -K x. The Kalman estimator is fed the *commanded* u of the previous cycle,
so a gain or a delay inserted at the plant input (the valve) is not seen by it:
the loop L(z) = C_ctrl(z) P(z) is broken between the command and the plant.
With full state measured, L(z) = K (zI - Ad)^-1 Bd.

Margins come from a dense, adaptive frequency response on the state-space
matrices (python-control's discrete margins are wrong on this loop, see
docs/hardware.md "Stability-margin conventions"), and are checked independently by
closed-loop eigenvalues: the gains at which they leave the unit circle
(:func:`eigen_gain_margins`) and the smallest added input delay, whole samples
or fractional through the ZOH with a fractional input delay (the modified-z
state model: Franklin, Powell & Workman, Digital Control of Dynamic Systems, 2nd ed.
1990, pp. 56-61) (:func:`eigen_delay_margin`).

The open-loop plant is unstable, so the loop is conditionally stable: a lower
gain margin below 1 and an upper one above it. Linear analysis only: the valve's
clipping and D/A steps, friction and the friction feed-forward are left out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import scipy.optimize

from pendctl.config import Config
from pendctl.design.kalman import kalman_gain
from pendctl.model import PlantParams


@dataclass(frozen=True)
class StateSpace:
    """x+ = A x + B u, y = C x + D u (discrete) or x' = A x + B u (continuous, period None)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    period: float | None  # sample period [s]; None = continuous time

    def response(self, w: np.ndarray) -> np.ndarray:
        """SISO frequency response at w [rad/s]: z = exp(j w T), or s = j w."""
        w = np.atleast_1d(np.asarray(w, dtype=float))
        pts = np.exp(1j * w * self.period) if self.period is not None else 1j * w
        n = self.A.shape[0]
        lhs = pts[:, None, None] * np.eye(n) - self.A
        x = np.linalg.solve(lhs, np.broadcast_to(self.B.astype(complex), (w.size, n, 1)))
        return (self.C @ x)[:, 0, 0] + self.D[0, 0]


# ---------------------------------------------------------------- the loop as it runs
def plant_model(report) -> StateSpace:
    """The ZOH plant the controller was designed on: u -> y = [q1, q2, dp]."""
    return StateSpace(report.Ad, report.Bd, report.C, np.zeros((3, 1)), 1.0 / report.rate_hz)


def controller_model(cfg: Config, report) -> StateSpace:
    """y[k] -> K x_hat[k], the negated command (so that u = -output), as ControlCycle runs it.

    Kalman: x_hat[k] = (I - M C)(Ad x_hat[k-1] + Bd u[k-1]) + M y[k] with u[k-1] = -K x_hat[k-1]
    (the commanded u); state s[k] = x_hat[k-1]. Filtered derivative: optional low-pass per
    channel, then v[k] = b v[k-1] + (1 - b)(y_f[k] - y_f[k-1]) / T on q1 and q2.
    """
    T = 1.0 / cfg.controller.rate_hz
    K = np.atleast_2d(report.K)
    est = cfg.estimator
    if est.kind == "kalman":
        M = kalman_gain(report.Ad, report.Bd, report.C, est, T, PlantParams.from_config(cfg))
        n = report.Ad.shape[0]
        phi = (np.eye(n) - M @ report.C) @ (report.Ad - report.Bd @ K)
        Ax, Bx, Cx, Dx = phi, M, phi, M
    else:
        a = 0.0 if est.lowpass_hz is None else math.exp(-2 * math.pi * est.lowpass_hz * T)
        b = math.exp(-2 * math.pi * est.derivative_cutoff_hz * T)
        c = (1 - b) * (1 - a) / T
        # states: f0..f2 = y_f[k-1] per channel, w0, w1 = v[k-1] for q1, q2
        Ax, Bx = np.zeros((5, 5)), np.zeros((5, 3))
        Cx, Dx = np.zeros((5, 5)), np.zeros((5, 3))
        for ch in range(3):  # y_f[k] = a f + (1 - a) y
            Ax[ch, ch], Bx[ch, ch] = a, 1 - a
        for j, (ch, row) in enumerate(((0, 1), (1, 3))):  # v = b w + c (y - f)
            Ax[3 + j, 3 + j], Ax[3 + j, ch], Bx[3 + j, ch] = b, -c, c
            Cx[row] = Ax[3 + j]
            Dx[row] = Bx[3 + j]
        for ch, row in ((0, 0), (1, 2), (2, 4)):
            Cx[row], Dx[row] = Ax[ch], Bx[ch]
    return StateSpace(Ax, Bx, K @ Cx, K @ Dx, T)


def series(ctrl: StateSpace, plant: StateSpace) -> StateSpace:
    """L = ctrl o plant: the loop broken at the plant input (plant strictly proper)."""
    n, m = plant.A.shape[0], ctrl.A.shape[0]
    A = np.block([[plant.A, np.zeros((n, m))], [ctrl.B @ plant.C, ctrl.A]])
    B = np.vstack([plant.B, np.zeros((m, 1))])
    C = np.hstack([ctrl.D @ plant.C, ctrl.C])
    return StateSpace(A, B, C, np.zeros((1, 1)), plant.period)


def loop_as_run(cfg: Config, report) -> StateSpace:
    return series(controller_model(cfg, report), plant_model(report))


def loop_full_state(report) -> StateSpace:
    return StateSpace(report.Ad, report.Bd, np.atleast_2d(report.K), np.zeros((1, 1)),
                      1.0 / report.rate_hz)


def closed_loop_matrix(loop: StateSpace, gain: float = 1.0) -> np.ndarray:
    """u = -gain L u: the closed loop with the plant input scaled by gain."""
    return loop.A - gain * loop.B @ loop.C


def closed_loop_poles(loop: StateSpace, gain: float = 1.0) -> np.ndarray:
    return np.linalg.eigvals(closed_loop_matrix(loop, gain))


def _spectral_radius(A: np.ndarray) -> float:
    return float(np.abs(np.linalg.eigvals(A)).max())


def _stable(loop: StateSpace, A: np.ndarray) -> bool:
    ev = np.linalg.eigvals(A)
    return bool(np.abs(ev).max() < 1.0) if loop.period is not None else bool(ev.real.max() < 0.0)


# ---------------------------------------------------------------- frequency response
@dataclass
class Margins:
    """Classical margins of one loop, from its frequency response. None where none exists."""

    stable: bool  # the closed loop at gain 1
    gain_lower: float | None  # the loop holds for gains in (gain_lower, gain_upper)
    gain_upper: float | None  # None: no upper limit
    phase_deg: float | None  # the smallest |phase margin| over the gain crossovers
    crossover_rad_s: float | None  # where it occurs
    delay_s: float | None  # the smallest added input delay that destabilises (phase lag w tau)
    modulus: float  # min |1 + L| over the frequency axis
    modulus_rad_s: float  # where
    crossovers: list[dict[str, float]]  # every gain crossover: w, phase margin, delay
    period: float | None
    w: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # the grid [rad/s]
    response: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, complex))  # L there

    @staticmethod
    def db(g: float | None) -> float | None:
        return None if g is None else 20.0 * math.log10(g)

    @property
    def delay_samples(self) -> float | None:
        if self.delay_s is None or self.period is None:
            return None
        return self.delay_s / self.period

    def to_json(self) -> dict[str, Any]:
        hz = None if self.crossover_rad_s is None else self.crossover_rad_s / (2 * math.pi)
        return {
            "stable": self.stable,
            "gain_lower": self.gain_lower,
            "gain_lower_db": self.db(self.gain_lower),
            "gain_upper": self.gain_upper,
            "gain_upper_db": self.db(self.gain_upper),
            "phase_deg": self.phase_deg,
            "crossover_rad_s": self.crossover_rad_s,
            "crossover_hz": hz,
            "delay_s": self.delay_s,
            "delay_samples": self.delay_samples,
            "modulus": self.modulus,
            "peak_sensitivity": 1.0 / self.modulus if self.modulus > 0 else None,
            "modulus_rad_s": self.modulus_rad_s,
            "crossovers": self.crossovers,
        }


def frequency_grid(loop: StateSpace, points: int = 4000, max_points: int = 60000,
                   max_phase_step_deg: float = 2.0,
                   max_db_step: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Log-spaced w up to Nyquist (or 1e4 rad/s continuous), bisected where L moves too far.

    An interval is split while the phase of L or its magnitude [dB] changes by more than
    the step limits between its ends, so a sharp resonance between two points is not missed.
    """
    w_hi = math.pi / loop.period if loop.period is not None else 1.0e4
    w = np.geomspace(1e-3, w_hi, points)
    L = loop.response(w)
    while w.size < max_points:
        dphase = np.abs(np.angle(L[1:] / L[:-1], deg=True))
        ddb = np.abs(np.diff(20 * np.log10(np.abs(L) + 1e-300)))
        split = np.nonzero((dphase > max_phase_step_deg) | (ddb > max_db_step))[0]
        if split.size == 0:
            break
        mid = np.sqrt(w[split] * w[split + 1])
        Lm = loop.response(mid)
        w = np.insert(w, split + 1, mid)
        L = np.insert(L, split + 1, Lm)
    return w, L


def _roots(f, w: np.ndarray, values: np.ndarray) -> list[float]:
    """Every sign change of values on the grid, refined on f by Brent's method."""
    out = []
    for i in np.nonzero(np.sign(values[:-1]) * np.sign(values[1:]) < 0)[0]:
        out.append(scipy.optimize.brentq(f, w[i], w[i + 1], xtol=1e-12, rtol=1e-12))
    return out


def frequency_margins(loop: StateSpace) -> Margins:
    """Gain, phase, delay and modulus margins from L's frequency response (negative feedback)."""
    stable = _stable(loop, closed_loop_matrix(loop))
    w, L = frequency_grid(loop)

    def resp(x: float) -> complex:
        return complex(loop.response(np.array([x]))[0])

    # phase crossovers: L real and negative -> the gain -1/L puts a closed-loop pole on the boundary
    cross_gains = [-1.0 / resp(x).real for x in _roots(lambda x: resp(x).imag, w, L.imag)
                   if resp(x).real < 0]
    if loop.period is not None:  # z = -1 (Nyquist) and z = 1 are real points of a discrete L
        n, poles = loop.A.shape[0], np.linalg.eigvals(loop.A)
        for ze in (-1.0, 1.0):
            if np.abs(poles - ze).min() > 1e-9:  # not a pole there (the slider's integrator is at z = 1)
                Le = (loop.C @ np.linalg.solve(ze * np.eye(n) - loop.A, loop.B))[0, 0] + loop.D[0, 0]
                if Le < 0:
                    cross_gains.append(-1.0 / Le)
    lower = max((g for g in cross_gains if g < 1.0), default=None)
    upper = min((g for g in cross_gains if g > 1.0), default=None)

    # gain crossovers: |L| = 1
    crossovers = []
    for x in _roots(lambda x: abs(resp(x)) - 1.0, w, np.abs(L) - 1.0):
        phi = math.remainder(np.angle(resp(x)) + math.pi, 2 * math.pi)  # in (-pi, pi]
        lag = phi % (2 * math.pi)  # phase lag that a delay must add to reach -1
        crossovers.append({"rad_s": x, "hz": x / (2 * math.pi), "phase_deg": math.degrees(phi),
                           "delay_s": lag / x})
    pm = min(crossovers, key=lambda c: abs(c["phase_deg"]), default=None)
    dm = min((c["delay_s"] for c in crossovers), default=None)

    # modulus margin: refine each grid minimum of |1 + L|
    d = np.abs(1.0 + L)
    best_w, best = float(w[np.argmin(d)]), float(d.min())
    for i in np.nonzero((d[1:-1] <= d[:-2]) & (d[1:-1] <= d[2:]))[0] + 1:
        res = scipy.optimize.minimize_scalar(lambda x: abs(1.0 + resp(x)), bounds=(w[i - 1], w[i + 1]),
                                             method="bounded", options={"xatol": 1e-10 * w[i]})
        if res.fun < best:
            best_w, best = float(res.x), float(res.fun)
    if not stable:
        lower = upper = None
    return Margins(
        stable=stable, gain_lower=lower, gain_upper=upper,
        phase_deg=None if pm is None or not stable else pm["phase_deg"],
        crossover_rad_s=None if pm is None or not stable else pm["rad_s"],
        delay_s=dm if stable else None,
        modulus=best, modulus_rad_s=best_w, crossovers=crossovers, period=loop.period,
        w=w, response=L,
    )


# ---------------------------------------------------------------- eigenvalue checks
def _first_unstable(stable_at, grid: np.ndarray, tol: float) -> float | None:
    """The first grid point where stable_at is False, bisected back to the boundary."""
    prev = grid[0]
    for x in grid[1:]:
        if not stable_at(x):
            lo, hi = prev, x
            while abs(hi - lo) > tol * max(abs(hi), 1e-300):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if stable_at(mid) else (lo, mid)
            return 0.5 * (lo + hi)
        prev = x
    return None


def eigen_gain_margins(loop: StateSpace, g_min: float = 1e-4,
                       g_max: float = 1e4) -> tuple[float | None, float | None]:
    """Gains below and above 1 at which a closed-loop eigenvalue crosses the boundary."""
    def stable_at(g: float) -> bool:
        return _stable(loop, closed_loop_matrix(loop, g))

    up = _first_unstable(stable_at, np.geomspace(1.0, g_max, 2000), 1e-10)
    down = _first_unstable(stable_at, np.geomspace(1.0, g_min, 2000), 1e-10)
    return down, up


def delayed_closed_loop(plant_c: tuple[np.ndarray, np.ndarray], C: np.ndarray, ctrl: StateSpace,
                        period: float, delay_s: float, gain: float = 1.0) -> np.ndarray:
    """Closed loop with the plant input delayed by delay_s (any, not only whole samples).

    The continuous plant x' = A x + B u(t - tau), tau = d T + theta, sampled with a ZOH:
    x[k+1] = Ad x[k] + G0 v[k-d] + G1 v[k-d-1], G0 = int_0^(T-theta) e^(As) ds B,
    G1 = e^(A(T-theta)) int_0^theta e^(As) ds B; v[k] the command. The state carries the
    commands v[k-1] .. v[k-d-1]; the estimator still sees v[k] undelayed, as it runs.
    """
    A, B = plant_c
    n, m = A.shape[0], ctrl.A.shape[0]
    d = math.floor(delay_s / period + 1e-12)
    theta = max(0.0, delay_s - d * period)

    def zoh(h: float) -> tuple[np.ndarray, np.ndarray]:
        E = np.zeros((n + 1, n + 1))
        E[:n, :n], E[:n, n:] = A, B
        F = scipy.linalg.expm(E * h)
        return F[:n, :n], F[:n, n:]

    Ad, _ = zoh(period)
    Phi_rest, G0 = zoh(period - theta)
    _, Gth = zoh(theta)
    G1 = Phi_rest @ Gth
    D = d + 1  # delay-line length: v[k-1] .. v[k-D]
    N = n + m + D
    # command row: v[k] = -gain (ctrl.D C x + ctrl.C s)
    vrow = np.zeros((1, N))
    vrow[0, :n] = -gain * (ctrl.D @ C)[0]
    vrow[0, n:n + m] = -gain * ctrl.C[0]

    def v_at(j: int) -> np.ndarray:  # row giving v[k-j] in terms of the state
        if j == 0:
            return vrow
        r = np.zeros((1, N))
        r[0, n + m + j - 1] = 1.0
        return r

    Acl = np.zeros((N, N))
    Acl[:n, :n] = Ad
    Acl[:n] += G0 @ v_at(d) + G1 @ v_at(d + 1)
    Acl[n:n + m, :n] = ctrl.B @ C
    Acl[n:n + m, n:n + m] = ctrl.A
    Acl[n + m] = vrow[0]  # v[k-1] at the next step is v[k]
    for j in range(1, D):
        Acl[n + m + j, n + m + j - 1] = 1.0
    return Acl


def eigen_delay_margin(plant_c: tuple[np.ndarray, np.ndarray], C: np.ndarray, ctrl: StateSpace,
                       period: float, max_delay_s: float = 0.5, step_samples: float = 0.125,
                       base_delay_s: float = 0.0) -> float | None:
    """The smallest input delay [s], added to base_delay_s (a plant's own), at which a
    closed-loop eigenvalue leaves the unit circle."""
    def stable_at(tau: float) -> bool:
        return _spectral_radius(delayed_closed_loop(plant_c, C, ctrl, period, base_delay_s + tau)) < 1.0

    grid = np.arange(0.0, max_delay_s + 1e-12, step_samples * period)
    return _first_unstable(stable_at, grid, 1e-9)


def eigen_delay_samples(plant_c, C, ctrl: StateSpace, period: float, max_samples: int = 100,
                        base_delay_s: float = 0.0) -> int | None:
    """The fewest whole samples of input delay, added to base_delay_s, that make the closed loop unstable."""
    for d in range(max_samples + 1):
        if _spectral_radius(delayed_closed_loop(plant_c, C, ctrl, period, base_delay_s + d * period)) >= 1.0:
            return d
    return None


def full_state_controller(report) -> StateSpace:
    """u = -K x with every state measured, as a static 'controller' on y = x."""
    K = np.atleast_2d(report.K)
    return StateSpace(np.zeros((0, 0)), np.zeros((0, 5)), np.zeros((1, 0)), K, 1.0 / report.rate_hz)


# ---------------------------------------------------------------- the report
@dataclass
class MarginReport:
    """Margins of the loop as run and of full-state feedback, each with its eigenvalue check."""

    estimator: str
    loop: Margins
    full_state: Margins
    checks: dict[str, dict[str, Any]]

    def to_json(self) -> dict[str, Any]:
        return {"estimator": self.estimator,
                "loop_as_run": {**self.loop.to_json(), "eigen_check": self.checks["loop_as_run"]},
                "full_state": {**self.full_state.to_json(), "eigen_check": self.checks["full_state"]}}


def eigen_check(m: Margins, loop: StateSpace, ctrl: StateSpace, C: np.ndarray,
                plant_c: tuple[np.ndarray, np.ndarray], period: float,
                base_delay_s: float = 0.0) -> dict[str, Any]:
    """The same margins from closed-loop eigenvalues (ctrl fed y = C x of the continuous plant_c,
    whose input is already delayed by base_delay_s), and whether they agree."""
    T = period
    lo = up = tau = d = None
    if m.stable:
        lo, up = eigen_gain_margins(loop)
        tau = eigen_delay_margin(plant_c, C, ctrl, T, base_delay_s=base_delay_s)
        d = eigen_delay_samples(plant_c, C, ctrl, T, base_delay_s=base_delay_s)

    def close(a, b, rel=1e-4) -> bool:
        return (a is None and b is None) or (a is not None and b is not None and abs(a - b) <= rel * abs(b))

    agree = m.stable and close(m.gain_lower, lo) and close(m.gain_upper, up) and (
        (m.delay_s is None and d is None)
        or (m.delay_s is not None and tau is not None and d is not None
            and abs(m.delay_s - tau) <= T and math.floor(m.delay_s / T) + 1 == d))
    return {"gain_lower": lo, "gain_upper": up, "delay_s": tau, "unstable_at_samples": d,
            "agree": bool(agree)}


def _check(m: Margins, loop: StateSpace, ctrl: StateSpace, C: np.ndarray, report) -> dict[str, Any]:
    """eigen_check on the design model the report holds."""
    return eigen_check(m, loop, ctrl, C, (report.A, report.B), 1.0 / report.rate_hz)


def margins(cfg: Config, report) -> MarginReport:
    """Margins of the loop the controller runs (estimator in it) and of full-state feedback."""
    ctrl = controller_model(cfg, report)
    run = loop_as_run(cfg, report)
    fs = loop_full_state(report)
    m_run, m_fs = frequency_margins(run), frequency_margins(fs)
    checks = {"loop_as_run": _check(m_run, run, ctrl, report.C, report),
              "full_state": _check(m_fs, fs, full_state_controller(report), np.eye(report.Ad.shape[0]),
                                   report)}
    return MarginReport(estimator=cfg.estimator.kind, loop=m_run, full_state=m_fs, checks=checks)
