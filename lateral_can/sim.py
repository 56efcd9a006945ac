"""In-process closed loop: the controller against the plant emulator, without a bus.

The same plant, sensors and scenarios as the bus demo (hil/: 1 kHz plant with
stiction, backlash, EPS lag and delay; sensors at their real rates, quantised to the
DBC's resolution), and the same tick as the service (controller.Controller: inputs,
the safety supervisor, the chain, the torque gate).  Only the transport differs: samples go straight into the role
store instead of through CAN frames.  Seeded, so a run is deterministic.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from hil.plant import Emulator, EmulatorParams
from hil.sensors import Truth

from .can.codec import RoleStore
from .can.signal_map import REFERENCE_MAP as DEFAULT_MAP
from .can.signal_map import SignalMap, load_interface
from .chain import ChainParams
from .controller import Controller
from .persistence import export_chain, import_chain
from .safety.supervisor import SafetyParams
from .scenarios import Scenario

DEG = 180.0 / math.pi
# The roles the tick reads (InputReader): the emulator samples only these; the noise of the
# others is still drawn, so the run is the one with every role, bit for bit.  A reader of
# more roles (a supervisor) adds them here; tests/test_sim.py checks both.
READ_ROLES = ("yaw_rate", "lat_accel", "speed", "steer_angle", "eps_torque", "driver_torque", "eps_state",
              "path_lat_error", "path_heading_error", "path_curvature", "path_curvature_rate",
              "command_mode", "command_angle")


@dataclass(frozen=True)
class SimConfig:
    chain: ChainParams = field(default_factory=ChainParams)
    safety: SafetyParams = field(default_factory=SafetyParams)
    emulator: EmulatorParams = field(default_factory=EmulatorParams)
    dt: float = 0.01            # controller period, s
    seed: int = 0
    signal_map: Path = DEFAULT_MAP   # role timeouts (the vehicle interface the service would use)
    roles: tuple[str, ...] | None = READ_ROLES   # the sensor roles the car produces (None: all)


class SimResult(NamedTuple):
    scenario: Scenario
    trace: dict[str, np.ndarray]
    metrics: dict[str, float]
    learned: Mapping[str, Any] | None = None    # the chain's learned state at the end (persistence.export_chain)


_TRACE = ("t", "v", "kappa", "bank", "e_y", "e_psi", "beta", "yaw_rate", "theta", "theta_des", "torque",
          "torque_applied", "beta_est", "bank_est", "kappa_est", "dist_est", "dist_true", "valid", "mode")


def role_store(signal_map: Path | SignalMap = DEFAULT_MAP) -> RoleStore:
    """An empty role store with the timeouts of a signal map (a path, or the map loaded)."""
    smap = signal_map if isinstance(signal_map, SignalMap) else load_interface(signal_map)[1]
    return RoleStore({name: role.timeout for name, role in smap.roles.items()})


_ROW = struct.Struct(f"{len(_TRACE)}d")
_TRUTH = itemgetter(*(Truth._fields.index(name) for name in (
    "v", "kappa", "bank", "e_y", "e_psi", "beta", "yaw_rate", "theta", "torque", "aligning", "driver_torque")))


class Recorder:
    """The trace of a closed-loop run, one row per tick: plant truth beside the chain's output.

    Rows are packed as doubles as they come (no Python float per value kept); trace() views
    them as columns."""

    def __init__(self) -> None:
        self._packed = bytearray()
        self.work: list[float] = []

    def add(self, t: float, x: Truth, out, work: float, sent: float | None = None) -> None:
        """`out`: the chain's output; `sent`: the torque sent (the safety gate's), if not out.torque."""
        v, kappa, bank, e_y, e_psi, beta, yaw_rate, theta, torque, aligning, driver = _TRUTH(x)
        self._packed += _ROW.pack(t, v, kappa, bank, e_y, e_psi, beta, yaw_rate, theta, out.theta_des,
                                  out.torque if sent is None else sent,
                                  torque, out.beta, out.bank_angle, out.kappa_est, out.disturbance, aligning + driver,
                                  out.valid, out.mode)
        self.work.append(work)

    @property
    def rows(self) -> list[tuple[float, ...]]:
        """The rows so far, each in the order of the trace's columns."""
        return list(_ROW.iter_unpack(self._packed))

    def trace(self) -> dict[str, np.ndarray]:
        columns = np.frombuffer(self._packed, dtype=float).reshape(-1, len(_TRACE)).T.copy()
        return dict(zip(_TRACE, columns))

    def result(self, scenario: Scenario, dt: float, extra: Mapping[str, float] | None = None) -> SimResult:
        trace = self.trace()
        metrics = compute_metrics(scenario, trace, dt, np.asarray(self.work))
        if extra:
            metrics.update(extra)
        return SimResult(scenario, trace, metrics)


