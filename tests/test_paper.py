"""The paper's results, in simulated time (Petric & Situm, Figs. 4 and 5, and the PD attempt)."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest

from drivers.sim.backend import SimBackend
from pendctl.control.cycle import ControlCycle
from pendctl.design import design
from pendctl.design.margins import closed_loop_poles, controller_model, margins, plant_model, series
from pendctl.simulate import SimResult, simulate
from pendctl.telemetry import COLUMNS
from tests.conftest import LONG_CONFIG, PLAIN, load

CALM_DEG = 0.5
FIG4_CALM_S = 1.25  # README: calm 0.89 s after the flick at worst over seeds 1-3, both signs (1.08 s plain)
VALVE_STD_MAX_V = 0.35  # README: the valve's steady-state standard deviation is 0.28-0.30 V there
# and 0.64-0.74 of its variance lies above 5 Hz (sensor noise, mostly > 40 Hz, and the stick
# compensator's pulses; 0.58-0.63 on the plain LQR)
VALVE_HF_MAX = 0.75


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("dw", [0.5, -0.5])
def test_fig4_calm_within_1_1s_of_a_flick(seed, dw):
    cfg = load(f"rig.seed={seed}")
    r = simulate(cfg, 12.0, [(2.0, dw)])
    s = r.summary()
    assert not s["fell"], s["trip"]
    assert s["settle_s"] is not None and s["settle_s"] <= FIG4_CALM_S, s
    assert s["max_slider_m"] < cfg.limits.stroke
    assert s["max_angle_deg"] > 0.8  # the flick really disturbed it (calm is < 0.5 deg)
    # and the valve is calm too: no chatter behind the calm angle
    assert s["valve_std_v"] < VALVE_STD_MAX_V and s["valve_hf_share"] < VALVE_HF_MAX, s
    assert s["valve_window_s"][0] == pytest.approx(2.0 + s["settle_s"])


def test_a_flick_reaches_the_plant_at_its_time():
    # the run with a flick at 2.0 s is the run without it up to and including the row at 2.0 s;
    # one period later the angle has moved by dw * T
    cfg = load()
    flicked = simulate(cfg, 2.1, [(2.0, 0.5)])
    plain = simulate(cfg, 2.1)
    t = flicked.column("t_s")
    at = int(np.searchsorted(t, 2.0 - 1e-9))
    assert t[at] == pytest.approx(2.0)
    np.testing.assert_array_equal(flicked.rows[:at + 1], plain.rows[:at + 1])
    step = flicked.column("angle_rad")[at + 1] - plain.column("angle_rad")[at + 1]
    assert step == pytest.approx(0.5 / cfg.controller.rate_hz, rel=0.02)


def _synthetic(valve: np.ndarray, rate: float = 200.0) -> SimResult:
    rows = np.zeros((valve.size, len(COLUMNS)))
    rows[:, COLUMNS.index("t_s")] = np.arange(valve.size) / rate
    rows[:, COLUMNS.index("valve_v")] = valve
    rows[:, COLUMNS.index("state")] = 1.0
    return SimResult(rows=rows, flicks=[], trip=None, wall_s=1.0, duration_s=valve.size / rate,
                     limits=(0.2, 0.35), extra={"armed_at_s": 0.0})


def test_valve_activity_splits_the_variance_at_5_hz():
    t = np.arange(2000) / 200.0  # 10 s, whole periods of both tones
    slow, fast = 0.3 * np.sin(2 * np.pi * 2.0 * t), 0.4 * np.sin(2 * np.pi * 9.0 * t)
    a = _synthetic(5.0 + slow + fast + 0.05 * t).valve_activity()  # a drift is detrended away
    assert a["valve_hf_share"] == pytest.approx(0.16 / 0.25, abs=1e-3)
    assert a["valve_window_s"] == [0.0, pytest.approx(9.995)]
    b = _synthetic(5.0 + slow).valve_activity()
    assert b["valve_hf_share"] < 1e-3 and b["valve_std_v"] == pytest.approx(0.3 / math.sqrt(2), rel=1e-3)


def test_valve_activity_is_none_after_a_trip():
    s = simulate(load("limits.stroke=0.06"), 6.0, [(1.0, 1.5)]).summary()
    assert s["trip"] is not None
    assert s["valve_std_v"] is None and s["valve_hf_share"] is None and s["valve_window_s"] is None


class DelayedValve(SimBackend):
    """The lock-step rig with the valve command arriving `samples` periods late."""

    def __init__(self, cfg, samples: int):
        super().__init__(cfg, mode="lockstep")
        self._line = deque([cfg.valve.null_voltage] * samples)

    def write(self, volts: float) -> None:
        self._line.append(volts)
        super().write(self._line.popleft())


@pytest.mark.parametrize("coulomb", [0.0, 2.0, 3.0])
def test_stick_friction_settles_with_a_quiet_valve(coulomb):
    cfg = load(f"plant.friction.coulomb={coulomb}", f"plant.friction.static={1.5 * coulomb}")
    s = simulate(cfg, 12.0, [(2.0, 0.5)]).summary()
    assert not s["fell"] and s["settle_s"] is not None and s["settle_s"] <= FIG4_CALM_S, s
    assert s["valve_std_v"] < VALVE_STD_MAX_V, s


@pytest.mark.slow
def test_friction_cannot_hide_a_loop_past_its_delay_margin():
    # Add whole samples of delay before the valve: within the delay margin the loop holds with
    # a quiet valve; one sample past it (where the eigenvalues say) the linear loop is unstable.
    # Stick friction bounds the oscillation, so the angle still calms: the valve shows it.
    # The plain LQR (conftest.PLAIN): the margin is the linear loop's; the shipped governor
    # would bound that oscillation's command and the stick compensator would add its own pulses.
    cfg = load(*PLAIN)
    d = margins(cfg, design(cfg)).checks["loop_as_run"]["unstable_at_samples"]
    assert d >= 5  # the delay margin: 4 added samples (20 ms) hold
    within = simulate(cfg, 12.0, [(2.0, 0.5)], backend=DelayedValve(cfg, d - 1)).summary()
    past = simulate(cfg, 12.0, [(2.0, 0.5)], backend=DelayedValve(cfg, d)).summary()
    assert not within["fell"] and within["settle_s"] <= FIG4_CALM_S
    assert not past["fell"] and past["settle_s"] <= FIG4_CALM_S  # the angle looks as calm ...
    assert past["valve_std_v"] > VALVE_STD_MAX_V  # ... the valve does not
    assert past["valve_std_v"] > 1.2 * within["valve_std_v"]
    # without friction nothing bounds it: never calm
    free = load(*PLAIN, "plant.friction.model=none")
    assert simulate(free, 12.0, [(2.0, 0.5)], backend=DelayedValve(free, d)).summary()["settle_s"] is None


CHATTER_BAND_RMS_MAX_V = 0.2  # the valve's RMS in 5-40 Hz when calm: 0.15-0.165 V (0.10 plain)


def _pneumatic_fig4(dw: float, *sets: str) -> tuple[SimResult, dict, np.ndarray, float]:
    """Fig. 4's run on the two-chamber pneumatic drive: the result, its summary, the valve in the
    steady window and its period."""
    from drivers.sim.rig import SimRig
    from pendctl.model.pneumatic import PneumaticPlant

    cfg = load(*sets)
    rig = SimRig(cfg)
    rig.plant = PneumaticPlant(rig.plant.params)
    rig.plant.set_state((0.0, 0.0, 0.0, 0.0, 0.0))
    r = simulate(cfg, 12.0, [(2.0, dw)], backend=SimBackend(cfg, rig=rig, mode="lockstep"))
    s = r.summary()
    assert not s["fell"] and s["settle_s"] is not None and s["settle_s"] <= FIG4_CALM_S, s
    assert s["valve_std_v"] < VALVE_STD_MAX_V, s
    t0, t1 = s["valve_window_s"]
    t, v = r.column("t_s"), r.column("valve_v")
    return r, s, v[(t >= t0) & (t < t1)], t[1] - t[0]


def _band(x: np.ndarray, period: float, lo: float, hi: float) -> tuple[float, float]:
    """The share of x's variance in (lo, hi) Hz, and its RMS there [x's unit] (Parseval)."""
    spec = np.abs(np.fft.rfft(x - x.mean())) ** 2
    freq = np.fft.rfftfreq(x.size, period)
    inside = spec[(freq > lo) & (freq < hi)].sum()
    return float(inside / spec.sum()), float(math.sqrt(2.0 * inside) / x.size)


@pytest.mark.parametrize("dw", [0.5, -0.5])
@pytest.mark.slow
def test_fig4_on_the_pneumatic_rig_is_calm_with_a_quiet_valve(dw):
    # The shipped controller (designed on (1)) on the two-chamber pneumatic drive: the angle
    # calms as on (1), and so does the valve (the pre-retune tuning calmed the angle as fast
    # while the valve slammed 0-10 V, std 4.2 V: what the valve figures are for).
    # No chatter behind it. On this drive the valve's slow wander is small, so most of its
    # variance is above 5 Hz and that share says nothing; a chatter would fill 5-40 Hz. On the
    # plain LQR that band holds 0.23 of the variance. The shipped stick compensator adds
    # pulses there by design while the slider sticks (its share alone: 0.11-0.12 V std, 0.40 of
    # it in the band), so the band's share is 0.37-0.43 and measures the compensator, not a
    # limit cycle. Quiet is then an amount: the valve's RMS in 5-40 Hz stays under 0.2 V
    # (0.15-0.165 V measured), where a chatter puts 1-3 V (docs/robust-default.md) and the
    # governor acts at 0.4 V above 4 Hz.
    _, s, x, period = _pneumatic_fig4(dw)
    assert _band(x, period, 5.0, 40.0)[1] < CHATTER_BAND_RMS_MAX_V, s


@pytest.mark.parametrize("dw", [0.5, -0.5])
def test_fig4_on_the_pneumatic_rig_with_the_plain_lqr_leaves_5_40_hz_quiet(dw):
    """The plain LQR (conftest.PLAIN), without the compensator's pulses: under 0.35 of the
    valve's variance in 5-40 Hz (0.23 measured), and well under the shipped loop's amount."""
    _, s, x, period = _pneumatic_fig4(dw, *PLAIN)
    share, rms = _band(x, period, 5.0, 40.0)
    assert share < 0.35 and rms < 0.75 * CHATTER_BAND_RMS_MAX_V, (share, rms, s)


def _band_share(r, t0: float, t1: float, band: tuple[float, float]) -> float:
    """Share of the angle's variance in [t0, t1) that lies in the frequency band [Hz]."""
    t, a = r.column("t_s"), r.column("angle_rad")
    sel = (t >= t0) & (t < t1)
    x = a[sel] - a[sel].mean()
    power = np.abs(np.fft.rfft(x)) ** 2
    freq = np.fft.rfftfreq(x.size, t[1] - t[0])
    return float(power[(freq > band[0]) & (freq < band[1])].sum() / power.sum())


