"""PID steering angle controller: the linear baseline the SMC and ABS SACs are compared with.

    err = theta_des - theta
    tau = kp err + I + kd (theta_des' - theta')        (theta' from the steering observer)
    I' = ki err + (sat(tau) - tau) / t_track           (back-calculation anti-windup)

No model feedforward and no disturbance estimate: the integrator alone removes the
aligning moment and friction.  Defaults put the nominal loop J s^2 + (b + kd) s + kp at
77 rad/s with damping 0.87 on the default EPS (integral zero at ki/kp = 6.7 rad/s); on
the 30 deg step of tests/test_pid.py they spend about the torque variation of the VG SMC.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from ..models.eps import EpsParams
from ..numeric import FrozenParams, isfinite, new_tuple
from .interfaces import NAN, SACInput, SACOutput


@dataclass(frozen=True)
class PidParams(FrozenParams):
    kp: float = 300.0                              # N m/rad
    ki: float = 2000.0                           # N m/(rad s)
    kd: float = 3.0                                # N m s/rad
    t_track: float = 0.05                          # s, anti-windup tracking time

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            positive = f.name == "t_track"
            if not (isinstance(value, (int, float)) and isfinite(value) and (value > 0.0 if positive else value >= 0.0)):
                raise ValueError(f"sac.{f.name} must be {'> 0' if positive else '>= 0'}, got {value!r}")


class PidSAC:
    """PID with derivative on the observer rate; `adapt=False` freezes the integrator.

    `params` is the tuning; of the EPS model `eps` only the torque limit is used.
    """

    __slots__ = ("params", "eps", "_kp", "_ki", "_kd", "_kaw", "_limit", "integral")

    def __init__(self, params: PidParams = PidParams(), eps: EpsParams = EpsParams()) -> None:
        self.params = params
        self.eps = eps
        self._kp, self._ki, self._kd = params.kp, params.ki, params.kd
        self._kaw = 1.0 / params.t_track
        self._limit = eps.torque_limit
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0    # N m, the integral term I

    def step(self, dt: float, inp: SACInput, adapt: bool = True) -> SACOutput:
        obs = inp.obs
        if not (obs.valid and isfinite(dt) and dt > 0.0):
            return SACOutput(0.0, False)
        err = inp.theta_des - inp.theta
        de = inp.theta_des_rate - obs.rate
        raw = self._kp * err + self.integral + self._kd * de
        if not (isfinite(err) and isfinite(de) and isfinite(raw)):  # kp or kd may be 0: check inputs
            return SACOutput(0.0, False)
        limit = self._limit
        tau = limit if raw > limit else (-limit if raw < -limit else raw)
        if adapt:
            integral = self.integral + dt * (self._ki * err + self._kaw * (tau - raw))
            if isfinite(integral):   # absurd finite inputs (huge dt) must not poison the state
                self.integral = integral
        return new_tuple(SACOutput, (tau, True, NAN, NAN))
