"""Scenarios: what the road, the speed and the driver request do, and what counts as a pass.

The files live in hil/scenarios/ (the emulator drives the same ones); the format and
its validation are hil/scenario.py's.  Here a spec becomes profiles for the metrics.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from hil import scenario as files

from .config import ServiceConfig, load_config
from .profiles import ProfileFn, profile

names = files.names
# A nominal scenario (no faults, no command profile) steers from its engagement to its end.
STEERS_THROUGHOUT = {"disengaged_s": 0.0}


def load(name_or_path: str | Path) -> dict:
    """A shipped scenario by name, or a TOML file by path (ValueError naming the problem)."""
    return files.load(name_or_path)


def service_config(spec: Mapping, path: str | Path | None = None, overrides: Iterable[str] = (),
                   environ: Mapping[str, str] | None = None, check: bool = True) -> ServiceConfig:
    """The configuration to run `spec` with: its settings, then the user's file, environment and
    ``--set`` over them (config.load_config, whose `check` builds the chain once; ValueError naming
    the key)."""
    return load_config(path, overrides, environ, check, settings=spec.get("settings"),
                       settings_origin=f"scenario {spec.get('name', 'unnamed')} settings")


def _scaled(fn: ProfileFn, k: float) -> ProfileFn:
    return lambda t: tuple(k * x for x in fn(t))  # type: ignore[return-value]


@dataclass(frozen=True)
class Scenario:
    name: str
    mode: str
    duration: float
    speed: ProfileFn
    curvature: ProfileFn
    bank: ProfileFn                       # rad
    angle: ProfileFn | None               # rad, steering-wheel angle request (angle mode)
    driver_torque: ProfileFn
    initial: Mapping[str, float] = field(default_factory=dict)
    criteria: Mapping[str, float] = field(default_factory=dict)
    description: str = ""

    @classmethod
    def from_spec(cls, spec: Mapping) -> "Scenario":
        files.validate(spec)
        deg = math.pi / 180.0
        return cls(
            name=str(spec.get("name", "unnamed")),
            mode=spec.get("mode", "cascade"),
            duration=float(spec["duration"]),
            speed=profile(spec.get("speed", 20.0)),
            curvature=profile(spec.get("curvature", 0.0)),
            bank=_scaled(profile(spec.get("bank_deg", 0.0)), deg),
            angle=_scaled(profile(spec["angle_deg"]), deg) if "angle_deg" in spec else None,
            driver_torque=profile(spec.get("driver_torque", 0.0)),
            initial={k: float(v) for k, v in dict(spec.get("initial", {})).items()},
            criteria={**({} if "faults" in spec or "command" in spec else STEERS_THROUGHOUT),
                      **{str(k): float(v) for k, v in dict(spec.get("criteria", {})).items()}},
            description=str(spec.get("description", "")),
        )
