"""Electric power steering as one lumped degree of freedom at the pinion (eq. 3.1).

    J*theta'' + b*theta' + F*sgn(theta') = tau_p - tau_a

theta is the pinion angle, which the steering column carries to the steering
wheel, so theta = steering-wheel angle = steering_ratio * road-wheel angle.
The defaults keep the seed's b/J = 75.415 1/s and its 42 N*m pinion torque limit
(about 1.5 N*m motor torque); J is chosen so that 42 N*m moves the rack about as
fast as a production EPS (b = 3.77 N*m*s/rad: 11 rad/s, 640 deg/s, at full torque).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..numeric import FrozenParams

SEED_B_OVER_J = 75.415  # 1/s, section 4.2.3


@dataclass(frozen=True)
class EpsParams(FrozenParams):
    inertia: float = 0.05                          # J, kg m^2 at the pinion
    damping: float = 0.05 * SEED_B_OVER_J          # b, N m s/rad
    friction: float = 1.0                          # F, N m Coulomb friction
    torque_limit: float = 42.0                     # N m at the pinion (4.2.5)
    friction_smoothing: float = 0.05               # rad/s, width of tanh(theta'/w) used for sgn in simulation

    def __post_init__(self) -> None:
        for name in ("inertia", "damping", "torque_limit", "friction_smoothing"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"eps.{name} must be a positive finite number, got {value!r}")
        if not (math.isfinite(self.friction) and self.friction >= 0.0):
            raise ValueError(f"eps.friction must be a finite number >= 0, got {self.friction!r}")

    @property
    def b_over_j(self) -> float:
        return self.damping / self.inertia


def acceleration(p: EpsParams, rate: float, tau_p: float, tau_a: float) -> float:
    """theta'' of (3.1), with sgn smoothed by tanh over p.friction_smoothing (simulation only)."""
    friction = p.friction * math.tanh(rate / p.friction_smoothing)
    return (tau_p - tau_a - p.damping * rate - friction) / p.inertia
