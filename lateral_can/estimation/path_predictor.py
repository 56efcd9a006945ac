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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from ..numeric import FrozenParams, isfinite, new_tuple


@dataclass(frozen=True)
class PathPredictorParams(FrozenParams):
    max_age: float = 0.3    # s, a frame older than this is not extrapolated
    rate_tolerance: float = 2e-4    # 1/m, what kappa' may miss of the curvature's change (7 sigma of a frame's
                                    #   difference with hil/sensors.py's noise)
    rate_memory: float = 10.0       # s, leak of the integrated check (a rate bias over tolerance/memory: dropped)

    def __post_init__(self) -> None:
        if not (isfinite(self.max_age) and self.max_age > 0.0):
            raise ValueError("path.max_age must be > 0")
        if not (isfinite(self.rate_tolerance) and self.rate_tolerance >= 0.0):
            raise ValueError("path.rate_tolerance must be >= 0")
        if not self.rate_memory > 0.0:
            raise ValueError("path.rate_memory must be > 0 (inf: no leak)")


class PathEstimate(NamedTuple):
    e_y: float
    e_psi: float
    valid: bool
    kappa_rate: float = 0.0     # 1/(m s), the frame's kappa' where it agrees with its kappa, else 0


class PathPredictor:
    def __init__(self, params: PathPredictorParams = PathPredictorParams()) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        self.e_y = 0.0
        self.e_psi = 0.0
        self.kappa_rate = 0.0
        self._age = float("inf")
        self._frame = (float("nan"), 0.0)     # the last frame's (kappa, kappa')
        self._drift = 0.0                     # 1/m, what the curvature's changes missed of the followed rates, summed

    def step(self, dt: float, e_y: float, e_psi: float, kappa: float, age: float,
             v: float, yaw_rate: float, beta: float = 0.0, kappa_rate: float = 0.0) -> PathEstimate:
        """age: time since the frame carrying (e_y, e_psi, kappa, kappa_rate) was received, s."""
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
        self.e_psi += (v * kappa - yaw_rate) * span
        return new_tuple(PathEstimate, (self.e_y, self.e_psi, True, self.kappa_rate))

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
