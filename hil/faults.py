"""Fault injection on the emulated car's bus side: what a scenario's ``[[faults]]`` declare.

A ``Fault`` is one fault with a time window [start, start + duration) in plant time and,
where it applies, a target message (by name, or by a role it carries) or a role.  The
``FaultInjector`` transforms the frames the car is about to send (``BusCar.advance``) and
adds frames; it is deterministic for a seed (one numpy PCG64 stream per fault, drawn in a
fixed order per frame, so the result does not depend on how often ``apply`` is called).
A frame is inside a window by its own timestamp (its sample time).

Kinds (params besides start, duration):

- ``drop`` (message): the message's frames are not sent.
- ``silence``: nothing at all is sent (the car's frames, late releases, injected frames).
- ``late`` (message, delay | burst): each frame is sent ``delay`` s later (timestamp and
  release); with ``burst = true`` the window's frames are held and all sent at its end.
- ``counter`` (message, mode): ``repeat``: the alive counter frozen at the value before the
  window; ``skip``: it advances by 2 per frame.  The checksum is recomputed (valid).
- ``checksum`` (message): the checksum byte XOR a random non-zero byte.
- ``dlc`` (message, dlc): the data truncated to ``dlc`` bytes (default one byte short).
- ``extended`` / ``fd`` / ``remote`` (message): sent as an extended-ID frame / a CAN FD
  frame / a remote frame (RTR, no data, the message's DLC).
- ``error_frames`` (rate, error_class): error frames at ``rate`` per s (SocketCAN style:
  the class bits of linux/can/error.h in the ID, 8 zero bytes), besides the traffic.  A
  bus-off class (0x040) window ends with one CAN_ERR_RESTARTED (0x100) frame, as the
  kernel sends when the controller restarts (``ip link set can0 type can restart-ms``).
- ``stuck`` (role): the role's value frozen at its value in the first frame of the window.
- ``garbage`` (role): uniform random values over the signal's full DBC range (like the
  Ford Fusion's yaw rate).
- ``offset`` (role, bias): the role's value plus ``bias`` (SI: rad/s for yaw_rate).
- ``eps_fault`` (state): EPS_STATE reads 3 (fault) or 4 (temporarily unavailable), and the
  EPS ignores torque requests (``ignores_requests``; BusCar does not pass them on).
- ``flood`` (rate, duplicates, payload): ``rate`` extra frames per s (default 10,000),
  evenly spaced; a fraction ``duplicates`` use the IDs the car sends, the rest unrelated
  standard IDs (none of the DBC's) with a random DLC and payload.  ``payload = "copy"``
  (default): a duplicate is a byte-for-byte copy of the car's last frame of that ID (a
  gateway or a babbling node repeating traffic); ``"random"``: random payloads on the
  car's IDs (a spoofing node: checksums fail, except by chance: 1 in 256).

Value kinds (stuck, garbage, offset, eps_fault) and ``counter`` re-encode the frame through
the codec's ``encode_signals`` with the frame's own counter (or the wrong one) and a fresh
checksum, so the frame passes every frame check.  Per frame the order is: values and
counter, then checksum / dlc / format, then drop / late; ``silence`` last, on the output.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from types import MappingProxyType

import can
import numpy as np
from cantools.database.can import Database

from lateral_can.can.checksums import REGISTRY as CHECKSUMS
from lateral_can.can.codec import Codec
from lateral_can.can.signal_map import SignalMap, raw_range

__all__ = ["COMMON_KEYS", "DEFAULTS", "Fault", "FaultInjector", "KINDS", "parse_faults"]

_MESSAGE_KINDS = ("drop", "late", "counter", "checksum", "dlc", "extended", "fd", "remote")
_ROLE_KINDS = ("stuck", "garbage", "offset")
_VALUE_KINDS = _ROLE_KINDS + ("eps_fault",)
_TARGET = ("message", "role")
COMMON_KEYS = ("kind", "start", "duration")
# kind -> the keys it takes besides COMMON_KEYS
KINDS: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "drop": _TARGET,
    "silence": (),
    "late": _TARGET + ("delay", "burst"),
    "counter": _TARGET + ("mode",),
    "checksum": _TARGET,
    "dlc": _TARGET + ("dlc",),
    "extended": _TARGET,
    "fd": _TARGET,
    "remote": _TARGET,
    "error_frames": ("rate", "error_class"),
    "stuck": ("role",),
    "garbage": ("role",),
    "offset": ("role", "bias"),
    "eps_fault": ("state",),
    "flood": ("rate", "duplicates", "payload"),
})
FLOOD_PAYLOADS = ("copy", "random")
DEFAULTS = MappingProxyType({"error_frames.rate": 100.0, "flood.rate": 10_000.0})
COUNTER_MODES = ("repeat", "skip")
EPS_FAULT_STATES = (3, 4)       # EPS_STATE: 3 fault, 4 temporarily unavailable
MAX_RATE = 100_000.0            # frames/s
_CHUNK = 1024                   # flood frames drawn per numpy call
_BUS_OFF, _RESTARTED = 0x040, 0x100     # linux/can/error.h CAN_ERR_BUSOFF, CAN_ERR_RESTARTED


@dataclass(frozen=True)
class Fault:
    """One fault: kind, window [start, start + duration) s of plant time, target, params."""

    kind: str
    start: float = 0.0
    duration: float = math.inf
    message: str | None = None
    role: str | None = None
    delay: float = 0.0              # late: s
    burst: bool = False             # late: hold the window's frames, send them at its end
    mode: str = "repeat"            # counter: repeat | skip
    dlc: int | None = None          # dlc: bytes sent (None: the message's DLC - 1)
    rate: float | None = None       # error_frames, flood: frames/s (None: DEFAULTS)
    error_class: int = 0x008        # error_frames: linux/can/error.h class bits (0x008 protocol)
    duplicates: float = 0.5         # flood: fraction with the car's IDs
    payload: str = "copy"           # flood: duplicates copy the car's last frame, or carry random bytes
    bias: float = 0.0               # offset: SI
    state: int = 3                  # eps_fault: the EPS_STATE reported

    def __post_init__(self) -> None:
        kind = self.kind
        if kind not in KINDS:
            raise ValueError(f"fault.kind must be one of {', '.join(KINDS)}, got {kind!r}")
        own = set(COMMON_KEYS) | set(KINDS[kind])
        for f in fields(self):
            if f.name not in own and getattr(self, f.name) != f.default:
                raise ValueError(f"fault.{f.name} does not apply to a {kind} fault "
                                 f"(it takes {', '.join(KINDS[kind]) or 'only start and duration'})")
        if not (_real(self.start) and math.isfinite(self.start) and self.start >= 0.0):
            raise ValueError(f"fault.start must be a finite number of seconds >= 0, got {self.start!r}")
        if not (_real(self.duration) and self.duration > 0.0 and not math.isnan(self.duration)):
            raise ValueError(f"fault.duration must be > 0 s (inf: to the end), got {self.duration!r}")
        if kind in _MESSAGE_KINDS and (self.message is None) == (self.role is None):
            raise ValueError(f"fault.message: a {kind} fault needs exactly one of message and role")
        if kind in _ROLE_KINDS and self.role is None:
            raise ValueError(f"fault.role: a {kind} fault needs a role")
        for key in _TARGET:
            value = getattr(self, key)
            if value is not None and not (isinstance(value, str) and value):
                raise ValueError(f"fault.{key} must be a name, got {value!r}")
        if kind == "late":
            if not isinstance(self.burst, bool):
                raise ValueError(f"fault.burst must be true or false, got {self.burst!r}")
            if self.burst:
                if self.delay != 0.0:
                    raise ValueError("fault.delay does not apply with burst = true (frames wait for the window's end)")
                if math.isinf(self.duration):
                    raise ValueError("fault.duration must be finite with burst = true")
            elif not (_real(self.delay) and math.isfinite(self.delay) and self.delay > 0.0):
                raise ValueError(f"fault.delay must be a finite number of seconds > 0 (or burst = true), "
                                 f"got {self.delay!r}")
        if self.mode not in COUNTER_MODES:
            raise ValueError(f"fault.mode must be one of {', '.join(COUNTER_MODES)}, got {self.mode!r}")
        if self.dlc is not None and not (_int(self.dlc) and 0 <= self.dlc <= 8):
            raise ValueError(f"fault.dlc must be an integer in 0..8, got {self.dlc!r}")
        if self.rate is not None and not (_real(self.rate) and 0.0 < self.rate <= MAX_RATE):
            raise ValueError(f"fault.rate must be in (0, {MAX_RATE:g}] frames/s, got {self.rate!r}")
        if not (_int(self.error_class) and 0 < self.error_class <= 0x1FF):
            raise ValueError(f"fault.error_class must be error class bits in 0x001..0x1ff, got {self.error_class!r}")
        if not (_real(self.duplicates) and 0.0 <= self.duplicates <= 1.0):
            raise ValueError(f"fault.duplicates must be a fraction in [0, 1], got {self.duplicates!r}")
        if self.payload not in FLOOD_PAYLOADS:
            raise ValueError(f"fault.payload must be one of {', '.join(FLOOD_PAYLOADS)}, got {self.payload!r}")
        if not (_real(self.bias) and math.isfinite(self.bias)):
            raise ValueError(f"fault.bias must be a finite number (SI), got {self.bias!r}")
        if not (_int(self.state) and self.state in EPS_FAULT_STATES):
            raise ValueError(f"fault.state must be one of {EPS_FAULT_STATES} (3 fault, 4 unavailable), "
                             f"got {self.state!r}")

    @property
    def end(self) -> float:
        return self.start + self.duration

    def active(self, t: float) -> bool:
        return self.start <= t < self.start + self.duration

    @property
    def frame_rate(self) -> float:
        """error_frames, flood: the rate in effect (the given one or the kind's default)."""
        return self.rate if self.rate is not None else DEFAULTS[f"{self.kind}.rate"]


def _real(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def parse_faults(tables) -> tuple[Fault, ...]:
    """Faults from a scenario's ``[[faults]]`` tables (or Fault objects, kept); ValueError
    ``faults[i] (kind): ...`` naming the key (unknown keys, keys of another kind, bad values)."""
    if not isinstance(tables, (list, tuple)):
        raise ValueError("faults must be an array of tables ([[faults]])")
    out = []
    for i, table in enumerate(tables):
        if isinstance(table, Fault):
            out.append(table)
            continue
        if not isinstance(table, Mapping):
            raise ValueError(f"faults[{i}] must be a table with a kind, got {table!r}")
        kind = table.get("kind")
        if kind not in KINDS:
            raise ValueError(f"faults[{i}].kind must be one of {', '.join(KINDS)}, got {kind!r}")
        allowed = COMMON_KEYS + KINDS[kind]
        unknown = sorted(set(table) - set(allowed))
        if unknown:
            raise ValueError(f"faults[{i}] ({kind}): key(s) {unknown} do not apply; "
                             f"a {kind} fault takes {', '.join(allowed)}")
        try:
            out.append(Fault(**table))
        except ValueError as exc:
            raise ValueError(f"faults[{i}] ({kind}): {exc}".replace(": fault.", f": faults[{i}].")) from None
    return tuple(out)


def _copy(frame: can.Message, **changes) -> can.Message:
    args = dict(timestamp=frame.timestamp, arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended_id,
                is_remote_frame=frame.is_remote_frame, is_error_frame=frame.is_error_frame, is_fd=frame.is_fd,
                dlc=frame.dlc, data=frame.data)
    args.update(changes)
    return can.Message(check=False, **args)


class _Message:
    """What the injector needs of one message the car sends."""

    def __init__(self, db: Database, smap: SignalMap, name: str) -> None:
        msg = db.get_message_by_name(name)
        spec = smap.messages[name]
        self.name = name
        self.msg = msg
        self.frame_id = msg.frame_id
        self.length = msg.length
        self.counter = spec.counter
        self.checksum = spec.checksum
        self.counter_mask = (1 << msg.get_signal_by_name(spec.counter).length) - 1 if spec.counter else 0
        self.ck_byte = CHECKSUMS[spec.checksum_algorithm].byte_index(msg.length) if spec.checksum else -1


class FaultInjector:
    """Applies faults to the frames the car sends; pure apart from its own state and seeded
    randomness.  ``db`` and ``signal_map``: the vehicle interface (targets are checked
    against it: ValueError ``faults[i] (kind): ...``)."""

    def __init__(self, faults: Sequence[Fault], db: Database, signal_map: SignalMap, seed: int = 0) -> None:
        self.faults = tuple(faults)
        self._codec = Codec(db, signal_map)      # re-encoding only, always with an explicit counter
        sent = signal_map.input_messages
        self._messages = {name: _Message(db, signal_map, name) for name in sent}
        self._by_id = {m.frame_id: m for m in self._messages.values()}
        self._targets: list[str | None] = []     # per fault: the message it acts on
        # value kinds: (signal, DBC units per SI unit, DBC range lo, hi); eps_fault: lo = hi = the code
        self._signal: list[tuple[str, float, float, float] | None] = []
        for i, f in enumerate(self.faults):
            where = f"faults[{i}] ({f.kind})"
            role_name = "eps_state" if f.kind == "eps_fault" else f.role
            target = f.message
            signal = None
            if role_name is not None:
                role = signal_map.roles.get(role_name)
                if role is None:
                    raise ValueError(f"{where}: role {role_name!r} is not in the signal map; "
                                     f"known: {', '.join(signal_map.roles)}")
                target = role.message
                if f.kind in _VALUE_KINDS:
                    if len(role.signals) != 1:
                        raise ValueError(f"{where}: role {role_name!r} sums {len(role.signals)} signals; "
                                         f"value faults need a single-signal role")
                    sig = db.get_message_by_name(role.message).get_signal_by_name(role.signals[0])
                    lo, hi = raw_range(sig)
                    lo = sig.minimum if sig.minimum is not None else lo
                    hi = sig.maximum if sig.maximum is not None else hi
                    if f.kind == "eps_fault":   # the state's code on the car's side of the map
                        inverse = {ours: car for car, ours in (role.values or {}).items()}
                        lo = hi = inverse.get(f.state, f.state)
                    signal = (sig.name, 1.0 / role.scale, lo, hi)
            if target is not None and target not in self._messages:
                raise ValueError(f"{where}: message {target!r} is not one the car sends; known: {', '.join(sent)}")
            m = self._messages.get(target)
            if f.kind == "checksum" and m.checksum is None:
                raise ValueError(f"{where}: message {target!r} has no checksum in the signal map")
            if f.kind == "counter" and m.counter is None:
                raise ValueError(f"{where}: message {target!r} has no counter in the signal map")
            if f.kind == "dlc" and f.dlc == m.length:
                raise ValueError(f"{where}: faults[{i}].dlc must differ from {target}'s DLC {m.length}")
            self._targets.append(target)
            self._signal.append(signal)
        ids = {m.frame_id for m in db.messages}
        self._unrelated = np.array([i for i in range(0x800) if i not in ids], dtype=np.int64)
        self._car_ids = np.array([m.frame_id for m in self._messages.values()], dtype=np.int64)
        self._car_dlc = np.array([m.length for m in self._messages.values()], dtype=np.int64)
        self._seed = seed
        self.reset()

    def reset(self) -> None:
        """Back to before the first frame (the same seed gives the same faults again)."""
        n = len(self.faults)
        self._rng = [np.random.default_rng([self._seed, i]) for i in range(n)]
        self._held: list[float | None] = [None] * n          # stuck: the frozen value, DBC units
        self._count: list[int] = [0] * n                      # counter: frames so far in the window
        self._frozen_counter: list[int | None] = [None] * n
        self._pending: list[list[can.Message]] = [[] for _ in range(n)]   # late: frames not yet due
        self._next: list[int] = [0] * n                       # error_frames, flood: index of the next frame
        self._restarted: list[bool] = [False] * n             # error_frames (bus-off): the restart frame sent
        self._chunks: list[tuple | None] = [None] * n
        self._last: dict[int, deque] = {}                     # flood copies: the car's last frames per ID

    def ignores_requests(self, t: float) -> bool:
        """True while an eps_fault is active at t: the EPS takes no torque request."""
        return any(f.kind == "eps_fault" and f.active(t) for f in self.faults)

    def apply(self, frames: Sequence[can.Message], t: float) -> list[can.Message]:
        """The frames to send at time t instead of ``frames`` (due in the interval since the
        previous call): faulted, held back, released, added.  Frames outside every window
        are passed through as the same objects, in the same order."""
        out: list[can.Message] = []
        added = False
        for frame in frames:
            m = self._by_id.get(frame.arbitration_id)
            if m is not None:
                frame = self._frame(m, frame)
            if frame is not None:
                out.append(frame)
                self._last.setdefault(frame.arbitration_id, deque(maxlen=4)).append(frame)
        for i, f in enumerate(self.faults):
            if f.kind == "late" and self._pending[i]:
                due = [fr for fr in self._pending[i] if fr.timestamp <= t + 1e-9]
                if due:
                    self._pending[i] = self._pending[i][len(due):]
                    out.extend(due)
                    added = True
            elif f.kind in ("error_frames", "flood") and f.start <= t + 1e-9:
                n0 = len(out)
                self._generate(i, f, t, out)
                added = added or len(out) > n0
        if added:
            out.sort(key=lambda fr: fr.timestamp)
        silent = [f for f in self.faults if f.kind == "silence"]
        if silent:
            out = [fr for fr in out if not any(f.active(fr.timestamp) for f in silent)]
        return out

    def _frame(self, m: _Message, frame: can.Message) -> can.Message | None:
        ts = frame.timestamp
        active = [i for i, f in enumerate(self.faults) if self._targets[i] == m.name and f.active(ts)]
        if not active:
            return frame
        faults, rng = self.faults, self._rng
        values = None
        counter = None
        for i in active:
            f = faults[i]
            if f.kind not in _VALUE_KINDS and f.kind != "counter":
                continue
            if values is None:
                values = m.msg.decode(frame.data, decode_choices=False, scaling=True, allow_excess=False)
                counter = values.pop(m.counter) if m.counter else None
                values.pop(m.checksum, None)
            if f.kind == "counter":
                if f.mode == "repeat":
                    if self._frozen_counter[i] is None:
                        self._frozen_counter[i] = (counter - 1) & m.counter_mask
                    counter = self._frozen_counter[i]
                else:
                    self._count[i] += 1
                    counter = (counter + self._count[i]) & m.counter_mask
                continue
            name, k, lo, hi = self._signal[i]
            if f.kind == "stuck":
                if self._held[i] is None:
                    self._held[i] = values[name]
                values[name] = self._held[i]
            elif f.kind == "garbage":
                values[name] = float(rng[i].uniform(lo, hi))
            elif f.kind == "offset":
                values[name] = values[name] + f.bias * k
            else:   # eps_fault
                values[name] = lo
        if values is not None:
            frame = self._codec.encode_signals(m.name, values, ts, counter=counter).frame
        for i in active:
            f = faults[i]
            kind = f.kind
            if kind == "checksum":
                data = bytearray(frame.data)
                data[m.ck_byte] ^= int(rng[i].integers(1, 256))
                frame = _copy(frame, data=data)
            elif kind == "dlc":
                n = f.dlc if f.dlc is not None else m.length - 1
                frame = _copy(frame, dlc=n, data=bytes(frame.data[:n]) + bytes(max(0, n - len(frame.data))))
            elif kind == "extended":
                frame = _copy(frame, is_extended_id=True)
            elif kind == "fd":
                frame = _copy(frame, is_fd=True)
            elif kind == "remote":
                frame = _copy(frame, is_remote_frame=True, data=b"", dlc=m.length)
        for i in active:
            f = faults[i]
            if f.kind == "drop":
                return None
            if f.kind == "late":
                self._pending[i].append(_copy(frame, timestamp=f.end if f.burst else ts + f.delay))
                return None
        return frame

    def _generate(self, i: int, f: Fault, t: float, out: list[can.Message]) -> None:
        """error_frames / flood: the frames k = next, ... at start + k / rate <= t, < end."""
        rate = f.frame_rate
        k = self._next[i]
        while True:
            tk = f.start + k / rate
            if tk > t + 1e-9 or tk >= f.end:
                break
            if f.kind == "error_frames":
                out.append(can.Message(timestamp=tk, arbitration_id=f.error_class, is_error_frame=True, dlc=8,
                                       data=bytes(8), check=False))
            else:
                out.append(self._flood_frame(i, f, k, tk))
            k += 1
        self._next[i] = k
        if f.kind == "error_frames" and f.error_class & _BUS_OFF and f.end <= t + 1e-9 and not self._restarted[i]:
            out.append(can.Message(timestamp=f.end, arbitration_id=_RESTARTED, is_error_frame=True, dlc=8,
                                   data=bytes(8), check=False))
            self._restarted[i] = True

    def _flood_frame(self, i: int, f: Fault, k: int, tk: float) -> can.Message:
        j = k % _CHUNK
        chunk = self._chunks[i]
        if j == 0:
            rng = self._rng[i]
            dup = rng.random(_CHUNK) < f.duplicates
            car = rng.integers(0, len(self._car_ids), _CHUNK)
            other = rng.integers(0, len(self._unrelated), _CHUNK)
            dlc = rng.integers(0, 9, _CHUNK)
            data = rng.integers(0, 256, (_CHUNK, 8), dtype=np.uint8)
            ids = np.where(dup, self._car_ids[car], self._unrelated[other])
            dlcs = np.where(dup, self._car_dlc[car], dlc)
            chunk = self._chunks[i] = (ids.tolist(), dlcs.tolist(), [row.tobytes() for row in data])
        ids, dlcs, data = chunk
        if f.payload == "copy":     # the latest frame of that ID sent by tk (whatever the call pattern)
            last = next((fr for fr in reversed(self._last.get(ids[j], ())) if fr.timestamp <= tk + 1e-9), None)
            if last is not None:
                return _copy(last, timestamp=tk)
        n = dlcs[j]
        return can.Message(timestamp=tk, arbitration_id=ids[j], is_extended_id=False, dlc=n, data=data[j][:n],
                           check=False)
