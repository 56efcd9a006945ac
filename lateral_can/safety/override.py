"""Driver override: the driver's steering torque takes the car back from the controller.

|driver torque| above ``threshold`` for at least ``min_duration`` -> override (the
engagement state machine then leaves ACTIVE and the gate ramps the torque down).  It
releases only after |driver torque| has stayed below ``release`` (< threshold) for at
least ``release_duration``; in between, the state holds (hysteresis).  Time counts in
whole ticks: a tick above the threshold adds its dt, any other tick restarts the count.
A non-finite driver torque counts as an override at once (the safe side) and restarts
the release count; a bad dt (<= 0 or non-finite) changes nothing.  Both give valid=False.

The torque is the one the signal map gives (column torsion bar, N m, + steering left);
only its magnitude matters.  Defaults:
- threshold 2.0 N m: openpilot calls the wheel pressed above 0.8 N m (VW,
  STEER_DRIVER_ALLOWANCE) to 1.0 N m (Ford/Rivian torsion bar), for a gentle lane-centring
  torque.  Our angle controllers move the wheel fast, so a hand resting on the rim sees
  more reaction torque; 2 N m keeps that from disengaging while staying far below the
  50 N at the rim (about 9 N m) within which UN R79 requires the driver to overpower
  the system.
- min_duration 0.06 s: openpilot's ``update_steering_pressed(..., 5)`` calls it pressed
  after the sixth sample above (60 ms at 100 Hz); one noisy sample never overrides.
- release 1.0 N m, release_duration 0.2 s: clearly hands-light for a fifth of a second
  before the override ends (re-engaging still needs a new engage command).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from ..numeric import new_tuple

_INF = math.inf
_TIME_TOL = 1e-9   # s: a duration of exactly n ticks counts as reached despite summed-dt rounding


@dataclass(frozen=True)
class OverrideParams:
    threshold: float = 2.0           # N m, |driver torque| above this counts toward an override
    min_duration: float = 0.06       # s, above the threshold this long -> override
    release: float = 1.0             # N m, |driver torque| below this counts toward the release
    release_duration: float = 0.2    # s, below the release level this long -> no override

    def __post_init__(self) -> None:
        for name in ("threshold", "release"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 < value < _INF):
                raise ValueError(f"override.{name} must be > 0 and finite, got {value!r}")
        for name in ("min_duration", "release_duration"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value < _INF):
                raise ValueError(f"override.{name} must be >= 0 and finite, got {value!r}")
        if not self.release < self.threshold:
            raise ValueError(f"override.release must be < override.threshold, got {self.release!r} >= {self.threshold!r}")


class OverrideOutput(NamedTuple):
    override: bool     # the driver has the wheel
    onset: bool        # override began at this tick
    released: bool     # override ended at this tick
    valid: bool        # False when the driver torque or dt was unusable


class DriverOverride:
    """Detects the driver overriding the controller from the driver torque; see the module docstring."""

    def __init__(self, params: OverrideParams = OverrideParams()) -> None:
        self.params = params
        self._threshold = params.threshold
        self._release = params.release
        self._on_time = params.min_duration - _TIME_TOL
        self._off_time = params.release_duration - _TIME_TOL
        self.reset()

    def reset(self) -> None:
        self._override = False
        self._timer = 0.0    # s above the threshold (no override) or below the release (override)

    def step(self, dt: float, driver_torque: float) -> OverrideOutput:
        was = self._override
        if not math.isfinite(driver_torque):
            self._override = True
            self._timer = 0.0
            return new_tuple(OverrideOutput, (True, not was, False, False))
        if not 0.0 < dt < _INF:
            return new_tuple(OverrideOutput, (was, False, False, False))
        magnitude = abs(driver_torque)
        if was:
            if magnitude < self._release:
                self._timer += dt
                if self._timer >= self._off_time:
                    self._override = False
                    self._timer = 0.0
                    return new_tuple(OverrideOutput, (False, False, True, True))
            else:
                self._timer = 0.0
        elif magnitude > self._threshold:
            self._timer += dt
            if self._timer >= self._on_time:
                self._override = True
                self._timer = 0.0
                return new_tuple(OverrideOutput, (True, True, False, True))
        else:
            self._timer = 0.0
        return new_tuple(OverrideOutput, (was, False, False, True))