def run(spec: Mapping, config: SimConfig = SimConfig(), learned: Mapping[str, Any] | None = None) -> SimResult:
    """Run one scenario (a spec as hil.scenario.load returns it), the chain starting from
    `learned` (an earlier run's `SimResult.learned`, loaded as a restart of the service loads its
    state file; None: the nominal model)."""
    scenario = Scenario.from_spec(spec)
    _, smap = load_interface(config.signal_map)     # parsed once: the DBC takes about 15 ms
    store = role_store(smap)
    emu = Emulator(spec, config.emulator, seed=config.seed, roles=config.roles, store=store)
    controller = Controller(store, config.chain, config.safety, smap)
    if learned is not None:
        import_chain(controller.chain, learned)
    rec = Recorder()
    dt, step, tick, add, clock = config.dt, emu.step, controller.step, rec.add, time.perf_counter
    torque, active, sent_at = 0.0, False, -math.inf
    for k in range(int(round(scenario.duration / dt))):
        t = k * dt
        truth = step(t, torque, active, sent_at)[1]     # the samples went into the store
        t0 = clock()
        _, out, safety = tick(t, dt)
        work = clock() - t0
        torque, active, sent_at = safety[0], safety[1], t     # as the service sends it
        add(t, truth, out, work, torque)
    return rec.result(scenario, dt)._replace(learned=export_chain(controller.chain))


def metrics_from_car_log(spec: Mapping, log: list[tuple], dt: float = 0.01) -> dict[str, float]:
    """Metrics from what the emulated car saw (BusCar.log): its truth, the torque requests and
    the controller's status frames, over the scenario's duration (the service's stop frame after it
    is not the scenario's).  The reference angle is not on the bus: the steering error
    is taken against the scenario's angle request (angle mode only)."""
    scenario = Scenario.from_spec(spec)
    deg = math.pi / 180.0
    rows: dict[str, list[float]] = {k: [] for k in _TRACE}
    for t, x, (torque, active, _), status in log:
        if t >= scenario.duration - 1e-9:
            break
        target = scenario.angle(t)[0] if scenario.angle is not None else math.nan
        for key, value in (("t", t), ("v", x.v), ("kappa", x.kappa), ("bank", x.bank), ("e_y", x.e_y),
                           ("e_psi", x.e_psi), ("beta", x.beta), ("yaw_rate", x.yaw_rate), ("theta", x.theta),
                           ("theta_des", target if active else math.nan), ("torque", torque if active else 0.0),
                           ("torque_applied", x.torque),
                           ("beta_est", status.get("SIDE_SLIP", math.nan) * deg),
                           ("bank_est", status.get("BANK_ANGLE", math.nan) * deg),
                           ("kappa_est", status.get("CURVATURE_EST", math.nan) if scenario.mode == "cascade" else math.nan),
                           ("dist_est", math.nan), ("dist_true", x.aligning + x.driver_torque),
                           ("valid", float(active)), ("mode", float(x.mode) if active else 0.0)):
            rows[key].append(value)
    trace = {k: np.asarray(v) for k, v in rows.items()}
    metrics = compute_metrics(scenario, trace, dt, np.full(1, math.nan))
    for key in ("tick_work_p99_us", "tick_work_p50_us", "missed_ticks"):
        metrics[key] = math.nan          # the controller's own figures; not visible from the car
    return metrics


