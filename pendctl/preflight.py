"""What passes `pendctl check-config` starts: everything `pendctl start` builds before it
touches the backend, run as a check.

The schema (:mod:`pendctl.config`) refuses what is wrong with a key on its own or
against its neighbours. This module refuses what only shows when the pieces are
built: the LQR design and the Kalman gain (a Riccati equation with no solution,
an overflow), the control cycle, the telemetry ring's size, the simulator's
sub-steps; and, on this machine, the calibration file, the socket path and the
flight recorder's folder. Each problem is one line naming the keys that cause
it, raised as :class:`~pendctl.errors.ConfigError` (exit 2).

`check-config` runs all of it, `simulate` the part an offline run builds, and
`start` all of it once more (creating the recorder's folder) before the daemon
is built, so the two cannot disagree.

Decisions:

- daemon.socket: no NUL, at most 107 bytes (``sun_path``), in a folder that exists
  and this user may write; the one folder that may be missing is the default
  runtime folder /run/pendctl (the daemon creates only that one, if its parent is
  writable). A path that exists and is not a socket is refused.
- daemon.flight_recorder_dir: a folder this user can write (a file is created in it
  and removed), or a missing folder whose parent exists and is writable: `start`
  creates it (one level, mode 0750), `check-config` only says it will. A recorder
  that cannot write must be known at start, not at the first trip.
- Not checked: whether another daemon runs on the socket, the backend device and
  its permissions, real-time privileges. They are the machine's state when
  `start` runs, not the config's.
"""

from __future__ import annotations

import contextlib
import grp
import math
import os
import stat
import tempfile
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from pendctl.config import LoadedConfig
from pendctl.config.backend import MAX_SUBSTEPS
from pendctl.config.daemon import RUNTIME_DIR
from pendctl.config.loader import read_bounded
from pendctl.config.root import stroke_problem
from pendctl.daemon.free_run import check_free_run
from pendctl.errors import ConfigError

SUN_PATH_MAX = 107  # bytes of a Unix socket path, without the terminating NUL (Linux sun_path)
MAX_TELEMETRY_BYTES = 64 << 20  # the telemetry ring, locked in memory with the daemon
MAX_CALIBRATION_BYTES = 64 << 10  # a calibration file is a dozen lines
PLANT_KEYS = "plant.{m1, m2, L, J, g, b, A, tau, K}"

T = TypeVar("T")


@dataclass(frozen=True)
class Preflight:
    """What the checks built and found, for `check-config`'s summary."""

    report: Any  # pendctl.design.DesignReport
    cycle: Any  # pendctl.control.cycle.ControlCycle
    null_code: int  # the D/A code the card writes for the null
    null_v: float  # the volts that code is
    telemetry_rows: int | None = None
    telemetry_bytes: int | None = None
    sim_substeps: int | None = None
    zeros: Any = None  # pendctl.control.sensors.Zeros, or None (offsets from the config)
    socket: str | None = None
    socket_note: str = ""
    recorder_dir: str | None = None
    recorder_note: str = ""
    host_checked: bool = False


# ---------------------------------------------------------------------- numerics
@contextlib.contextmanager
def _quiet_numerics() -> Iterator[list[warnings.WarningMessage]]:
    """numpy/scipy float trouble recorded instead of printed (no screen of RuntimeWarnings)."""
    with warnings.catch_warnings(record=True) as caught, np.errstate(all="warn", under="ignore"):
        warnings.simplefilter("always")
        yield caught


def _numeric(lc: LoadedConfig, what: str, keys: list[str], fn: Callable[[], T],
             check: Callable[[T], str] = lambda _: "") -> T:
    """``fn()``, or one line naming ``keys`` if it raises, warns of overflow, or ``check`` objects."""
    from pendctl.design.lqr import DesignError

    reason = ""
    result: Any = None
    with _quiet_numerics() as caught:
        try:
            result = fn()
        except (DesignError, np.linalg.LinAlgError, ValueError, ArithmeticError) as exc:
            reason = _first_line(str(exc)) or type(exc).__name__
        if not reason:
            reason = check(result)
        if not reason:
            for w in caught:  # numpy's float errors: overflow, invalid value, divide by zero
                if issubclass(w.category, RuntimeWarning) and "encountered" in str(w.message):
                    reason = f"{_first_line(str(w.message))} inside the computation"
                    break
    if reason:
        where = lc.source(*(k.split(".{")[0].removesuffix(".*") for k in keys))
        raise ConfigError(f"config error: {where}: {what} failed ({reason}); it is computed from "
                          f"{', '.join(keys)}: check them")
    return result


