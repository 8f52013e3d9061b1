"""`pendctl start`: the daemon's wiring, the only place a backend meets the control path.

Order of events:

1. the cycle (design, calibration), the backend object (`pendctl start` has run
   :func:`pendctl.preflight.preflight` before: a bad config, socket path or
   recorder folder is one line and nothing is touched);
2. the stop signals handled (:data:`STOP_SIGNALS`): from here on every way out
   below is a controlled stop;
3. the socket's folder (only the default runtime folder is created), the lock
   ``<socket>.lock`` (one daemon per socket, :mod:`pendctl.daemon.lock`), then
   the socket bound;
4. with ``daemon.metrics``, the Prometheus exporter process started and listening
   (:mod:`pendctl.daemon.metrics`: a port taken is one line, nothing touched; started
   here, before real time, it is not SCHED_FIFO, not mlocked, not on the loop's CPU);
   the backend opened: the null before anything else (the backend locks the
   device itself: a second daemon on another socket cannot open the same card).
   Only now is anything logged, so a start that fails is the error line alone;
5. socket and monitor threads started, then real-time set up on this thread
   (so only the loop runs at SCHED_FIFO);
6. the loop (:class:`~pendctl.daemon.loop.FixedRateLoop`) calling
   :meth:`pendctl.runner.CycleRunner.tick`, the same object `pendctl simulate` uses;
7. on the way out, whatever the way (stop request, a signal, exit_on_fault, an
   exception): the null, STOPPING=1, the backend closed (the null again), record
   streams flushed, the socket removed, one ``stopped`` event, the lock released.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from drivers.base import Backend, DriverError
from drivers.factory import make_backend
from pendctl.calibration import load_zeros
from pendctl.config import DaemonConfig, LoadedConfig
from pendctl.control.cycle import ControlCycle
from pendctl.control.safety import FAULT
from pendctl.daemon import realtime
from pendctl.daemon.free_run import check_free_run
from pendctl.daemon.lock import InstanceLock
from pendctl.daemon.logs import LogWriter, get_logger
from pendctl.daemon.loop import FixedRateLoop, LoopNotRunning, LoopStats
from pendctl.daemon.monitor import Monitor
from pendctl.daemon.recorder import FlightRecorder
from pendctl.daemon.requests import check
from pendctl.daemon.sdnotify import Notifier
from pendctl.daemon.server import ControlServer, Lossy, Reply
from pendctl.design import design
from pendctl.design.lqr import DesignError
from pendctl.errors import UserError
from pendctl.runner import CycleRunner
from pendctl.telemetry import COLUMNS, Telemetry, pack_rows, telemetry_capacity

DEFAULT_RUNTIME_DIR = Path(DaemonConfig().socket).parent  # /run/pendctl: the only folder created
MAX_TRIP_MARKS = 64
STREAM_POLL_S = 0.05  # a stream looks at the ring this often
STREAM_PART_ROWS = 50  # rows a stream part holds at most


def _signals(*names: str) -> tuple[int, ...]:
    return tuple(int(getattr(signal, n)) for n in names if hasattr(signal, n))


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:  # real-time signals between SIGRTMIN and SIGRTMAX have no member
        return f"SIGRTMIN+{signum - signal.SIGRTMIN}"


# Every signal whose default action ends the process and that a handler can continue from:
# each one is a controlled stop (the null, STOPPING=1, the backend closed, the socket removed,
# one ``stopped`` event naming it). Left out: KILL and STOP (cannot be caught); SEGV, BUS, FPE,
# ILL, TRAP, SYS (synchronous faults: a handler that returns runs into them again; the unit's
# ExecStopPost=pendctl safe writes the null after those). PIPE and XFSZ are ignored by CPython
# from start-up (a write to a closed client is an EPIPE, a full file an EFBIG): they are handled
# only where they would kill, i.e. when started with their default action restored.
STOP_SIGNALS = _signals("SIGHUP", "SIGINT", "SIGTERM", "SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGALRM",
                        "SIGABRT", "SIGVTALRM", "SIGPROF", "SIGIO", "SIGPWR", "SIGXCPU", "SIGSTKFLT") \
    + tuple(range(signal.SIGRTMIN, signal.SIGRTMAX + 1))
IF_DEFAULT = _signals("SIGPIPE", "SIGXFSZ")
# Exit 0 after the signals systemd counts as a clean end by default (a death by HUP, INT, TERM or
# PIPE, like exit 0, is "success" to it; HUP is a closed terminal, INT a Ctrl-C, TERM systemctl
# stop). Any other signal is unexpected (nobody should send USR1 or ALRM to this daemon): it
# still stops at the null, but exits 128 + n as the shell reports a death by signal n, so that
# systemd counts a failure (and Restart=on-failure brings the daemon back IDLE, at the null).
CLEAN_SIGNALS = frozenset(_signals("SIGHUP", "SIGINT", "SIGTERM", "SIGPIPE"))


def signal_exit_status(signum: int) -> int:
    """The exit status after a controlled stop on ``signum`` (see :data:`CLEAN_SIGNALS`)."""
    return 0 if signum in CLEAN_SIGNALS else 128 + signum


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
        self.stop_signal: int | None = None
        self.started = time.monotonic()
        self.rt_steps: list[realtime.Step] = []
        self.notifier = Notifier.from_env()
        self._streams = 0
        self._streams_lock = threading.Lock()
        # (trip number, t_s, reason) of the last MAX_TRIP_MARKS trips, appended by the monitor:
        # the flight recorder's and the streams' trip markers
        self.trip_marks: list[tuple[int, float, str]] = []
        self.loop: FixedRateLoop  # built in run()
        self.metrics: Any = None  # a pendctl.daemon.metrics.Metrics with daemon.metrics.enabled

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
            spin=d.realtime.spin_us * 1e-6,
            on_ready=lambda: n.ready(f"{self.cycle.state}, loop running at {self.rate_hz:g} Hz"))
        self.recorder = FlightRecorder(self.telemetry, self.lc.resolve(d.flight_recorder_dir),
                                       d.flight_recorder_s, self.rate_hz)
        sock = str(self.lc.resolve(d.socket))
        self.server = ControlServer(sock, d.socket_group, self.dispatch, self.log,
                                    create_folder=Path(sock).parent == DEFAULT_RUNTIME_DIR)
        self.lock = InstanceLock(sock)
        self.monitor = Monitor(self, d.status_interval_s, self.tty, self.on_trip)
        if d.metrics.enabled:
            from pendctl.daemon.metrics import Metrics

            self.metrics = Metrics(self)  # its exporter process starts in run()

    # ------------------------------------------------------------------ run
    def request_stop(self, reason: str) -> None:
        if not self.stop_reason:
            self.stop_reason = reason
        self.loop.request_stop()

    def _on_signal(self, signum: int, _frame: Any) -> None:
        # runs on the loop's thread between two bytecodes: set flags, nothing else (no logging)
        if self.stop_signal is None:
            self.stop_signal = signum
        self.request_stop(signal_name(signum))

    def _handle_signals(self) -> dict[int, Any]:
        """Every stop signal a controlled stop; returns the handlers to put back."""
        if threading.current_thread() is not threading.main_thread():
            return {}
        old = {}
        for sig in STOP_SIGNALS + IF_DEFAULT:
            try:
                was = signal.getsignal(sig)
                if sig in IF_DEFAULT and was is not signal.SIG_DFL:
                    continue  # ignored (CPython's default for these): it would not kill
                old[sig] = signal.signal(sig, self._on_signal)
            except (OSError, ValueError):  # not catchable on this platform
                continue
        return old

    def run(self) -> int:
        self.logs.start()
        try:
            return self._run()
        finally:
            self.logs.close()

    def _run(self) -> int:
        self._build()
        check_free_run(self.lc)  # preflight's rule too, also for a Daemon built without the CLI
        old_handlers = self._handle_signals()
        try:
            self.server.prepare_folder()
            self.lock.acquire()  # before the socket is touched: one daemon per socket
            try:
                self.server.bind()  # before the backend: a second daemon must not touch the valve
                try:
                    if self.metrics is not None:
                        self.metrics.start()  # a port taken: one line, the valve untouched
                    self._open_backend()
                    self._serve_and_loop()
                finally:
                    if self.metrics is not None:
                        self.metrics.close()
                    self.server.close()
                self._log_stopped()
            finally:
                self.lock.release()
        finally:
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
            self.notifier.close()
        return self.exit_code

    def _open_backend(self) -> None:
        try:
            self.backend.open()  # the null first
        except DriverError as exc:
            if isinstance(exc, UserError):
                raise
            # e.g. a bridge that does not answer (wrong tty, simdaq not running, unpowered)
            raise UserError(f"pendctl: start: opening the {self.backend.name} backend: {exc.reason}: "
                            f"{exc}; the null was not confirmed, nothing started") from None
        # the first events: a start that failed before here is its error line alone
        cfg, log = self.cfg, self.log
        log.info("starting", config=str(self.lc.path), overrides=self.lc.overrides, pid=os.getpid(),
                 backend=cfg.backend.kind, rate_hz=self.rate_hz, socket=self.server.path)
        if cfg.daemon.free_run:
            log.warning("free_run", detail="daemon.free_run: the loop runs unpaced, simulated time "
                        "k * period; for pendctl simdaq --lockstep only, never a real rig")
        log.info("backend_open", backend=self.backend.name, simulated=self.backend.simulated,
                 valve_v=self.backend.last_v)
        if self.metrics is not None:
            log.info("metrics", listen=self.metrics.listen, path="/metrics",
                     exporter_pid=self.metrics.exporter.pid)

    def _serve_and_loop(self) -> None:
        log = self.log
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

    def _log_stopped(self) -> None:
        if self.stop_signal is not None and self.exit_code == 0:
            self.exit_code = signal_exit_status(self.stop_signal)
        extra: dict[str, Any] = {}
        if self.stop_signal is not None:
            extra["signal"] = signal_name(self.stop_signal)
        rig = getattr(self.raw_backend, "rig", None)
        if rig is not None:
            extra["sim_valve_v"] = rig.valve_v  # what the simulated valve really got last
        self.log.info("stopped", reason=self.stop_reason, exit_code=self.exit_code,
                      valve_v=self.backend.last_v, cycles=self.stats.cycles,
                      overruns=self.stats.overruns, trips=self.cycle.latch.count, **extra)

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
        """Monitor thread: the trip event and exit_on_fault first, then the flight recording.

        The null was written by the cycle that tripped; nothing here waits for it. A recorder
        that fails, in whatever way (a full disk, a folder gone, a bug), is one
        ``flight_recorder_failed`` event after the trip's."""
        latch = self.cycle.latch
        reason = latch.reason or "unknown"
        exit_now = self.cfg.daemon.exit_on_fault
        self.log.error("trip", reason=reason, values=latch.values, t_s=latch.t, trips=count,
                       valve_v=self.backend.last_v,
                       action="exit" if exit_now else "hold FAULT until pendctl reset")
        self.trip_marks = [*self.trip_marks[-(MAX_TRIP_MARKS - 1):], (count, latch.t, reason)]
        if self.metrics is not None:
            self.metrics.trip(reason)
        if exit_now:
            self.exit_code = 1
            self.request_stop(f"trip ({reason}) with daemon.exit_on_fault")
        try:
            path = self.recorder.dump(reason, count, [(t, r) for _, t, r in self.trip_marks])
        except Exception as exc:
            err = exc.strerror if isinstance(exc, OSError) and exc.strerror else repr(exc)
            self.log.error("flight_recorder_failed", dir=str(self.recorder.directory)[:200],
                           error=str(err)[:200], trip=count)
        else:
            self.log.info("flight_recording", path=str(path), trip=count, reason=reason)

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
                       "arm_hold_s": lim.arm_hold_s, **c["window"]},
            "runner": {"errors": self.runner.errors, "last_error": self.runner.last_error,
                       "bad_frames_total": self.runner.bad_frames.total},
            "realtime": [s.as_dict() for s in self.rt_steps],
            "notify": {"enabled": self.notifier.enabled, "sent": self.notifier.sent,
                       "dropped": self.notifier.dropped, "watchdogs": self.loop.watchdogs},
            "socket": self.server.stats(),
            "flight_recordings": list(self.recorder.written),
            "telemetry_samples": self.telemetry.count,
            **({"metrics": self.metrics.status()} if self.metrics is not None else {}),
        }

    def dispatch(self, req: dict[str, Any]) -> Reply:
        args, error = check(req)
        if error:
            return {"ok": False, "error": error}
        cmd = req["cmd"]
        try:
            if cmd == "status":
                return self.status()
            if cmd == "stop":
                return self._stop()
            if cmd == "reset":
                return self._reset()
            if cmd == "flick":
                return self._flick(args["dw"])
            if cmd == "sim_upright":
                return self._sim_upright()
            if cmd == "excite":
                return self._running() or self._excite(args["experiment"])
            if cmd == "stream":
                return self._running() or self._watch(args["history"])
            return self._running() or self._stream(args["duration"])
        except LoopNotRunning as exc:
            return {"ok": False, "error": str(exc)}

    def _stop(self):
        """A stream of one line: the reply is sent before the stop is requested, so the stop
        cannot close the connection ahead of its own reply."""
        self.log.info("stop_requested", by="socket")
        yield {"ok": True, "stopping": True, "pid": os.getpid()}
        self.request_stop("pendctl stop")

    def _reads_failing(self) -> str:
        """'' if the backend's reads reach the cycle now; else why not (a reset would trip again
        on the next read). Two looks a few periods apart, on the loop thread."""
        cycle = self.cycle

        def counts() -> tuple[int, int, int]:
            return self.stats.cycles, cycle.cycles, self.runner.bad_frames.run

        a = self.loop.call(counts)
        time.sleep(max(0.05, 4 * cycle.period))
        b = self.loop.call(counts)
        ticks, reads = b[0] - a[0], b[1] - a[1]
        if reads < ticks or b[2]:
            return (f"the backend's reads are failing ({reads} of {ticks} cycles read; last error "
                    f"{self.runner.last_error[:120] or 'none'}); fix the link or the card, then reset")
        return ""

    def _reset(self) -> dict[str, Any]:
        cycle = self.cycle
        if cycle.state != FAULT:
            return {"ok": True, "reset": False, "state": cycle.state,
                    "message": f"no fault latched (state {cycle.state}); nothing to reset"}
        why = self._reads_failing()

        def do() -> tuple[bool, str, str]:
            if cycle.state != FAULT:
                return False, "", ""
            refusal = why or cycle.reset_refusal()
            if refusal:
                return False, cycle.latch.reason, refusal
            was = cycle.latch.reason
            return cycle.reset(), was, ""

        done, was, refusal = self.loop.call(do)
        if refusal:
            self.log.warning("reset_refused", fault=was, why=refusal, by="socket")
            return {"ok": False, "error": f"refused, {was} fault still latched: {refusal}"}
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

    def _flick(self, dw: float) -> dict[str, Any]:
        why = self._sim_only("flick")
        if why or not hasattr(self.raw_backend, "flick"):
            return {"ok": False, "error": why or "refused: this backend cannot flick"}
        self.loop.call(lambda: self.raw_backend.flick(dw))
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

    def _running(self) -> dict[str, Any] | None:
        """None while the loop runs; else the refusal a stream gets."""
        return None if self.loop.running else {"ok": False, "error": "the control loop is not running"}

    def _poll(self, count: int) -> Iterator[tuple[np.ndarray, int, bool]]:
        """Every STREAM_POLL_S, on the socket thread: (the rows pushed since the last look, the
        rows the ring overwrote before they were read, the loop stopped); ends after the look
        that saw the loop stopped."""
        tel = self.telemetry
        while True:
            time.sleep(STREAM_POLL_S)
            stopped = not self.loop.running
            rows, new = tel.since(count)
            lost = (new - count) - len(rows)
            count = new
            yield rows, lost, stopped
            if stopped:
                return

    def _new_trips(self, seen: int) -> tuple[list[dict[str, Any]], int]:
        """The trip marks after trip number ``seen``, and the last number."""
        marks = [m for m in self.trip_marks if m[0] > seen]
        return [{"n": n, "t_s": t, "reason": r} for n, t, r in marks], (marks[-1][0] if marks else seen)

    @contextlib.contextmanager
    def _counted(self) -> Iterator[None]:
        """A stream open: the stop waits (a second at most) for it to send its end."""
        with self._streams_lock:
            self._streams += 1
        try:
            yield
        finally:
            with self._streams_lock:
                self._streams -= 1

    def _stream(self, duration: float):
        want = max(1, round(duration * self.rate_hz))
        with self._counted():
            sent = dropped = 0
            seen = self.cycle.latch.count
            yield {"ok": True, "columns": list(COLUMNS), "rate_hz": self.rate_hz, "samples": want}
            reason = "duration"
            for rows, lost, stopped in self._poll(self.telemetry.count):
                dropped += lost
                rows = rows[: want - sent]
                trips, seen = self._new_trips(seen)
                if len(rows) or trips:
                    sent += len(rows)
                    yield {"rows": rows.tolist(), **({"trips": trips} if trips else {})}
                if stopped:
                    reason = "daemon stopping"
                    break
                if sent >= want:
                    break
            yield {"end": True, "samples": sent, "dropped": dropped, "reason": reason}

    def _watch(self, history: float):
        """``stream``: open-ended and lossy (pendctl scope). The last ``history`` seconds first,
        then every STREAM_POLL_S the new rows, the state and the trips since; a part the client
        is too slow to take is dropped and counted (its trips go out with the next part).

        The rows go as base64 of little-endian float64 (:func:`pendctl.telemetry.pack_rows`),
        at most STREAM_PART_ROWS a part: json.dumps of 50 rows of floats holds the GIL in C
        for about 0.7 ms (off the loop's thread, not off its interpreter: a wake-up meeting it
        waits), the packed rows about 0.04 ms."""
        tel = self.telemetry
        with self._counted():
            back = max(0, min(round(history * self.rate_hz), tel.count,
                              tel.capacity - round(self.rate_hz)))  # what the ring surely holds
            start = tel.count - back
            seen = self.cycle.latch.count
            if back:  # the trips inside the history too
                earlier = [m for m in self.trip_marks if m[1] >= tel.time_of(start)]
                seen = earlier[0][0] - 1 if earlier else seen
            yield {"ok": True, "columns": list(COLUMNS), "rate_hz": self.rate_hz,
                   "state": self.cycle.state, "lossy": True}
            dropped = 0
            pending: list[dict[str, Any]] = []
            for rows, lost, stopped in self._poll(start):
                dropped += lost
                trips, seen = self._new_trips(seen)
                pending += trips
                for i in range(0, max(1, len(rows)), STREAM_PART_ROWS):
                    chunk = rows[i:i + STREAM_PART_ROWS]
                    part = Lossy(rows_f8=pack_rows(chunk), state=self.cycle.state, dropped=dropped,
                                 trips=pending)
                    if (yield part):
                        pending = []
                    else:
                        dropped += len(chunk)
                if stopped:
                    break
            yield {"end": True, "dropped": dropped, "reason": "daemon stopping", "trips": pending}

    # ------------------------------------------------------------------ experiments
    def _excite(self, name: str) -> Reply:
        """A bring-up experiment (pendctl/ident) from IDLE, streamed as ``record`` streams until
        it ends: done (IDLE at the null), a trip (FAULT, the null), or its client gone (aborted:
        IDLE at the null, so Ctrl-C on `pendctl excite` stops the excitation)."""
        from pendctl.ident.experiments import make_experiment

        exp = make_experiment(self.cfg, name)  # precomputed here, off the loop
        why = self.loop.call(lambda: self.cycle.start_experiment(exp))
        if why:
            self.log.warning("excite_refused", experiment=name, why=why)
            return {"ok": False, "error": f"refused: {why}"}
        self.log.info("experiment_started", experiment=name, excitation_s=exp.duration_s)
        return self._excite_stream(exp)

    def _excite_stream(self, exp: Any):
        rec, cycle = exp.record, self.cycle
        sent = 0
        with self._counted():
            try:
                yield {"ok": True, "columns": list(COLUMNS), "rate_hz": self.rate_hz,
                       "experiment": exp.name, "excitation_s": exp.duration_s,
                       "rig_state": exp.rig_state}
                while True:
                    time.sleep(0.05)
                    ended = bool(exp.outcome) or not self.loop.running
                    if ended:
                        time.sleep(0.05)  # the row of the cycle that ended it
                    rows, sent = rec.since(sent)
                    if len(rows):
                        yield {"rows": rows.tolist()}
                    if ended:
                        break
                latch = cycle.latch
                trip = ({"reason": latch.reason, "values": latch.values, "t": latch.t}
                        if exp.outcome.startswith("trip") else None)
                yield {"end": True, "outcome": exp.outcome or "aborted: the daemon is stopping",
                       "samples": sent, "trip": trip}
            finally:
                if not exp.outcome:  # its client went away, or the daemon stops: IDLE at the null
                    with contextlib.suppress(LoopNotRunning):
                        self.loop.call(lambda: cycle.end_experiment("aborted: its client went away")
                                       if cycle.experiment is exp else None)
                self.log.info("experiment_ended", experiment=exp.name,
                              outcome=exp.outcome or "aborted", samples=rec.count,
                              valve_v=self.backend.last_v)
