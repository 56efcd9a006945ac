"""The sd_notify protocol by hand (sd_notify(3)): one datagram to the unix socket in $NOTIFY_SOCKET.

A leading '@' names a socket in the abstract namespace (a NUL byte on the wire).  Without
NOTIFY_SOCKET (not started by systemd with Type=notify) every call is a no-op.  The
watchdog interval is WATCHDOG_USEC, meant for this process only when WATCHDOG_PID is unset
or is our pid.  Sending never raises: a lost notification must not stop the control loop
(systemd then restarts the service, which is the point of the watchdog).
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


def watchdog_interval(environ: Mapping[str, str], pid: int | None = None) -> float | None:
    """WatchdogSec= in seconds as systemd passes it, or None (unset, malformed, zero, or for another pid)."""
    usec, owner = environ.get("WATCHDOG_USEC", ""), environ.get("WATCHDOG_PID", "")
    if owner and owner != str(os.getpid() if pid is None else pid):
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 1e6 if value > 0 else None


class Notifier:
    """``Notifier.from_env()``; ``notify("READY=1", "STATUS=...")`` sends one datagram."""

    def __init__(self, address: str | None) -> None:
        self.address = address
        self.sent = 0           # datagrams delivered
        self.errors = 0         # datagrams lost (socket gone, buffer full)
        self._sock: socket.socket | None = None
        if address:
            self._target = "\0" + address[1:] if address.startswith("@") else address
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> Notifier:
        environ = os.environ if environ is None else environ
        address = environ.get("NOTIFY_SOCKET", "")
        return cls(address if address.startswith(("/", "@")) else None)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *fields: str) -> bool:
        """Send ``KEY=value`` fields as one message (newline separated); False if not delivered."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(fields).encode(), self._target)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
