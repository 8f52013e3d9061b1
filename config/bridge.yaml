# pendctl: the Petric & Situm pneumatic inverted pendulum, on a PCL-812PG behind a serial
# bridge: the real bridge, or `pendctl simdaq --config config/bridge.yaml` (a simulated card
# on a pseudo-terminal; it prints the path to pass with --set backend.pcl812.device=PATH).
# Everything else is config/pendulum.yaml's (extends: below; this file's keys are laid over
# it, and --set over both), the bridge's UART at its 921600 baud, 8N1 (a pty ignores it).
# The frames and the baud-rate check: docs/hardware.md, "Port I/O: the serial bridge".

extends: pendulum.yaml

backend:
  kind: pcl812         # sim | pcl812 (here: the serial bridge to `pendctl simdaq`)
  pcl812:
    transport: serial    # devport (/dev/port, needs CAP_SYS_RAWIO) | serial (a bridge)
    device: /dev/ttyUSB0 # the bridge tty; for simdaq: --set backend.pcl812.device=/dev/pts/N