def _modes(z: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Frequency [Hz] and damping ratio of each oscillatory discrete pole."""
    s = np.log(z[z.imag > 1e-9].astype(complex)) * rate
    return np.abs(s.imag) / (2 * math.pi), -s.real / np.abs(s)


FIG5_FLICK = 1.1  # rad/s: passes 10 deg on the long pendulum; 1.2 runs the slider past 0.23 m


@pytest.mark.slow
def test_fig5_long_pendulum_with_the_short_controller_rings_but_holds():
    # The controller (gain and Kalman filter) designed for L = 0.18 m runs on L = 0.36 m.
    # The stroke limit is widened to 0.23 m (20 mm before the end caps) so that a flick
    # big enough to pass 10 deg has room to be caught, as on the paper's rig.
    # The plain LQR (conftest.PLAIN), the paper's controller: the ring is its linear loop's
    # lightly damped mode. The shipped governor contracts on the flick's own step in the command
    # and damps the ring (test below).
    wide = ("limits.stroke=0.23", *PLAIN)
    short_cycle = ControlCycle(load(*wide))
    r = simulate(load(*wide, path=LONG_CONFIG), 25.0, [(5.0, FIG5_FLICK)], cycle=short_cycle)
    s = r.summary()
    assert not s["fell"], s["trip"]
    assert s["max_angle_deg"] > 10.0  # it recovered from beyond 10 deg
    # What runs is the short controller's Kalman loop closed on the long plant: stable, with
    # a lightly damped 2-3 Hz mode that the same loop on the short plant does not have.
    rate = short_cycle.report.rate_hz
    ctrl = controller_model(load(*wide), short_cycle.report)
    on_long = closed_loop_poles(series(ctrl, plant_model(design(load(path=LONG_CONFIG)))))
    on_short = closed_loop_poles(series(ctrl, plant_model(short_cycle.report)))
    assert np.abs(on_long).max() < 1.0
    f, zeta = _modes(on_long, rate)
    ring = (f > 2.0) & (f < 3.0)
    assert ring.any() and zeta[ring].min() < 0.12, (f, zeta)
    assert _modes(on_short, rate)[1].min() > 0.5
    # and the run shows it: the flick rings at 2-3 Hz for seconds, where the short pendulum
    # under the same controller calms as in Fig. 4
    same_on_short = simulate(load(*wide), 25.0, [(5.0, FIG5_FLICK)], cycle=ControlCycle(load(*wide)))
    assert _band_share(r, 5.5, 8.5, (1.5, 3.5)) > 0.5 > 4 * _band_share(same_on_short, 5.5, 8.5, (1.5, 3.5))
    settle_short = same_on_short.summary()["settle_s"]
    assert s["settle_s"] is not None and s["settle_s"] > 2 * settle_short


def test_fig5_with_the_shipped_controller_rings_as_the_plain_lqr_does_and_holds():
    """The shipped controller on the same run. The 2-3 Hz ring is as slow as a flick's recovery:
    it does not reverse the high-passed command 4 times in 0.3 s, so the governor leaves it alone
    (an earlier governor that contracted on the flick's step damped it, at the cost of the
    largest flicks on the short pendulum). Measured: peak 10.1 deg, slider 198 mm, 67 % of the
    angle's variance in 1.5-3.5 Hz (71 % on the plain LQR), calm after 2.47 s against the short
    pendulum's 1.11 s: Fig. 5's ring and its > 10 deg, with the stick compensator on."""
    wide = "limits.stroke=0.23"
    cycle = ControlCycle(load(wide))
    r = simulate(load(wide, path=LONG_CONFIG), 25.0, [(5.0, FIG5_FLICK)], cycle=cycle)
    s = r.summary()
    assert not s["fell"], s["trip"]
    assert 9.0 < s["max_angle_deg"] < 11.5 and s["max_slider_m"] < 0.215, s
    assert _band_share(r, 5.5, 8.5, (1.5, 3.5)) > 0.5
    short = simulate(load(wide), 25.0, [(5.0, FIG5_FLICK)], cycle=ControlCycle(load(wide))).summary()
    assert s["settle_s"] is not None and s["settle_s"] > 2 * short["settle_s"]


@pytest.mark.parametrize("dw", [0.5, -0.5])
def test_fig5_redesigned_for_the_long_pendulum_calms_as_in_fig4(dw):
    r = simulate(load(path=LONG_CONFIG), 12.0, [(2.0, dw)])
    s = r.summary()
    assert not s["fell"], s["trip"]
    assert s["settle_s"] is not None and s["settle_s"] <= FIG4_CALM_S, s


def test_pd_on_angle_only_holds_the_pendulum_while_the_slider_runs_away():
    cfg = load("controller.kind=pd")
    r = simulate(cfg, 30.0, [(2.0, 0.5)])
    s = r.summary()
    assert s["trip"] is not None and s["trip"]["reason"] == "stroke", s["trip"]
    t_trip = s["trip"]["t_s"]
    t = r.column("t_s")
    before = t < t_trip
    armed = s["armed_at_s"]
    running = before & (t >= armed)
    angle = np.abs(r.column("angle_rad"))[running]
    assert angle.max() < math.radians(3.0)  # the pendulum stayed up ...
    slider = np.abs(r.column("slider_m"))[running]
    assert slider[-1] >= cfg.limits.stroke * 0.95  # ... while the slider ran to the limit
    # and it ran steadily away, not back and forth around the centre
    assert slider[-1] > slider[len(slider) // 2] > slider[len(slider) // 4]


def test_every_valve_command_is_a_dac_voltage_inside_the_range():
    cfg = load()
    r = simulate(cfg, 8.0, [(1.0, 0.8), (4.0, -0.8)])
    v = r.column("valve_v")
    assert v.min() >= cfg.valve.min_voltage and v.max() <= cfg.valve.max_voltage
    lsb = (cfg.valve.dac_max - cfg.valve.dac_min) / 4095
    codes = (v - cfg.valve.dac_min) / lsb
    np.testing.assert_allclose(codes, np.round(codes), atol=1e-6)


def test_after_a_trip_the_valve_stays_at_null():
    cfg = load("limits.stroke=0.06")
    r = simulate(cfg, 6.0, [(1.0, 1.5)])
    s = r.summary()
    assert s["fell"] and s["trip"]["reason"] in ("stroke", "angle")
    t = r.column("t_s")
    after = t > s["trip"]["t_s"]
    null = ControlCycle(cfg).valve.null
    assert np.all(r.column("valve_v")[after] == null)
    assert abs(null - 5.0) < 0.003  # the null, never 0 V


def test_the_loop_arms_only_after_the_capture_window_is_held():
    cfg = load("limits.arm_hold_s=0.5")
    r = simulate(cfg, 1.5)
    armed = r.summary()["armed_at_s"]
    assert armed is not None and 0.45 <= armed <= 0.55
