"""Baseline trajectory tracking controllers to compare the backstepping TTCs against.

Three textbook laws on the project's error states (TTCInput: e_y, e_psi "path minus
vehicle", ISO signs, so positive errors need a positive, left, road-wheel angle):

- ``StanleyTracker``: Hoffmann et al. (2007) front-axle law with optional yaw damping
  and curvature feedforward,
- ``PurePursuitTracker``: Coulter (1992) with a speed-scheduled look-ahead,
- ``LqrTracker``: discrete LQR on [e_y, e_psi, beta, psi'] of the bicycle model (2.10),
  (5.4)-(5.5), gains scheduled on speed, steady-state feedforward (5.34)-(5.35).

None is part of the seed.  None has adaptive state: ``adapt`` and ``integrate`` are accepted
for the interface and ignored (they change nothing).  The only state is the last good output,
returned with ``valid=False`` on bad input.  Derivations: docs/derivations/baselines.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..models.vehicle import VehicleParams
from ..numeric import FrozenParams, isfinite, new_tuple
from .feedforward import SteadyStateGains
from .interfaces import NAN, TTCInput, TTCOutput

_FEEDFORWARDS = ("none", "kinematic", "steady_state")


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _positive(prefix: str, obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        _require(isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0,
                 f"{prefix}.{name} must be > 0, got {value!r}")


class _Baseline:
    """What the three baselines share: the last good output, held on bad input, and the clip."""

    _last: float
    _last_ff: float

    def reset(self) -> None:
        self._last = 0.0
        self._last_ff = 0.0

    def _held(self) -> TTCOutput:
        return TTCOutput(self._last, False, delta_ff=self._last_ff)

    def _emit(self, delta: float, ff: float, limit: float) -> TTCOutput:
        if not isfinite(delta):
            return self._held()
        delta = limit if delta > limit else (-limit if delta < -limit else delta)
        self._last, self._last_ff = delta, ff
        return new_tuple(TTCOutput, (delta, True, NAN, NAN, ff))


@dataclass(frozen=True)
class StanleyParams(FrozenParams):
    """delta = delta_ff + (e_psi - psi_ss) + atan(k*e_fa/(v_soft + v)) + k_yaw*(v*kappa - psi').

    feedforward selects (delta_ff, psi_ss): "none" (0, 0); "kinematic"
    (atan(L*kappa), atan(lr*kappa)), which is Hoffmann's heading error at the front axle;
    "steady_state" (delta_ss, beta_ss) of (5.34)-(5.35), zero front-axle error on the
    bicycle model.
    """

    k: float = 2.5                    # 1/s, cross-track gain (literature: 1..2.5)
    v_soft: float = 1.0               # m/s, softening speed
    k_yaw: float = 0.0                # s, yaw-rate damping gain (0: off)
    feedforward: str = "kinematic"
    max_delta: float = math.radians(30.0)  # rad, road-wheel angle limit
    min_speed: float = 1.0            # m/s, below it the step is invalid

    def __post_init__(self) -> None:
        _positive("stanley", self, "k", "v_soft", "max_delta", "min_speed")
        _require(math.isfinite(self.k_yaw) and self.k_yaw >= 0.0, f"stanley.k_yaw must be >= 0, got {self.k_yaw!r}")
        _require(self.feedforward in _FEEDFORWARDS,
                 f"stanley.feedforward must be one of {_FEEDFORWARDS}, got {self.feedforward!r}")


class StanleyTracker(_Baseline):
    """Stanley law; e_fa = e_y + lf*sin(e_psi) + kappa*lf^2/2 is the path's offset from the front axle."""

    def __init__(self, params: StanleyParams = StanleyParams(), vehicle: VehicleParams = VehicleParams()) -> None:
        self.params = params
        self.vehicle = vehicle
        self._lf = vehicle.lf
        self._half_lf2 = 0.5 * vehicle.lf * vehicle.lf
        self._wheelbase = vehicle.wheelbase
        self._lr = vehicle.lr
        self._ff = _FEEDFORWARDS.index(params.feedforward)
        self._ss = SteadyStateGains(vehicle)
        self.reset()

    def step(self, dt: float, inp: TTCInput, adapt: bool = True, integrate: bool | None = None) -> TTCOutput:
        p = self.params
        e_y, e_psi, kappa, v, r = inp.e_y, inp.e_psi, inp.kappa, inp.v, inp.yaw_rate
        if not (isfinite(dt) and dt > 0.0 and isfinite(e_y) and isfinite(e_psi) and isfinite(kappa)
                and isfinite(r) and isfinite(v) and v >= p.min_speed):
            return self._held()
        if self._ff == 0:
            ff = psi_ss = 0.0
        elif self._ff == 1:
            ff = math.atan(self._wheelbase * kappa)
            psi_ss = math.atan(self._lr * kappa)
        else:
            s, v2 = self._ss, v * v
            ff = (s.d0 + s.d1 * v2) * kappa
            psi_ss = (s.b0 + s.b1 * v2) * kappa
        e_fa = e_y + self._lf * math.sin(e_psi) + self._half_lf2 * kappa
        delta = ff + (e_psi - psi_ss) + math.atan(p.k * e_fa / (p.v_soft + v)) + p.k_yaw * (v * kappa - r)
        return self._emit(delta, ff, p.max_delta)


@dataclass(frozen=True)
class PurePursuitParams(FrozenParams):
    """L_d = clip(k_ld*v, min_lookahead, max_lookahead); delta = atan(2*L*y_t/L_d^2)."""

    k_ld: float = 0.5                 # s, look-ahead time
    min_lookahead: float = 4.0        # m
    max_lookahead: float = 25.0       # m
    max_delta: float = math.radians(30.0)  # rad
    min_speed: float = 1.0            # m/s

    def __post_init__(self) -> None:
        _positive("pure_pursuit", self, "k_ld", "min_lookahead", "max_lookahead", "max_delta", "min_speed")
        _require(self.max_lookahead >= self.min_lookahead,
                 "pure_pursuit.max_lookahead must be >= pure_pursuit.min_lookahead")


class PurePursuitTracker(_Baseline):
    """Pure pursuit about the rear axle.

    The CG errors move to the rear axle (second order):
        e_yr = e_y - lr*sin(e_psi) + kappa*lr^2/2,   e_psi_r = e_psi - kappa*lr,
    and the path point L_d ahead lies, in the vehicle frame, at
        y_t = e_yr + L_d*sin(e_psi_r) + kappa*L_d^2/2.
    delta_ff = atan(L*kappa) is the output at zero errors (the curvature part).
    The law has no slip model: on a curve it runs wide (the path ends up on the inside).
    """

    def __init__(self, params: PurePursuitParams = PurePursuitParams(),
                 vehicle: VehicleParams = VehicleParams()) -> None:
        self.params = params
        self.vehicle = vehicle
        self._lr = vehicle.lr
        self._half_lr2 = 0.5 * vehicle.lr * vehicle.lr
        self._wheelbase = vehicle.wheelbase
        self.reset()

    def lookahead(self, v: float) -> float:
        p = self.params
        ld = p.k_ld * v
        return p.min_lookahead if ld < p.min_lookahead else (p.max_lookahead if ld > p.max_lookahead else ld)

    def step(self, dt: float, inp: TTCInput, adapt: bool = True, integrate: bool | None = None) -> TTCOutput:
        p = self.params
        e_y, e_psi, kappa, v = inp.e_y, inp.e_psi, inp.kappa, inp.v
        if not (isfinite(dt) and dt > 0.0 and isfinite(e_y) and isfinite(e_psi) and isfinite(kappa)
                and isfinite(v) and v >= p.min_speed):
            return self._held()
        ld = self.lookahead(v)
        lr = self._lr
        e_yr = e_y - lr * math.sin(e_psi) + self._half_lr2 * kappa
        y_t = e_yr + ld * math.sin(e_psi - kappa * lr) + 0.5 * kappa * ld * ld
        delta = math.atan(2.0 * self._wheelbase * y_t / (ld * ld))
        return self._emit(delta, math.atan(self._wheelbase * kappa), p.max_delta)


@dataclass(frozen=True)
class LqrParams(FrozenParams):
    """Discrete LQR, cost sum(x'Qx + r_delta*delta^2) per step, x = [e_y, e_psi, beta, psi'].

    Defaults: 1 m lateral error costs as much as 0.5 rad heading error
    (q_e_psi = 4 = 1/0.5^2) and as 1/sqrt(r_delta) = 0.1 rad (5.7 deg) of road-wheel angle;
    beta and psi' are not weighted (their errors are penalised through e_y, e_psi).
    """

    q_e_y: float = 1.0                # 1/m^2
    q_e_psi: float = 4.0              # 1/rad^2
    q_beta: float = 0.0               # 1/rad^2
    q_yaw_rate: float = 0.0           # s^2/rad^2
    r_delta: float = 100.0            # 1/rad^2
    dt: float = 0.01                  # s, design (controller) period of the ZOH discretisation
    v_grid_min: float = 2.0           # m/s, first speed of the gain table
    v_grid_max: float = 50.0          # m/s, last speed of the gain table
    v_grid_step: float = 1.0          # m/s
    max_delta: float = math.radians(30.0)  # rad
    min_speed: float = 1.0            # m/s

    def __post_init__(self) -> None:
        _positive("lqr", self, "q_e_y", "r_delta", "dt", "v_grid_min", "v_grid_step", "max_delta", "min_speed")
        for name in ("q_e_psi", "q_beta", "q_yaw_rate"):
            value = getattr(self, name)
            _require(math.isfinite(value) and value >= 0.0, f"lqr.{name} must be >= 0, got {value!r}")
        _require(math.isfinite(self.v_grid_max) and self.v_grid_max > self.v_grid_min,
                 "lqr.v_grid_max must be > lqr.v_grid_min")

    @property
    def q(self) -> np.ndarray:
        return np.diag([self.q_e_y, self.q_e_psi, self.q_beta, self.q_yaw_rate])

    def speeds(self) -> np.ndarray:
        n = int(math.floor((self.v_grid_max - self.v_grid_min) / self.v_grid_step + 1e-9)) + 1
        return self.v_grid_min + self.v_grid_step * np.arange(n)


def lateral_error_model(vehicle: VehicleParams, v: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x' = A x + B delta + E kappa for x = [e_y, e_psi, beta, psi'] (2.10, 5.4, 5.5 linearised)."""
    c = vehicle.coefficients()
    a = np.array([
        [0.0, v, -v, 0.0],
        [0.0, 0.0, 0.0, -1.0],
        [0.0, 0.0, c.a11 / v, c.a12 / (v * v) - 1.0],
        [0.0, 0.0, c.a21, c.a22 / v],
    ])
    b = np.array([[0.0], [0.0], [c.b1 / v], [c.b2]])
    e = np.array([[0.0], [v], [0.0], [0.0]])
    return a, b, e


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation via the matrix exponential of [[A, B], [0, 0]]*dt."""
    n, m = b.shape
    blk = np.zeros((n + m, n + m))
    blk[:n, :n], blk[:n, n:] = a, b
    phi = scipy.linalg.expm(blk * dt)
    return phi[:n, :n], phi[:n, n:]


def dlqr_gain(vehicle: VehicleParams, v: float, params: LqrParams) -> np.ndarray:
    """K (1x4) of delta = -K x at speed v: DARE on the ZOH model at params.dt."""
    a, b, _ = lateral_error_model(vehicle, v)
    ad, bd = zoh(a, b, params.dt)
    r = np.array([[params.r_delta]])
    p = scipy.linalg.solve_discrete_are(ad, bd, params.q, r)
    return np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)


