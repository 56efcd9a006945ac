"""One 100 Hz tick of the observer and controller chain (pure; the shell owns time and I/O).

    inputs --> the gyro's offset, learnt from the camera's heading and taken off the yaw rate
               ahead of every block  [every mode]  (estimation/path_predictor.py)
           --> EKF (beta, yaw rate, v, bank)                     2.2.1
           --> [stiffness] the model's C/m and C/Iz factors, learnt in cornering and in the yaw
               transient; they retune the EKF's and the ABS TTC's model  (with the ABS: docs/derivations/stiffness.md)
           --> SMO (pinion angle, rate, lumped load torque)      4.2.1
           --> path predictor (camera frames -> 100 Hz)  [cascade]
           --> TTC (path errors -> road-wheel angle)  [cascade]  5
           --> reference shaping (theta_r, theta_r', theta_r''; angle mode: its own bandwidth)
           --> lateral limits (ISO 11270 on the commanded path, anchored to the accelerometer
               [cascade]; angle and rate [both])
           --> SAC (pinion angle -> pinion torque)    [angle, cascade]  4
           --> torque clamp to the EPS limit (the safety supervisor's gate follows)

The lateral limiter acts on the shaped reference, not on the TTC's raw command: cut
before the filter, the TTC does not see its command limited and winds up (bank-13-19
then ends 14 m off the path; docs/safety.md).  When it cuts, the SAC gets the
limited angle with its finite-difference rate and no feedforward acceleration.  In
angle mode the request is an explicit steering-wheel angle, so only the angle and
rate bounds apply (ISO 11270's acceleration and jerk are bounds on a commanded path).
While the limiter cuts, the TTC's adaptation is frozen (its adaptive laws would
integrate an error the cut command cannot remove: engaging 0.1 m off the path at 20 m/s
then grew into an 18 m oscillation); its slow offset integrator (the ABS's slip bias) holds
only while the acceleration bound cuts, the saturation it would wind up on, and runs through
the jerk and rate clips of command jitter (docs/derivations/ttc.md, section 12).  From an
engagement on the TTC tracks a merge path (control/merge.py) from the car to the path,
within half the ISO bounds, so it starts from no error instead of a step.

The blocks between the sensors and the command work in road-wheel angles, and the steering's
compliance (models/vehicle.py, K_c) lies between those and the steering wheel's:

    delta = theta/i_s - K_c*a_y      (the EKF, the stiffness estimator, the TTC's input)
    theta_target = i_s*(delta_des + K_c*a_y)

with a_y the accelerometer's reading (0 while it is not finite).  Without it the gear's
give reads as understeer: the stiffness factor settled at 0.91 on the nominal car and the ABS's
curvature estimate carried 5 % of bias on the seed's ramp (docs/derivations/stiffness.md).

Controllers are chosen by name (`TTCS`, `SACS`); any TTC cascades with any SAC.
The chain holds the controller's nominal models (`vehicle`, `eps`): every block is
built from them, so each model parameter has one place.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from .control.abs_sac import AbsSacParams, AbsSteeringAngleController
from .control.baselines import LqrParams, LqrTracker, PurePursuitParams, PurePursuitTracker, StanleyParams, StanleyTracker
from .control.interfaces import NAN, SACInput, SACOutput, TTCInput, TTCOutput
from .control.merge import MergeParams, MergePath
from .control.pid import PidParams, PidSAC
from .control.reference import Reference, ReferenceFilter, ReferenceParams
from .control.smc import FgSmcParams, FixedGainSMC, VariableGainSMC, VgSmcParams
from .control.ttc_abs import ABSParams, ABSTracker
from .control.ttc_bs import BSParams, BSTracker
from .estimation.ekf import EkfOutput, EkfParams, LateralEkf
from .estimation.path_predictor import PathPredictor, PathPredictorParams
from .estimation.smo import SlidingModeObserver, SmoParams, SmoResult
from .estimation.stiffness import StiffnessEstimator, StiffnessParams, scaled
from .models.eps import EpsParams
from .models.vehicle import VehicleParams
from .numeric import FrozenParams, new_tuple
from .safety.flags import Limit
from .safety.lateral_limits import LateralLimiter, LateralLimits

# name -> (class, its parameter dataclass); constructors take (params, model[, ...])
TTCS: dict[str, tuple[type, type]] = {
    "bs": (BSTracker, BSParams),
    "abs": (ABSTracker, ABSParams),
    "stanley": (StanleyTracker, StanleyParams),
    "pure_pursuit": (PurePursuitTracker, PurePursuitParams),
    "lqr": (LqrTracker, LqrParams),
}
SACS: dict[str, tuple[type, type]] = {
    "vg_smc": (VariableGainSMC, VgSmcParams),
    "fg_smc": (FixedGainSMC, FgSmcParams),
    "abs": (AbsSteeringAngleController, AbsSacParams),
    "pid": (PidSAC, PidParams),
}


class Mode(enum.IntEnum):
    OFF = 0        # estimation only, no torque
    ANGLE = 1      # the SAC alone follows a requested steering-wheel angle
    CASCADE = 2    # path errors in, torque out


@dataclass(frozen=True)
class ChainParams(FrozenParams):
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    eps: EpsParams = field(default_factory=EpsParams)
    ttc: str = "abs"
    sac: str = "vg_smc"
    ttc_params: Any = None      # an instance of TTCS[ttc][1]; None: its defaults
    sac_params: Any = None      # an instance of SACS[sac][1]; None: its defaults
    ekf: EkfParams = field(default_factory=EkfParams)
    smo: SmoParams = field(default_factory=SmoParams)
    reference: ReferenceParams = field(default_factory=ReferenceParams)
    path: PathPredictorParams = field(default_factory=PathPredictorParams)
    lateral_limits: LateralLimits = field(default_factory=LateralLimits)
    merge: MergeParams = field(default_factory=MergeParams)
    stiffness: StiffnessParams = field(default_factory=StiffnessParams)

    def __post_init__(self) -> None:
        for layer, name, table, params in (("ttc", self.ttc, TTCS, self.ttc_params),
                                           ("sac", self.sac, SACS, self.sac_params)):
            if name not in table:
                raise ValueError(f"{layer} must be one of {', '.join(table)}; got {name!r}")
            expected = table[name][1]
            if params is not None and not isinstance(params, expected):
                raise ValueError(f"{layer}_params for {name!r} must be {expected.__name__}, got {type(params).__name__}")


class ChainInput(NamedTuple):
    """One tick's inputs, SI, already decoded and sign-corrected by the codec."""

    yaw_rate: float         # rad/s
    lat_accel: float        # m/s^2, accelerometer reading
    speed: float            # m/s
    steer_angle: float      # rad, steering-wheel (pinion) angle
    torque_applied: float   # N m, pinion torque over the last period (EPS measured, or the last request)
    e_y: float = 0.0        # m, path errors and curvature from the planner / lane camera
    e_psi: float = 0.0      # rad
    kappa: float = 0.0      # 1/m
    kappa_rate: float = 0.0  # 1/(m s)
    mode: Mode = Mode.CASCADE
    angle_target: float = 0.0  # rad, steering-wheel angle request (angle mode)
    path_age: float = 0.0   # s since the frame with the path errors was received (camera at 15-20 Hz)


