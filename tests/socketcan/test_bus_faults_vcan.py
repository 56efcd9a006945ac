"""BusLink on a real SocketCAN vcan while the interface goes down and comes back, is deleted
and re-created, and carries error frames (issue #4, "Bus errors").  Run with .ci/run-socketcan.

Each test takes down its own vcan interface (the ``iface`` fixture of conftest.py) rather
than vcan0, which other tests and, natively, other programs share.  A second socket on the interface is
the outside observer of what went out.  Inside the guest system calls are 20-50x slower:
the checks are orderings and counts, the time bounds generous.
"""

import asyncio
import errno
import threading
import time

import can
import pytest

from lateral_can.can.bus import BusLink, BusParams, LinkParams, bus_opener, open_bus

pytestmark = pytest.mark.socketcan

TX_ID, RX_ID = 0x2E0, 0x100
PERIOD = 0.01                 # the service's tick
SLACK = 1.0                   # s, guest scheduling on top of the backoff bound


def only(*ids: int) -> list[dict]:
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


async def aip(*args: str) -> None:
    proc = await asyncio.create_subprocess_exec("ip", "link", *args)
    assert await proc.wait() == 0, f"ip link {' '.join(args)} failed"


class Observer:
    """A second socket on the interface, read by a thread: (time, frame) of every TX_ID frame."""

    def __init__(self, name: str) -> None:
        self.bus = can.Bus(channel=name, interface="socketcan", ignore_config=True, can_filters=only(TX_ID))
        self.frames: list[tuple[float, can.Message]] = []
        self.errors: list[int | None] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except can.CanOperationError as exc:      # its own ENETDOWN when the link goes down
                self.errors.append(exc.error_code)
                continue
            if msg is not None:
                self.frames.append((time.time(), msg))

    def seqs(self) -> list[int]:
        return [int.from_bytes(m.data[:2], "little") for _, m in self.frames]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()


def run_with_exception_log(coro_fn):
    """asyncio.run with an exception handler that records what would reach the loop."""
    leaked = []

    async def main():
        asyncio.get_running_loop().set_exception_handler(lambda loop, ctx: leaked.append(ctx))
        return await coro_fn()
    result = asyncio.run(main())
    assert leaked == [], f"exceptions reached the event loop: {leaked}"
    return result


def test_interface_down_then_up_while_sending(iface):
    params = BusParams(interface="socketcan", channel=iface, ignore_config=True)
    lp = LinkParams()
    observer = Observer(iface)
    got: list[can.Message] = []
    events = []
    sent: list[tuple[int, bool, float]] = []          # (seq, send() said sent, time)

    async def scenario():
        loop = asyncio.get_running_loop()
        link = BusLink(open_bus(params, only(RX_ID)), got.append, opener=bus_opener(params, only(RX_ID)),
                       params=lp, on_transition=events.append)
        link.start(loop)
        stop = asyncio.Event()

        async def sender():
            seq = 0
            while not stop.is_set():
                ok = link.send(can.Message(arbitration_id=TX_ID, is_extended_id=False,
                                           data=seq.to_bytes(2, "little")))
                sent.append((seq, ok, time.time()))
                seq += 1
                await asyncio.sleep(PERIOD)
        task = loop.create_task(sender())
        await asyncio.sleep(0.3)
        t_down, m_down = time.time(), time.monotonic()
        await aip("set", "down", iface)
        m_down_done = time.monotonic()
        await asyncio.sleep(1.0)
        state_while_down = link.state
        attempts_while_down = link.counters.reconnect_attempts
        await aip("set", "up", iface)
        t_up, m_up = time.time(), time.monotonic()
        deadline = loop.time() + lp.backoff_max + SLACK + 5.0
        while link.state != "up":
            assert loop.time() < deadline, f"not reconnected: {list(link.events)}"
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.3)
        peer = can.Bus(channel=iface, interface="socketcan", ignore_config=True)
        peer.send(can.Message(arbitration_id=RX_ID, is_extended_id=False, data=b"\x42"))
        peer.shutdown()
        await asyncio.sleep(0.3)
        stop.set()
        await task
        link.stop()
        return link, t_down, m_down, m_down_done, state_while_down, attempts_while_down, t_up, m_up

    try:
        link, t_down, m_down, m_down_done, state_while_down, attempts_while_down, t_up, m_up = \
            run_with_exception_log(scenario)
    finally:
        observer.close()

    c = link.counters
    down_ev, up_ev = [e for e in events if e.new == "down"], [e for e in events if e.new == "up"]
    assert [(e.old, e.new) for e in events] == [("up", "down"), ("down", "up")], events
    assert state_while_down == "down" and attempts_while_down >= 2
    # Detection: the reader's pending ENETDOWN or the next send, within a few ticks of `ip`.
    assert "Network is down" in down_ev[0].reason
    detect = down_ev[0].t - m_down_done
    assert m_down < down_ev[0].t < m_down_done + 0.5
    t_detected = next(t for _, ok, t in sent if t > t_down and not ok)
    # Down: every send refused, none raised, nothing on the wire.
    during = [(s, ok) for s, ok, t in sent if t_detected <= t < t_up]
    assert len(during) > 20 and not any(ok for _, ok in during)
    assert c.suppressed >= len(during) - 1 and c.send_errors <= 2
    # Back up within the delay the pending attempt waited (<= 1.6 s after 1 s down), plus slack.
    k = c.reconnect_attempts
    assert c.reconnects == 1 and k > attempts_while_down
    back = up_ev[0].t - m_up
    assert 0 < back <= lp.backoff(k - 1) + SLACK, (back, k)
    # What the observer saw is exactly what send() said it sent, in order, before and after.
    said_sent = [s for s, ok, _ in sent if ok]
    assert observer.seqs() == said_sent
    before = [s for s, ok, t in sent if ok and t < t_down]
    after = [s for s, ok, t in sent if ok and t > t_up]
    assert len(before) >= 10 and len(after) >= 10
    assert [m.data for m in got if m.arbitration_id == RX_ID] == [b"\x42"], "reception works again"
    print(f"\ndown {1e3 * detect:+.0f} ms from `ip link set down` returning ({down_ev[0].reason}); "
          f"up {1e3 * back:.0f} ms after `ip link set up` (attempt {k}, bound {lp.backoff(k - 1):g} s); "
          f"{len(during)} sends refused")


