"""The road and the drive: curvature and bank along time, the speed the driver holds, and the switch.

Built from a scenario spec (the mapping hil.scenario loads) with lateral_can.profiles:
`curvature` in 1/m, `bank_deg` in deg (positive: road lower on the left, as on the
inside of a left curve), `speed` in m/s, `driver_torque` in N m at the pinion (the
scenario convention: positive opposes a positive steer, like a load).  Profiles are functions of time from the start of the scenario.

The driver's switch (LATERAL_COMMAND.MODE): `command` = [[t, "off" | "angle" | "cascade"], ...],
the mode from each time on (a service engages only on a switch from off, so a scenario that
disengages and re-engages lists both).  Without it the switch is off until ENGAGE_AT and
then the scenario's mode.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

from lateral_can.profiles import profile

_DEG = math.pi / 180.0
ENGAGE_AT = 0.1                                     # s: the default switch-on time
COMMAND_MODES = {"off": 0, "angle": 1, "cascade": 2}


def command_steps(spec: Mapping) -> tuple[tuple[float, int], ...]:
    """(time, MODE code) switch points of a scenario, validated (ValueError names the problem)."""
    steps = spec.get("command")
    if steps is None:
        return ((0.0, 0), (ENGAGE_AT, COMMAND_MODES[spec.get("mode", "cascade")]))
    if not isinstance(steps, Sequence) or not steps:
        raise ValueError("command must be a non-empty array of [time, mode] pairs")
    out, last = [], -math.inf
    for i, step in enumerate(steps):
        if not (isinstance(step, Sequence) and len(step) == 2 and isinstance(step[0], (int, float))
                and not isinstance(step[0], bool) and step[1] in COMMAND_MODES):
            raise ValueError(f"command[{i}] must be [time, one of {', '.join(COMMAND_MODES)}], got {step!r}")
        if not (math.isfinite(step[0]) and step[0] >= 0.0 and step[0] > last):
            raise ValueError(f"command[{i}]: times must be finite, >= 0 and increasing, got {step[0]!r}")
        last = float(step[0])
        out.append((last, COMMAND_MODES[step[1]]))
    return tuple(out)
_new = tuple.__new__


class RoadSample(NamedTuple):
    v: float                # m/s
    v_dot: float            # m/s^2
    kappa: float            # 1/m
    kappa_rate: float       # 1/(m s), d kappa / dt along the drive
    bank: float             # rad
    driver_torque: float    # N m at the pinion, load sign


class Road:
    def __init__(self, spec: Mapping) -> None:
        self._speed = profile(spec.get("speed", 20.0))
        self._kappa = profile(spec.get("curvature", 0.0))
        self._bank = profile(spec.get("bank_deg", 0.0))
        driver = spec.get("driver_torque", 0.0)
        self.driver = profile(driver)   # t -> (N m, N m/s), load sign
        # the driver torque when it is a plain number (the plant then skips the profile call)
        self.driver_constant = float(driver) if isinstance(driver, (int, float)) else None
        steps = command_steps(spec)
        self._switch_times = [t for t, _ in steps]
        self._switch_modes = [m for _, m in steps]

    def command(self, t: float) -> int:
        """The switch's MODE code at t (off before the first switch point)."""
        i = bisect.bisect_right(self._switch_times, t) - 1
        return self._switch_modes[i] if i >= 0 else 0

    def at(self, t: float) -> RoadSample:
        v, v_dot = self._speed(t)
        kappa, kappa_rate = self._kappa(t)
        return _new(RoadSample, (v, v_dot, kappa, kappa_rate, self._bank(t)[0] * _DEG, self.driver(t)[0]))
