"""The emulated car body: bicycle model with bank force, speed profile and tire saturation.

The equations are those of lateral_can.models.vehicle (2.3, 2.4, 2.12 with varying speed)
with smoothly saturating axle forces F = mu*F_z*tanh(C*alpha/(mu*F_z)) (the linear
model's slope at small slip), the Pacejka aligning moment of lateral_can.models.tire
(3.8-3.10) at the pinion, and the exact Frenet path errors ("path minus vehicle") of
models.vehicle.path_error_derivatives.  Integrated with Heun's method over a body step
(5 ms in the emulator), the inputs taken at both ends of the step.

On a hoist (``hoist=True``: the wheels off the ground) the tires carry no force and
the steering no aligning moment: forces() is zero and the body does not move.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from lateral_can.models.tire import TireParams
from lateral_can.models.vehicle import G, VehicleParams
from lateral_can.numeric import FrozenParams

_new = tuple.__new__


@dataclass(frozen=True)
class CarParams(FrozenParams):
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    tire: TireParams = field(default_factory=TireParams)
    friction_coefficient: float = 1.0   # mu: each axle's force saturates at mu*F_z
    track_width: float = 1.6            # m, for the wheel speeds

    def __post_init__(self) -> None:
        for name in ("friction_coefficient", "track_width"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"car.{name} must be > 0, got {value!r}")


class Forces(NamedTuple):
    fyf: float          # N, front axle lateral force
    fyr: float          # N, rear axle
    alpha_f: float      # rad, front slip angle
    aligning: float     # N m, aligning moment at the pinion (positive opposes a positive steer)
    aligning_slope: float  # N m/rad, d aligning / d rack angle (pinion scale), body state held


_HOISTED = Forces(0.0, 0.0, 0.0, 0.0, 0.0)


class Body:
    """The body state (beta, psi', e_y, e_psi, distance) and its integration.

    step() is Heun's method over one body step h with the inputs at both ends (road
    sample and road-wheel angle); its first stage reuses the forces at the start state,
    and it returns the forces at the new state (the next step's first stage).  The
    emulator steps it at 200 Hz: h*|lambda| <= 0.7 for the fastest eigenvalue (about
    140 1/s at 1 m/s, 10-30 1/s at road speeds), inside Heun's real-axis stability limit
    of 2; against 1 kHz the error is below 1e-3 of the response (tests/test_hil_plant.py)."""

    def __init__(self, params: CarParams = CarParams(), hoist: bool = False) -> None:
        self.params = params
        self.hoist = hoist
        vp = params.vehicle
        fz_f = vp.mass * G * vp.lr / vp.wheelbase
        fz_r = vp.mass * G * vp.lf / vp.wheelbase
        mu = params.friction_coefficient
        self._fmax_f, self._fmax_r = mu * fz_f, mu * fz_r
        self._k = (vp.mass, vp.yaw_inertia, vp.lf, vp.lr, vp.cf / (mu * fz_f), vp.cr / (mu * fz_r), vp.min_speed,
                   self._fmax_f, self._fmax_r, vp.mass * G)
        t = params.tire
        self._trail = (t.trail_d, t.trail_c, t.trail_b, t.trail_e, t.mechanical_trail)
        self._ratio = vp.steering_ratio
        self.reset()

    def reset(self, beta: float = 0.0, yaw_rate: float = 0.0, e_y: float = 0.0, e_psi: float = 0.0) -> None:
        self.beta, self.yaw_rate, self.e_y, self.e_psi = beta, yaw_rate, e_y, e_psi
        self.distance = 0.0

    def forces(self, v: float, delta: float) -> Forces:
        """Axle forces, the aligning moment (3.8-3.10: (t_p + t_m)*F_yf / ratio, as
        models.tire.pinion_aligning_moment) and its slope in the rack angle, at the current state."""
        if self.hoist:
            return _HOISTED
        m, iz, lf, lr, sf, sr, vmin, fmf, fmr, _ = self._k
        v = v if v > vmin else vmin
        alpha_f = delta - self.beta - lf * self.yaw_rate / v
        th = math.tanh(sf * alpha_f)
        fyf = fmf * th
        fyr = fmr * math.tanh(sr * (lr * self.yaw_rate / v - self.beta))
        d, c, b, e, tm = self._trail
        ba = b * alpha_f
        u = ba - e * (ba - math.atan(ba))
        cu = c * math.atan(u)
        trail = d * math.cos(cu) + tm
        # d tau_a / d alpha_f, and d alpha_f / d rack = 1/ratio
        d_trail = -d * math.sin(cu) * c / (1.0 + u * u) * (b - e * (b - b / (1.0 + ba * ba)))
        ratio = self._ratio
        slope = (d_trail * fyf + trail * fmf * sf * (1.0 - th * th)) / (ratio * ratio)
        return _new(Forces, (fyf, fyr, alpha_f, trail * fyf / ratio, slope))

    def step(self, h: float, road0: tuple, road1: tuple, delta1: float, f0: Forces) -> Forces:
        """Heun over h.  road0, road1: (v, v_dot, kappa, kappa_rate, bank, ...) at the start
        and the end (hil.road.RoadSample); delta1: the road-wheel angle at the end; f0: forces()
        at the start state (road0's speed, the start angle).  Returns forces() at the end."""
        if self.hoist:
            return _HOISTED
        m, iz, lf, lr, sf, sr, vmin, fmf, fmr, mg = self._k
        v0, a0, k0, _, b0 = road0[:5]
        v1, a1, k1, _, b1 = road1[:5]
        beta, r, ey, ep = self.beta, self.yaw_rate, self.e_y, self.e_psi
        vv = v0 if v0 > vmin else vmin
        fyf, fyr = f0[0], f0[1]
        s = ep - beta
        d1b = (fyf + fyr + mg * math.sin(b0)) / (m * vv) - r - a0 / vv * beta
        d1r = (lf * fyf - lr * fyr) / iz
        d1y = v0 * math.sin(s)
        d1p = v0 * k0 * math.cos(s) / (1.0 + k0 * ey) - r
        b2, r2, y2, p2 = beta + h * d1b, r + h * d1r, ey + h * d1y, ep + h * d1p
        vv = v1 if v1 > vmin else vmin
        fyf = fmf * math.tanh(sf * (delta1 - b2 - lf * r2 / vv))
        fyr = fmr * math.tanh(sr * (lr * r2 / vv - b2))
        s = p2 - b2
        hh = 0.5 * h
        self.beta = beta + hh * (d1b + (fyf + fyr + mg * math.sin(b1)) / (m * vv) - r2 - a1 / vv * b2)
        self.yaw_rate = r + hh * (d1r + (lf * fyf - lr * fyr) / iz)
        self.e_y = ey + hh * (d1y + v1 * math.sin(s))
        self.e_psi = ep + hh * (d1p + v1 * k1 * math.cos(s) / (1.0 + k1 * y2) - r2)
        self.distance += hh * (v0 + v1)
        return self.forces(v1, delta1)
