"""Estimator divergence: is the EKF (seed 2.2.1) and the SMO (seed 4.2.1) output still usable?

Checked at every tick, first hit reported:

1. the EKF's own ``diverged`` flag (it reset itself this tick);
2. covariance blow-up: P[beta, beta] or P[F_b, F_b] non-finite, <= 0, or above its bound
   (defaults 0.1 rad and 5000 N standard deviation: 3.2x and 2.5x the EKF's initial ones,
   160x and 16-30x what it converges to in the shipped scenarios);
3. innovation far outside its bound: the normalised innovation squared of a scalar update
   is chi-square with 1 dof when the filter is consistent, so one sample above 25 (a 5-sigma
   innovation, p = 5.7e-7) is no fault, but ``nis_count`` of the last ``nis_window`` are (5 of
   10).  A non-finite NIS counts as above.  25, not the 0.001 quantile 10.83: a vehicle
   model 30 % off (mass and yaw inertia -30 %, cornering stiffness +30 %) at 30 m/s on a
   2.7 m/s^2 curve biases the yaw-rate innovation to NIS 5.6 on average, 12.8 at its peak,
   and 10.83 disengaged the car there; the faults to catch give 150 to 1e7.
   The windows only move on ticks where the EKF ran its update (valid);
4. the SMO's lumped load torque non-finite or beyond ``max_disturbance`` for
   ``disturbance_ticks`` ticks in a row (100 N m: 2.4x the EPS's 42 N m, more than any
   aligning moment plus driver the rack can hold).

Health reports the present state; the supervisor latches the fault and resets the estimators
(and this monitor).  Pure, no allocation beyond the result tuple; step() never raises.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from ..estimation.ekf import EkfOutput
from ..estimation.smo import SmoResult
from ..numeric import FrozenParams, isfinite, new_tuple
from .flags import Fault

_NAN = math.nan
_ESTIMATOR = int(Fault.ESTIMATOR)

DIVERGED = "ekf diverged (reset itself)"
BETA_VAR = "ekf side-slip variance out of bounds"
BANK_VAR = "ekf bank-force variance out of bounds"
NIS_YAW = "ekf yaw-rate innovation outside its bound"
NIS_LAT = "ekf lateral-acceleration innovation outside its bound"
DISTURBANCE = "smo disturbance out of bounds"


@dataclass(frozen=True)
class EstimatorHealthParams(FrozenParams):
    nis_threshold: float = 25.0            # chi-square 1 dof, p = 5.7e-7 (5 sigma)
    nis_window: int = 10                   # ticks (M)
    nis_count: int = 5                     # exceedances in the window that make a fault (N)
    max_beta_std: float = 0.1              # rad
    max_bank_force_std: float = 5000.0     # N (about 18 deg of bank at 1.6 t)
    max_disturbance: float = 100.0         # N m at the pinion
    disturbance_ticks: int = 3             # consecutive ticks beyond max_disturbance

    def __post_init__(self) -> None:
        for name in ("nis_threshold", "max_beta_std", "max_bank_force_std", "max_disturbance"):
            value = getattr(self, name)
            if not (isfinite(value) and value > 0.0):
                raise ValueError(f"estimator_health.{name} must be a finite number > 0")
        if not (isinstance(self.nis_window, int) and 1 <= self.nis_window <= 64):
            raise ValueError("estimator_health.nis_window must be an int in [1, 64]")
        if not (isinstance(self.nis_count, int) and 1 <= self.nis_count <= self.nis_window):
            raise ValueError("estimator_health.nis_count must be an int in [1, nis_window]")
        if not (isinstance(self.disturbance_ticks, int) and self.disturbance_ticks >= 1):
            raise ValueError("estimator_health.disturbance_ticks must be an int >= 1")


class Health(NamedTuple):
    ok: bool
    reason: str | None     # one of the module's reason strings when not ok
    fault: int             # Fault.ESTIMATOR bit when not ok, else 0
    nis_yaw_count: int     # yaw-rate NIS exceedances in the window
    nis_lat_count: int     # lateral-acceleration NIS exceedances in the window
    value: float           # what tripped (variance, count or disturbance); NaN when ok or diverged


class EstimatorHealth:
    """step(ekf_out, smo_out) -> Health, once per tick after the observers ran."""

    def __init__(self, params: EstimatorHealthParams = EstimatorHealthParams()) -> None:
        self.params = params
        self._k = (params.nis_threshold, (1 << params.nis_window) - 1, params.nis_count, params.max_beta_std ** 2,
                   params.max_bank_force_std ** 2, params.max_disturbance, params.disturbance_ticks)
        self.reset()

    def reset(self) -> None:
        self._yaw_bits = 0
        self._lat_bits = 0
        self._smo_run = 0

    def step(self, ekf: EkfOutput, smo: SmoResult) -> Health:
        thr, mask, n, var_beta, var_bank, d_max, d_ticks = self._k
        yaw_bits, lat_bits = self._yaw_bits, self._lat_bits
        if ekf[5]:  # valid: the updates ran and the NIS are this tick's
            yaw_bits = ((yaw_bits << 1) | (not ekf[7] <= thr)) & mask
            lat_bits = ((lat_bits << 1) | (not ekf[8] <= thr)) & mask
            self._yaw_bits, self._lat_bits = yaw_bits, lat_bits
        d = smo[2]
        run = self._smo_run + 1 if not abs(d) <= d_max else 0
        self._smo_run = run
        n_yaw, n_lat = yaw_bits.bit_count(), lat_bits.bit_count()
        p_beta, p_bank = ekf[10], ekf[9]
        if ekf[6]:
            reason, value = DIVERGED, _NAN
        elif not 0.0 < p_beta <= var_beta:
            reason, value = BETA_VAR, p_beta
        elif not 0.0 < p_bank <= var_bank:
            reason, value = BANK_VAR, p_bank
        elif n_yaw >= n:
            reason, value = NIS_YAW, float(n_yaw)
        elif n_lat >= n:
            reason, value = NIS_LAT, float(n_lat)
        elif run >= d_ticks:
            reason, value = DISTURBANCE, d
        else:
            return new_tuple(Health, (True, None, 0, n_yaw, n_lat, _NAN))
        return new_tuple(Health, (False, reason, _ESTIMATOR, n_yaw, n_lat, value))
