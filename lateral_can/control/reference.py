"""Reference shaping for the steering angle controllers.

The SMC (4.24)-(4.25) and ABS (4.43) laws need the desired angle's first two
derivatives.  A critically damped second-order filter

    theta_r'' = w^2*(u - theta_r) - 2*w*theta_r'

turns a raw target (a step, or a TTC's output at 100 Hz) into a smooth
(theta_r, theta_r', theta_r'') with bounded rate and acceleration.  It is
integrated exactly over each step (zero-order hold on u).

Two bandwidths: the cascade's (inside the TTC loop: its lag costs the path loop's phase
margin) and angle mode's (an explicit angle request, a step from a driver-assist function
or a signal generator, with no loop around it).  A 30 rad/s filter asks the EPS for a
step faster than its torque path (10 ms delay, 20 ms lag, 500 N m/s gradient) delivers:
the 18 deg square wave overshoots 11-12 %; at 20 rad/s 0.4 %, with the same 0.09 s rise
(the torque gradient sets it).  The cascade keeps 30 rad/s: at 25 or 20 rad/s the 9 m/s
lane of bank-lanes loses stability (0.75 m, 2.2 m off).  docs/paper_results.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from ..numeric import FrozenParams, isfinite, new_tuple


@dataclass(frozen=True)
class ReferenceParams(FrozenParams):
    bandwidth: float = 30.0     # w, rad/s: 10-90 % rise time 3.36/w = 0.11 s
    max_rate: float = 12.0      # rad/s, bound on theta_r' (the EPS reaches about 11 rad/s)
    angle_bandwidth: float = 20.0   # w in angle mode, rad/s (module doc)

    def __post_init__(self) -> None:
        for name in ("bandwidth", "max_rate", "angle_bandwidth"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and isfinite(value) and value > 0.0):
                raise ValueError(f"reference.{name} must be positive, got {value!r}")


class Reference(NamedTuple):
    angle: float
    rate: float
    acc: float


class ReferenceFilter:
    """`bandwidth`: the w to use (default params.bandwidth; the chain's angle mode passes
    params.angle_bandwidth)."""

    def __init__(self, params: ReferenceParams = ReferenceParams(), bandwidth: float | None = None) -> None:
        self.params = params
        self.bandwidth = params.bandwidth if bandwidth is None else bandwidth
        self._dt = -1.0
        self.reset()

    def reset(self, angle: float = 0.0) -> None:
        self.angle = angle
        self.rate = 0.0

    def _discretise(self, dt: float) -> None:
        w = self.bandwidth
        e = math.exp(-w * dt)
        # Phi = exp(A dt) for A = [[0, 1], [-w^2, -2w]], Gamma = (integral of exp(A s) ds) [0, w^2]';
        # shift invariance (Phi11 + Gamma1 = 1, Phi21 + Gamma2 = 0) lets the step use u - theta_r.
        self._p12, self._p22 = e * dt, e * (1.0 - w * dt)
        self._g1, self._g2 = 1.0 - e * (1.0 + w * dt), w * w * dt * e
        self._w2, self._2w = w * w, 2.0 * w
        self._dt = dt

    def step(self, dt: float, target: float) -> Reference:
        if not (dt > 0.0 and isfinite(target + dt)):
            return new_tuple(Reference, (self.angle, self.rate, 0.0))
        if dt != self._dt:
            self._discretise(dt)
        a = self.angle
        u = target - a
        new_a = a + self._p12 * self.rate + self._g1 * u
        new_r = self._p22 * self.rate + self._g2 * u
        limit = self.params.max_rate
        if new_r > limit:
            new_r = limit
        elif new_r < -limit:
            new_r = -limit
        self.angle, self.rate = new_a, new_r
        return new_tuple(Reference, (new_a, new_r, self._w2 * (target - new_a) - self._2w * new_r))