def test_interface_deleted_and_recreated_needs_a_new_socket(iface):
    """After unregister the old socket is unbound for good (ENODEV): only re-opening helps."""
    params = BusParams(interface="socketcan", channel=iface, ignore_config=True)
    lp = LinkParams(backoff_initial=0.05, backoff_max=0.4)
    events = []

    async def scenario():
        loop = asyncio.get_running_loop()
        link = BusLink(open_bus(params), lambda m: None, opener=bus_opener(params), params=lp,
                       on_transition=events.append)
        link.start(loop)
        assert link.send(can.Message(arbitration_id=TX_ID, is_extended_id=False, data=b"\x00\x00"))
        await aip("del", iface)
        refused = 0
        for _ in range(50):
            refused += not link.send(can.Message(arbitration_id=TX_ID, is_extended_id=False, data=b"\x01\x00"))
            await asyncio.sleep(PERIOD)
        failed_attempts = link.counters.reconnect_attempts
        await aip("add", "dev", iface, "type", "vcan")
        await aip("set", "up", iface)
        deadline = loop.time() + lp.backoff_max + SLACK + 5.0
        while link.state != "up":
            assert loop.time() < deadline, f"not reconnected: {list(link.events)}"
            await asyncio.sleep(0.01)
        observer = Observer(iface)
        await asyncio.sleep(0.2)
        ok = [link.send(can.Message(arbitration_id=TX_ID, is_extended_id=False, data=bytes([i, 2])))
              for i in range(5)]
        await asyncio.sleep(0.3)
        observer.close()
        link.stop()
        return link, refused, failed_attempts, ok, observer

    link, refused, failed_attempts, ok, observer = run_with_exception_log(scenario)
    assert refused == 50 and failed_attempts >= 2
    assert [(e.old, e.new) for e in events] == [("up", "down"), ("down", "up")]
    assert any(s in events[0].reason for s in ("No such device", "Network is down")), events[0].reason
    assert ok == [True] * 5 and [m.data[0] for _, m in observer.frames] == [0, 1, 2, 3, 4]