def _first_line(text: str, limit: int = 160) -> str:
    line = " ".join(text.strip().splitlines()[:1])
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _finite(*arrays: Any) -> str:
    return "" if all(np.all(np.isfinite(np.asarray(a))) for a in arrays) else "a non-finite result"


def design_keys(cfg: Any) -> list[str]:
    """The config keys the controller gain is computed from."""
    ctl = cfg.controller
    keys = [PLANT_KEYS, "controller.rate_hz"]
    if ctl.gain is not None:
        keys.append("controller.gain")
    elif ctl.kind == "pd":
        keys.append("controller.pd.{kp, kd}")
    else:
        q = "Q" if ctl.lqr.Q is not None else "state_max"
        r = "R" if ctl.lqr.R is not None else "input_max"
        keys.append(f"controller.lqr.{{{q}, {r}}}")
    return keys


def checked_design(lc: LoadedConfig) -> Any:
    """The design `start` runs, or one line naming the keys it comes from."""
    from pendctl.design import design

    def problem(r: Any) -> str:
        bad = _finite(r.Ad, r.Bd, r.K, r.poles_closed)
        if not bad and r.source == "lqr" and not r.stable:  # a Riccati "solution" that is not one
            bad = (f"the LQR gain leaves the closed loop unstable, |z|max "
                   f"{np.abs(r.poles_closed).max():.4f}: a weight too small for a mode to be seen")
        return bad

    return _numeric(lc, "the controller design", design_keys(lc.config), lambda: design(lc.config),
                    problem)


# ---------------------------------------------------------------------- the checks
def preflight(lc: LoadedConfig, *, daemon: bool = True, host: bool = True,
              create: bool = False) -> Preflight:
    """Build what `start` (``daemon``) or `simulate` (not ``daemon``) builds; refuse in one line.

    ``host``: also check this machine's paths (calibration file; with ``daemon``, the socket
    and the recorder's folder). ``create``: make the recorder's folder if it is missing
    (`start` does; `check-config` only checks that it could).
    """
    from pendctl.control.cycle import ControlCycle
    from pendctl.design.kalman import kalman_gain
    from pendctl.model import PlantParams

    cfg = lc.config
    report = checked_design(lc)
    period = 1.0 / cfg.controller.rate_hz
    if cfg.estimator.kind == "kalman":
        def filter_problem(M: Any) -> str:
            """A Riccati "solution" whose filter diverges is the solver's loss of accuracy (noise
            weights many decades apart, estimator.kalman.riccati_floor 0): not a filter to run."""
            bad = _finite(M)
            if not bad:
                rho = float(np.abs(np.linalg.eigvals((np.eye(M.shape[0]) - M @ report.C) @ report.Ad)).max())
                if not rho < 1.0:
                    bad = (f"the filter's error dynamics are unstable, |z|max {rho:.4f}: the Riccati "
                           "solve lost its accuracy")
            return bad

        _numeric(lc, "the Kalman gain", [PLANT_KEYS, "controller.rate_hz", "estimator.kalman.*"],
                 lambda: kalman_gain(report.Ad, report.Bd, report.C, cfg.estimator, period,
                                     PlantParams.from_config(cfg)), filter_problem)
    zeros = _zeros(lc) if host and daemon else None
    cycle = _numeric(lc, "building the control cycle", [PLANT_KEYS, "controller.*", "estimator.*"],
                     lambda: ControlCycle(cfg, zeros, report))
    code, null_v = cfg.valve.quantised_null()
    if abs(cycle.valve.null - null_v) > 1e-9:  # the schema's arithmetic must be the control path's
        raise RuntimeError(f"ValveOutput writes {cycle.valve.null} V for the null, the config check "
                           f"computed {null_v} V")
    substeps = _sim_substeps(lc, period) if (cfg.backend.kind == "sim" or not daemon) else None
    out = dict(report=report, cycle=cycle, null_code=code, null_v=null_v, sim_substeps=substeps,
               zeros=zeros, host_checked=host)
    if daemon:
        out["telemetry_rows"], out["telemetry_bytes"] = _telemetry(lc)
        if cfg.daemon.metrics.enabled:  # the extra is the config's need, not the machine's state
            from pendctl.daemon.metrics import require_library

            require_library()
        if host:
            check_free_run(lc)
            out["socket"], out["socket_note"] = _socket(lc)
            out["recorder_dir"], out["recorder_note"] = _recorder(lc, create)
    return Preflight(**out)


