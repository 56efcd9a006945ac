"""Scenario files: TOML in hil/scenarios/, one per name, loaded into a plain spec mapping.

The spec has the keys of lateral_can.scenarios.Scenario.from_spec (so the in-process
simulator reads the same files):

    name, description, mode ("angle" | "cascade"), duration (s), speed (m/s profile),
    curvature (1/m profile), bank_deg (deg profile), angle_deg (deg profile at the
    steering wheel, angle mode), driver_torque (N m profile at the pinion, load sign),
    initial (plant state overrides, SI), criteria (metric name -> upper bound),
    hoist (true: the car stands on a hoist, tires off the ground: no tire forces, no
    aligning moment; needs speed = 0; for EPS identification sweeps, eps-sweep),
    faults (an array of tables [[faults]]: kind, start, duration, message or role, and the
    kind's params; hil.faults), settings (the controller's configuration the scenario
    assumes: section -> key -> value as in the service's config file, e.g. a test track's
    bank allowance; the emulator does not read it, lateral_can.config applies it)

Profiles are those of lateral_can.profiles.  Criteria names are the metrics of
lateral_can.sim.compute_metrics; a scenario passes when every metric <= its bound.  A
scenario without faults or a command profile also needs disengaged_s <= 0 (the chain
steers from its engagement to the end) unless it sets that bound itself.
Faults act on the bus (hil.bus_car.BusCar); the in-process simulator has no bus and
runs a scenario without them.  The shipped fault scenarios are named fault-*.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path

from lateral_can.profiles import profile

from .faults import parse_faults
from .road import command_steps
from .sensors import ROLES

SCENARIO_DIR = Path(__file__).parent / "scenarios"
KEYS = frozenset({"name", "description", "mode", "duration", "speed", "curvature", "bank_deg", "angle_deg",
                  "driver_torque", "initial", "criteria", "faults", "command", "settings", "hoist"})
PROFILE_KEYS = ("speed", "curvature", "bank_deg", "angle_deg", "driver_torque")
INITIAL_KEYS = frozenset({"beta", "yaw_rate", "e_y", "e_psi", "theta", "rate"})
METRICS = frozenset({"lat_err_max_m", "lat_err_rms_m", "lat_err_final_m", "steer_err_rms_deg", "steer_err_final_deg",
                     "rise_time_s", "overshoot_pct", "torque_tv_nm_per_s", "bank_err_max_deg", "slip_err_rms_deg",
                     "curvature_est_err_pct", "disengaged_s"})
MODES = ("angle", "cascade")
FAULT_PREFIX = "fault-"


def names(faults: bool = False) -> list[str]:
    """The scenario names shipped in hil/scenarios, sorted: the nominal ones, or with
    `faults` the fault scenarios (fault-*)."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml") if p.stem.startswith(FAULT_PREFIX) == faults)


def load(name_or_path: str | Path) -> dict:
    """The spec of a shipped scenario by name, or of a TOML file by path; validated."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = SCENARIO_DIR / f"{name_or_path}.toml"
        if not path.is_file():
            raise ValueError(f"unknown scenario {str(name_or_path)!r}; "
                             f"known: {', '.join(names() + names(faults=True))}")
    with path.open("rb") as fh:
        spec = tomllib.load(fh)
    spec.setdefault("name", path.stem)
    validate(spec)
    return spec


def validate(spec: Mapping) -> None:
    """Raise ValueError naming the first problem in a scenario spec."""
    name = spec.get("name", "unnamed")
    unknown = set(spec) - KEYS
    if unknown:
        raise ValueError(f"scenario {name}: unknown key(s) {sorted(unknown)}; allowed {sorted(KEYS)}")
    if spec.get("mode", "cascade") not in MODES:
        raise ValueError(f"scenario {name}: mode must be one of {MODES}, got {spec.get('mode')!r}")
    duration = spec.get("duration")
    if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not (0.0 < duration < 3600.0):
        raise ValueError(f"scenario {name}: duration must be a number of seconds in (0, 3600)")
    hoist = spec.get("hoist", False)
    if not isinstance(hoist, bool):
        raise ValueError(f"scenario {name}: hoist must be true or false, got {hoist!r}")
    if hoist and spec.get("speed") != 0:
        raise ValueError(f"scenario {name}: hoist = true needs speed = 0 (a car on a hoist does not drive)")
    if spec.get("mode", "cascade") == "angle" and "angle_deg" not in spec:
        raise ValueError(f"scenario {name}: angle mode needs an angle_deg profile")
    for key in PROFILE_KEYS:
        if key in spec:
            try:
                profile(spec[key])
            except (ValueError, TypeError) as exc:
                raise ValueError(f"scenario {name}: {key}: {exc}") from None
    try:
        command_steps(spec)
    except ValueError as exc:
        raise ValueError(f"scenario {name}: {exc}") from None
    if set(spec.get("initial", {})) - INITIAL_KEYS:
        raise ValueError(f"scenario {name}: initial may set only {sorted(INITIAL_KEYS)}")
    settings = spec.get("settings", {})
    if not isinstance(settings, Mapping) or not all(isinstance(t, Mapping) for t in settings.values()):
        raise ValueError(f"scenario {name}: settings must be tables of keys, [settings.<section>]")
    for metric, bound in dict(spec.get("criteria", {})).items():
        if metric not in METRICS:
            raise ValueError(f"scenario {name}: unknown criterion {metric!r}; metrics: {sorted(METRICS)}")
        if isinstance(bound, bool) or not isinstance(bound, (int, float)) or not math.isfinite(bound):
            raise ValueError(f"scenario {name}: criterion {metric} must be a finite number")
    if "faults" in spec:
        try:
            faults = parse_faults(spec["faults"])
        except ValueError as exc:
            raise ValueError(f"scenario {name}: {exc}") from None
        for i, f in enumerate(faults):
            if f.start >= duration:
                raise ValueError(f"scenario {name}: faults[{i}].start must be < the duration {duration:g} s")
            if f.role is not None and f.role not in ROLES:
                raise ValueError(f"scenario {name}: faults[{i}].role {f.role!r} is not a role of the car; "
                                 f"known: {', '.join(ROLES)}")
