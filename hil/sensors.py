"""What the emulated car reports: each role at its message's rate, with noise, bias and
quantisation to the DBC resolution, seeded (numpy's PCG64).

Roles and units are those of the signal map (SI, ISO 8855 signs).  A group is one
message's timing: its period and its phase within the period (ECUs are not aligned), in
whole plant steps.  Physics of the readings (hil.plant's sources compute them):

- lat_accel: an accelerometer reads the specific force, the tire forces over mass
  (F_yf + F_yr)/m, not the bank force; on a bank at steady state v*psi' - g*sin(bank).  On a
  body that rolls (the car's vehicle.roll_gradient k) it reads that times 1 + g*k.
- lon_accel: v' (no grade).
- wheel speeds: the axle's speed along the car plus/minus psi'*track/2 (right side
  faster turning left); the front axle moves at sqrt(v^2 + (v*beta + lf*psi')^2).
- driver_torque: ISO sign (positive turns the wheel left), the negative of the scenario's
  load-sign driver torque.
- path roles: the lane camera's lateral and heading error ("path minus vehicle"), the
  road's curvature and curvature rate, sampled at 20 Hz (the receiver holds each value
  until the next frame), and quality 3 (high).
- command_mode/command_angle: the driver/ADAS switch (LATERAL_COMMAND): the scenario's
  mode and steering-wheel angle request.
Discrete roles (eps_state, path_quality, command_mode) carry ints without noise.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np

from lateral_can.numeric import FrozenParams

_D = math.pi / 180.0
_BATCH = 4096
_ROUND = 1.5 * 2.0 ** 52
_KMH = 1.0 / 3.6
_NEVER = 1 << 62     # a step count no run reaches


@dataclass(frozen=True)
class Channel(FrozenParams):
    noise: float = 0.0       # 1 sigma, SI
    bias: float = 0.0        # constant offset, SI
    resolution: float = 0.0  # quantisation step, SI (the DBC factor); 0: none

    def __post_init__(self) -> None:
        for name in ("noise", "resolution"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"sensor channel {name} must be >= 0, got {value!r}")
        if not math.isfinite(self.bias):
            raise ValueError(f"sensor channel bias must be finite, got {self.bias!r}")


@dataclass(frozen=True)
class Group(FrozenParams):
    """One message's timing and the roles it carries."""

    period: float                 # s
    phase: float                  # s, offset within the period
    roles: tuple[str, ...]

    def __post_init__(self) -> None:
        if not (self.period > 0.0 and 0.0 <= self.phase < self.period):
            raise ValueError(f"sensor group {self.roles}: need period > 0 and 0 <= phase < period")


def _groups() -> tuple[Group, ...]:
    return (
        Group(0.010, 0.000, ("yaw_rate", "lat_accel", "lon_accel")),                  # VEHICLE_DYNAMICS
        Group(0.010, 0.002, ("steer_angle", "steer_rate")),                           # STEERING
        Group(0.010, 0.004, ("eps_torque", "driver_torque", "eps_state")),            # EPS_STATUS
        Group(0.020, 0.006, ("speed",)),                                              # VEHICLE_SPEED
        Group(0.020, 0.016, ("wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr")),
        Group(0.050, 0.008, ("path_lat_error", "path_heading_error", "path_quality",  # PATH_ERRORS,
                             "path_curvature", "path_curvature_rate")),               # PATH_CURVATURE
        Group(0.050, 0.000, ("command_mode", "command_angle")),                       # LATERAL_COMMAND
    )


