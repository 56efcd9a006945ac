"""Single-track (bicycle) model with road bank force and varying speed (eqs. 2.1-2.13).

Signs follow ISO 8855: y to the left, yaw rate and road-wheel angle positive to
the left.  The bank force F_b = m*g*sin(theta) is positive when gravity pulls the
car to the left in the road plane (road surface lower on the left).

Equations (derived again in docs/derivations.md, section 1):

    m*v*(beta' + psi') + m*v'*beta = F_yf + F_yr + F_b           (2.3, 2.12)
    Iz*psi''                       = lf*F_yf - lr*F_yr           (2.4)
    F_yf = Cf*alpha_f,  alpha_f = delta - beta - lf*psi'/v       (2.5, 2.7)
    F_yr = Cr*alpha_r,  alpha_r = -beta + lr*psi'/v              (2.6, 2.8)

which with the coefficients of (2.9)-(2.10) reads

    beta' = a11/v*beta + (a12/v^2 - 1)*psi' + b1/v*delta + F_b/(m*v) - v'/v*beta
    psi'' = a21*beta + a22/v*psi' + b2*delta

(the seed prints a21*beta' in (2.10): it is a21*beta).  An accelerometer measures
the specific force, i.e. the tire forces over mass, not the bank force:

    a_y,meas = (F_yf + F_yr)/m = a11*beta + a12/v*psi' + b1*delta     (erratum 3)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from ..numeric import FrozenParams

G = 9.80665  # m/s^2


class BicycleCoefficients(NamedTuple):
    """The lumped coefficients under (2.10)."""

    a11: float  # -(Cf + Cr)/m            [N/rad/kg = m/s^2/rad]
    a12: float  # (Cr*lr - Cf*lf)/m       [m^2/s^2/rad]
    a21: float  # (Cr*lr - Cf*lf)/Iz      [1/s^2]
    a22: float  # -(Cr*lr^2 + Cf*lf^2)/Iz [m/s^2/rad]: a22/v is in 1/s
    b1: float   # Cf/m                    [m/s^2/rad]
    b2: float   # Cf*lf/Iz                [1/s^2]


@dataclass(frozen=True)
class VehicleParams(FrozenParams):
    """Mid-size sedan defaults (about 1.6 t, 2.8 m wheelbase, slightly understeering).

    steer_compliance: the aligning moment twists the torsion bar, gear and tie rods, so the road
    wheels turn less than theta/i_s by about K_c*a_y (the front force is m*lr/L*a_y in steady
    cornering): K_c = (t_p + t_m)*m*lr/(L*i_s^2*k) with the trail t_p + t_m at zero slip and the
    gear stiffness k at the pinion.  The default is the emulated car's (hil/eps.py k = 600 N m/rad,
    models/tire.py 0.03 + 0.02 m): 3.386e-4 rad/(m/s^2), a tenth of its tyres' K_us.  The chain
    (chain.py) turns the measured angle into the road-wheel angle and its command back with it;
    the emulator ignores the field (its compliance is the gear's spring).  0: a rigid steering.

    roll_gradient: the body rolls k per m/s^2 of lateral (tyre) acceleration, typically
    0.005-0.012 rad/(m/s^2) (3-7 deg/g), and an accelerometer fixed to it reads a_y*(1 + g*k)
    (small angles; `lat_accel_gain`).  The chain and the sensor plausibility divide the reading by
    that gain; the emulator's accelerometer applies it.  0 (the default, and the emulated car's):
    a body that does not roll (docs/derivations/vehicle.md: 0.5 deg/(m/s^2) unmodelled puts the
    19 deg bank 1 deg off)."""

    mass: float = 1600.0           # kg
    yaw_inertia: float = 2500.0    # kg m^2 (Iz)
    lf: float = 1.2                # m, CG to front axle
    lr: float = 1.6                # m, CG to rear axle
    cf: float = 100_000.0          # N/rad, front axle cornering stiffness
    cr: float = 120_000.0          # N/rad, rear axle cornering stiffness
    steering_ratio: float = 15.0   # steering-wheel (pinion) angle / road-wheel angle
    steer_compliance: float = 3.386e-4   # rad/(m/s^2), K_c: road-wheel angle the steering gives up per
                                   #   m/s^2 of lateral acceleration (delta = theta/i_s - K_c*a_y; below)
    roll_gradient: float = 0.0     # rad/(m/s^2), k: body roll per m/s^2 of lateral acceleration (above)
    min_speed: float = 1.0         # m/s, below it the 1/v terms are held at this speed

    def __post_init__(self) -> None:
        for name in ("mass", "yaw_inertia", "lf", "lr", "cf", "cr", "steering_ratio", "min_speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"vehicle.{name} must be a positive finite number, got {value!r}")
        if not (math.isfinite(self.steer_compliance) and self.steer_compliance >= 0.0):
            raise ValueError(f"vehicle.steer_compliance must be finite and >= 0, got {self.steer_compliance!r}")
        if not (math.isfinite(self.roll_gradient) and 0.0 <= self.roll_gradient <= 0.05):
            raise ValueError(f"vehicle.roll_gradient must be in [0, 0.05] rad/(m/s^2), got {self.roll_gradient!r}")

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr

    @property
    def lat_accel_gain(self) -> float:
        """What a body-fixed accelerometer reads per m/s^2 of lateral acceleration: 1 + g*roll_gradient."""
        return 1.0 + G * self.roll_gradient

    def coefficients(self) -> BicycleCoefficients:
        m, iz, lf, lr, cf, cr = self.mass, self.yaw_inertia, self.lf, self.lr, self.cf, self.cr
        return BicycleCoefficients(
            a11=-(cf + cr) / m,
            a12=(cr * lr - cf * lf) / m,
            a21=(cr * lr - cf * lf) / iz,
            a22=-(cr * lr * lr + cf * lf * lf) / iz,
            b1=cf / m,
            b2=cf * lf / iz,
        )

    def understeer_gradient(self) -> float:
        """K_us in rad/(m/s^2): delta_ss = L*kappa + K_us*v^2*kappa (the tyres')."""
        return self.mass / self.wheelbase * (self.lr / self.cf - self.lf / self.cr)

    def yaw_term(self) -> float:
        """K_r in s: delta = L*r/v + K_us*a_y + K_r*r' in the transient (estimation/stiffness.py)."""
        return self.yaw_inertia / self.wheelbase * (1.0 / self.cf + 1.0 / self.cr)

    def steer_gradient(self) -> float:
        """K_us + K_c: the understeer the steering-wheel angle shows, theta_ss/i_s = L*kappa + (K_us + K_c)*a_y."""
        return self.understeer_gradient() + self.steer_compliance


class SteadyCornering(NamedTuple):
    delta: float  # road-wheel angle, rad
    beta: float   # body side slip, rad


def steady_state(c: BicycleCoefficients, v: float, kappa: float) -> SteadyCornering:
    """Steady cornering on curvature kappa at speed v: (5.33) solved for delta and beta.

    delta_ss = (a21*(a12 - v^2)/a11 - a22) / (b2 - a21*b1/a11) * kappa      (5.34, corrected:
    the seed drops the factor a21 in the first term, which is dimensionally wrong)
    beta_ss  = -(b1*delta_ss + (a12 - v^2)*kappa) / a11                     (5.35)
    """
    v2 = v * v
    delta = (c.a21 * (c.a12 - v2) / c.a11 - c.a22) / (c.b2 - c.a21 * c.b1 / c.a11) * kappa
    beta = -(c.b1 * delta + (c.a12 - v2) * kappa) / c.a11
    return SteadyCornering(delta, beta)


def tire_forces(p: VehicleParams, beta: float, yaw_rate: float, v: float, delta: float) -> tuple[float, float]:
    """Linear axle lateral forces F_yf, F_yr (2.5)-(2.8)."""
    v = max(v, p.min_speed)
    alpha_f = delta - beta - p.lf * yaw_rate / v
    alpha_r = -beta + p.lr * yaw_rate / v
    return p.cf * alpha_f, p.cr * alpha_r


def derivatives(
    p: VehicleParams,
    beta: float,
    yaw_rate: float,
    v: float,
    delta: float,
    bank_force: float = 0.0,
    v_dot: float = 0.0,
) -> tuple[float, float]:
    """(beta', psi'') of the bicycle model with bank force and varying speed (2.12, 2.10)."""
    v = max(v, p.min_speed)
    fyf, fyr = tire_forces(p, beta, yaw_rate, v, delta)
    beta_dot = (fyf + fyr + bank_force) / (p.mass * v) - yaw_rate - v_dot / v * beta
    yaw_acc = (p.lf * fyf - p.lr * fyr) / p.yaw_inertia
    return beta_dot, yaw_acc


def measured_lateral_accel(p: VehicleParams, beta: float, yaw_rate: float, v: float, delta: float) -> float:
    """What a body-fixed accelerometer reads: (F_yf + F_yr)/m (erratum 3)."""
    fyf, fyr = tire_forces(p, beta, yaw_rate, v, delta)
    return (fyf + fyr) / p.mass


def bank_force(p: VehicleParams, bank_angle: float) -> float:
    """F_b = m*g*sin(theta) (2.12)."""
    return p.mass * G * math.sin(bank_angle)


def bank_angle(p: VehicleParams, force: float) -> float:
    """theta = asin(F_b/(m*g)), clipped to the asin domain."""
    s = force / (p.mass * G)
    return math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))


def path_error_derivatives(
    v: float, beta: float, yaw_rate: float, e_y: float, e_psi: float, kappa: float
) -> tuple[float, float]:
    """Frenet errors with respect to the path (exact forms of 5.4, 5.5), "path minus vehicle".

    e_y   : lateral offset of the path from the CG, positive when the path is to the left
    e_psi : path heading minus vehicle heading, positive when the path turns left of the car

        e_y'   = v*sin(e_psi - beta)                               (5.5: v*e_psi - v*beta)
        e_psi' = v*kappa*cos(e_psi - beta)/(1 + kappa*e_y) - psi'  (5.4: v*kappa - psi')
    """
    return v * math.sin(e_psi - beta), v * kappa * math.cos(e_psi - beta) / (1.0 + kappa * e_y) - yaw_rate
