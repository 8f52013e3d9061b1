"""Driver cycle timing: prints figures, asserts nothing (this VM stalls at random).

    python3 benchmarks/bench_drivers.py [--cycles N]

One cycle = four A/D reads + one D/A write, the way the control loop does it
(compound bridge ops: one per conversion, one for the D/A write); first the bytes
a cycle costs and their wire time at 115200 baud and at the default baud rate;
- through the serial bridge to `pendctl simdaq` (a separate process) over a pty,
  beside a bare pty echo round trip of the same frame sizes (separate process too);
- the register-level driver on the in-process emulator (the Python cost of the ops);
- the direct simulated backend, beside a bare Python call loop.
"""

from __future__ import annotations

import argparse
import os
import select
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.factory import make_backend  # noqa: E402
from drivers.pcl812.card import Pcl812Card  # noqa: E402
from drivers.pcl812.portio import POLL, READ  # noqa: E402
from drivers.pcl812.protocol import reply_bytes, request_bytes, wire_time_s  # noqa: E402
from drivers.sim.backend import SimBackend  # noqa: E402
from drivers.sim.emulator import Pcl812Emulator  # noqa: E402
from pendctl.config import Pcl812Config, load_config  # noqa: E402

ECHO = r"""
import os, select, sys, tty
m, s = os.openpty(); tty.setraw(s); print(os.ttyname(s), flush=True)
need = int(sys.argv[1]); reply = b"\xa5" * int(sys.argv[2]); got = 0
while True:
    select.select([m], [], [])
    got += len(os.read(m, 4096))
    if got >= need:
        got -= need
        os.write(m, reply)
"""


def fig(ts: list[float]) -> tuple[float, float]:
    s = sorted(ts)
    return statistics.median(s) * 1e6, s[min(len(s) - 1, int(0.99 * len(s)))] * 1e6


def line(name: str, ts: list[float], base: tuple[float, float] | None = None, extra: str = "") -> None:
    med, p99 = fig(ts)
    rel = f"  ({med / base[0]:.2f}x baseline median)" if base else ""
    print(f"  {name:<50} median {med:8.1f} us   p99 {p99:8.1f} us{rel}{extra}")


def spawn(args: list[str]) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    if not select.select([p.stdout], [], [], 20)[0]:
        p.kill()
        raise SystemExit(f"no path from {args}")
    return p, p.stdout.readline().strip()


def bench_pty_echo(n: int, req_len: int, rep_len: int) -> list[float]:
    import serial

    p, path = spawn([sys.executable, "-c", ECHO, str(req_len), str(rep_len)])
    try:
        ser = serial.Serial(path, 115200, timeout=0)
        fd = ser.fileno()
        os.set_blocking(fd, False)
        pl = select.poll()
        pl.register(fd, select.POLLIN)
        msg = b"\x00" * req_len
        ts = []
        for i in range(n + 200):
            t0 = time.perf_counter()
            os.write(fd, msg)
            got = 0
            while got < rep_len:
                pl.poll(1000)
                got += len(os.read(fd, 4096))
            if i >= 200:
                ts.append(time.perf_counter() - t0)
        ser.close()
        return ts
    finally:
        p.kill()
        p.wait(10)


