"""``daemon.free_run``'s rule, shared by the daemon and preflight.

It lives among the daemon's parts (not in :mod:`pendctl.preflight`) so that the daemon need
not import preflight: preflight uses the daemon's modules, never the other way round.
"""

from __future__ import annotations

from pendctl.config import LoadedConfig
from pendctl.errors import ConfigError


def check_free_run(lc: LoadedConfig) -> None:
    """daemon.free_run only where the far side is provably simulated.

    The daemon applies it after its "starting" line (also for a Daemon built without the CLI);
    preflight applies it before, so check-config does too.
    """
    cfg = lc.config
    b = cfg.backend
    if not cfg.daemon.free_run:
        return
    if b.kind == "sim" and b.sim.mode == "lockstep":
        return
    if b.kind == "pcl812" and b.pcl812.transport == "serial":
        from drivers.pcl812.bridge import is_pseudo_terminal

        if is_pseudo_terminal(b.pcl812.device):
            return
    raise ConfigError(f"config error: {lc.source('daemon.free_run')}: daemon.free_run: got true, expected "
                      "false unless the rig is simulated in lock step (backend.sim.mode: lockstep, or "
                      f"pendctl simdaq --lockstep on a pseudo-terminal); {b.kind} "
                      f"{b.pcl812.device if b.kind == 'pcl812' else b.sim.mode} is not")
