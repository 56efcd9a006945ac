"""Replay's closed-loop mode: the controller against the emulator, from a state taken from a log.

    log --Replay(estimate)--> trace --state at tick k (t = k*dt)--> scenario spec --sim.run--> SimResult

The state at the chosen time is the replayed trace's row (the decoded roles, SI, and the
EKF's side slip); the spec holds it constant from there, which is what a log gives
without a road model:

- speed: the speed role (the EKF's speed where the role is stale); constant.
- curvature: path_curvature where the map has it, else the driven curvature r/v; constant.
- initial state: yaw_rate, theta (the steering-wheel angle), beta (the EKF's, 0 when the
  EKF is not valid or the safety layer reports a fault at that tick), and, where the
  map has the path roles, e_y and e_psi (path_lat_error, path_heading_error).  A yaw
  rate the plausibility monitor flags at that tick (the Ford Fusion's) is replaced by
  lat_accel/v, the steady-cornering a_y = v*r.
- mode: cascade where the map has the path roles (lateral error, heading error,
  curvature), else angle mode holding the logged steering-wheel angle.

The emulator (hil) then runs with its own car and EPS (EmulatorParams defaults, not the
logged car's): the run answers "what would our controller have done from here", not
"what did the car do".  Roles that are stale at that tick are an error naming them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from .safety.plausibility import ROLES as PLAUSIBILITY_ROLES

__all__ = ["PATH_ROLES", "closed_loop_spec", "start_index"]

PATH_ROLES = ("path_lat_error", "path_heading_error", "path_curvature")
MIN_SPEED = 1.0      # m/s: below it there is no curvature r/v and nothing to steer
_YAW_BIT = 1 << PLAUSIBILITY_ROLES.index("yaw_rate")


def start_index(trace: Mapping[str, np.ndarray], at: float) -> int:
    """The tick at `at` seconds from the log's start (ValueError outside the log)."""
    t = trace["t"]
    if not t.size or not (0.0 <= at <= t[-1] + 1e-9):
        raise ValueError(f"--at {at:g} s is outside the log (0 to {t[-1] if t.size else 0.0:g} s)")
    return int(np.searchsorted(t, at - 1e-9))


def _value(trace: Mapping[str, np.ndarray], role: str, k: int) -> float:
    return float(trace[role][k]) if role in trace else math.nan


def closed_loop_spec(trace: Mapping[str, np.ndarray], at: float, duration: float, name: str = "log") -> dict[str, Any]:
    """A scenario spec (hil.scenario) that starts the emulator in the logged state at `at`."""
    if not (math.isfinite(duration) and 0.0 < duration < 3600.0):
        raise ValueError(f"closed-loop duration must be in (0, 3600) s, got {duration!r}")
    k = start_index(trace, at)
    speed = _value(trace, "speed", k)
    if not math.isfinite(speed):
        speed = _value(trace, "speed_est", k)
    yaw_rate, theta, beta = (_value(trace, r, k) for r in ("yaw_rate", "steer_angle", "beta"))
    if int(trace["implausible"][k]) & _YAW_BIT and speed >= MIN_SPEED:
        yaw_rate = _value(trace, "lat_accel", k) / speed
    missing = [r for r, x in (("speed", speed), ("yaw_rate", yaw_rate), ("steer_angle", theta)) if not math.isfinite(x)]
    if missing:
        raise ValueError(f"at {at:g} s the log has no fresh {', '.join(missing)}: choose another --at")
    if speed < MIN_SPEED:
        raise ValueError(f"at {at:g} s the car drives {speed:.2f} m/s: closed loop needs at least {MIN_SPEED:g} m/s")
    trusted = math.isfinite(beta) and trace["ekf_valid"][k] > 0.5 and trace["faults"][k] == 0.0
    initial = {"yaw_rate": yaw_rate, "theta": theta, "beta": beta if trusted else 0.0}
    path = {r: _value(trace, r, k) for r in PATH_ROLES}
    t_log = float(trace["t"][k])
    spec: dict[str, Any] = {
        "name": f"{name}@{t_log:g}s",
        "description": f"closed loop from {name} at {t_log:g} s: {speed:.2f} m/s, constant",
        "duration": float(duration),
        "speed": speed,
    }
    if all(math.isfinite(x) for x in path.values()):
        initial.update(e_y=path["path_lat_error"], e_psi=path["path_heading_error"])
        spec.update(mode="cascade", curvature=path["path_curvature"])
    else:
        spec.update(mode="angle", curvature=yaw_rate / speed, angle_deg=math.degrees(theta))
    spec["initial"] = initial
    return spec