@dataclass(frozen=True)
class SensorParams(FrozenParams):
    """Noise, bias and resolution per role (resolutions: dbc/lateral_can.dbc), and the timing."""

    yaw_rate: Channel = Channel(0.002, 0.0005, 0.01 * _D)           # rad/s
    lat_accel: Channel = Channel(0.05, 0.02, 0.01)                  # m/s^2
    lon_accel: Channel = Channel(0.05, 0.0, 0.01)                   # m/s^2
    speed: Channel = Channel(0.02, 0.0, 0.01 * _KMH)                # m/s
    wheel_speed: Channel = Channel(0.03, 0.0, 0.05 * _KMH)          # m/s, each wheel
    steer_angle: Channel = Channel(0.0, 0.0, 0.1 * _D)              # rad at the steering wheel
    steer_rate: Channel = Channel(0.5 * _D, 0.0, 1.0 * _D)          # rad/s
    eps_torque: Channel = Channel(0.02, 0.0, 0.01)                  # N m
    driver_torque: Channel = Channel(0.02, 0.0, 0.01)               # N m
    path_lat_error: Channel = Channel(0.005, 0.0, 0.001)            # m
    path_heading_error: Channel = Channel(0.0005, 0.0, 0.0001)      # rad
    path_curvature: Channel = Channel(2e-5, 0.0, 4e-6)              # 1/m
    path_curvature_rate: Channel = Channel(5e-6, 0.0, 1e-6)         # 1/(m s)
    command_angle: Channel = Channel(0.0, 0.0, 0.1 * _D)            # rad at the steering wheel
    groups: tuple[Group, ...] = field(default_factory=_groups)

    def __post_init__(self) -> None:
        for g in self.groups:
            for role in g.roles:
                if role not in ROLES:
                    raise ValueError(f"sensors: unknown role {role!r}; known: {', '.join(ROLES)}")

    def channel(self, role: str) -> Channel | None:
        """The noise model of a role (None: a discrete role)."""
        if role in _DISCRETE:
            return None
        return getattr(self, "wheel_speed" if role.startswith("wheel_speed") else role)


class Truth(NamedTuple):
    """The plant's true state at one instant, SI (what metrics compare against)."""

    t: float
    v: float
    v_dot: float
    kappa: float
    kappa_rate: float
    bank: float             # rad
    beta: float
    yaw_rate: float
    e_y: float
    e_psi: float
    distance: float
    theta: float            # rad, pinion = steering-wheel angle
    rate: float             # rad/s, pinion rate
    delta: float            # rad, road-wheel angle (after backlash and compliance)
    torque: float           # N m, applied EPS torque at the pinion
    target: float           # N m, the EPS's gated request
    aligning: float         # N m, aligning moment at the pinion
    driver_torque: float    # N m, scenario (load) sign
    eps_state: int
    fyf: float
    fyr: float
    lat_accel: float        # m/s^2, (F_yf + F_yr)/m
    mode: int               # commanded mode: 0 off, 1 angle, 2 cascade
    angle_request: float    # rad, steering-wheel angle request (angle mode)


ROLES = ("yaw_rate", "lat_accel", "lon_accel", "speed", "wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl",
         "wheel_speed_rr", "steer_angle", "steer_rate", "eps_torque", "driver_torque", "eps_state",
         "path_lat_error", "path_heading_error", "path_quality", "path_curvature", "path_curvature_rate",
         "command_mode", "command_angle")
_DISCRETE = {"eps_state", "path_quality", "command_mode"}

Sample = tuple[str, float, float]   # (role, t, value), SI
Source = Callable[[], float]        # the true value of a role at the plant's current state


class Store(Protocol):
    """Where samples go (lateral_can's RoleStore): the latest value and its time per role."""

    index: Mapping[str, int]
    values: list[float]
    times: list[float]