def _zeros(lc: LoadedConfig) -> Any:
    """The calibration file `start` loads, read bounded first (a FIFO there must not block)."""
    from pendctl.calibration import calibration_path, load_zeros

    path = calibration_path(lc)
    if path is None:
        return None
    if path.exists():
        read_bounded(path, f"pendctl: calibration file {path}", MAX_CALIBRATION_BYTES)
    zeros = load_zeros(lc)
    why = stroke_problem(lc.config.limits.stroke, lc.config.sensors, zeros.slider)
    if why:
        raise ConfigError(f"config error: {lc.source('limits.stroke', 'sensors.slider')}: {why} "
                          f"(with the zeros of {path})")
    return zeros


def _sim_substeps(lc: LoadedConfig, period: float) -> int:
    """Integration sub-steps a control period costs the simulated rig (friction shortens them)."""
    from drivers.sim.rig import build_plant

    cfg = lc.config
    try:
        step = build_plant(cfg).max_step
    except ValueError as exc:  # the pneumatic model's own consistency checks
        keys = ["rig.pneumatic", "rig.supply_pressure", "rig.spool_cutoff_hz"]
        raise ConfigError(f"config error: {lc.source(*keys)}: rig.pneumatic: {exc} (the pneumatic "
                          "drive's parameters are inconsistent)") from None
    n = max(1, math.ceil(period / step - 1e-9))
    if n > MAX_SUBSTEPS:
        fr = "rig.friction" if cfg.rig.friction is not None else "plant.friction"  # what the rig has
        keys = ["rig.max_step_s", f"{fr}.stiffness", f"{fr}.damping"]
        raise ConfigError(
            f"config error: {lc.source(*keys)}: {fr}: the simulated rig would need {n} "
            f"integration sub-steps of {step:.3g} s per {period * 1e3:g} ms period, expected at most "
            f"{MAX_SUBSTEPS} (the stick-friction mode sqrt(stiffness/mass) and damping set the step: "
            f"lower {fr}.stiffness or damping, or friction.model: none)")
    return n


def _telemetry(lc: LoadedConfig) -> tuple[int, int]:
    from pendctl.telemetry import COLUMNS, telemetry_capacity

    cfg = lc.config
    rows = telemetry_capacity(cfg.controller.rate_hz, cfg.daemon.flight_recorder_s)
    size = rows * len(COLUMNS) * 8
    if size > MAX_TELEMETRY_BYTES:
        raise ConfigError(
            f"config error: {lc.source('daemon.flight_recorder_s', 'controller.rate_hz')}: "
            f"daemon.flight_recorder_s: got {cfg.daemon.flight_recorder_s:g} s at controller.rate_hz "
            f"{cfg.controller.rate_hz:g}, expected a telemetry ring of at most "
            f"{MAX_TELEMETRY_BYTES >> 20} MiB (this one needs {size / 2**20:.0f} MiB: {rows} rows of "
            f"{len(COLUMNS)} numbers)")
    return rows, size


def _path_text(key: str, raw: str, lc: LoadedConfig) -> Path:
    if "\0" in raw:
        raise ConfigError(f"config error: {lc.source(key)}: {key}: got a path with a NUL byte, expected "
                          "a file system path")
    return lc.resolve(raw)


