"""`pendctl start`: the daemon's wiring, the only place a backend meets the control path.

Order of events:

1. logs (writer thread), the cycle (design, calibration), the socket bound
   (refused if another daemon answers on it), signal handlers;
2. the backend opened: the null before anything else;
3. socket and monitor threads started, then real-time set up on this thread
   (so only the loop runs at SCHED_FIFO);
4. the loop (:class:`~pendctl.daemon.loop.FixedRateLoop`) calling
   :meth:`pendctl.runner.CycleRunner.tick`, the same object `pendctl simulate` uses;
5. on the way out, whatever the way (stop request, SIGTERM/SIGINT,
   exit_on_fault, an exception): the null, STOPPING=1, the backend closed
   (the null again), record streams flushed, the socket removed, a last event.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from typing import Any, TextIO

from drivers.base import Backend, DriverError
from drivers.factory import make_backend
from pendctl.calibration import load_zeros
from pendctl.config import LoadedConfig
from pendctl.control.cycle import ControlCycle
from pendctl.daemon import realtime
from pendctl.daemon.logs import LogWriter, get_logger
from pendctl.daemon.loop import FixedRateLoop, LoopNotRunning, LoopStats
from pendctl.daemon.monitor import Monitor
from pendctl.daemon.recorder import FlightRecorder
from pendctl.daemon.sdnotify import Notifier
from pendctl.daemon.server import ControlServer, Reply
from pendctl.design import design
from pendctl.design.lqr import DesignError
from pendctl.errors import UserError
from pendctl.runner import CycleRunner
from pendctl.telemetry import COLUMNS, Telemetry

MAX_FLICK_RADS = 50.0
MAX_RECORD_S = 24 * 3600.0


class ValveGuard:
    """The backend, remembering the last valve command; ``hold_null`` writes only the null.

    ``read`` is the backend's own bound method (no extra call per cycle).
    """

    def __init__(self, backend: Backend, null: float, hold_null: bool = False):
        self.backend = backend
        self.null = null
        self.hold_null = hold_null
        self.name = backend.name
        self.simulated = bool(getattr(backend, "simulated", False))
        self.read = backend.read
        self.last_v: float | None = None

    def open(self) -> None:
        self.backend.open()
        self.last_v = self.null

    def write(self, volts: float) -> None:
        if self.hold_null:
            volts = self.null
        self.backend.write(volts)
        self.last_v = volts

    def safe(self) -> None:
        self.backend.safe()
        self.last_v = self.null

    def close(self) -> None:
        self.backend.close()
        self.last_v = self.null

    def stats(self) -> dict[str, Any]:
        return self.backend.stats()


def telemetry_capacity(rate_hz: float, recorder_s: float) -> int:
    """Room for the flight recorder's span plus 5 s, so readers never race the writer."""
    return max(256, math.ceil((recorder_s + 5.0) * rate_hz))


