"""sd_notify written against the notify socket directly (no dependency).

systemd passes ``$NOTIFY_SOCKET`` to a Type=notify service: a datagram socket path, or
an abstract one when it starts with ``@``. Outside systemd every call is a no-op.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends READY, WATCHDOG, STOPPING and STATUS to systemd when run under it."""

    def __init__(self, address: str | None = None) -> None:
        self.address = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        self.watchdog_s = _watchdog_interval()

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def send(self, message: str) -> None:
        if not self.address:
            return
        address = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(address)
            sock.sendall(message.encode())

    def ready(self, status: str = "") -> None:
        self.send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> None:
        self.send("WATCHDOG=1")

    def stopping(self) -> None:
        self.send("STOPPING=1")

    def status(self, text: str) -> None:
        self.send(f"STATUS={text}")


def _watchdog_interval() -> float | None:
    """The watchdog period systemd asks for, in seconds, if it is meant for this process."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid != str(os.getpid())):
        return None
    try:
        return int(usec) / 1e6
    except ValueError:
        return None
