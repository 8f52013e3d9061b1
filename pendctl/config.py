"""The YAML configuration: schema, loading, ``--set`` overrides, one-line errors.

Every option is declared once here with its unit, its default and its range,
and is read where it is used (Klipper's rule). Unknown keys, wrong types,
NaN/inf and physically meaningless values are rejected before anything runs,
each as one line ``config error: FILE: key.path: got VALUE, expected ...``.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pendctl.errors import ConfigError

PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
STATE_NAMES = ("q1", "q1_dot", "q2", "q2_dot", "dp")
STATE_UNITS = ("m", "m/s", "rad", "rad/s", "Pa")
GAIN_UNITS = ("V/m", "V/(m/s)", "V/rad", "V/(rad/s)", "V/Pa")
CHANNELS = ("slider", "angle", "pressure_a", "pressure_b")


class Section(BaseModel):
    """Strict: YAML ``"1.5"`` is not a number, and unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


# --------------------------------------------------------------------------- plant
class FrictionConfig(Section):
    """Reset-integrator stick friction (Haessig & Friedland 1991) on the slider."""

    model: Literal["none", "reset_integrator"] = "reset_integrator"
    coulomb: NonNegFloat = 3.0  # sliding (Coulomb) force Fc = k z0 [N]
    static: NonNegFloat = 4.5  # breakaway force Fs = (1 + a) k z0 [N]
    stiffness: PosFloat = 1.0e5  # bristle stiffness k [N/m]
    damping: NonNegFloat | None = None  # bristle damping beta [N s/m]; None = 2 sqrt(k m)

    @model_validator(mode="after")
    def _static_at_least_coulomb(self) -> FrictionConfig:
        if self.static < self.coulomb:
            raise ValueError(
                f"static: got {self.static}, expected >= coulomb ({self.coulomb}): "
                "breakaway is never below sliding friction"
            )
        return self


class PlantConfig(Section):
    """The paper's list of symbols, SI units."""

    m1: PosFloat  # slider mass [kg]
    m2: PosFloat  # pendulum mass [kg]
    L: PosFloat  # pivot to pendulum centre of gravity [m]
    J: NonNegFloat = 0.0  # pendulum inertia about its centre of gravity [kg m^2]
    g: PosFloat = 9.81  # gravity [m/s^2]
    b: NonNegFloat  # viscous friction [N s/m]
    A: PosFloat  # piston area [m^2]
    tau: PosFloat  # valve/pressure lag time constant [s]
    K: PosFloat  # pressure gain [Pa/V]
    stroke: PosFloat = 0.5  # cylinder stroke, end cap to end cap [m]
    friction: FrictionConfig = FrictionConfig()


# --------------------------------------------------------------------------- valve
class ValveConfig(Section):
    null_voltage: float = 5.0  # command with the spool centred, no flow [V]
    min_voltage: float = 0.0  # lowest command the D/A may send [V]
    max_voltage: float = 10.0  # highest command the D/A may send [V]
    dac_bits: Annotated[int, Field(ge=1, le=16)] = 12
    dac_min: float = 0.0  # D/A output at code 0 [V]
    dac_max: float = 10.0  # D/A output at full code [V] (0-10 V jumper)

    @model_validator(mode="after")
    def _ordered(self) -> ValveConfig:
        if not self.min_voltage < self.max_voltage:
            raise ValueError(
                f"min_voltage: got {self.min_voltage}, expected < max_voltage ({self.max_voltage})"
            )
        if not self.min_voltage <= self.null_voltage <= self.max_voltage:
            raise ValueError(
                f"null_voltage: got {self.null_voltage}, expected within "
                f"[min_voltage, max_voltage] = [{self.min_voltage}, {self.max_voltage}]"
            )
        if not self.dac_min < self.dac_max:
            raise ValueError(f"dac_min: got {self.dac_min}, expected < dac_max ({self.dac_max})")
        if self.min_voltage < self.dac_min or self.max_voltage > self.dac_max:
            raise ValueError(
                f"min_voltage: got [{self.min_voltage}, {self.max_voltage}], expected inside "
                f"the D/A range [{self.dac_min}, {self.dac_max}]"
            )
        return self


