"""The chatter governor: a bound on the feedback that contracts while the feedback's command oscillates.

Why it exists. The shipped loop is designed on the paper's first-order drive (1), whose gain K
is the valve's slope at its null. It tolerates a drive gain g times the design's for an I/O
delay of about 24 ms / g (the design's margins: 24 ms at g = 1, 12 ms at 2, 6 ms at 4, 3 ms at
8; the product is the same for every LQR weighting tried, input-rate penalties included:
docs/robust-default.md). A real proportional valve past its fine-metering zone passes 5-10x
the null's flow per volt, so with a few ms of tubing and conversion delay a large command
becomes a limit cycle that grows to the rails (the describing function of the valve's curve
rises with the amplitude). A static bound that keeps the command where the valve's gain is low
enough leaves too little for a flick on a linear drive (a 1 rad/s flick on the first-order rig
at K -30 % needs about 3 V).

So the bound adapts, as oscillation-detecting supervisors in process control detune a loop
(Hagglund, "A control-loop performance monitor", Control Eng. Practice 3(11), 1995): wide while
the command is smooth (a flick's recovery is a 1-3 Hz excursion), it contracts exponentially
while the command oscillates (its content above ``highpass_hz`` has an RMS above ``threshold``
and has swung from past -threshold to past +threshold, or back, ``min_reversals`` times within
``reversal_window_s``: a large flick's first slam to a rail is a step, not an oscillation, and
contracting on it cost the loop its largest flicks), down to ``floor``, and widens again at
``recover_rate`` once the command is quiet. While it has never
contracted, or has widened back past its ceiling, it is infinite: the loop's output is then
exactly the ungoverned one's (tests/test_governor.py).

It is a part of the controller, not of the safety envelope: the supervisor's valve_chatter
trip stays the backstop for an oscillation the governor cannot stop.
"""

from __future__ import annotations

import math

from pendctl.config import GovernorConfig


class ChatterGovernor:
    """The bound [V from the null] the feedback's command is clipped to this cycle."""

    __slots__ = ("_a_hp", "_a_ms", "_ceiling", "_down", "_floor", "_k", "_lp", "_ms", "_on", "_reversals",
                 "_side", "_thr", "_thr2", "_up", "_window", "bound")

    def __init__(self, cfg: GovernorConfig, ceiling: float, period: float):
        """``ceiling``: where contraction starts from, the widest bound that still acts (the
        output_limit, or the valve's largest excursion from its null)."""
        self._on = cfg.enabled
        self._ceiling = ceiling
        self._floor = min(cfg.floor, ceiling)
        self._a_hp = math.exp(-2.0 * math.pi * cfg.highpass_hz * period)
        self._a_ms = math.exp(-2.0 * math.pi * cfg.rms_hz * period)
        self._thr = cfg.threshold
        self._thr2 = cfg.threshold * cfg.threshold
        self._down = math.exp(-cfg.contract_rate * period)
        self._up = cfg.recover_rate * period
        # an oscillation reverses: the cycles of the last min_reversals swings of the high-passed
        # command from past -threshold to past +threshold or back; a flick's one slam is not one
        self._window = max(1, round(cfg.reversal_window_s / period))
        self._reversals = [-self._window - 1] * cfg.min_reversals
        self._lp = self._ms = 0.0
        self._side = self._k = 0
        self.bound = math.inf

    @property
    def contracted(self) -> bool:
        return self.bound != math.inf

    def clear(self) -> None:
        """Forget the history: on every arm, trip and reset, as the other watches."""
        self._lp = self._ms = 0.0
        self._side = self._k = 0
        self._reversals[:] = [-self._window - 1] * len(self._reversals)
        self.bound = math.inf

    def observe(self, u: float) -> None:
        """One cycle with the command sent [V from the null]: the next cycle's bound."""
        if not self._on:
            return
        a = self._a_hp
        lp = self._lp = a * self._lp + (1.0 - a) * u
        h = u - lp
        b = self._a_ms
        ms = self._ms = b * self._ms + (1.0 - b) * h * h
        k = self._k = self._k + 1
        side = 1 if h > self._thr else (-1 if h < -self._thr else 0)
        if side and side != self._side:
            if self._side:
                rev = self._reversals
                rev.pop(0)
                rev.append(k)
            self._side = side
        bound = self.bound
        if ms > self._thr2 and k - self._reversals[0] <= self._window:
            bound = self._ceiling if bound > self._ceiling else bound
            bound *= self._down
            self.bound = self._floor if bound < self._floor else bound
        elif bound != math.inf:
            bound += self._up
            self.bound = math.inf if bound >= self._ceiling else bound
