"""The sd_notify protocol against a real AF_UNIX datagram socket bound as NOTIFY_SOCKET, and the
service's notifications: READY after the bus and the inputs, STATUS, WATCHDOG from the healthy
loop at half the interval, none while it is unhealthy, STOPPING at the end."""

import asyncio
import itertools
import os
import socket
import statistics
import tempfile
import time

import can
import pytest

from hil.bus_car import BusCar
from lateral_can import scenarios
from lateral_can.can.codec import Codec
from lateral_can.can.signal_map import load_interface
from lateral_can.config import default_config
from lateral_can.lifecycle import Lifecycle
from lateral_can.scheduler import ManualClock, Tick, make_timer
from lateral_can.sd_notify import Notifier, watchdog_interval
from lateral_can.service import DEFAULT_MAP, Service

_n = itertools.count()


@pytest.fixture
def notify_socket(tmp_path):
    """(address, socket): a datagram socket bound in a temp dir, as systemd's NOTIFY_SOCKET."""
    directory = tmp_path if len(str(tmp_path)) < 90 else tempfile.mkdtemp(dir="/tmp")
    path = os.path.join(directory, "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.setblocking(False)
    yield path, sock
    sock.close()


def received(sock) -> list[str]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


# ---------------------------------------------------------------- the protocol


def test_watchdog_interval_from_the_environment():
    pid = os.getpid()
    assert watchdog_interval({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_interval({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(pid)}) == 0.5
    assert watchdog_interval({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(pid + 1)}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "7"}, pid=7) == 0.5
    for bad in ({}, {"WATCHDOG_USEC": ""}, {"WATCHDOG_USEC": "0"}, {"WATCHDOG_USEC": "-5"}, {"WATCHDOG_USEC": "2s"}):
        assert watchdog_interval(bad) is None


def test_messages_arrive_as_one_datagram_each(notify_socket):
    path, sock = notify_socket
    n = Notifier.from_env({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.notify("READY=1", "STATUS=up") and n.notify("WATCHDOG=1")
    assert received(sock) == ["READY=1\nSTATUS=up", "WATCHDOG=1"]
    assert (n.sent, n.errors) == (2, 0)
    n.close()


def test_an_abstract_socket_name_starts_with_at():
    name = f"lateral-can-test-{os.getpid()}-{next(_n)}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        sock.settimeout(1.0)
        n = Notifier.from_env({"NOTIFY_SOCKET": "@" + name})
        assert n.notify("STOPPING=1")
        assert sock.recv(100) == b"STOPPING=1"
        n.close()


def test_without_notify_socket_everything_is_a_no_op():
    for env in ({}, {"NOTIFY_SOCKET": ""}, {"NOTIFY_SOCKET": "relative/path"}):
        n = Notifier.from_env(env)
        assert not n.enabled and not n.notify("READY=1") and n.sent == 0


def test_a_vanished_socket_is_counted_not_raised(notify_socket):
    path, sock = notify_socket
    n = Notifier(path)
    sock.close()
    os.unlink(path)
    assert not n.notify("WATCHDOG=1")
    assert (n.sent, n.errors) == (0, 1)


# ---------------------------------------------------------------- the service's notifications (virtual time)


class Car:
    """The reference interface's sensor frames (and the driver's switch) in DBC units, through our codec."""

    def __init__(self, bus):
        self.bus = bus
        self.codec = Codec(*load_interface(DEFAULT_MAP))

    def send(self, t, mode=0):
        e = self.codec.encode_signals
        for enc in (e("VEHICLE_DYNAMICS", {"YAW_RATE": 0.0, "LAT_ACCEL": 0.0}, t),
                    e("STEERING", {"STEER_ANGLE": 0.0}, t), e("VEHICLE_SPEED", {"SPEED": 72.0}, t),
                    e("EPS_STATUS", {"EPS_TORQUE": 0.0, "EPS_STATE": 2}, t),
                    e("LATERAL_COMMAND", {"MODE": mode, "ANGLE_REQUEST": 0.0}, t)):
            self.bus.send(enc.frame)


@pytest.fixture
def rig(notify_socket):
    """(car, service, lifecycle, socket): ticks driven by hand, WatchdogSec = 0.2 s."""
    path, sock = notify_socket
    channel = f"test-sd-notify-{os.getpid()}-{next(_n)}"
    car_bus, svc_bus = can.Bus(channel, interface="virtual"), can.Bus(channel, interface="virtual")
    lifecycle = Lifecycle(Notifier(path), watchdog=0.2)
    service = Service(default_config(), bus=svc_bus, timer=ManualClock(), poll=True, lifecycle=lifecycle)
    yield Car(car_bus), service, lifecycle, sock
    service.close()
    car_bus.shutdown()


def drive(car, service, lifecycle, sock, ticks, lateness=0.0, missed=0, car_from=0.0):
    """Ticks k in `ticks` at t = k/100 s, each `lateness` late; the car talks from `car_from` s on.
    The messages, read after every tick (as systemd does: a unix datagram queue holds only
    net.unix.max_dgram_qlen = 10 of them)."""
    out = []
    for k in ticks:
        t = k * 0.01
        if t >= car_from:
            car.send(t)
        tick = Tick(k, t, t + lateness, lateness, missed)
        lifecycle.after_tick(service, tick, service.tick(tick))
        out += received(sock)
    return out


def kinds(messages):
    return [m.split("=")[0] for m in messages]


def test_ready_only_when_the_inputs_flow_then_status_watchdog_and_stopping_in_order(rig):
    car, service, lifecycle, sock = rig
    lifecycle.start(service)
    msgs = received(sock)
    msgs += drive(car, service, lifecycle, sock, range(0, 300), car_from=0.5)    # 3 s; the car is silent for 0.5 s
    lifecycle.stopping(service)
    msgs += received(sock)
    ready = msgs.index(next(m for m in msgs if m.startswith("READY=1")))
    print("\n" + "\n".join(msgs[:ready + 3]))
    assert msgs[0].startswith("STATUS=starting")
    assert sum(m.startswith("READY=1") for m in msgs) == 1
    before, after = msgs[:ready], msgs[ready + 1:]
    # waiting: the loop extends the start timeout every 0.1 s (half WatchdogSec), by 3 such periods
    assert kinds(before).count("EXTEND_TIMEOUT_USEC") == 5 and "EXTEND_TIMEOUT_USEC=300000" in before
    assert "WATCHDOG" not in kinds(before)
    assert any(m.startswith("STATUS=waiting for inputs (missing yaw_rate,lat_accel,speed,steer_angle)") for m in before)
    assert "STATUS=READY" in msgs[ready] and "faults -" in msgs[ready]
    # READY at the first tick with the car's frames (0.50 s): pings every 0.1 s to 2.99 s: 25
    assert kinds(after).count("WATCHDOG") == 25
    assert "EXTEND_TIMEOUT_USEC" not in kinds(after)
    statuses = [m for m in msgs if m.startswith("STATUS=")]
    assert len(statuses) == 1 + 3          # starting, then once a second (0, 1, 2 s); READY carries one too
    assert "ticks 201 missed 0" in statuses[-1] and "bus up" in statuses[-1]
    assert msgs[-1] == "STOPPING=1\nSTATUS=stopping after 300 ticks"


def test_no_watchdog_while_ticks_are_late_or_missed(rig):
    car, service, lifecycle, sock = rig
    assert kinds(drive(car, service, lifecycle, sock, range(0, 100))).count("WATCHDOG") == 10   # ready at once
    late = drive(car, service, lifecycle, sock, range(100, 200), lateness=0.006)   # past the 5 ms overrun bound
    late += drive(car, service, lifecycle, sock, range(200, 300), missed=1)
    assert "WATCHDOG" not in kinds(late) and len(late) == 2          # STATUS only, at 1 s and 2 s
    again = drive(car, service, lifecycle, sock, range(300, 301))
    assert kinds(again) == ["WATCHDOG", "STATUS"], "the first healthy tick pings at once (overdue)"
    assert again[1] == "STATUS=FAULT; faults OVERRUN; ticks 301 missed 100; bus up"
    assert lifecycle.pings == 11


def test_no_watchdog_while_the_bus_is_in_error(rig):
    car, service, lifecycle, sock = rig
    drive(car, service, lifecycle, sock, range(0, 50))
    bus_off = can.Message(arbitration_id=0x040, is_error_frame=True, dlc=8, data=bytes(8))
    car.bus.send(bus_off)
    msgs = drive(car, service, lifecycle, sock, range(50, 150))
    assert not service.link.healthy
    assert "WATCHDOG" not in kinds(msgs)
    assert any("bus error" in m for m in msgs if m.startswith("STATUS=")), msgs


# ---------------------------------------------------------------- real time, with the emulated car


def test_watchdog_rate_in_real_time_with_the_emulated_car(notify_socket):
    path, sock = notify_socket
    spec = {**scenarios.load("ttc-ramp-0.003"), "duration": 2.0}
    channel = f"test-sd-notify-rt-{os.getpid()}-{next(_n)}"
    car_bus, svc_bus = can.Bus(channel, interface="virtual"), can.Bus(channel, interface="virtual")
    lifecycle = Lifecycle(Notifier(path), watchdog=0.2)
    service = Service(default_config(), bus=svc_bus, lifecycle=lifecycle)
    car = BusCar(spec, car_bus)
    arrivals: list[tuple[float, str]] = []

    async def main():
        loop = asyncio.get_running_loop()
        loop.add_reader(sock, lambda: arrivals.extend((time.monotonic(), m) for m in received(sock)))
        await asyncio.gather(car.run(make_timer("auto"), 2.0), service.run(2.0))
        loop.remove_reader(sock)
        arrivals.extend((time.monotonic(), m) for m in received(sock))

    try:
        asyncio.run(main())
    finally:
        service.close()
        car_bus.shutdown()
    t_ready = next(t for t, m in arrivals if m.startswith("READY=1"))
    pings = [t for t, m in arrivals if m == "WATCHDOG=1"]
    gaps = [b - a for a, b in zip(pings, pings[1:])]
    expected = (pings[-1] - t_ready) / 0.1
    print(f"\n{len(pings)} pings in {pings[-1] - t_ready:.2f} s after READY; gaps median "
          f"{1e3 * statistics.median(gaps):.1f} ms, min {1e3 * min(gaps):.1f} ms, max {1e3 * max(gaps):.1f} ms")
    assert pings[0] >= t_ready and arrivals[-1][1].startswith("STOPPING=1")
    assert min(gaps) >= 0.1 - 0.005, "never more often than half the interval (less arrival jitter)"
    assert 0.098 <= statistics.median(gaps) <= 0.12
    assert len(pings) >= 0.7 * expected and len(pings) >= 8