# --------------------------------------------------------------------------- sensors
class ChannelConfig(Section):
    """One analogue input: SI = scale * (volts - offset); outside [valid_min, valid_max] is a fault."""

    channel: Annotated[int, Field(ge=0, le=15)]
    scale: float  # SI units per volt (m/V, rad/V, Pa/V)
    offset: float = 0.0  # volts at SI zero (before calibration)
    valid_min: float = -4.95  # below this the wire is broken or the sensor dead [V]
    valid_max: float = 4.95  # above this likewise [V]

    @model_validator(mode="after")
    def _sane(self) -> ChannelConfig:
        if self.scale == 0.0:
            raise ValueError("scale: got 0, expected a non-zero SI-per-volt factor")
        if not self.valid_min < self.valid_max:
            raise ValueError(
                f"valid_min: got {self.valid_min}, expected < valid_max ({self.valid_max})"
            )
        return self


class SensorsConfig(Section):
    slider: ChannelConfig = ChannelConfig(channel=0, scale=0.05)
    angle: ChannelConfig = ChannelConfig(channel=1, scale=0.1)
    pressure_a: ChannelConfig = ChannelConfig(
        channel=2, scale=2.5e5, offset=1.0, valid_min=0.8, valid_max=4.95
    )
    pressure_b: ChannelConfig = ChannelConfig(
        channel=3, scale=2.5e5, offset=1.0, valid_min=0.8, valid_max=4.95
    )
    adc_bits: Annotated[int, Field(ge=1, le=16)] = 12
    adc_range: PosFloat = 5.0  # bipolar full scale of the A/D, +-adc_range [V]
    calibration_file: str | None = None  # zeros written by `pendctl calibrate`

    @model_validator(mode="after")
    def _distinct_channels(self) -> SensorsConfig:
        used: dict[int, str] = {}
        for name in CHANNELS:
            ch = getattr(self, name).channel
            if ch in used:
                raise ValueError(
                    f"{name}.channel: got {ch}, expected a channel not already used by {used[ch]}"
                )
            used[ch] = name
        return self


# --------------------------------------------------------------------------- estimator
class KalmanConfig(Section):
    """Steady-state Kalman filter on the discretised linear model."""

    force_noise: PosFloat = 2.0  # process noise: unmodelled force on the slider, 1 sigma [N]
    torque_noise: PosFloat = 0.005  # process noise: disturbance torque on the pendulum [N m]
    pressure_noise: PosFloat = 2.0e3  # process noise on dp [Pa]
    slider_noise: PosFloat = 2.0e-4  # measurement noise of q1, 1 sigma [m]
    angle_noise: PosFloat = 5.0e-4  # measurement noise of q2 [rad]
    dp_noise: PosFloat = 2.0e3  # measurement noise of dp [Pa]


class EstimatorConfig(Section):
    kind: Literal["filtered_derivative", "kalman"] = "kalman"
    derivative_cutoff_hz: PosFloat = 20.0  # corner of the dirty derivative s/(s/wc + 1)
    lowpass_hz: PosFloat | None = None  # optional first-order low-pass on q1, q2, dp
    kalman: KalmanConfig = KalmanConfig()


# --------------------------------------------------------------------------- controller
class LqrConfig(Section):
    """LQR weights. Default: Bryson's rule from acceptable maxima, Q_ii = 1/max_i^2."""

    state_max: list[PosFloat] = [0.05, 0.5, 0.01, 0.5, 2.0e5]  # [m, m/s, rad, rad/s, Pa]
    input_max: PosFloat = 2.0  # acceptable valve excursion from null [V]
    Q: list[float] | list[list[float]] | None = None  # explicit Q (5 diagonal or 5x5); wins
    R: PosFloat | None = None  # explicit R [1/V^2]; wins over input_max

    @model_validator(mode="after")
    def _shapes(self) -> LqrConfig:
        if len(self.state_max) != 5:
            raise ValueError(
                f"state_max: got {len(self.state_max)} values, expected 5 (one per state)"
            )
        if self.Q is not None:
            q = np.asarray(self.Q, dtype=float)
            if q.shape == (5,):
                q = np.diag(q)
            if q.shape != (5, 5):
                raise ValueError(f"Q: got shape {q.shape}, expected 5 diagonal values or 5x5")
            if not np.all(np.isfinite(q)):
                raise ValueError("Q: got a non-finite entry, expected finite numbers")
            if not np.allclose(q, q.T):
                raise ValueError("Q: got an asymmetric matrix, expected symmetric")
            if np.min(np.linalg.eigvalsh(q)) < -1e-12 * max(1.0, np.max(np.abs(q))):
                raise ValueError("Q: got a matrix with a negative eigenvalue, expected PSD")
        return self

    def q_matrix(self) -> np.ndarray:
        if self.Q is not None:
            q = np.asarray(self.Q, dtype=float)
            return np.diag(q) if q.ndim == 1 else q
        return np.diag(1.0 / np.asarray(self.state_max) ** 2)

    def r_matrix(self) -> np.ndarray:
        r = self.R if self.R is not None else 1.0 / self.input_max**2
        return np.array([[r]])