class Sensors:
    """Samples the roles due at a plant step; deterministic for a seed.

    The true values come from `sources` (role -> a function of no arguments reading the
    plant's current state), so sampling builds nothing per instant.  `roles` limits what
    is produced (None: every role of the groups); the noise draws of the others are still
    taken, in order, so each produced sample is the one the full set gives, bit for bit.
    With a `store` each sample is written there instead, the latest per role, and
    only roles the store has are produced."""

    def __init__(self, params: SensorParams, h: float, sources: Mapping[str, Source], seed: int = 0,
                 roles: Collection[str] | None = None, store: Store | None = None) -> None:
        self.params = params
        self._h = h
        if roles is not None and set(roles) - set(ROLES):
            raise ValueError(f"sensors: unknown role(s) {sorted(set(roles) - set(ROLES))}; known: {', '.join(ROLES)}")
        groups = []
        for g in params.groups:
            period = int(round(g.period / h))
            if period < 1 or abs(period * h - g.period) > 1e-9 or abs(round(g.phase / h) * h - g.phase) > 1e-9:
                raise ValueError(f"sensor group {g.roles}: period and phase must be whole plant steps of {h} s")
            groups.append((period, int(round(g.phase / h)) % period, g.roles))
        # the schedule repeats every lcm of the periods; per step in it, the channels due in order
        cycle = math.lcm(*(g[0] for g in groups)) if groups else 1
        due = [[role for period, phase, names in groups if k % period == phase for role in names]
               for k in range(cycle)]
        wanted = set(ROLES if roles is None else roles)
        if store is not None:
            wanted &= set(store.index)
            self._values, self._times = store.values, store.times
        self.sample = self._into_store if store is not None else self._into_list
        def unwanted_draws(steps: range) -> int:
            return sum(1 for j in steps for role in due[j]
                       if role not in wanted and (c := params.channel(role)) is not None and c.noise)

        # steps that sample: those with a wanted role; the draws of the others are taken before
        # the first one's samples (steps before it) and after each one's (up to the next)
        visited = [k for k in range(cycle) if any(r in wanted for r in due[k])]
        self._table: list[tuple] = [()] * cycle
        self._discard = [0] * cycle
        for n, k in enumerate(visited):
            entries, skip = [], 0 if n else unwanted_draws(range(k))
            for role in due[k]:
                c = params.channel(role)
                if role not in wanted:
                    skip += 1 if c is not None and c.noise else 0
                    continue
                entries.append((store.index[role] if store is not None else role, sources[role], c is None, skip,
                                c.noise if c else 0.0, c.bias if c else 0.0, c.resolution if c else 0.0))
                skip = 0
            k_next = visited[n + 1] if n + 1 < len(visited) else cycle
            self._table[k] = tuple(entries)
            self._discard[k] = skip + unwanted_draws(range(k + 1, k_next))
        # from step k, the next one that samples is k + gap[k % cycle] (none: never)
        self.gap = tuple(next((v - j for v in visited if v > j), visited[0] + cycle - j) if visited else _NEVER
                         for j in range(cycle))
        self._cycle = cycle
        self.reset(seed)

    def reset(self, seed: int = 0) -> None:
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._normal: list[float] = []
        self._left = 0              # draws are taken from the end of the batch: _normal[_left - 1]

    def _refill(self, left: int) -> tuple[list[float], int]:
        """Standard normal draws, made in batches (one numpy call per _BATCH samples): the batch
        and the draws left in it once `-left` more are taken from it (refilled as often as needed)."""
        while left < 0:
            self._normal = self._rng.standard_normal(_BATCH).tolist()
            left += _BATCH
        return self._normal, left

    def _into_list(self, k: int, out: list[Sample], _round: float = _ROUND) -> None:
        """Append the samples due at visited step k (time k*h) to out."""
        normal, left, t = self._normal, self._left, k * self._h
        slot = k % self._cycle
        for role, get, discrete, skip, noise, bias, q in self._table[slot]:
            if skip:
                left -= skip
                if left < 0:
                    normal, left = self._refill(left)
            if discrete:
                out.append((role, t, get()))
                continue
            x = get() + bias
            if noise:
                left -= 1
                if left < 0:
                    normal, left = self._refill(left)
                x += noise * normal[left]
            if q:   # round half to even, as round(x / q), by the float adder (|x / q| < 2**51)
                x = (x / q + _round - _round) * q
            out.append((role, t, x))
        self._left = left - self._discard[slot]

    def _into_store(self, k: int, out: list[Sample], _round: float = _ROUND) -> None:
        """Write the samples due at visited step k (time k*h) into the store (out stays empty)."""
        normal, left, t, values, times = self._normal, self._left, k * self._h, self._values, self._times
        slot = k % self._cycle
        for i, get, discrete, skip, noise, bias, q in self._table[slot]:
            if skip:
                left -= skip
                if left < 0:
                    normal, left = self._refill(left)
            if discrete:
                values[i] = get()
                times[i] = t
                continue
            x = get() + bias
            if noise:
                left -= 1
                if left < 0:
                    normal, left = self._refill(left)
                x += noise * normal[left]
            if q:
                x = (x / q + _round - _round) * q
            values[i] = x
            times[i] = t
        self._left = left - self._discard[slot]
