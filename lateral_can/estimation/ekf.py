"""EKF lateral-state and road-bank observer (seed section 2.2.1, eqs. 2.12-2.18).

State x = [beta, psi', v, F_b] (side slip rad, yaw rate rad/s, speed m/s, bank force N),
bank angle theta = asin(F_b/(m g)).  Derivation and every correction of the seed are in
docs/derivations/ekf.md.  Process model, ISO 8855 signs:

    beta' = a11/v*beta + (a12/v^2 - 1)*psi' + b1/v*delta + F_b/(m*v)      (2.12)
    psi'' = a21*beta + a22/v*psi' + b2*delta                              (2.10, a21*beta)
    v' = 0,  F_b' = 0                                                     (random walks)

Discretisation: trapezoidal (Tustin) for the (beta, psi') pair at the step's speed,
x+ = x + dt*M*f(x) with M = (I - dt/2*A(v))^-1, instead of the Euler step of (2.14):
unconditionally stable (Euler is unstable for dt > 2/|lambda|, about 30 ms at 3 m/s),
second-order accurate and with the same equilibria.  The Jacobian is exact, including
the speed column built from a13 (2.14, corrected: -2*a12*psi'/v^3 and the -b1*delta/v^2
term the seed drops).

Measurements, three sequential scalar updates (R diagonal, no matrix inversion):

    v_meas   = v                                    (added: (2.18) leaves v unobservable)
    psi'_meas = psi'
    a_y,meas = a11*beta + a12/v*psi' + b1*delta     (erratum 3: no F_b, no 1/(m v) term)

with the a_y row [a11, a12/v, -a12*psi'/v^2, 0] (the seed's 2.18 has +a12*psi'/v^2 and
1/m).  The bank is observable through the beta dynamics: a yaw-rate / lateral-accel
pair the flat-road model cannot explain.

Q is given per step of ``q_step`` seconds (the seed's numbers read as per 10 ms step) and
scaled by dt/q_step.  The seed's Q/R/P0 are kept as ``EkfParams.seed()``; the defaults
differ because the seed's Q_beta = 0.01 rad^2 per step is about a hundred times the bank's
signature F_b/(m v)*dt in beta, so with it the bank is explained away as process noise
(13 and 19 deg banks come out about 12 deg low; docs section 6).

Invalid regions (never raises): non-finite input or dt <= 0 returns the held estimate with
valid=False and the state untouched; below ``min_speed`` beta and F_b are held while psi'
and v follow the sensors (valid=False); a covariance blow-up resets the filter
(valid=False, diverged=True).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from ..models.vehicle import G, BicycleCoefficients, VehicleParams, bank_angle
from ..numeric import FrozenParams, isfinite, new_tuple

_asin = math.asin

Vec4 = tuple[float, float, float, float]


@dataclass(frozen=True)
class EkfParams(FrozenParams):
    """Noise model, validity limits and divergence bounds of the observer.

    q: process noise variances per ``q_step`` seconds for (beta rad^2, psi' (rad/s)^2,
       v (m/s)^2, F_b N^2).  r_*: measurement variances.  p0: initial variances.
    max_std: divergence bounds; sum_i P_ii/max_std_i^2 >= 1, a non-positive or non-finite
       variance, or a non-finite state resets the filter.
    """

    q: Vec4 = (1e-7, 1e-6, 4e-4, 2.5e3)
    r_yaw_rate: float = 1e-4        # (rad/s)^2
    r_lat_accel: float = 0.04       # (m/s^2)^2
    r_speed: float = 0.04           # (m/s)^2, wheel-speed based vehicle speed
    p0: Vec4 = (1e-3, 1e-4, 0.04, 4e6)
    q_step: float = 0.01            # s, the step the q entries are per (seed: 100 Hz)
    min_speed: float = 3.0          # m/s, below it the bicycle model is not used
    max_std: Vec4 = (0.5, 5.0, 20.0, 3e4)

    def __post_init__(self) -> None:
        for name in ("q", "p0", "max_std"):
            vec = getattr(self, name)
            if len(vec) != 4:
                raise ValueError(f"ekf.{name} must have 4 entries")
            for i, value in enumerate(vec):
                if not (isfinite(value) and (value > 0.0 or (name == "q" and value == 0.0))):
                    raise ValueError(f"ekf.{name}[{i}] must be a finite number > 0{' (or 0)' if name == 'q' else ''}")
        for name in ("r_yaw_rate", "r_lat_accel", "r_speed", "q_step", "min_speed"):
            value = getattr(self, name)
            if not (isfinite(value) and value > 0.0):
                raise ValueError(f"ekf.{name} must be > 0")

    @classmethod
    def seed(cls) -> "EkfParams":
        """The seed's tuning (2.2.1): Q = diag(0.01, 0.001, 0.001, 1e5), R = diag(1, 100), P0 = I."""
        return cls(q=(0.01, 0.001, 0.001, 1e5), r_yaw_rate=1.0, r_lat_accel=100.0, p0=(1.0, 1.0, 1.0, 1.0))


