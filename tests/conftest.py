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


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A failed HIL test's report carries its processes' logs (tests/hil.py sets ``hil_logs``)."""
    outcome = yield
    rep = outcome.get_result()
    dump = getattr(item, "hil_logs", None)
    if dump is not None and rep.failed:
        rep.sections.append((f"HIL process logs ({rep.when})", dump()))
