"""Replay: the service's own tick over a recorded log, on the log's time instead of wall time.

    frames (lateral_can.logs, in file order) --codec.decode(frame, frame.timestamp)--> role store
    tick k at t0 + k*dt (t0: the first frame's time), every frame with timestamp <= the tick
    time decoded before it --> controller.Controller.step(t, dt, 0, True, codec.faulted_messages())

This is Service.tick with the log's timestamps as receive times (the service decodes each
frame at its receive time and ticks on its scheduler's deadlines t0 + k*period): same
codec, same controller, same order, so the blocks' outputs are the service's to the bit
(tests/test_replay.py replays a step-locked demo).  A frame within TIME_RESOLUTION of a
tick counts as at it (candump -L keeps microseconds).  A frame older than the one before
it is decoded when it is read (as a receiver would) and counted in ``out_of_order``.
Ticks run through recording gaps: the roles go stale as they would on the car.

Modes
- ``estimate``: the chain in estimation only (the command is held off): EKF side slip,
  bank and yaw rate, the SMO's load torque, the driven curvature r/v from the EKF; the
  safety layer's plausibility verdicts and faults.  Nothing engages.
- ``shadow``: the chain as if engaged: ``engage = "angle"`` or ``"cascade"`` plays the
  driver's switch (off at the first tick, then on; off for one tick and on again whenever
  the controller is not engaged, so it engages as soon as the safety layer lets it); the
  angle target is the log's own angle request while the log's command is in angle mode,
  else the measured steering angle (the torque that would have held the driver's line).  ``engage = "log"`` takes the
  log's own command roles, as the service did.  Beside it the car's recorded torque
  command: frames of the map's ``torque_request`` output message in the log.  The torque
  is what the gate would have sent; the car's EPS did not get it, so where the map has no
  measured EPS torque the SMO takes the shadow request as applied (as the service does).

Only mapped IDs reach the codec (``ids``: the input messages and the recorded command);
the log reader filters the rest before parsing them.
"""

from __future__ import annotations

import math
import struct
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from cantools.database.can import Database

from .can.codec import FRAME_REASONS, VALUE_REASONS, Codec, RoleStore
from .can.signal_map import SignalMap, SignalMapError, load_database, load_interface, load_signal_map
from .chain import ChainParams, Mode
from .controller import Controller, TickResult
from .numeric import FrozenParams
from .safety.engagement import State
from .safety.flags import Fault
from .safety.plausibility import ROLES as PLAUSIBILITY_ROLES
from .safety.supervisor import SafetyParams

__all__ = ["ENGAGE", "ESTIMATE", "MODES", "Replay", "ReplayParams", "ReplayResult", "SHADOW", "TIME_RESOLUTION",
           "load"]

ESTIMATE, SHADOW = "estimate", "shadow"
MODES = (ESTIMATE, SHADOW)
ENGAGE = {"angle": Mode.ANGLE, "cascade": Mode.CASCADE, "log": None}
TIME_RESOLUTION = 0.5e-6     # s: half of candump -L's microsecond
MIN_CURVATURE_SPEED = 1.0    # m/s: below it the driven curvature r/v is not computed
_NAN = math.nan
_ENGAGED = (State.ACTIVE, State.RAMP_DOWN)
_ESTIMATES = ("beta", "bank_angle", "yaw_rate_est", "speed_est", "curvature", "disturbance")
_SAFETY = ("estimation_ready", "ekf_valid", "state", "faults", "limits", "implausible")
_SHADOW = ("command", "chain_mode", "request", "torque", "active", "theta_des", "delta_des", "kappa_est",
           "recorded_torque", "recorded_active")


@dataclass(frozen=True)
class ReplayParams(FrozenParams):
    mode: str = ESTIMATE
    engage: str = "angle"        # shadow only: one of ENGAGE
    dt: float = 0.01             # s, the tick period (the service's controller.period)
    chain: ChainParams = field(default_factory=ChainParams)
    safety: SafetyParams = field(default_factory=SafetyParams)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"replay mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.engage not in ENGAGE:
            raise ValueError(f"replay engage must be one of {', '.join(ENGAGE)}, got {self.engage!r}")
        if not (math.isfinite(self.dt) and self.dt > 0.0):
            raise ValueError(f"replay dt must be a positive number of seconds, got {self.dt!r}")


