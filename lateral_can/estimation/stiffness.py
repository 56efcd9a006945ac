"""Online cornering-stiffness factors of the controller's vehicle model (on with the ABS TTC).

A model off in mass, yaw inertia or tyre grip is, in the bicycle model (2.10), off in C/m and
C/Iz; a heavier car on less grip (and its opposite) moves both by one factor x, the "stiffness
factor" openpilot's paramsd learns against its bicycle model.  The axle forces of (2.10),
m*a_y = Fyf + Fyr and Iz*r' = lf*Fyf - lr*Fyr, over the slip angles Fyf/Cf = delta - beta - lf*r/v
and Fyr/Cr = lr*r/v - beta give it from the sensors alone, beta eliminated (5.34 corrected and
extended to the transient; with a bank the tyres carry the accelerometer's felt acceleration):

    delta = L*r/v + K_us*a_y + K_r*r' + c + b*sign(a_y)
            K_us = (m/L)*(lr/Cf - lf/Cr),  K_r = (Iz/L)*(1/Cf + 1/Cr)
            (c a steering-angle offset, b the gear's load-side offset: backlash, friction)

K_us scales as m/C and K_r as Iz/C, so `factor` = K_us(model)/K_us_hat is C/m's and `yaw_factor`
= K_r(model)/K_r_hat is C/Iz's (scaled(): the model's C times factor, its Iz times
factor/yaw_factor).  Two fits, RLS (rls.py, forgetting 0.9999) on low-passed r, r', a_y, delta and
v (one filter: the relation is linear, so it holds between the filtered signals), neither in a
fast transient (|r'| <= max_yaw_accel: the relation is the linear tyres', whose limits and lag a
real car's fast transients show first), v >= min_speed:

- the cornering fit (K_us, c, b, K_r) where the car corners, |a_y| >= min_lat_accel.  Its K_r*r'
  lets a curve's entry in (ttc-ramp-0.003 at 30 m/s: r' = 0.0225 rad/s^2).  Below about 0.5 m/s^2
  the 0.9 deg of steering-wheel angle the understeer takes is within the gear's friction and
  backlash and K_us is unusable;
- the transient fit (K_r, c, K_us) where the yaw rate moves, |r'| >= min_yaw_accel, whatever a_y:
  the loop gain's C/Iz (b2 = Cf*lf/Iz) where the curves are too gentle for K_us, at 10 m/s
  (docs/derivations/stiffness.md).

A fit counts once it has min_samples and its K's standard error sqrt(s2*P_ii) (s2 the a-priori
error's running mean square) is below max_std of K: curves whose a_y sits at one magnitude each
side tell K_us from b no better than a held curve tells it from c.  Each factor follows its own
fit; while only one fit counts, both follow it (the one factor above).  A factor is handed to the
chain clipped to [factor_min, factor_max] and followed with time constant apply_time (a jump of
the model is a jump of the loop gain), moved in steps of at least `resolution` so that the blocks
retune only when it matters.  Bad input leaves the state alone.

The applied factors are learned state (persistence.py): a restart starts from them, and the
fits start afresh, the factors held until a fit has min_samples of its own.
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
    enabled: bool = True            # the chain retunes the EKF and the TTC from the factors, with a TTC that
                                    #   retunes (the ABS); the others keep the configured model
    filter_time: float = 0.5        # s, first-order prefilter of r, a_y, delta and v
    forgetting: float = 0.9999      # RLS lambda (memory about 100 s of gated samples: a held curve has one
                                    #   a_y, which does not tell K_us from c; 0.998 wandered 25 % in 80 s)
    min_lat_accel: float = 0.5      # m/s^2, |a_y| below: no sample of the cornering fit
    max_yaw_accel: float = 0.2      # rad/s^2, |r'| above (prefiltered): no sample of either fit
    min_yaw_accel: float = 0.02     # rad/s^2, |r'| from here (prefiltered): a sample of the transient fit
                                    #   (math.inf: none, one factor from the cornering fit)
    min_speed: float = 5.0          # m/s
    min_samples: int = 100          # a fit's gated samples before a factor follows it
    max_std: float = 0.05           # a factor follows its fit's K only while K's standard error is below
                                    #   this share of it (the samples in memory spread enough)
    factor_min: float = 0.5
    factor_max: float = 2.0
    apply_time: float = 3.0         # s, time constant of the applied factors
    resolution: float = 0.002       # relative step of the applied factors

    def __post_init__(self) -> None:
        for name in ("filter_time", "min_lat_accel", "max_yaw_accel", "min_speed", "apply_time", "resolution",
                     "max_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"stiffness.{name} must be > 0, got {value!r}")
        if not self.min_yaw_accel > 0.0:
            raise ValueError(f"stiffness.min_yaw_accel must be > 0 (math.inf: no transient fit), got {self.min_yaw_accel!r}")
        if not (math.isfinite(self.forgetting) and 0.9 < self.forgetting <= 1.0):
            raise ValueError(f"stiffness.forgetting must be in (0.9, 1], got {self.forgetting!r}")
        if not (isinstance(self.min_samples, int) and self.min_samples >= 1):
            raise ValueError(f"stiffness.min_samples must be an integer >= 1, got {self.min_samples!r}")
        if not (math.isfinite(self.factor_min) and 0.0 < self.factor_min <= 1.0):
            raise ValueError(f"stiffness.factor_min must be in (0, 1], got {self.factor_min!r}")
        if not (math.isfinite(self.factor_max) and self.factor_max >= 1.0):
            raise ValueError(f"stiffness.factor_max must be finite and >= 1, got {self.factor_max!r}")


def scaled(vehicle: VehicleParams, factor: float, yaw_factor: float | None = None) -> VehicleParams:
    """The model with C/m times `factor` and C/Iz times `yaw_factor` (None: `factor`): both cornering
    stiffnesses times factor, the yaw inertia times factor/yaw_factor."""
    ratio = 1.0 if yaw_factor is None else factor / yaw_factor
    return dataclasses.replace(vehicle, cf=vehicle.cf * factor, cr=vehicle.cr * factor,
                               yaw_inertia=vehicle.yaw_inertia * ratio)


class _Fit:
    """One gated regression: RLS (rls.py) with its sample count and the running mean square of its
    a-priori error s2; `settled(i)` is parameter i where sqrt(s2*P_ii) is below max_std of it."""

    def __init__(self, n: int, params: StiffnessParams) -> None:
        self._rls = RecursiveLeastSquares(RlsParams(n=n, forgetting=params.forgetting, initial_covariance=100.0))
        self._memory = 1.0 / (1.0 - params.forgetting) if params.forgetting < 1.0 else math.inf
        self._min_samples = params.min_samples
        self._max_std = params.max_std
        self.reset()

    def reset(self) -> None:
        self._rls.reset()
        self.samples = 0
        self._residual = 0.0

    def add(self, phi: tuple[float, ...], y: float) -> None:
        fit = self._rls.step(phi, y)
        if fit.valid:
            self.samples += 1
            self._residual += (fit.error * fit.error - self._residual) / min(self.samples, self._memory)

    def estimate(self, i: int) -> float:
        """Parameter i (NaN before min_samples)."""
        return self._rls.estimate(i) if self.samples >= self._min_samples else math.nan

    def settled(self, i: int) -> float:
        """Parameter i where it is positive and known to max_std of itself, else NaN."""
        k = self._rls.estimate(i)
        if (self.samples >= self._min_samples and k > 0.0
                and self._residual * self._rls.variance(i) <= (self._max_std * k) ** 2):
            return k
        return math.nan


class StiffnessEstimator:
    """step(dt, yaw_rate, lat_accel, delta, speed) -> the factor to apply (1 until it has learnt);
    `yaw_factor` beside it."""

    def __init__(self, params: StiffnessParams = StiffnessParams(), vehicle: VehicleParams = VehicleParams()) -> None:
        self.params = params
        self._k_model = SteadyStateGains(vehicle).d1
        self._kr_model = vehicle.yaw_term()
        self._wheelbase = vehicle.wheelbase
        if not self._k_model > 0.0:
            raise ValueError("stiffness: the vehicle model must understeer (K_us > 0)")
        self._cornering = _Fit(4, params)       # K_us, c, b, K_r
        self._transient = _Fit(3, params)       # K_r, c, K_us
        self.reset()

    def reset(self) -> None:
        self._cornering.reset()
        self._transient.reset()
        self._f: tuple[float, float, float, float] | None = None
        self._smooth = self.factor = 1.0
        self._yaw_smooth = self.yaw_factor = 1.0

    @property
    def samples(self) -> int:
        """The cornering fit's gated samples."""
        return self._cornering.samples

    @property
    def transient_samples(self) -> int:
        """The transient fit's gated samples."""
        return self._transient.samples

    @property
    def understeer(self) -> float:
        """K_us_hat, rad/(m/s^2) at the road wheels, of the cornering fit (NaN before min_samples)."""
        return self._cornering.estimate(0)

    @property
    def yaw_term(self) -> float:
        """K_r_hat, s: road-wheel angle per rad/s^2 of yaw acceleration, of the cornering fit (NaN before
        min_samples)."""
        return self._cornering.estimate(3)

    @property
    def inertia_term(self) -> float:
        """K_r_hat of the transient fit, the one yaw_factor follows (NaN before min_samples)."""
        return self._transient.estimate(0)

    def learned_state(self) -> dict[str, float]:
        """The applied factors (the fits' samples are the last drive's, not learned state)."""
        return {"factor": self.factor, "yaw_factor": self.yaw_factor}

    def load_learned_state(self, state: Mapping[str, float]) -> None:
        """Start from earlier factors, clipped to [factor_min, factor_max]."""
        x, y = float(state["factor"]), float(state["yaw_factor"])
        if not (math.isfinite(x) and x > 0.0 and math.isfinite(y) and y > 0.0):
            raise ValueError(f"stiffness learned state must be finite factors > 0, got factor={x!r}, yaw_factor={y!r}")
        self.reset()
        lo, hi = self.params.factor_min, self.params.factor_max
        self.factor = self._smooth = min(max(x, lo), hi)
        self.yaw_factor = self._yaw_smooth = min(max(y, lo), hi)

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
        y = (d - self._wheelbase * r / v) * _SCALE
        if abs(yaw_accel) <= p.max_yaw_accel:
            if abs(ay) >= p.min_lat_accel:
                self._cornering.add((ay * _SCALE, 1.0, 1.0 if ay > 0.0 else -1.0, yaw_accel * _SCALE), y)
            if abs(yaw_accel) >= p.min_yaw_accel:
                self._transient.add((yaw_accel * _SCALE, 1.0, ay * _SCALE), y)
        x_us = self._k_model / self._cornering.settled(0)
        x_r = self._kr_model / self._transient.settled(0)
        # each factor follows its own fit; while only one fit has settled, both follow it (one
        # factor for C/m and C/Iz, as a heavier car on less grip, or its opposite, has)
        target = x_us if math.isfinite(x_us) else x_r
        yaw_target = x_r if math.isfinite(x_r) else x_us
        if math.isfinite(target):
            self._smooth, self.factor = self._follow(self._smooth, self.factor, target, dt)
            self._yaw_smooth, self.yaw_factor = self._follow(self._yaw_smooth, self.yaw_factor, yaw_target, dt)
        return self.factor

    def _follow(self, smooth: float, applied: float, target: float, dt: float) -> tuple[float, float]:
        """(smooth, applied) one step towards target clipped to the bounds: a first-order lag of
        apply_time, the applied value moved only by `resolution` or more."""
        p = self.params
        smooth += min(dt / p.apply_time, 1.0) * (min(max(target, p.factor_min), p.factor_max) - smooth)
        return smooth, (smooth if abs(smooth / applied - 1.0) >= p.resolution else applied)
