"""The bus link: frames in and out on the asyncio loop, surviving bus errors.

States (``LinkState``, a str enum: ``link.state == "down"`` works):

- ``up``: frames flow.
- ``error``: frames still flow, but the bus is unwell: bus-off reported by an error frame
  (latched until the controller reports a restart / error-active again, or a reconnect), a
  burst of error frames (``error_burst`` within ``error_window`` s; clears after a quiet
  ``error_window``), or ``send_error_limit`` send failures in a row that do not mean the
  interface is down (ENOBUFS: the queue is full; clears on the next good send).
- ``down``: the interface is gone (send raised ENETDOWN/ENODEV/ENXIO/EBADF, or the reader's
  ``recv`` raised anything).  ``send()`` sends nothing and returns False; an asyncio task
  closes the bus and re-opens it with ``opener`` (no opener: the same bus is probed again)
  after 0.1, 0.2, 0.4, ... s, capped at 5 s, jitter-free.  The delay restarts from the
  first after the link has stayed up ``backoff_reset_after`` s.

Every transition is logged, counted, kept in ``events`` and passed to ``on_transition``.
The supervisor reads ``state`` / ``healthy`` at each tick (reading ``state`` also ends an
error burst whose quiet time has passed).

Reception does not use ``can.Notifier``: in python-can 4.6.1 an exception from ``recv`` on
its file-descriptor path (socketcan) goes to the loop's exception handler, skips the
listeners' ``on_error`` and leaves the reader registered (python-can #1865), and on its
thread path it calls ``on_error`` and then kills the thread with a traceback on stderr.
Here a bus with ``fileno()`` is read by ``loop.add_reader``, up to READ_BATCH frames a
wake-up (the Notifier reads one: a busy or slow loop then falls behind the bus, the
socket's queue overflows and the counters see the lost frames), any other (``virtual``) by a thread handing frames over with
``call_soon_threadsafe``; a failing ``recv`` takes the link down instead.

Error frames are counted and classified here (SocketCAN puts the class bits of
linux/can/error.h in ``arbitration_id`` and the details in ``data``) and, like every
frame, passed on to ``on_frame``: the codec counts them in its own statistics.
"""

from __future__ import annotations

import asyncio
import enum
import errno
import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Awaitable, Callable, NamedTuple

import can

log = logging.getLogger(__name__)
READ_BATCH = 32          # frames read per wake-up of the loop's reader, at most

# linux/can/error.h: error classes (in the error frame's can_id) ...
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100
# ... and the controller status in data[1] for CAN_ERR_CRTL.
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

DOWN_ERRNOS = frozenset({errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF})
"""Send errors that mean the interface is gone; others (ENOBUFS: queue full) are counted."""

_IFF_UP = 0x1


class LinkState(str, enum.Enum):
    UP = "up"
    ERROR = "error"
    DOWN = "down"

    def __str__(self) -> str:
        return self.value


UP, ERROR, DOWN = LinkState.UP, LinkState.ERROR, LinkState.DOWN   # plain globals: faster than LinkState.X


class ErrorFrame(NamedTuple):
    """What a SocketCAN error frame says (linux/can/error.h)."""

    classes: int        # the CAN_ERR_* class bits
    bus_off: bool       # CAN_ERR_BUSOFF
    passive: bool       # CAN_ERR_CRTL with RX or TX error-passive in data[1]
    recovered: bool     # CAN_ERR_RESTARTED, or CAN_ERR_CRTL with CAN_ERR_CRTL_ACTIVE


def classify_error_frame(msg: can.Message) -> ErrorFrame:
    """The classes of an error frame (``msg.is_error_frame``); missing data bytes count as 0."""
    classes = msg.arbitration_id & 0x1FFFFFFF
    crtl = msg.data[1] if (classes & CAN_ERR_CRTL) and len(msg.data) > 1 else 0
    return ErrorFrame(
        classes=classes,
        bus_off=bool(classes & CAN_ERR_BUSOFF),
        passive=bool(crtl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE)),
        recovered=bool(classes & CAN_ERR_RESTARTED or crtl & CAN_ERR_CRTL_ACTIVE),
    )


def error_code(exc: BaseException) -> int | None:
    """The errno of a python-can or OS error (python-can keeps it in ``error_code``)."""
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "errno", None)
    if code is None and exc.__cause__ is not None:
        code = getattr(exc.__cause__, "errno", None)
    return code


