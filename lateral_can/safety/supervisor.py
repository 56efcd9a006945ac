"""The safety supervisor: faults, engagement and the torque gate around one chain tick (pure).

    before the chain   faults from the inputs (stale, bad frames, implausible, bus, EPS,
                       overrun) and the driver override -> the engagement state machine
                       -> the chain's mode and whether its integrators may adapt
    after the chain    faults from the chain (estimator divergence, invalid output)
                       -> the torque gate -> the torque sent, the frame's active flag

A fault found after the chain (from the estimators) cuts this tick's torque at once
(the gate's 3-tick fault ramp) and enters the state machine at the next tick.  Every
limit that acted, every fault present and every state change is in the output; the
shell reports them (status frames, tick summary, log lines).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from ..chain import ChainOutput, Mode
from ..inputs import TickInput
from ..models.vehicle import VehicleParams
from ..numeric import FrozenParams, new_tuple
from .engagement import ACTIVE, FAULT, OFF, RAMP_DOWN, Engagement, State, Transition
from .estimator_health import EstimatorHealth, EstimatorHealthParams
from .flags import Fault
from .override import DriverOverride, OverrideParams
from .plausibility import PlausibilityMonitor, PlausibilityParams
from .torque_gate import TorqueGate, TorqueLimits

# EPS_STATE codes of the vehicle interface (dbc/lateral_can.dbc)
EPS_READY, EPS_ACTIVE, EPS_FAULT = 1, 2, 3
# Fault bits as plain ints: an IntFlag `|` costs about 2 us in CPython 3.11, an int's 0.01 us.
(_STALE, _BUS_SILENT, _BAD_FRAMES, _IMPLAUSIBLE, _ESTIMATOR, _BUS_ERROR, _OVERRUN, _EPS, _CHAIN) = (
    int(f) for f in (Fault.STALE, Fault.BUS_SILENT, Fault.BAD_FRAMES, Fault.IMPLAUSIBLE, Fault.ESTIMATOR,
                     Fault.BUS_ERROR, Fault.OVERRUN, Fault.EPS, Fault.CHAIN))
_IDLE = Transition(OFF, Mode.OFF, False, None)   # before the first tick


@dataclass(frozen=True)
class SupervisorParams(FrozenParams):
    overrun_bound: float = 0.005    # s: a tick later than this holds its torque (Limit.OVERRUN_HOLD)
    overrun_limit: int = 10         # that many late ticks in a row (the loop has not kept up for 0.1 s): Fault.OVERRUN
    bus_timeout: float = 0.1        # s without any frame (after the first): Fault.BUS_SILENT

    def __post_init__(self) -> None:
        for name in ("overrun_bound", "bus_timeout"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"supervisor.{name} must be a positive number of seconds, got {value!r}")
        if not (isinstance(self.overrun_limit, int) and self.overrun_limit >= 1):
            raise ValueError(f"supervisor.overrun_limit must be an integer >= 1, got {self.overrun_limit!r}")


@dataclass(frozen=True)
class SafetyParams(FrozenParams):
    """Each field is a configuration section of the same name."""

    supervisor: SupervisorParams = field(default_factory=SupervisorParams)
    torque_gate: TorqueLimits = field(default_factory=TorqueLimits)
    override: OverrideParams = field(default_factory=OverrideParams)
    plausibility: PlausibilityParams = field(default_factory=PlausibilityParams)
    estimator_health: EstimatorHealthParams = field(default_factory=EstimatorHealthParams)


class Decision(NamedTuple):
    """Before the chain: how it runs at this tick."""

    mode: Mode
    adapt: bool


class SafetyOutput(NamedTuple):
    torque: float              # N m to send
    active: bool               # the request frame's active flag
    state: State
    faults: int                # Fault bits present now, and those that latched the FAULT state
    limits: int                # Limit bits that acted at this tick
    request: float             # N m the chain asked for (before the gate)
    override: bool
    reason: str | None         # why the state changed at this tick
    reset_estimators: bool     # the estimators diverged: the shell resets them


class Supervisor:
    def __init__(self, params: SafetyParams = SafetyParams(), vehicle: VehicleParams = VehicleParams()) -> None:
        self.params = params
        self.engagement = Engagement()
        self.gate = TorqueGate(params.torque_gate)
        self.override = DriverOverride(params.override)
        self.plausibility = PlausibilityMonitor(params.plausibility, vehicle)
        self.health = EstimatorHealth(params.estimator_health)
        self.reset()

    def reset(self) -> None:
        for block in (self.engagement, self.gate, self.override, self.plausibility, self.health):
            block.reset()
        self.faults = 0            # present at the last tick
        self.latched = 0           # the faults that put the machine into FAULT
        self._late_run = 0
        self._post_faults = 0      # found after the chain, used at the next tick
        self._hold = False
        self._eps_away = False
        self._eps = math.nan
        self._torque = 0.0         # the gate's last output
        self._transition = _IDLE

    def before(self, dt: float, inp: TickInput, lateness: float = 0.0, bus_ok: bool = True,
               bad_frames: bool = False) -> Decision:
        """Faults and engagement at the start of a tick.  `lateness`: s the tick woke after its
        deadline; `bus_ok`: the bus link is up; `bad_frames`: a mapped message had the codec's
        `bad_limit` bad frames in a row."""
        p = self.params.supervisor
        chain_input = inp.chain
        faults = self._post_faults
        self._post_faults = 0
        state = self.engagement.state
        engaged = state == ACTIVE
        if inp.since_frame > p.bus_timeout and inp.since_frame != math.inf:
            faults |= _BUS_SILENT
        if not bus_ok:
            faults |= _BUS_ERROR
        if bad_frames:
            faults |= _BAD_FRAMES
        if engaged and inp.missing:
            faults |= _STALE
        eps_state = inp.eps_state
        eps_usable = eps_state != eps_state or eps_state in (EPS_READY, EPS_ACTIVE)
        if eps_state == EPS_FAULT:
            faults |= _EPS
        # EPS off or temporarily unavailable while engaged (it timed out a late request, say): it
        # takes no torque, so the torque goes to zero in 3 ticks and the frames go inactive until
        # the EPS is back; the engagement stays (openpilot's temporary steering fault)
        self._eps_away = engaged and not eps_usable and eps_state != EPS_FAULT
        fresh = inp.estimation_ready
        yaw_rate, lat_accel, speed, steer_angle = chain_input[:4]
        missing = inp.missing
        if missing:        # a stale role's stored value is not a measurement: nothing to judge (NaN)
            nan = math.nan
            yaw_rate = nan if "yaw_rate" in missing else yaw_rate
            lat_accel = nan if "lat_accel" in missing else lat_accel
            speed = nan if "speed" in missing else speed
            steer_angle = nan if "steer_angle" in missing else steer_angle
        plausible = self.plausibility.step(dt, yaw_rate, lat_accel, speed, steer_angle)
        if fresh and not plausible.ok:         # missing values make the service not ready, not faulted
            faults |= _IMPLAUSIBLE
        late = lateness > p.overrun_bound
        self._late_run = self._late_run + 1 if late else 0
        if self._late_run >= p.overrun_limit:
            faults |= _OVERRUN
        self._hold = late
        driver = inp.driver_torque
        if driver == driver:
            override = self.override.step(dt, driver).override
        else:                       # stale: a missing input (not ready, or STALE while active), not a hand
            self.override.reset()
            override = False
        self._override = override
        self._fresh = fresh
        ready = fresh and plausible.ok
        t = self.engagement.step(ready, inp.requested if inp.command_fresh else None, not inp.missing and eps_usable, faults, override,
                                 self._torque == 0.0)
        self.latched = self.latched | faults if t.state == FAULT or t.fast else 0
        self.faults = faults
        self._eps = inp.eps_torque
        self._transition = t
        return new_tuple(Decision, (t.mode, t.state == ACTIVE))

    def after(self, dt: float, out: ChainOutput) -> SafetyOutput:
        """The torque to send for the chain's output of this tick."""
        t = self._transition
        post = 0
        health = self.health.step(out.ekf, out.obs)
        if self._fresh and not health.ok:
            post |= _ESTIMATOR
        if t.state == ACTIVE and not out.valid:
            post |= _CHAIN
        self._post_faults = post
        request = out.torque if t.state == ACTIVE else 0.0
        if post:
            later = self.engagement.fault()
            t = later if later.reason else t._replace(fast=later.fast)
            self._transition = t
            self.latched |= post
        away = self._eps_away and t.state == ACTIVE
        allowed = t.state == ACTIVE and not away
        fast = t.fast or away
        gate = self.gate.step(dt, request, self._eps, allowed, fast, self._hold)
        self._torque = gate.torque
        limits = gate.limits | out.limits
        state = t.state
        active = (state == ACTIVE and not away) or (state in (ACTIVE, RAMP_DOWN) and gate.torque != 0.0)
        return new_tuple(SafetyOutput, (gate.torque, active, state, self.faults | post | self.latched, limits,
                                        out.torque, self._override, t.reason, not health.ok))
