"""Step-locked sessions on python-can's virtual bus, recorded as candump -L (lateral_can.record),
for the tests that replay or identify from a log (test_replay, test_record, test_identify).

Everything runs on one ManualClock: the emulated car (hil.bus_car) and, optionally, the
service (lateral_can.service, poll mode), so a session is deterministic and faster than
real time.  Two recorders:

- ``record_demo``: a third bus drained at each service tick, every frame written at the
  tick's time with all its digits (the time the service decoded it), so the replay sees
  what the service saw, to the bit;
- ``record_car``: the car's tap, every frame at the car's time (its frames at their
  sample instants), as ``lateral-can emulate --log`` writes it.
"""

from __future__ import annotations

import asyncio
import itertools
import os
from pathlib import Path

import can

from hil import scenario as hil_scenario
from hil.bus_car import BusCar
from lateral_can.config import default_config
from lateral_can.record import BusRecorder, CandumpWriter
from lateral_can.scheduler import ManualClock
from lateral_can.service import Service

_channels = itertools.count()


def _buses(n: int) -> list[can.BusABC]:
    channel = f"test-session-{os.getpid()}-{next(_channels)}"
    return [can.Bus(channel, interface="virtual") for _ in range(n)]


def _run(clock: ManualClock, duration: float, *coros) -> None:
    async def main():
        tasks = [clock.spawn(c) for c in coros]
        await clock.advance_to(duration + 0.05)
        await asyncio.gather(*tasks)

    asyncio.run(main())


def record_demo(path: Path, name: str = "ttc-ramp-0.003", duration: float = 3.0, config=None) -> list:
    """The car and the service, and a recorder bus drained at every tick: returns the
    service's (t, TickResult) per tick."""
    spec = hil_scenario.load(name)
    spec["duration"] = duration
    car_bus, svc_bus, rec_bus = _buses(3)
    clock = ManualClock()
    car = BusCar(spec, car_bus)
    live = []
    with CandumpWriter(path, channel="vcan0", exact=True) as writer:
        recorder = BusRecorder(rec_bus, writer)

        def on_tick(tick, r):
            recorder.poll(tick.wakeup)
            live.append((tick.wakeup, r))

        service = Service(config or default_config(), bus=svc_bus, timer=clock, poll=True, on_tick=on_tick)
        _run(clock, duration, car.run(clock, duration, poll=True), service.run(duration))
        service.close()
    car_bus.shutdown()
    rec_bus.shutdown()
    return live


def record_car(path: Path, name: str, duration: float | None = None, service: bool = False, seed: int = 0) -> BusCar:
    """The car alone (or with the service: ``service=True``), logged through its tap."""
    spec = hil_scenario.load(name)
    if duration is not None:
        spec["duration"] = duration
    duration = float(spec["duration"])
    buses = _buses(2 if service else 1)
    car_bus = buses[0]
    clock = ManualClock()
    with CandumpWriter(path, channel="vcan0", exact=True) as writer:
        car = BusCar(spec, car_bus, seed=seed, tap=writer.write)
        tasks = [car.run(clock, duration, poll=True, log_every=10)]
        svc = None
        if service:
            from lateral_can.scenarios import service_config

            svc = Service(service_config(spec), bus=buses[1], timer=clock, poll=True)
            tasks.append(svc.run(duration))
        _run(clock, duration, *tasks)
        if svc is not None:
            svc.close()
    for bus in buses:
        bus.shutdown()
    return car
