"""The loop, its statistics, the socket's permissions, sd_notify and real-time steps, in process.

Real clock, real sockets, the real control path on the simulated rig. Timing
assertions are one-sided and generous (this VM stalls several ms).
"""

from __future__ import annotations

import math
import os
import socket
import stat
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.sim.backend import SimBackend
from pendctl.config import load_config
from pendctl.control.cycle import ControlCycle
from pendctl.daemon import realtime
from pendctl.daemon.loop import FixedRateLoop, LoopNotRunning, LoopStats
from pendctl.daemon.sdnotify import Notifier
from pendctl.daemon.server import ControlServer
from pendctl.errors import UserError
from pendctl.runner import CycleRunner
from pendctl.telemetry import Telemetry

CONFIG = Path(__file__).resolve().parent.parent / "config" / "pendulum.yaml"


class _NoLog:
    def __getattr__(self, _name):
        return lambda *a, **k: None


def test_stats_percentiles_and_extremes():
    s = LoopStats(100)
    for i in range(250):  # wraps: the window keeps the last 100
        s.record(i * 1e-6, 2 * i * 1e-6)
    out = s.summary()
    assert out["cycles"] == 250 and out["window"] == 100
    w = out["wake_ms"]
    assert w["min"] == pytest.approx(0.0) and w["max"] == pytest.approx(249e-3)
    assert w["p50"] == pytest.approx(np.percentile(np.arange(150, 250), 50) * 1e-3)
    assert out["compute_us"]["p99"] == pytest.approx(np.percentile(2 * np.arange(150, 250), 99))


def test_a_stall_is_counted_and_skipped_not_caught_up():
    period = 0.01
    ticks: list[tuple[float, float]] = []

    def tick(t, late):
        ticks.append((t, late))
        if len(ticks) == 5:
            time.sleep(0.075)  # a stall of 7.5 periods

    stats = LoopStats(1000)
    loop = FixedRateLoop(period, tick, stats, freeze_gc=False)
    threading.Timer(0.6, loop.request_stop).start()
    loop.run()
    assert stats.overruns >= 1
    assert stats.missed >= 6
    late_after = ticks[5][1]
    assert late_after >= 0.06  # the true lateness is passed on (so max_latency_ms can trip)
    # no burst: the cycles after the stall keep the period apart (bar the VM's own stalls)
    gaps = np.diff([t for t, _ in ticks[5:15]])
    assert np.median(gaps) > 0.5 * period
    assert len(ticks) <= 0.6 / period - 6 + 3


def test_commands_run_on_the_loop_thread_between_cycles():
    seen = {}

    def tick(_t, _late):
        seen.setdefault("loop", threading.get_ident())

    loop = FixedRateLoop(0.005, tick, LoopStats(100), freeze_gc=False)
    th = threading.Thread(target=loop.run)
    with pytest.raises(LoopNotRunning):
        loop.call(lambda: 1)
    th.start()
    try:
        end = time.monotonic() + 10
        while not loop.running and time.monotonic() < end:
            time.sleep(0.01)
        assert loop.call(threading.get_ident) == seen["loop"] != threading.get_ident()
        with pytest.raises(ZeroDivisionError):
            loop.call(lambda: 1 / 0)
    finally:
        loop.request_stop()
        th.join(10)


def test_lateness_beyond_the_limit_trips_through_the_real_control_path():
    lc = load_config(CONFIG, ["limits.arm_hold_s=0.05", "limits.max_latency_ms=20"])
    cfg = lc.config
    backend = SimBackend(cfg)
    cycle = ControlCycle(cfg)
    runner = CycleRunner(backend, cycle, Telemetry(1000))
    state = {"stalled": False}

    def tick(t, late):
        runner.tick(t, late)
        if cycle.state == "RUNNING" and not state["stalled"] and cycle.cycles > 40:
            state["stalled"] = True
            time.sleep(0.08)
        if cycle.state == "FAULT":
            loop.request_stop()

    loop = FixedRateLoop(cycle.period, tick, LoopStats(1000), freeze_gc=False)
    threading.Timer(20, loop.request_stop).start()
    backend.open()
    try:
        loop.run()
    finally:
        backend.close()
    assert cycle.latch.reason == "latency"
    assert cycle.latch.values["late_ms"] > 20
    assert backend.rig.valve_v == cfg.valve.null_voltage


