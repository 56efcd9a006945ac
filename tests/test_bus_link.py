"""BusLink against bus errors: error frames, bus-off, full queues, the interface going down
(ENETDOWN on send and on recv) and coming back; the backoff schedule; python-can's virtual bus.

``FakeNet`` plays a SocketCAN interface the way the kernel does (checked on vcan in
tests/socketcan/test_bus_faults_vcan.py): while it is down every send raises ENETDOWN, a
socket that is open when it goes down gets one pending ENETDOWN on its next recv (its fd
turns readable), a socket opened while it is down gets one too, and an old socket works
again once it is back up.  Time is a fake clock where the test drives it.
"""

import asyncio
import errno
import select
import socket
import threading

import can
import pytest

from lateral_can.can.bus import BusLink, BusParams, LinkParams, LinkState, bus_opener
from lateral_can.can.link import DOWN_ERRNOS, classify_error_frame, error_code


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class FakeNet:
    """One interface: its up/down state, the frames sent on it, the buses open on it."""

    def __init__(self, clock: Clock | None = None, fd: bool = True) -> None:
        self.clock = clock
        self.fd = fd
        self.down = False
        self.down_until: float | None = None   # with a clock: down while clock() < this
        self.gone = False                        # open raises ENODEV (interface deleted)
        self.full = False                        # send raises ENOBUFS
        self.sent: list[can.Message] = []
        self.buses: list["FakeBus"] = []
        self.opened = 0

    def is_down(self) -> bool:
        if self.down_until is not None and self.clock is not None:
            return self.clock() < self.down_until
        return self.down

    def set_down(self, down: bool = True, until: float | None = None) -> None:
        self.down, self.down_until = down, until
        if down:
            for bus in self.buses:
                bus.fail(errno.ENETDOWN)

    def open(self) -> "FakeBus":
        self.opened += 1
        if self.gone:
            raise OSError(errno.ENODEV, "No such device")
        bus = FakeBus(self)
        if self.is_down():
            bus.fail(errno.ENETDOWN)
        self.buses.append(bus)
        return bus

    def inject(self, msg: can.Message) -> None:
        for bus in self.buses:
            bus.put(msg)


class FakeBus(can.BusABC):
    """A bus on a FakeNet; readable through a socketpair when ``net.fd`` (like socketcan)."""

    def __init__(self, net: FakeNet) -> None:
        self.net = net
        self._r, self._w = socket.socketpair()
        self._r.setblocking(False)
        self._lock = threading.Lock()
        self._queue: list[can.Message] = []
        self._error: int | None = None
        self.closed = False
        super().__init__(channel="fake")
        self.channel_info = "fake"

    def put(self, msg: can.Message) -> None:
        with self._lock:
            self._queue.append(msg)
        self._w.send(b"m")

    def fail(self, code: int) -> None:
        with self._lock:
            self._error = code
        self._w.send(b"e")

    def fileno(self) -> int:
        if not self.net.fd:
            raise NotImplementedError
        return self._r.fileno()

    def _recv_internal(self, timeout):
        if not select.select([self._r], [], [], timeout)[0]:
            return None, True
        self._r.recv(1)
        with self._lock:
            if self._error is not None:
                code, self._error = self._error, None
                raise can.CanOperationError(f"Error receiving: {errno.errorcode[code]}", code)
            return (self._queue.pop(0) if self._queue else None), True

    def send(self, msg: can.Message, timeout=None) -> None:
        if self.closed:
            raise can.CanOperationError("Failed to transmit: Bad file descriptor", errno.EBADF)
        if self.net.is_down():
            raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
        if self.net.full:
            raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
        self.net.sent.append(msg)

    def shutdown(self) -> None:
        if not self.closed:
            self.closed = True
            self._r.close()
            self._w.close()
            if self in self.net.buses:
                self.net.buses.remove(self)
        super().shutdown()


def frame(i: int, arbitration_id: int = 0x2E0) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=bytes([i & 0xFF]), is_extended_id=False)


def candump_error(line: str) -> can.Message:
    """A ``candump -L`` error frame (``20000040#...``) as python-can's socketcan bus reports
    it: is_error_frame, the class bits in arbitration_id (can_id & 0x7FF, no EFF flag)."""
    ident, data = line.split("#")
    can_id = int(ident, 16)
    assert can_id & 0x20000000
    return can.Message(arbitration_id=can_id & 0x7FF, is_extended_id=False, is_error_frame=True,
                       data=bytes.fromhex(data))


