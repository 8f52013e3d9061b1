"""Daemon figures (prints them; not a test).

    python3 benchmarks/bench_daemon.py [--duration 10] [--soak 60] [--config FILE]

1. per-cycle compute, read to write, on the simulated rig: the real
   CycleRunner.tick back to back (warm) and inside the 200 Hz loop (cold caches
   after each sleep), plus the control path alone (ControlCycle.step);
   target: median <= 50 us;
2. wake latency: the loop's p99 beside cyclictest's p99, run at the same time,
   period and priority (`pendctl bench`); goal: ratio <= 1.2;
3. start-up to READY=1 over a real NOTIFY_SOCKET; target <= 1.5 s;
4. resident memory of a running daemon (target <= 100 MB) and its growth over
   the soak, with status requests and flicks going on.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.sim.backend import SimBackend  # noqa: E402
from pendctl.config import load_config  # noqa: E402
from pendctl.control.cycle import ControlCycle  # noqa: E402
from pendctl.daemon.bench import format_bench, run_bench  # noqa: E402
from pendctl.daemon.client import request  # noqa: E402
from pendctl.errors import UserError  # noqa: E402
from pendctl.runner import CycleRunner  # noqa: E402
from pendctl.telemetry import Telemetry  # noqa: E402


def compute_warm(cfg, n: int = 5000) -> tuple[float, float, float]:
    backend = SimBackend(cfg, mode="lockstep")
    cycle = ControlCycle(cfg)
    runner = CycleRunner(backend, cycle, Telemetry(2000))
    backend.open()
    pc = time.perf_counter
    tick, step, read = [], [], []
    for k in range(n):
        t0 = pc()
        runner.tick(k * cycle.period)
        tick.append(pc() - t0)
    for k in range(n):
        t0 = pc()
        v = backend.read()
        t1 = pc()
        out = cycle.step(v, (n + k) * cycle.period)
        step.append(pc() - t1)
        read.append(t1 - t0)
        backend.write(out)
    assert cycle.state == "RUNNING", cycle.latch.reason  # the figures are of the balancing path
    backend.close()
    return (statistics.median(tick) * 1e6, statistics.median(step) * 1e6, statistics.median(read) * 1e6)


def start_daemon(tmp: Path, notify: str | None, *sets: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "pendctl", "start", "--config", str(ROOT / "config" / "pendulum.yaml"),
           "--set", f"daemon.socket={tmp / 's.sock'}", "--set", f"daemon.flight_recorder_dir={tmp}"]
    for s in sets:
        cmd += ["--set", s]
    env = dict(os.environ)
    if notify:
        env["NOTIFY_SOCKET"] = notify
        env["WATCHDOG_USEC"] = "2000000"
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=open(tmp / "daemon.log", "w"))


def startup_to_ready(runs: int = 3) -> list[float]:
    out = []
    for i in range(runs):
        with tempfile.TemporaryDirectory() as td:
            tmp = Path(td)
            addr = str(tmp / "notify")
            rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            rx.bind(addr)
            rx.settimeout(30)
            t0 = time.monotonic()
            p = start_daemon(tmp, addr)
            try:
                while True:
                    msg = rx.recv(4096).decode()
                    if "READY=1" in msg.split("\n"):
                        out.append(time.monotonic() - t0)
                        break
            except TimeoutError:
                print(f"  run {i}: no READY=1 in 30 s")
            finally:
                p.send_signal(signal.SIGTERM)
                p.wait(30)
                rx.close()
    return out


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def soak(seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        p = start_daemon(tmp, None, "limits.max_latency_ms=150")
        sock = str(tmp / "s.sock")
        try:
            end = time.monotonic() + 30
            while time.monotonic() < end:
                try:
                    if request(sock, "status")["state"] == "RUNNING":
                        break
                except UserError:
                    pass
                time.sleep(0.1)
            time.sleep(2.0)  # settle: first-touch pages, caches
            samples = [rss_kb(p.pid)]
            t_end = time.monotonic() + seconds
            k = 0
            while time.monotonic() < t_end:
                st = request(sock, "status")
                k += 1
                if k % 25 == 0 and st["state"] == "RUNNING":
                    request(sock, "flick", dw=0.2 if k % 50 else -0.2)
                if k % 5 == 0:
                    samples.append(rss_kb(p.pid))
                time.sleep(0.2)
            samples.append(rss_kb(p.pid))
            st = request(sock, "status")
        finally:
            p.send_signal(signal.SIGTERM)
            rc = p.wait(30)
        return {"rss_start_mb": samples[0] / 1024, "rss_end_mb": samples[-1] / 1024,
                "rss_max_mb": max(samples) / 1024, "growth_mb": (samples[-1] - samples[0]) / 1024,
                "status_requests": k, "state": st["state"], "trips": st["cycle"]["trips"],
                "cycles": st["loop"]["cycles"], "overruns": st["loop"]["overruns"], "exit": rc,
                "compute_us": st["loop"].get("compute_us"), "wake_ms": st["loop"].get("wake_ms")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "config" / "pendulum.yaml"))
    ap.add_argument("--duration", type=float, default=10.0, help="bench run beside cyclictest [s]")
    ap.add_argument("--soak", type=float, default=60.0, help="RSS soak [s] (the issue asks 600)")
    a = ap.parse_args()
    lc = load_config(a.config)
    cfg = lc.config
    print(f"pendctl daemon benchmark: {cfg.controller.rate_hz:g} Hz, estimator {cfg.estimator.kind}, "
          f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs")

    tick, step, read = compute_warm(cfg)
    print("\n1. compute per cycle, read to write (target median <= 50 us)")
    print(f"   CycleRunner.tick, back to back (warm):   median {tick:6.1f} us")
    print(f"     of which the sim rig's read (plant integration): {read:6.1f} us; "
          f"ControlCycle.step: {step:5.1f} us")

    print(f"\n2. the loop with the valve held at null, {a.duration:g} s beside cyclictest")
    r = run_bench(lc, a.duration)
    for line in format_bench(r):
        print("   " + line)
    print(f"   CycleRunner.tick in the loop (cold after each sleep): median {r['compute_us']['p50']:.1f} us")

    print("\n3. start-up to READY=1 (target <= 1.5 s)")
    t = startup_to_ready()
    med = f"; median {statistics.median(t):.2f} s" if t else ""
    print("   " + ", ".join(f"{x:.2f} s" for x in t) + med)

    print(f"\n4. resident memory over a {a.soak:g} s run, status 5/s and a flick every 5 s "
          "(target <= 100 MB, no growth)")
    s = soak(a.soak)
    print(f"   RSS start {s['rss_start_mb']:.1f} MB, end {s['rss_end_mb']:.1f} MB, "
          f"max {s['rss_max_mb']:.1f} MB, "
          f"growth {s['growth_mb']:+.2f} MB; {s['cycles']} cycles, {s['overruns']} overruns, "
          f"{s['status_requests']} status requests, state {s['state']}, trips {s['trips']}, exit {s['exit']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
