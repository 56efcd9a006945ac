"""Backstepping (BS) trajectory tracking controller (seed 5.2, eqs. 5.9-5.38, corrected).

Design model (5.7): side slip neglected, v constant, psi'' = a22/v*psi' + b2*delta.
Its exact strict-feedback form (erratum 2; the seed's 5.8 is not exact and has
theta2 with the wrong sign) is

    x1 = e_y [m],  x2 = v*(e_psi - beta_ref) [m/s],  x3 = -v*psi' [m/s^2]
    theta1 = v^2*kappa [m/s^2],  theta2 = a22/v [1/s],  u = -v*b2*delta [m/s^3]
    x1' = x2,  x2' = x3 + theta1,  x3' = theta2*x3 + u

with beta_ref the heading reference of 5.35-5.38 (``slip_reference``).  The law
(5.9-5.27 with these signs):

    z1 = x1,  z2 = x2 + c1*x1,  alpha2 = -(1 + c1*c2)*x1 - (c1 + c2)*x2 - theta1
    z3 = x3 - alpha2
    alpha2' = -(1 + c1*c2)*x2 - (c1 + c2)*(x3 + theta1) - theta1',  theta1' = v^2*kappa'
    u = -z2 - c3*z3 - theta2*x3 + alpha2'   =>   V3' = -c1*z1^2 - c2*z2^2 - c3*z3^2

The law's own steady state (z = 0, constant kappa) is delta = -a22*kappa/b2; the
named feedforward replaces it: delta_des = -u/(v*b2) + ff(kappa) + a22*kappa/b2.
Derivation: docs/derivations/ttc.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..numeric import FrozenParams, new_tuple
from ..models.vehicle import VehicleParams
from .feedforward import FEEDFORWARDS, Feedforward, SteadyStateGains, SteerModel
from .interfaces import TTCInput, TTCOutput

SLIP_REFERENCES = ("none", "steady_state", "measured")
_isfinite = math.isfinite


def check_common(prefix: str, c1: float, c2: float, c3: float, feedforward: str,
                 slip_reference: str, min_speed: float, slip_references: tuple[str, ...] = SLIP_REFERENCES) -> None:
    """Validation shared by the BS and ABS parameter sets."""
    for name, value in (("c1", c1), ("c2", c2), ("c3", c3), ("min_speed", min_speed)):
        if not (_isfinite(value) and value > 0.0):
            raise ValueError(f"{prefix}.{name} must be > 0, got {value!r}")
    if feedforward not in FEEDFORWARDS:
        raise ValueError(f"{prefix}.feedforward must be one of {FEEDFORWARDS}, got {feedforward!r}")
    if slip_reference not in slip_references:
        raise ValueError(f"{prefix}.slip_reference must be one of {slip_references}, got {slip_reference!r}")


@dataclass(frozen=True)
class BSParams(FrozenParams):
    c1: float = 5.0             # 1/s, Lyapunov coefficients (5.2 gives none; same as ABSParams:
    c2: float = 5.0             # 1/s   faster gains lose stability behind the SAC and a 30 ms EPS lag,
    c3: float = 3.0             # 1/s   docs/derivations/ttc.md section 8)
    feedforward: str = "steady_state"    # one of FEEDFORWARDS
    slip_reference: str = "steady_state"  # beta_ref: "none" (0), "steady_state" (beta_ss(kappa, v), 5.35),
    #                                       "measured" (TTCInput.beta, the EKF estimate)
    min_speed: float = 1.0      # m/s, below it the step is invalid (the law divides by v)

    def __post_init__(self) -> None:
        check_common("bs", self.c1, self.c2, self.c3, self.feedforward, self.slip_reference, self.min_speed)


class BSTracker:
    """BS TTC with known theta1 (measured kappa), theta2 and b2 (from ``vehicle``)."""

    def __init__(
        self,
        params: BSParams = BSParams(),
        vehicle: VehicleParams = VehicleParams(),
        steer_model: SteerModel | None = None,
    ) -> None:
        self.params = params
        c = vehicle.coefficients()
        c1, c2, c3 = params.c1, params.c2, params.c3
        self._c1, self._c3 = c1, c3
        self._k1 = 1.0 + c1 * c2
        self._c12 = c1 + c2
        self._a22 = c.a22
        self._inv_b2 = 1.0 / c.b2
        self._design_gain = -c.a22 / c.b2
        self._ff = Feedforward(params.feedforward, vehicle, self._design_gain, steer_model)
        self._ss = SteadyStateGains(vehicle)
        self._slip = SLIP_REFERENCES.index(params.slip_reference)
        self.reset()

    def reset(self) -> None:
        self.last_delta = 0.0

    def step(self, dt: float, inp: TTCInput, adapt: bool = True, integrate: bool | None = None) -> TTCOutput:
        e_y, e_psi, kappa, kappa_rate, v, yaw_rate, beta, _, bank = inp
        if not (_isfinite(e_y + e_psi + kappa + kappa_rate + v + yaw_rate + beta + dt)
                and dt > 0.0 and v >= self.params.min_speed):
            return TTCOutput(self.last_delta, False)
        q = v * v
        if self._slip == 1:
            ss = self._ss
            beta_ref = (ss.b0 + ss.b1 * q) * kappa + ss.bf * bank
        elif self._slip == 2:
            beta_ref = beta
        else:
            beta_ref = 0.0
        c12, k1 = self._c12, self._k1
        x1 = e_y
        x2 = v * (e_psi - beta_ref)
        x3 = -v * yaw_rate
        theta1 = q * kappa
        z2 = x2 + self._c1 * x1
        alpha2 = -k1 * x1 - c12 * x2 - theta1
        z3 = x3 - alpha2
        alpha2_rate = -k1 * x2 - c12 * (x3 + theta1) - q * kappa_rate
        u = -z2 - self._c3 * z3 - self._a22 / v * x3 + alpha2_rate
        ff = self._ff.steer(kappa, kappa_rate, v, bank)
        delta = -u * self._inv_b2 / v + ff - self._design_gain * kappa
        self.last_delta = delta
        return new_tuple(TTCOutput, (delta, True, math.nan, 0.5 * (x1 * x1 + z2 * z2 + z3 * z3), ff))
