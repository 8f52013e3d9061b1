"""`pendctl bench`: the daemon's loop on the configured backend with the valve held at null.

The whole control path runs (read, sensors, estimator, supervisor, feedback,
telemetry) but every write is the null, so it is safe on the lab rig. Reports
wake latency and compute time; when ``cyclictest`` (rt-tests) is on PATH it
runs alongside, at the same period and priority, as the baseline the loop's
figures are compared with (like LinuxCNC's latency test).
"""

from __future__ import annotations

import math
import re
import resource
import shutil
import subprocess
import threading
from typing import Any

import numpy as np

from drivers.factory import make_backend
from pendctl.calibration import load_zeros
from pendctl.config import LoadedConfig
from pendctl.control.cycle import ControlCycle
from pendctl.daemon import realtime
from pendctl.daemon.loop import FixedRateLoop, LoopStats
from pendctl.daemon.supervisor import ValveGuard
from pendctl.runner import CycleRunner
from pendctl.telemetry import Telemetry, telemetry_capacity

HIST_MAX_US = 50_000
STAT_KEYS = ("min", "p50", "p99", "max")


class Cyclictest:
    """cyclictest in the background, one thread, histogram for a p99."""

    def __init__(self, period_s: float, duration_s: float, priority: int | None, lock: bool):
        exe = shutil.which("cyclictest")
        self.available = exe is not None
        self.proc: subprocess.Popen[str] | None = None
        self.duration = duration_s
        if exe is None:
            return
        cmd = [exe, "-q", "-t1", f"-i{max(1, round(period_s * 1e6))}", f"-D{max(1, math.ceil(duration_s))}",
               f"-h{HIST_MAX_US}"]
        if priority is not None:
            cmd.append(f"-p{priority}")
        if lock:
            cmd.append("-m")
        self.cmd = cmd
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def result(self) -> dict[str, Any] | None:
        if self.proc is None:
            return None
        try:
            out, err = self.proc.communicate(timeout=self.duration + 30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
            return {"error": "cyclictest did not finish"}
        if self.proc.returncode != 0:
            return {"error": f"cyclictest exit {self.proc.returncode}: {err.strip()[:200]}"}
        return parse_cyclictest(out)


def parse_cyclictest(text: str) -> dict[str, Any]:
    buckets, counts = [], []
    fields: dict[str, int] = {}
    for line in text.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)\s*$", line)
        if m:
            buckets.append(int(m.group(1)))
            counts.append(int(m.group(2)))
            continue
        m = re.match(r"^# (Total|Min Latencies|Avg Latencies|Max Latencies|Histogram Overflows):\s+(\d+)",
                     line)
        if m:
            fields[m.group(1)] = int(m.group(2))
    total = sum(counts) + fields.get("Histogram Overflows", 0)
    out: dict[str, Any] = {"samples": total, "min_us": fields.get("Min Latencies"),
                           "avg_us": fields.get("Avg Latencies"), "max_us": fields.get("Max Latencies"),
                           "overflows": fields.get("Histogram Overflows", 0)}
    if total:
        need = 0.99 * total
        cum = np.cumsum(counts)
        idx = int(np.searchsorted(cum, need))
        out["p50_us"] = buckets[int(np.searchsorted(cum, 0.5 * total))] if cum[-1] >= 0.5 * total else None
        out["p99_us"] = buckets[idx] if idx < len(buckets) else None  # None: beyond the histogram
    return out


