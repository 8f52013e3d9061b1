"""Friction compensation: a bounded voltage added to the state feedback's command while RUNNING.

The slider's stick friction (Fc sliding, Fs breakaway) leaves the balanced pendulum in a
stick-slip limit cycle. The kinds the literature names for it, each a pure per-cycle step
(no allocation, no I/O) that :class:`FrictionCompensator` bounds:

- ``coulomb``: the Coulomb force fed forward in the sign of the estimated slider velocity,
  ``Fc tanh(v / band)``, realised as a force through the state feedback's own dp loop;
- ``dither``: a sine or square wave on the valve command (the slider kept off its stiction);
- ``knocker`` (Hagglund, "A friction compensator for pneumatic control valves", J. Process
  Control 12(8), 2002): every ``interval`` a pulse of ``width`` and ``amplitude`` in the
  direction the command has moved since the previous pulse;
- ``stick``: a switched structure (stick and slip as two plants): while the slider is stuck the
  angle and angle-rate gains are raised, so the breakaway force builds before the pendulum has
  drifted far, and at the breakaway the (Fs - Fc) excess is pulled back at once.

The cycle calls :meth:`FrictionCompensator.update` only while RUNNING and
:meth:`FrictionCompensator.reset` on every arm, trip and reset, so outside RUNNING the
valve sees the null and nothing of the compensator; inside it, the output never exceeds
``limit_share`` of the valve span either way (a NaN from the kind gives 0, anything past the
bound is clipped to it), and the valve clamp still bounds the sum.
"""

from __future__ import annotations

import math
from typing import Protocol

from pendctl.config import Config, FrictionCompensationConfig
from pendctl.config.controller import StickCompensationConfig


class Kind(Protocol):
    def reset(self) -> None: ...

    def step(self, x: list[float], u: float) -> float: ...


class NoCompensation:
    __slots__ = ()

    def reset(self) -> None:
        pass

    def step(self, x: list[float], u: float) -> float:
        return 0.0


class CoulombFeedforward:
    """``Fc tanh(v / band)`` [N] in volts: ``volts_per_newton`` includes the feedback's dp gain.

    With state feedback on dp (the LQR's K[dp]) a voltage added to the command moves dp by only
    K u / (1 + K K[dp]) in the steady state; the force is realised by adding (1/(K A) + K[dp]/A)
    volts per newton, which puts F / A on dp and leaves the feedback's own dp term balanced.
    """

    __slots__ = ("_band", "_volts")

    def __init__(self, force: float, velocity_band: float, volts_per_newton: float):
        self._volts = force * volts_per_newton
        self._band = velocity_band

    def reset(self) -> None:
        pass

    def step(self, x: list[float], u: float) -> float:
        return self._volts * math.tanh(x[1] / self._band)


class Dither:
    """A periodic signal of ``amplitude`` volts at ``frequency_hz``, from phase 0 at each arm."""

    __slots__ = ("_amp", "_cycles_per_step", "_phase", "_square")

    def __init__(self, amplitude: float, frequency_hz: float, square: bool, period: float):
        self._amp = amplitude
        self._cycles_per_step = frequency_hz * period
        self._square = square
        self._phase = 0.0  # in cycles, [0, 1)

    def reset(self) -> None:
        self._phase = 0.0

    def step(self, x: list[float], u: float) -> float:
        p = self._phase
        nxt = p + self._cycles_per_step
        self._phase = nxt - math.floor(nxt)
        if self._square:
            return self._amp if p < 0.5 else -self._amp
        return self._amp * math.sin(2.0 * math.pi * p)


class Knocker:
    """Hagglund's knocker: a pulse every ``interval`` periods, ``width`` periods long, of height
    ``amplitude`` in the sign of u - u(at the previous pulse); none until a direction is known."""

    __slots__ = ("_amp", "_count", "_interval", "_primed", "_sign", "_u_ref", "_width")

    def __init__(self, amplitude: float, width_s: float, interval_s: float, period: float):
        self._amp = amplitude
        self._width = max(1, round(width_s / period))
        self._interval = max(self._width + 1, round(interval_s / period))
        self.reset()

    def reset(self) -> None:
        self._count = 0  # periods since the last pulse began
        self._primed = False  # a reference command taken
        self._sign = 0.0
        self._u_ref = 0.0

    def step(self, x: list[float], u: float) -> float:
        if self._count == 0:
            d = u - self._u_ref
            self._sign = 0.0 if not self._primed or d == 0.0 else (1.0 if d > 0.0 else -1.0)
            self._u_ref = u if u == u else self._u_ref  # a NaN never becomes the reference
            self._primed = True
        out = self._amp * self._sign if self._count < self._width else 0.0
        self._count += 1
        if self._count >= self._interval:
            self._count = 0
        return out


