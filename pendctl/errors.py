"""Errors a user can cause, kept apart from programming errors.

The CLI turns every :class:`UserError` into one line on stderr and exit
status 2; anything else is a bug and may raise with a traceback.
"""

from __future__ import annotations


class UserError(Exception):
    """A mistake in a file, flag or device the user named; exit status 2."""

    exit_status = 2

    def __init__(self, lines: str | list[str]):
        self.lines = [lines] if isinstance(lines, str) else list(lines)
        super().__init__("\n".join(self.lines))


class ConfigError(UserError):
    """A config file, or a ``--set`` override, that does not validate."""