def run_bench(lc: LoadedConfig, duration: float, use_cyclictest: bool = True) -> dict[str, Any]:
    cfg = lc.config
    rate = cfg.controller.rate_hz
    cycle = ControlCycle(cfg, load_zeros(lc))
    backend = ValveGuard(make_backend(cfg), cfg.valve.null_voltage, hold_null=True)
    tel = Telemetry(telemetry_capacity(rate, cfg.daemon.flight_recorder_s))
    runner = CycleRunner(backend, cycle, tel)  # type: ignore[arg-type]
    stats = LoopStats(math.ceil(duration * rate) + 64)
    loop = FixedRateLoop(cycle.period, runner.tick, stats, spin=cfg.daemon.realtime.spin_us * 1e-6)
    timer = threading.Timer(duration, loop.request_stop)
    timer.daemon = True
    backend.open()
    steps: list[realtime.Step] = []
    ct = None
    try:
        timer.start()
        steps = realtime.prepare(cfg.daemon.realtime)
        fifo = any(s.name == "sched_fifo" and s.applied for s in steps)
        locked = any(s.name == "mlockall" and s.applied for s in steps)
        if use_cyclictest:
            ct = Cyclictest(cycle.period, duration, cfg.daemon.realtime.priority if fifo else None, locked)
        ru0 = resource.getrusage(resource.RUSAGE_THREAD)
        loop.run()
        ru1 = resource.getrusage(resource.RUSAGE_THREAD)
    finally:
        timer.cancel()
        realtime.back_to_normal()
        backend.close()
    wake, comp = stats.samples()
    res: dict[str, Any] = {
        "backend": backend.name, "rate_hz": rate, "duration_s": duration, "cycles": stats.cycles,
        "overruns": stats.overruns, "missed_periods": stats.missed,
        "realtime": [s.as_dict() for s in steps], "valve_v_at_end": backend.last_v,
        "wake_us": _pct(wake * 1e6), "compute_us": _pct(comp * 1e6),
        "spin_us": cfg.daemon.realtime.spin_us,
        # the loop thread's own CPU (user + system) over the run, in % of one core
        "loop_cpu_percent": 100.0 * ((ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime))
        / duration,
    }
    if ct is not None and ct.available:
        res["cyclictest"] = ct.result()
        res["cyclictest_cmd"] = " ".join(ct.cmd)
    else:
        res["cyclictest"] = None
        res["cyclictest_skipped"] = not use_cyclictest
    c = res["cyclictest"]
    if c and c.get("p99_us") and res["wake_us"]:
        res["p99_ratio"] = res["wake_us"]["p99"] / max(c["p99_us"], 1)
    return res


def _pct(a: np.ndarray) -> dict[str, float] | None:
    if not a.size:
        return None
    p = np.percentile(a, [50, 99])
    return {"min": float(a.min()), "p50": float(p[0]), "p99": float(p[1]), "max": float(a.max()),
            "mean": float(a.mean())}


def format_bench(r: dict[str, Any]) -> list[str]:
    lines = [f"bench: {r['cycles']} cycles at {r['rate_hz']:g} Hz on {r['backend']} "
             f"({r['duration_s']:g} s, valve held at null, ended at {r['valve_v_at_end']} V); "
             f"overruns {r['overruns']} (missed periods {r['missed_periods']})"]
    rt = ", ".join(f"{s['step']} {'applied' if s['applied'] else 'refused'}" for s in r["realtime"])
    lines.append(f"real-time: {rt}")
    c = r.get("cyclictest")
    w = r["wake_us"]
    cu = r["compute_us"]
    lines.append(f"{'':22}{'min':>9}{'p50':>9}{'p99':>9}{'max':>9}  [us]")
    if w:
        lines.append(f"{'pendctl wake latency':22}" + "".join(f"{w[k]:9.0f}" for k in STAT_KEYS))
    if c and "error" not in c:
        def f(v: Any) -> str:
            return f"{v:9.0f}" if isinstance(v, int | float) else f"{'>' + str(HIST_MAX_US):>9}"
        lines.append(f"{'cyclictest latency':22}{f(c['min_us'])}{f(c.get('p50_us'))}{f(c.get('p99_us'))}"
                     f"{f(c['max_us'])}")
    elif c:
        lines.append(f"cyclictest: {c['error']}")
    elif r.get("cyclictest_skipped"):
        lines.append("cyclictest: not run (--no-cyclictest)")
    else:
        lines.append("cyclictest: not on PATH (apt-get install rt-tests for a baseline)")
    if cu:
        lines.append(f"{'pendctl compute':22}" + "".join(f"{cu[k]:9.0f}" for k in STAT_KEYS))
    spin = f"spin window {r['spin_us']:g} us" if r.get("spin_us") else "no spin window"
    lines.append(f"loop thread CPU {r['loop_cpu_percent']:.1f} % of a core ({spin})")
    if "p99_ratio" in r:
        lines.append(f"wake p99 / cyclictest p99 = {r['p99_ratio']:.2f} (goal <= 1.2)")
    return lines