def _rise_and_overshoot(t: np.ndarray, theta: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """10-90 % rise time and overshoot of the first step in the request."""
    jumps = np.flatnonzero(np.abs(np.diff(target)) > math.radians(1.0))
    if jumps.size == 0:
        return math.nan, math.nan
    i0 = jumps[0] + 1
    nxt = jumps[1] + 1 if jumps.size > 1 else len(t)
    start, goal = theta[i0 - 1], target[i0]
    span = goal - start
    frac = (theta[i0:nxt] - start) / span
    above10 = np.flatnonzero(frac >= 0.1)
    above90 = np.flatnonzero(frac >= 0.9)
    rise = (t[i0 + above90[0]] - t[i0 + above10[0]]) if above10.size and above90.size else math.nan
    overshoot = max(0.0, float(np.max(frac)) - 1.0) * 100.0
    return float(rise), overshoot


def _settled_mask(signal: np.ndarray, t: np.ndarray, hold: float) -> np.ndarray:
    """True where the signal has not changed (by more than 1e-9) for at least `hold` seconds."""
    changed = np.concatenate(([True], np.abs(np.diff(signal)) > 1e-9))
    last_change = np.maximum.accumulate(np.where(changed, t, -np.inf))
    return (t - last_change) >= hold


def _disengaged(mode: np.ndarray, dt: float) -> float:
    """s the chain did not steer (mode OFF) after it first engaged (0 if it never did)."""
    on = np.flatnonzero(mode != 0)
    return float(np.count_nonzero(mode[on[0]:] == 0) * dt) if on.size else 0.0


def _nan_rms(x: np.ndarray) -> float:
    """RMS over the ticks where the controller ran (the reference is NaN while off)."""
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def compute_metrics(scenario: Scenario, tr: dict[str, np.ndarray], dt: float, work: np.ndarray) -> dict[str, float]:
    t = tr["t"]
    e_y = np.abs(tr["e_y"])
    last = t >= t[-1] - 1.0
    cascade = scenario.mode == "cascade"
    m: dict[str, float] = {
        "lat_err_max_m": float(e_y.max()) if cascade else math.nan,
        "lat_err_rms_m": float(np.sqrt(np.mean(e_y ** 2))) if cascade else math.nan,
        "lat_err_final_m": float(e_y[last].max()) if cascade else math.nan,
        "steer_err_rms_deg": _nan_rms(tr["theta"] - tr["theta_des"]) * DEG,
        "torque_tv_nm_per_s": float(np.sum(np.abs(np.diff(tr["torque"]))) / (t[-1] - t[0] + dt)),
        "slip_err_rms_deg": _nan_rms(tr["beta_est"] - tr["beta"]) * DEG,
        "disengaged_s": _disengaged(tr["mode"], dt),
        "ticks": float(len(t)),
        "missed_ticks": 0.0,
        "tick_work_p99_us": float(np.percentile(work, 99) * 1e6),
        "tick_work_p50_us": float(np.percentile(work, 50) * 1e6),
    }
    if scenario.angle is not None:
        target = np.array([scenario.angle(ti)[0] for ti in t])
        m["rise_time_s"], m["overshoot_pct"] = _rise_and_overshoot(t, tr["theta"], target)
        m["steer_err_final_deg"] = float(np.abs(tr["theta"][last] - target[last]).max() * DEG)
    else:
        m["rise_time_s"] = m["overshoot_pct"] = m["steer_err_final_deg"] = math.nan
    settled = _settled_mask(tr["bank"], t, 3.0)
    settled &= np.isfinite(tr["bank_est"])
    m["bank_err_max_deg"] = float(np.abs(tr["bank_est"] - tr["bank"])[settled].max() * DEG) if settled.any() else math.nan
    kappa_ok = last & (np.abs(tr["kappa"]) > 1e-6) & np.isfinite(tr["kappa_est"])
    m["curvature_est_err_pct"] = (
        float(np.mean(np.abs(tr["kappa_est"][kappa_ok] - tr["kappa"][kappa_ok]) / np.abs(tr["kappa"][kappa_ok])) * 100.0)
        if kappa_ok.any() else math.nan
    )
    failed = [k for k, bound in scenario.criteria.items() if not (m.get(k, math.nan) <= bound)]
    m["passed"] = float(not failed)
    return m


def failed_criteria(result: SimResult) -> list[str]:
    return [f"{k} = {result.metrics.get(k, math.nan):.4g} > {bound:.4g}"
            for k, bound in result.scenario.criteria.items() if not (result.metrics.get(k, math.nan) <= bound)]