BUS_OFF = "20000040#0000000000000000"          # can_bus_off(): CAN_ERR_BUSOFF
RESTARTED = "20000100#0000000000000000"        # can_restart(): CAN_ERR_RESTARTED
PASSIVE = "20000004#0030000000000000"          # can_change_state(): CRTL, RX+TX passive
ACTIVE = "20000004#0040000000000000"           # can_change_state(): CRTL, back to error active
WARNING_CNT = "20000204#0008000000007800"      # CRTL TX warning + CNT (tx 120, rx 0)
STUFF = "20000088#0000040000000000"            # PROT + BUSERROR, stuff error
NO_ACK = "200000A8#0000000019000000"           # ACK + PROT + BUSERROR, location ACK slot


def collect():
    got: list[can.Message] = []
    return got, got.append


async def until(predicate, timeout: float = 5.0) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not predicate():
        assert loop.time() < deadline, "condition not met in time"
        await asyncio.sleep(0.001)


def test_params_validate_and_give_the_backoff_schedule():
    p = LinkParams()
    assert [p.backoff(k) for k in range(9)] == pytest.approx([0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 5.0, 5.0, 5.0])
    assert LinkParams(backoff_initial=0.5, backoff_factor=1.0).backoff(20) == 0.5
    for kwargs, text in [({"backoff_initial": 0}, "link.backoff_initial must be > 0"),
                         ({"backoff_max": 0.05}, "link.backoff_max must be >= link.backoff_initial"),
                         ({"backoff_factor": 0.5}, "link.backoff_factor must be >= 1"),
                         ({"error_burst": 0}, "link.error_burst must be >= 1"),
                         ({"error_window": float("nan")}, "link.error_window must be > 0"),
                         ({"send_error_limit": 0}, "link.send_error_limit must be >= 1"),
                         ({"backoff_reset_after": -1}, "link.backoff_reset_after must be >= 0"),
                         ({"reader_poll": 0}, "link.reader_poll must be > 0")]:
        with pytest.raises(ValueError, match=text):
            LinkParams(**kwargs)


def test_error_frames_are_classified_from_kernel_payloads():
    table = {BUS_OFF: (0x040, True, False, False), RESTARTED: (0x100, False, False, True),
             PASSIVE: (0x004, False, True, False), ACTIVE: (0x004, False, False, True),
             WARNING_CNT: (0x204, False, False, False), STUFF: (0x088, False, False, False),
             NO_ACK: (0x0A8, False, False, False)}
    for line, want in table.items():
        assert tuple(classify_error_frame(candump_error(line))) == want, line
    short = can.Message(arbitration_id=0x004, is_error_frame=True, is_extended_id=False, data=b"")
    assert tuple(classify_error_frame(short)) == (0x004, False, False, False)


def test_error_codes_that_mean_down():
    assert error_code(can.CanOperationError("x", errno.ENETDOWN)) == errno.ENETDOWN
    assert error_code(OSError(errno.ENODEV, "x")) == errno.ENODEV
    wrapped = can.CanOperationError("Transmit buffer full")
    assert error_code(wrapped) is None
    try:
        raise can.CanError("wrapped") from OSError(errno.ENXIO, "x")
    except can.CanError as exc:
        assert error_code(exc) == errno.ENXIO
    assert errno.ENOBUFS not in DOWN_ERRNOS and errno.ENETDOWN in DOWN_ERRNOS


def test_the_service_api_on_the_virtual_bus_frames_both_ways():
    async def run():
        channel = "link-virtual"
        ours = can.Bus(channel=channel, interface="virtual", ignore_config=True)
        car = can.Bus(channel=channel, interface="virtual", ignore_config=True)
        got, on_frame = collect()
        link = BusLink(ours, on_frame)              # the two-argument form the service uses
        before = threading.active_count()
        link.start(asyncio.get_running_loop())
        assert threading.active_count() == before + 1, "virtual has no fileno: a reader thread"
        for i in range(50):
            car.send(frame(i, 0x100))
        await until(lambda: len(got) == 50)
        assert [m.data[0] for m in got] == list(range(50))
        assert all(link.send(frame(i)) for i in range(20))
        assert [car.recv(1.0).data[0] for _ in range(20)] == list(range(20))
        assert (link.state, link.healthy, link.sent, link.send_errors, link.counters.transitions) == (
            "up", True, 20, 0, 0)
        link.stop()
        car.shutdown()
        assert threading.active_count() == before
    asyncio.run(run())


