"""Signal plausibility: is each decoded sensor value one a road car can produce?

Per tick, from the decoded SI values (ISO 8855 signs) of the yaw rate, lateral
acceleration, speed, steering-wheel angle and, optionally, the EPS and driver torques,
each role is judged plausible or not, with a reason (docs/safety.md):

- NONFINITE: NaN/inf (the codec stores no such value, so for the four required roles it
  means "not received yet / stale").  It marks the role implausible for that tick only
  and leaves the checks' state alone, so a role that comes back is judged at once.  The
  torques are optional: NaN there means absent and is not a fault.
- RANGE: outside the physical bound of the role (the codec already drops values
  outside the DBC range; these are what a road car can do).
- RATE: a change no vehicle produces: |x - x_prev| > rate_max * (time since x_prev was
  received) + jump, x_prev being the last distinct value (so messages slower than the
  tick and late frames are not jumps).
- STUCK: the yaw rate or the lateral acceleration unchanged to the bit for stuck_time
  while the car moves (stuck_speed) and the steering model's yaw rate moves by
  stuck_excitation: then they must change.  A quantised sensor that is constant at
  standstill or straight ahead is not stuck.  A held steering wheel is legitimate (in a
  long curve, after a step), so a stuck steering angle is left to the voting, which finds
  it as soon as the car turns without it.
- INCONSISTENT: two-out-of-three voting over three yaw-rate estimates, all low-passed
  (filter_tau): the measured r, r_a = a_y/(v*(1 + g*k)) (k the body's roll gradient,
  VehicleParams.lat_accel_gain) and the steering model's steady-state
  r_d = v*kappa_ss, where theta/steering_ratio = (L + K_us*v^2)*kappa_ss is
  models.vehicle.steady_state's relation (5.34) (L from VehicleParams, K_us its steer_gradient():
  the tyres' with the steering's compliance).  A road
  bank makes a_y read g*sin(bank) less than v*r at steady state and the steering follow
  the tire force, so the pairs differ by b = g*sin(bank)/v times 1 (r, r_a), u (r, r_d)
  and 1 - u (r_a, r_d), u = K_us*v^2/(L + K_us*v^2); each pair's tolerance is
      tol_abs + tol_rel * max(|x_i|, |x_j|) + share * bank_accel / v.
  A role is inconsistent when both pairs it is in disagree and the third agrees.  Only
  roles without a signal fault vote, and only above check_speed.

Debounce: each role gathers evidence, +dt per bad tick and -dt per good tick, capped at
its threshold (t_on for the signal checks, t_on_inconsistent for the voting).  The flag
sets when the evidence reaches the threshold (a single glitch does not; a signal bad in
more than half the ticks does), and clears after t_off of continuously good ticks.  The
reason is the one that set the flag.

Pure, plain floats; about 6-8 us a step on an idle core (measured under load: see the doc).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields
from typing import NamedTuple

from lateral_can.models.vehicle import VehicleParams
from lateral_can.numeric import FrozenParams, new_tuple

__all__ = [
    "PAIR_LAT_STEER",
    "PAIR_YAW_LAT",
    "PAIR_YAW_STEER",
    "Plausibility",
    "PlausibilityMonitor",
    "PlausibilityParams",
    "REQUIRED",
    "ROLES",
    "Reason",
    "role_reason",
]

ROLES = ("yaw_rate", "lat_accel", "speed", "steer_angle", "eps_torque", "driver_torque")
REQUIRED = ROLES[:4]
_REASON_BITS = 3

PAIR_YAW_LAT = 1      # r vs a_y/v disagree
PAIR_YAW_STEER = 2    # r vs the steering model disagree
PAIR_LAT_STEER = 4    # a_y/v vs the steering model disagree


class Reason(enum.IntEnum):
    NONE = 0
    NONFINITE = 1
    RANGE = 2
    RATE = 3
    STUCK = 4
    INCONSISTENT = 5


_REASONS = tuple(Reason)


class Plausibility(NamedTuple):
    """One tick's verdict.  Role fields: True = plausible."""

    valid: bool            # False: bad dt, the previous verdict repeated
    ok: bool               # no role implausible
    mask: int              # bit i set: ROLES[i] implausible
    role: str | None       # the first implausible role in ROLES order
    reason: Reason         # its reason (NONE when ok)
    reasons: int           # Reason of ROLES[i] in bits 3i..3i+2 (role_reason)
    pairs: int             # PAIR_* bits of the pairs that disagree at this tick
    yaw_rate: bool
    lat_accel: bool
    speed: bool
    steer_angle: bool
    eps_torque: bool
    driver_torque: bool


