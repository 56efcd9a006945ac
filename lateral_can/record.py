"""Recording the bus as a candump -L log, so a session can be replayed (lateral_can.replay).

    (1436227502.207219) can0 0B4#0000000061016684      one line per frame, as can-utils' candump -L

``CandumpWriter`` writes frames (can.Message or logs.Frame) with a time of the caller's
choosing; ``BusRecorder`` feeds it from a bus of its own (no filters: the whole bus,
every node's frames, the service's own among them, because a second socket sees the
first one's frames as any other node's).  Two ways to drive it:

- live (``run``): a can.Notifier on the running loop; each frame at its receive
  timestamp (the kernel's for SocketCAN), microseconds as candump writes them;
- step-locked (``poll(t)``): drain the bus at virtual time t and write every frame at
  t, for runs on a ManualClock, where the service decodes what it drained at t; with
  ``exact=True`` the time is written with all its digits (repr), so the replay sees the
  very floats the live service saw and reproduces its ticks bit for bit
  (tests/test_record.py).

python-can's CanutilsLogWriter is not used: it writes six decimals only and replaces an
error frame's class bits by CAN_ERR_BUSERROR; here error frames keep their class
(``20000040#...`` is a bus-off), as lateral_can.can.logs reads them.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import IO

import can

from .can.logs import CAN_EFF_MASK, CAN_ERR_FLAG

__all__ = ["BusRecorder", "CandumpWriter", "candump_line"]

FLUSH_EVERY = 1.0     # s: a live recording is flushed to disk at least this often


def candump_line(msg, t: float, channel: str, exact: bool = False) -> str:
    """One candump -L line for a frame at time t (s); ``exact``: every digit of t (repr)."""
    stamp = repr(float(t)) if exact else f"{t:.6f}"
    if msg.is_error_frame:
        ident = f"{CAN_ERR_FLAG | (msg.arbitration_id & CAN_EFF_MASK):08X}"
    elif msg.is_extended_id:
        ident = f"{msg.arbitration_id:08X}"
    else:
        ident = f"{msg.arbitration_id:03X}"
    data = bytes(msg.data).hex().upper()
    if msg.is_remote_frame:
        body = f"R{msg.dlc}" if msg.dlc else "R"
    elif msg.is_fd:
        body = f"#{(1 if msg.bitrate_switch else 0) | (2 if msg.error_state_indicator else 0):X}{data}"
    else:
        body = data
    return f"({stamp}) {channel} {ident}#{body}\n"


class CandumpWriter:
    """A candump -L file; ``channel``: the interface name written on every line (None: each
    frame's own channel, else "can0")."""

    def __init__(self, path: str | Path, channel: str | None = None, exact: bool = False) -> None:
        self.path = Path(path)
        self.channel = channel
        self.exact = exact
        self.frames = 0
        try:
            self._file: IO[str] | None = self.path.open("w", encoding="ascii")
        except OSError as exc:
            raise ValueError(f"{self.path}: cannot write the log: {exc.strerror}") from None

    def write(self, msg, t: float | None = None) -> None:
        """Write one frame at t (default: its own timestamp)."""
        if self._file is None:
            raise ValueError(f"{self.path}: the log is closed")
        channel = self.channel or (str(msg.channel) if msg.channel not in (None, "") else "can0")
        self._file.write(candump_line(msg, msg.timestamp if t is None else t, channel, self.exact))
        self.frames += 1

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> "CandumpWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class BusRecorder:
    """Every frame of ``bus`` into ``writer``; the recorder does not own either."""

    def __init__(self, bus: can.BusABC, writer: CandumpWriter) -> None:
        self.bus = bus
        self.writer = writer

    def poll(self, t: float | None = None) -> int:
        """Write every frame waiting on the bus, at t (None: their own timestamps); returns the count."""
        n = 0
        recv, write = self.bus.recv, self.writer.write
        while (msg := recv(timeout=0.0)) is not None:
            write(msg, t)
            n += 1
        return n

    async def run(self, duration: float | None = None, stop: asyncio.Event | None = None) -> None:
        """Record until ``duration`` seconds (loop time) have passed or ``stop`` is set."""
        loop = asyncio.get_running_loop()
        notifier = can.Notifier(self.bus, [self.writer.write], loop=loop)
        end = loop.time() + duration if duration is not None else math.inf
        stop = stop if stop is not None else asyncio.Event()
        try:
            while not stop.is_set() and (left := end - loop.time()) > 0.0:
                try:
                    await asyncio.wait_for(stop.wait(), min(left, FLUSH_EVERY))
                except asyncio.TimeoutError:
                    pass
                self.writer.flush()
        finally:
            notifier.stop()
            self.writer.flush()
