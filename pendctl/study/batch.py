"""The batch path: many cases of one study advanced in lock step with numpy, equal to the one path.

The one control path runs a case at ~100x real time per core at 1 kHz: Python floats,
a few hundred operations a period. A sweep runs hundreds of cases that differ only in
their numbers, so this module runs them side by side: every float of the one path
(:func:`pendctl.simulate.simulate` -> :class:`~pendctl.runner.CycleRunner` ->
:class:`~drivers.sim.rig.SimRig` and :class:`~pendctl.control.cycle.ControlCycle`) is
an array over cases here, computed by the SAME IEEE operations in the SAME order, so
the result is the one path's to the last bit, not merely close: a sensor's 12-bit
quantisation or a friction stick/slip decision that flipped on a rounding difference
would send a case elsewhere. tests/test_sweep.py proves it on random cases.

What it mirrors, and nothing else (:func:`unsupported` says why a case is not):

- the rig: ``rig.drive: first_order`` (the paper's (1)) with stick friction or none, the
  end caps and the angle stop, ``rig.delay_s`` (the hold split where a delayed command
  arrives), the spool lag ``rig.spool_cutoff_hz``, the rig's own sensor scale, offset and
  noise (numpy's default_rng drawn in the rig's blocks of 4096), the 12-bit A/D;
- the controller: the template cycle's sensor map, Kalman or filtered-derivative
  estimator (with its low-pass), plain state feedback with its ``controller.output_limit``
  (``controller.friction_compensation.kind:
  none``; a compensator's cases run on the one path), the D/A quantised valve, and the supervisor:
  sensor rails (a trip while RUNNING or on a pressure channel, "not armable" on the slider
  or angle in IDLE), non-finite estimate, pressures, stroke and angle, the valve's
  rail-to-rail swings, the capture window, the latched fault (lock step is never late: no
  latency or overrun trip);
- :func:`~pendctl.simulate.simulate`'s loop: the first read without an advance, rows
  recorded after the write, a flick applied after the row once the rig's clock reached it.

The pneumatic drive is not mirrored: those cases run on the one path. Where a case
meets something the batch does not mirror at run time (a non-finite sensor value, two
delayed commands arriving in one period), it is rerun on the one path.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.sim.rig import EVENT_TOL_S, SimRig
from pendctl.config import Config
from pendctl.control.cycle import POSE, ControlCycle
from pendctl.control.estimator import KalmanEstimator
from pendctl.model import Plant
from pendctl.simulate import SimResult
from pendctl.study.cases import Study, case_config, figures, run_case
from pendctl.study.space import Case
from pendctl.telemetry import COLUMNS, STATE_CODES

BLOCK = 4096  # the rig's unit normals per draw (drivers/sim/rig.py SimRig.volts)
IDLE, RUNNING, FAULT = STATE_CODES["IDLE"], STATE_CODES["RUNNING"], STATE_CODES["FAULT"]
TRIP_REASONS = ("sensor_rail", "non_finite", "pressure", "stroke", "angle", "valve_chatter")
FLICK_TOL_S = 1e-12  # simulate(): a flick is due when t + this has reached it
COL = {name: i for i, name in enumerate(COLUMNS)}
MIN_GROUP = 24  # fewer cases of one structure than this run faster on the one path
Report = Callable[[float], None]  # told the cases done so far


def unsupported(cfg: Config, rig: SimRig) -> str:
    """Why the batch cannot run this case ('' when it can)."""
    if cfg.rig.drive != "first_order" or type(rig.plant) is not Plant:
        return f"rig.drive {cfg.rig.drive}: the batch path mirrors the first-order drive only"
    if rig.broken:
        return "a broken sensor wire"
    kind = cfg.controller.friction_compensation.kind
    if kind != "none":
        return (f"controller.friction_compensation.kind {kind}: the batch path mirrors plain state "
                "feedback only")
    if cfg.controller.governor.enabled:
        return "controller.governor.enabled: the batch path mirrors an ungoverned bound only"
    return ""


def _arr(values: list[float]) -> np.ndarray:
    return np.array(values, dtype=float)


class _Const:
    """Per-case constants, read from the one path's own objects (so they are its numbers):
    arrays over cases named as the attributes they come from."""

    @classmethod
    def of(cls, rigs: list[SimRig]) -> _Const:
        c = cls()
        p = [r.plant for r in rigs]
        for name in ("_m11", "_m22", "_m2l", "_grav", "_b", "null", "_umin", "_umax", "_half_stroke",
                     "_angle_stop", "_z0", "_fk", "_fa", "_beta", "_max_step", "area", "_tau_inv",
                     "gain", "mean_pressure"):
            setattr(c, name.lstrip("_"), _arr([getattr(x, name) for x in p]))
        c.k_stuck = (1.0 + c.fa) * c.fk  # as SliderPendulum._make_accel
        c.neg_z0, c.neg_m2l, c.m11_m22 = -c.z0, -c.m2l, c.m11 * c.m22  # the same floats, once
        c.friction = bool(p[0].friction_on)
        c.scale = [_arr([r._scale[j] for r in rigs]) for j in range(4)]
        c.offset = [_arr([r._offset[j] for r in rigs]) for j in range(4)]
        c.sigma = [_arr([r._sigma[j] for r in rigs]) for j in range(4)]
        c.fs = rigs[0]._fs
        c.top = float(rigs[0]._top)
        c.cpv = rigs[0]._codes_per_volt
        c.delay = _arr([r.delay_s for r in rigs])
        c.spool_tau = _arr([r._spool_tau for r in rigs])
        return c


def _substeps(duration: float, max_step: float) -> int:
    """Plant._substeps, 0 for a hold that does not advance."""
    return max(1, math.ceil(duration / max_step - 1e-9)) if duration > 0.0 else 0


def _structure(cfg: Config, rig: SimRig, period: float) -> tuple[Any, ...]:
    """Cases that share this run the same branches, in the same number of sub-steps a period:
    one batch each (a delay or a spool lag or none are branches per case inside a batch;
    friction on or off is not).

    A batch advances every case by the most sub-steps any of them needs in a period (the
    rest masked). A delay splits each period where its command arrives, and the few cases
    whose split leaves a hold just over the sub-step limit need one sub-step more: they are
    kept apart (the one path takes them if they are few), not paid for by every case. Only
    speed depends on this prediction; a case's numbers do not.
    """
    p = rig.plant
    split = math.fmod(rig.delay_s, period)
    if EVENT_TOL_S < split < period - EVENT_TOL_S:
        steps = _substeps(split, p.max_step) + _substeps(period - split, p.max_step)
    else:  # no delay, or whole periods of it: the arrival falls on the period's edge
        steps = _substeps(period, p.max_step)
    return (p.friction_on, cfg.valve.null_voltage, cfg.sensors.adc_range, cfg.sensors.adc_bits, steps)


class _Fallback(Exception):
    """A case met what the batch does not mirror: it runs on the one path instead."""

    def __init__(self, mask: np.ndarray):
        super().__init__("fallback")
        self.mask = mask


# ---------------------------------------------------------------------- the plant
class _Plant:
    """Plant.advance over cases: RK4 of (A.1), (A.2) and (1), stage by stage as the one path.

    The state is one (6, cases) array X = [q1, q2, q1', q2', dp, z] and each RK4 stage's
    derivative one more, K = [q1', q2', q1'', q2'', dp', z']: a stage's input X + h/2 K is then
    two numpy calls where the one path writes ten float expressions with the same operations
    (its stage inputs are exactly these rows; the q1 row is computed and unused, as accel
    does not read q1), and the two accelerations are one two-row operation. Numpy's per-call
    cost, not arithmetic, is what a batch of a few hundred cases pays, so the hot loop writes
    into preallocated arrays (``out=``) throughout.
    """

    def __init__(self, c: _Const, plants: list[Plant]):
        self.c = c
        n = len(plants)
        self.X = np.array([[p.q1, p.q2, p.v1, p.w2, p.dp, p.z] for p in plants]).T.copy()
        self.t = _arr([p.t for p in plants])
        self._K = [np.zeros((6, n)) for _ in range(4)]
        self._Y = np.empty((6, n))
        self._new = np.empty((6, n))
        self._f = [np.empty(n) for _ in range(8)]
        self._ff = np.empty((2, n))  # the generalised forces [f1, f2]
        self._t2 = np.empty((2, n))
        self._m = np.array([c.m22, c.m11])  # rows: what multiplies f1 in q1'', f2 in q2''
        self._b = [np.empty(n, dtype=bool) for _ in range(3)]

    # the state's rows, as the one path names them
    q1 = property(lambda self: self.X[0])
    q2 = property(lambda self: self.X[1])
    v1 = property(lambda self: self.X[2])
    dp = property(lambda self: self.X[4])

    @property
    def w2(self) -> np.ndarray:
        return self.X[3]

    @w2.setter
    def w2(self, value: np.ndarray) -> None:
        self.X[3] = value

    def _accel(self, Y: np.ndarray, force: np.ndarray, K: np.ndarray) -> None:
        """SliderPendulum's accel at the stage state Y: [q1'', q2''] -> K[2:4], z' -> K[5]."""
        c = self.c
        q2, v1, w2, z = Y[1], Y[2], Y[3], Y[5]
        s, m12, det, t, ff = self._f[:5]
        fs, t2 = self._ff, self._t2
        f1, f2 = fs[0], fs[1]
        b1, b2 = self._b[1], self._b[2]
        if c.friction:
            # zdot = 0 where (v1 > 0 and z >= z0) or (v1 < 0 and z <= -z0), else v1: that is
            # sign(v1) z >= z0 (v1 = 0: 0 >= z0, false for z0 > 0; z0 = 0 gives 0 for 0, the same)
            np.sign(v1, out=t)
            t *= z
            np.greater_equal(t, c.z0, out=b1)
            zdot = K[5]
            np.copyto(zdot, v1)
            np.copyto(zdot, 0.0, where=b1)
            # ff = k_stuck * z + beta * zdot stuck (-z0 < z < z0: |z| < z0), k * z + beta * zdot
            # sliding; the factor chosen first, then the one path's products and sum
            np.abs(z, out=t)
            np.less(t, c.z0, out=b2)
            np.multiply(np.where(b2, c.k_stuck, c.fk), z, out=ff)
            np.multiply(c.beta, zdot, out=t)
            ff += t
        np.sin(q2, out=s)
        np.cos(q2, out=m12)
        m12 *= c.neg_m2l  # -m2l * cos(q2): (-m2l) * cos(q2) in Python too
        np.multiply(c.b, v1, out=f1)  # f1 = force - b v1 - m2l w2 w2 s (- ff)
        np.subtract(force, f1, out=f1)
        np.multiply(c.m2l, w2, out=t)
        t *= w2
        t *= s
        f1 -= t
        if c.friction:
            f1 -= ff
        np.multiply(c.grav, s, out=f2)
        np.multiply(m12, m12, out=det)
        np.subtract(c.m11_m22, det, out=det)
        # [q1'', q2''] = ([m22 f1, m11 f2] - m12 [f2, f1]) / det, both rows at once
        acc = K[2:4]
        np.multiply(self._m, fs, out=acc)
        np.multiply(m12, fs[::-1], out=t2)
        acc -= t2
        acc /= det

    def valve_input(self, volts: np.ndarray) -> np.ndarray:
        c = self.c
        return np.where(volts > c.umax, c.umax, np.where(volts < c.umin, c.umin, volts)) - c.null

    def _stage(self, Y: np.ndarray, K: np.ndarray, gu: np.ndarray) -> None:
        """K = d/dt at the stage state Y (its q1' and q2' rows are Y's velocities)."""
        c = self.c
        force = self._f[6]
        np.multiply(Y[4], c.area, out=force)
        self._accel(Y, force, K)
        np.copyto(K[0:2], Y[2:4])
        np.subtract(gu, Y[4], out=K[4])  # (gain u - dp) / tau
        K[4] *= c.tau_inv

    def advance(self, duration: np.ndarray, volts: np.ndarray) -> None:
        """Plant.advance(duration, volts) per case; a duration <= 0 leaves a case untouched."""
        self.advance_holds([(duration, volts)])

    def advance_holds(self, holds: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Plant.advance for each (duration, volts) in turn, per case, in one lock-step loop.

        A case's sub-steps are its holds' sub-steps one after another (each hold its own h and
        valve input), so two holds of one sub-step each cost two passes, not one pass per hold
        times the most sub-steps any case needs in it.
        """
        c = self.c
        counts, hs, gus, gos = [], [], [], []
        for duration, volts in holds:
            go = duration > 0.0
            n = np.where(go, np.maximum(1.0, np.ceil(duration / c.max_step - 1e-9)), 0.0)
            counts.append(n)
            hs.append(duration / np.maximum(n, 1.0))
            gus.append(c.gain * self.valve_input(volts))
            gos.append(go)
        total = counts[0] if len(holds) == 1 else sum(counts[1:], counts[0])
        steps = int(total.max())
        if steps == 0:
            return
        X, Y, new = self.X, self._Y, self._new
        K1, K2, K3, K4 = self._K
        stage = self._stage
        end, stop = c.half_stroke, c.angle_stop
        t, out = self._f[7], self._b[0]
        uniform = bool((total == steps).all())
        single = len(holds) == 1
        h, gu = hs[0], gus[0]
        for j in range(steps):
            if not single:  # which hold each case's j-th sub-step belongs to
                first = j < counts[0]
                h, gu = np.where(first, hs[0], hs[1]), np.where(first, gus[0], gus[1])
            hh = 0.5 * h
            h6 = h / 6.0
            stage(X, K1, gu)
            np.multiply(hh, K1, out=Y)
            Y += X
            stage(Y, K2, gu)
            np.multiply(hh, K2, out=Y)
            Y += X
            stage(Y, K3, gu)
            np.multiply(h, K3, out=Y)
            Y += X
            stage(Y, K4, gu)
            # x + h/6 (k1 + 2 (k2 + k3) + k4), every row at once
            np.add(K2, K3, out=new)
            new *= 2.0
            new += K1
            new += K4
            new *= h6
            new += X
            if c.friction:  # the reset: z clipped to [-z0, z0]
                np.clip(new[5], c.neg_z0, c.z0, out=new[5])
            else:
                np.copyto(new[5], X[5])
            _stop(new, 0, end, t, out)  # SliderPendulum._end_stop: the slider on an end cap
            _stop(new, 1, stop, t, out)  # SliderPendulum._pendulum_stop: the pendulum on its stop
            if uniform:
                X, new = new, X
            else:
                np.copyto(X, new, where=(j < total))
        self.X, self._new = X, new  # (swapped on uniform steps: the state is wherever X points)
        for (duration, _), go in zip(holds, gos, strict=True):
            self.t = np.where(go, self.t + duration, self.t)


def _stop(X: np.ndarray, row: int, limit: np.ndarray, t: np.ndarray, past: np.ndarray) -> None:
    """An inelastic stop at +-limit on position row ``row`` (velocity row + 2), as the one path:
    past it (|x| > limit), x is put on the stop and a velocity still pushing into it is zeroed."""
    x, v = X[row], X[row + 2]
    np.abs(x, out=t)
    np.greater(t, limit, out=past)
    if past.any():
        at = np.where(x > 0, limit, -limit)
        X[row + 2] = np.where(past & (v * at > 0), 0.0, v)
        X[row] = np.where(past, at, x)


# ---------------------------------------------------------------------- the rig
class _Rig:
    """SimRig over cases: the valve's delay queue and spool, the sensors and their noise."""

    def __init__(self, c: _Const, rigs: list[SimRig], steps: int, null: float, period: float):
        self.c = c
        self.plant = _Plant(c, [r.plant for r in rigs])
        n = len(rigs)
        self.null = null  # valve.null_voltage: what SimBackend.open writes and the rig starts at
        self.valve_v = np.full(n, null)
        self.spool_v = np.full(n, null)
        self.delayed = bool((c.delay > 0.0).any())
        self.spool = bool((c.spool_tau != 0.0).any())
        # commands in flight: one written a period, each in the queue for delay_s
        depth = math.ceil(float(c.delay.max()) / period) + 4 if self.delayed else 1
        self.q_at = np.zeros((n, depth))
        self.q_v = np.zeros((n, depth))
        self.q_head = np.zeros(n, dtype=np.int64)
        self.q_len = np.zeros(n, dtype=np.int64)
        self.rows = np.arange(n)
        self.noise, self.seed_of = self._noise(rigs, steps)

    @staticmethod
    def _noise(rigs: list[SimRig], reads: int) -> tuple[np.ndarray, np.ndarray | None]:
        """The unit normals each case's rig draws, block by block: (reads, seeds, 4) for the
        distinct seeds, and each case's seed (None: one seed for all, the usual study)."""
        blocks = math.ceil(4 * reads / BLOCK)
        by_seed: dict[Any, int] = {}
        tables = []
        index = []
        for r in rigs:
            seed = r.cfg.rig.seed
            key = ("seed", seed) if seed is not None else ("fresh", id(r))
            if key not in by_seed:
                rng = np.random.default_rng(seed) if seed is not None else r.rng
                draws = [rng.standard_normal(BLOCK) for _ in range(blocks)]
                # a block's last partial read is never used: the rig draws anew when < 4 are left
                usable = [d[: BLOCK - BLOCK % 4].reshape(-1, 4) for d in draws]
                by_seed[key] = len(tables)
                tables.append(np.concatenate(usable)[:reads])
            index.append(by_seed[key])
        table = np.stack(tables, axis=1)  # (reads, seeds, 4)
        return table, (None if len(tables) == 1 else np.array(index))

    def apply_valve(self, volts: np.ndarray) -> None:
        if not self.delayed:
            self.valve_v = volts
            return
        c, p = self.c, self.plant
        delayed = c.delay > 0.0
        at = p.t + c.delay
        cases = self.rows
        depth = self.q_at.shape[1]
        has = self.q_len > 0
        last = (self.q_head + self.q_len - 1) % depth
        same = has & (self.q_at[cases, last] == at)  # written again before time moved: supersedes
        slot = np.where(same, last, (self.q_head + self.q_len) % depth)
        if (delayed & ~same & (self.q_len >= depth)).any():
            raise RuntimeError("the batch's delay queue is full")
        self.q_at[cases, slot] = np.where(delayed, at, self.q_at[cases, slot])
        self.q_v[cases, slot] = np.where(delayed, volts, self.q_v[cases, slot])
        self.q_len = np.where(delayed & ~same, self.q_len + 1, self.q_len)
        self.valve_v = np.where(delayed, self.valve_v, volts)  # undelayed cases: at once

    def advance(self, duration: float) -> None:
        p = self.plant
        end = p.t + duration
        if self.delayed:
            depth = self.q_at.shape[1]
            head_at = self.q_at[self.rows, self.q_head]
            due = (self.q_len > 0) & (head_at <= end + EVENT_TOL_S)
            if due.any():
                arrive = self.q_v[self.rows, self.q_head]
                first = np.where(due, head_at - p.t, 0.0)
                before = self.valve_v
                self.valve_v = np.where(due, arrive, self.valve_v)
                self.q_head = np.where(due, (self.q_head + 1) % depth, self.q_head)
                self.q_len = np.where(due, self.q_len - 1, self.q_len)
                again = (self.q_len > 0) & (self.q_at[self.rows, self.q_head] <= end + EVENT_TOL_S)
                if again.any():
                    raise _Fallback(again)
                if not self.spool:  # both holds in one lock-step loop: up to the arrival, then after
                    then = np.where(first > 0.0, p.t + first, p.t)  # Plant.advance's t += duration
                    p.advance_holds([(first, before), (end - then, self.valve_v)])
                    return
                saved, self.valve_v = self.valve_v, before
                self._hold(first, due)
                self.valve_v = saved
        self._hold(end - p.t, np.ones(len(end), dtype=bool))

    def _hold(self, duration: np.ndarray, active: np.ndarray) -> None:
        """SimRig._hold for the cases in ``active`` (the others get duration 0: untouched)."""
        p, c = self.plant, self.c
        duration = np.where(active, duration, 0.0)
        if not self.spool:
            p.advance(duration, self.valve_v)
            return
        lag = c.spool_tau != 0.0
        ideal = ~lag
        if ideal.any():  # cases without a spool lag in a batch with some: the plain hold
            p.advance(np.where(ideal, duration, 0.0), self.valve_v)
        go = lag & (duration > 0.0)
        if not go.any():
            return
        ts, null = np.where(lag, c.spool_tau, 1.0), c.null
        target = p.valve_input(self.valve_v)
        n = np.where(go, np.maximum(1.0, np.ceil(duration / c.max_step - 1e-9)), 0.0)
        h = np.where(go, duration / np.maximum(n, 1.0), 1.0)
        decay = np.fromiter(map(math.exp, (-h / ts).tolist()), float, len(h))  # math.exp, as the rig
        mean = ts / h * (1.0 - decay)
        s = self.spool_v - null
        for j in range(int(n.max())):
            m = j < n
            p.advance(np.where(m, h, 0.0), null + target + (s - target) * mean)
            s = np.where(m, target + (s - target) * decay, s)
        self.spool_v = np.where(go, null + s, self.spool_v)

    def volts(self, read: int) -> list[np.ndarray]:
        c, p = self.c, self.plant
        half = 0.5 * p.dp
        si = (p.q1, p.q2, c.mean_pressure + half, c.mean_pressure - half)
        nz = self.noise[read, 0] if self.seed_of is None else self.noise[read][self.seed_of]  # (4,) or (N, 4)
        fs, k, top = c.fs, c.cpv, c.top
        out = []
        bad = np.zeros(len(p.q1), dtype=bool)
        for j in range(4):
            v = si[j] / c.scale[j] + c.offset[j]
            raw = (v + nz[..., j] * c.sigma[j] + fs) * k + 0.5
            bad |= ~np.isfinite(raw)
            code = np.trunc(raw)  # int(): toward zero
            code = np.where(code < 0, 0.0, np.where(code > top, top, code))
            out.append(code / k - fs)
        bad |= ~np.isfinite(p.X).all(axis=0)
        if bad.any():  # math.sin or int() of NaN or inf raises on the one path: let it say what happens
            raise _Fallback(bad)
        return out


# ---------------------------------------------------------------------- the controller
class _Cycle:
    """ControlCycle.step over cases, from the template's own objects (its constants)."""

    def __init__(self, template: ControlCycle, n: int):
        cy = template
        s = cy.sensors
        self.scale, self.off = s._scale, s._off
        self.vmin, self.vmax = s._vmin, s._vmax
        est = cy.estimator
        self.kalman = isinstance(est, KalmanEstimator)
        if self.kalman:
            rows = np.array(est._rows)  # (5, 9): 5 state, 1 input, 3 measurement coefficients
            self.R = [rows[:, j:j + 1] for j in range(9)]
        else:
            self.lp_on = est._lp_on
            self.lp_a = [f.a for f in est._lp]
            self.d_a = (est._d1._a, est._d2._a)
            self.d_inv_t = (est._d1._inv_t, est._d2._inv_t)
        fb = cy.feedback
        self.k, self.ref, self.u_limit = fb._k, fb._ref, fb._limit
        va = cy.valve
        self.v_lo, self.v_hi, self.lsb, self.dac_min, self.null = va._lo, va._hi, va._lsb, va._vmin_dac, \
            va.null
        lim = cy.limits
        self.stroke, self.angle, self.pmin, self.pmax = lim._stroke, lim._angle, lim._pmin, lim._pmax
        w = cy.window
        self.w_angle, self.w_stroke, self.w_ref, self.need = w._angle, w._stroke, w._ref, w._need
        sw = cy.swings  # ValveSwingWatch, per case: the rail touched last and a ring of swing times
        self.sw_lo, self.sw_hi, self.sw_window = sw._lo, sw._hi, sw.window
        self.sw_side = np.zeros(n, dtype=np.int64)
        self.sw_times = np.full((sw.limit + 1, n), -math.inf)
        self.sw_i = np.zeros(n, dtype=np.int64)
        if not (cy._max_late >= 0.0):
            raise RuntimeError("a negative latency limit")  # lock step: lateness 0 never trips
        self.state = np.full(n, IDLE, dtype=np.int64)
        self.primed = np.zeros(n, dtype=bool)
        self.held = np.zeros(n, dtype=np.int64)
        self.u = np.zeros(n)
        self.x = np.zeros((5, n))
        self.lp = np.zeros((3, n))
        self.dx = np.zeros((2, n))  # the filtered derivatives' last inputs
        self.dv = np.zeros((2, n))  # and outputs
        self.trip_code = np.full(n, -1, dtype=np.int64)
        self.trip_t = np.zeros(n)

    def _estimate(self, q1, q2, dp, ok):
        x = self.x
        prime = ok & ~self.primed
        if prime.any():
            x[0] = np.where(prime, q1, x[0])
            x[1] = np.where(prime, 0.0, x[1])
            x[2] = np.where(prime, q2, x[2])
            x[3] = np.where(prime, 0.0, x[3])
            x[4] = np.where(prime, dp, x[4])
            if not self.kalman:
                for i, v in enumerate((q1, q2, dp)):
                    self.lp[i] = np.where(prime, v, self.lp[i])
                for i, v in enumerate((q1, q2)):
                    self.dx[i] = np.where(prime, v, self.dx[i])
                    self.dv[i] = np.where(prime, 0.0, self.dv[i])
            self.primed = self.primed | prime
        if self.kalman:
            R = self.R
            new = (R[0] * x[0] + R[1] * x[1] + R[2] * x[2] + R[3] * x[3] + R[4] * x[4] + R[5] * self.u
                   + R[6] * q1 + R[7] * q2 + R[8] * dp)
        else:
            if self.lp_on:
                ys = [self.lp[i] + (1.0 - self.lp_a[i]) * (v - self.lp[i])
                      for i, v in enumerate((q1, q2, dp))]
                self.lp = np.where(ok, np.array(ys), self.lp)
                q1, q2, dp = ys
            vs = []
            for i, v in enumerate((q1, q2)):
                a = self.d_a[i]
                vs.append(a * self.dv[i] + (1.0 - a) * (v - self.dx[i]) * self.d_inv_t[i])
            self.dv = np.where(ok, np.array(vs), self.dv)
            self.dx = np.where(ok, np.array([q1, q2]), self.dx)
            new = np.array([q1, vs[0], q2, vs[1], dp])
        self.x = np.where(ok, new, x)

    def _command(self, x: np.ndarray) -> np.ndarray:
        k = self.k
        u = -(k[0] * (x[0] - self.ref) + k[1] * x[1] + k[2] * x[2] + k[3] * x[3] + k[4] * x[4])
        if self.u_limit != math.inf:  # controller.output_limit (NaN passes, as StateFeedback's)
            u = np.clip(u, -self.u_limit, self.u_limit)
        wanted = self.null + u
        wanted = np.where(wanted != wanted, self.null, wanted)
        pos = (wanted - self.dac_min) / self.lsb + 0.5
        code = np.where(pos < self.v_lo, float(self.v_lo),
                        np.where(pos >= self.v_hi + 1, float(self.v_hi), np.trunc(pos)))
        return self.dac_min + code * self.lsb

    def _swings(self, v: np.ndarray, act: np.ndarray, running: np.ndarray, arm: np.ndarray | None,
                t: float) -> np.ndarray | None:
        """ValveSwingWatch.command for the cases that wrote a command (cleared on arm first);
        the running cases it trips, or None."""
        side = self.sw_side
        if arm is not None and arm.any():
            side = np.where(arm, 0, side)
            self.sw_times[:, arm] = -math.inf
        sd = np.where(v <= self.sw_lo, -1, np.where(v >= self.sw_hi, 1, 0))
        new = act & (sd != 0) & (sd != side)
        swing = new & (side != 0)
        self.sw_side = np.where(new, sd, side)
        if not swing.any():
            return None
        rows = np.nonzero(swing)[0]
        idx = self.sw_i[rows]
        self.sw_times[idx, rows] = t
        idx = idx + 1
        idx[idx == len(self.sw_times)] = 0
        self.sw_i[rows] = idx
        hit = np.zeros(len(v), dtype=bool)
        hit[rows] = t - self.sw_times[idx, rows] <= self.sw_window
        hit &= running
        return hit if hit.any() else None

    def step(self, volts: list[np.ndarray], t: float) -> np.ndarray:
        """ControlCycle.step; the branches no case takes this period are skipped, not masked."""
        vmin, vmax = self.vmin, self.vmax
        state = self.state
        n = len(state)
        live = state != FAULT
        trip = np.full(n, -1, dtype=np.int64)
        tripped = False
        inside = [(vmin[i] < volts[i]) & (volts[i] < vmax[i]) for i in range(4)]
        if not (inside[0] & inside[1] & inside[2] & inside[3]).all():
            first = np.full(n, -1, dtype=np.int64)  # SensorMap.rail_fault: the first railed channel
            for i in (3, 2, 1, 0):
                first = np.where(inside[i], first, i)
            rail = first >= 0
            # a rail trips while RUNNING or on a pressure channel; slider or angle in IDLE: unarmable
            rail_trip = live & rail & ((state == RUNNING) | (first >= POSE))
            unarmable = live & rail & ~rail_trip
            trip[rail_trip] = 0
            tripped = bool(rail_trip.any())
            self.held = np.where(unarmable, 0, self.held)
            self.primed = self.primed & ~unarmable
            ok = live & ~rail
        else:
            ok = live
        s, o = self.scale, self.off
        q1 = s[0] * (volts[0] - o[0])
        q2 = s[1] * (volts[1] - o[1])
        pa = s[2] * (volts[2] - o[2])
        pb = s[3] * (volts[3] - o[3])
        dp = pa - pb
        self._estimate(q1, q2, dp, ok)
        x = self.x
        bad = ok & ~np.isfinite(x[0] + x[1] + x[2] + x[3] + x[4])
        if bad.any():
            trip[bad] = 1
            tripped = True
            ok = ok & ~bad
        bad = ok & ~((self.pmin <= pa) & (pa <= self.pmax) & (self.pmin <= pb) & (pb <= self.pmax))
        if bad.any():
            trip[bad] = 2
            tripped = True
            ok = ok & ~bad
        running = ok & (state == RUNNING)
        out_stroke = ~((-self.stroke <= q1) & (q1 <= self.stroke))
        out_angle = ~((-self.angle <= q2) & (q2 <= self.angle))
        out = running & (out_stroke | out_angle)
        if out.any():
            trip[out & out_stroke] = 3
            trip[out & ~out_stroke] = 4
            tripped = True
            running = running & ~out
        idle = ok & (state == IDLE)
        arm = None
        if idle.any():
            near = (np.abs(q2) < self.w_angle) & (np.abs(q1 - self.w_ref) < self.w_stroke)
            self.held = np.where(idle, np.where(near, self.held + 1, 0), self.held)
            arm = idle & (self.held >= self.need)
            act = running | arm
        else:
            act = running
        v = np.where(act, self._command(x), self.null)
        chatter = self._swings(v, act, running, arm, t)
        if chatter is not None:
            trip[chatter] = 5
            tripped = True
            v = np.where(chatter, self.null, v)
            act = act & ~chatter
        if tripped:
            hit = trip >= 0
            self.trip_code = np.where(hit, trip, self.trip_code)
            self.trip_t = np.where(hit, t, self.trip_t)
            self.held = np.where(hit, 0, self.held)
            state = np.where(hit, FAULT, state)
        if arm is not None:
            state = np.where(arm, RUNNING, state)
        self.state = state
        self.u = np.where(act, v - self.null, 0.0)
        return v


# ---------------------------------------------------------------------- the loop
def _loop(study: Study, rig: _Rig, cycle: _Cycle, n: int, period: float, hist: dict[str, np.ndarray],
          record_all: bool, report: Report | None = None) -> None:
    """simulate()'s loop: advance (not before the first read), read, step, write, record, flick."""
    flick_t = np.array([tf for tf, _ in sorted(study.flicks)] + [math.inf])
    flick_dw = np.array([dw for _, dw in sorted(study.flicks)] + [0.0])
    next_flick = np.zeros(len(rig.rows), dtype=np.int64)  # each case's first flick not yet applied
    rig.apply_valve(np.full(len(rig.rows), rig.null))  # SimBackend.open
    every = max(1, n // 100)
    for k in range(n):
        t = k * period
        if report is not None and k % every == 0:
            report(k / n)
        if k:
            rig.advance(period)
        v = cycle.step(rig.volts(k), t)
        rig.apply_valve(v)
        p = rig.plant
        hist["slider_m"][k] = p.q1
        hist["angle_rad"][k] = p.q2
        hist["valve_v"][k] = v
        hist["state"][k] = cycle.state
        if record_all:
            hist["dp_pa"][k] = p.dp
            for i, name in enumerate(("q1_est", "q1dot_est", "q2_est", "q2dot_est", "dp_est")):
                hist[name][k] = cycle.x[i]
        while True:  # simulate(): a flick reaches the plant once the rig's clock has reached it
            due = flick_t[next_flick] <= p.t + FLICK_TOL_S
            if not due.any():
                break
            p.w2 = np.where(due, p.w2 + flick_dw[next_flick], p.w2)
            next_flick = next_flick + due


def _simulate(study: Study, cfgs: list[Config], rigs: list[SimRig], record_all: bool,
              report: Report | None = None) -> list[SimResult]:
    """simulate() for every case at once; one SimResult per case (columns the figures read)."""
    cy0 = study.template
    period = cy0.period
    n = max(1, round(study.duration / period))
    c = _Const.of(rigs)
    rig = _Rig(c, rigs, n, cfgs[0].valve.null_voltage, period)
    cycle = _Cycle(cy0, len(rigs))
    shape = (n, len(rigs))
    keep = ["t_s", "slider_m", "angle_rad", "valve_v", "state"]
    if record_all:
        keep = list(COLUMNS[:11])
    hist = {name: np.zeros(shape) for name in keep if name != "t_s"}
    with np.errstate(all="ignore"):  # a case going non-finite falls back (volts()), warnings or not
        _loop(study, rig, cycle, n, period, hist, record_all, report)
    t_col = np.arange(n) * period
    results = []
    limits = (cy0.cfg.limits.stroke, cy0.cfg.limits.angle)
    for i in range(len(cfgs)):
        rows = np.zeros((n, len(COLUMNS)))
        rows[:, 0] = t_col
        for name, h in hist.items():
            rows[:, COL[name]] = h[:, i]
        code = int(cycle.trip_code[i])
        trip = None if code < 0 else {"reason": TRIP_REASONS[code], "t_s": float(cycle.trip_t[i]),
                                       "values": {}}
        results.append(SimResult(rows=rows, flicks=list(study.flicks), trip=trip, wall_s=0.0,
                                 duration_s=n * period, limits=limits,
                                 extra={"armed_at_s": _first_running(rows, period)}))
    return results


def _first_running(rows: np.ndarray, period: float) -> float | None:
    idx = np.nonzero(rows[:, COL["state"]] == RUNNING)[0]
    return float(idx[0] * period) if idx.size else None


def _part(report: Report, base: float, size: int) -> Report:
    """A group's fraction done as the chunk's cases done."""
    return lambda fraction: report(base + fraction * size)


def simulate_batch(study: Study, cases: list[Case], record_all: bool = False, min_group: int = 1,
                   report: Report | None = None) -> tuple[list[SimResult | None], list[str]]:
    """Each case's SimResult from the batch, or None where it must run on the one path (and why).

    ``min_group``: a group of cases sharing one structure smaller than this runs on the one
    path (numpy's per-call overhead makes a batch of a few cases slower than one at a time).
    ``report``: told the cases done so far (fractions while a batch runs).
    """
    cfgs = [case_config(study, c) for c in cases]
    rigs = [SimRig(cfg) for cfg in cfgs]
    out: list[SimResult | None] = [None] * len(cases)
    why = [unsupported(cfg, r) for cfg, r in zip(cfgs, rigs, strict=True)]
    groups: dict[tuple[Any, ...], list[int]] = {}
    for i, (cfg, r) in enumerate(zip(cfgs, rigs, strict=True)):
        if not why[i]:
            groups.setdefault(_structure(cfg, r, study.template.period), []).append(i)
    done = 0
    for idx in groups.values():
        if len(idx) < min_group:  # the one path, which is faster for so few
            for i in idx:
                why[i] = f"fewer than {min_group} cases alike: faster one at a time"
            continue
        todo = list(idx)
        fresh = True
        while todo:
            try:  # a retry after a fallback starts from new rigs (the first used their generators)
                group = [rigs[i] if fresh else SimRig(cfgs[i]) for i in todo]
                fresh = False
                told = None if report is None else _part(report, done, len(todo))
                res = _simulate(study, [cfgs[i] for i in todo], group, record_all, told)
            except _Fallback as exc:
                for i, bad in zip(todo, exc.mask, strict=True):
                    if bad:
                        why[i] = "met what the batch does not mirror (run on the one path)"
                todo = [i for i, bad in zip(todo, exc.mask, strict=True) if not bad]
                continue
            for i, r in zip(todo, res, strict=True):
                out[i] = r
            done += len(todo)
            todo = []
    return out, why


def run_batch(study: Study, cases: list[Case], report: Report | None = None) -> list[dict[str, Any]]:
    """The figures of every case: from the batch where it mirrors the case, else the one path.

    ``report``: told the cases done so far (the batch's in fractions), for a progress bar.
    """
    results, why = simulate_batch(study, cases, min_group=MIN_GROUP, report=report)
    batched = sum(r is not None for r in results)
    rows = []
    for case, r, note in zip(cases, results, why, strict=True):
        if r is not None:
            rows.append({"case": case.index, "engine": "batch", **figures(r)})
        else:
            rows.append({**run_case(study, case), "engine_note": note})
            if report is not None:
                batched += 1
                report(batched)
    return rows