def test_without_an_opener_the_same_socket_comes_back(iface):
    """No opener: the link probes its own socket, which survives down/up; while the interface
    is down the kernel's IFF_UP (sysfs) says so, since the socket's one ENETDOWN is spent."""
    lp = LinkParams(backoff_initial=0.05, backoff_max=0.2)
    events = []

    async def scenario():
        loop = asyncio.get_running_loop()
        bus = can.Bus(channel=iface, interface="socketcan", ignore_config=True)
        link = BusLink(bus, lambda m: None, params=lp, on_transition=events.append)
        link.start(loop)
        await aip("set", "down", iface)
        await asyncio.sleep(1.0)                       # attempts at 0.05, 0.15, 0.35, 0.55, 0.75, 0.95
        attempts_down = link.counters.reconnect_attempts
        state_down = str(link.state)
        await aip("set", "up", iface)
        deadline = loop.time() + 10.0
        while link.state != "up":
            assert loop.time() < deadline, f"not reconnected: {list(link.events)}"
            await asyncio.sleep(0.01)
        observer = Observer(iface)
        await asyncio.sleep(0.2)
        ok = [link.send(can.Message(arbitration_id=TX_ID, is_extended_id=False, data=bytes([i, 0])))
              for i in range(5)]
        await asyncio.sleep(0.3)
        observer.close()
        same = link.bus is bus
        link.stop()
        return link, attempts_down, state_down, ok, observer, same

    link, attempts_down, state_down, ok, observer, same = run_with_exception_log(scenario)
    assert state_down == "down" and attempts_down >= 4 and link.counters.reconnects == 1
    assert [(e.old, e.new) for e in events] == [("up", "down"), ("down", "up")]
    assert same and ok == [True] * 5 and [m.data[0] for _, m in observer.frames] == [0, 1, 2, 3, 4]


def test_error_frames_from_the_kernel_path_bus_off_and_a_burst(iface):
    """Error frames written to the vcan by another socket reach the link through the kernel
    (python-can sets CAN_RAW_ERR_FILTER to all classes; CAN_RAW_FILTER does not stop them)."""
    params = BusParams(interface="socketcan", channel=iface, ignore_config=True)
    got: list[can.Message] = []
    states = []

    def error_frame(classes: int, data: bytes = bytes(8)) -> can.Message:
        return can.Message(arbitration_id=classes, is_extended_id=False, is_error_frame=True, data=data)

    async def scenario():
        loop = asyncio.get_running_loop()
        link = BusLink(open_bus(params, only(RX_ID)), got.append, opener=bus_opener(params, only(RX_ID)))
        link.start(loop)
        peer = can.Bus(channel=iface, interface="socketcan", ignore_config=True)

        async def settle(n: int) -> None:
            deadline = loop.time() + 10.0
            while len(got) < n:
                assert loop.time() < deadline, f"{len(got)} of {n} frames"
                await asyncio.sleep(0.005)
            states.append(str(link.state))

        peer.send(error_frame(0x040))                              # bus-off
        await settle(1)
        peer.send(error_frame(0x100))                              # restarted
        await settle(2)
        for _ in range(10):                                        # bus errors (stuff): a burst
            peer.send(error_frame(0x088, bytes([0, 0, 0x04, 0, 0, 0, 0, 0])))
        await settle(12)
        await asyncio.sleep(LinkParams().error_window)
        states.append(str(link.state))
        peer.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01"))   # filtered out
        peer.shutdown()
        link.stop()
        return link

    link = run_with_exception_log(scenario)
    assert states == ["error", "up", "error", "up"]
    assert link.counters.error_frames == 12 and link.counters.bus_off == 1
    assert all(m.is_error_frame for m in got) and [m.arbitration_id for m in got[:2]] == [0x040, 0x100]


def test_python_cans_notifier_does_not_report_enetdown_to_listeners(iface):
    """Why BusLink reads the socket itself (python-can 4.6.1, #1865): on the fd path the
    Notifier's recv error goes to the loop's exception handler, not to Listener.on_error."""
    bus = can.Bus(channel=iface, interface="socketcan", ignore_config=True)
    on_error = []
    loop_errors = []

    class Listener(can.Listener):
        def on_message_received(self, msg):
            pass

        def on_error(self, exc):
            on_error.append(exc)

    async def scenario():
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(lambda lp, ctx: loop_errors.append(ctx.get("exception")))
        notifier = can.Notifier(bus, [Listener()], loop=loop)
        await aip("set", "down", iface)
        deadline = loop.time() + 10.0
        while not loop_errors:
            assert loop.time() < deadline
            await asyncio.sleep(0.01)
        stopped = notifier.stopped
        notifier.stop()
        return stopped

    try:
        stopped = asyncio.run(scenario())
    finally:
        bus.shutdown()
    assert on_error == [] and not stopped
    assert isinstance(loop_errors[0], can.CanOperationError) and loop_errors[0].error_code == errno.ENETDOWN