def test_error_frames_on_the_virtual_bus_burst_to_error_and_quiet_back_to_up():
    clock = Clock()
    ours = can.Bus(channel="link-errors", interface="virtual", ignore_config=True)
    peer = can.Bus(channel="link-errors", interface="virtual", ignore_config=True)
    got, on_frame = collect()
    events = []
    link = BusLink(ours, on_frame, clock=clock, on_transition=events.append)   # drained, no loop

    def push(line: str, t: float) -> None:
        clock.t = t
        peer.send(candump_error(line))
        assert link.drain() == 1

    for k in range(9):                         # 9 within 0.9 s: below the burst
        push(STUFF, 0.1 * k)
    assert link.state == "up"
    push(NO_ACK, 0.95)                         # 10th within 0.95 s
    assert link.state == "error" and not link.healthy
    assert events[-1].new == "error" and "10 error frames within 0.950 s" in events[-1].reason
    push(STUFF, 1.5)
    clock.t = 2.49
    assert link.state == "error"               # quiet for 0.99 s only
    clock.t = 2.5
    assert link.state == "up"
    assert link.counters.error_frames == 11 and len(got) == 11, "error frames still reach the codec"
    assert all(m.is_error_frame for m in got)
    for k in range(10):                        # 10 spread over 1.8 s: no burst
        push(STUFF, 3.0 + 0.2 * k)
    assert link.state == "up"
    assert [(e.old, e.new) for e in events] == [("up", "error"), ("error", "up")]
    assert link.counters.transitions == 2
    link.stop()
    peer.shutdown()


def test_bus_off_latches_error_until_the_controller_restarts():
    clock = Clock()
    net = FakeNet(clock)
    link = BusLink(net.open(), lambda m: None, clock=clock)
    net.inject(candump_error(PASSIVE))
    link.drain()
    assert link.state == "up"                  # error passive alone: counted, not a fault
    net.inject(candump_error(BUS_OFF))
    link.drain()
    assert link.state == "error" and link.counters.bus_off == 1
    clock.t = 100.0
    assert link.state == "error"               # no timeout clears bus-off
    assert link.send(frame(1)), "error still sends (the inactive request must go out)"
    net.inject(candump_error(RESTARTED))
    link.drain()
    assert link.state == "up"
    net.inject(candump_error(BUS_OFF))
    net.inject(candump_error(ACTIVE))
    link.drain()
    assert link.state == "up" and link.counters.bus_off == 2 and link.counters.transitions == 4
    link.stop()


def test_full_queue_is_counted_and_a_run_of_them_is_error():
    net = FakeNet()
    link = BusLink(net.open(), lambda m: None)
    net.full = True
    results = [link.send(frame(i)) for i in range(9)]
    assert results == [False] * 9 and link.state == "up" and link.send_errors == 9
    assert not link.send(frame(9))
    assert link.state == "error" and link.send_errors == 10 and net.opened == 1
    net.full = False
    assert link.send(frame(10)) and link.state == "up"
    assert [m.data[0] for m in net.sent] == [10]
    link.stop()


