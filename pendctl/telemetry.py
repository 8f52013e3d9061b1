"""Per-cycle samples in a preallocated ring buffer, and the CSV format shared by
`pendctl simulate --out`, `pendctl record` and the flight recorder.

Pushing a sample writes into a fixed array: no allocation, no I/O, never
blocks the cycle. Readers take a copy (:meth:`Telemetry.last`). A CSV ends with
one comment line per trip in it (:func:`format_trip`), so a recording says why
it ends in FAULT; readers that know nothing of them skip them.
"""

from __future__ import annotations

import base64
import csv
import io
import math
import os
import re
import stat
from array import array
from pathlib import Path

import numpy as np

COLUMNS = (
    "t_s", "slider_m", "angle_rad", "dp_pa", "valve_v",
    "q1_est", "q1dot_est", "q2_est", "q2dot_est", "dp_est", "state", "late_ms",
    # appended by the bring-up experiments (pendctl/ident); a reader looks columns up by name, so
    # files without them still read: the chamber pressures (gauge), a running experiment's slider
    # reference and the excitation it adds to the command, and its code (EXPERIMENT_CODES; 0 none)
    "pa_pa", "pb_pa", "ref_m", "excite_v", "experiment",
)
NCOLS = len(COLUMNS)
STATE_CODES = {"IDLE": 0, "RUNNING": 1, "FAULT": 2}
EXPERIMENT_CODES = {"drive": 1, "friction": 2, "swing": 3, "steps": 4}


def telemetry_capacity(rate_hz: float, recorder_s: float) -> int:
    """Rows of the daemon's ring: the flight recorder's span plus 5 s, so readers never race
    the writer (at least 256)."""
    return max(256, math.ceil((recorder_s + 5.0) * rate_hz))


class Telemetry:
    """A ring of the last ``capacity`` samples.

    The ring is a flat ``array('d')``: pushing is one item store a column, the lightest path
    CPython has (a numpy row's item stores go through numpy's indexing code, which in the
    200 Hz loop, cold after each sleep, cost 13 us a push against 8 us for these: the tick
    runs in a CPU cache that other processes emptied while the loop slept). Readers see the
    same memory as a (capacity, columns) numpy array.
    """

    __slots__ = ("_buf", "_flat", "capacity", "count")

    def __init__(self, capacity: int):
        self.capacity = max(1, int(capacity))
        self._flat = array("d", bytes(8 * self.capacity * NCOLS))
        self._buf = np.frombuffer(self._flat, dtype=float).reshape(self.capacity, NCOLS)
        self.count = 0  # samples pushed since start (monotonic)

    def push(self, t: float, q1: float, q2: float, dp: float, valve_v: float,
             x: list[float], state: str, late_ms: float, pa: float = 0.0, pb: float = 0.0,
             ref: float = 0.0, excite: float = 0.0, experiment: int = 0) -> None:
        f = self._flat
        j = (self.count % self.capacity) * NCOLS
        f[j] = t
        f[j + 1] = q1
        f[j + 2] = q2
        f[j + 3] = dp
        f[j + 4] = valve_v
        f[j + 5] = x[0]
        f[j + 6] = x[1]
        f[j + 7] = x[2]
        f[j + 8] = x[3]
        f[j + 9] = x[4]
        f[j + 10] = STATE_CODES[state]
        f[j + 11] = late_ms
        f[j + 12] = pa
        f[j + 13] = pb
        f[j + 14] = ref
        f[j + 15] = excite
        f[j + 16] = experiment
        self.count += 1

    def since(self, count: int) -> tuple[np.ndarray, int]:
        """Rows pushed after sample number ``count`` (those still in the ring), and the new count."""
        now = self.count
        n = min(now - count, self.capacity)
        if n <= 0:
            return np.empty((0, len(COLUMNS))), now
        idx = np.arange(now - n, now) % self.capacity
        return self._buf[idx].copy(), now

    def time_of(self, n: int) -> float:
        """t_s of sample number ``n`` (the caller knows it is still in the ring)."""
        return float(self._buf[n % self.capacity, 0])

    def last(self, n: int | None = None) -> np.ndarray:
        n = min(self.count, self.capacity) if n is None else min(n, self.count, self.capacity)
        return self.since(self.count - n)[0]


