"""What the safety layer did, made visible: log lines, counters for the tick summary, status fields.

Nothing is cut silently.  At the tick where a limit starts to act, a log line gives the
limit and the values (the chain's request and what was sent), at most one line per
limit every `quiet` seconds (a chattering controller would otherwise log at 50 Hz; the
counters keep every tick); a fault's onset and every state change get a line too.  Counters per limit and fault bit (ticks it was present)
go into the periodic summary, and the limits, late ticks and rejected frames since the
previous status frame go into LATERAL_SAFETY.
"""

from __future__ import annotations

import logging
from collections import Counter
from typing import NamedTuple

import math

from .controller import TickResult
from .safety.engagement import State
from .safety.flags import Fault, Limit

log = logging.getLogger("lateral_can.safety")

_LIMITS = tuple(b for b in Limit if b)
_ANGLE_LIMITS = Limit.LAT_ACCEL | Limit.LAT_JERK | Limit.ANGLE | Limit.ANGLE_RATE
_FAULTS = tuple(b for b in Fault if b)


def names(bits: int, kind: type[Limit] | type[Fault]) -> str:
    """'TORQUE_RATE_UP|LAT_ACCEL' for a bit mask ('-' for none)."""
    return "|".join(b.name for b in kind if b and bits & b) or "-"


class Interval(NamedTuple):
    """The LATERAL_SAFETY frame's fields: what happened since the previous frame."""

    limits: int
    override: bool
    late_ticks: int
    rejected_frames: int


class SafetyReport:
    def __init__(self, logger: logging.Logger = log, quiet: float = 1.0) -> None:
        self.log = logger
        self.quiet = quiet
        self._next_line: dict[Limit, float] = {}
        self.limit_ticks: Counter[str] = Counter()
        self.fault_ticks: Counter[str] = Counter()
        self.transitions: Counter[str] = Counter()
        self._limits = 0          # acting at the previous tick
        self._faults = 0
        self._since_limits = 0    # OR since the last interval()
        self._since_late = 0
        self._rejected_seen = 0
        self._override = False

    def record(self, t: float, r: TickResult, late: bool) -> None:
        """One tick's result; `late`: the tick was beyond the overrun bound."""
        s = r.safety
        limits, faults = s.limits, s.faults
        if s.reason is not None:
            self.transitions[s.state.name] += 1
            level = logging.WARNING if s.state == State.FAULT or (s.state == State.RAMP_DOWN and s.reason == "fault") \
                else logging.INFO
            self.log.log(level, "t=%.2f state %s (%s)%s", t, s.state.name, s.reason,
                         f", faults {names(faults, Fault)}" if faults else "")
        if faults:
            new = faults & ~self._faults
            if new:
                self.log.warning("t=%.2f fault %s", t, names(new, Fault))
            for b in _FAULTS:
                if faults & b:
                    self.fault_ticks[b.name] += 1
        if limits:
            new = 0
            for b in _LIMITS:
                if limits & b & ~self._limits and t >= self._next_line.get(b, -1.0):
                    new |= b
                    self._next_line[b] = t + self.quiet
            if new & _ANGLE_LIMITS:
                self.log.info("t=%.2f limit %s: steering-wheel angle %.2f deg limited to %.2f deg", t,
                              names(new & _ANGLE_LIMITS, Limit), math.degrees(r.out.theta_ref),
                              math.degrees(r.out.theta_des))
            if new & ~(_ANGLE_LIMITS | Limit.RAMP_DOWN):      # a ramp-down has its state line
                self.log.info("t=%.2f limit %s: torque request %.2f N m, sent %.2f N m", t,
                              names(new & ~(_ANGLE_LIMITS | Limit.RAMP_DOWN), Limit), s.request, s.torque)
            for b in _LIMITS:
                if limits & b:
                    self.limit_ticks[b.name] += 1
        self._limits, self._faults = limits, faults
        self._since_limits |= limits
        self._since_late += late
        self._override = self._override or s.override

    def interval(self, rejected_total: int) -> Interval:
        """The fields since the previous call; `rejected_total`: the codec's discarded frames so far."""
        out = Interval(self._since_limits, self._override, min(self._since_late, 255),
                       min(rejected_total - self._rejected_seen, 255))
        self._since_limits, self._since_late, self._override = 0, 0, False
        self._rejected_seen = rejected_total
        return out

    def format(self) -> str:
        """One summary fragment: 'limits TORQUE_RATE_UP=12 ...; faults -'."""
        limits = " ".join(f"{k}={v}" for k, v in sorted(self.limit_ticks.items())) or "-"
        faults = " ".join(f"{k}={v}" for k, v in sorted(self.fault_ticks.items())) or "-"
        return f"limits {limits}; faults {faults}"
