"""The YAML configuration: one module per section (Klipper's layout), a loader, one-line errors.

Every option is declared once with its unit, its default and its range, and is
read where it is used. Unknown keys, wrong types, NaN/inf and physically
meaningless values are rejected before anything runs, each as one line
``config error: FILE: key.path: got VALUE, expected ...``.
"""

from pendctl.config.backend import BackendConfig, Pcl812Config, SimConfig
from pendctl.config.base import (
    CHANNELS,
    GAIN_UNITS,
    STATE_NAMES,
    STATE_UNITS,
    NonNegFloat,
    PosFloat,
    Section,
)
from pendctl.config.controller import (
    FRICTION_KINDS,
    ControllerConfig,
    FrictionCompensationConfig,
    GovernorConfig,
    LqrConfig,
    PdConfig,
)
from pendctl.config.daemon import DaemonConfig, RealtimeConfig
from pendctl.config.estimator import EstimatorConfig, KalmanConfig
from pendctl.config.ident import EXPERIMENTS, IdentConfig
from pendctl.config.limits import LimitsConfig
from pendctl.config.loader import (
    LoadedConfig,
    apply_overrides,
    load_config,
    parse_override,
    yaml_load,
)
from pendctl.config.plant import FrictionConfig, PlantConfig
from pendctl.config.rig import RigChannelConfig, RigConfig, RigSensorsConfig
from pendctl.config.root import Config
from pendctl.config.sensors import ChannelConfig, SensorsConfig
from pendctl.config.valve import ValveConfig

__all__ = [
    "CHANNELS", "EXPERIMENTS", "FRICTION_KINDS", "GAIN_UNITS", "STATE_NAMES", "STATE_UNITS", "BackendConfig",
    "ChannelConfig", "Config", "ControllerConfig", "DaemonConfig", "EstimatorConfig",
    "FrictionCompensationConfig", "FrictionConfig", "GovernorConfig", "IdentConfig",
    "KalmanConfig", "LimitsConfig", "LoadedConfig", "LqrConfig", "NonNegFloat",
    "Pcl812Config", "PdConfig", "PlantConfig", "PosFloat", "RealtimeConfig", "RigChannelConfig",
    "RigConfig", "RigSensorsConfig", "Section", "SensorsConfig", "SimConfig", "ValveConfig",
    "apply_overrides", "load_config", "parse_override", "yaml_load",
]
