"""The two controller layers and what flows between them.

A trajectory tracking controller (TTC) maps path errors, curvature and vehicle
state to a desired road-wheel angle; a steering angle controller (SAC) maps the
desired and measured pinion angle plus the steering observer's output to a pinion
torque request.  Any TTC cascades with any SAC (pinion = steering_ratio * road wheel).

Every block is a small class with frozen parameters, explicit state, ``reset()``
and ``step(dt, inp, adapt=True)``.  ``adapt=False`` freezes integrators and
adaptive laws (used while the controller is not engaged) without changing the
output law.  A TTC's step also takes ``integrate`` (None: as ``adapt``): whether its
slow offset integrators run, held apart from the adaptive laws because the chain
freezes those on any cut of the lateral limiter and the integrators only on a
saturation (docs/derivations/ttc.md, section 12).  A step given non-finite input,
dt <= 0 or an unusable speed returns ``valid=False`` with a safe output (zero
torque, or the last good angle) and leaves the state untouched; it never raises.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

NAN = math.nan


class TTCInput(NamedTuple):
    e_y: float               # m, path lateral offset from the CG, + when the path is to the left
    e_psi: float             # rad, path heading minus vehicle heading
    kappa: float             # 1/m, path curvature at the vehicle, + turning left
    kappa_rate: float        # 1/(m s), time derivative of kappa
    v: float                 # m/s, longitudinal speed
    yaw_rate: float          # rad/s
    beta: float = 0.0        # rad, body side slip (EKF estimate); 0 when unknown
    delta: float = 0.0       # rad, measured road-wheel angle
    bank_accel: float = 0.0  # m/s^2, F_b/m = g*sin(bank) (EKF estimate), + road lower on the left


class TTCOutput(NamedTuple):
    delta_des: float         # rad, desired road-wheel angle
    valid: bool
    kappa_est: float = NAN   # 1/m, the TTC's own curvature estimate (adaptive TTCs)
    lyapunov: float = NAN    # V of the design, NaN for controllers without one
    delta_ff: float = 0.0    # rad, feedforward part of delta_des


class SteeringObservation(NamedTuple):
    """What a steering observer (SMO) reports at a tick."""

    theta: float             # rad, pinion angle estimate
    rate: float              # rad/s, pinion rate estimate
    disturbance: float       # N m, lumped load torque tau_d in J*theta'' + b*theta' = tau_p - tau_d
    valid: bool


class SACInput(NamedTuple):
    theta_des: float         # rad, desired pinion angle
    theta_des_rate: float    # rad/s
    theta_des_acc: float     # rad/s^2
    theta: float             # rad, measured pinion angle
    obs: SteeringObservation


class SACOutput(NamedTuple):
    torque: float            # N m, pinion torque request (already within the SAC's torque_limit)
    valid: bool
    surface: float = NAN     # sliding variable S, or z2 for backstepping
    disturbance: float = NAN  # N m, the SAC's own disturbance estimate (adaptive SACs)


class TrajectoryTracker(Protocol):
    def reset(self) -> None: ...
    def step(self, dt: float, inp: TTCInput, adapt: bool = True, integrate: bool | None = None) -> TTCOutput: ...


class SteeringAngleController(Protocol):
    def reset(self) -> None: ...
    def step(self, dt: float, inp: SACInput, adapt: bool = True) -> SACOutput: ...
