"""The service tick against a scripted car on python-can's virtual bus: frames in, frames out."""

import asyncio
import itertools
import math

import can
import pytest

from lateral_can.can.codec import Codec
from lateral_can.can.signal_map import load_interface
from lateral_can.config import default_config
from lateral_can.scheduler import ManualClock, Tick
from lateral_can.service import DEFAULT_MAP, Service

_n = itertools.count()
LIMIT = default_config().chain.eps.torque_limit


class Car:
    """Sends the sensor and command frames a car would, in DBC units, through our codec."""

    def __init__(self, bus):
        self.bus = bus
        self.codec = Codec(*load_interface(DEFAULT_MAP))
        self.status = []

    def send_all(self, t, mode=None, angle_deg=10.0, steer_deg=0.0, corrupt_steering=False):
        """mode None: the driver switches angle mode on at 20 ms (the service engages on the switch)."""
        if mode is None:
            mode = 0 if t < 0.015 else 1
        e = self.codec.encode_signals
        frames = [e("VEHICLE_DYNAMICS", {"YAW_RATE": 0.0, "LAT_ACCEL": 0.0}, t),
                  e("STEERING", {"STEER_ANGLE": steer_deg}, t),
                  e("VEHICLE_SPEED", {"SPEED": 72.0}, t),
                  e("EPS_STATUS", {"EPS_TORQUE": 0.0, "EPS_STATE": 2}, t),
                  e("LATERAL_COMMAND", {"MODE": mode, "ANGLE_REQUEST": angle_deg}, t)]
        for enc in frames:
            frame = enc.frame
            if corrupt_steering and frame.arbitration_id == 0x081:
                frame.data[7] ^= 0x01
            self.bus.send(frame)

    def requests(self):
        out = []
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            result, values = self.codec.decode_signals(msg, 0.0)
            if msg.arbitration_id == 0x2E0:
                assert result.accepted, result.reason          # counter and checksum are right
                out.append((values["TORQUE_REQUEST"], values["REQUEST_ACTIVE"], msg.data[6] & 0x0F))
            elif msg.arbitration_id == 0x2F0:
                self.status.append(values)
        return out


@pytest.fixture
def rig():
    channel = f"test-service-{next(_n)}"
    car_bus, svc_bus = can.Bus(channel, interface="virtual"), can.Bus(channel, interface="virtual")
    service = Service(default_config(), bus=svc_bus, timer=ManualClock(), poll=True)
    yield Car(car_bus), service
    service.close()
    car_bus.shutdown()


def tick(service, k):
    t = k * 0.01
    return service.tick(Tick(k, t, t, 0.0, 0))


def test_engaged_angle_mode_sends_active_requests_with_counters(rig):
    car, service = rig
    for k in range(30):
        car.send_all(k * 0.01)
        tick(service, k)
    reqs = car.requests()
    assert len(reqs) == 30
    counters = [c for _, _, c in reqs]
    assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:]))
    assert all(active == 0 for _, active, _ in reqs[:2]) and all(active == 1 for _, active, _ in reqs[2:])
    assert max(t for t, _, _ in reqs) > 0.5                 # pushing toward the 10 deg request
    assert all(abs(t) <= LIMIT for t, _, _ in reqs)


def test_stale_or_corrupt_steering_frames_disengage_within_the_timeout(rig):
    car, service = rig
    for k in range(30):
        car.send_all(k * 0.01)
        tick(service, k)
    car.requests()
    for k in range(30, 60):                              # the steering angle frames now fail their checksum
        car.send_all(k * 0.01, corrupt_steering=True)
        tick(service, k)
    reqs = car.requests()
    timeout = service.codec.map.roles["steer_angle"].timeout
    first_off = next(i for i, (_, active, _) in enumerate(reqs) if active == 0)
    assert first_off <= math.ceil(timeout / 0.01) + 1
    assert all(t == 0.0 and a == 0 for t, a, _ in reqs[first_off:])
    assert service.codec.stats("STEERING").rejected.get("checksum", 0) == 30


def test_mode_off_sends_inactive_zero_torque_and_status_frames(rig):
    car, service = rig
    for k in range(20):
        car.send_all(k * 0.01, mode=0)
        tick(service, k)
    reqs = car.requests()
    assert len(reqs) == 20 and all(t == 0.0 and a == 0 for t, a, _ in reqs)
    assert len(car.status) == 4 and all(s["STATE"] == 1 for s in car.status)    # 20 Hz, "ready"


def test_run_ends_with_an_inactive_zero_request():
    channel = f"test-service-{next(_n)}"
    car_bus, svc_bus = can.Bus(channel, interface="virtual"), can.Bus(channel, interface="virtual")
    clock = ManualClock()
    service = Service(default_config(), bus=svc_bus, timer=clock, poll=True)
    car = Car(car_bus)

    async def feed():
        for k in range(50):
            await clock.wait_until(k * 0.01)
            car.send_all(k * 0.01)

    async def main():
        tasks = [clock.spawn(feed()), clock.spawn(service.run(0.4))]
        await clock.advance_to(0.5)
        await asyncio.gather(*tasks)

    asyncio.run(main())
    reqs = car.requests()
    service.close()
    car_bus.shutdown()
    assert len(reqs) == 41 and reqs[-2][1] == 1         # 40 ticks (38 engaged), then the goodbye frame
    assert reqs[-1][:2] == (0.0, 0)
    assert service.stats.total().ticks == 40