def pack_rows(rows: np.ndarray) -> str:
    """Rows as base64 of little-endian float64, row-major: a stream part's ``rows_f8``."""
    return base64.b64encode(np.ascontiguousarray(rows, dtype="<f8").tobytes()).decode("ascii")


def unpack_rows(text: str) -> np.ndarray:
    """:func:`pack_rows` undone; ValueError for anything else."""
    try:
        raw = base64.b64decode(text.encode("ascii"), validate=True)
    except (ValueError, UnicodeEncodeError):
        raise ValueError("rows_f8 is not base64") from None
    if len(raw) % (8 * NCOLS):
        raise ValueError(f"rows_f8 holds {len(raw)} bytes, expected rows of {NCOLS} float64")
    return np.frombuffer(raw, dtype="<f8").reshape(-1, NCOLS).astype(float)


def format_rows(rows: np.ndarray) -> str:
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    for r in rows:
        w.writerow([f"{r[0]:.6f}", *(f"{v:.9g}" for v in r[1:10]), int(r[10]), f"{r[11]:.3f}",
                    *(f"{v:.9g}" for v in r[12:16]), int(r[16])])
    return out.getvalue()


Trip = tuple[float, str]  # (t_s, reason): a trip as the CSV's trailing comment lines carry it
TRIP_LINE = re.compile(r"^# trip t_s=(?P<t>[-+0-9.eE]+|nan|inf) reason=(?P<reason>.*)$")


def format_trip(t_s: float, reason: str) -> str:
    """``# trip t_s=12.345000 reason=angle``: a comment line, which every reader of this format
    (np.loadtxt's default ``comments='#'``, so also pendctl versions that predate the line;
    pandas with ``comment='#'``) skips; the state column already says when the state changed."""
    return f"# trip t_s={t_s:.6f} reason={' '.join(str(reason).split())[:200]}\n"


def write_csv(path: str | Path, rows: np.ndarray, trips: list[Trip] | None = None) -> None:
    """Whole or not at all (:mod:`pendctl.outfile`): an interrupted write is no short run."""
    from pendctl.outfile import replacing

    with replacing(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(",".join(COLUMNS) + "\n")
        f.write(format_rows(rows))
        for t, reason in trips or []:
            f.write(format_trip(t, reason))


def read_trips(path: str | Path) -> list[Trip]:
    """The trips a CSV's comment lines name (none in a file from before they were written)."""
    out = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("#"):
                m = TRIP_LINE.match(line.rstrip("\n"))
                if m:
                    out.append((float(m.group("t")), m.group("reason")))
    return out


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns by name; raises ValueError naming what is missing or what the file is instead.

    A FIFO or a device is refused before it is read (it may never end), and a binary file
    is named as such, not reported as a codec's complaint.
    """
    st = os.stat(path)  # FileNotFoundError for the caller
    if not stat.S_ISREG(st.st_mode):
        raise ValueError("not a regular file")
    with open(path, "rb") as raw:
        if b"\0" in raw.read(4096):
            raise ValueError("binary data (a NUL byte)")
        raw.seek(0)
        f = io.TextIOWrapper(raw, encoding="utf-8", newline="")
        try:
            header = f.readline(8192).strip().split(",")
            missing = [c for c in ("t_s", "slider_m", "angle_rad") if c not in header]
            if missing:
                raise ValueError(f"missing column(s) {', '.join(missing)}")
            data = np.loadtxt(f, delimiter=",", ndmin=2)
        except UnicodeDecodeError as exc:
            raise ValueError(f"binary data (byte 0x{exc.object[exc.start]:02x} is not UTF-8 "
                             "text)") from None
    if data.size == 0:
        data = np.empty((0, len(header)))
    if data.shape[1] != len(header):
        raise ValueError(f"{data.shape[1]} numbers a row under {len(header)} column names")
    return {name: data[:, i] for i, name in enumerate(header)}
