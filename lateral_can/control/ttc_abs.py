"""Adaptive backstepping (ABS) trajectory tracking controller (seed 5.3, eqs. 5.39-5.68, corrected).

Same exact strict-feedback form as ttc_bs (erratum 2), now with theta1 = v^2*kappa,
theta2 = a22/v and b2 unknown.  The unknowns are parameterised so that they stay
constant when v changes:

    kappa (road), vartheta = a22 (theta2 = vartheta/v, regressor phi = x3/v), p = 1/b2

Extended matching design (alpha2 uses theta1_hat = v^2*kappa_hat, its law is chosen
in step 3), with the signs worked out again (the seed's follow its wrong x2' = x3 - theta1):

    z1 = x1,  z2 = x2 + c1*x1,  alpha2 = -(1 + c1*c2)*x1 - (c1 + c2)*x2 - theta1_hat
    z3 = x3 - alpha2
    theta1_hat' = (1/l1)*(z2 + (c1 + c2)*z3)          (kappa_hat' = theta1_hat'/v^2 + kappa')
    ubar = -z2 - c3*z3 - vartheta_hat*phi - (1 + c1*c2)*x2 - (c1 + c2)*(x3 + theta1_hat) - theta1_hat'
    delta = -p_hat*ubar/v                             (u = -v*b2*delta = b2*p_hat*ubar)
    vartheta_hat' = (1/l2)*phi*z3,   p_hat' = -(1/l3)*sign(b2)*ubar*z3

so that V3 = (z1^2 + z2^2 + z3^2)/2 + l1*th1~^2/2 + l2*vartheta~^2/2 + l3*|b2|*p~^2/2
has V3' = -c1*z1^2 - c2*z2^2 - c3*z3^2 (v constant).  The seed takes kappa constant; here
kappa_hat also follows the path's measured curvature rate kappa' (the TTC input ``kappa_rate``),
which keeps V3' as it is for a curvature that changes (ttc.md section 15; ``follow_kappa_rate``
False: the seed's law).  Added against drift (erratum 5): projection of each estimate onto
bounds, a dead zone on |z|, and ``adapt=False`` freezes the three laws (kappa_hat still follows
kappa').  Against the drift of vartheta_hat and p_hat on the EPS's
unmodelled lag (p_hat creeps up until the cascade cycles: a 2-minute drive at 10 m/s on a model
30 % off ends 12 m off the path, and saved at each restart it ratchets up drive after drive),
sigma-modification towards the nominal values (ttc.md section 14):

    vartheta_hat' -= leakage*(vartheta_hat - vartheta_n),   p_hat' -= leakage*(p_hat - p_n)

theta1_hat' in ubar is the rate actually applied
(after projection, dead zone and ``adapt``): it is the true derivative of alpha2.

The curvature estimate (``TTCOutput.kappa_est``) is not kappa_hat itself, which carries the
cascade's jitter, but kappa_est' = kappa' + (kappa_hat - kappa_est)/``estimate_time``: the followed
rate passed through, the learned part low-passed (ttc.md section 16).  The heading reference's
beta_ss reads it too (section 17): on kappa_hat the reference closed a fast loop through the
estimate's jitter that nearly tripled the curvature loop's gain at 40 m/s.

The feedforward replaces the *nominal* design model's steady state -a22_n*kappa/b2_n,
so the adaptation can still trim the steady steer (-p_hat*vartheta_hat*kappa_hat) when the
feedforward's model is off.

Heading reference x2 = v*(e_psi - beta_ref - b_hat): beta_ref "scheduled" (ttc.md section 11)
is beta_ss(kappa_est) where that keeps the curvature loop's sign through z3 and the EKF's beta
below about 10 m/s; b_hat' = -(c1/(T*v))*x1 up to 25 m/s (section 12) removes the steady offset
x1 = -v*(beta - beta_ref)/c1 that any error of beta_ref leaves.  b_hat runs while ``integrate``
(None: as ``adapt``) and outside the dead zone: the chain holds it only while the lateral limiter's
acceleration bound cuts, not on the jerk clips that freeze the three laws.  Derivation:
docs/derivations/ttc.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from ..numeric import FrozenParams, new_tuple
from ..models.vehicle import VehicleParams
from .feedforward import Feedforward, SteadyStateGains, SteerModel
from .interfaces import TTCInput, TTCOutput
from .ttc_bs import SLIP_REFERENCES, check_common

_isfinite = math.isfinite
ABS_SLIP_REFERENCES = (*SLIP_REFERENCES, "scheduled")


def _blend(x: float, lo: float, hi: float) -> float:
    """1 for x <= lo, 0 for x >= hi, linear between."""
    return 1.0 if x <= lo else (0.0 if x >= hi else (hi - x) / (hi - lo))


@dataclass(frozen=True)
class ABSParams(FrozenParams):
    """Defaults are retuned for the cascade behind a lagging steering actuator (docs/derivations/ttc.md,
    sections 6 and 8);
    ``SEED_PARAMS`` holds the seed's 5.3.2 values."""

    c1: float = 5.0             # 1/s, Lyapunov coefficients (ttc.md sections 6 and 8)
    c2: float = 5.0             # 1/s
    c3: float = 3.0             # 1/s
    l1: float = 7.0             # adaptation weights lambda1..3: curvature (on theta1 = v^2*kappa),
    l2: float = 1e4             #   vartheta = a22,
    l3: float = 1e4             #   p = 1/b2 (l2, l3 = math.inf: that law frozen at nominal; ttc.md s. 13)
    l1_speed: float = 20.0      # m/s: above it lambda1 grows as v (the curvature loop loses damping at
                                #   high speed with a fixed lambda1: 0.28 m cycling at 40 m/s; ttc.md s. 8)
    kappa_max: float = 0.2      # 1/m, projection bound |kappa_hat| <= kappa_max
    follow_kappa_rate: bool = True   # kappa_hat' includes the path's kappa' (ttc.md s. 15); False: the seed's
    factor_min: float = 0.7     # projection of vartheta_hat and p_hat onto
    factor_max: float = 1.2     #   [factor_min, factor_max] * nominal (1.4 lets p_hat run high enough on
                                #   the compliant gear to destabilise the cascade at 9 m/s, ttc.md s. 8)
    dead_zone: float = 1e-3     # no adaptation while sqrt(z1^2 + z2^2 + z3^2) <= dead_zone
    leakage: float = 0.2        # 1/s, sigma-modification of the vartheta and p laws towards nominal (s. 14)
    feedforward: str = "steady_state"
    ff_curvature: str = "estimate"       # curvature for feedforward and beta_ss: "estimate" or "measured"
    slip_reference: str = "scheduled"   # "none", "steady_state", "measured" (as in BSParams), "scheduled"
    schedule_from: float = 0.5  # "scheduled": steady_state while x = (c1 + c2)*B(v)/v <= schedule_from,
    schedule_to: float = 1.0    #   measured from x >= schedule_to, linear between (B = dbeta_ss/dkappa)
    slip_integral_time: float = 5.0     # s, time constant of the slip bias b_hat (math.inf: off; ttc.md s. 12)
    slip_integral_speed: float = 25.0   # m/s: above it b_hat holds (the under-damped loop of ttc.md s. 9)
    slip_bias_max: float = math.radians(1.0)   # rad, |b_hat| <= slip_bias_max
    min_speed: float = 1.0      # m/s
    estimate_time: float = 2.0  # s, kappa_est (reported, and beta_ss's): kappa_hat's learned part low-passed,
                                #   the followed kappa' passed through (ttc.md sections 16, 17; 0: kappa_hat)

    def __post_init__(self) -> None:
        check_common("abs", self.c1, self.c2, self.c3, self.feedforward, self.slip_reference, self.min_speed,
                     ABS_SLIP_REFERENCES)
        if not (_isfinite(self.schedule_from + self.schedule_to) and 0.0 <= self.schedule_from < self.schedule_to):
            raise ValueError("abs.schedule_from and abs.schedule_to must be finite with 0 <= schedule_from < schedule_to")
        if not self.slip_integral_time > 0.0:
            raise ValueError(f"abs.slip_integral_time must be > 0 (math.inf: off), got {self.slip_integral_time!r}")
        for name in ("slip_integral_speed", "slip_bias_max"):
            value = getattr(self, name)
            if not (_isfinite(value) and value > 0.0):
                raise ValueError(f"abs.{name} must be > 0, got {value!r}")
        for name in ("l1", "l1_speed", "kappa_max", "factor_min"):
            value = getattr(self, name)
            if not (_isfinite(value) and value > 0.0):
                raise ValueError(f"abs.{name} must be > 0, got {value!r}")
        for name in ("l2", "l3"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"abs.{name} must be > 0 (math.inf: the law frozen), got {getattr(self, name)!r}")
        if not (_isfinite(self.factor_max) and 0.0 < self.factor_min <= 1.0 <= self.factor_max):
            raise ValueError("abs.factor_max must be finite with factor_min <= 1 <= factor_max")
        for name in ("dead_zone", "leakage", "estimate_time"):
            value = getattr(self, name)
            if not (_isfinite(value) and value >= 0.0):
                raise ValueError(f"abs.{name} must be >= 0, got {value!r}")
        if self.ff_curvature not in ("estimate", "measured"):
            raise ValueError(f"abs.ff_curvature must be 'estimate' or 'measured', got {self.ff_curvature!r}")


