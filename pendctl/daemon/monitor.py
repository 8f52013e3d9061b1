"""The monitor thread: watches the loop from outside and does the slow work.

Polls at 20 Hz (never touching the loop's timing): logs state changes and trips
(one event with the reason and the values), has the flight recorder write its
file, sends STATUS= to systemd, stops the daemon on a trip if
``daemon.exit_on_fault``, and once every ``status_interval_s`` prints the
terminal status line or logs one statistics event.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

POLL_S = 0.05


def format_line(st: dict[str, Any]) -> str:
    """A readable one-line status from a ``status`` reply."""
    c = st.get("cycle", {})
    loop = st.get("loop", {})
    parts = [f"{st.get('state', '?'):<7}"]
    for key, fmt in (("angle_deg", "angle {:+6.2f} deg"), ("slider_m", "slider {:+6.1f} mm"),
                     ("valve_v", "valve {:5.2f} V")):
        v = c.get(key)
        if isinstance(v, int | float) and math.isfinite(v):
            parts.append(fmt.format(v * 1e3 if key == "slider_m" else v))
    w = loop.get("wake_ms")
    if w:
        parts.append(f"wake p99 {w['p99']:.2f} max {w['max']:.1f} ms")
    cu = loop.get("compute_us")
    if cu:
        parts.append(f"compute p50 {cu['p50']:.0f} us")
    parts.append(f"overruns {loop.get('overruns', 0)}")
    up = st.get("uptime_s")
    if isinstance(up, int | float):
        parts.append(f"up {up:.0f} s")
    trip = st.get("trip")
    if trip:
        parts.append(f"TRIP {trip.get('reason')} (pendctl reset)")
    return "  ".join(parts)


class Monitor:
    def __init__(self, daemon: Any, interval_s: float, tty: TextIO | None,
                 on_trip: Callable[[int], None]):
        self.d = daemon
        self.interval = interval_s
        self.tty = tty
        self.on_trip = on_trip
        self._stop = threading.Event()
        self._state: str | None = None
        self._trips = 0
        self._ready_logged = False
        self.thread = threading.Thread(target=self._run, name="pendctl-monitor", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join(5.0)
        self.check()  # a trip in the very last cycles still gets its event and recording

    def _run(self) -> None:
        next_stats = time.monotonic() + self.interval
        while not self._stop.wait(POLL_S):
            try:
                self.check()
                now = time.monotonic()
                if now >= next_stats:
                    next_stats = now + self.interval
                    self.stats()
            except Exception as exc:  # the monitor must outlive a bug in a report
                self.d.log.error("monitor_failed", error=repr(exc))

    def check(self) -> None:
        d = self.d
        cycle = d.cycle
        if not self._ready_logged and d.loop.stats.cycles > 0:
            self._ready_logged = True
            d.log.info("loop_running", rate_hz=d.rate_hz, notify=d.notifier.enabled,
                       watchdog_s=d.notifier.watchdog_interval * 2 or None)
        count = cycle.latch.count
        if count != self._trips:
            self._trips = count
            self.on_trip(count)
        state = cycle.state
        if state != self._state:
            if self._state is not None:
                d.log.info("state", state=state, was=self._state, arms=cycle.arms)
            self._state = state
            d.notifier.status(self.status_text())

    def status_text(self) -> str:
        d = self.d
        st = d.cycle.state
        trip = d.cycle.latch.reason if d.cycle.latch.tripped else ""
        return f"{st}{' (' + trip + ')' if trip else ''}, {d.rate_hz:g} Hz, overruns {d.loop.stats.overruns}"

    def stats(self) -> None:
        d = self.d
        if d.loop.stats.cycles == 0:
            return  # not running yet: nothing to report
        d.notifier.status(self.status_text())
        if self.tty is not None:
            self.tty.write(format_line(d.status()) + "\n")
            self.tty.flush()
            return
        s = d.loop.stats.summary()
        w = s.get("wake_ms", {})
        c = s.get("compute_us", {})
        d.log.info("loop_stats", state=d.cycle.state, cycles=s["cycles"], overruns=s["overruns"],
                   missed=s["missed_periods"], wake_p50_ms=round(w.get("p50", 0.0), 3),
                   wake_p99_ms=round(w.get("p99", 0.0), 3), wake_max_ms=round(w.get("max", 0.0), 3),
                   compute_p50_us=round(c.get("p50", 0.0), 1), compute_p99_us=round(c.get("p99", 0.0), 1),
                   compute_max_us=round(c.get("max", 0.0), 1))
