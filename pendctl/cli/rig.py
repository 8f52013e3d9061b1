"""Rig commands: safe, calibrate, simdaq."""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import time

from pendctl.config import load_config
from pendctl.errors import UserError


class SafeFailed(UserError):
    """The null could not be confirmed: exit 1, so systemd logs the failure."""

    exit_status = 1


def register(sub: argparse._SubParsersAction) -> None:
    from pendctl.cli.main import config_args

    p = sub.add_parser("safe", help="open the backend, write the valve null, exit "
                       "(systemd ExecStopPost after a crash)")
    config_args(p)
    p.set_defaults(func=cmd_safe)

    p = sub.add_parser("calibrate", help="average the slider and angle channels at the calibration "
                       "pose and write the zeros file")
    config_args(p)
    p.add_argument("--seconds", type=float, default=2.0, metavar="S",
                   help="how long to average (default 2)")
    p.add_argument("--max-spread", type=float, default=0.05, metavar="V",
                   help="refuse when a channel moves more than this peak to peak [V] (default 0.05)")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("simdaq", help="a simulated PCL-812PG behind a serial bridge, on a pty")
    config_args(p)
    p.add_argument("--link", metavar="PATH", help="serve on this serial device instead of a new pty")
    p.add_argument("--lockstep", action="store_true",
                   help="advance the rig one control period per read batch (default: wall clock)")
    p.add_argument("--watchdog-ms", type=float, default=50.0, metavar="MS",
                   help="no frame for this long and the D/A gets the null (default 50)")
    p.add_argument("--control", metavar="PATH", help="Unix socket for run-time commands (JSON lines)")
    p.add_argument("--record-out", metavar="FILE", help="dump the record here at exit (.csv or .json)")
    p.add_argument("--break", dest="breaks", action="append", default=[], metavar="CH[=V]",
                   help="wire break: channel (slider, angle, pressure_a, pressure_b) reads V "
                   "(default the +rail); repeatable")
    p.add_argument("--drdy-stuck", action="store_true", help="DRDY never clears")
    p.add_argument("--silence", action="store_true", help="start with the link silent")
    p.add_argument("--corrupt", type=int, default=0, metavar="N", help="corrupt the first N replies")
    p.add_argument("--corrupt-rate", type=float, default=0.0, metavar="P",
                   help="corrupt each reply with probability P")
    p.add_argument("--latency-ms", type=float, default=0.0, metavar="MS", help="delay every reply")
    p.add_argument("--flick", type=float, default=None, metavar="DW",
                   help="add DW rad/s to the pendulum at start")
    p.add_argument("--conversion-polls", type=int, default=2, metavar="N",
                   help="DRDY reads busy for N polls after a trigger (default 2)")
    p.add_argument("--seed", type=int, default=None, help="seed of the corruption draws")
    p.set_defaults(func=cmd_simdaq)


def _describe(cfg) -> str:
    if cfg.backend.kind == "pcl812":
        p = cfg.backend.pcl812
        return f"pcl812 via {p.transport} {p.device} @0x{p.base_address:x}"
    return f"{cfg.backend.kind} ({cfg.backend.sim.mode})"