def test_socket_permissions_owner_only_or_group(tmp_path):
    path = str(tmp_path / "p.sock")
    srv = ControlServer(path, None, lambda r: {"ok": True}, _NoLog())
    srv.bind()
    try:
        st = os.stat(path)
        assert stat.S_ISSOCK(st.st_mode) and st.st_mode & 0o777 == 0o600
    finally:
        srv.close()
    assert not os.path.exists(path)
    import grp

    group = grp.getgrgid(os.getgid()).gr_name
    srv = ControlServer(path, group, lambda r: {"ok": True}, _NoLog())
    srv.bind()
    try:
        st = os.stat(path)
        assert st.st_mode & 0o777 == 0o660 and st.st_gid == os.getgid()
    finally:
        srv.close()


def test_socket_answers_bad_json_and_unknown_requests(tmp_path):
    path = str(tmp_path / "q.sock")
    srv = ControlServer(path, None, lambda r: {"ok": True, "echo": r["cmd"]}, _NoLog())
    srv.bind()
    srv.start()
    try:
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.settimeout(5)
        c.connect(path)
        f = c.makefile("rwb")
        for line, want in ((b"not json\n", b'"ok": false'), (b'{"cmd": "x"}\n', b'"echo": "x"'),
                           (b"[1, 2]\n", b'"ok": false')):
            f.write(line)
            f.flush()
            assert want in f.readline()
        c.close()
    finally:
        srv.close()


def test_a_non_socket_in_the_way_is_one_line(tmp_path):
    path = tmp_path / "file.sock"
    path.write_text("not a socket")
    with pytest.raises(UserError, match="not a socket"):
        ControlServer(str(path), None, lambda r: {}, _NoLog()).bind()


@pytest.mark.parametrize("abstract", [False, True])
def test_notifier_over_a_real_datagram_socket(tmp_path, abstract):
    addr = f"@pendctl-n-{os.getpid()}-{time.monotonic_ns()}" if abstract else str(tmp_path / "n")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind("\0" + addr[1:] if abstract else addr)
    rx.settimeout(5)
    n = Notifier.from_env({"NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "3000000"})
    assert n.enabled and n.watchdog_interval == pytest.approx(1.5)
    assert n.ready("IDLE")
    assert rx.recv(1024).decode().split("\n")[:2] == ["READY=1", "STATUS=IDLE"]
    assert n.watchdog() and rx.recv(1024) == b"WATCHDOG=1"
    assert n.status("FAULT (stroke)") and rx.recv(1024) == b"STATUS=FAULT (stroke)"
    assert n.stopping() and rx.recv(1024) == b"STOPPING=1"
    rx.close()
    n.close()


def test_notifier_without_systemd_is_a_no_op_and_watchdog_pid_is_respected(tmp_path):
    n = Notifier.from_env({})
    assert not n.enabled and n.watchdog_interval == 0.0 and n.ready() is False
    other = Notifier.from_env({"NOTIFY_SOCKET": str(tmp_path / "gone"), "WATCHDOG_USEC": "100000",
                               "WATCHDOG_PID": str(os.getpid() + 1)})
    assert other.watchdog_interval == 0.0  # the watchdog is meant for another process
    assert other.send("READY=1") is False and other.dropped == 1  # nobody listens: dropped, no raise


def test_realtime_steps_report_applied_or_refused_with_a_reason():
    lc = load_config(CONFIG, ["daemon.realtime.cpu=4096"])
    steps = realtime.prepare(lc.config.daemon.realtime)
    names = [s.name for s in steps]
    assert names == ["affinity", "mlockall", "sched_fifo"]
    assert steps[0].applied is False and "4096" in steps[0].detail
    for s in steps[1:]:
        assert s.detail  # what was applied, or errno and the fix
    realtime.back_to_normal()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    if steps[1].applied:  # leave the test process as it was
        import ctypes

        ctypes.CDLL(None).munlockall()
    off = realtime.prepare(load_config(CONFIG, ["daemon.realtime.enabled=false"]).config.daemon.realtime)
    assert [(s.name, s.applied) for s in off] == [("realtime", False)]
    assert math.isfinite(time.monotonic())
