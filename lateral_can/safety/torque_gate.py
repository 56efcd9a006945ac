"""The torque gate: the last block between the chain's torque request and the bus.

It gives every tick the pinion torque nearest to the request that satisfies all of
the limits comma.ai's panda enforces on a torque-steering car
(opendbc/safety/lateral.h: ``steer_torque_cmd_checks`` with the motor-torque
``dist_to_meas_check``, ``rt_torque_rate_limit_check`` and the global max check),
and says which limit cut it (the ``Limit`` bit of the tightest bound the torque was
cut to; ties name the first of rate, max, measured, real time) together with the request.
panda *rejects* a frame that breaks a limit; the gate *shapes* the request so that
no frame it sends would be rejected.

Limits, with L the torque sent at the previous tick, A the torque at the start of
the current real-time window, m_min/m_max the extremes of the last ``meas_samples``
measured EPS torques, u = rate_up*h and d = rate_down*h, h = min(dt, max_dt):

    max        |T| <= max_torque
    rate       magnitude rising by <= u, falling by <= d; crossing zero takes the
               time |L|/d of the tick to reach 0 and the rest at the up-rate,
               so |T| <= u*(1 - |L|/d) on the other side (panda allows u there)
    measured   T <= max(L - d, max(m_max, 0) + max_torque_error)
               T >= min(L + d, min(m_min, 0) - max_torque_error)
               (beyond the measured torque the command must come back by d a tick)
    real time  min(A, 0) - max_rt_delta <= T <= max(A, 0) + max_rt_delta; the window
               restarts at the torque sent at the first tick >= rt_window after its start

Not allowed: the torque ramps to zero by d a tick (``Limit.RAMP_DOWN``); with
``fault_ramp`` it ramps by max(d, |T_fault|/fault_ramp_ticks), so it is zero at the
``fault_ramp_ticks``-th tick of the fault whatever dt says.  Once zero, the windows
reset (panda zeroes desired_torque_last and rt_torque_last).  ``hold`` (a late tick)
makes the previous torque the request (``Limit.OVERRUN_HOLD``); it still obeys the
measured-torque limit.  Bad input: a non-finite request counts as 0 (ramped down,
``Limit.RAMP_DOWN``); a non-finite measured torque counts as 0 (so the command is
held within max_torque_error of zero); dt <= 0 or non-finite holds the previous torque
and changes no window.  Each of them gives ``valid=False``.

Defaults (pinion N m; panda's numbers are EPS counts per 10 ms frame, compared here
as fractions of each car's maximum):
- max_torque 42 N m: the EPS's pinion limit (seed 4.2.5, DESIGN.md).
- rate_up 1000 N m/s (10 N m a tick, 0 -> 42 N m in 5 ticks), rate_down 2000 N m/s.
  Toyota (15 up / 25 down of 1500 at 100 Hz) scales to 42 / 70 N m/s, Hyundai
  (3 / 7 of 384) to 33 / 77 N m/s: about 1 s to full torque, right for openpilot's
  smooth lane centring.  Our angle controllers (SMC reaching phase, seed 4.2.5; an 18 deg
  step settles in < 200 ms on the car) ask for 35-42 N m in one tick: the gate turns
  that into a 50 ms ramp, faster than the EPS's own rise, slower than a step.
- max_rt_delta 312.5 N m = 1.25 * rate_up * rt_window (panda's Toyota: 450 = 1.2 *
  15 * 25 frames).  With honest dt the rate limit already bounds a window's change
  (and at these rates the bound exceeds 2 * max_torque), so this limit binds only with
  slower rate limits; it stays as panda's independent second check.
- max_torque_error 10 N m (Toyota: 350 of 1500, 23 %, = 9.8 N m), meas_samples 6
  (panda's MAX_SAMPLE_VALS).
- max_dt 0.02 s: a late tick may not take a bigger rate step than two nominal ticks.
- fault_ramp_ticks 3 (the lead's decision: a fault zeroes torque within 3 ticks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Sequence
from typing import NamedTuple

from ..numeric import new_tuple
from .flags import Limit

_INF = math.inf
_isfinite = math.isfinite
_WINDOW_TOL = 1e-9   # s: a window of exactly rt_window counts as elapsed despite summed-dt rounding
_CHECK_TOL = 1e-9    # N m, relative to the torque scale: rounding slack of the checker

_MAX = int(Limit.TORQUE_MAX)
_UP = int(Limit.TORQUE_RATE_UP)
_DOWN = int(Limit.TORQUE_RATE_DOWN)
_RT = int(Limit.TORQUE_RT)
_MEAS = int(Limit.TORQUE_MEASURED)
_HOLD = int(Limit.OVERRUN_HOLD)
_RAMP = int(Limit.RAMP_DOWN)


@dataclass(frozen=True)
class TorqueLimits:
    max_torque: float = 42.0          # N m, |T| bound
    rate_up: float = 1000.0           # N m/s, magnitude rising
    rate_down: float = 2000.0         # N m/s, magnitude falling (and the ramp when not allowed)
    max_rt_delta: float = 312.5       # N m, change from the window's start torque
    rt_window: float = 0.25           # s, real-time window (panda's MAX_RT_INTERVAL)
    max_torque_error: float = 10.0    # N m, command beyond the measured EPS torque
    meas_samples: int = 6             # measured torques whose min/max bound the command
    max_dt: float = 0.02              # s, largest dt a rate step may use
    fault_ramp_ticks: int = 3         # ticks from any torque to zero on a fault

    def __post_init__(self) -> None:
        for name in ("max_torque", "rate_up", "rate_down", "max_rt_delta", "rt_window",
                     "max_torque_error", "max_dt"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 < value < _INF):
                raise ValueError(f"safety.{name} must be > 0 and finite, got {value!r}")
        for name in ("meas_samples", "fault_ramp_ticks"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"safety.{name} must be an integer >= 1, got {value!r}")


class GateOutput(NamedTuple):
    torque: float      # N m, the torque to send
    limits: int        # Limit bits that changed the request this tick
    request: float     # N m, the request as given (what was cut, when limits != 0)
    valid: bool        # False when request, measured torque or dt was unusable


def _toward_zero(value: float, step: float) -> float:
    if value > step:
        return value - step
    if value < -step:
        return value + step
    return 0.0


class TorqueGate:
    """Shapes the torque request to panda's torque-steering limits; see the module docstring."""

    def __init__(self, limits: TorqueLimits = TorqueLimits()) -> None:
        self.limits = limits
        self._max = float(limits.max_torque)
        self._up = float(limits.rate_up)
        self._down = float(limits.rate_down)
        self._ratio = limits.rate_up / limits.rate_down
        self._rt = float(limits.max_rt_delta)
        self._window = limits.rt_window - _WINDOW_TOL
        self._err = float(limits.max_torque_error)
        self._max_dt = float(limits.max_dt)
        self._n = limits.meas_samples
        self._fault_ticks = limits.fault_ramp_ticks
        self.reset()

    def reset(self) -> None:
        self._last = 0.0          # torque sent at the previous tick
        self._anchor = 0.0        # torque at the start of the real-time window
        self._elapsed = 0.0       # s since the window started
        self._ring = [0.0] * self._n
        self._ri = 0
        self._fault_left = 0      # ticks of the fault ramp still to go (0: no fault ramp)

    def step(self, dt: float, request: float, measured: float, allowed: bool,
             fault_ramp: bool = False, hold: bool = False) -> GateOutput:
        last = self._last
        dt_ok = 0.0 < dt < _INF
        req_ok = _isfinite(request)
        meas_ok = _isfinite(measured)
        valid = dt_ok and req_ok and meas_ok
        bits = 0 if req_ok else _RAMP
        if not allowed:
            return self._ramp(dt, dt_ok, request, measured if meas_ok else 0.0, fault_ramp, bits, valid)
        self._fault_left = 0
        if not dt_ok:
            return new_tuple(GateOutput, (last, bits | _HOLD, request, False))
        ring = self._ring
        ring[self._ri] = measured if meas_ok else 0.0
        self._ri = (self._ri + 1) % self._n
        h = dt if dt < self._max_dt else self._max_dt
        up = self._up * h
        down = self._down * h
        if hold:
            torque = last
            bits |= _HOLD
        else:
            torque = request if req_ok else 0.0
        if last >= 0.0:
            hi = last + up
            hi_bit = _UP
            if last >= down:
                lo = last - down
                lo_bit = _DOWN
            else:
                lo = (last - down) * self._ratio
                lo_bit = _UP
        else:
            lo = last - up
            lo_bit = _UP
            if last <= -down:
                hi = last + down
                hi_bit = _DOWN
            else:
                hi = (last + down) * self._ratio
                hi_bit = _UP
        m = self._max
        if hi > m:
            hi = m
            hi_bit = _MAX
        if lo < -m:
            lo = -m
            lo_bit = _MAX
        m_max = max(ring)
        m_min = min(ring)
        bound = (m_max if m_max > 0.0 else 0.0) + self._err
        if last - down > bound:
            bound = last - down
        if bound < hi:
            hi = bound
            hi_bit = _MEAS
        bound = (m_min if m_min < 0.0 else 0.0) - self._err
        if last + down < bound:
            bound = last + down
        if bound > lo:
            lo = bound
            lo_bit = _MEAS
        anchor = self._anchor
        bound = (anchor if anchor > 0.0 else 0.0) + self._rt
        if bound < hi:
            hi = bound
            hi_bit = _RT
        bound = (anchor if anchor < 0.0 else 0.0) - self._rt
        if bound > lo:
            lo = bound
            lo_bit = _RT
        if torque > hi:
            torque = hi
            bits |= hi_bit
        elif torque < lo:
            torque = lo
            bits |= lo_bit
        self._advance(dt, torque)
        return new_tuple(GateOutput, (torque, bits, request, valid))

    def _ramp(self, dt: float, dt_ok: bool, request: float, measured: float, fault_ramp: bool,
              bits: int, valid: bool) -> GateOutput:
        last = self._last
        down = self._down * (dt if dt < self._max_dt else self._max_dt) if dt_ok else 0.0
        if fault_ramp and self._fault_left == 0:
            self._fault_left = self._fault_ticks
            self._fault_step = abs(last) / self._fault_ticks     # N m a tick
        if self._fault_left:
            self._fault_left -= 1
            step = down if down > self._fault_step else self._fault_step
            torque = _toward_zero(last, step) if self._fault_left else 0.0
        elif dt_ok:
            torque = _toward_zero(last, down)
        else:
            torque = last
            bits |= _HOLD
        if last != 0.0 or request != 0.0:
            bits |= _RAMP
        if dt_ok:
            self._ring[self._ri] = measured
            self._ri = (self._ri + 1) % self._n
            self._advance(dt, torque)
        if torque == 0.0:
            self._last = self._anchor = self._elapsed = 0.0
            self._fault_left = 0
        else:
            self._last = torque
        return new_tuple(GateOutput, (torque, bits, request, valid))

    def _advance(self, dt: float, torque: float) -> None:
        self._last = torque
        elapsed = self._elapsed + dt
        if elapsed >= self._window:
            self._anchor = torque
            elapsed = 0.0
        self._elapsed = elapsed


