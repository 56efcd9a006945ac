"""Signal maps: bind the roles the service needs to a car's DBC signals (TOML, tomllib).

A map names, for each role, one or more ``MESSAGE.SIGNAL`` terms of one message (summed:
Toyota's steering angle is STEER_ANGLE + STEER_FRACTION), the unit the DBC uses (converted
to SI from ``UNITS``) and a ``factor`` for sign and scale (ISO 8855 inside: the RAV4's
ACCEL_Y needs -1), and a ``timeout``.  Per message it names the alive counter, the
checksum signal and its algorithm (``checksums.REGISTRY``) and the expected DLC.
Outputs (torque request, active flag, status fields) are bound the same way, with the
inverse conversion.  The map is checked against its DBC when it is loaded: every
``MESSAGE.SIGNAL`` must exist, units must agree with the DBC's, a counter must sit in
one byte and a checksum where its algorithm puts it.  Errors name the key and the
allowed values; see docs/vehicle_interface.md for the format.

Multiplexed messages (one level: one multiplexer signal at the root, as cantools
models it): a role may bind signals that live under multiplexer values ("pages"); it
takes its value only from frames of the pages in ``multiplexer_ids`` (default: every
page its multiplexed signals share), and it needs its own ``timeout`` because how
often a page arrives is not in the DBC.  The message's defined pages (the DBC's page
ids and the multiplexer's value table, as cantools decodes them) are in
``MessageSpec.multiplexer_ids``; the codec discards frames of any other page.  The
multiplexer, counter and checksum must be unsigned raw integers outside any page;
outputs cannot be multiplexed, and container messages are not supported.

SI value of a role = factor * to_si(unit) * (sum of the DBC's physical values), times
``wheel_radius`` (m) for a speed role read from wheel angular speeds (rad/s, deg/s, rpm).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import cantools
from cantools.database.can import Database, Message, Signal

from .checksums import REGISTRY as CHECKSUMS

# The reference vehicle interface (dbc/lateral_can.dbc and its map).  lateral_can/dbc is the
# repository's dbc/ (a symbolic link), so an installed wheel carries the files too.
REFERENCE_MAP = Path(__file__).resolve().parents[1] / "dbc" / "lateral_can.map.toml"

__all__ = [
    "REFERENCE_MAP",
    "DEFAULT_TIMEOUT_PERIODS",
    "INPUT_ROLES",
    "MessageSpec",
    "OUTPUT_ROLES",
    "OutputSpec",
    "RoleSpec",
    "SignalMap",
    "SignalMapError",
    "UNITS",
    "Unit",
    "load_database",
    "load_interface",
    "load_signal_map",
    "parse_signal_map",
    "raw_range",
]

DEFAULT_TIMEOUT_PERIODS = 5  # a role goes stale after this many message periods by default


class SignalMapError(ValueError):
    """A map that does not load or does not fit its DBC; the message names the key."""


@dataclass(frozen=True)
class Unit:
    name: str
    quantity: str | None  # None: raw / dimensionless, fits any role (with a calibrating factor)
    to_si: float


UNITS: Mapping[str, Unit] = MappingProxyType({u.name: u for u in (
    Unit("deg", "angle", math.pi / 180.0),
    Unit("rad", "angle", 1.0),
    Unit("deg/s", "angular rate", math.pi / 180.0),
    Unit("rad/s", "angular rate", 1.0),
    Unit("km/h", "speed", 1.0 / 3.6),
    Unit("m/s", "speed", 1.0),
    Unit("mph", "speed", 0.44704),
    Unit("m/s^2", "acceleration", 1.0),
    Unit("g", "acceleration", 9.80665),
    Unit("N*m", "torque", 1.0),
    Unit("Nm", "torque", 1.0),
    Unit("m", "length", 1.0),
    Unit("1/m", "curvature", 1.0),
    Unit("1/(m*s)", "curvature rate", 1.0),
    Unit("rpm", "angular rate", math.pi / 30.0),
    Unit("raw", None, 1.0),
    Unit("none", None, 1.0),
)})

# How DBCs spell units (lower-cased, spaces kept) -> the canonical name above.
_DBC_UNIT_SPELLINGS = {
    "deg": "deg", "°": "deg", "degree": "deg", "degrees": "deg", "rad": "rad",
    "deg/s": "deg/s", "°/s": "deg/s", "deg/sec": "deg/s", "rad/s": "rad/s", "rpm": "rpm", "1/min": "rpm",
    "km/h": "km/h", "kph": "km/h", "kmh": "km/h", "m/s": "m/s", "mph": "mph",
    "m/s^2": "m/s^2", "m/s2": "m/s^2", "m/s²": "m/s^2", "m/s/s": "m/s^2", "g": "g",
    "n m": "N*m", "nm": "N*m", "n*m": "N*m", "n.m": "N*m", "n·m": "N*m",
    "m": "m", "1/m": "1/m", "1/(m s)": "1/(m*s)", "1/(m*s)": "1/(m*s)", "1/m/s": "1/(m*s)",
}
_SAME_UNIT = {"Nm": "N*m"}

ENUM = "enum"
# Input roles and the quantity each carries (ENUM: an integer code, unit raw/none, factor 1).
INPUT_ROLES: Mapping[str, str] = MappingProxyType({
    "yaw_rate": "angular rate",
    "lat_accel": "acceleration",
    "lon_accel": "acceleration",
    "speed": "speed",
    "wheel_speed_fl": "speed",
    "wheel_speed_fr": "speed",
    "wheel_speed_rl": "speed",
    "wheel_speed_rr": "speed",
    "steer_angle": "angle",
    "steer_rate": "angular rate",
    "eps_torque": "torque",
    "driver_torque": "torque",
    "eps_state": ENUM,
    "path_lat_error": "length",
    "path_heading_error": "angle",
    "path_quality": ENUM,
    "path_curvature": "curvature",
    "path_curvature_rate": "curvature rate",
    "command_mode": ENUM,
    "command_angle": "angle",
})
# Output roles: quantity, and the group whose members must share one message.
OUTPUT_ROLES: Mapping[str, tuple[str, str]] = MappingProxyType({
    "torque_request": ("torque", "torque"),
    "request_active": (ENUM, "torque"),
    "status_state": (ENUM, "status"),
    "status_faults": (ENUM, "status"),
    "status_bank_angle": ("angle", "status"),
    "status_side_slip": ("angle", "status"),
    "status_curvature_est": ("curvature", "status"),
    "safety_limits": (ENUM, "safety"),
    "safety_override": (ENUM, "safety"),
    "safety_rejected_frames": (ENUM, "safety"),
    "safety_late_ticks": (ENUM, "safety"),
})


@dataclass(frozen=True)
class RoleSpec:
    """One input role, resolved against the DBC."""

    name: str
    message: str
    signals: tuple[str, ...]
    unit: str
    factor: float
    scale: float                 # SI per DBC unit: factor * to_si(unit)
    timeout: float               # s
    range: tuple[float, float]   # plausible DBC-unit range of the summed value
    values: Mapping[int, int] | None = None  # enum translation, car code -> our code
    default: int | None = None   # code for car codes not in `values` (None: reject them)
    multiplexer_ids: tuple[int, ...] | None = None  # pages it is read from (None: every frame)
    wheel_radius: float | None = None  # m: a speed role read from a wheel's angular speed (scale includes it)


@dataclass(frozen=True)
class OutputSpec:
    """One output role, resolved against the DBC."""

    name: str
    message: str
    signal: str
    unit: str
    factor: float
    scale: float                 # SI per DBC unit
    range: tuple[float, float]   # DBC-unit clamp range (within what the raw bits can hold)


@dataclass(frozen=True)
class MessageSpec:
    """Per-message framing: counter, checksum, DLC, period, timeout, constant signals."""

    name: str
    frame_id: int
    dlc: int
    counter: str | None = None
    checksum: str | None = None
    checksum_algorithm: str | None = None
    period: float | None = None     # s, from the map or the DBC's GenMsgCycleTime
    timeout: float | None = None    # s, for the counter gap and the roles' default
    constants: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))
    multiplexer: str | None = None            # the multiplexer signal of a multiplexed message
    multiplexer_ids: frozenset[int] = frozenset()  # the pages the DBC defines (empty if not multiplexed)


@dataclass(frozen=True)
class SignalMap:
    """A checked map: roles, outputs and the messages they use (all names exist in the DBC)."""

    name: str
    messages: Mapping[str, MessageSpec]
    roles: Mapping[str, RoleSpec]
    outputs: Mapping[str, OutputSpec]
    dbc: Path | None = None
    dbc_strict: bool = True

    @property
    def input_messages(self) -> tuple[str, ...]:
        """Messages decoded for roles, in first-use order."""
        return tuple(dict.fromkeys(r.message for r in self.roles.values()))

    @property
    def output_messages(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(o.message for o in self.outputs.values()))

    def has_role(self, role: str) -> bool:
        return role in self.roles


def raw_range(signal: Signal) -> tuple[float, float]:
    """Physical range the signal's raw bits can hold (DBC units); unbounded for IEEE floats."""
    if signal.is_float:
        return -math.inf, math.inf
    if signal.is_signed:
        lo_raw, hi_raw = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    else:
        lo_raw, hi_raw = 0, (1 << signal.length) - 1
    a = lo_raw * signal.scale + signal.offset
    b = hi_raw * signal.scale + signal.offset
    return (a, b) if a <= b else (b, a)