class PdConfig(Section):
    """The paper's first try: PD on the angle alone (the slider drifts away)."""

    kp: float = 60.0  # [V/rad]
    kd: float = 6.0  # [V/(rad/s)]


class FrictionCompensationConfig(Section):
    """Feed-forward of the estimated Coulomb force, in the sign of the slider velocity."""

    enabled: bool = False
    force: NonNegFloat = 0.0  # compensated force [N]
    velocity_band: PosFloat = 0.01  # tanh smoothing band of the sign [m/s]


class ControllerConfig(Section):
    rate_hz: Annotated[float, Field(gt=0, le=20000)] = 200.0  # control loop rate [Hz]
    kind: Literal["lqr", "pd"] = "lqr"
    lqr: LqrConfig = LqrConfig()
    pd: PdConfig = PdConfig()
    gain: list[float] | None = None  # explicit K, 5 SI numbers; replaces the LQR design
    slider_reference: float = 0.0  # slider set-point from stroke centre [m]
    friction_compensation: FrictionCompensationConfig = FrictionCompensationConfig()

    @model_validator(mode="after")
    def _gain_len(self) -> ControllerConfig:
        if self.gain is not None and len(self.gain) != 5:
            raise ValueError(
                f"gain: got {len(self.gain)} values, expected 5 "
                f"({', '.join(GAIN_UNITS)})"
            )
        return self


# --------------------------------------------------------------------------- limits
class LimitsConfig(Section):
    stroke: PosFloat = 0.2  # trip when |slider| from centre exceeds this [m]
    angle: Annotated[float, Field(gt=0, lt=math.pi / 2)] = 0.35  # trip beyond this [rad]
    pressure_min: float = -1.0e5  # trip when a chamber reads below this (gauge) [Pa]
    pressure_max: float = 8.0e5  # trip when a chamber reads above this (gauge) [Pa]
    max_latency_ms: PosFloat = 25.0  # trip when a cycle wakes later than this [ms]
    max_corrupt_frames: Annotated[int, Field(ge=1)] = 3  # corrupt frames in a row to trip
    arm_angle: PosFloat = 0.03  # capture window: |angle| below this [rad]
    arm_stroke: PosFloat = 0.05  # capture window: |slider| from centre below this [m]
    arm_hold_s: NonNegFloat = 0.5  # ... held for this long before arming [s]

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


# --------------------------------------------------------------------------- backend
class SimNoiseConfig(Section):
    slider: NonNegFloat = 1.0e-3  # sensor noise at the A/D input, 1 sigma [V]
    angle: NonNegFloat = 1.0e-3
    pressure_a: NonNegFloat = 2.0e-3
    pressure_b: NonNegFloat = 2.0e-3


class SimConfig(Section):
    """The simulated rig: the plant integrated in time behind simulated sensors."""

    mode: Literal["realtime", "lockstep"] = "realtime"
    seed: int | None = 1  # noise seed; None draws a fresh one
    noise: SimNoiseConfig = SimNoiseConfig()
    chamber_mean_pressure: float = 3.0e5  # (pA + pB)/2, gauge [Pa]
    initial_angle: float = 0.0  # [rad]
    initial_slider: float = 0.0  # from stroke centre [m]
    max_step_s: PosFloat = 1.0e-3  # longest integration sub-step [s]


