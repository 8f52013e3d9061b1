"""Build the backend a config names. The only place backends are chosen."""

from __future__ import annotations

from drivers.base import Backend
from pendctl.config import Config


def make_backend(cfg: Config) -> Backend:
    """An unopened backend for ``cfg.backend.kind``; call ``open()`` before use."""
    kind = cfg.backend.kind
    if kind == "sim":
        from drivers.sim.backend import SimBackend

        return SimBackend(cfg)
    raise NotImplementedError(f"backend kind {kind!r} is not built yet")