class Tick(NamedTuple):
    """One call of TorqueGate.step, as the checker replays it."""

    dt: float
    request: float
    measured: float
    allowed: bool
    fault_ramp: bool = False
    hold: bool = False


class CheckState(NamedTuple):
    """What the checker remembers between ticks (derived from the sent torques only)."""

    last: float = 0.0
    anchor: float = 0.0
    elapsed: float = 0.0
    measured: tuple[float, ...] = ()
    fault_torque: float = 0.0     # |torque| when the fault ramp started
    fault_ticks: int = 0          # ticks of the fault ramp so far, 0 when none


def check_tick(limits: TorqueLimits, state: CheckState, tick: Tick,
               torque: float) -> tuple[list[str], CheckState]:
    """The checks a sent ``torque`` must pass at ``tick``, panda style: the names that failed
    and the state for the next tick.  Written from the limits' definitions, independently
    of TorqueGate's shaping, so that tests can judge the gate's output with it."""
    failed: list[str] = []
    last, anchor, elapsed, measured, fault_torque, fault_ticks = state
    if not measured:
        measured = (0.0,) * limits.meas_samples
    dt = tick.dt
    dt_ok = math.isfinite(dt) and dt > 0.0
    h = min(dt, limits.max_dt) if dt_ok else 0.0
    up, down = limits.rate_up * h, limits.rate_down * h
    tol = _CHECK_TOL * (1.0 + limits.max_torque)
    if not math.isfinite(torque):
        return ["finite"], state
    if abs(torque) > limits.max_torque + tol:
        failed.append("max")
    if dt_ok:
        sample = tick.measured if math.isfinite(tick.measured) else 0.0
        measured = measured[1:] + (sample,)
    if not tick.allowed:
        if fault_ticks == 0 and tick.fault_ramp:
            fault_torque = abs(last)
        if torque * last < 0.0 or abs(torque) > abs(last):
            failed.append("not_allowed")
        if fault_ticks or tick.fault_ramp:
            fault_ticks += 1
            step = max(down, fault_torque / limits.fault_ramp_ticks)
            expected = 0.0 if fault_ticks >= limits.fault_ramp_ticks else max(abs(last) - step, 0.0)
            if abs(abs(torque) - expected) > tol:
                failed.append("fault_ramp")
        elif abs(abs(torque) - max(abs(last) - down, 0.0)) > tol:      # down is 0 for a bad dt: a hold
            failed.append("ramp_down")
    else:
        fault_ticks = 0
        if not dt_ok:
            if torque != last:
                failed.append("bad_dt")
            return failed, CheckState(last, anchor, elapsed, measured)
        if tick.hold and (torque * last < 0.0 or abs(torque) > abs(last)):
            failed.append("hold")
        if torque * last < 0.0:
            if abs(last) / down + abs(torque) / up > 1.0 + tol:
                failed.append("cross_zero")
        elif abs(torque) > abs(last) + up + tol:
            failed.append("rate_up")
        elif abs(torque) < abs(last) - down - tol:
            failed.append("rate_down")
        bound = max(max(measured), 0.0) + limits.max_torque_error
        if torque > max(last - down, bound) + tol:
            failed.append("measured")
        bound = min(min(measured), 0.0) - limits.max_torque_error
        if torque < min(last + down, bound) - tol:
            failed.append("measured")
        if not (min(anchor, 0.0) - limits.max_rt_delta - tol <= torque
                <= max(anchor, 0.0) + limits.max_rt_delta + tol):
            failed.append("rt")
    if dt_ok:
        elapsed += dt
        if elapsed >= limits.rt_window - _WINDOW_TOL:
            anchor, elapsed = torque, 0.0
    if not tick.allowed and torque == 0.0:
        return failed, CheckState(measured=measured)
    return failed, CheckState(torque, anchor, elapsed, measured, fault_torque, fault_ticks)


def violations(limits: TorqueLimits, ticks: Sequence[Tick],
               torques: Sequence[float]) -> list[tuple[int, str]]:
    """Replay ``check_tick`` over a sent sequence: (tick index, check name) for every failure."""
    state = CheckState()
    found: list[tuple[int, str]] = []
    for i, (tick, torque) in enumerate(zip(ticks, torques, strict=True)):
        failed, state = check_tick(limits, state, tick, torque)
        found.extend((i, name) for name in failed)
    return found
