"""`lateral-can identify`: model parameters from logs, written as a config file the service loads.

Two identifications, each from its own kind of log (candump -L or any format lateral_can.can.logs reads):

- EPS (J, b, F) of (3.1) from a hoist sweep (the tires off the ground, so tau_a = 0):
  lateral_can.estimation.eps_id on the steering-wheel angle and the pinion torque
  tau_p = eps_torque + driver_torque (the motor's and the torsion bar's; a map without
  driver_torque gives the motor's alone).  Each role is taken at its own frames'
  timestamps: the torque is interpolated linearly onto the angle's sample times (the
  angle is differentiated twice, so it is kept as sampled).  A 1 ms misalignment would
  move J by b*1 ms = 7.5 % (b/J = 75 1/s): receive times must be the frames' own.
  A log is a sweep when its speed never exceeds 0.5 m/s (identify_log), else a drive: a
  car that moves has an aligning moment tau_a, which (3.1) on a hoist leaves out.
- Curvature -> steer (5.69-5.70) per speed bin from a drive: lateral_can.estimation.
  curvature_tf on yaw_rate/speed and the road-wheel angle steer_angle/steering_ratio, on a
  uniform grid at the yaw rate's period (each role interpolated to it; a gap longer than
  1.5 periods restarts the estimator's history).  The bins are centred on multiples of
  2.5 m/s (edges 3.75 + 2.5 i), so a drive at a round speed stays in one bin.  A bin
  counts when it had min_samples exciting updates and its averaged DC gain is usable.

The parameter file (TOML, config keys only, so ``--config`` of run, sim and demo reads it):

    [eps]        inertia, damping, friction       (from the sweep)
    [vehicle]    steering_ratio                   (from the drive)

The transfer function has no config key of its own: what the chain uses of it is the
steady-state gain, and the one model parameter that scales it without touching the
dynamics is the steering ratio.  The effective ratio s*ratio fits the bins' gains G_k
with the configured understeer gradient and steering compliance (models/vehicle.py):
1/G_k = s*(L + (K_us + K_c)*v_k^2), least squares in s.  It lumps whatever else lies between
the steering-wheel sensor and the road wheels (backlash, a compliance the model lacks) with the
geometric ratio.  The bins, and with two or more speeds
a free fit 1/G = a + c*v^2, are written as comments.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .can.codec import Codec
from .can.logs import Log
from .estimation.curvature_tf import CurvatureTfParams, CurvatureTransferEstimator
from .estimation.eps_id import EpsIdentification, EpsIdParams, identify_eps
from .models.vehicle import VehicleParams

__all__ = ["BinGain", "CurvatureIdentification", "IdentifyParams", "identify_curvature_tf", "identify_eps_log",
           "identify_log", "max_speed", "parameter_file", "role_series"]

HOIST_MAX_SPEED = 0.5        # m/s: a sweep log with a faster speed is not from a hoist
ROLES = ("steer_angle", "eps_torque", "driver_torque", "speed", "yaw_rate")


def _centred_edges() -> tuple[float, ...]:
    return tuple(3.75 + 2.5 * i for i in range(16))


@dataclass(frozen=True)
class IdentifyParams:
    eps: EpsIdParams = field(default_factory=EpsIdParams)
    curvature_tf: CurvatureTfParams = field(default_factory=lambda: CurvatureTfParams(speed_edges=_centred_edges()))


class BinGain(NamedTuple):
    v_lo: float
    v_hi: float
    speed: float          # m/s, mean speed of the bin's updates
    dc_gain: float        # (1/m)/rad, the bin's averaged steady-state gain
    samples: int          # exciting updates
    trusted: bool         # the estimator's own verdict at the last update


class CurvatureIdentification(NamedTuple):
    bins: tuple[BinGain, ...]        # the bins with min_samples updates and a usable gain
    ratio_scale: float               # s of 1/G = s*(L + K_us*v^2); NaN without bins
    steering_ratio: float            # s * the configured ratio
    free_fit: tuple[float, float] | None   # (a, c) of 1/G = a + c*v^2 with two or more speeds
    samples: int                     # grid samples fed


def role_series(path: str | Path, codec: Codec, roles: Iterable[str],
                channels: Iterable[str] | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per role, (times, SI values) of every accepted frame that carried it (the codec's checks)."""
    store, smap = codec.store, codec.map
    wanted = [r for r in roles if r in store.index]
    out: dict[str, tuple[list, list]] = {r: ([], []) for r in wanted}
    by_id: dict[int, list[str]] = {}
    for r in wanted:
        by_id.setdefault(smap.messages[smap.roles[r].message].frame_id, []).append(r)
    decode = codec.decode
    log = Log(path, channels=list(channels) if channels else None, ids=set(by_id))
    for frame in log:
        ts = frame.timestamp
        if decode(frame, ts).accepted:
            for r in by_id.get(frame.arbitration_id, ()):
                if store.time(r) == ts:         # not a value the codec dropped (range, non-finite)
                    t, v = out[r]
                    t.append(ts)
                    v.append(store.value(r))
    log.check_channels()
    return {r: (np.asarray(t), np.asarray(v)) for r, (t, v) in out.items()}


