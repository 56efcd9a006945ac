"""Controller comparison sweeps: scenarios x controllers x speeds x perturbations.

A case is one deterministic `sim.run` (or `drives` of them in a row, each from the learned state
the one before left): a scenario (its speed profile replaced by a constant
speed, optionally cut to a shorter duration), a controller pair (every TTC with every SAC in
cascade scenarios; the SAC alone in angle scenarios), a perturbation (lateral_can.perturb)
and a seed derived from the scenario part of the case's name, `scenario@speed` (`case_seed`:
SHA-256, stable across processes and machines, unlike hash()).  The controllers and
perturbations compared on one road at one speed thus see the same sensor noise (common
random numbers: at the noise floor, seeds alone move a lateral RMS by +-10 %, which would
blur ratios between controllers or to nominal).  A case runs to one row of figures
(`ROW_KEYS`); the rows of a sweep are the same serially in-process or on any Dask cluster
(only `wall_s` differs).

The configuration of a case is resolved where the sweep is built (defaults < the scenario's
[settings] < a config file < --set; no environment), so workers only run it.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.plant import EmulatorParams

from . import perturb, scenarios
from .chain import SACS, TTCS, ChainParams
from .models.vehicle import G
from .safety.supervisor import SafetyParams
from .scenarios import Scenario
from .sim import SimConfig, SimResult, run

DEG = 180.0 / math.pi
DEFAULT_SPEEDS = (10.0, 20.0, 30.0)
# One row per case: what was run, then the figures, then the pass verdict and the wall time.
ID_KEYS = ("case", "scenario", "mode", "speed_mps", "ttc", "sac", "perturbation", "seed", "drives")
FIGURE_KEYS = ("lat_err_rms_m", "lat_err_max_m", "heading_err_rms_deg", "steer_err_rms_deg", "torque_tv_nm_per_s",
               "peak_lat_accel_mps2", "peak_lat_jerk_mps3")
DEMAND_KEYS = ("road_lat_accel_mps2", "road_lat_jerk_mps3", "within_limits")
ROW_KEYS = (*ID_KEYS, *FIGURE_KEYS, *DEMAND_KEYS, "passed", "failed", "wall_s")
Row = dict[str, Any]


@dataclass(frozen=True, eq=False)
class Case:
    scenario: str
    mode: str                 # "cascade" | "angle"
    speed: float              # m/s, constant (the scenario's speed profile replaced)
    ttc: str                  # "" in angle mode (the SAC alone steers)
    sac: str
    perturbation: str
    spec: Mapping             # the scenario as run: speed, duration and perturbation applied
    chain: ChainParams
    safety: SafetyParams
    emulator: EmulatorParams
    dt: float
    drives: int = 1           # runs in a row, each from the last one's learned state; the row is the last's

    @property
    def name(self) -> str:
        pair = f"{self.ttc}+{self.sac}" if self.ttc else self.sac
        return f"{self.road}/{pair}/{self.perturbation}"

    @property
    def road(self) -> str:
        """`scenario@speed`: what fixes the road, the car and its sensor noise."""
        return f"{self.scenario}@{self.speed:g}"

    @property
    def seed(self) -> int:
        return case_seed(self.road)

    def sim_config(self) -> SimConfig:
        """The run's configuration, built where it runs (the worker's own reference interface)."""
        return SimConfig(chain=self.chain, safety=self.safety, emulator=self.emulator, dt=self.dt, seed=self.seed)


def case_seed(name: str) -> int:
    """A 32-bit seed from a name: the first 4 bytes of its SHA-256 (UTF-8), big-endian."""
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "big")


def with_speed(spec: Mapping, speed: float, duration: float | None = None) -> dict:
    """The spec at a constant speed (m/s), cut to `duration` s if that is shorter."""
    if not (math.isfinite(speed) and speed > 0.0):
        raise ValueError(f"speed must be a positive number of m/s, got {speed!r}")
    out = {**spec, "speed": float(speed)}
    if duration is not None:
        if not (math.isfinite(duration) and duration > 0.0):
            raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
        out["duration"] = min(float(spec["duration"]), float(duration))
    return out


def steering_scenarios() -> list[str]:
    """The shipped scenarios `all` stands for: the nominal ones (no faults: the in-process
    simulator has no bus) in which the controller steers throughout (no scripted `command`)."""
    return [n for n in scenarios.names() if "command" not in scenarios.load(n)]


def _choose(kind: str, asked: Iterable[str], known: Sequence[str], every: Sequence[str] | None = None) -> list[str]:
    """The names asked for, in the order asked (`all`: `every`, default every known one);
    ValueError on an unknown one."""
    chosen: list[str] = []
    for name in asked:
        for n in ((known if every is None else every) if name == "all" else [name]):
            if n not in known:
                raise ValueError(f"unknown {kind} {n!r}; known: {', '.join(known)} (or all)")
            if n not in chosen:
                chosen.append(n)
    if not chosen:
        raise ValueError(f"no {kind} chosen")
    return chosen


def build_cases(scenario_names: Iterable[str] = ("all",), ttcs: Iterable[str] = ("all",),
                sacs: Iterable[str] = ("all",), speeds: Iterable[float] = DEFAULT_SPEEDS,
                perturbations: Iterable[str] = ("nominal",), duration: float | None = None,
                config_path: str | os.PathLike | None = None, overrides: Sequence[str] = (),
                drives: int = 1) -> list[Case]:
    """Every case of the sweep, in the order scenario, speed, TTC, SAC, perturbation.

    Scenarios are the nominal shipped ones (`all`: steering_scenarios()).  The configuration
    is checked key by key (config.load_config), not by building a chain per case (an LQR
    chain takes 1.7 s to build).  `drives` > 1: each case is that many runs of its scenario in
    a row, each starting from the learned state the one before left (what restarting the
    service between drives does; the same road and noise each time).  ValueError names an
    unknown name or a bad parameter."""
    if not (isinstance(drives, int) and drives >= 1):
        raise ValueError(f"drives must be an integer >= 1, got {drives!r}")
    names = _choose("scenario", scenario_names, scenarios.names(), steering_scenarios())
    ttc_names = _choose("ttc", ttcs, list(TTCS))
    sac_names = _choose("sac", sacs, list(SACS))
    pert_names = _choose("perturbation", perturbations, list(perturb.PERTURBATIONS))
    speed_list = list(dict.fromkeys(speeds))
    if not speed_list:
        raise ValueError("no speed chosen")
    out: list[Case] = []
    for scenario in names:
        spec = scenarios.load(scenario)
        mode = spec.get("mode", "cascade")
        pairs = [(t, s) for t in ttc_names for s in sac_names] if mode == "cascade" else [("", s) for s in sac_names]
        configs = {}
        for ttc, sac in pairs:
            sets = [*([f"controller.ttc={ttc}"] if ttc else []), f"controller.sac={sac}", *overrides]
            sc = scenarios.service_config(spec, config_path, sets, environ={}, check=False)
            configs[ttc, sac] = SimConfig(chain=sc.chain, safety=sc.safety, dt=sc.controller.period)
        for speed in speed_list:
            base = with_speed(spec, speed, duration)
            for ttc, sac in pairs:
                for pert in pert_names:
                    run_spec, cfg = perturb.apply(pert, base, configs[ttc, sac])
                    out.append(Case(scenario, mode, speed, ttc, sac, pert, run_spec, cfg.chain, cfg.safety,
                                    cfg.emulator, cfg.dt, drives))
    return out


# ---------------------------------------------------------------- figures from a trace


def lateral_accel(tr: Mapping[str, np.ndarray]) -> np.ndarray:
    """The car's lateral acceleration in the road plane from the plant's truth, m/s^2:
    a_y = d(v*beta)/dt + v*psi' (body-fixed y, small beta; what ISO 11270 limits)."""
    v, beta, t = tr["v"], tr["beta"], tr["t"]
    if len(t) < 2:
        return v * tr["yaw_rate"]
    return np.gradient(v * beta, t) + v * tr["yaw_rate"]


