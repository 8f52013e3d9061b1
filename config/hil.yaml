# pendctl hardware-in-the-loop (HIL): the real daemon and the real PCL-812PG register-level
# driver, over the serial bridge, against `pendctl simdaq` (a simulated card and rig in another
# process) on a pseudo-terminal, or on a second PC behind a null-modem cable. See README.md
# "Hardware in the loop" and docs/hardware.md "Port I/O: the serial bridge".
#
#   first:       mkdir -p /tmp/pendctl-hil   (the daemon creates no socket folder but /run/pendctl)
#   terminal 1:  pendctl simdaq --config config/hil.yaml --control /tmp/pendctl-hil/simdaq.sock
#                (prints the pty path, e.g. /dev/pts/3)
#   terminal 2:  pendctl start --config config/hil.yaml --set backend.pcl812.device=/dev/pts/3
#
# The plant, sensors, estimator and controller are config/pendulum.yaml's (simdaq simulates the
# rig from this same file). What differs from config/bridge.yaml is tuned for a HIL run on a
# busy machine: a latency limit and a reply deadline that ordinary scheduling jitter does not
# reach, a short run of bad frames tolerated, and the daemon's socket and flight recorder in /tmp
# (the tests override both). This 2-core VM also stalls for 50-200 ms at random, which these do
# reach: the HIL tests of behaviour therefore run in lock step (simdaq --lockstep and
# daemon.free_run: lateness 0, see tests/hil.py), and the real-time ones accept a trip only
# when a stall explains it (a latency trip whose late_ms exceeds the limit).
#
# So this file extends config/bridge.yaml (which extends config/pendulum.yaml): only what a
# HIL run changes is here; this file's keys are laid over bridge.yaml's, and --set over both.

extends: bridge.yaml

limits:
  # HIL: 150 ms, 30 periods. The lab's 25 ms would trip on this VM's jitter; its 50-200 ms
  # stalls still trip it now and then (see the top); the latency test stalls the daemon for
  # 400 ms, far past it.
  max_latency_ms: 150.0 # trip when a cycle starts later than this behind schedule [ms]
  # max_corrupt_frames stays 3 (pendulum.yaml's): a bad frame (CRC error, short or late reply,
  # a reply missing its deadline) skips one cycle, the D/A holding its last command; 3 in a row
  # trip. 3 x link_timeout_s = 150 ms, the same budget as max_latency_ms.

backend:
  pcl812:
    # A pty round trip takes ~0.1-0.2 ms, but simdaq runs at normal priority on a busy machine:
    # 50 ms is far above its jitter; a miss is a bad frame (see limits.max_corrupt_frames), not a
    # trip. A stall of the whole VM costs at most one (the reply waits in the tty when the daemon
    # looks again); three in a row need simdaq alone stalled 150 ms. Lock-step tests: 1 s.
    link_timeout_s: 0.05 # reply deadline for one bridge round trip [s]
  # backend.sim is not used here (simdaq runs in real time unless started with --lockstep); the
  # rig simdaq simulates behind the card is pendulum.yaml's rig:

daemon:
  socket: /tmp/pendctl-hil/pendctl.sock  # control socket (JSON lines); tests put theirs in a tmp dir
  flight_recorder_dir: /tmp/pendctl-hil  # where trip recordings go (tests: a tmp dir)
  # daemon.free_run stays false (pendulum.yaml's). Lock-step runs only: with `pendctl simdaq
  # --lockstep` (the rig advances one period per read) set it true and the loop runs unpaced,
  # simulated time k * period, lateness 0, so ten minutes of balancing take well under a
  # minute. Never true on a real rig (nothing paces the valve).