class StickSwitch:
    """Stuck (the slider estimate inside +-``band`` for ``hold`` periods, and the piston force
    past ``force_gate`` at some time in that spell): add ``-(ka q2 + kr q2'_lp)`` beyond the
    deadband, ka and kr ``boost`` times the feedback's own angle and rate gains; at the first
    sample out of the band, for ``kick`` periods, pull the force back toward ``kick_ratio`` x
    the breakaway force at ``kick_gain`` V/N.

    Stuck is told from the position, not from the Kalman velocity: while stuck that estimate
    follows the model's prediction (about A dp / b), not the still slider. In the limit cycle of
    plain LQR the slider creeps, sticks with the force at +Fc, and must then swing it through
    the whole stiction band to -Fs while the pendulum drifts (README "Friction compensation").
    """

    __slots__ = ("_a", "_anchor", "_angle", "_area", "_band", "_count", "_dead", "_fb", "_filtered",
                 "_gate", "_gated", "_hold", "_kick", "_kick_gain", "_kick_n", "_lp", "_rate", "_ratio",
                 "_stuck", "_w", "_y")

    def __init__(self, c: StickCompensationConfig, gain: list[float], area: float, period: float):
        self._band, self._gate, self._area = c.band, c.force_gate, area
        self._hold = max(1, round(c.hold_s / period))
        self._angle, self._rate = c.boost * gain[2], c.boost * gain[3]
        self._dead = c.deadband * abs(self._angle)
        self._a = math.exp(-2.0 * math.pi * c.rate_cutoff_hz * period)
        self._kick_gain, self._ratio = c.kick_gain, c.kick_ratio
        self._kick_n = round(c.kick_s / period)
        self._filtered = c.output_cutoff_hz > 0.0  # 0: off (a tiny corner is a nearly frozen filter)
        self._lp = math.exp(-2.0 * math.pi * c.output_cutoff_hz * period)
        self.reset()

    def reset(self) -> None:
        self._anchor = math.nan  # the slider position the band is around (NaN: none yet)
        self._count = 0  # periods inside the band
        self._stuck = False
        self._gated = False  # the force passed force_gate in this stuck spell
        self._kick = 0  # pull-back periods left
        self._fb = 0.0  # the force at the last breakaway [N]
        self._w = 0.0  # the low-passed rate [rad/s]
        self._y = 0.0  # the low-passed output [V]

    def step(self, x: list[float], u: float) -> float:
        out = self._demand(x)
        if self._filtered:
            a = self._lp
            out = self._y = a * self._y + (1.0 - a) * out
        if not math.isfinite(out + self._w + self._fb):
            # a non-finite or overflowing estimate (the cycle trips on one first; this is for
            # any other caller): start again from rest rather than carry it in the filters
            self.reset()
            return 0.0
        return out

    def _demand(self, x: list[float]) -> float:
        self._w = self._a * self._w + (1.0 - self._a) * x[3]
        was = self._stuck
        q, f = x[0], self._area * x[4]
        if not abs(q - self._anchor) <= self._band:  # NaN anchor: the first sample anchors
            self._anchor, self._count, self._stuck = q, 0, False
        else:
            self._count += 1
            self._stuck = self._count >= self._hold
        if self._stuck:
            self._gated = self._gated or abs(f) > self._gate
            self._kick = 0
            if not self._gated:
                return 0.0
            e = self._angle * x[2] + self._rate * self._w
            if abs(e) <= self._dead:
                return 0.0
            return -(e - math.copysign(self._dead, e))
        if was and self._gated:  # the breakaway
            self._kick, self._fb = self._kick_n, f
        self._gated = False
        if self._kick > 0:
            self._kick -= 1
            excess = f - self._ratio * self._fb
            if excess * self._fb > 0.0:
                return -self._kick_gain * excess
        return 0.0


class FrictionCompensator:
    """The configured kind, bounded to +-``limit`` volts; 0 for a NaN."""

    __slots__ = ("_kind", "active", "kind", "last", "limit")

    def __init__(self, kind: Kind, limit: float, name: str = ""):
        self._kind = kind
        self.kind = name
        self.active = not isinstance(kind, NoCompensation)
        self.limit = limit
        self.last = 0.0  # the last output [V] (0 after a reset)

    @classmethod
    def from_config(cls, cfg: Config, volts_per_newton: float, gain: list[float],
                    area: float) -> FrictionCompensator:
        """``gain``: the state feedback's K (SI); ``area``: the design's piston area [m^2]."""
        fc: FrictionCompensationConfig = cfg.controller.friction_compensation
        period = 1.0 / cfg.controller.rate_hz
        kind: Kind
        if fc.kind == "coulomb":
            kind = CoulombFeedforward(fc.coulomb.force, fc.coulomb.velocity_band, volts_per_newton)
        elif fc.kind == "dither":
            d = fc.dither
            kind = Dither(d.amplitude, d.frequency_hz, d.waveform == "square", period)
        elif fc.kind == "knocker":
            k = fc.knocker
            kind = Knocker(k.amplitude, k.width_s, k.interval_s, period)
        elif fc.kind == "stick":
            kind = StickSwitch(fc.stick, gain, area, period)
        else:
            kind = NoCompensation()
        limit = fc.limit_share * (cfg.valve.max_voltage - cfg.valve.min_voltage)
        return cls(kind, limit, fc.kind)

    def reset(self) -> None:
        """On every arm, trip and reset: the next RUNNING starts from the kind's rest state."""
        self._kind.reset()
        self.last = 0.0

    def update(self, x: list[float], u: float) -> float:
        """Volts to add to the feedback's command ``u`` for the estimate ``x``; |out| <= limit."""
        out = self._kind.step(x, u)
        lim = self.limit
        if not -lim <= out <= lim:  # NaN fails both comparisons
            out = 0.0 if out != out else (lim if out > 0.0 else -lim)
        self.last = out
        return out
