"""The main job in one process: the emulated car and the service on python-can's virtual bus.

Both sides talk only through CAN frames (the DBC, counters, checksums).  Real time by
default, each side on its own timer; with `fast=True` both run step-locked on one
ManualClock, as fast as the CPU allows, and deterministically.
"""

from __future__ import annotations

import asyncio
import itertools
import os
from collections.abc import Callable, Mapping

import can

from hil.bus_car import BusCar
from hil.plant import EmulatorParams

from .config import ServiceConfig
from .controller import TickResult
from .scenarios import Scenario
from .scheduler import ManualClock, make_timer
from .service import Service
from .sim import Recorder, SimResult

_channels = itertools.count()


def _virtual_pair() -> tuple[can.BusABC, can.BusABC]:
    channel = f"lateral-can-demo-{os.getpid()}-{next(_channels)}"
    return can.Bus(channel, interface="virtual"), can.Bus(channel, interface="virtual")


async def run_demo(spec: Mapping, config: ServiceConfig, fast: bool = False, seed: int = 0,
                   emulator: EmulatorParams = EmulatorParams(),
                   progress: Callable[[int], None] | None = None,
                   observe: Callable[[float, TickResult], None] | None = None) -> SimResult:
    """Run one scenario over the virtual bus; `progress(1)` is called once per service tick,
    `observe(t, result)` with each tick's controller result (t from the run's start)."""
    scenario = Scenario.from_spec(spec)
    car_bus, service_bus = _virtual_pair()
    car = BusCar(spec, car_bus, emulator, seed)
    rec = Recorder()
    t_start = []

    def record(tick, r) -> None:
        if not t_start:
            t_start.append(tick.wakeup)
        rec.add(tick.wakeup - t_start[0], car.emu.truth(), r.out, 0.0, r.safety.torque)
        if observe is not None:
            observe(tick.wakeup - t_start[0], r)
        if progress is not None:
            progress(1)

    clock = ManualClock() if fast else None
    service = Service(config, bus=service_bus, timer=clock or make_timer(config.controller.timer),
                      poll=fast, on_tick=record)
    try:
        if fast:
            tasks = [clock.spawn(car.run(clock, scenario.duration, poll=True)),
                     clock.spawn(service.run(scenario.duration))]
            await clock.advance_to(scenario.duration + 0.05)
            await asyncio.gather(*tasks)
        else:
            await asyncio.gather(car.run(make_timer("auto"), scenario.duration),
                                 service.run(scenario.duration))
    finally:
        service.close()
        car_bus.shutdown()
    total = service.stats.total()
    extra = {**total.metrics(), "frames_sent_car": float(car.sent), "frames_sent_service": float(service.link.sent),
             "rejected_requests": float(car.rejected_requests)}
    rec.work = [total.work_p50] * len(rec.rows)   # per-tick work is the service's own figure
    result = rec.result(scenario, config.controller.period, extra)
    result.metrics.update(total.metrics())
    return result
