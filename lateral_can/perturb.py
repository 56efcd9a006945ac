"""Named perturbations for controller comparisons: transformations of (spec, SimConfig).

Each perturbation changes one side only, so the controller and the car disagree:

- model (vehicle): the controller's bicycle model (`SimConfig.chain.vehicle`: what the EKF,
  the TTC and the lateral limiter believe) off by +-30 % in mass, yaw inertia or cornering
  stiffness (front and rear together); the car (`SimConfig.emulator.car`) keeps its own.
  `model+30` / `model-30` combine them as mass and yaw inertia one way and the cornering
  stiffness the other: scaling all three alike would leave C/m and C/Iz, hence every
  coefficient of (2.10), unchanged (the combination that moves them all is the heavier car
  on less grip, and its opposite).
- eps: the controller's lumped EPS model (`SimConfig.chain.eps`: the SMO and the SAC,
  eq. 3.1) off by +-50 % in J, b or F; the car's steering gear (`emulator.steering`) is
  unchanged.
- bias: a constant offset added to one sensor of the car (`emulator.sensors`): yaw rate
  +0.5 deg/s, lateral acceleration +0.2 m/s^2, steering-wheel angle +1 deg.
- delay: the car's EPS unit answers 20, 40 or 60 ms later (`emulator.ecu.delay` + extra).

`apply(name, spec, config)` returns the new pair; the inputs are not modified.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import NamedTuple

from .sim import SimConfig

Transform = Callable[[Mapping, SimConfig], tuple[Mapping, SimConfig]]
MODEL_SHIFT = 0.30          # +-30 % in the vehicle model
EPS_SHIFT = 0.50            # +-50 % in the EPS model
BIAS = {"yaw_rate": math.radians(0.5), "lat_accel": 0.2, "steer_angle": math.radians(1.0)}   # SI
DELAYS_MS = (20, 40, 60)


class Perturbation(NamedTuple):
    name: str
    description: str
    transform: Transform


def _vehicle(scale: Mapping[str, float]) -> Transform:
    """The controller's vehicle model with fields scaled (cf/cr scaled together as `c`)."""
    def transform(spec: Mapping, config: SimConfig) -> tuple[Mapping, SimConfig]:
        v = config.chain.vehicle
        changes = {}
        for key, factor in scale.items():
            for name in ("cf", "cr") if key == "c" else (key,):
                changes[name] = getattr(v, name) * factor
        chain = dataclasses.replace(config.chain, vehicle=dataclasses.replace(v, **changes))
        return spec, dataclasses.replace(config, chain=chain)
    return transform


def _eps(name: str, factor: float) -> Transform:
    def transform(spec: Mapping, config: SimConfig) -> tuple[Mapping, SimConfig]:
        e = config.chain.eps
        chain = dataclasses.replace(config.chain, eps=dataclasses.replace(e, **{name: getattr(e, name) * factor}))
        return spec, dataclasses.replace(config, chain=chain)
    return transform


def _bias(role: str, offset: float) -> Transform:
    def transform(spec: Mapping, config: SimConfig) -> tuple[Mapping, SimConfig]:
        s = config.emulator.sensors
        ch = getattr(s, role)
        sensors = dataclasses.replace(s, **{role: dataclasses.replace(ch, bias=ch.bias + offset)})
        return spec, dataclasses.replace(config, emulator=dataclasses.replace(config.emulator, sensors=sensors))
    return transform


def _delay(extra: float) -> Transform:
    def transform(spec: Mapping, config: SimConfig) -> tuple[Mapping, SimConfig]:
        ecu = config.emulator.ecu
        emulator = dataclasses.replace(config.emulator, ecu=dataclasses.replace(ecu, delay=ecu.delay + extra))
        return spec, dataclasses.replace(config, emulator=emulator)
    return transform


def _nominal(spec: Mapping, config: SimConfig) -> tuple[Mapping, SimConfig]:
    return spec, config


def _table() -> dict[str, Perturbation]:
    pct = round(MODEL_SHIFT * 100)
    items = [Perturbation("nominal", "the controller's models are the car's defaults", _nominal)]
    for sign, f in (("+", 1.0 + MODEL_SHIFT), ("-", 1.0 - MODEL_SHIFT)):
        for key, field, what in (("mass", "mass", "mass"), ("yaw_inertia", "yaw_inertia", "yaw inertia"),
                                 ("cornering", "c", "cornering stiffness Cf and Cr")):
            items.append(Perturbation(f"{key}{sign}{pct}", f"controller's {what} x{f:g}", _vehicle({field: f})))
        g = 2.0 - f
        items.append(Perturbation(f"model{sign}{pct}", f"controller's mass and yaw inertia x{f:g}, "
                                  f"cornering stiffness x{g:g}", _vehicle({"mass": f, "yaw_inertia": f, "c": g})))
    epct = round(EPS_SHIFT * 100)
    for key, field, what in (("J", "inertia", "inertia J"), ("b", "damping", "damping b"),
                             ("F", "friction", "friction F")):
        for sign, f in (("+", 1.0 + EPS_SHIFT), ("-", 1.0 - EPS_SHIFT)):
            items.append(Perturbation(f"eps-{key}{sign}{epct}", f"controller's EPS {what} x{f:g}", _eps(field, f)))
    for role, label, shown in (("yaw_rate", "yaw", "+0.5 deg/s"), ("lat_accel", "ay", "+0.2 m/s^2"),
                               ("steer_angle", "steer", "+1 deg")):
        items.append(Perturbation(f"bias-{label}", f"car's {role} sensor reads {shown} off", _bias(role, BIAS[role])))
    for ms in DELAYS_MS:
        items.append(Perturbation(f"delay+{ms}", f"car's EPS answers {ms} ms later", _delay(ms / 1000.0)))
    return {p.name: p for p in items}


PERTURBATIONS: dict[str, Perturbation] = _table()


def apply(name: str, spec: Mapping, config: SimConfig) -> tuple[Mapping, SimConfig]:
    """(spec, config) under the perturbation `name` (ValueError naming the known ones)."""
    if name not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {name!r}; known: {', '.join(PERTURBATIONS)}")
    return PERTURBATIONS[name].transform(spec, config)