class EkfOutput(NamedTuple):
    beta: float             # rad, body side slip
    yaw_rate: float         # rad/s
    v: float                # m/s
    bank_force: float       # N, F_b = m g sin(theta), + when the road is lower on the left
    bank_angle: float       # rad
    valid: bool
    diverged: bool          # True on the step the covariance blew up and the filter reset
    nis_yaw_rate: float     # innovation^2/S of the yaw-rate update (0 when no update ran)
    nis_lat_accel: float    # innovation^2/S of the lateral-acceleration update
    bank_force_var: float   # N^2, P[F_b, F_b]
    beta_var: float         # rad^2, P[beta, beta]




class LateralEkf:
    """Side slip, yaw rate, speed and road-bank force from yaw rate, lateral accel and speed.

    step(dt, yaw_rate, lat_accel, speed, delta): measured yaw rate (rad/s), lateral
    acceleration (m/s^2), vehicle speed (m/s), road-wheel angle (rad).  `params` is the
    filter's tuning, `vehicle` the bicycle model it assumes.
    """

    def __init__(self, params: EkfParams = EkfParams(), vehicle: VehicleParams = VehicleParams()) -> None:
        self.params = params
        self._min_speed = params.min_speed
        self._k: tuple[float, ...] = ()
        self.retune(vehicle)
        self.reset()

    def retune(self, vehicle: VehicleParams) -> None:
        """The bicycle model (at construction; later a new one from estimation/stiffness.py, the
        state and P kept); the step constants are rebuilt at the next step."""
        self.vehicle = vehicle
        self._c: BicycleCoefficients = vehicle.coefficients()
        self._inv_mg = 1.0 / (vehicle.mass * G)
        self._dt = -1.0

    def reset(self) -> None:
        """Initial state: x = 0, P = diag(p0); the next good sample sets psi' and v."""
        self.beta = 0.0
        self.yaw_rate = 0.0
        self.v = 0.0
        self.bank_force = 0.0
        p0 = self.params.p0
        # Upper triangle of the symmetric P, index order (beta, psi', v, F_b).
        self._p = (p0[0], 0.0, 0.0, 0.0, p0[1], 0.0, 0.0, p0[2], 0.0, p0[3])
        self._from_sensors = True  # the next model step starts from the measured psi' and v

    @property
    def covariance(self) -> tuple[Vec4, Vec4, Vec4, Vec4]:
        """P as a full 4x4 nested tuple (diagnostics and tests)."""
        p11, p12, p13, p14, p22, p23, p24, p33, p34, p44 = self._p
        return ((p11, p12, p13, p14), (p12, p22, p23, p24), (p13, p23, p33, p34), (p14, p24, p34, p44))

    def _held(self, diverged: bool = False) -> EkfOutput:
        p = self._p
        return EkfOutput(
            self.beta, self.yaw_rate, self.v, self.bank_force, bank_angle(self.vehicle, self.bank_force),
            False, diverged, 0.0, 0.0, p[9], p[0],
        )

    def _set_dt(self, dt: float) -> None:
        """The constants step() unpacks: h = dt/2 times the model coefficients, Q scaled from
        q_step to dt, R, the a_y row coefficients and the divergence bounds."""
        pr = self.params
        s = dt / pr.q_step
        h = 0.5 * dt
        c = self._c
        self._k = (h, h * c.a11, h * c.a12, h * c.a21, h * c.a22, h * c.b1, h * c.b2, h / self.vehicle.mass,
                   *(qi * s for qi in pr.q), pr.r_speed, pr.r_yaw_rate, pr.r_lat_accel, c.a11, c.a12, c.b1,
                   *(1.0 / (m * m) for m in pr.max_std))
        self._dt = dt

    def _hold_low_speed(self, yaw_meas: float, speed: float) -> EkfOutput:
        """Below min_speed: keep beta, F_b and their covariance; psi' and v follow the sensors."""
        p11, _, _, p14, _, _, _, _, _, p44 = self._p
        pr = self.params
        self.yaw_rate = yaw_meas
        self.v = speed
        self._p = (p11, 0.0, 0.0, p14, pr.r_yaw_rate, 0.0, 0.0, pr.r_speed, 0.0, p44)
        self._from_sensors = True
        return self._held()

    def step(self, dt: float, yaw_rate: float, lat_accel: float, speed: float, delta: float) -> EkfOutput:
        # One isfinite on the sum: NaN or inf anywhere (or an absurd 1e308) makes it non-finite.
        if not (dt > 0.0 and isfinite(dt + yaw_rate + lat_accel + speed + delta)):
            return self._held()
        if speed < self._min_speed:
            return self._hold_low_speed(yaw_rate, speed)
        if dt != self._dt:
            self._set_dt(dt)
        (h, ha11, ha12, ha21, ha22, hb1, hb2, him, q1, q2, q3, q4, r_v, r_r, r_a, a11, a12, b1,
         l1, l2, l3, l4) = self._k
        b, r, v, f = self.beta, self.yaw_rate, self.v, self.bank_force
        if self._from_sensors:  # after reset() or the low-speed hold
            r = yaw_rate
            v = speed
            self._from_sensors = False

        # ---- prediction (trapezoidal): x+ = x + dt*M*f(x), M = (I - h*A)^-1, h = dt/2 ----
        iv = 1.0 / v
        iv2 = iv * iv
        A11 = ha11 * iv                     # h*A, A the (beta, psi') matrix of (2.11) at v
        c12 = ha12 * iv2
        A12 = c12 - h
        A22 = ha22 * iv
        hu1 = (hb1 * delta + him * f) * iv  # h*(b1*delta + F_b/m)/v
        n11 = 1.0 - A11
        n22 = 1.0 - A22
        k = 2.0 / (n11 * n22 - A12 * ha21)
        m11 = n22 * k  # 2*M
        m12 = A12 * k
        m21 = ha21 * k
        m22 = n11 * k
        hf1 = A11 * b + A12 * r + hu1
        hf2 = ha21 * b + A22 * r + hb2 * delta
        dx1 = m11 * hf1 + m12 * hf2
        dx2 = m21 * hf1 + m22 * hf2
        # F = [[m11-1, m12, F13, F14], [m21, m22-1, F23, F24], [0 0 1 0], [0 0 0 1]]: Phi = 2M - I;
        # speed column dt*M*(df/dv) at the step's midpoint (a13, a23 of 2.14, corrected);
        # bank column dt*M*[1/(m v), 0].
        bm = b + 0.5 * dx1
        rm = r + 0.5 * dx2
        nv = -iv
        w1 = (A11 * bm + hu1 + 2.0 * c12 * rm) * nv
        w2 = A22 * nv * rm
        F11 = m11 - 1.0
        F22 = m22 - 1.0
        F13 = m11 * w1 + m12 * w2
        F23 = m21 * w1 + m22 * w2
        e = him * iv
        F14 = m11 * e
        F24 = m21 * e
        b += dx1
        r += dx2

        p11, p12, p13, p14, p22, p23, p24, p33, p34, p44 = self._p
        # Cross block P'[ab] = Fa*P[ab] + Fb*P[bb]  (a = beta, psi'; b = v, F_b)
        c13 = F11 * p13 + m12 * p23 + F13 * p33 + F14 * p34
        c14 = F11 * p14 + m12 * p24 + F13 * p34 + F14 * p44
        c23 = m21 * p13 + F22 * p23 + F23 * p33 + F24 * p34
        c24 = m21 * p14 + F22 * p24 + F23 * p34 + F24 * p44
        # T = Fa*P[aa] + Fb*P[ba];  P'[aa] = T*Fa' + P'[ab]*Fb'
        t11 = F11 * p11 + m12 * p12 + F13 * p13 + F14 * p14
        t12 = F11 * p12 + m12 * p22 + F13 * p23 + F14 * p24
        t21 = m21 * p11 + F22 * p12 + F23 * p13 + F24 * p14
        t22 = m21 * p12 + F22 * p22 + F23 * p23 + F24 * p24
        p11 = t11 * F11 + t12 * m12 + c13 * F13 + c14 * F14 + q1
        p12 = t11 * m21 + t12 * F22 + c13 * F23 + c14 * F24
        p22 = t21 * m21 + t22 * F22 + c23 * F23 + c24 * F24 + q2
        p13, p14, p23, p24 = c13, c14, c23, c24
        p33 += q3
        p44 += q4

        # ---- update 1: speed, H = [0 0 1 0];  P -= K*(P H)', K = P H / S ----
        s = 1.0 / (p33 + r_v)
        y = speed - v
        k1 = p13 * s
        k2 = p23 * s
        k3 = p33 * s
        k4 = p34 * s
        b += k1 * y
        r += k2 * y
        v += k3 * y
        f += k4 * y
        p11 -= k1 * p13
        p12 -= k1 * p23
        p14 -= k1 * p34
        p22 -= k2 * p23
        p24 -= k2 * p34
        p44 -= k4 * p34
        p13 -= k1 * p33
        p23 -= k2 * p33
        p34 -= k4 * p33
        p33 -= k3 * p33

        # ---- update 2: yaw rate, H = [0 1 0 0] ----
        s = 1.0 / (p22 + r_r)
        y = yaw_rate - r
        nis_r = y * y * s
        k1 = p12 * s
        k2 = p22 * s
        k3 = p23 * s
        k4 = p24 * s
        b += k1 * y
        r += k2 * y
        v += k3 * y
        f += k4 * y
        p11 -= k1 * p12
        p13 -= k1 * p23
        p14 -= k1 * p24
        p33 -= k3 * p23
        p34 -= k3 * p24
        p44 -= k4 * p24
        p12 -= k1 * p22
        p23 -= k3 * p22
        p24 -= k4 * p22
        p22 -= k2 * p22

        # ---- update 3: lateral acceleration, H = [a11, a12/v, -a12*psi'/v^2, 0] ----
        iv = 1.0 / v
        h2 = a12 * iv
        h3 = -h2 * r * iv
        u1 = a11 * p11 + h2 * p12 + h3 * p13
        u2 = a11 * p12 + h2 * p22 + h3 * p23
        u3 = a11 * p13 + h2 * p23 + h3 * p33
        u4 = a11 * p14 + h2 * p24 + h3 * p34
        s = 1.0 / (a11 * u1 + h2 * u2 + h3 * u3 + r_a)
        y = lat_accel - (a11 * b + h2 * r + b1 * delta)
        nis_a = y * y * s
        k1 = u1 * s
        k2 = u2 * s
        k3 = u3 * s
        k4 = u4 * s
        b += k1 * y
        r += k2 * y
        v += k3 * y
        f += k4 * y
        p11 -= k1 * u1
        p12 -= k1 * u2
        p13 -= k1 * u3
        p14 -= k1 * u4
        p22 -= k2 * u2
        p23 -= k2 * u3
        p24 -= k2 * u4
        p33 -= k3 * u3
        p34 -= k3 * u4
        p44 -= k4 * u4

        # Divergence: sum_i P_ii/max_std_i^2 >= 1 (or NaN), a non-positive variance, a non-finite state.
        if not (p11 * l1 + p22 * l2 + p33 * l3 + p44 * l4 < 1.0 and p11 > 0.0 and p22 > 0.0 and p33 > 0.0
                and p44 > 0.0 and isfinite(b + r + f)):
            self.reset()
            return self._held(diverged=True)
        self._p = (p11, p12, p13, p14, p22, p23, p24, p33, p34, p44)
        self.beta, self.yaw_rate, self.v, self.bank_force = b, r, v, f
        sb = f * self._inv_mg  # bank_angle() inlined: theta = asin(F_b/(m g)), clipped
        bank = _asin(1.0 if sb > 1.0 else (-1.0 if sb < -1.0 else sb))
        return new_tuple(EkfOutput, (b, r, v, f, bank, True, False, nis_r, nis_a, p44, p11))