@dataclass(frozen=True)
class LinkParams:
    backoff_initial: float = 0.1       # s, first reconnect attempt after going down
    backoff_factor: float = 2.0        # each failed attempt multiplies the delay
    backoff_max: float = 5.0           # s, ceiling of the delay
    backoff_reset_after: float = 5.0   # s up before the delay restarts from backoff_initial
    error_burst: int = 10              # error frames ...
    error_window: float = 1.0          # ... within this many s -> "error"; as long quiet -> "up"
    send_error_limit: int = 10         # send failures in a row (not "down" ones) -> "error"
    reader_poll: float = 0.1           # s, recv timeout of the reader thread (buses without fileno)

    def __post_init__(self) -> None:
        for name in ("backoff_initial", "backoff_max", "error_window", "reader_poll"):
            if not getattr(self, name) > 0:
                raise ValueError(f"link.{name} must be > 0")
        if not self.backoff_factor >= 1:
            raise ValueError("link.backoff_factor must be >= 1")
        if not self.backoff_max >= self.backoff_initial:
            raise ValueError("link.backoff_max must be >= link.backoff_initial")
        if not self.backoff_reset_after >= 0:
            raise ValueError("link.backoff_reset_after must be >= 0")
        for name in ("error_burst", "send_error_limit"):
            if not getattr(self, name) >= 1:
                raise ValueError(f"link.{name} must be >= 1")

    def backoff(self, attempt: int) -> float:
        """Delay before reconnect attempt ``attempt`` (0-based) of a run of failures."""
        return min(self.backoff_initial * self.backoff_factor ** attempt, self.backoff_max)


@dataclass
class LinkCounters:
    sent: int = 0
    send_errors: int = 0          # bus.send raised (any reason)
    suppressed: int = 0           # send() while down: nothing attempted
    error_frames: int = 0
    bus_off: int = 0              # error frames reporting bus-off
    receive_errors: int = 0       # the reader's recv raised
    reconnect_attempts: int = 0
    reconnects: int = 0           # attempts that brought the link back up
    transitions: int = 0


class LinkEvent(NamedTuple):
    t: float                      # the link's clock
    old: LinkState
    new: LinkState
    reason: str


def _kernel_says_down(bus: can.BusABC) -> bool:
    """A SocketCAN bus whose interface lacks IFF_UP (or is gone); False for other buses.

    Needed when the same socket is probed again: its pending ENETDOWN was consumed by the
    first failing call, so a recv on it says nothing while the interface stays down."""
    if type(bus).__name__ != "SocketcanBus" or not os.path.isdir("/sys/class/net"):
        return False                  # not SocketCAN, or no sysfs to ask: the recv probe decides
    try:
        with open(f"/sys/class/net/{bus.channel}/flags") as f:
            return not int(f.read(), 16) & _IFF_UP
    except (OSError, ValueError):
        return True