def run_outage(fd: bool):
    """Net down at t=0 until t=3.0 (fake clock, fake sleep): the send that meets it takes the
    link down, nothing is sent or raised until the reconnect at attempt 5 (t = 3.1)."""
    clock = Clock()
    net = FakeNet(clock, fd=fd)
    delays = []

    async def sleep(d: float) -> None:
        delays.append(d)
        clock.t += d
        await asyncio.sleep(0)

    def opener() -> FakeBus:
        bus = net.open()
        bus.put(frame(12, 0x100))                # already queued: read by the reconnect's probe
        return bus

    async def run():
        got, on_frame = collect()
        events = []
        first = net.open()
        link = BusLink(first, on_frame, opener=opener, clock=clock, sleep=sleep,
                       on_transition=events.append)
        link.start(asyncio.get_running_loop())
        assert link.send(frame(0))
        net.set_down(until=3.0)
        assert link.send(frame(1)) is False                     # ENETDOWN: down at once
        assert link.state == "down" and not link.healthy
        for i in range(2, 10):
            assert link.send(frame(i)) is False
        assert link.counters.suppressed == 8 and link.send_errors == 1
        await until(lambda: link.state == "up")
        assert first.closed and link.bus is not first
        assert link.send(frame(10))
        net.inject(frame(11, 0x100))
        await until(lambda: len(got) == 2)
        link.stop()
        return link, events, got
    link, events, got = asyncio.run(run())
    assert delays == pytest.approx([0.1, 0.2, 0.4, 0.8, 1.6])
    assert clock.t == pytest.approx(3.1)
    assert [m.data[0] for m in net.sent] == [0, 10], "nothing sent while down"
    c = link.counters
    assert (c.reconnect_attempts, c.reconnects, c.transitions, net.opened) == (5, 1, 2, 6)
    assert [(e.t, e.old, e.new) for e in events] == [(0.0, "up", "down"), (pytest.approx(3.1), "down", "up")]
    assert "Network is down" in events[0].reason and "attempt 5" in events[1].reason
    assert [m.data[0] for m in got] == [12, 11], "the probe's frame is delivered, then the reader's"
    assert not net.buses, "every bus it opened was shut down"


def test_send_enetdown_goes_down_sends_nothing_and_reconnects_on_the_backoff_schedule():
    run_outage(fd=True)


def test_the_same_outage_with_a_reader_thread():
    run_outage(fd=False)


@pytest.mark.parametrize("fd", [True, False], ids=["fd-reader", "thread-reader"])
def test_a_failing_reader_takes_the_link_down_in_real_time(fd):
    """Nobody sending: the pending ENETDOWN on recv is what detects the outage."""
    net = FakeNet(fd=fd)
    params = LinkParams(backoff_initial=0.02, backoff_max=0.08, reader_poll=0.02)

    async def run():
        loop = asyncio.get_running_loop()
        leaked = []
        loop.set_exception_handler(lambda lp, ctx: leaked.append(ctx))
        got, on_frame = collect()
        link = BusLink(net.open(), on_frame, opener=net.open, params=params)
        link.start(loop)
        net.inject(frame(1, 0x100))
        await until(lambda: len(got) == 1)
        t0 = loop.time()
        net.set_down()
        await until(lambda: link.state == "down")
        t_detect = loop.time() - t0
        await asyncio.sleep(0.3)                                 # attempts at 0.02, 0.06, 0.14, 0.22, ...
        assert link.state == "down" and link.counters.reconnect_attempts >= 3
        t1 = loop.time()
        net.set_down(False)
        await until(lambda: link.state == "up")
        t_reconnect = loop.time() - t1
        net.inject(frame(2, 0x100))
        await until(lambda: len(got) == 2)
        assert link.send(frame(3)) and net.sent[-1].data[0] == 3
        link.stop()
        return link, leaked, t_detect, t_reconnect
    link, leaked, t_detect, t_reconnect = asyncio.run(run())
    assert leaked == [], "no exception reached the event loop"
    assert link.counters.receive_errors == 1 and link.counters.reconnects == 1
    assert t_detect < 0.25
    assert t_reconnect < 0.08 + 0.25                              # the capped delay plus slack


def test_backoff_restarts_after_a_stable_up_and_continues_after_a_short_one():
    clock = Clock()
    net = FakeNet(clock)
    delays = []

    async def sleep(d: float) -> None:
        delays.append(d)
        clock.t += d
        await asyncio.sleep(0)

    async def outage(link, until_t: float) -> None:
        net.set_down(until=until_t)
        link.send(frame(0))
        await until(lambda: link.state == "up")

    async def run():
        link = BusLink(net.open(), lambda m: None, opener=net.open, clock=clock, sleep=sleep)
        link.start(asyncio.get_running_loop())
        await outage(link, 0.5)                   # 0.1, 0.2, 0.4: up at 0.7
        clock.t += 1.0                            # up 1 s < 5 s: the next outage goes on at 0.8
        await outage(link, clock.t + 0.5)
        clock.t += 5.0                            # up 5 s: back to 0.1
        await outage(link, clock.t + 0.05)
        link.stop()
    asyncio.run(run())
    assert delays == pytest.approx([0.1, 0.2, 0.4, 0.8, 0.1])