def cycle_times(be, n: int) -> list[float]:
    ts = []
    v = be.cfg.valve.null_voltage if hasattr(be, "cfg") else 5.0
    for i in range(n + 200):
        t0 = time.perf_counter()
        be.read()
        be.write(v + 0.001 * (i % 7))
        if i >= 200:
            ts.append(time.perf_counter() - t0)
    return ts


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=5000)
    n = ap.parse_args().cycles
    bridge_yaml = ROOT / "config" / "bridge.yaml"
    cfg = load_config(bridge_yaml).config
    print(f"pendctl driver benchmark: {n} cycles each (4 A/D reads + 1 D/A write), after 200 warm-up")
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs")

    # frame sizes of a steady-state cycle, for a like-for-like echo baseline
    card = Pcl812Card(cfg, Pcl812Emulator(cfg))
    req, rep = card.cycle_bytes()
    card.ad_ops(card.channels[-1])  # steady state of the generic register ops: mode set, last channel
    gops = [op for ch in card.channels for op in card.ad_ops(ch)]
    greq = request_bytes(gops) + request_bytes(card.da_ops(0))
    grep = reply_bytes(sum(op[0] in (POLL, READ) for op in gops)) + reply_bytes(0)
    period = 1.0 / cfg.controller.rate_hz
    print(f"\nbytes per cycle (compound ops): {req} out, {rep} back; the generic register ops "
          f"were {greq} out, {grep} back")
    for baud in sorted({115200, Pcl812Config().baudrate, cfg.backend.pcl812.baudrate}):
        t = wire_time_s(req + rep, baud)
        print(f"  wire time at {baud:>7} baud 8N1: {t * 1e3:5.2f} ms per cycle ({t / period:5.1%} of the "
              f"{period * 1e3:g} ms period; generic ops {wire_time_s(greq + grep, baud) * 1e3:5.2f} ms)")
    print(f"  baud needed for half the period: {card.link_budget(115200)['baud_needed']}")
    print(f"\nserial bridge over a pty to `pendctl simdaq` (separate process, realtime rig); "
          f"frames per cycle: {req} bytes out, {rep} bytes back")
    echo = bench_pty_echo(n, req, rep)
    base = fig(echo)
    line(f"baseline: bare pty echo round trip ({req}/{rep} B)", echo)
    proc, path = spawn([sys.executable, "-m", "pendctl", "simdaq", "--config", str(bridge_yaml),
                        "--watchdog-ms", "60000"])
    try:
        be = make_backend(load_config(bridge_yaml, [f"backend.pcl812.device={path}",
                                                    "backend.pcl812.link_timeout_s=0.5"]).config)
        be.cfg = cfg
        be.open()
        s0 = be.stats()
        ts = cycle_times(be, n)
        s = be.stats()
        per = (s["round_trips"] - s0["round_trips"]) / (n + 200)
        bout = (s["bytes_out"] - s0["bytes_out"]) / (n + 200)
        bin_ = (s["bytes_in"] - s0["bytes_in"]) / (n + 200)
        line("pcl812 via serial bridge -> simdaq", ts, base,
             f"\n  {'':<50} blocking round trips per cycle: {per:.3f}; bytes per cycle measured: "
             f"{bout:.1f} out, {bin_:.1f} back\n  {'':<50} corrupt {s['corrupt']}, "
             f"late {s['late']}, timeouts {s['timeouts']}, acks missing {s['acks_missing']}; "
             f"link check: {s['link_check']}")
        be.close()
    finally:
        proc.terminate()
        proc.wait(10)

    print("\nin-process, no link")
    loop = []
    def f() -> None:
        return None

    for _ in range(n + 200):
        t0 = time.perf_counter()
        f()
        f()
        loop.append(time.perf_counter() - t0)
    loop = loop[200:]
    b2 = fig(loop)
    line("baseline: two empty Python calls", loop)
    sim_cfg = load_config(ROOT / "config" / "pendulum.yaml").config
    for mode in ("realtime", "lockstep"):
        sb = SimBackend(sim_cfg, mode=mode)
        sb.cfg = sim_cfg
        sb.open()
        line(f"direct simulated backend ({mode})", cycle_times(sb, n), b2)
    card = Pcl812Card(cfg, Pcl812Emulator(cfg))
    card.cfg = cfg
    card.open()
    line("pcl812 register level on the in-process emulator", cycle_times(card, n), b2)
    print("\ntargets: serial bridge median <= 250 us with one round trip per cycle; direct sim <= 20 us")
    print(f"note: at {cfg.backend.pcl812.baudrate} baud a real UART needs "
          f"{wire_time_s(req + rep, cfg.backend.pcl812.baudrate) * 1e3:.2f} ms per cycle for these bytes "
          "(a pty or USB CDC link ignores the baud rate; the figures above are the pty's)")


if __name__ == "__main__":
    main()