def _fmt(x: float) -> str:
    return f"{x:.10g}"


def _choices(names) -> str:
    return ", ".join(names)


class _Checker:
    def __init__(self, db: Database, source: str) -> None:
        self.db = db
        self.source = source

    def fail(self, key: str, text: str) -> SignalMapError:
        prefix = f"{self.source}: " if self.source else ""
        return SignalMapError(f"{prefix}{key}: {text}")

    def table(self, value: Any, key: str) -> dict:
        if not isinstance(value, dict):
            raise self.fail(key, f"must be a table, got {type(value).__name__}")
        return value

    def keys(self, table: dict, key: str, allowed: tuple[str, ...]) -> None:
        for k in table:
            if k not in allowed:
                raise self.fail(f"{key}.{k}" if key else k, f"unknown key; allowed: {_choices(allowed)}")

    def number(self, value: Any, key: str, positive: bool = False, nonzero: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(key, f"must be a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(key, f"must be > 0, got {value!r}")
        if nonzero and value == 0:
            raise self.fail(key, "must not be 0")
        return float(value)

    def message(self, name: str, key: str) -> Message:
        try:
            return self.db.get_message_by_name(name)
        except KeyError:
            raise self.fail(key, f"message {name!r} is not in the DBC") from None

    def signal(self, msg: Message, name: str, key: str) -> Signal:
        for s in msg.signals:
            if s.name == name:
                return s
        raise self.fail(key, f"signal {name!r} is not in message {msg.name}; "
                             f"it has {_choices(s.name for s in msg.signals)}")

    def term(self, term: Any, key: str) -> tuple[Message, Signal]:
        if not isinstance(term, str) or term.count(".") != 1:
            raise self.fail(key, f"must be 'MESSAGE.SIGNAL', got {term!r}")
        m, s = term.split(".")
        msg = self.message(m, key)
        return msg, self.signal(msg, s, key)

    def unit(self, value: Any, key: str, quantity: str, signals: list[tuple[Message, Signal]]) -> Unit:
        if value not in UNITS:
            raise self.fail(key, f"{value!r} is not one of {_choices(UNITS)}")
        unit = UNITS[value]
        if quantity == ENUM:
            if unit.quantity is not None:
                raise self.fail(key, f"{value!r}: this role is an integer code; use raw or none")
            return unit
        if unit.quantity is not None and unit.quantity != quantity:
            fitting = [u.name for u in UNITS.values() if u.quantity == quantity]
            raise self.fail(key, f"{value!r} is a unit of {unit.quantity}; this role is a {quantity}: "
                                 f"one of {_choices(fitting)}, or raw with a calibrating factor")
        for msg, sig in signals:
            dbc_unit = _DBC_UNIT_SPELLINGS.get((sig.unit or "").strip().lower())
            if dbc_unit is None:
                continue  # no unit or one we cannot read: the map's word stands
            if unit.quantity is None:
                raise self.fail(key, f"{value!r}, but the DBC gives {msg.name}.{sig.name} in "
                                     f"{sig.unit!r}: use {dbc_unit}")
            if _SAME_UNIT.get(unit.name, unit.name) != dbc_unit:
                raise self.fail(key, f"{value!r}, but the DBC gives {msg.name}.{sig.name} in "
                                     f"{sig.unit!r}")
        return unit

    def range_pair(self, value: Any, key: str) -> tuple[float, float]:
        if not isinstance(value, list) or len(value) != 2:
            raise self.fail(key, f"must be [low, high], got {value!r}")
        lo = self.number(value[0], key)
        hi = self.number(value[1], key)
        if not lo < hi:
            raise self.fail(key, f"low must be < high, got {value!r}")
        return lo, hi

    def dbc_range(self, msg: Message, sig: Signal, key: str) -> tuple[float, float]:
        """The DBC's min/max if the raw bits can hold it, else an error asking for `range`."""
        rlo, rhi = raw_range(sig)
        lo = rlo if sig.minimum is None else sig.minimum
        hi = rhi if sig.maximum is None else sig.maximum
        tol = abs(sig.scale)
        if lo < rlo - tol or hi > rhi + tol or not lo < hi:
            raise self.fail(key, f"required: the DBC range [{_fmt(lo)}, {_fmt(hi)}] of {msg.name}.{sig.name} "
                                 f"does not fit what its {sig.length} bits hold [{_fmt(rlo)}, {_fmt(rhi)}]; "
                                 f"give the plausible range in DBC units")
        return max(lo, rlo), min(hi, rhi)


def _byte_slot(sig: Signal) -> tuple[int, int] | None:
    """(byte index, shift) of a signal that lies within one byte, else None."""
    if sig.byte_order == "little_endian":
        byte, shift = divmod(sig.start, 8)
        return (byte, shift) if shift + sig.length <= 8 else None
    byte, msb = divmod(sig.start, 8)
    shift = msb - sig.length + 1
    return (byte, shift) if shift >= 0 else None


_MAP_KEYS = ("name", "dbc", "dbc_strict", "description")
_MESSAGE_KEYS = ("counter", "checksum", "checksum_algorithm", "dlc", "period", "timeout", "constants")
_ROLE_KEYS = ("signal", "unit", "factor", "timeout", "range", "values", "default", "multiplexer_ids", "wheel_radius")
_OUTPUT_KEYS = ("signal", "unit", "factor", "range")


def parse_signal_map(data: Mapping[str, Any], db: Database, source: str = "",
                     dbc: Path | None = None) -> SignalMap:
    """Check a parsed TOML map against ``db`` and resolve it; ``SignalMapError`` naming the key."""
    c = _Checker(db, source)
    data = c.table(dict(data), "")
    c.keys(data, "", ("map", "messages", "roles", "outputs"))
    meta = c.table(data.get("map", {}), "map")
    c.keys(meta, "map", _MAP_KEYS)
    name = meta.get("name", source or "signal map")
    strict = meta.get("dbc_strict", True)
    if not isinstance(strict, bool):
        raise c.fail("map.dbc_strict", f"must be true or false, got {strict!r}")

    raw_messages = c.table(data.get("messages", {}), "messages")
    raw_roles = c.table(data.get("roles", {}), "roles")
    raw_outputs = c.table(data.get("outputs", {}), "outputs")

    # Outputs first: their messages are sent, never decoded for roles.
    outputs: dict[str, OutputSpec] = {}
    groups: dict[str, str] = {}
    for role, spec in raw_outputs.items():
        key = f"outputs.{role}"
        if role not in OUTPUT_ROLES:
            raise c.fail(key, f"unknown output; allowed: {_choices(OUTPUT_ROLES)}")
        spec = c.table(spec, key)
        c.keys(spec, key, _OUTPUT_KEYS)
        if "signal" not in spec:
            raise c.fail(f"{key}.signal", "required: one 'MESSAGE.SIGNAL'")
        msg, sig = c.term(spec["signal"], f"{key}.signal")
        quantity, group = OUTPUT_ROLES[role]
        if groups.setdefault(group, msg.name) != msg.name:
            raise c.fail(f"{key}.signal", f"the {group} outputs must share one message; "
                                          f"others are in {groups[group]}")
        unit = c.unit(spec.get("unit", "none" if quantity == ENUM else None), f"{key}.unit", quantity,
                      [(msg, sig)])
        factor = c.number(spec.get("factor", 1.0), f"{key}.factor", nonzero=True)
        if quantity == ENUM and factor != 1.0:
            raise c.fail(f"{key}.factor", "must be 1 for an integer code")
        rng = (c.range_pair(spec["range"], f"{key}.range") if "range" in spec
               else c.dbc_range(msg, sig, f"{key}.range"))
        rlo, rhi = raw_range(sig)
        rng = (max(rng[0], rlo), min(rng[1], rhi))
        if not rng[0] < rng[1]:
            raise c.fail(f"{key}.range", f"does not overlap what the signal's bits hold [{_fmt(rlo)}, {_fmt(rhi)}]")
        outputs[role] = OutputSpec(role, msg.name, sig.name, unit.name, factor, factor * unit.to_si, rng)
    if ("torque_request" in outputs) != ("request_active" in outputs):
        raise c.fail("outputs", "torque_request and request_active go together (the EPS needs both)")
    for o in outputs.values():
        if c.message(o.message, f"outputs.{o.name}").is_multiplexed():
            raise c.fail(f"outputs.{o.name}.signal", f"{o.message} is multiplexed; outputs cannot be")
    if len(set(groups.values())) != len(groups):
        raise c.fail("outputs", "the torque and status outputs need separate messages")
    output_messages = set(groups.values())

    # Messages: framing, period and timeout.
    messages: dict[str, MessageSpec] = {}
    for mname, spec in raw_messages.items():
        key = f"messages.{mname}"
        msg = c.message(mname, key)
        spec = c.table(spec, key)
        c.keys(spec, key, _MESSAGE_KEYS)
        messages[mname] = _message_spec(c, msg, spec, key)

    roles: dict[str, RoleSpec] = {}
    for role, spec in raw_roles.items():
        key = f"roles.{role}"
        if role not in INPUT_ROLES:
            raise c.fail(key, f"unknown role; allowed: {_choices(INPUT_ROLES)}")
        spec = c.table(spec, key)
        c.keys(spec, key, _ROLE_KEYS)
        if "signal" not in spec:
            raise c.fail(f"{key}.signal", "required: 'MESSAGE.SIGNAL' or a list of them (summed)")
        terms = spec["signal"] if isinstance(spec["signal"], list) else [spec["signal"]]
        if not terms:
            raise c.fail(f"{key}.signal", "must name at least one 'MESSAGE.SIGNAL'")
        resolved = [c.term(t, f"{key}.signal") for t in terms]
        msg = resolved[0][0]
        if any(m.name != msg.name for m, _ in resolved):
            raise c.fail(f"{key}.signal", "the summed signals must be in one message")
        if len({s.name for _, s in resolved}) != len(resolved):
            raise c.fail(f"{key}.signal", "names a signal twice")
        if msg.name in output_messages:
            raise c.fail(f"{key}.signal", f"{msg.name} is an output message; it is sent, not decoded")
        if msg.name not in messages:
            messages[msg.name] = _message_spec(c, msg, {}, f"messages.{msg.name}")
        mspec = messages[msg.name]
        for _, s in resolved:
            if s.name in (mspec.counter, mspec.checksum):
                raise c.fail(f"{key}.signal", f"{msg.name}.{s.name} is the message's counter or checksum")
            if s.is_multiplexer:
                raise c.fail(f"{key}.signal", f"{msg.name}.{s.name} is the multiplexer; bind the signals under it")
        pages = _role_pages(c, mspec, [s for _, s in resolved], spec, key)
        quantity = INPUT_ROLES[role]
        radius = None
        if "wheel_radius" in spec:      # a wheel's angular speed times its rolling radius: m/s
            if quantity != "speed":
                raise c.fail(f"{key}.wheel_radius", "only for speed roles (speed, wheel_speed_*)")
            radius = c.number(spec["wheel_radius"], f"{key}.wheel_radius", positive=True)
        unit = c.unit(spec.get("unit", "none" if quantity == ENUM else None), f"{key}.unit",
                      "angular rate" if radius is not None else quantity, resolved)
        factor = c.number(spec.get("factor", 1.0), f"{key}.factor", nonzero=True)
        values = default = None
        if quantity == ENUM:
            if factor != 1.0:
                raise c.fail(f"{key}.factor", "must be 1 for an integer code")
            if "values" in spec:
                values = MappingProxyType(_values(c, spec["values"], f"{key}.values"))
            if "default" in spec:
                if values is None:
                    raise c.fail(f"{key}.default", "only with values")
                default = spec["default"]
                if isinstance(default, bool) or not isinstance(default, int):
                    raise c.fail(f"{key}.default", f"must be an integer code, got {default!r}")
        elif "values" in spec or "default" in spec:
            raise c.fail(f"{key}.values", f"only for integer-code roles ({_choices(r for r, q in INPUT_ROLES.items() if q == ENUM)})")
        if "range" in spec:
            rng = c.range_pair(spec["range"], f"{key}.range")
        else:
            parts = [c.dbc_range(m, s, f"{key}.range") for m, s in resolved]
            rng = (sum(p[0] for p in parts), sum(p[1] for p in parts))
        if "timeout" in spec:
            timeout = c.number(spec["timeout"], f"{key}.timeout", positive=True)
        elif pages is not None:
            raise c.fail(f"{key}.timeout", f"required for a multiplexed signal: how often page(s) "
                                           f"{_choices(map(str, pages))} of {msg.name} arrive is not in the DBC")
        elif mspec.timeout is not None:
            timeout = mspec.timeout
        else:
            raise c.fail(f"{key}.timeout", f"required: {msg.name} has no cycle time in the DBC and no "
                                           f"messages.{msg.name}.period or .timeout")
        roles[role] = RoleSpec(role, msg.name, tuple(s.name for _, s in resolved), unit.name, factor,
                               factor * unit.to_si * (radius if radius is not None else 1.0), timeout, rng, values,
                               default, pages, radius)

    for mname in output_messages:
        if mname not in messages:
            messages[mname] = _message_spec(c, c.message(mname, f"messages.{mname}"), {}, f"messages.{mname}")
    for mname in list(messages):
        if mname not in output_messages and all(r.message != mname for r in roles.values()):
            raise c.fail(f"messages.{mname}", "no role or output uses this message")
    for mname in output_messages:
        mspec = messages[mname]
        used = {o.signal for o in outputs.values() if o.message == mname}
        for sname in mspec.constants:
            if sname in used:
                raise c.fail(f"messages.{mname}.constants.{sname}", "is an output; it cannot be a constant")
    return SignalMap(name, MappingProxyType(messages), MappingProxyType(roles), MappingProxyType(outputs),
                     dbc, strict)


def _values(c: _Checker, table: Any, key: str) -> dict[int, int]:
    table = c.table(table, key)
    out = {}
    for k, v in table.items():
        try:
            code = int(k, 0)
        except ValueError:
            raise c.fail(f"{key}.{k}", "keys are the car's integer codes, e.g. \"5\" = 2") from None
        if isinstance(v, bool) or not isinstance(v, int):
            raise c.fail(f"{key}.{k}", f"must be an integer code, got {v!r}")
        out[code] = v
    return out


def _role_pages(c: _Checker, mspec: MessageSpec, sigs: list[Signal], spec: dict, key: str) -> tuple[int, ...] | None:
    """The pages a role is read from: ``multiplexer_ids`` (checked against the DBC) or every
    page its multiplexed signals share; None for a role outside any page."""
    shared = None
    for s in sigs:
        if s.multiplexer_ids is not None:
            ids = set(s.multiplexer_ids)
            shared = ids if shared is None else shared & ids
    if "multiplexer_ids" not in spec:
        if shared is not None and not shared:
            raise c.fail(f"{key}.signal", "the summed signals share no multiplexer page")
        return None if shared is None else tuple(sorted(shared))
    ikey = f"{key}.multiplexer_ids"
    if shared is None:
        raise c.fail(ikey, f"only for signals under a multiplexer; {mspec.name} "
                           + ("has none" if mspec.multiplexer is None else "has these outside any page"))
    raw = spec["multiplexer_ids"]
    raw = raw if isinstance(raw, list) else [raw]
    if not raw or any(isinstance(i, bool) or not isinstance(i, int) for i in raw):
        raise c.fail(ikey, f"must be a page number or a list of them, got {spec['multiplexer_ids']!r}")
    outside = sorted(set(raw) - shared)
    if outside:
        raise c.fail(ikey, f"{_choices(map(str, outside))}: not a page of the signal(s) in the DBC; "
                           f"they are under {_choices(map(str, sorted(shared)))}")
    return tuple(sorted(set(raw)))


def _multiplexer(c: _Checker, msg: Message, key: str) -> tuple[str | None, frozenset[int]]:
    """The multiplexer signal and the pages the DBC defines (cantools' decode tree), or (None, {})."""
    if msg.is_container:
        raise c.fail(key, f"{msg.name}: container messages are not supported")
    if not msg.is_multiplexed():
        return None, frozenset()
    muxes = [s for s in msg.signals if s.is_multiplexer]
    if len(muxes) != 1 or muxes[0].multiplexer_ids is not None:
        raise c.fail(key, f"{msg.name}: only one multiplexer level is supported; it has "
                          f"{_choices(s.name for s in muxes)}")
    mux = muxes[0]
    if mux.is_signed or mux.is_float or mux.scale != 1 or mux.offset != 0:
        raise c.fail(key, f"{msg.name}.{mux.name}: the multiplexer must be an unsigned raw integer")
    tree = next(node for node in msg.signal_tree if isinstance(node, dict))
    return mux.name, frozenset(tree[mux.name])


def _message_spec(c: _Checker, msg: Message, spec: dict, key: str) -> MessageSpec:
    mux, pages = _multiplexer(c, msg, key)
    counter = spec.get("counter")
    checksum = spec.get("checksum")
    algorithm = spec.get("checksum_algorithm")
    names = {s.name for s in msg.signals}
    # A DBC COUNTER/CHECKSUM the map does not name is an error unless opted out with false.
    for what, value, default in (("counter", counter, "COUNTER"), ("checksum", checksum, "CHECKSUM")):
        if value is None and default in names:
            raise c.fail(f"{key}.{what}", f"{msg.name} has a {default} signal: name it, or set {what} = false")
    counter = None if counter is False else counter
    checksum = None if checksum is False else checksum
    for what, value in (("counter", counter), ("checksum", checksum)):
        if isinstance(value, str) and value in names:
            sig = msg.get_signal_by_name(value)
            if sig.is_multiplexer or sig.multiplexer_ids is not None:
                raise c.fail(f"{key}.{what}", f"{msg.name}.{value} must be in every frame, "
                                              f"not the multiplexer or under it")
    if counter is not None:
        if not isinstance(counter, str):
            raise c.fail(f"{key}.counter", f"must be a signal name or false, got {counter!r}")
        sig = c.signal(msg, counter, f"{key}.counter")
        if sig.is_signed or sig.scale != 1 or sig.offset != 0 or _byte_slot(sig) is None:
            raise c.fail(f"{key}.counter", f"{msg.name}.{counter} must be an unsigned raw integer within one byte")
    if checksum is not None:
        if not isinstance(checksum, str):
            raise c.fail(f"{key}.checksum", f"must be a signal name or false, got {checksum!r}")
        sig = c.signal(msg, checksum, f"{key}.checksum")
        if algorithm not in CHECKSUMS:
            raise c.fail(f"{key}.checksum_algorithm", f"{algorithm!r} is not one of {_choices(CHECKSUMS)}")
        alg = CHECKSUMS[algorithm]
        slot = _byte_slot(sig)
        if msg.length < alg.min_length:
            raise c.fail(f"{key}.checksum_algorithm", f"{algorithm} needs frames of at least "
                                                      f"{alg.min_length} bytes; {msg.name} has {msg.length}")
        if sig.length != 8 or slot != (alg.byte_index(msg.length), 0):
            raise c.fail(f"{key}.checksum", f"{msg.name}.{checksum} must be the whole byte "
                                            f"{alg.byte_index(msg.length)} for {algorithm}")
    elif algorithm is not None:
        raise c.fail(f"{key}.checksum_algorithm", "given without a checksum signal")
    dlc = spec.get("dlc", msg.length)
    if isinstance(dlc, bool) or not isinstance(dlc, int) or dlc != msg.length:
        raise c.fail(f"{key}.dlc", f"{dlc!r} differs from the DBC length {msg.length} of {msg.name}")
    if "period" in spec:
        period = c.number(spec["period"], f"{key}.period", positive=True)
    else:
        period = msg.cycle_time / 1000.0 if msg.cycle_time else None
    if "timeout" in spec:
        timeout = c.number(spec["timeout"], f"{key}.timeout", positive=True)
    else:
        timeout = DEFAULT_TIMEOUT_PERIODS * period if period else None
    constants = {}
    for sname, value in c.table(spec.get("constants", {}), f"{key}.constants").items():
        sig = c.signal(msg, sname, f"{key}.constants.{sname}")
        if sname in (counter, checksum):
            raise c.fail(f"{key}.constants.{sname}", "is the counter or checksum; the codec sets it")
        value = c.number(value, f"{key}.constants.{sname}")
        lo, hi = raw_range(sig)
        if not lo <= value <= hi:
            raise c.fail(f"{key}.constants.{sname}", f"{_fmt(value)} does not fit [{_fmt(lo)}, {_fmt(hi)}]")
        constants[sname] = value
    return MessageSpec(msg.name, msg.frame_id, msg.length, counter, checksum,
                       algorithm if checksum is not None else None, period, timeout,
                       MappingProxyType(constants), mux, pages)


def load_database(path: str | Path, strict: bool = True) -> Database:
    """A DBC through cantools; ``strict=False`` for real cars' DBCs with overlapping signals."""
    return cantools.database.load_file(str(path), strict=strict)


def _read(path: Path) -> tuple[dict, Path | None, bool]:
    with path.open("rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise SignalMapError(f"{path}: {e}") from None
    meta = data.get("map", {})
    meta = meta if isinstance(meta, dict) else {}
    dbc = path.parent / meta["dbc"] if isinstance(meta.get("dbc"), str) else None
    return data, dbc, meta.get("dbc_strict", True) is not False


def load_signal_map(path: str | Path, db: Database | None = None) -> SignalMap:
    """Load and check a TOML map against ``db``, or without it against the DBC that
    ``map.dbc`` names (relative to the map file)."""
    return _load(Path(path), db)[1]


def load_interface(map_path: str | Path) -> tuple[Database, SignalMap]:
    """The DBC a map names and the checked map: everything a Codec is built from."""
    return _load(Path(map_path), None)


def _load(path: Path, db: Database | None) -> tuple[Database, SignalMap]:
    data, dbc, strict = _read(path)
    if db is None:
        if dbc is None:
            raise SignalMapError(f"{path}: map.dbc: required when no database is given")
        db = load_database(dbc, strict)
    return db, parse_signal_map(data, db, str(path), dbc)