def lateral_jerk(tr: Mapping[str, np.ndarray]) -> np.ndarray:
    """d a_y/dt, m/s^3 (central differences of lateral_accel)."""
    a, t = lateral_accel(tr), tr["t"]
    return np.gradient(a, t) if len(t) >= 2 else np.zeros_like(a)


def figures(result: SimResult) -> dict[str, float]:
    """A case's figures (FIGURE_KEYS): sim.compute_metrics' where it has them, the rest from the trace."""
    m, tr = result.metrics, result.trace
    cascade = result.scenario.mode == "cascade"
    heading = float(np.sqrt(np.mean(tr["e_psi"] ** 2)) * DEG) if cascade else math.nan
    return {
        "lat_err_rms_m": m["lat_err_rms_m"],
        "lat_err_max_m": m["lat_err_max_m"],
        "heading_err_rms_deg": heading,
        "steer_err_rms_deg": m["steer_err_rms_deg"],
        "torque_tv_nm_per_s": m["torque_tv_nm_per_s"],
        "peak_lat_accel_mps2": float(np.max(np.abs(lateral_accel(tr)))),
        "peak_lat_jerk_mps3": float(np.max(np.abs(lateral_jerk(tr)))),
    }


def road_demand(spec: Mapping, dt: float = 0.01) -> tuple[float, float]:
    """What the path asks of the car in cascade mode, from the scenario's profiles: the peak
    felt lateral acceleration a = v^2*kappa - g*sin(bank) (the lateral limiter's a,
    safety/lateral_limits.py) and the peak of its rate, m/s^2 and m/s^3 (NaN in angle mode)."""
    sc = Scenario.from_spec(spec)
    if sc.mode != "cascade":
        return math.nan, math.nan
    t = np.arange(0.0, sc.duration, dt)
    v = np.array([sc.speed(x)[0] for x in t])
    kappa = np.array([sc.curvature(x)[0] for x in t])
    bank = np.array([sc.bank(x)[0] for x in t])
    a = v * v * kappa - G * np.sin(bank)
    rate = np.gradient(a, t) if len(t) > 1 else np.zeros(1)
    return float(np.max(np.abs(a))), float(np.max(np.abs(rate)))