class ReplayResult(NamedTuple):
    trace: dict[str, np.ndarray]    # one row per tick: t (k*dt, s from t0), every role (SI, NaN while stale), estimates, flags
    summary: dict[str, Any]         # counts, rates, statistics (JSON-ready)


def load(map_path: str | Path, dbc_path: str | Path | None = None) -> tuple[Database, SignalMap]:
    """The map and its DBC, or the map checked against another DBC (``--dbc``; loaded with the
    map's ``dbc_strict``).  SignalMapError naming the file otherwise."""
    if dbc_path is None:
        return load_interface(map_path)
    try:
        with open(map_path, "rb") as f:
            meta = tomllib.load(f).get("map", {})
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise SignalMapError(f"{map_path}: {exc}") from None
    try:
        db = load_database(dbc_path, strict=meta.get("dbc_strict", True) is not False)
    except Exception as exc:  # cantools raises several kinds for a DBC it cannot parse
        raise SignalMapError(f"{dbc_path}: cannot load the DBC: {exc}") from None
    return db, load_signal_map(map_path, db)


class _Recorded:
    """The car's own torque command: frames of the map's torque output message in the log."""

    def __init__(self, codec: Codec, smap: SignalMap) -> None:
        torque, active = smap.outputs["torque_request"], smap.outputs["request_active"]
        spec = smap.messages[torque.message]
        self.frame_id = spec.frame_id
        self.signal, self.active_signal, self.scale = torque.signal, active.signal, torque.scale
        self.timeout = spec.timeout if spec.timeout is not None else math.inf
        self.codec = codec
        self.value, self.active, self.t = _NAN, _NAN, -math.inf
        self.frames = 0
        self.rejected = 0

    def decode(self, frame, t: float) -> None:
        result, values = self.codec.decode_signals(frame, t)
        if values is None:
            self.rejected += 1
            return
        self.frames += 1
        self.value, self.active, self.t = values[self.signal] * self.scale, float(values[self.active_signal]), t

    def at(self, t: float) -> tuple[float, float]:
        return (self.value, self.active) if t - self.t <= self.timeout else (_NAN, _NAN)