def _writable_folder(folder: Path, what: str = "file") -> str:
    """'' if a ``what`` ("file" or "folder") can be created in ``folder``, else why not.

    Tried, not inferred from the mode bits: root passes every access() test, but not a
    read-only mount or sysfs. The probe is removed at once.
    """
    try:
        if what == "folder":
            os.rmdir(tempfile.mkdtemp(prefix=".pendctl-check-", dir=folder))
        else:
            fd, name = tempfile.mkstemp(prefix=".pendctl-check-", dir=folder)
            os.close(fd)
            os.unlink(name)
    except OSError as exc:
        return exc.strerror or str(exc)
    return ""


def _socket(lc: LoadedConfig) -> tuple[str, str]:
    d = lc.config.daemon
    key = "daemon.socket"
    path = _path_text(key, d.socket, lc)
    bad = f"config error: {lc.source(key)}: {key}: got {str(path)[:120]!r}"
    size = len(os.fsencode(path))
    if size > SUN_PATH_MAX:
        raise ConfigError(f"{bad}, expected a path of at most {SUN_PATH_MAX} bytes (a Unix socket "
                          f"address; this one is {size})")
    if d.socket_group is not None:
        try:
            grp.getgrnam(d.socket_group)
        except KeyError:
            raise ConfigError(f"config error: {lc.source('daemon.socket_group')}: daemon.socket_group: got "
                              f"{d.socket_group!r}, expected an existing group") from None
    folder = path.parent
    if not folder.is_dir():
        if folder.exists():
            raise ConfigError(f"{bad}, expected a path in a folder ({folder} is not a folder)")
        if str(folder) != RUNTIME_DIR:
            raise ConfigError(f"{bad}, expected a path in an existing folder ({folder} does not exist; "
                              f"the daemon creates only {RUNTIME_DIR})")
        why = _writable_folder(folder.parent, "folder")
        if why:
            raise ConfigError(f"{bad}, expected a folder the daemon can create ({folder.parent}: {why}; "
                              "the systemd unit's RuntimeDirectory makes it)")
        return str(path), f"{folder} will be created"
    why = _writable_folder(folder)
    if why:
        raise ConfigError(f"{bad}, expected a path in a folder this user can write ({folder}: {why})")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return str(path), "free"
    if not stat.S_ISSOCK(st.st_mode):
        raise ConfigError(f"{bad}, expected a free path or a socket (it exists and is not a socket)")
    me = os.geteuid()
    fst = os.stat(folder)
    if me != 0 and st.st_uid != me and fst.st_mode & stat.S_ISVTX and fst.st_uid != me:
        raise ConfigError(f"{bad}, expected a path this user can bind: a socket of uid {st.st_uid} is there "
                          f"and {folder} is sticky (only its owner may replace it)")
    return str(path), "a socket is there (a running daemon's, or a stale one start replaces)"


def _recorder(lc: LoadedConfig, create: bool) -> tuple[str, str]:
    key = "daemon.flight_recorder_dir"
    folder = _path_text(key, lc.config.daemon.flight_recorder_dir, lc)
    bad = f"config error: {lc.source(key)}: {key}: got {str(folder)[:120]!r}"
    if folder.is_dir():
        why = _writable_folder(folder)
        if why:
            raise ConfigError(f"{bad}, expected a folder this user can write ({why})")
        return str(folder), "writable"
    if folder.exists() or folder.is_symlink():
        raise ConfigError(f"{bad}, expected a folder (it is not one)")
    parent = folder.parent
    if not parent.is_dir():
        raise ConfigError(f"{bad}, expected an existing folder, or one whose parent exists ({parent} "
                          "does not)")
    if not create:
        why = _writable_folder(parent, "folder")
        if why:
            raise ConfigError(f"{bad}, expected a folder this user can create ({parent}: {why})")
        return str(folder), "will be created at start"
    try:
        folder.mkdir(mode=0o750)
    except FileExistsError:
        pass
    except OSError as exc:
        raise ConfigError(f"{bad}, expected a folder this user can create ({exc.strerror})") from None
    why = _writable_folder(folder)
    if why:
        raise ConfigError(f"{bad}, expected a folder this user can write ({why})")
    return str(folder), "created"
