"""Self-aligning moment with a Pacejka pneumatic trail (eqs. 3.8-3.10).

    tau_a = (t_p + t_m) * F_yf                                           (3.8)
    alpha_f = delta - beta - lf*psi'/v                                   (3.9)
    t_p = D*cos(C*atan(B*alpha - E*(B*alpha - atan(B*alpha))))           (3.10)

(3.8) is the moment about the kingpin; through an ideal steering gear of ratio
i_s (pinion angle / road-wheel angle) it reaches the pinion divided by i_s, which
is the tau_a of the EPS model (3.1).  The trail coefficients are illustrative
values for a passenger-car tire: 3 cm at zero slip, falling to zero near 8.7 deg.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..numeric import FrozenParams


@dataclass(frozen=True)
class TireParams(FrozenParams):
    trail_d: float = 0.03        # D_T, m: pneumatic trail at zero slip
    trail_c: float = 1.2         # C_T
    trail_b: float = 19.0        # B_T, 1/rad
    trail_e: float = -0.5        # E_T
    mechanical_trail: float = 0.02  # t_m, m (caster)


def pneumatic_trail(p: TireParams, alpha: float) -> float:
    """t_p(alpha) of (3.10), in m."""
    ba = p.trail_b * alpha
    return p.trail_d * math.cos(p.trail_c * math.atan(ba - p.trail_e * (ba - math.atan(ba))))


def kingpin_moment(p: TireParams, alpha_f: float, fyf: float) -> float:
    """tau_a = (t_p + t_m)*F_yf about the kingpin, N m (3.8).  Positive opposes a positive steer."""
    return (pneumatic_trail(p, alpha_f) + p.mechanical_trail) * fyf


def pinion_aligning_moment(p: TireParams, alpha_f: float, fyf: float, steering_ratio: float) -> float:
    """The aligning moment as it loads the pinion: kingpin moment / steering ratio."""
    return kingpin_moment(p, alpha_f, fyf) / steering_ratio