class Replay:
    """One replay of one log: ``run(frames)`` once."""

    def __init__(self, db: Database, signal_map: SignalMap, params: ReplayParams = ReplayParams()) -> None:
        self.params = params
        self.map = signal_map
        self.codec = codec = Codec(db, signal_map)
        self.shadow = params.mode == SHADOW
        self.engage = ENGAGE[params.engage] if self.shadow else None
        store = codec.store
        if self.shadow and self.engage is None:
            if "command_mode" not in store.index:
                raise ValueError(f"engage 'log' needs the command roles; the map {signal_map.name!r} has no "
                                 f"command_mode")
        elif self.shadow or "command_mode" in store.index:   # a store of our own: the switch is ours
            if not self.shadow:
                self.engage = Mode.OFF
            extra = tuple(r for r in ("command_mode", "command_angle") if r not in store.index)
            timeouts = dict(zip(store.names, store.timeouts))
            timeouts.update({r: math.inf for r in extra})
            store = RoleStore(timeouts)
        self.store = store
        self.controller = Controller(store, params.chain, params.safety, signal_map)
        if self.engage == Mode.CASCADE:
            lacking = [r for r in self.controller.reader.needed(Mode.CASCADE)
                       if r != "command_mode" and r not in store.index]
            if lacking:
                raise ValueError(f"engage 'cascade' needs the path roles; the map {signal_map.name!r} lacks "
                                 f"{', '.join(lacking)} (try engage 'angle')")
        self.recorded = _Recorded(codec, signal_map) if self.shadow and "torque_request" in signal_map.outputs else None
        self.ids = codec.ids | ({self.recorded.frame_id} if self.recorded is not None else set())
        self.roles = codec.store.names
        self._columns = ("t", *self.roles, *_ESTIMATES, *_SAFETY, *(_SHADOW if self.shadow else ()))
        self._row = struct.Struct(f"{len(self._columns) + len(self.roles)}d")  # the roles' times too
        self._packed = bytearray()
        self._command = float(self.engage or 0)  # the switch played in shadow mode: off at the first tick
        self._steer = store.index.get("steer_angle", -1)
        self._switch = store.index.get("command_mode", -1)     # our store's: the switch and angle target
        self._target = store.index.get("command_angle", -1)
        self.ticks = 0
        self.frames = 0              # frames given to the replay (after the reader's filters)
        self.out_of_order = 0
        self.t0 = _NAN

    # ---- the loop

    def run(self, frames: Iterable, on_tick: Callable[[float, TickResult], None] | None = None) -> ReplayResult:
        """Decode and tick over ``frames`` (Frame or can.Message, in file order); ``on_tick(t, r)``
        sees each tick's controller result (t: the log's time)."""
        decode = self.codec.decode
        recorded = self.recorded
        recorded_id = recorded.frame_id if recorded is not None else -1
        dt, res = self.params.dt, TIME_RESOLUTION
        tick = self._tick
        k, t0, t_next, t_last = 0, _NAN, math.inf, -math.inf
        n = late = 0
        for frame in frames:
            ts = frame.timestamp
            n += 1
            if ts > t_next + res:
                while ts > t_next + res:
                    r = tick(t_next)
                    if on_tick is not None:
                        on_tick(t_next, r)
                    k += 1
                    t_next = t0 + k * dt
            elif t_next == math.inf:         # the first frame: tick 0 is at its time
                self.t0 = t0 = t_next = ts
            if ts < t_last - res:
                late += 1
            else:
                t_last = ts
            if frame.arbitration_id == recorded_id and recorded is not None:
                recorded.decode(frame, ts)
            else:
                decode(frame, ts)
        while t_next <= t_last + res:        # the ticks up to and at the last frame
            r = tick(t_next)
            if on_tick is not None:
                on_tick(t_next, r)
            k += 1
            t_next = t0 + k * dt
        self.ticks, self.frames, self.out_of_order = k, n, late
        trace = self.trace()
        return ReplayResult(trace, self.summary(trace))

    def _tick(self, t: float) -> TickResult:
        codec, store = self.codec, self.store
        if store is not codec.store:
            self._play_switch(t)
        r = self.controller.step(t, self.params.dt, 0.0, True, codec.faulted_messages())
        self._record(t, r)
        return r

    def _play_switch(self, t: float) -> None:
        """Our store: the decoded roles, the switch (estimate: always off), the angle target."""
        src, dst = self.codec.store, self.store
        n = len(src.values)
        dst.values[:n] = src.values
        dst.times[:n] = src.times
        i = self._switch
        if self.engage == Mode.OFF:
            dst.values[i], dst.times[i] = 0.0, t
            return
        engaged = self.controller.supervisor.engagement.state in _ENGAGED
        self._command = float(self.engage or 0) if self._command == 0.0 or engaged else 0.0
        log_angle = i < n and t - src.times[i] <= src.timeouts[i] and src.values[i] == float(Mode.ANGLE)
        dst.values[i], dst.times[i] = self._command, t
        if not log_angle and self._steer >= 0:   # the log asks for no angle: follow the measured one
            i = self._target
            dst.values[i], dst.times[i] = dst.values[self._steer], dst.times[self._steer]

    def _record(self, t: float, r: TickResult) -> None:
        """One packed row: the tick's time, the store as it is (values and receive times: trace()
        makes the stale ones NaN), the estimates, flags and (shadow) the command side."""
        src = self.codec.store
        out, s, ekf = r.out, r.safety, r.out.ekf
        v = ekf.v
        curvature = ekf.yaw_rate / v if ekf.valid and v >= MIN_CURVATURE_SPEED else _NAN
        # the supervisor's own verdict of this tick (Supervisor.before stored it in its monitor)
        verdict = self.controller.supervisor.plausibility.verdict
        shadow: tuple = ()
        if self.shadow:
            rec = self.recorded.at(t) if self.recorded is not None else (_NAN, _NAN)
            shadow = (self._command if self.engage is not None else r.inp.requested, out.mode,
                      s.request, s.torque, s.active, out.theta_des, out.delta_des, out.kappa_est, *rec)
        self._packed += self._row.pack(
            t, *src.values, *src.times, out.beta, out.bank_angle, ekf.yaw_rate, v, curvature, out.disturbance,
            r.inp.estimation_ready, ekf.valid, s.state, s.faults, s.limits, verdict.mask, *shadow)

    # ---- results

    def trace(self) -> dict[str, np.ndarray]:
        m = len(self.roles)
        data = np.frombuffer(bytes(self._packed), dtype=float).reshape(-1, len(self._columns) + m)
        t, values, times = data[:, 0], data[:, 1:1 + m], data[:, 1 + m:1 + 2 * m]
        fresh = t[:, None] - times <= np.array(self.codec.store.timeouts)
        columns = [np.arange(len(t)) * self.params.dt, *np.where(fresh, values, _NAN).T, *data[:, 1 + 2 * m:].T]
        return {name: np.array(column) for name, column in zip(self._columns, columns)}

    def summary(self, trace: dict[str, np.ndarray]) -> dict[str, Any]:
        codec, smap = self.codec, self.map
        ticks = self.ticks
        duration = ticks * self.params.dt
        rate = (lambda count: count / duration) if duration > 0 else (lambda count: _NAN)
        implausible = trace["implausible"].astype(np.int64)
        messages = {}
        for name in smap.input_messages:
            st = codec.stats(name)
            messages[name] = {"id": smap.messages[name].frame_id, "accepted": st.accepted,
                              "rate_hz": rate(st.accepted),
                              "rejected": {k: v for k, v in st.rejected.items() if v}}
        roles = {}
        for name in self.roles:
            spec = smap.roles[name]
            st = codec.stats(spec.message)
            rejects = {reason: st.value_rejects.get(f"{name}:{reason}", 0) for reason in VALUE_REASONS}
            frames = st.accepted - sum(rejects.values())
            entry = {"message": spec.message, "frames": frames, "rate_hz": rate(frames),
                     "stale_ticks": int(np.count_nonzero(np.isnan(trace[name]))),
                     "value_rejects": {k: v for k, v in rejects.items() if v}}
            if name in PLAUSIBILITY_ROLES:
                bit = 1 << PLAUSIBILITY_ROLES.index(name)
                entry["implausible_ticks"] = int(np.count_nonzero(implausible & bit))
            roles[name] = entry
        faults = trace["faults"].astype(np.int64)
        states = trace["state"].astype(np.int64)
        ready = trace["estimation_ready"] > 0.5
        rejected = {reason: sum(codec.stats(m).rejected.get(reason, 0) for m in smap.input_messages)
                    for reason in FRAME_REASONS}
        summary: dict[str, Any] = {
            "mode": self.params.mode,
            "map": smap.name,
            "t0": self.t0,
            "duration_s": duration,
            "ticks": ticks,
            "frames": {"replayed": self.frames, "decoded": sum(m["accepted"] for m in messages.values()),
                       "rejected": {k: v for k, v in rejected.items() if v},
                       "error_frames": codec.error_frames, "out_of_order": self.out_of_order},
            "messages": messages,
            "roles": roles,
            "safety": {
                "estimation_ready_ticks": int(np.count_nonzero(ready)),
                "fault_ticks": {f.name: int(np.count_nonzero(faults & f)) for f in Fault if f and np.any(faults & f)},
                "state_ticks": {s.name: int(np.count_nonzero(states == s)) for s in State if np.any(states == s)},
                "implausible_ticks": int(np.count_nonzero(implausible)),
            },
            "estimates": {name: _stats(trace[name][ready]) for name in _ESTIMATES},
        }
        if self.shadow:
            summary["shadow"] = self._shadow_summary(trace)
        return summary

    def _shadow_summary(self, trace: dict[str, np.ndarray]) -> dict[str, Any]:
        active = trace["active"] > 0.5
        ours, theirs = trace["torque"], trace["recorded_torque"]
        both = np.isfinite(theirs)
        diff = ours[both] - theirs[both]
        return {
            "engage": self.params.engage,
            "active_ticks": int(np.count_nonzero(active)),
            "torque": _stats(ours),
            "request": _stats(trace["request"]),
            "recorded_frames": self.recorded.frames if self.recorded is not None else 0,
            "recorded_torque": _stats(theirs[both]),
            "torque_minus_recorded_rms": float(np.sqrt(np.mean(diff * diff))) if diff.size else _NAN,
            "torque_minus_recorded_max": float(np.max(np.abs(diff))) if diff.size else _NAN,
        }


def _stats(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if not x.size:
        return {"n": 0, "mean": _NAN, "std": _NAN, "min": _NAN, "max": _NAN}
    return {"n": int(x.size), "mean": float(np.mean(x)), "std": float(np.std(x)), "min": float(np.min(x)),
            "max": float(np.max(x))}

