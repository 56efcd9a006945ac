"""Path errors between lane-camera frames.

A camera reports the path errors at 15-20 Hz; the chain runs at 100 Hz.  Holding a
frame for 50 ms is a delay inside the trajectory loop (it drives a limit cycle of the
cascade at low speed), so between frames the errors are carried forward with the
car's own motion, the error kinematics (5.4)-(5.5):

    e_y'   = v*(e_psi - beta)
    e_psi' = v*kappa - psi'

A new frame (its age is less than the previous frame's age plus dt) restarts the prediction from the measurement, carried
forward over the frame's age.  Frames older than `max_age` are not predicted from:
the output is then invalid and the caller decides (the safety gate faults on it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from ..numeric import FrozenParams, isfinite, new_tuple


@dataclass(frozen=True)
class PathPredictorParams(FrozenParams):
    max_age: float = 0.3    # s, a frame older than this is not extrapolated

    def __post_init__(self) -> None:
        if not (isfinite(self.max_age) and self.max_age > 0.0):
            raise ValueError("path.max_age must be > 0")


class PathEstimate(NamedTuple):
    e_y: float
    e_psi: float
    valid: bool


class PathPredictor:
    def __init__(self, params: PathPredictorParams = PathPredictorParams()) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        self.e_y = 0.0
        self.e_psi = 0.0
        self._age = float("inf")

    def step(self, dt: float, e_y: float, e_psi: float, kappa: float, age: float,
             v: float, yaw_rate: float, beta: float = 0.0) -> PathEstimate:
        """age: time since the frame carrying (e_y, e_psi, kappa) was received, s."""
        if not (dt > 0.0 and 0.0 <= age <= self.params.max_age and isfinite(e_y + e_psi + kappa + v + yaw_rate + beta)):
            self._age = float("inf")
            return new_tuple(PathEstimate, (e_y, e_psi, False))
        if age < self._age + 0.5 * dt:  # a new frame (the old one would be dt older): start from it
            self.e_y, self.e_psi, span = e_y, e_psi, age
        else:
            span = dt
        self._age = age
        self.e_y += v * (self.e_psi - beta) * span
        self.e_psi += (v * kappa - yaw_rate) * span
        return new_tuple(PathEstimate, (self.e_y, self.e_psi, True))
