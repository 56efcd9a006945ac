"""The 100 Hz service: decoded roles -> supervisor and chain -> torque request frame, on absolute deadlines.

Each tick: one controller.Controller step (inputs, the safety supervisor's faults and
engagement, the chain, the torque gate), encode the torque request with its counter
and checksum, send; every `status_every` ticks the LATERAL_STATUS frame too, and the
LATERAL_SAFETY frame half a period after it (two frames and encodes in one tick made
that tick's work the 99th percentile).  Work time and lateness of every tick go into TickStats, the safety
layer's limits, faults and state changes into SafetyReport; both are summarised in
the log every `summary_every` seconds and on exit.  Leaving the loop sends one
inactive zero-torque request.

Reception: through the BusLink's own reader on the running loop (socketcan: the loop's
reader, no thread), or, for step-locked runs on a ManualClock (demo --fast, tests), by
draining the bus at each tick (`poll=True`), so the order of events depends on virtual
time only.  The link survives bus errors (lateral_can.can.link): while it is not up
nothing is sent, the supervisor faults (Fault.BUS_ERROR), and it reconnects with backoff.

A `lifecycle` (lateral_can.lifecycle: systemd notifications, watchdog, SIGHUP reload,
learned state) is called before the first tick, after every tick (outside the timed work),
when the loop ends (before the final frame) and after the final frame.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import can

from .can.bus import BusLink, bus_opener
from .can.codec import Codec
from .can.signal_map import REFERENCE_MAP as DEFAULT_MAP
from .can.signal_map import load_interface
from .chain import Mode
from .config import ServiceConfig
from .controller import Controller, TickResult
from .safety.engagement import State
from .safety_report import SafetyReport
from .scheduler import PeriodicScheduler, Tick, Timer, make_timer
from .tick_stats import TickStats

if TYPE_CHECKING:
    from .lifecycle import Lifecycle

log = logging.getLogger("lateral_can.service")

# LATERAL_STATUS.STATE (dbc/lateral_can.dbc)
STATE_CODES = {State.OFF: 0, State.READY: 1, State.RAMP_DOWN: 4, State.FAULT: 5}
ACTIVE_CODES = {Mode.ANGLE: 2, Mode.CASCADE: 3}


def state_code(state: State, mode: Mode) -> int:
    return ACTIVE_CODES[mode] if state == State.ACTIVE else STATE_CODES[state]


def map_path(config: ServiceConfig) -> Path:
    return Path(config.dbc.map) if config.dbc.map else DEFAULT_MAP


class Service:
    def __init__(self, config: ServiceConfig, bus: can.BusABC | None = None, timer: Timer | None = None,
                 poll: bool = False, status_every: int = 5, summary_every: float = 5.0,
                 on_tick: Callable[[Tick, TickResult], None] | None = None,
                 lifecycle: Lifecycle | None = None) -> None:
        self.config = config
        db, smap = load_interface(map_path(config))
        self.codec = Codec(db, smap)
        self.controller = Controller(self.codec.store, config.chain, config.safety, smap)
        self.chain = self.controller.chain
        self.timer = timer if timer is not None else make_timer(config.controller.timer)
        opener = bus_opener(config.bus, self.codec.can_filters) if bus is None else None
        self.link = BusLink(bus if bus is not None else opener(), self._on_frame, opener=opener,
                            params=config.link, clock=self.timer.time)
        self.poll = poll
        self.stats = TickStats()
        self.report = SafetyReport()
        self._overrun = config.safety.supervisor.overrun_bound
        self.period = config.controller.period
        self.status_every = status_every
        self.summary_every = summary_every
        self.on_tick = on_tick
        self.lifecycle = lifecycle
        self.last: TickResult | None = None
        self._last_index = -1
        self._faulted: tuple[str, ...] = ()
        self._bad_line: dict[str, float] = {}

    def _on_frame(self, msg: can.Message) -> None:
        self.codec.decode(msg, self.timer.time())

    def _drain(self, t: float) -> None:
        decode = self.codec.decode
        self.link.drain(lambda msg: decode(msg, t))

    def tick(self, tick: Tick) -> TickResult:
        """One tick at the scheduler's wake-up: controller step, request (and status) frames."""
        t = tick.wakeup
        if self.poll:
            self._drain(t)
        dt = (tick.index - self._last_index) * self.period if self._last_index >= 0 else self.period
        self._last_index = tick.index
        codec = self.codec
        faulted = codec.faulted_messages()
        if faulted != self._faulted:
            self._report_bad_frames(t, faulted)
        r = self.controller.step(t, dt, tick.lateness, self.link.healthy, faulted)
        s = r.safety
        encoded = codec.encode_torque(s.torque, s.active, t)
        if encoded is not None:
            self.link.send(encoded.frame)
        self.report.record(t, r, tick.lateness > self._overrun)
        phase = tick.index % self.status_every
        if phase == 0:
            self._send_status(r, t)
        if phase == self.status_every // 2:
            self._send_safety(t)
        self.last = r
        return r

    def _report_bad_frames(self, t: float, faulted: tuple[str, ...]) -> None:
        """A log line when a message starts a bad-frame run, at most one a second per message."""
        for name in set(faulted) - set(self._faulted):
            if t < self._bad_line.get(name, -math.inf):
                continue
            self._bad_line[name] = t + 1.0
            st = self.codec.stats(name)
            why = {k: v for k, v in {**st.rejected, **st.value_rejects}.items() if v}
            log.warning("t=%.2f %s: %d bad frames in a row (so far %s)", t, name, st.consecutive_bad, why)
        self._faulted = faulted

    def _send_status(self, r: TickResult, t: float) -> None:
        codec, out, s = self.codec, r.out, r.safety
        if codec.has_status_output:
            status = codec.encode_status(state_code(s.state, out.mode), s.faults, out.bank_angle, out.beta,
                                         out.kappa_est if math.isfinite(out.kappa_est) else 0.0, t)
            if status is not None:
                self.link.send(status.frame)

    def _send_safety(self, t: float) -> None:
        codec = self.codec
        if codec.has_safety_output:
            i = self.report.interval(codec.rejected_total())
            frame = codec.encode_safety(i.limits, i.override, i.rejected_frames, i.late_ticks, t)
            if frame is not None:
                self.link.send(frame.frame)

    async def run(self, duration: float | None = None, stop: asyncio.Event | None = None) -> None:
        """Tick until `duration` seconds have passed (on the timer's clock) or `stop` is set."""
        if not self.poll:
            self.link.start(asyncio.get_running_loop())
        scheduler = PeriodicScheduler(self.period, self.timer)
        next_summary = None
        lifecycle = self.lifecycle
        if lifecycle is not None:
            lifecycle.start(self)
        log.info("running: %s + %s at %g Hz, interface %s", self.config.chain.ttc, self.config.chain.sac,
                 1.0 / self.period, map_path(self.config).name)
        try:
            while not (stop is not None and stop.is_set()):
                tick = await scheduler.next_tick()
                if duration is not None and tick.deadline - scheduler.t0 >= duration - 1e-9:
                    break
                t_work = time.perf_counter()
                out = self.tick(tick)
                self.stats.record(tick.lateness, time.perf_counter() - t_work, tick.missed)
                if self.on_tick is not None:          # observers (demo's recorder) outside the timed work
                    self.on_tick(tick, out)
                if lifecycle is not None:
                    lifecycle.after_tick(self, tick, out)
                if next_summary is None:
                    next_summary = tick.wakeup + self.summary_every
                elif tick.wakeup >= next_summary:
                    next_summary += self.summary_every
                    log.info("ticks: %s; %s", self.stats.interval().format(), self.report.format())
        finally:
            if lifecycle is not None:
                lifecycle.stopping(self)
            off = self.codec.encode_torque(0.0, False, self.timer.time())
            if off is not None:
                self.link.send(off.frame)
            if lifecycle is not None:
                await lifecycle.finish(self)
            log.info("total: %s; %s", self.stats.total().format(), self.report.format())

    def close(self) -> None:
        self.link.stop()