class Daemon:
    def __init__(self, lc: LoadedConfig, backend: Backend | None = None,
                 tty: TextIO | None = None, log_stream: TextIO | None = None,
                 hold_null: bool = False):
        self.lc = lc
        cfg = self.cfg = lc.config
        self.rate_hz = cfg.controller.rate_hz
        self.tty = tty
        self.logs = LogWriter(log_stream)
        self.log = get_logger()
        self._backend_arg = backend
        self.hold_null = hold_null
        self.exit_code = 0
        self.stop_reason = ""
        self.started = time.monotonic()
        self.rt_steps: list[realtime.Step] = []
        self.notifier = Notifier.from_env()
        self._streams = 0
        self._streams_lock = threading.Lock()
        self.loop: FixedRateLoop  # built in run()

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        cfg, d = self.cfg, self.cfg.daemon
        zeros = load_zeros(self.lc)
        try:
            report = design(cfg)
        except DesignError as exc:
            raise UserError(f"pendctl: design failed: {exc}") from None
        self.cycle = ControlCycle(cfg, zeros, report)
        raw = self._backend_arg if self._backend_arg is not None else make_backend(cfg)
        self.raw_backend = raw
        self.backend = ValveGuard(raw, cfg.valve.null_voltage, self.hold_null)
        self.telemetry = Telemetry(telemetry_capacity(self.rate_hz, d.flight_recorder_s))
        self.runner = CycleRunner(self.backend, self.cycle, self.telemetry)  # type: ignore[arg-type]
        self.stats = LoopStats(round(10 * self.rate_hz))
        n = self.notifier
        self.loop = FixedRateLoop(
            self.cycle.period, self.runner.tick, self.stats,
            watchdog=n.watchdog, watchdog_interval=n.watchdog_interval,
            watchdog_max_late=cfg.limits.max_latency_ms * 1e-3, free_run=d.free_run,
            on_ready=lambda: n.ready(f"{self.cycle.state}, loop running at {self.rate_hz:g} Hz"))
        self.recorder = FlightRecorder(self.telemetry, self.lc.resolve(d.flight_recorder_dir),
                                       d.flight_recorder_s, self.rate_hz)
        self.server = ControlServer(str(self.lc.resolve(d.socket)), d.socket_group, self.dispatch, self.log)
        self.monitor = Monitor(self, d.status_interval_s, self.tty, self.on_trip)

    # ------------------------------------------------------------------ run
    def request_stop(self, reason: str) -> None:
        if not self.stop_reason:
            self.stop_reason = reason
        self.loop.request_stop()

    def _on_signal(self, signum: int, _frame: Any) -> None:
        # runs on the loop's thread: set a flag, nothing else (no logging here)
        self.request_stop(signal.Signals(signum).name)

    def run(self) -> int:
        self.logs.start()
        try:
            return self._run()
        finally:
            self.logs.close()

    def _run(self) -> int:
        log = self.log
        cfg = self.cfg
        log.info("starting", config=str(self.lc.path), overrides=self.lc.overrides, pid=os.getpid(),
                 backend=cfg.backend.kind, rate_hz=self.rate_hz, socket=cfg.daemon.socket)
        self._build()
        if cfg.daemon.free_run:
            self._check_free_run()
            log.warning("free_run", detail="daemon.free_run: the loop runs unpaced, simulated time "
                        "k * period; for pendctl simdaq --lockstep only, never a real rig")
        self.server.bind()  # before the backend: a second daemon must not touch the valve
        main = threading.current_thread() is threading.main_thread()
        old_handlers = {}
        try:
            if main:
                for sig in (signal.SIGTERM, signal.SIGINT):
                    old_handlers[sig] = signal.signal(sig, self._on_signal)
            try:
                self.backend.open()  # the null first
            except DriverError as exc:
                if isinstance(exc, UserError):
                    raise
                # e.g. a bridge that does not answer (wrong tty, simdaq not running, unpowered)
                raise UserError(f"pendctl: start: opening the {self.backend.name} backend: {exc.reason}: "
                                f"{exc}; the null was not confirmed, nothing started") from None
            log.info("backend_open", backend=self.backend.name, simulated=self.backend.simulated,
                     valve_v=self.backend.last_v)
            try:
                self.server.start()
                self.monitor.start()
                self._realtime()
                sys.setswitchinterval(0.0005)  # the loop gets the GIL back quickly on wake
                try:
                    self.loop.run()
                finally:
                    realtime.back_to_normal()
                    self._null_on_exit("safe", self.backend.safe)
            except BaseException as exc:
                if not isinstance(exc, UserError):
                    log.critical("loop_crashed", error=repr(exc), valve_v=self.backend.last_v)
                    self.exit_code = 1
                raise
            finally:
                self.notifier.stopping(f"stopping ({self.stop_reason or 'error'})")
                try:
                    self._null_on_exit("close", self.backend.close)  # the null again, then release
                finally:
                    self.monitor.stop()
                    self._flush_streams()
        finally:
            self.server.close()
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
            self.notifier.close()
        extra = {}
        rig = getattr(self.raw_backend, "rig", None)
        if rig is not None:
            extra["sim_valve_v"] = rig.valve_v  # what the simulated valve really got last
        log.info("stopped", reason=self.stop_reason, exit_code=self.exit_code,
                 valve_v=self.backend.last_v, cycles=self.stats.cycles, overruns=self.stats.overruns,
                 trips=self.cycle.latch.count, **extra)
        return self.exit_code

    def _check_free_run(self) -> None:
        """An unpaced loop on a real rig would run the gain at the wrong period: refuse it
        unless the far side is provably simulated (the lock-step sim backend, or a pty)."""
        b = self.cfg.backend
        if b.kind == "sim" and b.sim.mode == "lockstep":
            return
        if b.kind == "pcl812" and b.pcl812.transport == "serial":
            from drivers.pcl812.bridge import is_pseudo_terminal

            if is_pseudo_terminal(b.pcl812.device):
                return
        raise UserError(f"config error: {self.lc.path}: daemon.free_run: got true, expected false "
                        f"unless the rig is simulated in lock step (backend.sim.mode: lockstep, or "
                        f"pendctl simdaq --lockstep on a pseudo-terminal); {b.kind} "
                        f"{b.pcl812.device if b.kind == 'pcl812' else b.sim.mode} is not")

    def _null_on_exit(self, step: str, fn: Any) -> None:
        """The null on the way out. A link already gone (the trip that stopped us, or a pulled
        cable) must not turn a stop into a crash: say so, exit 1, and go."""
        try:
            fn()
        except DriverError as exc:
            self.exit_code = 1
            self.log.critical("null_not_confirmed", step=step, reason=exc.reason, error=str(exc),
                              valve_v=self.backend.last_v,
                              action="the valve may NOT be at its null: pendctl safe once the link "
                              "is back (a bridge with a watchdog nulls it on its own)")

    def _realtime(self) -> None:
        rt = self.cfg.daemon.realtime
        self.rt_steps = realtime.prepare(rt)
        for s in self.rt_steps:
            if s.applied:
                self.log.info("realtime", step=s.name, applied=True, detail=s.detail)
            elif rt.enabled:
                self.log.warning("realtime", step=s.name, applied=False, reason=s.detail,
                                 required=rt.required)
            else:
                self.log.info("realtime", step=s.name, applied=False, reason=s.detail)
        bad = realtime.refused(self.rt_steps)
        if rt.enabled and rt.required and bad:
            self.stop_reason = "realtime refused"
            raise UserError(f"pendctl: real-time required (daemon.realtime.required: true) but "
                            f"{bad[0].name} was refused: {bad[0].detail}")

    def _flush_streams(self, timeout: float = 1.0) -> None:
        end = time.monotonic() + timeout
        while self._streams and time.monotonic() < end:
            time.sleep(0.02)

    # ------------------------------------------------------------------ events
    def on_trip(self, count: int) -> None:
        """Monitor thread: one event, the flight recording, maybe exit."""
        latch = self.cycle.latch
        reason = latch.reason or "unknown"
        path = None
        try:
            path = str(self.recorder.dump(reason, count))
        except OSError as exc:
            self.log.error("flight_recorder_failed", dir=str(self.recorder.directory),
                           error=exc.strerror or repr(exc))
        self.log.error("trip", reason=reason, values=latch.values, t_s=latch.t, trips=count,
                       valve_v=self.backend.last_v, flight_recording=path,
                       action="exit" if self.cfg.daemon.exit_on_fault else "hold FAULT until pendctl reset")
        if self.cfg.daemon.exit_on_fault:
            self.exit_code = 1
            self.request_stop(f"trip ({reason}) with daemon.exit_on_fault")

    # ------------------------------------------------------------------ socket
    def status(self) -> dict[str, Any]:
        c = self.cycle.status()
        lim = self.cfg.limits
        return {
            "ok": True,
            "state": c["state"],
            "pid": os.getpid(),
            "uptime_s": time.monotonic() - self.started,
            "config": str(self.lc.path),
            "overrides": self.lc.overrides,
            "rate_hz": self.rate_hz,
            "backend": {"name": self.backend.name, "simulated": self.backend.simulated,
                        **self.backend.stats()},
            "loop": self.stats.summary(),
            "cycle": c,
            "trip": c["trip"],
            "window": {"arm_angle_rad": lim.arm_angle, "arm_stroke_m": lim.arm_stroke,
                       "arm_hold_s": lim.arm_hold_s},
            "runner": {"errors": self.runner.errors, "last_error": self.runner.last_error,
                       "bad_frames_total": self.runner.bad_frames.total},
            "realtime": [s.as_dict() for s in self.rt_steps],
            "notify": {"enabled": self.notifier.enabled, "sent": self.notifier.sent,
                       "dropped": self.notifier.dropped, "watchdogs": self.loop.watchdogs},
            "flight_recordings": list(self.recorder.written),
            "telemetry_samples": self.telemetry.count,
        }

    def dispatch(self, req: dict[str, Any]) -> Reply:
        cmd = req["cmd"]
        try:
            if cmd == "status":
                return self.status()
            if cmd == "stop":
                self.log.info("stop_requested", by="socket")
                self.request_stop("pendctl stop")
                return {"ok": True, "stopping": True, "pid": os.getpid()}
            if cmd == "reset":
                return self._reset()
            if cmd == "flick":
                return self._flick(req.get("dw"))
            if cmd == "sim_upright":
                return self._sim_upright()
            if cmd == "record":
                return self._record(req.get("duration"))
        except LoopNotRunning as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": False, "error": f"unknown request {cmd!r}, expected one of status, stop, reset, "
                                      "flick, record"}

    def _reset(self) -> dict[str, Any]:
        cycle = self.cycle

        def do() -> tuple[bool, str]:
            was = cycle.latch.reason
            return cycle.reset(), was

        done, was = self.loop.call(do)
        if not done:
            return {"ok": True, "reset": False, "state": cycle.state,
                    "message": f"no fault latched (state {cycle.state}); nothing to reset"}
        self.log.info("reset", was=was, by="socket")
        return {"ok": True, "reset": True, "was": was, "state": cycle.state,
                "message": "FAULT cleared; IDLE until the pendulum is held inside the capture window"}

    def _sim_only(self, what: str) -> str:
        if not self.backend.simulated:
            return (f"refused: {what} exists only on the simulated rig (backend.kind: sim); this "
                    f"daemon drives the {self.backend.name} backend")
        return ""

    def _flick(self, dw: Any) -> dict[str, Any]:
        why = self._sim_only("flick")
        if why or not hasattr(self.raw_backend, "flick"):
            return {"ok": False, "error": why or "refused: this backend cannot flick"}
        if isinstance(dw, bool) or not isinstance(dw, int | float) or not math.isfinite(dw) \
                or abs(dw) > MAX_FLICK_RADS:
            return {"ok": False, "error": f"dw: got {dw!r}, expected rad/s within +-{MAX_FLICK_RADS:g}"}
        self.loop.call(lambda: self.raw_backend.flick(float(dw)))
        self.log.info("flick", dw_rads=dw, state=self.cycle.state)
        return {"ok": True, "dw": dw, "state": self.cycle.state}

    def _sim_upright(self) -> dict[str, Any]:
        """Simulated rig only (a test and demo aid): stand the pendulum upright at rest, slider
        centred, as a person's hands would before a reset."""
        why = self._sim_only("sim_upright")
        rig = getattr(self.raw_backend, "rig", None)
        if why or rig is None:
            return {"ok": False, "error": why or "refused: this backend has no simulated rig"}
        ref = self.cfg.controller.slider_reference
        self.loop.call(lambda: rig.plant.set_state((ref, 0.0, 0.0, 0.0, 0.0)))
        self.log.info("sim_upright", state=self.cycle.state)
        return {"ok": True, "state": self.cycle.state}

    def _record(self, duration: Any) -> Reply:
        if isinstance(duration, bool) or not isinstance(duration, int | float) \
                or not (0 < duration <= MAX_RECORD_S):
            return {"ok": False, "error": f"duration: got {duration!r}, expected seconds in "
                                          f"(0, {MAX_RECORD_S:g}]"}
        if not self.loop.running:
            return {"ok": False, "error": "the control loop is not running"}
        return self._stream(float(duration))

    def _stream(self, duration: float):
        tel = self.telemetry
        want = max(1, round(duration * self.rate_hz))
        with self._streams_lock:
            self._streams += 1
        try:
            count = tel.count
            sent = dropped = 0
            yield {"ok": True, "columns": list(COLUMNS), "rate_hz": self.rate_hz, "samples": want}
            reason = "duration"
            while sent < want:
                time.sleep(0.05)
                stopped = not self.loop.running
                rows, new = tel.since(count)
                dropped += (new - count) - len(rows)
                count = new
                rows = rows[: want - sent]
                if len(rows):
                    sent += len(rows)
                    yield {"rows": rows.tolist()}
                if stopped:
                    reason = "daemon stopping"
                    break
            yield {"end": True, "samples": sent, "dropped": dropped, "reason": reason}
        finally:
            with self._streams_lock:
                self._streams -= 1
