"""The daemon: the fixed-rate loop and everything around it.

One module a job:

- :mod:`.loop`        the absolute-schedule loop and its statistics
- :mod:`.realtime`    SCHED_FIFO, mlockall, CPU affinity (each step applied or refused)
- :mod:`.sdnotify`    systemd's notify protocol over AF_UNIX datagrams
- :mod:`.server`      the control socket (JSON lines), off the loop thread
- :mod:`.requests`    the socket's commands, their fields and the checks on them
- :mod:`.client`      the other end of it, for the CLI
- :mod:`.lock`        one daemon per socket: flock on ``<socket>.lock``, holding the pid
- :mod:`.logs`        structlog events rendered and written off the loop thread
- :mod:`.recorder`    the flight recorder (telemetry CSV on a trip)
- :mod:`.monitor`     state changes, trips, stats lines, STATUS=, exit_on_fault
- :mod:`.supervisor`  wiring: the only place a backend is connected to the control path
- :mod:`.bench`       the loop with the valve held at null, beside cyclictest
- :mod:`.free_run`    daemon.free_run's rule (preflight applies it too; the daemon never
                      imports :mod:`pendctl.preflight`)
"""