def cmd_safe(args: argparse.Namespace) -> int:
    from drivers.base import DriverError
    from drivers.factory import make_backend

    # one frame, no cycle to keep up with: a link too slow for the loop can still carry the null
    lc = load_config(args.config, [*args.overrides, "backend.pcl812.check_baud=false"])
    cfg = lc.config
    backend = make_backend(cfg)
    try:
        backend.open()  # writes the null before anything else
        backend.safe()
    except DriverError as exc:
        if isinstance(exc, UserError):
            raise
        raise SafeFailed(f"pendctl safe: {exc.reason}: {exc}; the valve may NOT be at its null") from None
    finally:
        with contextlib.suppress(DriverError):
            backend.close()
    print(f"valve at null ({cfg.valve.null_voltage:g} V) via {_describe(cfg)}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from drivers.base import DriverError
    from drivers.factory import make_backend
    from pendctl.calibration import calibration_path, write_zeros
    from pendctl.control.sensors import SensorMap, Zeros

    lc = load_config(args.config, args.overrides)
    cfg = lc.config
    if not (args.seconds > 0 and math.isfinite(args.seconds)):
        raise UserError(f"pendctl calibrate: --seconds: got {args.seconds}, expected a positive number")
    if calibration_path(lc) is None:
        raise UserError(f"pendctl calibrate: {lc.path}: sensors.calibration_file: got null, expected a "
                        "file name to write the zeros to (the config itself is never rewritten)")
    smap = SensorMap(cfg.sensors)
    period = 1.0 / cfg.controller.rate_hz
    n = max(10, int(args.seconds / period))
    sl: list[float] = []
    an: list[float] = []
    backend = make_backend(cfg)
    try:
        backend.open()  # the valve at null
        lockstep = cfg.backend.kind == "sim" and cfg.backend.sim.mode == "lockstep"
        t_next = time.monotonic()
        for _ in range(n):
            volts = backend.read()
            bad = smap.rail_fault(volts)
            if bad >= 0:
                ch = getattr(cfg.sensors, smap.names[bad])
                raise UserError(f"pendctl calibrate: {smap.names[bad]} (A/D channel {ch.channel}) read "
                                f"{volts[bad]:.3f} V, at or past its rails [{ch.valid_min}, {ch.valid_max}] "
                                "V: broken wire or dead sensor; nothing written")
            sl.append(volts[0])
            an.append(volts[1])
            if not lockstep:
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
    except DriverError as exc:
        if isinstance(exc, UserError):
            raise
        raise UserError(f"pendctl calibrate: {exc.reason}: {exc}; nothing written") from None
    finally:
        with contextlib.suppress(DriverError):
            backend.close()
    spread = {"slider": max(sl) - min(sl), "angle": max(an) - min(an)}
    for name, s in spread.items():
        if s > args.max_spread:
            raise UserError(f"pendctl calibrate: {name} moved {s:.4f} V peak to peak, more than "
                            f"--max-spread {args.max_spread} V: hold the pose still; nothing written")
    zeros = Zeros(slider=sum(sl) / len(sl), angle=sum(an) / len(an))
    path = write_zeros(lc, zeros, len(sl), {k: round(v, 6) for k, v in spread.items()})
    print(f"wrote {path}: slider zero {zeros.slider:.4f} V, angle zero {zeros.angle:.4f} V "
          f"({len(sl)} samples, spread {spread['slider']:.4f} / {spread['angle']:.4f} V)")
    return 0


def cmd_simdaq(args: argparse.Namespace) -> int:
    import os

    from drivers.sim.simdaq import SimDaq, channel_index

    lc = load_config(args.config, args.overrides)
    if not (args.watchdog_ms > 0 and math.isfinite(args.watchdog_ms)):
        raise UserError(f"pendctl simdaq: --watchdog-ms: got {args.watchdog_ms}, expected > 0")
    if args.link is not None and not os.path.exists(args.link):
        raise UserError(f"pendctl simdaq: --link {args.link}: no such serial device")
    if args.control and not os.path.isdir(os.path.dirname(os.path.abspath(args.control))):
        raise UserError(f"pendctl simdaq: --control {args.control}: no such folder")
    if args.record_out and not os.path.isdir(os.path.dirname(os.path.abspath(args.record_out))):
        raise UserError(f"pendctl simdaq: --record-out {args.record_out}: no such folder")
    sd = SimDaq(lc.config, link=args.link, lockstep=args.lockstep, watchdog_s=args.watchdog_ms / 1e3,
                control=args.control, record_out=args.record_out,
                conversion_polls=args.conversion_polls, seed=args.seed)
    for spec in args.breaks:
        name, _, volts = spec.partition("=")
        try:
            msg = {"cmd": "break", "channel": channel_index(name)}
            if volts:
                msg["volts"] = float(volts)
        except ValueError as exc:
            raise UserError(f"pendctl simdaq: --break {spec}: {exc}") from None
        sd.command(msg)
    sd.emu.drdy_stuck = args.drdy_stuck
    sd.silent = args.silence
    sd.corrupt_count, sd.corrupt_rate = args.corrupt, args.corrupt_rate
    sd.latency_s = args.latency_ms / 1e3
    if args.flick is not None:
        sd.command({"cmd": "flick", "dw": args.flick})

    def _stop(signum, frame):
        sd.stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        path = sd.open_link()
    except OSError as exc:
        raise UserError(f"pendctl simdaq: cannot open the link ({exc})") from None
    print(path, flush=True)
    print(f"simdaq: serving {path} ({'lockstep' if args.lockstep else 'realtime'}, watchdog "
          f"{args.watchdog_ms:g} ms{', control ' + args.control if args.control else ''})",
          file=sys.stderr, flush=True)
    try:
        sd.serve()
    finally:
        sd.close()
    return 0