class ChainOutput(NamedTuple):
    torque: float           # N m pinion torque request
    valid: bool             # the controllers that ran accepted their input
    mode: Mode
    theta_des: float        # rad, shaped steering-wheel angle reference (NaN when off)
    delta_des: float        # rad, TTC road-wheel angle (NaN unless cascade)
    beta: float             # rad, EKF side slip
    bank_angle: float       # rad, EKF road bank
    kappa_est: float        # 1/m, adaptive TTC's curvature estimate (NaN otherwise)
    disturbance: float      # N m, SMO lumped load torque
    ekf: EkfOutput
    obs: SmoResult
    ttc: TTCOutput | None
    sac: SACOutput | None
    limits: int = 0         # safety.flags.Limit bits the lateral limiter applied
    theta_ref: float = NAN  # rad, the shaped reference before the lateral limiter (theta_des after it)


class Chain:
    def __init__(self, params: ChainParams = ChainParams()) -> None:
        self.params = params
        ttc_cls, ttc_params = TTCS[params.ttc]
        sac_cls, sac_params = SACS[params.sac]
        self.ekf = LateralEkf(params.ekf, params.vehicle)
        self.smo = SlidingModeObserver(params.smo, params.eps)
        self.ttc = ttc_cls(params.ttc_params or ttc_params(), params.vehicle)
        self.sac = sac_cls(params.sac_params or sac_params(), params.eps)
        self.reference = ReferenceFilter(params.reference)
        self.angle_reference = ReferenceFilter(params.reference, params.reference.angle_bandwidth)
        self.path = PathPredictor(params.path)
        self.limiter = LateralLimiter(params.lateral_limits, params.vehicle)
        self.angle_limiter = LateralLimiter(
            dataclasses.replace(params.lateral_limits, max_lat_accel=math.inf, max_lat_jerk=math.inf), params.vehicle)
        self._ratio = params.vehicle.steering_ratio
        self._compliance = params.vehicle.steer_compliance
        self._untilt = 1.0 / params.vehicle.lat_accel_gain      # takes the body's roll out of the a_y reading
        self._inv_m = 1.0 / params.vehicle.mass
        self._limit = params.eps.torque_limit
        self._mode = Mode.OFF
        self._cut = False          # the lateral limiter cut the last tick's command: the TTC does not adapt
        self._saturated = False    # ... by its acceleration bound: the TTC's integrator holds too
        self.merge = MergePath(params.merge)
        # the stiffness factors retune the EKF and the TTC, so only with a TTC that retunes (the ABS);
        # None: off, or a TTC on its fixed model (the EKF retuned under it cost the BS and the LQR)
        self.stiffness = (StiffnessEstimator(params.stiffness, params.vehicle)
                          if params.stiffness.enabled and hasattr(self.ttc, "retune") else None)
        self._factors = (1.0, 1.0)     # the stiffness block's (factor, yaw_factor) the EKF and the TTC are on

    def blocks(self) -> dict[str, Any]:
        """The chain's blocks by attribute name."""
        blocks: dict[str, Any] = {"ekf": self.ekf}
        if self.stiffness is not None:      # ahead of the TTC: its learned state is on the retuned model
            blocks["stiffness"] = self.stiffness
        blocks.update(smo=self.smo, ttc=self.ttc, sac=self.sac, reference=self.reference,
                      angle_reference=self.angle_reference, path=self.path, limiter=self.limiter,
                      angle_limiter=self.angle_limiter, merge=self.merge)
        return blocks

    def load_block_state(self, name: str, state: Mapping[str, float]) -> None:
        """Load block `name`'s learned state; stiffness factors retune the EKF and the TTC at once,
        so that the TTC's state, loaded after it (blocks() order), lands on the retuned model."""
        getattr(self, name).load_learned_state(state)
        if name == "stiffness":
            self._follow_stiffness()

    def replace_block(self, name: str, block: Any) -> None:
        """Swap in a rebuilt block (a reload's new gains): on the model the chain has now (the
        stiffness factors'), starting from the old block's learned state."""
        old = getattr(self, name)
        if self._factors != (1.0, 1.0) and hasattr(block, "retune"):
            block.retune(scaled(self.params.vehicle, *self._factors))
        if hasattr(old, "learned_state") and hasattr(block, "load_learned_state"):
            block.load_learned_state(old.learned_state())
        setattr(self, name, block)

    def reset(self) -> None:
        for block in self.blocks().values():
            block.reset()
        self.limiter.forget()
        self._mode = Mode.OFF
        if self._factors != (1.0, 1.0):
            self._retune((1.0, 1.0))

    def _follow_stiffness(self) -> None:
        if self.stiffness is not None:
            factors = (self.stiffness.factor, self.stiffness.yaw_factor)
            if factors != self._factors:
                self._retune(factors)

    def _retune(self, factors: tuple[float, float]) -> None:
        """The EKF and the TTC on the model with C/m and C/Iz times the factors (stiffness.scaled; the
        chain has a stiffness block only with a TTC that retunes)."""
        vehicle = scaled(self.params.vehicle, *factors)
        self.ekf.retune(vehicle)
        self.ttc.retune(vehicle)
        self._factors = factors

    def step(self, dt: float, inp: ChainInput, adapt: bool = True) -> ChainOutput:
        (yaw_rate, lat_accel, speed, steer_angle, torque_applied, e_y, e_psi, kappa, kappa_rate,
         mode, angle_target, path_age) = inp
        raw_yaw_rate = yaw_rate
        yaw_rate -= self.path.yaw_bias         # the gyro's offset, learnt from the camera's heading
        lat_accel *= self._untilt              # the tyres' acceleration: the sensor rolls with the body
        ratio = self._ratio
        give = self._compliance * lat_accel if _isfinite(lat_accel) else 0.0
        delta = steer_angle / ratio - give
        ekf = self.ekf.step(dt, yaw_rate, lat_accel, speed, delta)
        if self.stiffness is not None:
            self.stiffness.step(dt, yaw_rate, lat_accel, delta, speed)
            self._follow_stiffness()
        obs = self.smo.step(dt, steer_angle, torque_applied)
        bank_angle = ekf[4] if ekf[5] else 0.0
        beta = ekf[0] if ekf[5] else 0.0
        self.path.observe(dt, e_y, e_psi, kappa, path_age, speed, raw_yaw_rate, beta)   # engaged or not
        self.limiter.observe(dt, steer_angle, lat_accel, speed, bank_angle)
        entered = mode != self._mode
        if entered:
            start = obs[0] if obs[3] else steer_angle
            (self.reference if mode == _CASCADE else self.angle_reference).reset(start)
            self.limiter.reset(start)
            self.angle_limiter.reset(start)
            self._mode = mode
        if mode == _OFF:
            return new_tuple(ChainOutput, (0.0, True, mode, NAN, NAN, ekf[0], ekf[4], NAN, obs[2], ekf, obs, None, None,
                                           0, NAN))
        if mode == _CASCADE:
            bank = ekf[3] * self._inv_m if ekf[5] else 0.0
            path = self.path.step(dt, e_y, e_psi, kappa, path_age, speed, raw_yaw_rate, beta, kappa_rate)
            if entered:                        # the merge path from the car to the path starts here
                m = self.merge.start(path[0], path[1], kappa - yaw_rate / speed if speed > 0.0 else 0.0, speed)
            else:
                m = self.merge.step(dt, speed)
            ttc = self.ttc.step(dt, new_tuple(TTCInput, (path[0] - m[0], path[1] - m[1], kappa - m[2],
                                                         path[3] - speed * m[3], speed, yaw_rate, beta, delta,
                                                         bank)),
                                adapt and not self._cut, adapt and not self._saturated)
            delta_des, valid, kappa_est = ttc[0], ttc[1] and path[2], ttc[2]
            target = (delta_des + give) * ratio
        else:
            ttc, delta_des, valid, kappa_est = None, NAN, True, NAN
            target = angle_target
        ref = (self.reference if mode == _CASCADE else self.angle_reference).step(dt, target)
        limiter = self.limiter if mode == _CASCADE else self.angle_limiter
        previous = limiter.theta
        theta_ref = ref[0]
        lim = limiter.step(dt, theta_ref, speed, bank_angle)
        limits = lim[1]
        self._cut = limits != 0
        self._saturated = (limits & _LAT_ACCEL) != 0
        if limits:
            ref = new_tuple(Reference, (lim[0], (lim[0] - previous) / dt, 0.0))
        sac = self.sac.step(dt, new_tuple(SACInput, (ref[0], ref[1], ref[2], steer_angle, obs)), adapt)
        torque, sac_valid = sac[0], sac[1]
        limit = self._limit
        torque = (limit if torque > limit else (-limit if torque < -limit else torque)) if sac_valid else 0.0
        return new_tuple(ChainOutput, (torque, valid and sac_valid, mode, ref[0], delta_des, ekf[0], ekf[4], kappa_est,
                                       obs[2], ekf, obs, ttc, sac, limits, theta_ref))


# Hot path: enum members looked up once (about 0.2 us per lookup in CPython 3.11).
_isfinite = math.isfinite
_OFF, _CASCADE = Mode.OFF, Mode.CASCADE
_LAT_ACCEL = int(Limit.LAT_ACCEL)