def within_limits(case: Case, demand: tuple[float, float]) -> bool:
    """False when the path needs more than the case's lateral limits allow (ISO 11270: the
    chain cuts the command, so no controller can follow it); True in angle mode."""
    limits = case.chain.lateral_limits
    return not (demand[0] > limits.max_lat_accel or demand[1] > limits.max_lat_jerk)


# ---------------------------------------------------------------- running


def drive_results(case: Case, config: SimConfig | None = None) -> Iterator[SimResult]:
    """The case's drives in a row, each from the learned state the one before left (what restarting
    the service between drives does), on the case's configuration or on ``config`` (another noise seed)."""
    config, learned = config or case.sim_config(), None
    for _ in range(case.drives):
        result = run(case.spec, config, learned)
        learned = result.learned
        yield result


def run_case(case: Case) -> Row:
    """One case to its row, the last drive's (deterministic but for wall_s)."""
    t0 = time.perf_counter()
    *_, result = drive_results(case)
    wall = time.perf_counter() - t0
    failed = [k for k, bound in result.scenario.criteria.items() if not (result.metrics.get(k, math.nan) <= bound)]
    demand = road_demand(case.spec, case.dt)
    return {"case": case.name, "scenario": case.scenario, "mode": case.mode,
            "speed_mps": case.speed, "ttc": case.ttc, "sac": case.sac,
            "perturbation": case.perturbation, "seed": case.seed, "drives": case.drives, **figures(result),
            "road_lat_accel_mps2": demand[0], "road_lat_jerk_mps3": demand[1],
            "within_limits": within_limits(case, demand),
            "passed": not failed, "failed": " ".join(failed), "wall_s": wall}


Progress = Callable[[Row], None]


def run_serial(cases: Sequence[Case], progress: Progress | None = None) -> list[Row]:
    """The cases one after another in this process."""
    rows = []
    for case in cases:
        rows.append(run_case(case))
        if progress:
            progress(rows[-1])
    return rows


def run_dask(cases: Sequence[Case], scheduler: str | None = None, workers: int | None = None,
             progress: Progress | None = None) -> list[Row]:
    """The cases on Dask distributed: an existing scheduler (`scheduler`: its address), or a
    LocalCluster of `workers` processes (default: every core) with one thread each.  Rows
    come back in the cases' order."""
    from distributed import Client, LocalCluster, as_completed

    if scheduler is not None:
        client, cluster = Client(scheduler), None
    else:
        n = workers or os.cpu_count() or 1
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR)
        client = Client(cluster)
    try:
        futures = client.map(run_case, list(cases), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        rows: list[Row | None] = [None] * len(futures)
        for future in as_completed(futures):
            rows[index[future.key]] = row = future.result()
            if progress:
                progress(row)
        return rows  # type: ignore[return-value]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def without_wall_time(rows: Iterable[Row]) -> list[Row]:
    """The rows without `wall_s` (what must be equal between two executions of a sweep)."""
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in rows]


def same_rows(a: Sequence[Row], b: Sequence[Row]) -> bool:
    """True when two sweeps' rows are equal but for wall time (NaN equals NaN)."""
    def key(value: Any) -> Any:
        return "nan" if isinstance(value, float) and math.isnan(value) else value
    return len(a) == len(b) and all({k: key(v) for k, v in x.items()} == {k: key(v) for k, v in y.items()}
                                    for x, y in zip(without_wall_time(a), without_wall_time(b)))