class BusLink:
    """A bus on the loop: frames go to ``on_frame(msg)``; ``send`` never raises.

    ``bus`` may be None when ``opener`` is given: the link starts down and connects at
    ``start()``.  ``clock`` and ``sleep`` are injectable for tests."""

    def __init__(self, bus: can.BusABC | None, on_frame: Callable[[can.Message], None],
                 opener: Callable[[], can.BusABC] | None = None, params: LinkParams | None = None,
                 on_transition: Callable[[LinkEvent], None] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Awaitable[None]] = asyncio.sleep) -> None:
        if bus is None and opener is None:
            raise ValueError("BusLink needs a bus or an opener")
        self.bus = bus
        self.params = params if params is not None else LinkParams()
        self.counters = LinkCounters()
        self.events: deque[LinkEvent] = deque(maxlen=64)
        self._on_frame = on_frame
        self._opener = opener
        self._on_transition = on_transition
        self._clock = clock
        self._sleep = sleep
        self._state = UP if bus is not None else DOWN
        self._down = bus is None          # the hot path's test
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reading = False             # start() was called: keep a reader on the bus
        self._reader_fd = -1
        self._reader_thread: threading.Thread | None = None
        self._reader_stop = threading.Event()
        self._generation = 0              # frames from an older reader are dropped
        self._task: asyncio.Task | None = None
        self._attempt = 0                 # index into the backoff schedule
        self._up_since = clock()
        self._bus_off = False
        self._burst = False
        self._error_times: deque[float] = deque(maxlen=self.params.error_burst)
        self._last_error_t = -float("inf")
        self._send_fail_run = 0
        self._closed = False

    # --- what the service and its supervisor read -------------------------------------
    @property
    def state(self) -> LinkState:
        if self._burst and self._clock() - self._last_error_t >= self.params.error_window:
            self._burst = False
            self._reassess(f"no error frame for {self.params.error_window:g} s")
        return self._state

    @property
    def healthy(self) -> bool:
        return self.state is UP

    @property
    def sent(self) -> int:
        return self.counters.sent

    @property
    def send_errors(self) -> int:
        return self.counters.send_errors

    @property
    def receive_errors(self) -> int:
        return self.counters.receive_errors

    # --- life cycle -----------------------------------------------------------------------
    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Read the bus on ``loop`` (or, if it is down, start reconnecting)."""
        self._loop = loop
        self._reading = True
        if self._state is DOWN:
            self._spawn_reconnect()
        else:
            self._start_reader()

    def stop(self) -> None:
        """Stop reading and reconnecting, and shut the bus down."""
        self._closed = True
        if self._task is not None and not self._task.done():
            try:
                self._task.cancel()
            except RuntimeError:          # its loop is already closed
                pass
        self._stop_reader(join=True)
        if self.bus is not None:
            self._shutdown(self.bus)

    # --- sending --------------------------------------------------------------------------
    def send(self, msg: can.Message) -> bool:
        """Send without blocking the loop; False (never an exception) when it did not go out."""
        if self._down:
            self.counters.suppressed += 1
            return False
        try:
            self.bus.send(msg, timeout=0.0)
        except (can.CanError, OSError) as exc:
            self._send_failed(exc)
            return False
        self.counters.sent += 1
        if self._send_fail_run:
            self._send_fail_run = 0
            self._reassess("send ok")
        return True

    def _send_failed(self, exc: Exception) -> None:
        c = self.counters
        c.send_errors += 1
        if c.send_errors in (1, 10, 100) or c.send_errors % 1000 == 0:
            log.warning("send failed (%d so far): %s", c.send_errors, exc)
        if error_code(exc) in DOWN_ERRNOS:
            self._go_down(f"send: {exc}")
            return
        self._send_fail_run += 1
        if self._send_fail_run == self.params.send_error_limit:
            self._reassess(f"{self._send_fail_run} send failures in a row: {exc}")

    # --- receiving ------------------------------------------------------------------------
    def drain(self, on_frame: Callable[[can.Message], None] | None = None) -> int:
        """Read every frame already queued (step-locked runs that do not ``start()``).

        Frames go to ``on_frame`` (default: the constructor's); a failing recv takes the
        link down.  The number of frames read."""
        handler = on_frame if on_frame is not None else self._on_frame
        n = 0
        while self._state is not DOWN:
            try:
                msg = self.bus.recv(timeout=0.0)
            except (can.CanError, OSError) as exc:
                self._receive_failed(exc)
                break
            if msg is None:
                break
            if msg.is_error_frame:
                self._error_frame(msg)
            handler(msg)
            n += 1
        return n

    def _deliver(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._error_frame(msg)
        self._on_frame(msg)

    def _error_frame(self, msg: can.Message) -> None:
        c = self.counters
        c.error_frames += 1
        err = classify_error_frame(msg)
        t = self._clock()
        if err.bus_off:
            c.bus_off += 1
            self._bus_off = True
            self._reassess(f"bus-off (error frame class 0x{err.classes:03X})")
            return
        if err.recovered:
            if self._bus_off:
                self._bus_off = False
                self._reassess(f"controller restarted (error frame class 0x{err.classes:03X})")
            return
        self._error_times.append(t)
        self._last_error_t = t
        times = self._error_times
        if (not self._burst and len(times) == times.maxlen
                and t - times[0] <= self.params.error_window):
            self._burst = True
            self._reassess(f"{len(times)} error frames within {t - times[0]:.3f} s "
                           f"(last class 0x{err.classes:03X})")

    def _receive_failed(self, exc: Exception) -> None:
        self.counters.receive_errors += 1
        log.error("receive error: %s", exc)
        self._go_down(f"recv: {exc}")

    def _start_reader(self) -> None:
        bus, loop = self.bus, self._loop
        self._generation += 1
        try:
            fd = bus.fileno()
        except NotImplementedError:
            fd = -1
        if fd >= 0:
            loop.add_reader(fd, self._readable, bus)
            self._reader_fd = fd
            return
        self._reader_stop = stop = threading.Event()
        self._reader_thread = threading.Thread(
            target=self._read_thread, args=(bus, loop, stop, self._generation),
            name=f"BusLink reader {bus.channel_info}", daemon=True)
        self._reader_thread.start()

    def _stop_reader(self, join: bool = False) -> None:
        self._generation += 1
        if self._reader_fd >= 0:
            if not self._loop.is_closed():
                self._loop.remove_reader(self._reader_fd)
            self._reader_fd = -1
        self._reader_stop.set()
        if join and self._reader_thread is not None:
            self._reader_thread.join(self.params.reader_poll * 10)
            self._reader_thread = None

    def _readable(self, bus: can.BusABC) -> None:
        for _ in range(READ_BATCH):
            try:
                msg = bus.recv(timeout=0.0)
            except (can.CanError, OSError) as exc:
                self._receive_failed(exc)
                return
            if msg is None:
                return
            self._deliver(msg)

    def _read_thread(self, bus: can.BusABC, loop: asyncio.AbstractEventLoop, stop: threading.Event,
                     generation: int) -> None:
        poll = self.params.reader_poll
        try:
            while not stop.is_set():
                try:
                    msg = bus.recv(timeout=poll)
                except Exception as exc:  # noqa: BLE001 - any recv failure takes the link down
                    if not stop.is_set():
                        loop.call_soon_threadsafe(self._from_thread, generation, None, exc)
                    return
                if msg is not None and not stop.is_set():
                    loop.call_soon_threadsafe(self._from_thread, generation, msg, None)
        except RuntimeError:              # the loop closed under us: nobody is listening
            return

    def _from_thread(self, generation: int, msg: can.Message | None, exc: Exception | None) -> None:
        if generation != self._generation:
            return
        if exc is not None:
            self._receive_failed(exc)
        else:
            self._deliver(msg)

    # --- states ---------------------------------------------------------------------------
    def _set_state(self, new: LinkState, reason: str) -> None:
        old = self._state
        if new is old:
            return
        self._state = new
        self._down = new is DOWN
        self.counters.transitions += 1
        event = LinkEvent(self._clock(), old, new, reason)
        self.events.append(event)
        (log.info if new is UP else log.warning)("bus link %s -> %s: %s", old, new, reason)
        if self._on_transition is not None:
            try:
                self._on_transition(event)
            except Exception:  # noqa: BLE001 - send() must not raise because a callback did
                log.exception("on_transition callback failed")

    def _reassess(self, reason: str) -> None:
        """Up or error from the error conditions (down is left only by a reconnect)."""
        if self._state is DOWN:
            return
        unwell = self._bus_off or self._burst or self._send_fail_run >= self.params.send_error_limit
        self._set_state(ERROR if unwell else UP, reason)

    def _go_down(self, reason: str) -> None:
        if self._state is DOWN:
            return
        if self._clock() - self._up_since >= self.params.backoff_reset_after:
            self._attempt = 0
        self._stop_reader()
        self._set_state(DOWN, reason)
        self._spawn_reconnect()

    def _spawn_reconnect(self) -> None:
        if self._closed or (self._task is not None and not self._task.done()):
            return
        loop = self._loop
        if loop is None:
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:
                log.warning("bus link down and no event loop: reconnecting at start()")
                return
        self._task = loop.create_task(self._reconnect(), name="BusLink reconnect")

    async def _reconnect(self) -> None:
        p, c = self.params, self.counters
        while not self._closed and self._state is DOWN:
            delay = p.backoff(self._attempt)
            self._attempt += 1
            await self._sleep(delay)
            if self._closed:
                return
            thread = self._reader_thread
            while thread is not None and thread.is_alive():   # let the old reader leave its recv
                await asyncio.sleep(p.reader_poll / 4)
            self._reader_thread = None
            c.reconnect_attempts += 1
            try:
                bus, first = self._reopen()
            except Exception as exc:  # noqa: BLE001 - whatever the opener raises, retry later
                if c.reconnect_attempts <= 3 or c.reconnect_attempts % 12 == 0:
                    log.warning("reconnect attempt %d failed (next in %g s): %s",
                                c.reconnect_attempts, p.backoff(self._attempt), exc)
                continue
            self.bus = bus
            c.reconnects += 1
            self._up_since = self._clock()
            self._bus_off = self._burst = False
            self._send_fail_run = 0
            self._error_times.clear()
            self._set_state(UP, f"reconnected (attempt {c.reconnect_attempts}, "
                                          f"after {delay:g} s)")
            if self._reading:
                self._start_reader()
            if first is not None:
                self._deliver(first)

    def _reopen(self) -> tuple[can.BusABC, can.Message | None]:
        """A bus that answers: the opener's new one (the old one shut down) or the old one.

        The probe is one ``recv(0)``: SocketCAN reports ENETDOWN on it when the socket was
        bound to an interface that is down.  A frame it reads is delivered afterwards."""
        if self._opener is not None:
            if self.bus is not None:
                self._shutdown(self.bus)
            self.bus = None
            bus = self._opener()
        else:
            bus = self.bus
        try:
            if _kernel_says_down(bus):
                raise OSError(errno.ENETDOWN, f"{bus.channel} is down")
            first = bus.recv(timeout=0.0)
        except Exception:
            if self._opener is not None:
                self._shutdown(bus)
            raise
        return bus, first

    @staticmethod
    def _shutdown(bus: can.BusABC) -> None:
        try:
            bus.shutdown()
        except Exception as exc:  # noqa: BLE001 - a bus that fails to close is closed enough
            log.debug("bus shutdown: %s", exc)
