"""Shared fixtures: the repository's configs, loaded and validated."""

from __future__ import annotations

from pathlib import Path

import pytest

from pendctl.config import load_config

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "pendulum.yaml"
LONG_CONFIG = ROOT / "config" / "long-pendulum.yaml"


@pytest.fixture
def cfg():
    return load_config(CONFIG).config


def load(*overrides: str, path: Path = CONFIG):
    return load_config(path, list(overrides)).config
