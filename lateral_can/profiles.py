"""Time profiles for scenarios: speed, curvature, bank and steering-angle requests.

A profile is built from a plain mapping (as a scenario file holds it) and maps
time to (value, rate).  Kinds:

    {"kind": "constant", "value": 20.0}
    {"kind": "ramp", "start": 2.0, "end": 6.0, "from": 0.0, "to": 0.003}
    {"kind": "sine", "amplitude": 0.005, "period": 10.0, "start": 2.0, "offset": 0.0}
    {"kind": "square", "amplitude": 0.314, "period": 2.0, "start": 0.5}
    {"kind": "points", "points": [[0, 0], [5, 0.01], [10, 0.01]]}     (piecewise linear)

A sum of profiles is a list of such mappings.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from typing import Callable

ProfileFn = Callable[[float], tuple[float, float]]


def _float(spec: Mapping, key: str, default: float | None = None) -> float:
    if key not in spec:
        if default is None:
            raise ValueError(f"profile of kind {spec.get('kind')!r} needs {key!r}")
        return default
    value = spec[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"profile key {key!r} must be a finite number, got {value!r}")
    return float(value)


def _constant(spec: Mapping) -> ProfileFn:
    value = _float(spec, "value")
    return lambda t: (value, 0.0)


def _ramp(spec: Mapping) -> ProfileFn:
    t0, t1 = _float(spec, "start"), _float(spec, "end")
    v0, v1 = _float(spec, "from"), _float(spec, "to")
    if t1 <= t0:
        raise ValueError("ramp profile needs end > start")
    slope = (v1 - v0) / (t1 - t0)

    def f(t: float) -> tuple[float, float]:
        if t <= t0:
            return v0, 0.0
        if t >= t1:
            return v1, 0.0
        return v0 + slope * (t - t0), slope

    return f


def _sine(spec: Mapping) -> ProfileFn:
    a, period = _float(spec, "amplitude"), _float(spec, "period")
    t0, offset = _float(spec, "start", 0.0), _float(spec, "offset", 0.0)
    if period <= 0.0:
        raise ValueError("sine profile needs period > 0")
    w = 2.0 * math.pi / period

    def f(t: float) -> tuple[float, float]:
        if t < t0:
            return offset, 0.0
        return offset + a * math.sin(w * (t - t0)), a * w * math.cos(w * (t - t0))

    return f


def _square(spec: Mapping) -> ProfileFn:
    a, period = _float(spec, "amplitude"), _float(spec, "period")
    t0, offset = _float(spec, "start", 0.0), _float(spec, "offset", 0.0)
    if period <= 0.0:
        raise ValueError("square profile needs period > 0")

    def f(t: float) -> tuple[float, float]:
        if t < t0:
            return offset, 0.0
        return (offset + a if ((t - t0) % period) < 0.5 * period else offset - a), 0.0

    return f


def _points(spec: Mapping) -> ProfileFn:
    pts = spec.get("points")
    if not isinstance(pts, Sequence) or len(pts) < 2:
        raise ValueError("points profile needs at least two [t, value] pairs")
    ts = [float(p[0]) for p in pts]
    vs = [float(p[1]) for p in pts]
    if any(b <= a for a, b in zip(ts, ts[1:])):
        raise ValueError("points profile needs strictly increasing times")

    def f(t: float) -> tuple[float, float]:
        if t <= ts[0]:
            return vs[0], 0.0
        if t >= ts[-1]:
            return vs[-1], 0.0
        i = bisect.bisect_right(ts, t) - 1
        slope = (vs[i + 1] - vs[i]) / (ts[i + 1] - ts[i])
        return vs[i] + slope * (t - ts[i]), slope

    return f


_KINDS = {"constant": _constant, "ramp": _ramp, "sine": _sine, "square": _square, "points": _points}


def profile(spec: Mapping | Sequence[Mapping] | float | int) -> ProfileFn:
    """Build a profile from its spec; a number is a constant, a list is a sum."""
    if isinstance(spec, bool):
        raise ValueError("a profile is a number, a table or a list of tables, not a boolean")
    if isinstance(spec, (int, float)):
        return _constant({"value": spec})
    if isinstance(spec, Mapping):
        kind = spec.get("kind")
        if kind not in _KINDS:
            raise ValueError(f"unknown profile kind {kind!r}; one of {sorted(_KINDS)}")
        return _KINDS[kind](spec)
    parts = [profile(s) for s in spec]
    if not parts:
        raise ValueError("an empty list is not a profile")

    def total(t: float) -> tuple[float, float]:
        v = r = 0.0
        for p in parts:
            pv, pr = p(t)
            v += pv
            r += pr
        return v, r

    return total
