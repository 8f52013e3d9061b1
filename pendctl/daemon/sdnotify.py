"""systemd's notify protocol, written out: datagrams to $NOTIFY_SOCKET.

``NOTIFY_SOCKET`` is a filesystem path or, starting with ``@``, an abstract
socket name. Without it every call is a cheap no-op, so the daemon runs the
same under systemd and on a terminal. Sends never block (a full socket drops
the message and counts it) and never raise.

``WATCHDOG_USEC`` (and ``WATCHDOG_PID``, when set, must be our pid) gives the
watchdog period; the loop pings at half of it, and only while on time.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    __slots__ = ("address", "dropped", "sent", "sock", "watchdog_usec")

    def __init__(self, address: str | None, watchdog_usec: int = 0):
        self.address: str | bytes | None = None
        self.sock: socket.socket | None = None
        self.sent = 0
        self.dropped = 0
        self.watchdog_usec = watchdog_usec
        if address:
            self.address = "\0" + address[1:] if address.startswith("@") else address
            s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            s.setblocking(False)
            self.sock = s

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None) -> Notifier:
        env = os.environ if environ is None else environ
        usec = 0
        raw = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if raw.isdigit() and (not pid or pid == str(os.getpid())):
            usec = int(raw)
        return cls(env.get("NOTIFY_SOCKET") or None, usec)

    @property
    def enabled(self) -> bool:
        return self.sock is not None

    @property
    def watchdog_interval(self) -> float:
        """Seconds between pings (half the watchdog period), 0 when there is no watchdog."""
        return self.watchdog_usec / 2e6 if self.sock is not None else 0.0

    def send(self, message: str | bytes) -> bool:
        s = self.sock
        if s is None:
            return False
        try:
            s.sendto(message.encode() if isinstance(message, str) else message, self.address)
        except OSError:  # EAGAIN, ECONNREFUSED, ENOENT: systemd is gone or busy
            self.dropped += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        return self.send("READY=1" + (f"\nSTATUS={status}" if status else "") + f"\nMAINPID={os.getpid()}")

    def watchdog(self) -> bool:
        return self.send(b"WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.send("STATUS=" + text.replace("\n", " "))

    def stopping(self, status: str = "") -> bool:
        return self.send("STOPPING=1" + (f"\nSTATUS={status}" if status else ""))

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