def _need(series: Mapping, roles: Iterable[str], what: str) -> None:
    for r in roles:
        if r not in series:
            raise ValueError(f"{what} needs the role {r!r}; the map has none")
        if series[r][0].size < 20:
            raise ValueError(f"{what}: only {series[r][0].size} frames of {r} in the log")


def identify_eps_log(series: Mapping, params: EpsIdParams = EpsIdParams()) -> EpsIdentification:
    """(J, b, F) from a hoist sweep's role_series; ValueError naming the problem."""
    _need(series, ("steer_angle", "eps_torque"), "EPS identification")
    top = max_speed(series)
    if top > HOIST_MAX_SPEED:
        raise ValueError(f"the car moves (speed up to {top:.1f} m/s): EPS identification needs a hoist sweep "
                         f"(tires off the ground)")
    ta, theta = series["steer_angle"]
    tt, tau = series["eps_torque"]
    if "driver_torque" in series and series["driver_torque"][0].size:
        td, driver = series["driver_torque"]
        tau = tau + np.interp(tt, td, driver)
    inside = (ta >= tt[0]) & (ta <= tt[-1])
    return identify_eps(ta[inside], theta[inside], np.interp(ta[inside], tt, tau), params)


def max_speed(series: Mapping) -> float:
    """The log's highest speed, m/s (0 without a speed role or frames)."""
    v = series.get("speed", (None, np.empty(0)))[1]
    return float(np.nanmax(np.abs(v))) if v.size else 0.0


