"""The DAQ contract every backend satisfies (ros2_control's hardware interface, in small).

    open()   writes the valve null before anything else
    read()   -> volts for (slider, angle, pressure_a, pressure_b)
    write(v) valve volts
    safe()   writes the null
    close()  the null, then releases the device

Every wait is bounded; every failure is a typed :class:`DriverError` so the
safety layer can latch on it. Errors a user can cause (a missing device, a
refused permission) are also :class:`pendctl.errors.UserError`: one line,
exit status 2.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from pendctl.errors import UserError

Volts = tuple[float, float, float, float]  # slider, angle, pressure_a, pressure_b


class DriverError(Exception):
    """A backend failure the supervisor trips on; ``reason`` is a short stable key."""

    reason = "backend"


class DeviceMissing(DriverError, UserError):
    reason = "device_missing"


class PermissionRefused(DriverError, UserError):
    reason = "permission_refused"


class LinkTooSlow(DriverError, UserError):
    """The serial bridge's baud rate cannot carry a control cycle's frames in time."""

    reason = "link_too_slow"


class ConversionTimeout(DriverError):
    reason = "conversion_timeout"


class LinkLost(DriverError):
    """The link is gone (port closed, I/O error) or a reply never came."""

    reason = "link_lost"


class LinkTimeout(LinkLost):
    """One reply did not arrive within its deadline (counted, like a corrupt frame)."""

    reason = "link_timeout"


class FrameCorrupt(DriverError):
    """A reply failed its CRC, was short, or carried the wrong sequence number."""

    reason = "frame_corrupt"


@runtime_checkable
class Backend(Protocol):
    name: str
    simulated: bool

    def open(self) -> None: ...

    def read(self) -> Volts: ...

    def write(self, volts: float) -> None: ...

    def safe(self) -> None: ...

    def close(self) -> None: ...

    def stats(self) -> dict[str, Any]: ...