class Pcl812Config(Section):
    """PCL-812PG at register level; see HARDWARE.md for the register map."""

    base_address: Annotated[int, Field(ge=0, le=0xFFF0)] = 0x220
    transport: Literal["devport", "serial"] = "devport"
    device: str = "/dev/port"  # /dev/port, or the serial bridge's tty
    # serial bridge UART rate (8N1); 921600 is the highest rate common to FTDI/CP210x/CH340
    # USB-serial chips and to most microcontroller UARTs (on a 16 MHz AVR use 1000000). A cycle
    # (39 bytes out, 32 back) takes 0.77 ms at 921600; at 115200 it would take 6.2 ms
    baudrate: Annotated[int, Field(gt=0)] = 921600
    # refuse to open a serial bridge whose baudrate cannot carry a cycle in half the control
    # period: true, false, or auto (true unless the device is a pseudo-terminal or a USB CDC-ACM
    # device, whose baud rate is not the link's speed; a CDC bridge that forwards to a real UART
    # at this baudrate wants true)
    check_baud: bool | Literal["auto"] = "auto"
    link_timeout_s: PosFloat = 0.02  # reply deadline for one bridge round trip [s]
    adc_gain_code: Annotated[int, Field(ge=0, le=4)] = 0  # 0..4 divides full scale by 2**code
    dac_channel: Annotated[int, Field(ge=1, le=2)] = 1  # D/A channel wired to the valve
    drdy_poll_max: Annotated[int, Field(ge=1, le=100000)] = 200  # DRDY polls before timeout
    settle_us: NonNegFloat = 2.0  # multiplexer settle after a channel change [us]


class BackendConfig(Section):
    kind: Literal["sim", "pcl812"] = "sim"
    sim: SimConfig = SimConfig()
    pcl812: Pcl812Config = Pcl812Config()


# --------------------------------------------------------------------------- daemon
class RealtimeConfig(Section):
    enabled: bool = True  # try SCHED_FIFO, mlockall, affinity
    required: bool = False  # a refusal is an error (exit 2) instead of a warning
    priority: Annotated[int, Field(ge=1, le=99)] = 80  # SCHED_FIFO priority
    cpu: Annotated[int, Field(ge=0)] | None = None  # pin the loop to this CPU
    lock_memory: bool = True  # mlockall(MCL_CURRENT | MCL_FUTURE)


class DaemonConfig(Section):
    socket: str = "/run/pendctl/pendctl.sock"  # control socket (JSON lines)
    socket_group: str | None = None  # group allowed to use the socket; None = owner only
    exit_on_fault: bool = False  # exit non-zero on a trip instead of holding FAULT
    flight_recorder_s: PosFloat = 5.0  # seconds of telemetry kept and dumped on a trip
    flight_recorder_dir: str = "/var/lib/pendctl"  # where trip recordings go
    status_interval_s: PosFloat = 1.0  # terminal status line / stats log period [s]
    # lock-step test runs only (against `pendctl simdaq --lockstep`, never a real rig): the loop
    # runs free, no sleep, simulated time k * period, lateness 0; the simulated rig sets the pace
    free_run: bool = False
    realtime: RealtimeConfig = RealtimeConfig()


# --------------------------------------------------------------------------- root
class Config(Section):
    plant: PlantConfig
    valve: ValveConfig = ValveConfig()
    sensors: SensorsConfig = SensorsConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    controller: ControllerConfig = ControllerConfig()
    limits: LimitsConfig = LimitsConfig()
    backend: BackendConfig = BackendConfig()
    daemon: DaemonConfig = DaemonConfig()

    @model_validator(mode="after")
    def _cross_section(self) -> Config:
        half = self.plant.stroke / 2
        if self.limits.stroke >= half:
            raise ValueError(
                f"limits.stroke: got {self.limits.stroke}, expected < plant.stroke/2 ({half}): "
                "the trip must come before the end cap"
            )
        if abs(self.controller.slider_reference) + self.limits.arm_stroke > self.limits.stroke:
            raise ValueError(
                f"controller.slider_reference: got {self.controller.slider_reference}, "
                "expected inside the stroke limit with the capture window around it"
            )
        return self


