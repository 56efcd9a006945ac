"""Online cornering-stiffness factor of the controller's vehicle model (on with the ABS TTC).

A model off in mass, yaw inertia or tyre grip is, in the bicycle model (2.10), off in C/m and
C/Iz; a heavier car on less grip (and its opposite) moves both by one factor x, the "stiffness
factor" openpilot's paramsd learns against its bicycle model.  The axle forces of (2.10),
m*a_y = Fyf + Fyr and Iz*r' = lf*Fyf - lr*Fyr, over the slip angles Fyf/Cf = delta - beta - lf*r/v
and Fyr/Cr = lr*r/v - beta give it from the sensors alone, beta eliminated (5.34 corrected and
extended to the transient; with a bank the tyres carry the accelerometer's felt acceleration):

    delta = L*r/v + K_us*a_y + K_r*r' + c + b*sign(a_y)
            K_us = (m/L)*(lr/Cf - lf/Cr),  K_r = (Iz/L)*(1/Cf + 1/Cr)
            (c a steering-angle offset, b the gear's load-side offset: backlash, friction)

K_us scales as 1/x when Cf and Cr do, so x = K_us(model)/K_us_hat.  The K_r*r' term lets a
curve's entry in (ttc-ramp-0.003 at 30 m/s: r' = 0.0225 rad/s^2, K_r*r' 4-8 % of K_us*a_y): without
it the regression read the entry as understeer and had to wait for the curve itself
(docs/derivations/stiffness.md).  RLS (rls.py, forgetting 0.9999) on low-passed r, r', a_y, delta
and v (one filter: the relation is linear, so it holds between the filtered signals), only where
the car corners (|a_y| >= min_lat_accel, v >= min_speed) and not in a fast transient
(|r'| <= max_yaw_accel: the relation is the linear tyres', whose limits and lag a real car's
fast transients show first).  Below about 0.5 m/s^2 the
0.9 deg of steering-wheel angle the understeer takes is within the gear's friction and backlash
and the estimate is unusable (docs/derivations/stiffness.md).  The factor follows K_us_hat only
while its standard error sqrt(s2*P00) (s2 the a-priori error's running mean square) is below
max_std of it: curves whose a_y sits at one magnitude each side tell K_us from b no better than
a held curve tells it from c.  The factor handed to the chain is
the estimate clipped to [factor_min, factor_max] and followed with time constant apply_time
(a jump of the model is a jump of the loop gain), and moves in steps of at least `resolution`
so that the blocks retune only when it matters.  Bad input leaves the state alone.

The applied factor is learned state (persistence.py): a restart starts from it, and the
regression starts afresh, the factor held until it has min_samples of its own.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

from ..control.feedforward import SteadyStateGains
from ..models.vehicle import VehicleParams
from ..numeric import FrozenParams
from .rls import RecursiveLeastSquares, RlsParams

_SCALE = 100.0      # regression on delta*100 and a_y*100 (K_us ~ 0.003 rad/(m/s^2) stays K_us)


@dataclass(frozen=True)
class StiffnessParams(FrozenParams):
    enabled: bool = True            # the chain retunes the EKF and the TTC from the factor, with a TTC that
                                    #   retunes (the ABS); the others keep the configured model
    filter_time: float = 0.5        # s, first-order prefilter of r, a_y, delta and v
    forgetting: float = 0.9999      # RLS lambda (memory about 100 s of gated samples: a held curve has one
                                    #   a_y, which does not tell K_us from c; 0.998 wandered 25 % in 80 s)
    min_lat_accel: float = 0.5      # m/s^2, |a_y| below: no sample
    max_yaw_accel: float = 0.2      # rad/s^2, |r'| above (prefiltered): no sample
    min_speed: float = 5.0          # m/s
    min_samples: int = 100          # gated samples before the factor leaves 1
    max_std: float = 0.05           # the factor follows K_us_hat only while its standard error is below
                                    #   this share of it (the a_y in memory spread enough on one side)
    factor_min: float = 0.5
    factor_max: float = 2.0
    apply_time: float = 3.0         # s, time constant of the applied factor
    resolution: float = 0.002       # relative step of the applied factor

    def __post_init__(self) -> None:
        for name in ("filter_time", "min_lat_accel", "max_yaw_accel", "min_speed", "apply_time", "resolution",
                     "max_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"stiffness.{name} must be > 0, got {value!r}")
        if not (math.isfinite(self.forgetting) and 0.9 < self.forgetting <= 1.0):
            raise ValueError(f"stiffness.forgetting must be in (0.9, 1], got {self.forgetting!r}")
        if not (isinstance(self.min_samples, int) and self.min_samples >= 1):
            raise ValueError(f"stiffness.min_samples must be an integer >= 1, got {self.min_samples!r}")
        if not (math.isfinite(self.factor_min) and 0.0 < self.factor_min <= 1.0):
            raise ValueError(f"stiffness.factor_min must be in (0, 1], got {self.factor_min!r}")
        if not (math.isfinite(self.factor_max) and self.factor_max >= 1.0):
            raise ValueError(f"stiffness.factor_max must be finite and >= 1, got {self.factor_max!r}")


def scaled(vehicle: VehicleParams, factor: float) -> VehicleParams:
    """The model with both cornering stiffnesses times `factor` (C/m and C/Iz times factor)."""
    return dataclasses.replace(vehicle, cf=vehicle.cf * factor, cr=vehicle.cr * factor)


class StiffnessEstimator:
    """step(dt, yaw_rate, lat_accel, delta, speed) -> the factor to apply (1 until it has learnt)."""

    def __init__(self, params: StiffnessParams = StiffnessParams(), vehicle: VehicleParams = VehicleParams()) -> None:
        self.params = params
        self._k_model = SteadyStateGains(vehicle).d1
        self._wheelbase = vehicle.wheelbase
        self._memory = 1.0 / (1.0 - params.forgetting) if params.forgetting < 1.0 else math.inf
        if not self._k_model > 0.0:
            raise ValueError("stiffness: the vehicle model must understeer (K_us > 0)")
        self._rls = RecursiveLeastSquares(RlsParams(n=4, forgetting=params.forgetting, initial_covariance=100.0))
        self.reset()

    def reset(self) -> None:
        self._rls.reset()
        self._f: tuple[float, float, float, float] | None = None
        self.samples = 0
        self._residual = 0.0        # running mean of the squared a-priori error (scaled units)
        self._smooth = 1.0
        self.factor = 1.0

    @property
    def understeer(self) -> float:
        """K_us_hat, rad/(m/s^2) at the road wheels (NaN before min_samples)."""
        return self._rls.estimate(0) if self.samples >= self.params.min_samples else math.nan

    @property
    def yaw_term(self) -> float:
        """K_r_hat, s: road-wheel angle per rad/s^2 of yaw acceleration (NaN before min_samples)."""
        return self._rls.estimate(3) if self.samples >= self.params.min_samples else math.nan

    def learned_state(self) -> dict[str, float]:
        """The applied factor (the regression's samples are the last drive's, not learned state)."""
        return {"factor": self.factor}

    def load_learned_state(self, state: Mapping[str, float]) -> None:
        """Start from an earlier factor, clipped to [factor_min, factor_max]."""
        x = float(state["factor"])
        if not (math.isfinite(x) and x > 0.0):
            raise ValueError(f"stiffness learned state must be a finite factor > 0, got factor={x!r}")
        self.reset()
        self.factor = self._smooth = min(max(x, self.params.factor_min), self.params.factor_max)

    def step(self, dt: float, yaw_rate: float, lat_accel: float, delta: float, speed: float) -> float:
        p = self.params
        if not (dt > 0.0 and math.isfinite(dt + yaw_rate + lat_accel + delta + speed) and speed >= p.min_speed):
            return self.factor
        f = self._f
        if f is None:
            self._f = (yaw_rate, lat_accel, delta, speed)
            return self.factor
        a = dt / (p.filter_time + dt)
        r = f[0] + a * (yaw_rate - f[0])
        ay = f[1] + a * (lat_accel - f[1])
        d = f[2] + a * (delta - f[2])
        v = f[3] + a * (speed - f[3])
        self._f = (r, ay, d, v)
        yaw_accel = (r - f[0]) / dt
        if abs(ay) >= p.min_lat_accel and abs(yaw_accel) <= p.max_yaw_accel:
            fit = self._rls.step((ay * _SCALE, 1.0, 1.0 if ay > 0.0 else -1.0, yaw_accel * _SCALE),
                                 (d - self._wheelbase * r / v) * _SCALE)
            if fit.valid:
                self.samples += 1
                self._residual += (fit.error * fit.error - self._residual) / min(self.samples, self._memory)
        k = self._rls.estimate(0)
        if (self.samples >= p.min_samples and k > 0.0
                and self._residual * self._rls.variance(0) <= (p.max_std * k) ** 2):
            target = min(max(self._k_model / k, p.factor_min), p.factor_max)
            self._smooth += min(dt / p.apply_time, 1.0) * (target - self._smooth)
            if abs(self._smooth / self.factor - 1.0) >= p.resolution:
                self.factor = self._smooth
        return self.factor
