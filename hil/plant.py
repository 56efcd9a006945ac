"""The plant emulator: car body, steering gear, EPS unit, road and sensors, multi-rate.

A pure stepping API for the bus adapter (which owns the clock and the CAN frames):

    emu = Emulator(spec, EmulatorParams(), seed=0)      # spec: hil.scenario.load(name); roles=...: fewer
    res = emu.step(t_end, torque_request, request_active, request_time)
    res.samples   # [(role, t, value), ...] SI, due in (t_before, t_end], in time order
    res.truth     # Truth at t_end (beta, bank, e_y, aligning torque, ...) for metrics

Plant time advances in whole steps of params.step (k*h, no drift); step(t_end) runs every
step whose end is <= t_end.  The first call also returns the samples due at t = 0.  The request is the latest torque request frame: its value,
its REQUEST_ACTIVE flag and its receive time.  The EPS uses it from the first plant step
at or after its receive time (before that, the previous request), so the adapter may
call step() at any granularity; a new frame is recognised by its new receive time.  The scenario drives speed, road and driver torque, and
the LATERAL_COMMAND roles (mode and angle request).

Multi-rate: the steering gear (stiction, backlash, compliance), the EPS unit and the
driver torque run at the plant step (1 kHz); the car body, its tire forces and the road
at the body step (5 ms, 200 Hz: Heun with the road and the road-wheel angle at both
ends of the body step).  Between body steps the gear's aligning-moment load is the one
of the latest body step, linearised in the rack angle; the body state, the axle forces
and the road in truth() and the sensors are those of the latest body step (at most
4 ms old; the 10 ms messages at phase 0 see them fresh).  The sensors read the plant's state
where it is (hil.sensors.Sensors with this module's sources), nothing is built per sample.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

from lateral_can.numeric import FrozenParams
from lateral_can.profiles import profile

from .eps import _ACTIVE, _FAULT, _OFF, _READY, EpsController, EpsControllerParams, SteeringGear, SteeringParams
from .road import Road
from .sensors import Sample, SensorParams, Sensors, Store, Truth
from .vehicle import Body, CarParams

MODES = {"off": 0, "angle": 1, "cascade": 2}
_INITIAL = ("beta", "yaw_rate", "e_y", "e_psi", "theta", "rate")
_new = tuple.__new__
_DEG = math.pi / 180.0


@dataclass(frozen=True)
class EmulatorParams(FrozenParams):
    car: CarParams = field(default_factory=CarParams)
    steering: SteeringParams = field(default_factory=SteeringParams)
    ecu: EpsControllerParams = field(default_factory=EpsControllerParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    step: float = 0.001         # s, fixed plant step (1 kHz): gear, EPS unit, sensors
    body_step: float = 0.005    # s, the body's step, a whole number of plant steps

    def __post_init__(self) -> None:
        if not (0.0 < self.step <= 0.001):
            raise ValueError(f"emulator.step must be in (0, 0.001] s (>= 1 kHz), got {self.step!r}")
        n = round(self.body_step / self.step) if math.isfinite(self.body_step) else 0
        if not (1 <= n and abs(n * self.step - self.body_step) <= 1e-9 and self.body_step <= 0.01):
            raise ValueError(f"emulator.body_step must be a whole number of steps, <= 0.01 s, "
                             f"got {self.body_step!r}")

    @property
    def body_every(self) -> int:
        """Plant steps per body step."""
        return round(self.body_step / self.step)


class StepResult(NamedTuple):
    samples: list[Sample]
    truth: Truth


class Emulator:
    def __init__(self, scenario: Mapping, params: EmulatorParams = EmulatorParams(), seed: int = 0,
                 roles: Collection[str] | None = None, store: Store | None = None) -> None:
        """`roles`: the sensor roles to produce (None: all); the others are not sampled, and
        each produced sample is the one the full set gives (the same noise draw).  `store`: the
        samples go into it (a role store: index, values, times; the latest value per role and
        its time) instead of StepResult.samples (then empty)."""
        self.params = params
        self.scenario = scenario
        mode = scenario.get("mode", "cascade")
        if mode not in MODES:
            raise ValueError(f"scenario mode must be one of {', '.join(MODES)}, got {mode!r}")
        initial = dict(scenario.get("initial", {}))
        if set(initial) - set(_INITIAL):
            raise ValueError(f"scenario initial may set only {', '.join(_INITIAL)}")
        self._mode = MODES[mode]
        self._initial = {k: float(v) for k, v in initial.items()}
        angle = scenario.get("angle_deg")
        self._angle = profile(angle) if angle is not None else None
        self._road = Road(scenario)
        self.body = Body(params.car, hoist=bool(scenario.get("hoist", False)))
        self.gear = SteeringGear(params.steering)
        self.ecu = EpsController(params.ecu)
        vp = params.car.vehicle
        self._ratio = vp.steering_ratio
        self._inv_ratio = 1.0 / vp.steering_ratio
        self._inv_m = 1.0 / vp.mass
        self._h = params.step
        self._driver = self._road.driver
        self.sensors = Sensors(params.sensors, params.step, self._sources(), seed, roles, store)
        self.ecu._setup(self._h)
        # the 1 kHz loop's constants, unpacked once a call (the negations spare a step's work)
        h = self._h
        ijp, bp, fkp, fsp, ijr, br, fkr, fsr, gap, kg, cg, stop = self.gear._k
        timeout, ramp, dz, kd, limit, grad, _, _ = self.ecu._k
        self._loop = (h * ijp, bp, fkp, fsp, -fsp, h * ijr, br, fkr, fsr, -fsr, gap, -gap, kg, cg, stop, -stop,
                      timeout, ramp, -ramp, dz, -dz, kd, limit, -limit, grad, -grad, self.ecu._alpha,
                      params.body_every, params.body_step, self._road.driver_constant)
        self.reset(seed)

    def _sources(self) -> dict[str, Callable[[], float]]:
        """Per role, its true value at the current plant state (the readings' physics: hil.sensors).
        The loop writes back what they read before it samples (plant step, pinion angle and rate,
        EPS torque and state); the road sample, the forces and the body are those of the latest
        body step."""
        body, gear, ecu, h = self.body, self.gear, self.ecu, self._h
        lf, half, inv_m = self.params.car.vehicle.lf, 0.5 * self.params.car.track_width, self._inv_m
        tilt = self.params.car.vehicle.lat_accel_gain * inv_m     # the body-fixed sensor rolls with the body
        driver, constant, angle, road = self._driver, self._road.driver_constant, self._angle, self._road

        def front() -> float:
            v = self._r[0]
            return math.hypot(v, v * body.beta + lf * body.yaw_rate)

        return {
            "yaw_rate": lambda: body.yaw_rate,
            "lat_accel": lambda: (self._f[0] + self._f[1]) * tilt,
            "lon_accel": lambda: self._r[1],
            "speed": lambda: self._r[0],
            "wheel_speed_fl": lambda: max(0.0, front() - body.yaw_rate * half),
            "wheel_speed_fr": lambda: max(0.0, front() + body.yaw_rate * half),
            "wheel_speed_rl": lambda: max(0.0, self._r[0] - body.yaw_rate * half),
            "wheel_speed_rr": lambda: max(0.0, self._r[0] + body.yaw_rate * half),
            "steer_angle": lambda: gear.theta,
            "steer_rate": lambda: gear.rate,
            "eps_torque": lambda: ecu.torque,
            "driver_torque": (lambda: -constant) if constant is not None else (lambda: -driver(self._k * h)[0]),
            "eps_state": lambda: ecu.state._value_,
            "path_lat_error": lambda: body.e_y,
            "path_heading_error": lambda: body.e_psi,
            "path_quality": lambda: 3,
            "path_curvature": lambda: self._r[2],
            "path_curvature_rate": lambda: self._r[3],
            "command_mode": lambda: road.command(self._k * h),
            "command_angle": (lambda: angle(self._k * h)[0] * _DEG) if angle is not None else (lambda: 0.0),
        }

    def reset(self, seed: int = 0) -> None:
        i = self._initial
        self.body.reset(i.get("beta", 0.0), i.get("yaw_rate", 0.0), i.get("e_y", 0.0), i.get("e_psi", 0.0))
        self.gear.reset(i.get("theta", 0.0), i.get("rate", 0.0))
        self.ecu.reset()
        self.ecu._setup(self._h)
        self.sensors.reset(seed)
        self._k = 0
        self._req = (0.0, False, -math.inf)
        self._prev = self._req
        self._r = self._road.at(0.0)
        self._f = self.body.forces(self._r[0], self.gear.rack * self._inv_ratio)
        self._xa = self.gear.rack
        self._fresh = True

    @property
    def t(self) -> float:
        """Plant time, s."""
        return self._k * self.params.step

    def truth(self) -> Truth:
        r, f, b, g, e = self._r, self._f, self.body, self.gear, self.ecu
        t = self._k * self._h
        x = g.rack
        c = self._road.driver_constant
        return _new(Truth, (t, r[0], r[1], r[2], r[3], r[4], b.beta, b.yaw_rate, b.e_y, b.e_psi, b.distance,
                            g.theta, g.rate, x * self._inv_ratio, e.torque, e.target, f[3] + f[4] * (x - self._xa),
                            c if c is not None else self._driver(t)[0], e.state._value_, f[0], f[1],
                            (f[0] + f[1]) * self._inv_m, self._mode,
                            self._angle(t)[0] * _DEG if self._angle is not None else 0.0))

    def step(self, t_end: float, torque_request: float = 0.0, request_active: bool = False,
             request_time: float = -math.inf) -> StepResult:
        """Advance the plant to t_end (whole steps) with the latest torque request; a
        non-finite t_end advances nothing.

        The 1 kHz loop inlines EpsController.step and SteeringGear.step (their state in
        locals, written back at the end); tests/test_hil_plant.py pins it to the blocks' own
        step() bit for bit.  While the EPS is engaged with a fresh, finite, flagged request
        (until the step it times out, `k_fast`) the state machine is skipped.  Body steps,
        sampling instants and the switch to a newly received request are events: one
        comparison a step (`k_event`, the nearest of them)."""
        if request_time != self._req[2]:
            self._prev, self._req = self._req, (torque_request, bool(request_active), request_time)
        h = self._h
        n_end = int(math.floor(t_end / h + 1e-6)) if math.isfinite(t_end) else self._k
        gear, ecu, sensors = self.gear, self.ecu, self.sensors
        out: list[Sample] = []
        if self._fresh:
            self._fresh = False
            sensors.sample(0, out)
        k = self._k
        if k >= n_end:
            return _new(StepResult, (out, self.truth()))
        (hjp, bp, fkp, fsp, nfsp, hjr, br, fkr, fsr, nfsr, gap_b, ngap, kg, cg, stop, nstop, timeout, ramp, nramp,
         dz, ndz, kd, limit, nlimit, grad, ngrad, alpha, n_body, hb, constant) = self._loop
        never = n_end + 1
        road, sample, gap = self._road, sensors.sample, sensors.gap
        driver, road_at, body_step, inv_ratio = road.driver, road.at, self.body.step, self._inv_ratio
        cur, prev = self._req, self._prev
        # the request in effect: prev before cur's receive time, cur from the first step at or after it
        q, a, tq = cur if k * h >= cur[2] else prev
        k_cur = never
        if not k * h >= cur[2] and cur[2] < math.inf:
            k_cur = max(k, int(cur[2] / h) - 1)
            while not k_cur * h >= cur[2]:
                k_cur += 1
        driven = constant is None
        drv = 0.0 if constant is None else constant
        r, f, xa = self._r, self._f, self._xa
        tau_a, slope = f[3], f[4]
        theta, w, x, wr = gear.theta, gear.rate, gear.rack, gear.rack_rate
        line, i, n_line = ecu._line, ecu._i, len(ecu._line)
        state, target, lagged, torque = ecu.state, ecu.target, ecu.lagged, ecu.torque
        transition = ecu._transition
        powered = not (state is _OFF or state is _FAULT)
        k_fast = _fresh_until(k, tq, h, timeout, never) if state is _ACTIVE and a and q - q == 0.0 else -1
        k_body = k - k % n_body + n_body
        cycle = len(gap)
        k_sample = k + gap[k % cycle]
        k_event = min(k_body, k_sample, k_cur) - 1       # the step at whose end the next event is due
        for k in range(k, n_end):
            # EPS unit (EpsController.step)
            if k < k_fast:
                target = q
            else:
                t = k * h
                if not (state is _ACTIVE and t - tq <= timeout and q - q == 0.0):
                    ecu.state = state
                    state = transition(t, q, a, tq)
                elif not a:
                    state = _READY
                if state is _ACTIVE and a:
                    target = q
                elif target > ramp:
                    target -= ramp
                elif target < nramp:
                    target += ramp
                else:
                    target = 0.0
                powered = not (state is _OFF or state is _FAULT)
                k_fast = _fresh_until(k + 1, tq, h, timeout, never) if state is _ACTIVE and a and q - q == 0.0 else -1
            if driven:
                drv = driver(k * h)[0]
            delayed = line[i]
            line[i] = target
            i += 1
            if i == n_line:
                i = 0
            if delayed > dz:
                delayed -= dz
            elif delayed < ndz:
                delayed += dz
            else:
                delayed = 0.0
            lagged = lagged + alpha * (delayed - lagged)
            if powered:
                command = lagged - kd * w
                if command > limit:
                    command = limit
                elif command < nlimit:
                    command = nlimit
            else:
                command = 0.0
            change = command - torque
            torque += grad if change > grad else (ngrad if change < ngrad else change)
            # steering gear (SteeringGear.step with _karnopp on each side)
            d = theta - x
            if d > gap_b:
                tg = kg * (d - gap_b) + cg * (w - wr)
                if tg < 0.0:
                    tg = 0.0
            elif d < ngap:
                tg = kg * (d + gap_b) + cg * (w - wr)
                if tg > 0.0:
                    tg = 0.0
            else:
                tg = 0.0
            net = torque - drv - bp * w - tg
            if w == 0.0:
                w = hjp * (net - fkp) if net > fsp else (hjp * (net + fkp) if net < nfsp else 0.0)
            else:
                new = w + hjp * (net - fkp if w > 0.0 else net + fkp)
                w = new if new * w > 0.0 else 0.0
            net = tg - (tau_a + slope * (x - xa)) - br * wr
            if wr == 0.0:
                wr = hjr * (net - fkr) if net > fsr else (hjr * (net + fkr) if net < nfsr else 0.0)
            else:
                new = wr + hjr * (net - fkr if wr > 0.0 else net + fkr)
                wr = new if new * wr > 0.0 else 0.0
            x += h * wr
            if x > stop:
                x, wr = stop, 0.0
            elif x < nstop:
                x, wr = nstop, 0.0
            theta += h * w
            if k == k_event:
                k += 1
                if k == k_body:
                    now = road_at(k * h)
                    f = body_step(hb, r, now, x * inv_ratio, f)
                    r, xa, tau_a, slope = now, x, f[3], f[4]
                    self._r, self._f, self._xa = r, f, xa
                    k_body += n_body
                if k == k_sample:
                    self._k = k
                    gear.theta, gear.rate, ecu.torque, ecu.state = theta, w, torque, state
                    sample(k, out)
                    k_sample += gap[k % cycle]
                if k == k_cur:
                    q, a, tq = cur
                    k_fast = _fresh_until(k, tq, h, timeout, never) if state is _ACTIVE and a and q - q == 0.0 else -1
                    k_cur = never
                k_event = (k_body if k_body < k_sample else k_sample) - 1
                if k_cur <= k_event:
                    k_event = k_cur - 1
        self._k = n_end
        gear.theta, gear.rate, gear.rack, gear.rack_rate = theta, w, x, wr
        ecu.state, ecu.target, ecu.lagged, ecu.torque, ecu._i = state, target, lagged, torque, i
        return _new(StepResult, (out, self.truth()))


def _fresh_until(k: int, tq: float, h: float, timeout: float, never: int) -> int:
    """The first step >= k at which a request received at tq has timed out (k*h - tq > timeout,
    EpsController's test), at most `never`; k if it already has (or tq is -inf or NaN)."""
    if not tq > -math.inf:
        return k
    due = (tq + timeout) / h
    if not due < never:
        return never
    n = max(k, int(due) - 1)
    while n > k and (n - 1) * h - tq > timeout:
        n -= 1
    while n * h - tq <= timeout and n < never:
        n += 1
    return n