# --------------------------------------------------------------------------- loading
class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e5`` and ``2.5e5`` as floats (YAML 1.2 style).

    PyYAML follows YAML 1.1, where an exponent needs a sign and a dot (``1.0e+5``);
    config files written by people say ``1e5``, and reading that as a string would
    be a trap.
    """


_Loader.yaml_implicit_resolvers = {
    k: [r for r in v if r[0] != "tag:yaml.org,2002:float"]
    for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def yaml_load(text: str) -> Any:
    return yaml.load(text, Loader=_Loader)


def _format_value(value: Any) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _expected(err: dict[str, Any]) -> str:
    kind, msg = err["type"], err["msg"]
    if kind == "extra_forbidden":
        return "no such key (check the spelling; see config/pendulum.yaml)"
    if kind == "missing":
        return "a value (this key is required)"
    if kind == "finite_number":
        return "a finite number"
    for prefix in ("Input should be ", "Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            msg = msg[len(prefix) :]
    return msg


def _loc_path(loc: tuple[Any, ...]) -> str:
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        elif item in ("float", "int", "list[float]", "list[list[float]]", "none", "str", "bool"):
            continue  # pydantic's union-branch tags
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts) or "(top level)"


def _error_lines(exc: ValidationError, source: str, overridden: set[str]) -> list[str]:
    lines, seen = [], set()
    for err in exc.errors(include_url=False):
        path = _loc_path(err["loc"])
        msg = _expected(err)
        if err["type"] == "value_error" and ": got " in msg:
            # a model validator that names its own key and value
            key, rest = msg.split(": got ", 1)
            full = f"{path}.{key}" if path != "(top level)" and not key.startswith(path) else key
            line_path, text = full, f"got {rest}"
        else:
            got = "nothing" if err["type"] == "missing" else _format_value(err.get("input"))
            line_path, text = path, f"got {got}, expected {msg}"
        where = "--set" if any(line_path.startswith(p) for p in overridden) else source
        line = f"config error: {where}: {line_path}: {text}"
        if line not in seen:
            seen.add(line)
            lines.append(line)
    return lines


def _read_yaml(path: Path) -> dict[str, Any]:
    src = str(path)
    if not path.exists():
        raise ConfigError(f"config error: {src}: no such file, expected a YAML config file")
    if path.is_dir():
        raise ConfigError(f"config error: {src}: is a directory, expected a YAML config file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config error: {src}: cannot read ({exc}), expected a YAML file") from None
    try:
        data = yaml_load(text)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "somewhere"
        raise ConfigError(
            f"config error: {src}: {where}: YAML syntax error ({exc.problem}), "
            "expected valid YAML"
        ) from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"config error: {src}: YAML error ({exc}), expected valid YAML") from None
    if data is None:
        raise ConfigError(f"config error: {src}: got an empty file, expected a YAML mapping")
    if not isinstance(data, dict):
        raise ConfigError(
            f"config error: {src}: got a {type(data).__name__} at the top level, "
            "expected a YAML mapping of sections (plant, valve, ...)"
        )
    return data


def parse_override(text: str) -> tuple[list[str], Any]:
    """``key.path=value`` -> (["key", "path"], value parsed as YAML)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"config error: --set {text!r}: expected key.path=value")
    parts = key.strip().split(".")
    if any(not p for p in parts):
        raise ConfigError(f"config error: --set {text!r}: expected key.path=value (empty key part)")
    try:
        value = yaml_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        raise ConfigError(
            f"config error: --set {key}: got {raw!r}, expected a YAML value"
        ) from None
    return parts, value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> set[str]:
    """Write each override into the raw mapping; returns the dotted paths touched."""
    touched = set()
    for text in overrides:
        parts, value = parse_override(text)
        node = data
        for i, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(
                    f"config error: --set {'.'.join(parts[: i + 1])}: got {_format_value(child)}, "
                    "expected a section to set a key inside"
                )
            node = child
        node[parts[-1]] = value
        touched.add(".".join(parts))
    return touched


def load_config(path: str | os.PathLike[str], overrides: list[str] | None = None) -> LoadedConfig:
    """Read, override and validate; raises :class:`ConfigError` with one line a problem."""
    p = Path(path)
    data = _read_yaml(p)
    touched = apply_overrides(data, overrides or [])
    try:
        cfg = Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_error_lines(exc, str(p), touched)) from None
    return LoadedConfig(cfg, p.resolve(), list(overrides or []))


class LoadedConfig:
    """A validated config with where it came from (for status and calibration paths)."""

    __slots__ = ("config", "overrides", "path")

    def __init__(self, config: Config, path: Path, overrides: list[str]):
        self.config = config
        self.path = path
        self.overrides = overrides

    def resolve(self, relative: str) -> Path:
        """Paths inside a config are relative to the config file's folder."""
        p = Path(relative).expanduser()
        return p if p.is_absolute() else self.path.parent / p
