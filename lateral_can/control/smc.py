"""Fixed-gain and variable-gain sliding mode steering angle control (seed 4.2.2, (4.14)-(4.25)).

    e = theta - theta_des,  S = e' + lambda e                                    (4.14)-(4.16)
    tau_p = b theta' + tau_d_hat + J theta_des'' - J lambda (theta' - theta_des')
            - eta sat(S / Phi)                                                   (4.23)
    VG: eta = k1 + k2 S^2 (4.24)        FG: eta = K (4.25)

theta' is the observer's rate and tau_d_hat its lumped load torque (aligning moment,
friction and driver torque, see estimation/smo.py): it replaces the seed's
F sgn(theta') + tau_a, which would count the friction twice.  sgn(S) becomes sat(S/Phi):
at 100 Hz the reaching term changes S by eta dt / J per tick (2 rad/s for eta = 10),
so Phi defaults to the smallest layer in which the per-tick gain eta(Phi) dt / (J Phi)
is BOUNDARY_LAYER_STEP_GAIN.  Units are SI (S in rad/s, eta in N m).  Derivation:
docs/derivations/smo_smc.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Optional

from ..models.eps import EpsParams
from ..numeric import FrozenParams, isfinite, new_tuple
from .interfaces import SACInput, SACOutput

# Per-tick fraction of S the boundary-layer term removes, eta(Phi) dt / (J Phi).
BOUNDARY_LAYER_STEP_GAIN = 0.5


_MAY_BE_ZERO = frozenset({"k2"})  # VgSmcParams.k2 = 0 gives the fixed-gain law


@dataclass(frozen=True)
class SmcParams(FrozenParams):
    lam: float = 50.0                            # lambda, 1/s (4.2.5)
    boundary_layer: Optional[float] = None       # Phi, rad/s; None: derived per dt (module doc)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "boundary_layer" and value is None:
                continue
            zero_ok = f.name in _MAY_BE_ZERO
            if not (isinstance(value, (int, float)) and isfinite(value) and (value >= 0.0 if zero_ok else value > 0.0)):
                raise ValueError(f"sac.{f.name} must be {'>= 0' if zero_ok else '> 0'}, got {value!r}")


@dataclass(frozen=True)
class VgSmcParams(SmcParams):
    k1: float = 10.0      # N m (4.2.5)
    k2: float = 0.001     # N m s^2/rad^2 (4.2.5); 0 gives the fixed-gain law


@dataclass(frozen=True)
class FgSmcParams(SmcParams):
    gain: float = 15.0    # K, N m; the seed needed 100 for a 200 deg step (4.2.4)


class _SlidingModeSAC:
    """(4.23) with eta = k1 + k2 S^2; the fixed gain is the case k2 = 0.

    `params` is the tuning, `eps` the EPS model the law assumes (J, b and the torque limit).
    """

    __slots__ = ("params", "eps", "_k1", "_k2", "_lam", "_j", "_b", "_jlam", "_limit", "_dt", "_phi_inv")

    def __init__(self, params: SmcParams, eps: EpsParams, k1: float, k2: float) -> None:
        self.params = params
        self.eps = eps
        self._k1, self._k2 = k1, k2
        self._lam, self._j, self._b = params.lam, eps.inertia, eps.damping
        self._jlam = eps.inertia * params.lam
        self._limit = eps.torque_limit
        self._dt = -1.0
        self._phi_inv = 0.0

    def reset(self) -> None:
        """The law is static; only the per-dt boundary layer is cached."""

    def boundary_layer(self, dt: float) -> float:
        """Phi at this dt: the parameter, or the smallest root of eta(Phi) dt / (J Phi) = gain."""
        if self.params.boundary_layer is not None:
            return self.params.boundary_layer
        c = BOUNDARY_LAYER_STEP_GAIN * self._j / dt
        if self._k2 == 0.0:
            return self._k1 / c
        disc = c * c - 4.0 * self._k1 * self._k2
        if disc < 0.0:  # no layer reaches the gain: take the one minimising eta(Phi)/Phi
            return math.sqrt(self._k1 / self._k2)
        return 2.0 * self._k1 / (c + math.sqrt(disc))   # the smaller root, without cancellation

    def step(self, dt: float, inp: SACInput, adapt: bool = True) -> SACOutput:
        obs = inp.obs
        if not (obs.valid and isfinite(dt) and dt > 0.0):
            return SACOutput(0.0, False)
        if dt != self._dt:
            phi = self.boundary_layer(dt)
            if not (isfinite(phi) and phi > 0.0):   # a dt so small that the layer underflows
                return SACOutput(0.0, False)
            self._phi_inv = 1.0 / phi
            self._dt = dt
        rate, dist = obs.rate, obs.disturbance
        de = rate - inp.theta_des_rate
        s = de + self._lam * (inp.theta - inp.theta_des)
        z = s * self._phi_inv
        z = 1.0 if z > 1.0 else (-1.0 if z < -1.0 else z)
        tau = (self._b * rate + dist + self._j * inp.theta_des_acc - self._jlam * de
               - (self._k1 + self._k2 * s * s) * z)
        # every input enters tau with a nonzero factor, so one check catches NaN/inf in any
        if not isfinite(tau):
            return SACOutput(0.0, False)
        limit = self._limit
        tau = limit if tau > limit else (-limit if tau < -limit else tau)
        return new_tuple(SACOutput, (tau, True, s, dist))


class VariableGainSMC(_SlidingModeSAC):
    """VG SMC (4.24): eta = k1 + k2 S^2, large far from the surface, k1 on it."""

    __slots__ = ()

    def __init__(self, params: VgSmcParams = VgSmcParams(), eps: EpsParams = EpsParams()) -> None:
        super().__init__(params, eps, params.k1, params.k2)


class FixedGainSMC(_SlidingModeSAC):
    """FG SMC (4.25): eta = K."""

    __slots__ = ()

    def __init__(self, params: FgSmcParams = FgSmcParams(), eps: EpsParams = EpsParams()) -> None:
        super().__init__(params, eps, params.gain, 0.0)
