"""From the latest decoded roles to one tick's chain input and the facts the supervisor needs (pure).

Shared by the service, sim and replay.  The requested mode comes from the command
roles (OFF while the command is stale); which inputs are stale or non-finite is
listed for the requested mode.  The engagement itself is the safety supervisor's
(lateral_can.safety): this module only reads.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from .can.codec import RoleStore
from .chain import ChainInput, Mode
from .numeric import new_tuple

# What each mode needs fresh (roles as in the signal map); the EPS roles too where the map has them.
ESTIMATION_ROLES = ("yaw_rate", "lat_accel", "speed", "steer_angle")
EPS_ROLES = ("eps_torque", "driver_torque", "eps_state")
ANGLE_ROLES = ESTIMATION_ROLES + ("command_mode", "command_angle")
CASCADE_ROLES = ESTIMATION_ROLES + ("command_mode", "path_lat_error", "path_heading_error", "path_curvature")
_VALUES = ("yaw_rate", "lat_accel", "speed", "steer_angle", "path_lat_error", "path_heading_error",
           "path_curvature", "path_curvature_rate", "command_angle")
_MODES = {0.0: Mode.OFF, 1.0: Mode.ANGLE, 2.0: Mode.CASCADE}
_OFF = Mode.OFF          # a module global: an Enum class attribute costs ~0.3 us a lookup (CPython 3.11)
_NAN = math.nan


class TickInput(NamedTuple):
    chain: ChainInput            # mode: the requested one if its inputs are fresh, else OFF
    requested: Mode              # what the command asks for (OFF while the command is stale)
    command_fresh: bool          # the command is fresh and a known mode
    missing: tuple[str, ...]     # roles stale, absent or non-finite for the requested mode
    estimation_ready: bool       # the estimation roles are fresh and finite
    driver_torque: float         # N m; 0 when the map has no driver torque, NaN when stale
    eps_torque: float            # N m measured at the pinion, NaN when not reported or stale
    eps_state: float             # the EPS_STATE code, NaN when not reported or stale
    since_frame: float           # s since the newest value of any role (inf before the first)


class InputReader:
    """Reads a RoleStore at a tick; role indices are resolved once (the tick is a hot path)."""

    def __init__(self, store: RoleStore) -> None:
        self.store = store
        self._idx = tuple(store.index.get(role, -1) for role in _VALUES)
        eps = tuple(role for role in EPS_ROLES if role in store.index)
        self._need = {mode: tuple((role, store.index.get(role, -1)) for role in roles)
                      for mode, roles in ((Mode.OFF, ESTIMATION_ROLES), (Mode.ANGLE, ANGLE_ROLES + eps),
                                          (Mode.CASCADE, CASCADE_ROLES + eps))}
        self._command = store.index.get("command_mode", -1)
        self._optional = tuple(store.index.get(role, -1) for role in ("driver_torque", "eps_torque", "eps_state"))
        self._path = store.index.get("path_lat_error", -1)

    def needed(self, mode: Mode) -> tuple[str, ...]:
        """The roles `mode` needs fresh."""
        return tuple(role for role, _ in self._need[mode])

    def _missing(self, mode: Mode, t: float) -> tuple[str, ...]:
        values, times, timeouts, isfinite = self.store.values, self.store.times, self.store.timeouts, math.isfinite
        return tuple([role for role, i in self._need[mode]
                      if i < 0 or t - times[i] > timeouts[i] or not isfinite(values[i])])

    def read(self, t: float, last_request: float) -> TickInput:
        """Chain input at time t; `last_request` stands for the applied torque when the car reports none."""
        store = self.store
        values, times, timeouts = store.values, store.times, store.timeouts
        (yaw_rate, lat_accel, speed, steer_angle, e_y, e_psi, kappa, kappa_rate, angle) = [
            values[i] if i >= 0 else _NAN for i in self._idx]
        i = self._command
        code = values[i] if i >= 0 and t - times[i] <= timeouts[i] else _NAN
        requested = _MODES.get(code, _OFF)
        missing = self._missing(requested, t)
        # every mode needs the estimation roles: the mode's missing roles tell whether they are fresh
        estimation_ready = not missing or (requested != _OFF and all(r not in missing for r in ESTIMATION_ROLES))
        i, j, k = self._optional
        driver = (values[i] if t - times[i] <= timeouts[i] else _NAN) if i >= 0 else 0.0   # none: no override detection
        eps = values[j] if j >= 0 and t - times[j] <= timeouts[j] else _NAN
        eps_state = values[k] if k >= 0 and t - times[k] <= timeouts[k] else _NAN
        applied = eps if math.isfinite(eps) else last_request
        i = self._path
        path_age = t - times[i] if i >= 0 else math.inf
        chain = new_tuple(ChainInput, (
            yaw_rate, lat_accel, speed, steer_angle, applied,
            e_y if e_y == e_y else 0.0, e_psi if e_psi == e_psi else 0.0, kappa if kappa == kappa else 0.0,
            kappa_rate if kappa_rate == kappa_rate else 0.0, requested if not missing else _OFF,
            angle if angle == angle else 0.0, path_age))
        return new_tuple(TickInput, (chain, requested, code in _MODES, missing, estimation_ready, driver, eps, eps_state,
                                     t - max(times)))
