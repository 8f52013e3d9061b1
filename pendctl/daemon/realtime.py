"""Real-time preparation of the loop thread: CPU affinity, mlockall, SCHED_FIFO.

Each step is tried and reported as applied or refused with the reason; the
caller logs them and decides (``daemon.realtime.required``) whether a refusal
is a warning or an error. Call it from the loop's own thread, after the helper
threads have started, so only the loop runs at SCHED_FIFO.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
from dataclasses import dataclass

from pendctl.config import RealtimeConfig

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4


@dataclass
class Step:
    name: str
    applied: bool
    detail: str  # what was applied, or why it was refused

    def as_dict(self) -> dict[str, object]:
        return {"step": self.name, "applied": self.applied, "detail": self.detail}


def _why(err: int, hint: str) -> str:
    name = errno.errorcode.get(err, str(err))
    return f"{name} ({os.strerror(err)}); {hint}"


def set_affinity(cpu: int) -> Step:
    try:
        allowed = os.sched_getaffinity(0)
        if cpu not in allowed:
            return Step("affinity", False, f"cpu {cpu} not in the allowed set {sorted(allowed)}")
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        return Step("affinity", False, _why(exc.errno or 0, "check the cpuset"))
    return Step("affinity", True, f"cpu {cpu}")


def lock_memory() -> Step:
    libc_name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(libc_name, use_errno=True)
    except OSError as exc:
        return Step("mlockall", False, f"cannot load libc ({exc})")
    # MCL_ONFAULT (Linux 4.4+): lock pages as they are touched instead of faulting in every
    # mapping now; populating all of numpy/scipy's libraries took seconds and tens of MB,
    # while the loop's working set is touched in its first cycles and stays resident.
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
        return Step("mlockall", True, "MCL_CURRENT|MCL_FUTURE|MCL_ONFAULT")
    err = ctypes.get_errno()
    if err == errno.EINVAL and libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:  # kernel < 4.4
        return Step("mlockall", True, "MCL_CURRENT|MCL_FUTURE")
    return Step("mlockall", False, _why(ctypes.get_errno() if err == errno.EINVAL else err,
                                        "needs CAP_IPC_LOCK or LimitMEMLOCK=infinity"))


def set_fifo(priority: int) -> Step:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return Step("sched_fifo", False,
                    _why(exc.errno or 0, "needs CAP_SYS_NICE or LimitRTPRIO (ulimit -r)"))
    return Step("sched_fifo", True, f"priority {priority}")


def prepare(cfg: RealtimeConfig) -> list[Step]:
    """Try every step the config asks for; never raises."""
    if not cfg.enabled:
        return [Step("realtime", False, "disabled by daemon.realtime.enabled: false")]
    steps = []
    if cfg.cpu is not None:
        steps.append(set_affinity(cfg.cpu))
    if cfg.lock_memory:
        steps.append(lock_memory())
    steps.append(set_fifo(cfg.priority))
    return steps


def refused(steps: list[Step]) -> list[Step]:
    return [s for s in steps if not s.applied]


def back_to_normal() -> None:
    """Leave SCHED_FIFO (after the loop, so shutdown work does not run at RT priority)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