SEED_PARAMS = ABSParams(c1=20.0, c2=20.0, c3=5.0, l1=10.0, l2=1.0, l3=1.0, factor_min=0.5, factor_max=2.0, leakage=0.0)
"""The seed's 5.3.2 gains: fine with an ideal actuator, unstable behind a 50 ms steering lag."""


class ABSTracker:
    """ABS TTC; ``vehicle`` gives only the nominal (initial) vartheta = a22 and p = 1/b2."""

    def __init__(
        self,
        params: ABSParams = ABSParams(),
        vehicle: VehicleParams = VehicleParams(),
        steer_model: SteerModel | None = None,
    ) -> None:
        self.params = params
        c1, c2 = params.c1, params.c2
        self._c1, self._c3 = c1, params.c3
        self._k1 = 1.0 + c1 * c2
        self._c12 = c1 + c2
        self._g1, self._g2, self._g3 = 1.0 / params.l1, 1.0 / params.l2, 1.0 / params.l3
        self._l1_speed = params.l1_speed
        self._kmax = params.kappa_max
        self._follow_rate = params.follow_kappa_rate
        self._dz2 = params.dead_zone * params.dead_zone
        self._sigma = params.leakage
        self._steer_model = steer_model
        self._set_model(vehicle)
        self._slip = ABS_SLIP_REFERENCES.index(params.slip_reference)
        self._schedule = (params.schedule_from, params.schedule_to)
        self._bias = (c1 / params.slip_integral_time, params.slip_integral_speed, params.slip_bias_max)
        self._ff_estimate = params.ff_curvature == "estimate"
        self._estimate_time = params.estimate_time
        self.reset()

    def _set_model(self, vehicle: VehicleParams) -> None:
        """Everything the vehicle model gives: the nominal vartheta and p, their bounds, the design
        model's steady state, the feedforward and beta_ss."""
        c = vehicle.coefficients()
        params = self.params
        self._sign_b2 = 1.0 if c.b2 > 0.0 else -1.0
        self.vartheta_nominal = c.a22
        self.p_nominal = 1.0 / c.b2
        lo, hi = params.factor_min, params.factor_max
        self._vt_lo, self._vt_hi = sorted((lo * c.a22, hi * c.a22))
        self._p_lo, self._p_hi = sorted((lo / c.b2, hi / c.b2))
        self._design_gain = -c.a22 / c.b2
        self._ff = Feedforward(params.feedforward, vehicle, self._design_gain, self._steer_model)
        self._ss = SteadyStateGains(vehicle)

    def reset(self, kappa_hat: float = 0.0, vartheta_hat: float | None = None, p_hat: float | None = None) -> None:
        """Estimates back to nominal (or to the given values, clipped to the bounds); output to 0."""
        k = self._kmax
        vt = self.vartheta_nominal if vartheta_hat is None else vartheta_hat
        p = self.p_nominal if p_hat is None else p_hat
        self.kappa_hat = self.kappa_est = min(max(kappa_hat, -k), k)
        self.vartheta_hat = min(max(vt, self._vt_lo), self._vt_hi)
        self.p_hat = min(max(p, self._p_lo), self._p_hi)
        self.slip_bias = 0.0
        self.last_delta = 0.0

    def learned_state(self) -> dict[str, float]:
        """The adapted plant parameters vartheta = a22 and p = 1/b2 (kappa_hat is the road's, not learned)."""
        return {"vartheta_hat": self.vartheta_hat, "p_hat": self.p_hat}

    def load_learned_state(self, state: Mapping[str, float]) -> None:
        """Start from earlier adapted parameters (``learned_state()``), clipped to this tracker's bounds."""
        vt, p = float(state["vartheta_hat"]), float(state["p_hat"])
        if not _isfinite(vt + p):
            raise ValueError(f"abs learned state must be finite, got vartheta_hat={vt!r}, p_hat={p!r}")
        self.reset(self.kappa_hat, vt, p)

    def retune(self, vehicle: VehicleParams) -> None:
        """A new vehicle model (estimation/stiffness.py): vartheta_hat and p_hat keep their ratio to
        the nominal values (what they have learnt beyond the model), within the new bounds."""
        vt, p = self.vartheta_hat / self.vartheta_nominal, self.p_hat / self.p_nominal
        self._set_model(vehicle)
        self.vartheta_hat = min(max(vt * self.vartheta_nominal, self._vt_lo), self._vt_hi)
        self.p_hat = min(max(p * self.p_nominal, self._p_lo), self._p_hi)

    def slip_weight(self, v: float) -> float:
        """"scheduled": the weight of beta_ss(kappa_hat) in the heading reference at v (m/s, > 0), the
        EKF's beta has 1 - w.  With it kappa_hat moves z3 by v^2*(1 - x), x = (c1 + c2)*B(v)/v (the design:
        v^2); x >= 1 (below about 10 m/s) would flip the curvature loop's sign (ttc.md sections 9, 11)."""
        ss = self._ss
        return _blend(self._c12 * (ss.b0 + ss.b1 * v * v) / v, *self._schedule)

    def step(self, dt: float, inp: TTCInput, adapt: bool = True, integrate: bool | None = None) -> TTCOutput:
        e_y, e_psi, kappa, kappa_rate, v, yaw_rate, beta, _, bank = inp
        if not (_isfinite(e_y + e_psi + kappa + kappa_rate + v + yaw_rate + beta + dt)
                and dt > 0.0 and v >= self.params.min_speed):
            return TTCOutput(self.last_delta, False, self.kappa_est)
        kh, vth, ph = self.kappa_hat, self.vartheta_hat, self.p_hat
        q = v * v
        k_ff = kh if self._ff_estimate else kappa
        slip = self._slip
        if slip == 2:
            beta_ref = beta
        elif slip == 0:
            beta_ref = 0.0
        else:                                   # beta_ss(kappa_est), scheduled against the EKF's beta
            ss = self._ss
            slope = ss.b0 + ss.b1 * q           # B(v) = dbeta_ss/dkappa
            beta_ref = slope * (self.kappa_est if self._ff_estimate else kappa) + ss.bf * bank
            if slip == 3:
                w = _blend(self._c12 * slope / v, *self._schedule)
                beta_ref = w * beta_ref + (1.0 - w) * beta
        c12, k1, c3 = self._c12, self._k1, self._c3
        x1 = e_y
        x2 = v * (e_psi - beta_ref - self.slip_bias)
        x3 = -v * yaw_rate
        phi = x3 / v
        theta1_hat = q * kh
        z2 = x2 + self._c1 * x1
        z3 = x3 + k1 * x1 + c12 * x2 + theta1_hat
        outside = (x1 * x1 + z2 * z2 + z3 * z3) > self._dz2
        adapting = adapt and outside
        kmax = self._kmax
        followed = kappa_rate if self._follow_rate else 0.0  # kappa_hat' = kappa' + the law's (section 15)
        rate = followed
        if adapting:
            g1 = self._g1 if v <= self._l1_speed else self._g1 * self._l1_speed / v
            rate += g1 * (z2 + c12 * z3) / q
        k_new = kh + dt * rate
        k_new = kmax if k_new > kmax else (-kmax if k_new < -kmax else k_new)
        kappa_hat_rate = (k_new - kh) / dt
        self.kappa_hat = k_new
        k_est = self.kappa_est + dt * followed
        k_est += dt / (self._estimate_time + dt) * (k_new - k_est)
        self.kappa_est = k_est = kmax if k_est > kmax else (-kmax if k_est < -kmax else k_est)
        ubar = -z2 - c3 * z3 - vth * phi - k1 * x2 - c12 * (x3 + theta1_hat) - q * kappa_hat_rate
        delta = -ph * ubar / v
        if adapting:
            sigma = self._sigma
            vt_new = vth + dt * (self._g2 * phi * z3 - sigma * (vth - self.vartheta_nominal))
            p_new = ph - dt * (self._g3 * self._sign_b2 * ubar * z3 + sigma * (ph - self.p_nominal))
            self.vartheta_hat = self._vt_lo if vt_new < self._vt_lo else (self._vt_hi if vt_new > self._vt_hi else vt_new)
            self.p_hat = self._p_lo if p_new < self._p_lo else (self._p_hi if p_new > self._p_hi else p_new)
        gain, v_max, b_max = self._bias            # b_hat' = -(c1/(T v)) x1 up to v_max
        if outside and v <= v_max and (adapt if integrate is None else integrate):
            b = self.slip_bias - dt * gain / v * x1
            self.slip_bias = b_max if b > b_max else (-b_max if b < -b_max else b)
        ff = self._ff.steer(k_ff, kappa_hat_rate if self._ff_estimate else kappa_rate, v, bank)
        design = self._design_gain * k_ff
        delta += ff - design
        self.last_delta = delta
        return new_tuple(TTCOutput, (delta, True, k_est, 0.5 * (x1 * x1 + z2 * z2 + z3 * z3), ff - design - ph * vth * k_ff))
