"""``limits:``: the safety supervisor's trip limits and the capture window.

The bounds that depend on the loop rate (max_latency_ms, max_corrupt_frames)
or on other sections (stroke vs. the cylinder and the slider sensor) are
checked across sections in :mod:`pendctl.config.root`.
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import Field, model_validator

from pendctl.config.base import Section, between

# gauge pressures [Pa]: a perfect vacuum is -1.013e5 Pa gauge (the weather moves it a few kPa);
# 20 bar is past any pneumatic part (the MPYE-5 is rated 10 bar)
GaugePa = Annotated[float, between(-1.05e5, 2.0e6)]
# the latency trip: never above 250 ms, about twice the pendulum's unstable time constant
# (1/7.4 rad/s = 135 ms); a cycle that late has already lost it. (root.py: also at most 50 and at
# least 1 control period)
MAX_LATENCY_MS = 250.0
# consecutive bad frames are blind cycles (the D/A holds its last command): at most this long
MAX_BLIND_S = 0.25


class LimitsConfig(Section):
    # trip when |slider| from centre exceeds this [m]; (0, 2.5]: half the longest stroke (root.py:
    # also inside plant.stroke/2 and the slider sensor's span)
    stroke: Annotated[float, between(0.0, 2.5, lo_open=True)] = 0.2
    angle: Annotated[float, Field(gt=0, lt=math.pi / 2)] = 0.35  # trip beyond this [rad]
    pressure_min: GaugePa = -1.0e5  # trip when a chamber reads below this (gauge) [Pa]
    pressure_max: GaugePa = 8.0e5  # trip when a chamber reads above this (gauge) [Pa]
    max_latency_ms: Annotated[float, between(0.0, MAX_LATENCY_MS, lo_open=True)] = 25.0
    # corrupt frames in a row to trip, [1, 50] (root.py: also at most MAX_BLIND_S of periods)
    max_corrupt_frames: Annotated[int, Field(ge=1, le=50)] = 3
    arm_angle: Annotated[float, between(0.0, 1.0, lo_open=True)] = 0.03  # capture: |angle| below [rad]
    arm_stroke: Annotated[float, between(0.0, 2.5, lo_open=True)] = 0.05  # |slider| from centre [m]
    # ... held for this long before arming [s], [0, 600]: 100 s is a test's "never arm"
    arm_hold_s: Annotated[float, between(0.0, 600.0)] = 0.5
    # sustained overruns trip "overruns": more than this fraction of the control periods in
    # overrun_window_s woken a period or more late means this PC cannot hold controller.rate_hz
    # (a loop whose cycle takes 1.5 periods overruns one period in 3). One stall, however long,
    # is one overrun (max_latency_ms catches the long ones); a serial bridge on a busy machine
    # overran 5 % of its periods here and balanced. (0, 1]
    max_overrun_fraction: Annotated[float, between(0.0, 1.0, lo_open=True)] = 0.25
    overrun_window_s: Annotated[float, between(0.0, 60.0, lo_open=True)] = 1.0  # [s], (0, 60]
    # valve chatter trips "valve_chatter": more than this many rail-to-rail swings of the command
    # (from within 5 % of the span of one rail to within 5 % of the other) in valve_swing_window_s
    # while RUNNING (the feedback or a bring-up experiment). A loop that has lost its margin on
    # its rig slams the valve 0-10 V: 40 swings a second at 20 Hz (the pneumatic drive with 5 ms
    # of delay), 5-10 a second at 3-5 Hz with the pendulum swinging 3-15 deg (35-50 ms of delay).
    # A healthy recovery made none, from every flick up to the stroke trip on both drives (README
    # "Safety"). [1, 10000] (root.py: also fewer than the window's periods, or it could fire only
    # on a swing every period)
    max_valve_swings: Annotated[int, Field(ge=1, le=10000)] = 4
    valve_swing_window_s: Annotated[float, between(0.0, 60.0, lo_open=True)] = 1.0  # [s], (0, 60]

    @model_validator(mode="after")
    def _windows(self) -> LimitsConfig:
        if self.arm_angle >= self.angle:
            raise ValueError(f"arm_angle: got {self.arm_angle}, expected < angle ({self.angle})")
        if self.arm_stroke >= self.stroke:
            raise ValueError(
                f"arm_stroke: got {self.arm_stroke}, expected < stroke ({self.stroke})"
            )
        if not self.pressure_min < self.pressure_max:
            raise ValueError(
                f"pressure_min: got {self.pressure_min}, expected < pressure_max "
                f"({self.pressure_max})"
            )
        return self
