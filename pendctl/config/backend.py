"""``backend:``: the simulated rig or the PCL-812PG and its transport."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from pendctl.config.base import Section, between

# sub-steps of the plant integrator a control period may need (root.py bounds rig.max_step_s by
# it, preflight the step the friction model shortens it to): at ~10 us an RK4 step, 1000 of them
# are already more than a 200 Hz period; 1e-12 s made the first cycle never return
MAX_SUBSTEPS = 1000
# keys of the simulated rig that moved from backend.sim to rig: (issue 9): the loader names the new
# place in the one-line error an old config gets
MOVED_TO_RIG = {
    "seed": "rig.seed", "noise": "rig.sensors.<channel>.noise",
    "chamber_mean_pressure": "rig.chamber_mean_pressure", "initial_angle": "rig.initial_angle",
    "initial_slider": "rig.initial_slider", "max_step_s": "rig.max_step_s",
}


class SimConfig(Section):
    """How the simulated rig (the ``rig:`` section) is driven."""

    mode: Literal["realtime", "lockstep"] = "realtime"


class Pcl812Config(Section):
    """PCL-812PG at register level; see docs/hardware.md for the register map."""

    base_address: Annotated[int, Field(ge=0, le=0xFFF0)] = 0x220
    transport: Literal["devport", "serial"] = "devport"
    device: str = "/dev/port"  # /dev/port, or the serial bridge's tty
    # serial bridge UART rate (8N1); 921600 is the highest rate common to FTDI/CP210x/CH340
    # USB-serial chips and to most microcontroller UARTs (on a 16 MHz AVR use 1000000). A cycle
    # (39 bytes out, 32 back) takes 0.77 ms at 921600; at 115200 it would take 6.2 ms.
    # [300, 12 Mbaud]: the slowest standard rate .. the fastest USB-serial chip (FT232H)
    baudrate: Annotated[int, Field(ge=300, le=12_000_000)] = 921600
    # refuse to open a serial bridge whose baudrate cannot carry a cycle in half the control
    # period: true, false, or auto (true unless the device is a pseudo-terminal or a USB CDC-ACM
    # device, whose baud rate is not the link's speed; a CDC bridge that forwards to a real UART
    # at this baudrate wants true)
    check_baud: bool | Literal["auto"] = "auto"
    # reply deadline for one bridge round trip [s], [100 us, 10 s]: a round trip takes 0.2-0.8 ms;
    # lock-step runs against a busy simdaq wait up to seconds (simulated time does not mind); on a
    # real rig the latency trip and the bridge's own watchdog act long before 10 s
    link_timeout_s: Annotated[float, between(1.0e-4, 10.0)] = 0.02
    adc_gain_code: Annotated[int, Field(ge=0, le=4)] = 0  # 0..4 divides full scale by 2**code
    dac_channel: Annotated[int, Field(ge=1, le=2)] = 1  # D/A channel wired to the valve
    drdy_poll_max: Annotated[int, Field(ge=1, le=100000)] = 200  # DRDY polls before timeout
    # multiplexer settle after a channel change [us], [0, 1000]: the card needs ~2 us; four
    # channels settling 1 ms each would fill most of a 200 Hz period
    settle_us: Annotated[float, between(0.0, 1000.0)] = 2.0


class BackendConfig(Section):
    kind: Literal["sim", "pcl812"] = "sim"
    sim: SimConfig = SimConfig()
    pcl812: Pcl812Config = Pcl812Config()
