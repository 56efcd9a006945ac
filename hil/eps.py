"""The emulated electric power steering: gear mechanics and the EPS control unit.

Mechanics (`SteeringGear`): two inertias at the pinion scale, the pinion side (motor,
column, steering wheel; angle theta_p, what the steering-angle sensor reads) and the rack
side (rack, tie rods, road wheels; angle x_r = steering_ratio * delta), joined by the
gear: a stiff spring with a dead band (backlash) and contact damping.

    J_p*w_p' = tau_motor + tau_driver - b_p*w_p - f_p - T
    J_r*w_r' = T - tau_a - b_r*w_r - f_r
    T = k*dz(theta_p - x_r) + c*(w_p - w_r)   while in contact (dz != 0), 0 in the dead band

Each side has Coulomb friction with stiction (Karnopp: a side at rest stays at rest while
the rest of its torque is below the breakaway torque, and slips with the kinetic friction
otherwise).  The rack stops inelastically at its end stops (travel_deg either way).  With both sides in contact and moving together this is the seed's lumped
model (3.1): J = J_p + J_r, b = b_p + b_r, F = F_p + F_r, which is how the defaults are
derived from lateral_can.models.eps.EpsParams (b/J = 75.415 1/s on both sides).
Friction on the rack side and the gear compliance give the hysteresis between
steering-wheel and road-wheel angle (loop width 2*(backlash/2 + F_r/k) at zero load).

Control unit (`EpsController`): the EPS_STATE machine of a production EPS and the torque
path from the request to the motor torque at the pinion:

    request --gate(state, active flag; ramp-out)--> transport delay --> dead zone
            --> first-order lag --> + active damping (-k_d*w_p) --> saturation
            --> torque-gradient limit --> applied torque (what EPS_TORQUE reports)
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

from lateral_can.models.eps import EpsParams
from lateral_can.numeric import FrozenParams

_LUMPED = EpsParams()
_new = tuple.__new__


def _check(prefix: str, obj: object, positive: tuple[str, ...], nonneg: tuple[str, ...] = ()) -> None:
    for name in positive:
        value = getattr(obj, name)
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{prefix}.{name} must be > 0, got {value!r}")
    for name in nonneg:
        value = getattr(obj, name)
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"{prefix}.{name} must be >= 0, got {value!r}")


@dataclass(frozen=True)
class SteeringParams(FrozenParams):
    """Gear mechanics at the pinion scale; totals default to EpsParams (J, b, F)."""

    inertia: float = _LUMPED.inertia          # kg m^2, J_p + J_r
    rack_inertia_share: float = 0.2           # J_r / J
    damping: float = _LUMPED.damping          # N m s/rad, b_p + b_r (split like J: same b/J)
    friction: float = _LUMPED.friction        # N m, kinetic Coulomb F_p + F_r
    rack_friction_share: float = 0.3          # F_r / F
    breakaway_ratio: float = 1.3              # static / kinetic friction (> 1: stiction)
    backlash_deg: float = 0.5                 # deg at the steering wheel, full dead band width
    gear_stiffness: float = 600.0             # N m/rad, k (torsion bar, gear, tie rods)
    gear_damping: float = 1.0                 # N m s/rad, c (contact damping, zeta about 0.23)
    travel_deg: float = 540.0                 # deg at the steering wheel: the rack's end stops

    def __post_init__(self) -> None:
        _check("steering", self, ("inertia", "damping", "gear_stiffness"),
               ("friction", "backlash_deg", "gear_damping"))
        if not (math.isfinite(self.travel_deg) and self.travel_deg > self.backlash_deg):
            raise ValueError(f"steering.travel_deg must be > backlash_deg, got {self.travel_deg!r}")
        for name in ("rack_inertia_share", "rack_friction_share"):
            value = getattr(self, name)
            if not (0.0 < value < 1.0):
                raise ValueError(f"steering.{name} must be in (0, 1), got {value!r}")
        if not (math.isfinite(self.breakaway_ratio) and self.breakaway_ratio >= 1.0):
            raise ValueError(f"steering.breakaway_ratio must be >= 1, got {self.breakaway_ratio!r}")

    @classmethod
    def from_lumped(cls, eps: EpsParams, **overrides: float) -> "SteeringParams":
        """The mechanics whose rigid motion is the lumped model `eps` (3.1)."""
        return cls(inertia=eps.inertia, damping=eps.damping, friction=eps.friction, **overrides)

    def lumped(self, step: float) -> tuple[float, float, float]:
        """(J, b, F) of (3.1) as the sampled pinion angle and reported pinion torque show them
        at low frequency (what `lateral-can identify` recovers from a hoist sweep, docs/emulator.md):

            J_eq = J - b_r^2/k - b*h/2,   b_eq = b,   F_eq = F

        -b_r^2/k: the rack seen through the gear spring, Z_r/(1 + Z_r/k) with Z_r = J_r s^2 + b_r s,
        whose s^2 term is J_r - b_r^2/k (the rack damping's share b_r = b*J_r/J).  -b*h/2: the
        torque of a plant step acts over the step before the sample that reports it, half a step
        (h) ahead of the angle it moves, and b*theta'(t - h/2) = b*theta' - (b*h/2)*theta''.
        Backlash and stiction act only at reversals and at rest, which the identification skips."""
        br = self.damping * self.rack_inertia_share
        return self.inertia - br * br / self.gear_stiffness - 0.5 * step * self.damping, self.damping, self.friction

    @property
    def backlash(self) -> float:
        """Half the dead band, rad at the pinion."""
        return 0.5 * math.radians(self.backlash_deg)


class GearState(NamedTuple):
    theta: float        # rad, pinion (steering-wheel) angle
    rate: float         # rad/s, pinion rate
    rack: float         # rad, rack side at the pinion scale (= steering_ratio * delta)
    rack_rate: float    # rad/s
    gear_torque: float  # N m, T transmitted pinion -> rack


class SteeringGear:
    """Semi-implicit Euler at a fixed step (1 kHz): stable for the gear mode
    (sqrt(k/mu)*h = 0.27 at the defaults) and exact at rest (stiction holds rate == 0)."""

    def __init__(self, params: SteeringParams = SteeringParams()) -> None:
        self.params = params
        p = params
        jr = p.inertia * p.rack_inertia_share
        jp = p.inertia - jr
        br = p.damping * p.rack_inertia_share
        fr = p.friction * p.rack_friction_share
        fp = p.friction - fr
        self._k = (1.0 / jp, p.damping - br, fp, fp * p.breakaway_ratio,
                   1.0 / jr, br, fr, fr * p.breakaway_ratio,
                   p.backlash, p.gear_stiffness, p.gear_damping, math.radians(p.travel_deg))
        self.reset()

    def reset(self, theta: float = 0.0, rate: float = 0.0) -> None:
        """Both sides at `theta`, centred in the dead band."""
        self.theta = self.rack = theta
        self.rate = self.rack_rate = rate

    def step(self, h: float, tau_pinion: float, tau_load: float) -> GearState:
        """Advance by h with the pinion torque (motor + driver) and the rack load (aligning moment)."""
        ijp, bp, fkp, fsp, ijr, br, fkr, fsr, gap, k, c, stop = self._k
        theta, w, x, wr = self.theta, self.rate, self.rack, self.rack_rate
        d = theta - x
        if d > gap:
            gear = k * (d - gap) + c * (w - wr)
            if gear < 0.0:
                gear = 0.0
        elif d < -gap:
            gear = k * (d + gap) + c * (w - wr)
            if gear > 0.0:
                gear = 0.0
        else:
            gear = 0.0
        w = _karnopp(w, tau_pinion - bp * w - gear, fkp, fsp, h * ijp)
        wr = _karnopp(wr, gear - tau_load - br * wr, fkr, fsr, h * ijr)
        x += h * wr
        if x > stop:
            x, wr = stop, 0.0
        elif x < -stop:
            x, wr = -stop, 0.0
        self.theta, self.rate = theta + h * w, w
        self.rack, self.rack_rate = x, wr
        return _new(GearState, (self.theta, w, self.rack, wr, gear))


def _karnopp(w: float, net: float, fk: float, fs: float, h_over_j: float) -> float:
    """New rate of a body with Coulomb friction and stiction; `net` is every other torque.

    At rest it stays at rest while |net| <= fs; moving, kinetic friction fk opposes the
    rate, and a rate that would change sign within the step stops at exactly zero (the
    next step decides between sticking and slipping), so nothing chatters at 1 kHz."""
    if w == 0.0:
        if net > fs:
            return h_over_j * (net - fk)
        if net < -fs:
            return h_over_j * (net + fk)
        return 0.0
    new = w + h_over_j * (net - fk if w > 0.0 else net + fk)
    return new if new * w > 0.0 else 0.0


class EpsState(enum.IntEnum):
    """EPS_STATE as the DBC carries it."""

    OFF = 0
    READY = 1
    ACTIVE = 2
    FAULT = 3
    TEMPORARILY_UNAVAILABLE = 4


@dataclass(frozen=True)
class EpsControllerParams(FrozenParams):
    """The EPS control unit: what the car maker hard-codes (seed 4.2.5)."""

    torque_limit: float = _LUMPED.torque_limit  # N m at the pinion (about 1.5 N m motor torque)
    gradient_limit: float = 500.0     # N m/s, on the applied torque
    delay: float = 0.010              # s, transport delay of the request (whole steps, at least one)
    lag: float = 0.020                # s, time constant of the torque controller
    dead_zone: float = 0.1            # N m: requests below it give no torque (above: minus it)
    active_damping: float = 0.2       # N m s/rad, k_d of the -k_d*w_p torque the EPS adds
    ramp_out_rate: float = 50.0       # N m/s, the target's ramp to zero when the request stops
    request_period: float = 0.010     # s, expected period of the torque request
    timeout_periods: float = 3.0      # requests older than this many periods: timed out
    recovery_time: float = 0.5        # s, least time in TEMPORARILY_UNAVAILABLE
    startup_time: float = 0.05        # s, OFF after power-up, then READY

    def __post_init__(self) -> None:
        _check("eps_ecu", self, ("torque_limit", "gradient_limit", "ramp_out_rate", "request_period",
                                 "timeout_periods"),
               ("delay", "lag", "dead_zone", "active_damping", "recovery_time", "startup_time"))

    @property
    def timeout(self) -> float:
        return self.timeout_periods * self.request_period


class EcuOutput(NamedTuple):
    torque: float       # N m, applied at the pinion (what EPS_TORQUE reports)
    state: EpsState
    target: float       # N m, the gated request before delay and lag


_OFF, _READY, _ACTIVE, _FAULT, _TEMP = (EpsState.OFF, EpsState.READY, EpsState.ACTIVE, EpsState.FAULT,
                                       EpsState.TEMPORARILY_UNAVAILABLE)


class EpsController:
    """State machine and torque path, stepped at the plant rate h (fixed after the first step).

    READY -> ACTIVE on a fresh request with the active flag; ACTIVE -> READY when the flag
    clears; ACTIVE -> TEMPORARILY_UNAVAILABLE when no request arrived for timeout_periods
    periods; from there -> READY after recovery_time once fresh requests arrive with the
    flag cleared (a new engagement needs a new rising edge of the flag).  A non-finite
    request latches FAULT until reset().  The request is applied only in ACTIVE with the
    flag set; otherwise the target ramps to zero at ramp_out_rate.  Active damping acts
    while the EPS is powered (READY, ACTIVE, TEMPORARILY_UNAVAILABLE)."""

    def __init__(self, params: EpsControllerParams = EpsControllerParams()) -> None:
        self.params = params
        self._h = -1.0
        self.reset()

    def reset(self) -> None:
        self.state = _OFF
        self.target = 0.0
        self.lagged = 0.0
        self.torque = 0.0
        self._since = 0.0
        self._line: list[float] = []
        self._i = 0

    def _setup(self, h: float) -> None:
        p = self.params
        self._h = h
        self._line = [0.0] * max(1, int(round(p.delay / h)))
        self._i = 0
        self._alpha = 1.0 - math.exp(-h / p.lag) if p.lag > 0.0 else 1.0
        self._k = (p.timeout, p.ramp_out_rate * h, p.dead_zone, p.active_damping, p.torque_limit,
                   p.gradient_limit * h, p.startup_time, p.recovery_time)

    def _transition(self, t: float, request: float, active: bool, request_time: float) -> EpsState:
        timeout, _, _, _, _, _, startup, recovery = self._k
        state = self.state
        if state == _FAULT:
            return state
        if not math.isfinite(request):
            return _FAULT
        fresh = t - request_time <= timeout
        if state == _ACTIVE:
            if not fresh:
                self._since = t
                return _TEMP
            return state if active else _READY
        if state == _READY:
            return _ACTIVE if (active and fresh) else state
        if state == _TEMP:
            return _READY if (t - self._since >= recovery and fresh and not active) else state
        return _READY if t >= startup else state

    def step(self, h: float, t: float, request: float, active: bool, request_time: float,
             pinion_rate: float) -> EcuOutput:
        """Advance to t + h with the request in effect at t (received at request_time).
        A step that is not positive and finite changes nothing."""
        if h != self._h:
            if not (h > 0.0 and math.isfinite(h)):
                return _new(EcuOutput, (self.torque, self.state, self.target))
            self._setup(h)
        timeout, ramp, dz, kd, limit, grad, _, _ = self._k
        state = self.state
        if state is _ACTIVE and t - request_time <= timeout and request - request == 0.0:
            if not active:                  # engaged, fresh and finite: only the flag matters
                state = self.state = _READY
        else:
            state = self.state = self._transition(t, request, active, request_time)
        target = self.target
        if state == _ACTIVE and active:
            target = request
        elif target > ramp:
            target -= ramp
        elif target < -ramp:
            target += ramp
        else:
            target = 0.0
        self.target = target
        line, i = self._line, self._i
        delayed = line[i]
        line[i] = target
        self._i = i + 1 if i + 1 < len(line) else 0
        if delayed > dz:
            delayed -= dz
        elif delayed < -dz:
            delayed += dz
        else:
            delayed = 0.0
        lagged = self.lagged = self.lagged + self._alpha * (delayed - self.lagged)
        if state == _OFF or state == _FAULT:
            command = 0.0
        else:
            command = lagged - kd * pinion_rate
            command = limit if command > limit else (-limit if command < -limit else command)
        torque = self.torque
        change = command - torque
        torque += grad if change > grad else (-grad if change < -grad else change)
        self.torque = torque
        return _new(EcuOutput, (torque, state, target))
