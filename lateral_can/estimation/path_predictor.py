"""Path errors between lane-camera frames.

A camera reports the path errors at 15-20 Hz; the chain runs at 100 Hz.  Holding a
frame for 50 ms is a delay inside the trajectory loop (it drives a limit cycle of the
cascade at low speed), so between frames the errors are carried forward with the
car's own motion, the error kinematics (5.4)-(5.5):

    e_y'   = v*(e_psi - beta)
    e_psi' = v*kappa - psi'

A new frame (its age is less than the previous frame's age plus dt) restarts the prediction from the measurement, carried
forward over the frame's age.  Frames older than `max_age` are not predicted from:
the output is then invalid and the caller decides (the safety gate faults on it).

The frame's curvature rate kappa' is passed on (the ABS TTC's curvature estimate follows it,
docs/derivations/ttc.md section 15) only while it agrees with the frame's own curvature: from
one frame to the next, kappa must have changed by kappa'*dt_frames within `rate_tolerance` for
the rate of each of the two frames,

    |kappa_k - kappa_(k-1) - kappa'_j*(t_k - t_(k-1))| <= rate_tolerance,   j = k-1, k

(t the frames' capture times, from their ages), and while, summed over the intervals it was
passed on for, what the curvature's change misses of the span between the two frames' kappa'*dt
(zero inside it: a kink of the rate costs nothing) stays within `rate_tolerance` (the sum
telescopes, so the curvature's noise does not add up; it leaks with `rate_memory` s so the
rate's own noise does not add up over hours either).  A frame that fails, or the first after a
gap, passes 0 until the next one agrees.  A rate that is garbage or from another path then
moves the estimate by at most about `rate_tolerance` a frame before it is dropped, and one
biased or stuck by b by about min(b, rate_tolerance/rate_memory) a second.

The gyro's offset b is learnt from the camera's heading (docs/derivations/vehicle.md, "The yaw
rate's offset"): carried from one frame to the next with the raw yaw rate and the exact (5.4),
e_psi' = v*kappa*cos(e_psi - beta)/(1 + kappa*e_y) - psi' (a car 0.2 m off a 40 m/s curve runs a
curve 1.2e-4 rad/s slower than v*kappa; learnt only while 1 + kappa*e_y > 0.5), e_psi misses the new
frame by nu = b*(t_k - t_(k-1)) plus the two frames' heading noise, once the half of
v*(kappa_k - kappa_(k-1))*(t_k - t_(k-1)) that holding kappa_(k-1) over the interval misses of a
changing curve is taken off (the curvature's noise telescopes as well), so over frames

    b_hat = sum(nu_k) / (E + T0*exp(-E/T0)),   E = sum(t_k - t_(k-1))   (both sums forgetting
                                                                     over `yaw_bias_memory`)

in which the heading noise telescopes (only the first and the last frame's remain: 7e-4 rad over
E), and T0 = `yaw_bias_prior` is a prior of no offset that fades as the frames come: b_hat grows
from 0 (73 % of the frames' mean at E = T0, 94 % at 2 T0, all of it from 5 T0) instead of jumping
on the first, noisy frames.  Only frames that follow one another, at v >= `yaw_bias_min_speed`,
missing by at most `yaw_bias_gate` (a glitch or a jump of the lane is not an offset);
|b_hat| <= `yaw_bias_max` (0: not learnt).  The offset learns from every frame (``observe``, each
tick whether the chain steers or not: a replay of the estimates sees what the live run saw), the
prediction runs only while the chain steers the path (``step``); the prediction, and the chain's
every block, use the yaw rate minus b_hat; b_hat is learned state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

from ..numeric import FrozenParams, isfinite, new_tuple


@dataclass(frozen=True)
class PathPredictorParams(FrozenParams):
    max_age: float = 0.3    # s, a frame older than this is not extrapolated
    rate_tolerance: float = 2e-4    # 1/m, what kappa' may miss of the curvature's change (7 sigma of a frame's
                                    #   difference with hil/sensors.py's noise)
    rate_memory: float = 10.0       # s, leak of the integrated check (a rate bias over tolerance/memory: dropped)
    yaw_bias_memory: float = 60.0   # s, forgetting of the gyro offset's sums (a MEMS offset drifts with temperature)
    yaw_bias_prior: float = 1.0     # s, the fading prior of no offset (b_hat 73 % of the frames' mean at 1 s in)
    yaw_bias_gate: float = 3e-3     # rad, a frame missing the raw prediction by more teaches nothing (4 sigma of
                                    #   two frames' heading noise, hil/sensors.py)
    yaw_bias_max: float = 0.035     # rad/s, |b_hat| bound (2 deg/s, a MEMS gyro's offset); 0: not learnt
                                    #   (docs/derivations/vehicle.md)
    yaw_bias_min_speed: float = 5.0     # m/s

    def __post_init__(self) -> None:
        if not (isfinite(self.max_age) and self.max_age > 0.0):
            raise ValueError("path.max_age must be > 0")
        if not (isfinite(self.rate_tolerance) and self.rate_tolerance >= 0.0):
            raise ValueError("path.rate_tolerance must be >= 0")
        if not self.rate_memory > 0.0:
            raise ValueError("path.rate_memory must be > 0 (inf: no leak)")
        if not self.yaw_bias_memory > 0.0:
            raise ValueError("path.yaw_bias_memory must be > 0 (inf: no forgetting)")
        if not (isfinite(self.yaw_bias_prior) and self.yaw_bias_prior > 0.0):
            raise ValueError("path.yaw_bias_prior must be > 0")
        for name in ("yaw_bias_gate", "yaw_bias_max", "yaw_bias_min_speed"):
            if not (isfinite(getattr(self, name)) and getattr(self, name) >= 0.0):
                raise ValueError(f"path.{name} must be finite and >= 0")


class PathEstimate(NamedTuple):
    e_y: float
    e_psi: float
    valid: bool
    kappa_rate: float = 0.0     # 1/(m s), the frame's kappa' where it agrees with its kappa, else 0


class PathPredictor:
    def __init__(self, params: PathPredictorParams = PathPredictorParams()) -> None:
        self.params = params
        self._learning = params.yaw_bias_max > 0.0     # off: observe() returns at once, b_hat stays 0
        self.reset()

    def reset(self) -> None:
        self.e_y = 0.0
        self.e_psi = 0.0
        self.kappa_rate = 0.0
        self.yaw_bias = 0.0                   # rad/s, the gyro's offset b_hat
        self._raw_psi = 0.0                   # e_psi carried with the raw yaw rate since the last frame
        self._missed = self._spanned = 0.0    # rad, s: the offset's sums
        self._seen = (float("inf"), 0.0)      # the offset's last frame: its age now, its kappa
        self._age = float("inf")
        self._frame = (float("nan"), 0.0)     # the last frame's (kappa, kappa')
        self._drift = 0.0                     # 1/m, what the curvature's changes missed of the followed rates, summed

    def observe(self, dt: float, e_y: float, e_psi: float, kappa: float, age: float,
                v: float, yaw_rate: float, beta: float = 0.0) -> None:
        """Learn the gyro's offset from this tick's frame (the arguments as for ``step``), every tick."""
        if not self._learning:
            return
        last_age, last_kappa = self._seen
        curve, slip = 1.0 + kappa * e_y, e_psi - beta     # the exact (5.4): off the path, a longer curve
        along = v * math.cos(slip) / curve if curve > 0.5 and isfinite(slip) else math.nan
        raw_turn = along * kappa - yaw_rate
        if not (dt > 0.0 and 0.0 <= age <= self.params.max_age and isfinite(raw_turn + e_psi)):
            self._seen = (float("inf"), 0.0)
            return
        if age < last_age + 0.5 * dt:   # a new frame (the old one would be dt older)
            elapsed = last_age + dt - age
            held = along * (kappa - last_kappa) * elapsed * 0.5     # what holding the last kappa missed
            self._learn_bias(elapsed, e_psi + raw_turn * age - (self._raw_psi + raw_turn * dt) - held, v)
            self._raw_psi = e_psi + raw_turn * age
        else:
            self._raw_psi += raw_turn * dt
        self._seen = (age, kappa)

    def step(self, dt: float, e_y: float, e_psi: float, kappa: float, age: float,
             v: float, yaw_rate: float, beta: float = 0.0, kappa_rate: float = 0.0) -> PathEstimate:
        """age: time since the frame carrying (e_y, e_psi, kappa, kappa_rate) was received, s;
        yaw_rate: the gyro's, raw (the prediction subtracts b_hat)."""
        if not (dt > 0.0 and 0.0 <= age <= self.params.max_age
                and isfinite(e_y + e_psi + kappa + v + yaw_rate + beta + kappa_rate)):
            self._age = float("inf")
            self.kappa_rate = 0.0
            return new_tuple(PathEstimate, (e_y, e_psi, False, 0.0))
        if age < self._age + 0.5 * dt:  # a new frame (the old one would be dt older): start from it
            self._check_rate(self._age + dt - age, kappa, kappa_rate)
            self.e_y, self.e_psi, span = e_y, e_psi, age
        else:
            span = dt
        self._age = age
        self.e_y += v * (self.e_psi - beta) * span
        self.e_psi += (v * kappa - yaw_rate + self.yaw_bias) * span
        return new_tuple(PathEstimate, (self.e_y, self.e_psi, True, self.kappa_rate))

    def _learn_bias(self, elapsed: float, miss: float, v: float) -> None:
        """A new frame, ``elapsed`` s after the last, missing the raw prediction by ``miss`` rad."""
        p = self.params
        if not (elapsed <= p.max_age and v >= p.yaw_bias_min_speed and abs(miss) <= p.yaw_bias_gate):   # NaN: no
            return
        keep = math.exp(-elapsed / p.yaw_bias_memory)
        self._missed = self._missed * keep + miss
        self._spanned = self._spanned * keep + elapsed
        spanned, prior, bound = self._spanned, p.yaw_bias_prior, p.yaw_bias_max
        b = self._missed / (spanned + prior * math.exp(-spanned / prior))
        self.yaw_bias = bound if b > bound else (-bound if b < -bound else b)

    def learned_state(self) -> dict[str, float]:
        """The gyro's offset b_hat (rad/s)."""
        return {"yaw_bias": self.yaw_bias}

    def load_learned_state(self, state: Mapping[str, float]) -> None:
        """Start from an earlier offset (within +-yaw_bias_max), weighted as a full memory of frames."""
        b, p = float(state["yaw_bias"]), self.params
        if not isfinite(b):
            raise ValueError(f"path learned state must be a finite yaw_bias, got {b!r}")
        self.reset()
        self.yaw_bias = min(max(b, -p.yaw_bias_max), p.yaw_bias_max)
        self._spanned = p.yaw_bias_memory if isfinite(p.yaw_bias_memory) else 1e6
        self._missed = self.yaw_bias * self._spanned

    def _check_rate(self, elapsed: float, kappa: float, kappa_rate: float) -> None:
        """A new frame, ``elapsed`` s after the last one was captured (inf: none): pass its kappa' on
        while both frames' rates account for the curvature's change between them, and the misses of
        the intervals followed, summed, stay within the tolerance."""
        last_kappa, last_rate = self._frame
        change, tol = kappa - last_kappa, self.params.rate_tolerance
        by_last, by_new = last_rate * elapsed, kappa_rate * elapsed       # the change each rate accounts for
        self._drift *= math.exp(-elapsed / self.params.rate_memory)
        if self.kappa_rate != 0.0:           # the interval it was followed for: what the change misses of the
            lo, hi = (by_last, by_new) if by_last <= by_new else (by_new, by_last)     # span (a kink: nothing)
            self._drift += lo - change if change < lo else (hi - change if change > hi else 0.0)
        agrees = abs(change - by_last) <= tol and abs(change - by_new) <= tol and abs(self._drift) <= tol
        self.kappa_rate = kappa_rate if agrees else 0.0          # NaN (no last frame) agrees with nothing
        self._frame = (kappa, kappa_rate)
