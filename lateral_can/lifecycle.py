"""The service's life under systemd: readiness, status, watchdog, reload (SIGHUP), learned state.

The Service calls ``start`` before its first tick, ``after_tick`` after each tick (outside
the timed work), ``stopping`` when the loop ends and ``finish`` after the last frame.

- READY=1 once the bus is up and the estimation inputs are fresh (the car is talking).
  Before that, while the loop is healthy, EXTEND_TIMEOUT_USEC keeps systemd's start timeout
  from firing on a car that is still asleep; a hung loop stops extending and is restarted.
- WATCHDOG=1 only from here, i.e. from the control loop, and only on a healthy tick (the
  bus is up, no period was missed, the tick was within the supervisor's overrun bound), at
  half the watchdog interval: a hung or starved loop, or a dead bus, gets the service
  restarted by systemd (WatchdogSec=, Restart=on-failure).
- STATUS= once a second: engagement state, faults, ticks, missed ticks, bus state.
- STOPPING=1 when the loop ends (SIGTERM/SIGINT).
- SIGHUP (``request_reload``): the configuration is read again in a worker thread; of what
  changed, the controllers' gains ([ttc], [sac] of the same controllers) are applied, the
  rest (bus, link, dbc, controller choice and rate, models, estimators, safety, state) is
  refused with a log line (it needs a restart).  Gains are applied between ticks while the
  controller is not engaged (no torque is being commanded, so nothing jumps); while it is
  engaged they wait for the disengagement.  The new blocks start from the learned state of
  the old ones, on the model the chain has (Chain.replace_block: the stiffness factors').
- Learned state (lateral_can.persistence): loaded at start, saved every ``save_every`` s
  (snapshot in the loop, write in a worker thread) and at the end.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from .chain import Chain
from .config import ServiceConfig, config_sections
from .persistence import StateStore, learning_blocks, state_dir
from .safety.engagement import State
from .safety.flags import Fault
from .safety_report import names
from .sd_notify import Notifier, watchdog_interval

if TYPE_CHECKING:
    from .controller import TickResult
    from .scheduler import Tick
    from .service import Service

log = logging.getLogger("lateral_can.lifecycle")

LIVE_SECTIONS = ("ttc", "sac")       # changed by SIGHUP without a restart (gains of the running controllers)
ENGAGED = (State.ACTIVE, State.RAMP_DOWN)
PRE_READY_PERIOD = 5.0               # s between start-timeout extensions without a watchdog
_EPS = 1e-6                          # s: deadlines k*period within float rounding of a due time count as due


def _changed(a: Any, b: Any) -> list[str]:
    """Field names whose values differ (by repr: NaN equals NaN, 1 differs from 1.0)."""
    return [f.name for f in dataclasses.fields(a) if repr(getattr(a, f.name)) != repr(getattr(b, f.name))]


def plan_reload(old: ServiceConfig, new: ServiceConfig) -> tuple[list[str], list[str]]:
    """(live keys, refused keys) that differ between the running and the reloaded configuration."""
    live, refused = [], []
    new_sections = config_sections(new)
    for name, a in config_sections(old).items():
        b = new_sections[name]
        if type(a) is not type(b):
            refused.append(f"[{name}] (another controller's keys)")
            continue
        keys = [f"{name}.{k}" for k in _changed(a, b)]
        (live if name in LIVE_SECTIONS else refused).extend(keys)
    if any(k.startswith(("[ttc]", "[sac]")) for k in refused):
        live = []          # a new controller choice: its gains come with the restart
    return live, refused


def _describe(old: ServiceConfig, new: ServiceConfig, keys: list[str]) -> str:
    a, b = config_sections(old), config_sections(new)
    out = []
    for key in keys:
        section, _, field = key.partition(".")
        out.append(f"{key} {getattr(a[section], field)!r} -> {getattr(b[section], field)!r}")
    return ", ".join(out)


class Lifecycle:
    def __init__(self, notifier: Notifier | None = None, watchdog: float | None = None,
                 store: StateStore | None = None, save_every: float = 0.0,
                 reload: Callable[[], ServiceConfig] | None = None, status_every: float = 1.0) -> None:
        """`watchdog`: WatchdogSec in s (None: no pings); `reload`: reads the configuration again."""
        self.notifier = notifier if notifier is not None else Notifier(None)
        self.watchdog = watchdog
        self.store = store
        self.save_every = save_every
        self.reload = reload
        self.status_every = status_every
        self.ready = False
        self.ticks = 0
        self.missed = 0
        self.pings = 0
        self._ping_period = watchdog / 2.0 if watchdog else None
        self._extend_period = self._ping_period or PRE_READY_PERIOD
        self._next_ping = None
        self._next_status = None
        self._next_save = None
        self._reload_requested = False
        self._reloading: asyncio.Future | None = None
        self._held: tuple[ServiceConfig, Chain, list[str]] | None = None
        self._told_held = False
        self._writing: asyncio.Future | None = None

    @classmethod
    def from_env(cls, config: ServiceConfig, environ: Mapping[str, str],
                 reload: Callable[[], ServiceConfig] | None = None) -> Lifecycle:
        directory = state_dir(config.state, environ)
        return cls(Notifier.from_env(environ), watchdog_interval(environ),
                   StateStore(directory) if directory is not None else None, config.state.save_every, reload)

    # ---------------------------------------------------------------- the service's calls

    def start(self, service: Service) -> None:
        if self.store is None:
            log.info("no state directory ($STATE_DIRECTORY or state.dir): learned state is not kept")
        else:
            self.store.remove_stale_temps()
            self.store.load_into(service.chain)
        self.notifier.notify("STATUS=starting: waiting for the bus and the car's inputs")

    def request_reload(self) -> None:
        """SIGHUP: reload at the next tick (signal handlers only set this flag)."""
        self._reload_requested = True

    def after_tick(self, service: Service, tick: Tick, r: TickResult) -> None:
        t = tick.deadline + _EPS          # on the ticks' exact grid: a ping every 0.1 s is every 10th tick
        self.ticks += 1
        self.missed += tick.missed
        healthy = (service.link.healthy and tick.missed == 0
                   and tick.lateness <= service.config.safety.supervisor.overrun_bound)
        notify = self.notifier.notify
        if not self.ready and healthy and r.inp.estimation_ready:
            self.ready = True
            notify("READY=1", "STATUS=" + self.status(service, r))
            log.info("ready: bus up, the car's inputs are flowing")
        if healthy:
            if self.ready and self._ping_period is not None:
                if self._next_ping is None or t >= self._next_ping:
                    notify("WATCHDOG=1")
                    self.pings += 1
                    self._next_ping = t + self._ping_period
            elif not self.ready and (self._next_ping is None or t >= self._next_ping):
                notify(f"EXTEND_TIMEOUT_USEC={int(3e6 * self._extend_period)}")
                self._next_ping = t + self._extend_period
        if self._next_status is None or t >= self._next_status:
            notify("STATUS=" + self.status(service, r))
            self._next_status = t + self.status_every
        self._reload_step(service, r)
        self._save_step(service, t)

    def stopping(self, service: Service) -> None:
        self.notifier.notify("STOPPING=1", f"STATUS=stopping after {self.ticks} ticks")

    @property
    def saving(self) -> bool:
        """A periodic write of the learned state is in flight (in a worker thread)."""
        return self._writing is not None and not self._writing.done()

    async def finish(self, service: Service) -> None:
        """After the last frame: wait for a periodic write in flight, then save the learned state."""
        if self._writing is not None:
            await self._writing
        if self.store is not None and learning_blocks(service.chain):
            if self.store.write(self.store.snapshot(service.chain)):
                log.info("learned state saved to %s", self.store.path)
        self.notifier.close()

    # ---------------------------------------------------------------- status

    def status(self, service: Service, r: TickResult) -> str:
        s = r.safety
        state = s.state.name if s.state != State.ACTIVE else f"ACTIVE {r.out.mode.name.lower()}"
        text = (f"{state}; faults {names(s.faults, Fault)}; ticks {self.ticks} missed {self.missed}; "
                f"bus {service.link.state}")
        if not self.ready:
            missing = ",".join(r.inp.missing) if r.inp.missing else "-"
            text = f"waiting for inputs (missing {missing}); " + text
        return text

    # ---------------------------------------------------------------- reload

    def _reload_step(self, service: Service, r: TickResult) -> None:
        if self._reload_requested and self._reloading is None:
            self._reload_requested = False
            if self.reload is None:
                log.warning("SIGHUP: no configuration file to reload")
            else:
                log.info("SIGHUP: reloading the configuration")
                base = service.config
                self._reloading = asyncio.get_running_loop().run_in_executor(None, self._prepare, base)
        if self._reloading is not None and self._reloading.done():
            future, self._reloading = self._reloading, None
            prepared = future.result()
            if prepared is not None:
                self._held = prepared
        if self._held is not None:
            if r.safety.state in ENGAGED:
                if not self._told_held:
                    log.info("SIGHUP: gains held until the controller disengages")
                    self._told_held = True
                return
            self._told_held = False
            new, candidate, live = self._held
            self._held = None
            self._apply(service, new, candidate, live)

    def _prepare(self, base: ServiceConfig) -> tuple[ServiceConfig, Chain, list[str]] | None:
        """In a worker thread: read and check the configuration, build the blocks to swap in."""
        try:
            new = self.reload()
        except (ValueError, OSError) as exc:
            log.error("SIGHUP: configuration rejected, nothing changed: %s", exc)
            return None
        except Exception:      # never take the control loop down with a reload
            log.exception("SIGHUP: configuration not reloaded, nothing changed")
            return None
        live, refused = plan_reload(base, new)
        if refused:
            log.warning("SIGHUP: not applied, needs a restart: %s", ", ".join(refused))
        if not live:
            if not refused:
                log.info("SIGHUP: no change")
            return None
        chain = dataclasses.replace(base.chain, ttc_params=new.chain.ttc_params, sac_params=new.chain.sac_params)
        try:
            candidate = Chain(chain)
        except ValueError as exc:
            log.error("SIGHUP: gains rejected, nothing changed: %s", exc)
            return None
        applied = dataclasses.replace(base, chain=chain)
        log.info("SIGHUP: gains to apply: %s", _describe(base, applied, live))
        return applied, candidate, live

    def _apply(self, service: Service, new: ServiceConfig, candidate: Chain, live: list[str]) -> None:
        chain = service.chain
        for name in {key.partition(".")[0] for key in live}:
            chain.replace_block(name, getattr(candidate, name))
        chain.params = new.chain
        service.config = dataclasses.replace(service.config, chain=new.chain)
        log.info("SIGHUP: applied: %s", ", ".join(live))

    # ---------------------------------------------------------------- learned state

    def _save_step(self, service: Service, t: float) -> None:
        if self.store is None or self.save_every <= 0.0:
            return
        if self._next_save is None:
            self._next_save = t + self.save_every
        elif t >= self._next_save - _EPS and (self._writing is None or self._writing.done()):
            while self._next_save <= t + _EPS:    # the cadence holds when a write in flight delayed this one
                self._next_save += self.save_every
            if not learning_blocks(service.chain):
                return
            data = self.store.snapshot(service.chain)
            self._writing = asyncio.get_running_loop().run_in_executor(None, self.store.write, data)