def role_reason(result: Plausibility, role: str) -> Reason:
    """The reason a role is implausible in ``result`` (NONE if it is plausible)."""
    return _REASONS[(result.reasons >> (_REASON_BITS * ROLES.index(role))) & 7]


@dataclass(frozen=True)
class PlausibilityParams(FrozenParams):
    """Physical bounds, rate limits, stuck and consistency settings, debounce times.

    Defaults: a road car (|psi'| <= 2 rad/s, |a_y| <= 15 m/s^2 = 1.5 g, reverse down to
    -10 m/s, 70 m/s = 252 km/h, 600 deg of steering wheel each way), with rate limits
    several times what one does (yaw acceleration 10 rad/s^2, lateral jerk 300 m/s^3,
    20 m/s^2 = 2 g of speed change, 25 rad/s = 1400 deg/s at the steering wheel) and a
    jump allowance of a few quanta and noise sigmas of real sensors.  The bank allowance
    of 1.5 m/s^2 covers public roads (superelevation up to 8-10 %, crown, body roll); on a
    banked test track set it to g*sin(largest bank) (a bank beyond it reads as an a_y
    offset: the two are indistinguishable to these three signals).
    Justification: docs/safety.md.
    """

    yaw_rate_max: float = 2.0           # rad/s
    lat_accel_max: float = 15.0         # m/s^2
    speed_min: float = -10.0            # m/s (reverse)
    speed_max: float = 70.0             # m/s
    steer_angle_max: float = 10.5       # rad at the steering wheel (600 deg)
    eps_torque_max: float = 100.0       # N m pinion
    driver_torque_max: float = 50.0     # N m
    yaw_accel_max: float = 10.0         # rad/s^2
    lat_jerk_max: float = 300.0         # m/s^3
    speed_accel_max: float = 20.0       # m/s^2
    steer_rate_max: float = 25.0        # rad/s
    yaw_rate_jump: float = 0.05         # rad/s
    lat_accel_jump: float = 1.0         # m/s^2
    speed_jump: float = 0.5             # m/s
    steer_angle_jump: float = 0.05      # rad
    stuck_time: float = 1.0             # s unchanged to the bit
    stuck_speed: float = 5.0            # m/s: below it nothing is stuck
    stuck_excitation: float = 0.02      # rad/s: movement of the other signals that must show
    check_speed: float = 5.0            # m/s: below it no consistency voting
    filter_tau: float = 0.3             # s, low-pass of the voted signals
    tol_abs: float = 0.03               # rad/s
    tol_rel: float = 0.3                # of the larger yaw-rate estimate
    bank_accel: float = 1.5             # m/s^2, g*sin(largest bank): 9 deg
    t_on: float = 0.1                   # s of net bad ticks (signal checks)
    t_on_inconsistent: float = 0.5      # s of net bad ticks (voting)
    t_off: float = 1.0                  # s of good ticks to clear a flag

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "speed_min":
                if not math.isfinite(value):
                    raise ValueError(f"plausibility.speed_min must be finite, got {value!r}")
            elif not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"plausibility.{f.name} must be > 0, got {value!r}")
        if not self.speed_min < self.speed_max:
            raise ValueError("plausibility.speed_min must be < speed_max")


