"""ISO 11270 lateral limits on the commanded steering angle, as openpilot applies them.

openpilot (selfdrive/controls/lib/drive_helpers.py, clip_curvature) bounds the commanded
path curvature kappa at speed v with road roll phi:

    |kappa_k - kappa_{k-1}| <= J_max*dt/v^2                 lateral jerk, J_max = 5.0 m/s^3
    (-A_max + g*phi)/v^2 <= kappa <= (A_max + g*phi)/v^2     lateral accel, A_max = 3.0 m/s^2

Our chain commands a steering-wheel angle theta (cascade: theta = i_s*delta_des from the
TTC; angle mode: the request itself).  The controller's steady-state model
(feedforward.SteadyStateGains: 5.34 corrected, with the bank term; f = g*sin(bank), bank +
when the road is lower on the left) maps it to a path curvature and a felt acceleration:

    theta = i_s*((d0 + d1*v^2)*kappa + df*f)     (d0 = L, d1 = K_us, df = -K_us)
    a     = v^2*kappa - f                        (what the accelerometer and the occupants feel)

so at this tick's v and f, theta = base + gain*a with gain = i_s*(d0 + d1*v^2)/v^2.

That map is the controller's model, and a model 30 % off in mass or cornering stiffness moves
the angle of a given acceleration by 20-40 % at 30 m/s (the EKF's bank estimate absorbs part
of the error and moves f too): the window then cuts a 2.7 m/s^2 curve the car could take, and
the car runs wide (docs/safety.md).  So the acceleration window is anchored to the car:
observe() compares the accelerometer with the model's acceleration of the measured angle,

    e <- e + (dt/T)*((a_meas - a_model(theta_meas)) - e),   |e| <= e_max

(T = anchor_time, e_max = max_correction), and step() bounds the predicted felt
acceleration a_model(theta) + e.  In steady cornering that is the measured acceleration
whatever the model's error; the model only extrapolates the change of the command, and a
failed accelerometer can move the window by at most e_max.  The limits, in this order (each
clip reports its Limit bit):

    LAT_ACCEL   |a + e| <= A_max                    theta in base - gain*e -/+ gain*A_max
    LAT_JERK    |delta(v^2 kappa)| <= J_max*dt      |theta - theta_prev| <= gain*J_max*dt
    ANGLE       |theta| <= max_angle
    ANGLE_RATE  |theta - theta_prev| <= max_angle_rate*dt

Differences from openpilot (docs/safety.md):

* roll allowance g*sin(bank) instead of g*phi (6.04 instead of 6.50 m/s^2 on a 38 deg bank);
* the jerk bound acts on the change of the command at this tick's speed and bank (for a
  fixed v and bank exactly openpilot's curvature step).  A jump of the bank or speed
  estimate moves the model's curvature of an unchanged angle; bounding that would steer the
  wheel in answer to an estimate;
* the jerk clip comes after the acceleration clip: when the previous output is out of the
  acceleration window by more than a jerk step (a speed or bank estimate jump), the output
  walks back at the jerk limit instead of jumping (openpilot lets the acceleration win);
* below min_speed only the angle and rate bounds apply (openpilot clamps v to 1 m/s).

Bad input (non-finite, dt <= 0, or a result that overflows) holds the last output with
valid=False and leaves the state alone; step() never raises.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from ..control.feedforward import SteadyStateGains
from ..models.vehicle import G, VehicleParams
from ..numeric import FrozenParams, isfinite, new_tuple
from .flags import Limit

_sin = math.sin
_NAN = math.nan
_LAT_ACCEL = int(Limit.LAT_ACCEL)
_LAT_JERK = int(Limit.LAT_JERK)
_ANGLE = int(Limit.ANGLE)
_ANGLE_RATE = int(Limit.ANGLE_RATE)


@dataclass(frozen=True)
class LateralLimits(FrozenParams):
    """Bounds on the commanded steering-wheel angle.

    max_lat_accel, max_lat_jerk: ISO 11270 (openpilot's ISO_LATERAL_ACCEL, MAX_LATERAL_JERK);
        math.inf switches one off.
    max_angle: 500 deg at the steering wheel, 40 deg inside the rack's end stops (540 deg:
        1.5 turns, 36 deg at the road wheels at 15:1, hil SteeringParams.travel_deg).
    max_angle_rate: 720 deg/s (2 turns/s), above what the EPS can move (about 640 deg/s at
        full torque, reference.max_rate 688 deg/s), so it never slows a command the car
        could follow, and turns a jump into 7.2 deg per 10 ms tick.
    min_speed: below it only max_angle and max_angle_rate apply (openpilot's MIN_SPEED; under
        about 4 m/s the rate bound is the tighter one anyway).
    anchor_time: time constant of the measured correction e (s); math.inf: the model alone.
        Long against the car's yaw and slip lag (0.1-0.3 s), short against a curve.
    max_correction: bound on |e| (m/s^2): what a biased or failed accelerometer can move the
        window by (the plausibility monitor catches larger errors).
    """

    max_lat_accel: float = 3.0                    # m/s^2
    max_lat_jerk: float = 5.0                     # m/s^3
    max_angle: float = math.radians(500.0)        # rad, steering wheel
    max_angle_rate: float = math.radians(720.0)   # rad/s, steering wheel
    min_speed: float = 1.0                        # m/s
    anchor_time: float = 1.0                      # s
    max_correction: float = 1.0                   # m/s^2

    def __post_init__(self) -> None:
        for name in ("max_lat_accel", "max_lat_jerk"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"lateral_limits.{name} must be > 0 (math.inf: off)")
        for name in ("max_angle", "max_angle_rate"):
            value = getattr(self, name)
            if not (isfinite(value) and value > 0.0):
                raise ValueError(f"lateral_limits.{name} must be a finite number > 0")
        if not (isfinite(self.min_speed) and self.min_speed > 0.0):
            raise ValueError("lateral_limits.min_speed must be a finite number > 0")
        if not self.anchor_time > 0.0:
            raise ValueError("lateral_limits.anchor_time must be > 0 (math.inf: the model alone)")
        if not (isfinite(self.max_correction) and self.max_correction >= 0.0):
            raise ValueError("lateral_limits.max_correction must be a finite number >= 0")


class LimitedAngle(NamedTuple):
    theta: float       # rad, steering-wheel angle to command
    limits: int        # Limit bits that changed the request at this tick
    requested: float   # rad, theta_des as given
    lat_accel: float   # m/s^2, predicted felt acceleration of the output, a_model + e (NaN before the first good step)
    kappa: float       # 1/m, steady-state path curvature of the output
    valid: bool        # False: bad input, the last output held


class LateralLimiter:
    """step(dt, theta_des, speed, bank_angle): steering-wheel angle (rad), speed (m/s), road
    bank (rad, + lower on the left) -> LimitedAngle.  observe(dt, theta, lat_accel, speed,
    bank_angle), every tick, engaged or not: the measured angle and accelerometer reading update
    the correction e.  `vehicle` is the controller's model."""

    def __init__(self, params: LateralLimits = LateralLimits(), vehicle: VehicleParams = VehicleParams()) -> None:
        ss = SteadyStateGains(vehicle)
        if ss.d1 < 0.0:
            raise ValueError("lateral_limits: the vehicle model oversteers (K_us < 0); the steady-state "
                             "curvature of an angle is undefined above its critical speed")
        self.params = params
        # step()'s constants in one tuple (one attribute load)
        self._k = (params.min_speed, params.max_lat_accel, params.max_lat_jerk, params.max_angle,
                   params.max_angle_rate, ss.d0, ss.d1, ss.df, vehicle.steering_ratio, 1.0 / vehicle.steering_ratio)
        self._inv_t = 1.0 / params.anchor_time
        self._e = 0.0
        self.reset()

    def reset(self, theta: float = 0.0) -> None:
        """Start the rate and jerk limits from theta (the measured angle on engagement), clipped to
        max_angle; a non-finite theta starts from 0.  The correction e is the car's, not the
        engagement's: it stays (forget() clears it)."""
        m = self.params.max_angle
        self._theta = (m if theta > m else (-m if theta < -m else theta)) if isfinite(theta) else 0.0
        self._kappa = _NAN
        self._lat = _NAN

    def forget(self) -> None:
        """Clear the correction e (Chain.reset: everything starts again)."""
        self._e = 0.0

    @property
    def theta(self) -> float:
        """The last output (the start of the next rate step)."""
        return self._theta

    @property
    def correction(self) -> float:
        """e, m/s^2: the accelerometer minus the model's acceleration of the measured angle, low-passed."""
        return self._e

    def observe(self, dt: float, theta: float, lat_accel: float, speed: float, bank_angle: float) -> None:
        """Update e from the measured steering-wheel angle (rad) and accelerometer (m/s^2); bad or
        slow (below min_speed) input leaves it unchanged."""
        v_min, d0, d1, df, inv_ratio = self._k[0], self._k[5], self._k[6], self._k[7], self._k[9]
        if not (dt > 0.0 and speed >= v_min and isfinite(theta + lat_accel + speed + bank_angle)):
            return
        f = G * _sin(bank_angle)
        q = speed * speed
        a_model = q * (theta * inv_ratio - df * f) / (d0 + d1 * q) - f
        alpha = dt * self._inv_t
        e = self._e + (alpha if alpha < 1.0 else 1.0) * (lat_accel - a_model - self._e)
        m = self.params.max_correction
        if isfinite(e):
            self._e = m if e > m else (-m if e < -m else e)

    def step(self, dt: float, theta_des: float, speed: float, bank_angle: float) -> LimitedAngle:
        theta_prev = self._theta
        if not (dt > 0.0 and isfinite(dt + theta_des + speed + bank_angle)):
            return new_tuple(LimitedAngle, (theta_prev, 0, theta_des, self._lat, self._kappa, False))
        v_min, a_max, j_max, m, rate, d0, d1, df, ratio, inv_ratio = self._k
        f = G * _sin(bank_angle)
        q = speed * speed
        den = d0 + d1 * q                   # d(delta)/d(kappa) of the steady-state model
        theta = theta_des
        limits = 0
        if speed >= v_min:
            gain = ratio * den / q          # d(theta)/d(v^2 kappa)
            base = ratio * df * f + gain * (f - self._e)
            da = a_max * gain
            if theta > base + da:
                theta = base + da
                limits = _LAT_ACCEL
            elif theta < base - da:
                theta = base - da
                limits = _LAT_ACCEL
            j = j_max * dt * gain
            if theta > theta_prev + j:
                theta = theta_prev + j
                limits |= _LAT_JERK
            elif theta < theta_prev - j:
                theta = theta_prev - j
                limits |= _LAT_JERK
        if theta > m:
            theta = m
            limits |= _ANGLE
        elif theta < -m:
            theta = -m
            limits |= _ANGLE
        r = rate * dt
        if theta > theta_prev + r:
            theta = theta_prev + r
            limits |= _ANGLE_RATE
        elif theta < theta_prev - r:
            theta = theta_prev - r
            limits |= _ANGLE_RATE
        kappa = (theta * inv_ratio - df * f) / den
        lat = q * kappa - f + self._e
        if not isfinite(theta + lat):  # absurd but finite input (v^2 overflows)
            return new_tuple(LimitedAngle, (theta_prev, 0, theta_des, self._lat, self._kappa, False))
        self._theta, self._kappa, self._lat = theta, kappa, lat
        return new_tuple(LimitedAngle, (theta, limits, theta_des, lat, kappa, True))
