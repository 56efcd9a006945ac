"""The merge path: how the path errors at an engagement reach the TTC (pure).

Engaged off the path (after a hand-over, a fault, a drift), the TTC would see a step in
its errors and command the ISO 11270 limits at once; the lateral limiter then cuts the
command, and the high-gain loop behind the cut goes into a limit cycle (fault-bus-silent:
1.1 m off and drifting at 0.9 m/s when re-engaged, then +-27 deg at the wheel and
+-0.8 m about the path for as long as it ran).  Instead the TTC tracks a virtual path that
starts at the car, with its offset, heading and curvature at the engagement, and joins the
real path along a quintic in the distance x driven since:

    m(x) = e0 A(s) + p0 X B(s) + k0 X^2 C(s),   s = x / X in [0, 1]
    A = 1 - 10 s^3 + 15 s^4 - 6 s^5,   B = s - 6 s^3 + 8 s^4 - 3 s^5,   C = (s^2 - 3 s^3 + 3 s^4 - s^5) / 2

(quintic Hermite: m, m', m'' are e0, p0, k0 at s = 0 and zero at s = 1), with the path
errors' kinematics d(e_y)/dx = e_psi, d(e_psi)/dx = kappa - r/v: e0 = e_y, p0 = e_psi,
k0 = kappa - r/v at the engagement.  The TTC gets e_y - m, e_psi - m', kappa - m'' and
kappa_rate - v m''' (so at the engagement it sees no error and the car's own curvature).

The merge length X is the shortest X_min * 1.1^n (X_min = v * min_time) whose merge needs
at most max_accel and max_jerk of its own,

    v^2 (|e0| a2 / X^2 + |p0| b2 / X) <= max_accel,   v^3 (|e0| a3 / X^3 + |p0| b3 / X^2 + |k0| c3 / X) <= max_jerk,

a2 = max|A''|, b2 = max|B''|, a3 = max|A'''|, b3 = max|B'''|, c3 = max|C'''| over [0, 1]
(v^2 |k0| is the car's curvature mismatch at the start, which no X changes), and at most
v * max_time.  Defaults: half the ISO bounds, so the TTC's own corrections fit beside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from ..numeric import FrozenParams

# Extremes of the basis functions' derivatives over [0, 1] (tests/test_merge.py checks them on a grid).
A2, B2 = 10.0 / math.sqrt(3.0), 3.9403
A3, B3, C3 = 60.0, 36.0, 9.0
_GROW = 1.1


@dataclass(frozen=True)
class MergeParams(FrozenParams):
    max_accel: float = 1.5    # m/s^2 the merge itself may need (ISO 11270: 3.0 in all)
    max_jerk: float = 2.5     # m/s^3 (ISO 11270: 5.0)
    min_time: float = 1.0     # s, the shortest merge
    max_time: float = 10.0    # s, the longest (then the bounds give way)
    min_speed: float = 1.0    # m/s: engaged slower, no merge (it would hardly advance)

    def __post_init__(self) -> None:
        for name in ("max_accel", "max_jerk", "min_time", "max_time", "min_speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"merge.{name} must be a finite number > 0, got {value!r}")
        if self.max_time < self.min_time:
            raise ValueError(f"merge.max_time must be >= merge.min_time ({self.min_time:g} s), got {self.max_time!r}")


class MergeOffset(NamedTuple):
    m: float       # m, the part of e_y that is the merge's
    m1: float      # rad, of e_psi (dm/dx)
    m2: float      # 1/m, of kappa (d2m/dx2)
    m3: float      # 1/m^2, d3m/dx3 (kappa_rate's part is v * m3)


_NONE = MergeOffset(0.0, 0.0, 0.0, 0.0)


def merge_length(e0: float, p0: float, k0: float, v: float, params: MergeParams) -> float:
    """X (m) for a merge from (e0, p0, k0) at v (m/s): the shortest that meets the bounds."""
    x = v * params.min_time
    x_max = v * params.max_time
    v2, v3 = v * v, v * v * v
    e, p, k = abs(e0), abs(p0), abs(k0)
    while x < x_max and (v2 * (e * A2 / (x * x) + p * B2 / x) > params.max_accel
                         or v3 * (e * A3 / (x * x * x) + p * B3 / (x * x) + k * C3 / x) > params.max_jerk):
        x *= _GROW
    return x if x < x_max else x_max


class MergePath:
    """start() at an engagement, step() every tick after it: the offset to take off the path errors."""

    def __init__(self, params: MergeParams = MergeParams()) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        self._x = self._length = 0.0       # m driven since the start, merge length (0: no merge)
        self._c = (0.0, 0.0, 0.0)          # e0, p0 X, k0 X^2

    @property
    def length(self) -> float:
        """m, the merge length of the current merge (0 when none is running)."""
        return self._length

    def start(self, e0: float, p0: float, k0: float, v: float) -> MergeOffset:
        """Begin a merge from the errors at the engagement; non-finite or v < min_speed: no merge."""
        if not (math.isfinite(e0 + p0 + k0 + v) and v >= self.params.min_speed):
            self.reset()
            return _NONE
        x = merge_length(e0, p0, k0, v, self.params)
        self._x, self._length, self._c = 0.0, x, (e0, p0 * x, k0 * x * x)
        return MergeOffset(e0, p0, k0, self._m3(0.0))

    def step(self, dt: float, v: float) -> MergeOffset:
        """Advance by v * dt (dt, v not finite or negative: no progress) and return the offset."""
        length = self._length
        if length == 0.0:
            return _NONE
        d = v * dt
        if d > 0.0 and d < math.inf:
            self._x += d
        s = self._x / length
        if s >= 1.0:
            self.reset()
            return _NONE
        e0, px, kx = self._c
        s2 = s * s
        s3 = s2 * s
        s4 = s3 * s
        s5 = s4 * s
        m = (e0 * (1.0 - 10.0 * s3 + 15.0 * s4 - 6.0 * s5) + px * (s - 6.0 * s3 + 8.0 * s4 - 3.0 * s5)
             + kx * 0.5 * (s2 - 3.0 * s3 + 3.0 * s4 - s5))
        m1 = (e0 * (-30.0 * s2 + 60.0 * s3 - 30.0 * s4) + px * (1.0 - 18.0 * s2 + 32.0 * s3 - 15.0 * s4)
              + kx * 0.5 * (2.0 * s - 9.0 * s2 + 12.0 * s3 - 5.0 * s4)) / length
        m2 = (e0 * (-60.0 * s + 180.0 * s2 - 120.0 * s3) + px * (-36.0 * s + 96.0 * s2 - 60.0 * s3)
              + kx * 0.5 * (2.0 - 18.0 * s + 36.0 * s2 - 20.0 * s3)) / (length * length)
        return MergeOffset(m, m1, m2, self._m3(s))

    def _m3(self, s: float) -> float:
        e0, px, kx = self._c
        length = self._length
        return ((e0 * (-60.0 + 360.0 * s - 360.0 * s * s) + px * (-36.0 + 192.0 * s - 180.0 * s * s)
                 + kx * 0.5 * (-18.0 + 72.0 * s - 60.0 * s * s)) / (length * length * length))
