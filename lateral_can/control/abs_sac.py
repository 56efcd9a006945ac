"""Adaptive backstepping (ABS) steering angle controller (seed 4.3.1, eqs. 4.26-4.46).

Design model (4.26), x1 = theta, x2 = theta', u = tau_p:

    x1' = x2,   x2' = -phi1*x2 - phi2 + b2*u,
    phi1 = b/J,  phi2 = (F*sgn(x2) + tau_a)/J,  b2 = 1/J,  p2 = 1/b2 = J.

Errors z1 = x1 - y_r (4.27), z2 = x2 + c1*z1 - y_r' (4.28 with alpha1 = -c1*z1),
control (4.39) u = p2_hat*ubar with ubar = -z1 - c2*z2 + phi1_hat*x2 + phi2_hat
+ alpha1' + y_r'' and alpha1' = c1*(c1*z1 - z2) (4.35).  Update laws from (4.41):

    phi1_hat' = -(1/gamma1)*x2*z2,  phi2_hat' = -(1/gamma2)*z2,  p2_hat' = -(1/gamma3)*ubar*z2

(sign(b2) = +1 since J > 0).  Correction to the seed: its x-domain laws (4.44)-(4.45)
have the opposite sign and (4.45) uses gamma1 where gamma2 belongs (DESIGN.md
erratum 1); the z-domain laws above are the ones that give V2' = -c1*z1^2 - c2*z2^2,
see docs/derivations/abs_sac.md.  Addition (erratum 5): projection of every estimate
onto a box in which the frozen 100 Hz loop stays stable, a dead zone on |z2|,
optional sigma-modification (leakage of phi1_hat and p2_hat towards nominal) and no
adaptation while the torque saturates (4.40 assumes u = p2_hat*ubar was applied).
The runtime controller integrates the update laws with forward Euler over each dt.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from ..models.eps import EpsParams
from ..numeric import FrozenParams, isfinite, new_tuple
from .interfaces import SACInput, SACOutput


def abs_law(
    c1: float, c2: float, g1: float, g2: float, g3: float,
    x1: float, x2: float, yr: float, yr_d: float, yr_dd: float,
    phi1_hat: float, phi2_hat: float, p2_hat: float,
) -> tuple[float, float, float, float, float, float]:
    """Control law (4.39) and the corrected update laws of (4.41), as a pure function.

    g1, g2, g3 are the adaptation rates 1/gamma1, 1/gamma2, 1/gamma3.  Returns
    (u, z1, z2, phi1_hat', phi2_hat', p2_hat') with no projection or dead zone.
    """
    z1 = x1 - yr
    z2 = x2 + c1 * z1 - yr_d
    ubar = -z1 - c2 * z2 + phi1_hat * x2 + phi2_hat + c1 * (c1 * z1 - z2) + yr_dd
    return p2_hat * ubar, z1, z2, -g1 * x2 * z2, -g2 * z2, -g3 * ubar * z2


@dataclass(frozen=True)
class AbsSacParams(FrozenParams):
    c1: float = 40.0                # 1/s, z1 pole (Lyapunov coefficient)
    c2: float = 50.0                # 1/s, z2 damping (Lyapunov coefficient)
    gamma1: float = 0.5             # weight of phi1~^2 in V2; 1/gamma1 = 2 (rad/s)^-2 adaptation rate of b/J
    gamma2: float = 1.0 / 600.0     # weight of phi2~^2 in V2; 1/gamma2 = 600 1/s^2 (the seed tried 20 and 100)
    gamma3: float = 5.0e4           # weight of |b2| p2~^2 in V2; 1/gamma3 = 2e-5 kg m^2 s^3/rad^2
    projection: bool = True         # clip every estimate to its bounds after each update
    phi1_min_ratio: float = 0.5     # phi1_hat bounds as multiples of nominal b/J
    phi1_max_ratio: float = 1.25
    p2_min_ratio: float = 0.25      # p2_hat bounds as multiples of nominal J
    p2_max_ratio: float = 1.5
    disturbance_bound_ratio: float = 1.0  # |phi2_hat| <= ratio * torque_limit / J (nominal)
    dead_zone: float = 0.05         # rad/s, no adaptation while |z2| <= dead_zone
    sigma: float = 0.0              # 1/s, leakage of phi1_hat and p2_hat towards their nominal values
    freeze_when_saturated: bool = True  # no adaptation while |p2_hat*ubar| > torque_limit

    def __post_init__(self) -> None:
        for name in ("c1", "c2", "gamma1", "gamma2", "gamma3", "phi1_min_ratio", "p2_min_ratio",
                     "disturbance_bound_ratio"):
            value = getattr(self, name)
            if not (isfinite(value) and value > 0.0):
                raise ValueError(f"abs_sac.{name} must be > 0 and finite, got {value!r}")
        for name in ("dead_zone", "sigma"):
            value = getattr(self, name)
            if not (isfinite(value) and value >= 0.0):
                raise ValueError(f"abs_sac.{name} must be >= 0 and finite, got {value!r}")
        for lo, hi in (("phi1_min_ratio", "phi1_max_ratio"), ("p2_min_ratio", "p2_max_ratio")):
            if not getattr(self, lo) <= 1.0:
                raise ValueError(f"abs_sac.{lo} must be <= 1 (the nominal value inside the bounds)")
            high = getattr(self, hi)
            if not (isfinite(high) and high >= 1.0):
                raise ValueError(f"abs_sac.{hi} must be finite and >= 1 (the nominal value inside the bounds)")


_INVALID = SACOutput(0.0, False)


class AbsSteeringAngleController:
    """ABS SAC (4.39) with bounded adaptation; implements SteeringAngleController.

    x1 is the measured pinion angle (inp.theta), x2 the observer's rate (inp.obs.rate).
    An invalid observation counts as bad input.  The output reports z2 as `surface` and
    the ABS disturbance estimate tau_d_hat = phi2_hat*p2_hat (N m, friction + load) as
    `disturbance`, both for the estimates that produced this step's torque.  `params` is
    the tuning, `eps` the nominal EPS: initial estimates, projection bounds and torque limit.
    """

    def __init__(self, params: AbsSacParams = AbsSacParams(), eps: EpsParams = EpsParams()) -> None:
        self.params = params
        self.eps = eps
        p = params
        j, b_over_j = eps.inertia, eps.b_over_j
        self._c1, self._c2 = p.c1, p.c2
        self._g1, self._g2, self._g3 = 1.0 / p.gamma1, 1.0 / p.gamma2, 1.0 / p.gamma3
        self._limit = eps.torque_limit
        self._dz, self._sigma, self._freeze = p.dead_zone, p.sigma, p.freeze_when_saturated
        self._phi1_0, self._p2_0 = b_over_j, j
        inf = float("inf")
        if p.projection:
            phi2_max = p.disturbance_bound_ratio * eps.torque_limit / j
            self._phi1_lo, self._phi1_hi = p.phi1_min_ratio * b_over_j, p.phi1_max_ratio * b_over_j
            self._phi2_lo, self._phi2_hi = -phi2_max, phi2_max
            self._p2_lo, self._p2_hi = p.p2_min_ratio * j, p.p2_max_ratio * j
        else:
            self._phi1_lo = self._phi2_lo = self._p2_lo = -inf
            self._phi1_hi = self._phi2_hi = self._p2_hi = inf
        self.reset()

    def reset(self) -> None:
        """Estimates back to the nominal EPS: phi1 = b/J, phi2 = 0, p2 = J."""
        self.phi1_hat, self.phi2_hat, self.p2_hat = self._phi1_0, 0.0, self._p2_0

    def learned_state(self) -> dict[str, float]:
        """The adapted EPS parameters b/J and J (phi2_hat, the present load torque, is not learned)."""
        return {"phi1_hat": self.phi1_hat, "p2_hat": self.p2_hat}

    def load_learned_state(self, state: Mapping[str, float]) -> None:
        """Start from earlier adapted parameters (``learned_state()``), clipped to this controller's bounds."""
        phi1, p2 = float(state["phi1_hat"]), float(state["p2_hat"])
        if not isfinite(phi1 + p2):
            raise ValueError(f"abs_sac learned state must be finite, got phi1_hat={phi1!r}, p2_hat={p2!r}")
        self.phi1_hat = min(max(phi1, self._phi1_lo), self._phi1_hi)
        self.p2_hat = min(max(p2, self._p2_lo), self._p2_hi)

    def step(self, dt: float, inp: SACInput, adapt: bool = True) -> SACOutput:
        x1, x2, yr, yr_d, yr_dd = inp.theta, inp.obs.rate, inp.theta_des, inp.theta_des_rate, inp.theta_des_acc
        if not (dt > 0.0 and isfinite(dt) and isfinite(x1) and isfinite(x2) and isfinite(yr)
                and isfinite(yr_d) and isfinite(yr_dd) and inp.obs.valid):
            return _INVALID
        phi1, phi2, p2 = self.phi1_hat, self.phi2_hat, self.p2_hat
        u, _, z2, r1, r2, r3 = abs_law(self._c1, self._c2, self._g1, self._g2, self._g3,
                                       x1, x2, yr, yr_d, yr_dd, phi1, phi2, p2)
        if not isfinite(u + r1 + r2 + r3):
            return _INVALID
        limit = self._limit
        saturated = u > limit or u < -limit
        torque = limit if u > limit else (-limit if u < -limit else u)
        if adapt and (z2 > self._dz or z2 < -self._dz) and not (saturated and self._freeze):
            s = self._sigma
            if s > 0.0:
                r1 -= s * (phi1 - self._phi1_0)
                r3 -= s * (p2 - self._p2_0)
            n1, n2, n3 = phi1 + dt * r1, phi2 + dt * r2, p2 + dt * r3
            self.phi1_hat = self._phi1_lo if n1 < self._phi1_lo else (self._phi1_hi if n1 > self._phi1_hi else n1)
            self.phi2_hat = self._phi2_lo if n2 < self._phi2_lo else (self._phi2_hi if n2 > self._phi2_hi else n2)
            self.p2_hat = self._p2_lo if n3 < self._p2_lo else (self._p2_hi if n3 > self._p2_hi else n3)
        return new_tuple(SACOutput, (torque, True, z2, phi2 * p2))
