"""The numeric core's closed loop on its own full model (issue #2's acceptance).

The chain against core_plant.Plant (bicycle with side slip and bank, EPS with friction
and the aligning moment, a torque lag), with white sensor noise, 100 Hz path errors and
the torque held between 100 Hz ticks.  The emulator (hil/) and lateral_can.sim go
further (stiction, backlash, compliance, EPS delay, a 20 Hz camera); this loop checks
the core against the model it was designed on.
"""

from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from core_plant import Plant, PlantParams, PlantState, RoadInput

from lateral_can.chain import Chain, ChainInput, ChainParams, Mode
from lateral_can.scenarios import Scenario
from lateral_can.sim import compute_metrics


@dataclass(frozen=True)
class SensorParams:
    """Noise (1 sigma) and resolution of what the car reports."""

    yaw_rate_noise: float = 0.002        # rad/s
    lat_accel_noise: float = 0.05        # m/s^2
    speed_noise: float = 0.02            # m/s
    steer_resolution: float = math.radians(0.1)   # rad at the steering wheel
    e_y_noise: float = 0.005             # m, lane camera
    e_psi_noise: float = 0.0005          # rad
    kappa_noise: float = 2e-5            # 1/m


@dataclass(frozen=True)
class SimConfig:
    chain: ChainParams = field(default_factory=ChainParams)
    plant: PlantParams = field(default_factory=PlantParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    dt: float = 0.01            # controller period, s
    substeps: int = 10          # plant steps per controller tick (1 kHz)
    seed: int = 0


class LoopResult(NamedTuple):
    scenario: Scenario
    trace: dict[str, np.ndarray]
    metrics: dict[str, float]


_TRACE = ("t", "v", "kappa", "bank", "e_y", "e_psi", "beta", "yaw_rate", "theta", "theta_des", "torque",
          "torque_applied", "beta_est", "bank_est", "kappa_est", "dist_est", "dist_true", "valid", "mode")


def run(spec, config: SimConfig = SimConfig()) -> LoopResult:
    scenario = Scenario.from_spec(spec)
    plant = Plant(config.plant)
    chain = Chain(config.chain)
    rng = random.Random(config.seed)
    gauss = rng.gauss
    sp = config.sensors
    x = PlantState()._replace(**scenario.initial)
    mode = Mode.CASCADE if scenario.mode == "cascade" else Mode.ANGLE
    n_ticks = int(round(scenario.duration / config.dt))
    h = config.dt / config.substeps
    rows: dict[str, list[float]] = {k: [] for k in _TRACE}
    work = []
    torque = 0.0
    q = sp.steer_resolution
    for k in range(n_ticks):
        t = k * config.dt
        v, v_dot = scenario.speed(t)
        kappa, kappa_rate = scenario.curvature(t)
        bank, _ = scenario.bank(t)
        driver, _ = scenario.driver_torque(t)
        road = RoadInput(v, v_dot, kappa, bank, driver)
        out = plant.outputs(x, road)
        target = scenario.angle(t)[0] if scenario.angle is not None else 0.0
        inp = ChainInput(
            yaw_rate=out.yaw_rate + gauss(0.0, sp.yaw_rate_noise),
            lat_accel=out.lateral_accel + gauss(0.0, sp.lat_accel_noise),
            speed=v + gauss(0.0, sp.speed_noise),
            steer_angle=round(out.steer_angle / q) * q,
            torque_applied=x.torque,
            e_y=x.e_y + gauss(0.0, sp.e_y_noise),
            e_psi=x.e_psi + gauss(0.0, sp.e_psi_noise),
            kappa=kappa + gauss(0.0, sp.kappa_noise),
            kappa_rate=kappa_rate,
            mode=mode,
            angle_target=target,
        )
        t0 = time.perf_counter()
        res = chain.step(config.dt, inp)
        work.append(time.perf_counter() - t0)
        torque = res.torque
        for key, value in (("t", t), ("v", v), ("kappa", kappa), ("bank", bank), ("e_y", x.e_y),
                           ("e_psi", x.e_psi), ("beta", x.beta), ("yaw_rate", x.yaw_rate), ("theta", x.theta),
                           ("theta_des", res.theta_des), ("torque", torque), ("torque_applied", x.torque),
                           ("beta_est", res.beta), ("bank_est", res.bank_angle), ("kappa_est", res.kappa_est),
                           ("dist_est", res.disturbance), ("dist_true", out.aligning_torque + driver),
                           ("valid", float(res.valid)), ("mode", float(res.mode))):
            rows[key].append(value)
        for _ in range(config.substeps):
            x = plant.step(x, torque, road, h)
    trace = {k: np.asarray(v) for k, v in rows.items()}
    metrics = compute_metrics(scenario, trace, config.dt, np.asarray(work))
    return LoopResult(scenario, trace, metrics)