def _uniform(series: Mapping, base: str, roles: Iterable[str]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The roles on the base role's times, NaN where a role has no frame within 1.5 of its periods."""
    t = series[base][0]
    out = {}
    for r in roles:
        tr, v = series[r]
        period = float(np.median(np.diff(tr)))
        x = np.interp(t, tr, v)
        after = np.clip(np.searchsorted(tr, t), 0, tr.size - 1)
        near = np.minimum(np.abs(t - tr[after]), np.abs(t - tr[np.maximum(after - 1, 0)]))
        x[near > 1.5 * period] = np.nan
        out[r] = x
    return t, out


def identify_curvature_tf(series: Mapping, vehicle: VehicleParams = VehicleParams(),
                          params: CurvatureTfParams = IdentifyParams().curvature_tf) -> CurvatureIdentification:
    """The per-bin curvature -> steer gains of a drive's role_series and the effective steering ratio."""
    _need(series, ("yaw_rate", "speed", "steer_angle"), "curvature identification")
    t, x = _uniform(series, "yaw_rate", ("yaw_rate", "speed", "steer_angle"))
    est = CurvatureTransferEstimator(params)
    step, ratio = est.step, vehicle.steering_ratio
    yaw, speed, angle = x["yaw_rate"], x["speed"], x["steer_angle"]
    for k in range(1, t.size):
        step(float(t[k] - t[k - 1]), float(speed[k]), float(yaw[k]), float(angle[k]) / ratio)
    bins = []
    for k, r in enumerate(est._bins):
        gain = est.dc_gain(k)
        if r.count >= params.min_samples and math.isfinite(gain) and gain > 0.0:
            bins.append(BinGain(params.speed_edges[k], params.speed_edges[k + 1], est.bin_speed(k), gain, r.count,
                                est.trusted(k)))
    wheelbase, k_us = vehicle.wheelbase, vehicle.steer_gradient()
    if bins:
        model = np.array([wheelbase + k_us * b.speed ** 2 for b in bins])
        inv = np.array([1.0 / b.dc_gain for b in bins])
        w = np.array([float(b.samples) for b in bins])
        scale = float(np.sum(w * inv * model) / np.sum(w * model * model))
    else:
        scale = math.nan
    free = None
    speeds = np.array([b.speed for b in bins])
    if len(bins) >= 2 and np.ptp(speeds) >= 2.5:
        a, c = np.linalg.lstsq(np.column_stack([np.ones(len(bins)), speeds ** 2]),
                               np.array([1.0 / b.dc_gain for b in bins]), rcond=None)[0]
        free = (float(a), float(c))
    return CurvatureIdentification(tuple(bins), scale, scale * ratio, free, int(t.size))


def identify_log(path: str | Path, codec: Codec, vehicle: VehicleParams = VehicleParams(),
                 params: IdentifyParams = IdentifyParams(), channels: Iterable[str] | None = None
                 ) -> EpsIdentification | CurvatureIdentification:
    """One log, by what it is: a hoist sweep (speed never above HOIST_MAX_SPEED) gives the
    EPS, a drive the curvature transfer function."""
    series = role_series(path, codec, ROLES, channels)
    if max_speed(series) <= HOIST_MAX_SPEED:
        return identify_eps_log(series, params.eps)
    return identify_curvature_tf(series, vehicle, params.curvature_tf)


def _g(x: float) -> str:
    return repr(round(float(x), 6))


def parameter_file(eps: EpsIdentification | None = None, eps_log: str | None = None,
                   curvature: CurvatureIdentification | None = None, drive_log: str | None = None,
                   vehicle: VehicleParams = VehicleParams()) -> str:
    """The TOML text: config keys only, the evidence as comments."""
    lines = ["# lateral-can identify: load with --config (run, sim, demo); docs/identification.md", ""]
    if eps is not None:
        lines += [f"# EPS (3.1) from the hoist sweep {eps_log}: {eps.samples_used} samples, "
                  f"residual {100.0 * eps.residual:.2f} % of the filtered torque",
                  "[eps]",
                  f"inertia = {_g(eps.inertia)}      # J, kg m^2",
                  f"damping = {_g(eps.damping)}      # b, N m s/rad",
                  f"friction = {_g(eps.friction)}      # F, N m", ""]
    if curvature is not None:
        lines.append(f"# curvature -> steer (5.69) per speed bin from the drive {drive_log}:")
        for b in curvature.bins:
            lines.append(f"#   {b.v_lo:g}-{b.v_hi:g} m/s: v = {b.speed:.2f} m/s, G(1) = {b.dc_gain:.5g} (1/m)/rad, "
                         f"{b.samples} updates{'' if b.trusted else ' (not trusted at the end)'}")
        if curvature.free_fit is not None:
            a, c = curvature.free_fit
            lines.append(f"#   free fit 1/G = {a:.4g} + {c:.4g}*v^2 (model: {vehicle.wheelbase:.4g} + "
                         f"{vehicle.steer_gradient():.4g}*v^2)")
        if curvature.bins:
            lines += [f"# effective steering ratio: {curvature.ratio_scale:.4f} x the configured "
                      f"{vehicle.steering_ratio:g}, with its understeer gradient and steering compliance",
                      "[vehicle]",
                      f"steering_ratio = {_g(curvature.steering_ratio)}", ""]
        else:
            lines += ["# no bin had enough exciting updates: no [vehicle] key", ""]
    return "\n".join(lines)
