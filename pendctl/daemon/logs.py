"""structlog events, rendered and written by a background thread.

A log call only builds the event dict (level, timestamp) and puts it on a
queue; a writer thread renders it (key=value on a terminal, JSON lines
otherwise, e.g. for journald) and writes it to stderr. The loop thread never
logs; the other threads never wait on the stream.
"""

from __future__ import annotations

import contextlib
import json
import math
import queue
import sys
import threading
from typing import Any, TextIO

import structlog

_STOP = object()


def _plain(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return value.tolist()
    return str(value)


def finite(value: Any) -> Any:
    """The same structure with NaN/inf as strings, so every line is valid JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value


def _dumps(obj: Any, **kw: Any) -> str:
    return json.dumps(finite(obj), allow_nan=False, **kw)


class _QueueLogger:
    """structlog's final logger: hands the event dict to the writer thread."""

    def __init__(self, q: queue.SimpleQueue):
        self._q = q

    def _put(self, **event: Any) -> None:
        self._q.put(event)

    msg = debug = info = warning = warn = error = critical = exception = fatal = _put


def _as_kwargs(_logger: Any, _name: str, event: dict[str, Any]) -> dict[str, Any]:
    return event


class LogWriter:
    """Owns the queue and the writer thread; :meth:`close` drains and joins."""

    def __init__(self, stream: TextIO | None = None, json_lines: bool | None = None):
        self.stream = stream if stream is not None else sys.stderr
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.json_lines = (not tty) if json_lines is None else json_lines
        if self.json_lines:
            self._render = structlog.processors.JSONRenderer(serializer=_dumps, default=_plain)
        else:
            self._render = structlog.dev.ConsoleRenderer(colors=tty, sort_keys=False)
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.thread = threading.Thread(target=self._run, name="pendctl-log", daemon=True)
        self.written = 0

    def start(self) -> LogWriter:
        structlog.configure(
            processors=[
                structlog.processors.add_log_level,
                structlog.processors.TimeStamper(fmt="iso", utc=True, key="ts"),
                _as_kwargs,
            ],
            wrapper_class=structlog.make_filtering_bound_logger(0),
            logger_factory=lambda *_: _QueueLogger(self.queue),
            cache_logger_on_first_use=False,
        )
        self.thread.start()
        return self

    def _run(self) -> None:
        while True:
            event = self.queue.get()
            if event is _STOP:
                return
            try:
                line = self._render(None, event.get("level", "info"), dict(event))
                self.stream.write(line + "\n")
                self.stream.flush()
                self.written += 1
            except Exception as exc:  # a log line must never take the daemon down
                with contextlib.suppress(Exception):
                    self.stream.write(f"pendctl: log writer: {exc!r}\n")

    def close(self, timeout: float = 2.0) -> None:
        if self.thread.is_alive():
            self.queue.put(_STOP)
            self.thread.join(timeout)


def get_logger(**bound: Any) -> Any:
    return structlog.get_logger("pendctl").bind(**bound) if bound else structlog.get_logger("pendctl")