class PlausibilityMonitor:
    """Per-role plausibility of the sensor values, one step per tick (see the module doc)."""

    def __init__(self, params: PlausibilityParams = PlausibilityParams(),
                 vehicle: VehicleParams = VehicleParams()) -> None:
        self.params = params
        self.vehicle = vehicle
        p = params
        self._wheelbase = vehicle.wheelbase
        self._k_us = vehicle.steer_gradient()
        self._ratio = vehicle.steering_ratio
        self._untilt = 1.0 / vehicle.lat_accel_gain    # a_y of the tyres: the body's roll taken out of the reading
        self._bounds = ((-p.yaw_rate_max, p.yaw_rate_max, p.yaw_accel_max, p.yaw_rate_jump),
                        (-p.lat_accel_max, p.lat_accel_max, p.lat_jerk_max, p.lat_accel_jump),
                        (p.speed_min, p.speed_max, p.speed_accel_max, p.speed_jump),
                        (-p.steer_angle_max, p.steer_angle_max, p.steer_rate_max, p.steer_angle_jump))
        self._t_on = p.t_on - 1e-9                  # (a sum of dt may fall short by rounding)
        self._t_on_c = p.t_on_inconsistent - 1e-9
        self._t_off = p.t_off - 1e-9
        self._dt = math.nan
        self._alpha = 0.0
        self.reset()

    def reset(self) -> None:
        nan = math.nan
        self._last = [nan] * 4        # last distinct in-range value
        self._since = [0.0] * 4       # s since it was received
        self._held = [0.0] * 4        # s unchanged (stuck timer)
        self._lo = [nan] * 2          # excitation of the yaw rate / lat accel hold: min, max
        self._hi = [nan] * 2
        self._ev = [0.0] * 6          # evidence of the signal checks (s), while not flagged
        self._evc = [0.0] * 6         # evidence of the voting (s), while not flagged
        self._good = [0.0] * 6        # s continuously good, while flagged
        self._flag = [False] * 6
        self._why = [0] * 6
        self._r_f = self._a_f = self._rd_f = math.nan
        self._result = self._verdict(False, 1, 1, 1, 1, 0, 0, 0)
        self._key: tuple[int, ...] | None = None     # the reasons and pairs _result was made of

    @property
    def verdict(self) -> Plausibility:
        """The last tick's verdict (what step() returned for a valid dt)."""
        return self._result

    def _signal(self, i: int, x: float, dt: float) -> int:
        """RANGE / RATE code of a finite value (0: fine); tracks the last value and the hold."""
        lo, hi, rate, jump = self._bounds[i]
        since = self._since[i] + dt
        if not lo <= x <= hi:
            self._since[i] = since
            self._held[i] = 0.0
            return 2
        last = self._last[i]
        if x == last:
            self._since[i] = since
            self._held[i] += dt
            return 0
        self._last[i] = x
        self._since[i] = 0.0
        self._held[i] = 0.0
        return 3 if abs(x - last) > rate * since + jump else 0

    def _excited(self, i: int, e: float) -> bool:
        """Track the excitation e (NaN: not available) over role i's hold; True when it moved enough."""
        lo = self._lo[i]
        if self._held[i] == 0.0 or e != e or lo != lo:
            self._lo[i] = self._hi[i] = e
            return False
        if e < lo:
            self._lo[i] = e
        elif e > self._hi[i]:
            self._hi[i] = e
        return self._hi[i] - self._lo[i] >= self.params.stuck_excitation

    def _latch(self, i: int, code: int, cons: bool, dt: float) -> int:
        """Debounce role i's instant signal code and voting verdict; the latched reason, 0 if none."""
        if self._flag[i]:
            if code or cons:
                self._good[i] = 0.0
                return self._why[i]
            good = self._good[i] + dt
            if good < self._t_off:
                self._good[i] = good
                return self._why[i]
            self._flag[i] = False
            self._why[i] = 0
            return 0
        e = self._ev[i]
        if code:
            e += dt
            if e >= self._t_on:
                return self._set(i, code)
            self._ev[i] = e
        elif e:
            self._ev[i] = e - dt if e > dt else 0.0
        e = self._evc[i]
        if cons:
            e += dt
            if e >= self._t_on_c:
                return self._set(i, 5)
            self._evc[i] = e
        elif e:
            self._evc[i] = e - dt if e > dt else 0.0
        return 0

    def _set(self, i: int, why: int) -> int:
        self._flag[i] = True
        self._why[i] = why
        self._ev[i] = self._evc[i] = self._good[i] = 0.0
        return why

    @staticmethod
    def _verdict(valid: bool, w0: int, w1: int, w2: int, w3: int, w4: int, w5: int, pairs: int) -> Plausibility:
        why = (w0, w1, w2, w3, w4, w5)
        mask = (w0 != 0) | (w1 != 0) << 1 | (w2 != 0) << 2 | (w3 != 0) << 3 | (w4 != 0) << 4 | (w5 != 0) << 5
        first = None
        first_why = 0
        if mask:
            i = (mask & -mask).bit_length() - 1
            first, first_why = ROLES[i], why[i]
        reasons = w0 | w1 << 3 | w2 << 6 | w3 << 9 | w4 << 12 | w5 << 15
        return new_tuple(Plausibility, (valid, mask == 0, mask, first, _REASONS[first_why], reasons, pairs,
                                        not w0, not w1, not w2, not w3, not w4, not w5))

    def step(self, dt: float, yaw_rate: float, lat_accel: float, speed: float, steer_angle: float,
             eps_torque: float = math.nan, driver_torque: float = math.nan) -> Plausibility:
        """Judge one tick's values (SI, ISO 8855); dt <= 0 or non-finite: the previous verdict, valid=False."""
        if not (dt > 0.0 and dt < math.inf):
            return self._result._replace(valid=False)
        p = self.params
        if dt != self._dt:
            self._dt = dt
            self._alpha = dt / (p.filter_tau + dt)
        alpha = self._alpha
        nan = math.nan
        fin = math.isfinite
        flag, why = self._flag, self._why
        signal = self._signal

        # Per signal: range and rate (non-finite: nothing to judge, the hold restarts).
        fy, fa, fv, fs = fin(yaw_rate), fin(lat_accel), fin(speed), fin(steer_angle)
        cy = signal(0, yaw_rate, dt) if fy else self._gap(0, dt)
        ca = signal(1, lat_accel, dt) if fa else self._gap(1, dt)
        cv = signal(2, speed, dt) if fv else self._gap(2, dt)
        cs = signal(3, steer_angle, dt) if fs else self._gap(3, dt)

        # Roles free of signal faults feed the filters and vote (a filter restarts after a fault).
        ok_y = fy and not cy and not (flag[0] and why[0] != 5)
        ok_a = fa and not ca and not (flag[1] and why[1] != 5)
        ok_s = fs and not cs and not (flag[3] and why[3] != 5)
        v = speed if fv and not cv and not flag[2] else nan
        moving = v >= p.check_speed
        r = self._r_f
        self._r_f = r_f = nan if not ok_y else (yaw_rate if r != r else r + alpha * (yaw_rate - r))
        a = self._a_f
        self._a_f = a_f = nan if not ok_a else (lat_accel if a != a else a + alpha * (lat_accel - a))
        pairs = 0
        cons_y = cons_a = cons_s = False
        if moving:
            g = self._wheelbase + self._k_us * v * v
            rd_f = self._rd_f
            if ok_s:
                rd = v * steer_angle / (self._ratio * g)
                self._rd_f = rd_f = rd if rd_f != rd_f else rd_f + alpha * (rd - rd_f)
            else:
                self._rd_f = rd_f = nan
            ra_f = a_f * self._untilt / v
            # Two out of three: pairs of yaw-rate estimates, tolerances with the bank shares.
            u = abs(self._k_us) * v * v / g
            bank = p.bank_accel / v
            ta, tr = p.tol_abs, p.tol_rel
            if abs(r_f - ra_f) > ta + tr * max(abs(r_f), abs(ra_f)) + bank:
                pairs = PAIR_YAW_LAT
            if abs(r_f - rd_f) > ta + tr * max(abs(r_f), abs(rd_f)) + u * bank:
                pairs |= PAIR_YAW_STEER
            if abs(ra_f - rd_f) > ta + tr * max(abs(ra_f), abs(rd_f)) + (1.0 - u) * bank:
                pairs |= PAIR_LAT_STEER
            if pairs and r_f == r_f and ra_f == ra_f and rd_f == rd_f:
                cons_y = pairs == PAIR_YAW_LAT | PAIR_YAW_STEER
                cons_a = pairs == PAIR_YAW_LAT | PAIR_LAT_STEER
                cons_s = pairs == PAIR_YAW_STEER | PAIR_LAT_STEER
            # Stuck: unchanged while the steering model says they must move.
            if v >= p.stuck_speed:
                if fy and self._excited(0, rd_f) and self._held[0] >= p.stuck_time:
                    cy = 4
                if fa and self._excited(1, rd_f) and self._held[1] >= p.stuck_time:
                    ca = 4
            else:
                self._lo[0] = self._lo[1] = nan
        else:
            self._rd_f = self._lo[0] = self._lo[1] = nan

        latch = self._latch
        w0 = latch(0, cy, cons_y, dt) if fy else why[0] or 1
        w1 = latch(1, ca, cons_a, dt) if fa else why[1] or 1
        w2 = latch(2, cv, False, dt) if fv else why[2] or 1
        w3 = latch(3, cs, cons_s, dt) if fs else why[3] or 1
        w4 = latch(4, 0 if abs(eps_torque) <= p.eps_torque_max else 2, False, dt) if fin(eps_torque) else why[4]
        w5 = (latch(5, 0 if abs(driver_torque) <= p.driver_torque_max else 2, False, dt)
              if fin(driver_torque) else why[5])
        key = (w0, w1, w2, w3, w4, w5, pairs)
        if key != self._key:                # mostly the last tick's verdict (all clear): made once
            self._key = key
            self._result = self._verdict(True, *key)
        return self._result

    def _gap(self, i: int, dt: float) -> int:
        self._since[i] += dt
        self._held[i] = 0.0
        return 0
