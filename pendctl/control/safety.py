"""Safety as small parts with one job each (LinuxCNC's estop-latch style).

- :class:`FaultLatch` remembers the first trip until an explicit reset.
- :class:`LimitCheck` says which limit a sample breaks, if any.
- :class:`ArmingWindow` says when the pendulum has been held inside the capture
  window long enough to hand it to the controller.
- :class:`BadFrameCounter` tolerates a short run of bad bridge frames.
- :class:`OverrunWatch` tells sustained overruns (the PC cannot hold the rate) from a stall.
- :class:`ValveSwingWatch` tells a valve slamming between its rails (a loop in a saturating
  limit cycle) from a recovery, which made none.
"""

from __future__ import annotations

import math
from array import array
from typing import Any

import numpy as np

from pendctl.config import LimitsConfig

IDLE, RUNNING, FAULT = "IDLE", "RUNNING", "FAULT"


class FaultLatch:
    """First trip wins; only :meth:`reset` clears it. Never clears itself."""

    __slots__ = ("count", "reason", "t", "tripped", "values")

    def __init__(self) -> None:
        self.tripped = False
        self.reason = ""
        self.values: dict[str, Any] = {}
        self.t = 0.0
        self.count = 0  # trips since start; lets a watcher notice a new one cheaply

    def trip(self, reason: str, values: dict[str, Any], t: float) -> bool:
        """Latch a trip; returns True if this call latched it (not already tripped)."""
        if self.tripped:
            return False
        self.tripped, self.reason, self.values, self.t = True, reason, values, t
        self.count += 1
        return True

    def reset(self) -> None:
        self.tripped, self.reason, self.values = False, "", {}


class LimitCheck:
    """Stroke and angle limits (while running), chamber pressures (always)."""

    __slots__ = ("_angle", "_pmax", "_pmin", "_ref", "_stroke")

    def __init__(self, cfg: LimitsConfig, slider_reference: float = 0.0):
        self._stroke = cfg.stroke
        self._angle = cfg.angle
        self._pmin, self._pmax = cfg.pressure_min, cfg.pressure_max
        self._ref = slider_reference

    def motion(self, q1: float, q2: float) -> str:
        """'' when inside the limits, else the limit broken. The stroke is from centre."""
        if not -self._stroke <= q1 <= self._stroke:
            return "stroke"
        if not -self._angle <= q2 <= self._angle:
            return "angle"
        return ""

    def pressure(self, pa: float, pb: float) -> str:
        if not (self._pmin <= pa <= self._pmax and self._pmin <= pb <= self._pmax):
            return "pressure"
        return ""


class ArmingWindow:
    """Counts consecutive cycles inside the capture window."""

    __slots__ = ("_angle", "_need", "_ref", "_stroke", "held")

    def __init__(self, cfg: LimitsConfig, period: float, slider_reference: float = 0.0):
        self._angle, self._stroke, self._ref = cfg.arm_angle, cfg.arm_stroke, slider_reference
        self._need = max(1, math.ceil(cfg.arm_hold_s / period - 1e-9))
        self.held = 0

    def inside(self, q1: float, q2: float) -> bool:
        return abs(q2) < self._angle and abs(q1 - self._ref) < self._stroke

    def update(self, q1: float, q2: float) -> bool:
        """True once the window has been held for ``arm_hold_s``."""
        self.held = self.held + 1 if self.inside(q1, q2) else 0
        return self.held >= self._need

    def clear(self) -> None:
        self.held = 0


class BadFrameCounter:
    """A run of ``limit`` bad frames in a row trips; one good frame clears the run."""

    __slots__ = ("limit", "run", "total")

    def __init__(self, limit: int):
        self.limit = limit
        self.run = 0
        self.total = 0

    def bad(self) -> bool:
        """Count one; True when the run has reached the limit."""
        self.run += 1
        self.total += 1
        return self.run >= self.limit

    def good(self) -> None:
        self.run = 0


class RecentEvents:
    """More than ``limit`` events within ``window`` seconds.

    The times of the last ``limit + 1`` events sit in a ring, so a count costs one store and
    one compare, and nothing is allocated.
    """

    __slots__ = ("_i", "_times", "limit", "window")

    def __init__(self, limit: int, window: float):
        self.limit = limit
        self.window = window
        self._times = array("d", [-math.inf] * (limit + 1))
        self._i = 0

    def add(self, t: float) -> bool:
        """Count one at time ``t``; True when it makes more than ``limit`` within the window."""
        times = self._times
        i = self._i
        times[i] = t
        i += 1
        if i == len(times):
            i = 0
        self._i = i
        return t - times[i] <= self.window  # times[i]: the oldest of the last limit + 1

    def recent(self, now: float) -> int:
        """Events within the window before ``now`` (off the loop: it reads the whole ring)."""
        return int(np.count_nonzero(now - np.frombuffer(self._times, dtype=float) <= self.window))

    def clear(self) -> None:
        for i in range(len(self._times)):
            self._times[i] = -math.inf


class OverrunWatch(RecentEvents):
    """More than ``limit`` overruns within ``window`` seconds: the loop cannot hold its rate.

    An overrun is a cycle woken a period or more late. One scheduling stall, however long, is
    one overrun (the loop skips the slots it missed); a rate the PC cannot hold gives one every
    few cycles, without end.
    """

    __slots__ = ()

    def overrun(self, t: float) -> bool:
        """Count one at time ``t``; True when it makes more than ``limit`` within the window."""
        return self.add(t)

    @classmethod
    def for_rate(cls, fraction: float, window: float, rate_hz: float) -> OverrunWatch:
        """More than ``fraction`` of the ``window * rate_hz`` periods in a window."""
        return cls(max(1, math.floor(fraction * window * rate_hz)), window)


# a command within this share of the valve span from min_voltage or max_voltage is at that rail
RAIL_BAND = 0.05


class ValveSwingWatch(RecentEvents):
    """More than ``limit`` rail-to-rail swings of the valve command within ``window`` seconds.

    A swing is the command reaching one rail (within :data:`RAIL_BAND` of the span) after it
    last touched the other. A loop that has lost its margin on the rig it meets (the pneumatic
    drive with an I/O delay: README "Safety") settles into a saturating oscillation, 0-10 V at
    20-30 Hz, 40 swings a second, while the angle still looks held; a flick recovery on a
    healthy loop made none. The valve, the slider's end caps and anyone near the rig should not
    live in that limit cycle, and nothing else trips on it.
    """

    __slots__ = ("_hi", "_lo", "_side")

    def __init__(self, limit: int, window: float, min_voltage: float, max_voltage: float):
        super().__init__(limit, window)
        band = RAIL_BAND * (max_voltage - min_voltage)
        self._lo, self._hi = min_voltage + band, max_voltage - band
        self._side = 0  # the rail touched last: -1 low, +1 high, 0 none since the last clear

    def command(self, volts: float, t: float) -> bool:
        """The command written at ``t``; True when it makes more than ``limit`` swings in the window."""
        side = -1 if volts <= self._lo else (1 if volts >= self._hi else 0)
        if side == 0 or side == self._side:
            return False
        last, self._side = self._side, side
        if last == 0:  # the first rail touched since the clear: no swing yet
            return False
        return self.add(t)

    def clear(self) -> None:
        super().clear()
        self._side = 0
