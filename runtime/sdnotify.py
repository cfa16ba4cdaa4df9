"""systemd notification protocol (sd_notify) without the systemd python package.

When the service runs under systemd with ``Type=notify``, ``NOTIFY_SOCKET`` names a unix datagram socket
(a path, or an abstract name starting with '@'). We send ``READY=1`` after start-up, ``WATCHDOG=1`` every
healthy period (``WatchdogSec`` arrives as ``WATCHDOG_USEC``), and ``STOPPING=1`` at shutdown. Without
``NOTIFY_SOCKET`` every call is a no-op that returns False.
"""

from __future__ import annotations

import os
import socket
from collections import deque
from collections.abc import Mapping


class SdNotifier:
    def __init__(self, env: Mapping[str, str] | None = None):
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        self.address: str | None = None
        if addr:
            self.address = "\0" + addr[1:] if addr.startswith("@") else addr
        self.watchdog_usec = _int(env.get("WATCHDOG_USEC"))
        pid = _int(env.get("WATCHDOG_PID"))
        if pid is not None and pid != os.getpid():
            self.watchdog_usec = None  # the watchdog is meant for another process
        #: the latest notifications sent (bounded: WATCHDOG=1 goes out every few seconds for weeks)
        self.sent: deque[str] = deque(maxlen=16)
        self.errors = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def watchdog_period_s(self) -> float | None:
        """How often to send WATCHDOG=1: half of WatchdogSec, as sd_watchdog_enabled(3) advises."""
        return None if not self.watchdog_usec else self.watchdog_usec / 2e6

    def notify(self, state: str) -> bool:
        if self.address is None:
            return False
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
                s.connect(self.address)
                s.sendall(state.encode())
        except OSError:
            self.errors += 1  # systemd gone or socket misconfigured: never fatal for the robot
            return False
        self.sent.append(state)
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")


def _int(v: str | None) -> int | None:
    try:
        return int(v) if v else None
    except ValueError:
        return None