def test_interface_gone_then_back_and_no_opener_probes_the_same_bus():
    clock = Clock()
    net = FakeNet(clock)
    delays = []

    async def sleep(d: float) -> None:
        delays.append(d)
        clock.t += d
        net.gone = clock.t < 1.0
        await asyncio.sleep(0)

    async def run():
        link = BusLink(net.open(), lambda m: None, opener=net.open, clock=clock, sleep=sleep)
        link.start(asyncio.get_running_loop())
        net.gone = True
        net.set_down(until=1.0)
        assert not link.send(frame(0))
        await until(lambda: link.state == "up")
        n_opened = net.opened
        link.stop()

        same = net.open()                        # no opener: the same bus comes back
        link2 = BusLink(same, lambda m: None, clock=clock, sleep=sleep)
        link2.start(asyncio.get_running_loop())
        net.set_down(until=clock.t + 0.25)
        assert not link2.send(frame(1))
        await until(lambda: link2.state == "up")
        assert link2.bus is same and not same.closed and link2.send(frame(2))
        link2.stop()
        return link, n_opened, link2
    link, n_opened, link2 = asyncio.run(run())
    assert (link.counters.reconnect_attempts, n_opened) == (4, 1 + 4)   # 3 ENODEV, then up at 1.5
    assert link2.counters.reconnect_attempts == 2 and link2.counters.reconnects == 1


def test_a_link_without_a_bus_connects_at_start_and_poll_mode_reconnects_too():
    clock = Clock()
    net = FakeNet(clock)

    async def sleep(d: float) -> None:
        clock.t += d
        await asyncio.sleep(0)

    async def run():
        got, on_frame = collect()
        link = BusLink(None, on_frame, opener=net.open, clock=clock, sleep=sleep)
        assert link.state == "down" and not link.send(frame(0))
        link.start(asyncio.get_running_loop())
        await until(lambda: link.state == "up")
        link.stop()

        polled = BusLink(net.open(), on_frame, opener=net.open, clock=clock, sleep=sleep)
        net.inject(frame(5, 0x100))
        seen = []
        assert polled.drain(seen.append) == 1 and seen[0].data[0] == 5 and not got
        net.set_down(until=clock.t + 0.15)
        assert polled.drain() == 0 and polled.state == "down" and polled.receive_errors == 1
        await until(lambda: polled.state == "up")               # the running loop's task
        net.inject(frame(6, 0x100))
        assert polled.drain() == 1 and got[-1].data[0] == 6
        polled.stop()
        return link
    link = asyncio.run(run())
    assert link.counters.reconnects == 1 and link.counters.reconnect_attempts == 1


def test_stop_cancels_a_pending_reconnect_and_a_bad_callback_does_not_raise():
    net = FakeNet()

    def bad(event):
        raise RuntimeError("supervisor bug")

    async def run():
        link = BusLink(net.open(), lambda m: None, opener=net.open, on_transition=bad,
                       params=LinkParams(backoff_initial=0.05))
        link.start(asyncio.get_running_loop())
        net.set_down()
        assert link.send(frame(0)) is False                     # the callback raised inside
        assert link.state == "down"
        link.stop()
        await asyncio.sleep(0.15)
        return link
    link = asyncio.run(run())
    assert net.opened == 1 and link.counters.reconnect_attempts == 0
    assert not net.buses, "stop() shut the bus down"


def test_stop_after_the_loop_closed_does_not_raise():
    net = FakeNet()

    async def run():
        link = BusLink(net.open(), lambda m: None, opener=net.open)
        link.start(asyncio.get_running_loop())
        net.set_down()
        link.send(frame(0))
        return link
    link = asyncio.run(run())                   # asyncio.run cancels the reconnect task
    link.stop()
    assert link.state == "down" and not net.buses


def test_bus_opener_opens_with_the_same_params():
    opener = bus_opener(BusParams(interface="virtual", channel="link-opener", ignore_config=True))
    a, b = opener(), opener()
    a.send(frame(7))
    assert b.recv(1.0).data[0] == 7
    a.shutdown()
    b.shutdown()


def test_link_state_is_a_string():
    assert LinkState.DOWN == "down" and str(LinkState.ERROR) == "error" and f"{LinkState.UP}" == "up"
    with pytest.raises(ValueError, match="BusLink needs a bus or an opener"):
        BusLink(None, lambda m: None)