class LqrTracker(_Baseline):
    """delta = delta_ss - K(v)*(x - x_ss), x_ss = [0, beta_ss, beta_ss, v*kappa].

    x_ss is the steady cornering state of the design model (5.34)-(5.35), (5.38), so on
    that model the steady lateral error is zero.  delta_ff = delta_ss + K*x_ss.  K(v)
    is interpolated linearly in the gain table built at construction (clamped at the
    grid ends).  The gains are static: a step dt other than params.dt uses them
    unchanged (they are designed for params.dt).
    """

    def __init__(self, params: LqrParams = LqrParams(), vehicle: VehicleParams = VehicleParams()) -> None:
        self.params = params
        self.vehicle = vehicle
        speeds = params.speeds()
        gains = np.vstack([dlqr_gain(vehicle, float(v), params) for v in speeds])
        self.speeds = tuple(float(v) for v in speeds)
        self.table: tuple[tuple[float, float, float, float], ...] = tuple(
            (float(k[0]), float(k[1]), float(k[2]), float(k[3])) for k in gains)
        self._v0, self._inv_dv, self._n = self.speeds[0], 1.0 / params.v_grid_step, len(self.speeds)
        self._ss = SteadyStateGains(vehicle)
        self.reset()

    def gain(self, v: float) -> tuple[float, float, float, float]:
        """Interpolated (k_e_y, k_e_psi, k_beta, k_yaw_rate) at speed v."""
        f = (v - self._v0) * self._inv_dv
        if f <= 0.0:
            return self.table[0]
        i = int(f)
        if i >= self._n - 1:
            return self.table[-1]
        w = f - i
        lo, hi = self.table[i], self.table[i + 1]
        return (lo[0] + w * (hi[0] - lo[0]), lo[1] + w * (hi[1] - lo[1]),
                lo[2] + w * (hi[2] - lo[2]), lo[3] + w * (hi[3] - lo[3]))

    def step(self, dt: float, inp: TTCInput, adapt: bool = True, integrate: bool | None = None) -> TTCOutput:
        p = self.params
        e_y, e_psi, kappa, v, r, beta = inp.e_y, inp.e_psi, inp.kappa, inp.v, inp.yaw_rate, inp.beta
        if not (isfinite(dt) and dt > 0.0 and isfinite(e_y) and isfinite(e_psi) and isfinite(kappa)
                and isfinite(r) and isfinite(beta) and isfinite(v) and v >= p.min_speed):
            return self._held()
        k1, k2, k3, k4 = self.gain(v)
        s, v2 = self._ss, v * v
        delta_ss = (s.d0 + s.d1 * v2) * kappa
        beta_ss = (s.b0 + s.b1 * v2) * kappa
        ff = delta_ss + (k2 + k3) * beta_ss + k4 * v * kappa
        delta = ff - k1 * e_y - k2 * e_psi - k3 * beta - k4 * r
        return self._emit(delta, ff, p.max_delta)
