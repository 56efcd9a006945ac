"""The codec: CAN frames <-> SI role values, from a cantools Database and a SignalMap.

Pure: no sockets, no asyncio, no clock (the caller passes the receive time ``t``), so
the live service, replay and tests share it.  Only mapped IDs are decoded (``ids``, and
``can_filters`` for python-can).  Per received frame, in this order:

1. error frames (``is_error_frame``) are counted, never decoded;
2. an ID the map does not use is counted as unmapped;
3. a frame whose format differs from the DBC (extended/FD/remote where a classic
   standard frame is expected), whose DLC or data length is not the DBC length
   (cantools' ``allow_excess=False`` semantics; never truncated), whose checksum does
   not verify, or whose counter is not the previous + 1 (mod 2^bits; the first frame,
   and the first after a silence longer than the message timeout, is accepted and
   resynchronises, as in opendbc) is discarded and counted per message and reason;
   so is a frame of a multiplexed message whose multiplexer value is not a page the
   DBC defines (``multiplexer``; cantools would raise on it).  A frame of a message with
   a counter that repeats the previous good frame byte for byte within the message
   timeout (a gateway's or a flood's copy) is discarded as ``duplicate``: it carries
   nothing new, so it neither refreshes the roles nor counts toward the bad-frame run;
   a sender stuck on one frame therefore goes stale;
4. each role's summed value is checked against its plausible range (the DBC min/max
   unless the map gives one; cantools does not check ranges, cantools #634) and for
   being finite: a failing value is counted and its role not updated, so it goes
   stale; the frame's other roles are stored.  A role under a multiplexer is read only
   from frames of its pages; other pages leave it untouched.

Each message keeps a run of bad frames (rejected by a frame check), reset by a
well-formed frame, for a supervisor that faults after N in a row (panda's 5:
``bad_limit``).  A value out of range is not a bad frame: the frame is intact, the value
is dropped and its role goes stale (a lane camera's lateral error beyond its range when
the car is far off the lane is a missing input, not a broken bus).

Fast path: the signal layout (start bit, length, byte order, sign, scale, offset) comes
from the pre-resolved cantools ``Message`` objects, and for each message one small
function is generated at construction that reads the frame as one integer and shifts
every mapped signal out with its constants inlined (no per-call masks, dicts or choice
lookups); for a multiplexed message it first reads the multiplexer and branches on the
page, so messages without one get no extra work.  The results equal
``Message.decode(decode_choices=False, scaling=True, allow_excess=False)`` and
``Message.encode(strict=False)`` (the tests check both);
cantools' generic decode costs about 4 us a frame here, which would leave no room for
the checks.

Encode: outputs are converted from SI with the inverse of the map's unit and factor and
clamped to the output's range (reported, never OverflowError; NaN and inf become 0, or
the range's low end if 0 is outside it); the counter is incremented per message and the
checksum computed after encoding, as opendbc does.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, Callable, Iterator, NamedTuple, Protocol, Sequence, cast

import can
from cantools.database.can import Database, Message, Signal

from .checksums import REGISTRY as CHECKSUMS
from .checksums import Checksum
from .signal_map import OUTPUT_ROLES, MessageSpec, SignalMap, raw_range

__all__ = [
    "Codec",
    "DecodeResult",
    "Encoded",
    "MessageStats",
    "REASONS",
    "RoleStore",
    "RoleValue",
    "Snapshot",
]

ERROR_FRAME = "error_frame"
UNMAPPED = "unmapped"
FORMAT = "format"
DLC = "dlc"
CHECKSUM = "checksum"
COUNTER = "counter"
MULTIPLEXER = "multiplexer"
DUPLICATE = "duplicate"
RANGE = "range"
NONFINITE = "nonfinite"
FRAME_REASONS = (FORMAT, DLC, CHECKSUM, DUPLICATE, COUNTER, MULTIPLEXER)
VALUE_REASONS = (RANGE, NONFINITE)
REASONS = (ERROR_FRAME, UNMAPPED) + FRAME_REASONS + VALUE_REASONS

TORQUE_OUTPUTS = ("torque_request", "request_active")
STATUS_OUTPUTS = tuple(name for name in OUTPUT_ROLES if name.startswith("status_"))
SAFETY_OUTPUTS = tuple(name for name in OUTPUT_ROLES if name.startswith("safety_"))


class DecodeResult(NamedTuple):
    """What ``Codec.decode`` did with a frame.  ``accepted``: the frame passed the frame
    checks and its roles were stored; ``reason``: why it was rejected, or (accepted) that
    a role value was dropped (``range`` / ``nonfinite``); None for a clean frame."""

    accepted: bool
    reason: str | None
    message: str | None


class Received(Protocol):
    """What the codec reads of a received frame: can.Message's fields (logs.Frame has them too)."""

    @property
    def arbitration_id(self) -> int: ...
    @property
    def is_extended_id(self) -> bool: ...
    @property
    def is_fd(self) -> bool: ...
    @property
    def is_remote_frame(self) -> bool: ...
    @property
    def is_error_frame(self) -> bool: ...
    @property
    def dlc(self) -> int: ...
    @property
    def data(self) -> bytes | bytearray: ...


class Encoded(NamedTuple):
    """A frame to send and the outputs that had to be clamped (empty if none)."""

    frame: can.Message
    clamped: tuple[str, ...]


class RoleValue(NamedTuple):
    value: float      # SI (an int code for enum roles); NaN before the first frame
    t: float          # receive time; -inf before the first frame
    age: float        # snapshot time minus receive time (inf before the first frame)
    stale: bool       # age > the role's timeout


class MessageStats(NamedTuple):
    accepted: int
    rejected: Mapping[str, int]        # frame reason -> count ("multiplexer" only if multiplexed)
    value_rejects: Mapping[str, int]   # "role:reason" -> count
    consecutive_bad: int


class Snapshot(Mapping[str, RoleValue]):
    """Immutable view of every mapped role at time ``t``: a copy of the store's values and
    receive times; each ``RoleValue`` (value, age, staleness) is formed when looked up."""

    __slots__ = ("t", "_index", "_values", "_times", "_timeouts")

    def __init__(self, t: float, index: Mapping[str, int], values: tuple, times: tuple,
                 timeouts: tuple) -> None:
        self.t = t
        self._index = index
        self._values = values
        self._times = times
        self._timeouts = timeouts

    def __getitem__(self, role: str) -> RoleValue:
        i = self._index[role]
        ti = self._times[i]
        age = self.t - ti
        return RoleValue(self._values[i], ti, age, age > self._timeouts[i])

    def __iter__(self) -> Iterator[str]:
        return iter(self._index)

    def __len__(self) -> int:
        return len(self._index)

    def value(self, role: str) -> float:
        return self._values[self._index[role]]

    def fresh(self, role: str) -> bool:
        """True if the role is mapped and not stale."""
        i = self._index.get(role)
        return i is not None and self.t - self._times[i] <= self._timeouts[i]

    def __repr__(self) -> str:
        return f"Snapshot(t={self.t}, {dict(self.items())})"


class RoleStore:
    """Latest SI value and receive time per role; staleness by each role's timeout."""

    __slots__ = ("names", "timeouts", "values", "times", "index", "_index_view")

    def __init__(self, timeouts: Mapping[str, float]) -> None:
        self.names = tuple(timeouts)
        self.timeouts = tuple(float(timeouts[n]) for n in self.names)
        self.index = {n: i for i, n in enumerate(self.names)}
        self._index_view = MappingProxyType(self.index)
        self.values: list = [math.nan] * len(self.names)
        self.times = [-math.inf] * len(self.names)

    def reset(self) -> None:
        n = len(self.names)
        self.values[:] = [math.nan] * n
        self.times[:] = [-math.inf] * n

    def value(self, role: str) -> float:
        return self.values[self.index[role]]

    def time(self, role: str) -> float:
        return self.times[self.index[role]]

    def age(self, role: str, t: float) -> float:
        return t - self.times[self.index[role]]

    def stale(self, role: str, t: float) -> bool:
        """True if the role has not been received within its timeout before ``t``."""
        i = self.index[role]
        return t - self.times[i] > self.timeouts[i]

    def set(self, role: str, value: float, t: float) -> None:
        """Store a value directly (in-process simulation feeds decoded roles without frames)."""
        i = self.index[role]
        self.values[i] = value
        self.times[i] = t

    def snapshot(self, t: float) -> Snapshot:
        return Snapshot(t, self._index_view, tuple(self.values), tuple(self.times), self.timeouts)


# ---- signal layout and the generated per-message functions

class _Field(NamedTuple):
    big_endian: bool
    shift: int        # in the frame read as one big-endian (Motorola) or little-endian integer
    mask: int
    sign_bit: int     # 1 << (length - 1) for signed integers, else 0
    scale: float
    offset: float
    float_fmt: str | None  # struct format of an IEEE float signal


def _field(sig: Signal, length: int) -> _Field:
    if sig.byte_order == "little_endian":
        shift, big = sig.start, False
    else:  # Motorola: the DBC start bit is the MSB in the sawtooth numbering
        byte, bit = divmod(sig.start, 8)
        shift, big = (length - 1 - byte) * 8 + bit - sig.length + 1, True
    float_fmt = {32: "<f", 64: "<d"}[sig.length] if sig.is_float else None
    return _Field(big, shift, (1 << sig.length) - 1, (1 << (sig.length - 1)) if sig.is_signed else 0,
                  sig.scale, sig.offset, float_fmt)


def _raw_expr(f: _Field) -> str:
    """Python expression of a signal's unsigned raw bits from ``le`` / ``be``."""
    src = "be" if f.big_endian else "le"
    return f"(({src} >> {f.shift}) & {f.mask:#x})" if f.shift else f"({src} & {f.mask:#x})"


def _physical_expr(f: _Field) -> str:
    """Python expression of a signal's physical value (DBC units) from ``le`` / ``be``."""
    raw = _raw_expr(f)
    if f.float_fmt is not None:
        raw = f"_unpack({f.float_fmt!r}, {raw}.to_bytes({f.mask.bit_length() // 8}, 'little'))[0]"
    elif f.sign_bit:
        raw = f"(({raw} ^ {f.sign_bit:#x}) - {f.sign_bit:#x})"
    expr = raw if f.scale == 1 and not f.float_fmt else f"{raw} * {f.scale!r}"
    return expr if f.offset == 0 else f"{expr} + {f.offset!r}"


def _compile(name: str, source: str, namespace: dict) -> Callable:
    namespace = dict(namespace, _unpack=struct.unpack, _from_bytes=int.from_bytes)
    exec(compile(source, f"<lateral_can codec {name}>", "exec"), namespace)
    return namespace[name]


class _RxRole(NamedTuple):
    slot: int                     # in the RoleStore
    name: str
    fields: tuple[_Field, ...]    # summed
    lo: float                     # plausible range of the sum, DBC units (with a rounding margin)
    hi: float
    k: float                      # SI per DBC unit
    values: Mapping[int, int] | None
    default: int | None
    pages: tuple[int, ...] | None  # multiplexer values it is read from; None: every frame


def _decoder(roles: Sequence[_RxRole], mux: _Field | None = None, pages: frozenset[int] = frozenset()) -> Callable:
    """``f(data, values, times, t, reject) -> None or reason``: stores every role of one frame;
    with a multiplexer ``mux``, a frame whose value is not in ``pages`` stores nothing and
    returns ``MULTIPLEXER``."""
    fields = [f for r in roles for f in r.fields] + ([mux] if mux else [])
    lines = ["def decode_roles(data, values, times, t, reject):"]
    if any(not f.big_endian for f in fields):
        lines.append("    le = _from_bytes(data, 'little')")
    if any(f.big_endian for f in fields):
        lines.append("    be = _from_bytes(data, 'big')")
    ns: dict = {}
    if mux is not None:
        ns["_PAGES"], ns["_MULTIPLEXER"] = pages, MULTIPLEXER
        lines.append(f"    page = {_raw_expr(mux)}")
        lines.append("    if page not in _PAGES:")
        lines.append("        return _MULTIPLEXER")
    lines.append("    bad = None")
    for j, r in enumerate(roles):
        block = [f"v = {' + '.join(_physical_expr(f) for f in r.fields)}  # {r.name}"]
        if r.values is not None:
            ns[f"_T{j}"], ns[f"_D{j}"] = r.values, r.default
            block.append(f"if {r.lo!r} <= v <= {r.hi!r} and (c := _T{j}.get(round(v), _D{j})) is not None:")
            block.append(f"    values[{r.slot}] = c")
        else:
            block.append(f"if {r.lo!r} <= v <= {r.hi!r}:")
            block.append(f"    values[{r.slot}] = {'v' if r.k == 1 else f'v * {r.k!r}'}")
        block += [f"    times[{r.slot}] = t", "else:", f"    bad = reject({j}, v)"]
        if r.pages is not None:
            ns[f"_P{j}"] = frozenset(r.pages)
            lines.append(f"    if page == {r.pages[0]}:" if len(r.pages) == 1 else f"    if page in _P{j}:")
            block = ["    " + line for line in block]
        lines += ["    " + line for line in block]
    lines.append("    return bad")
    return _compile("decode_roles", "\n".join(lines), ns)


class _TxField(NamedTuple):
    name: str         # output role, or signal name for raw plans
    field: _Field
    lo: float         # clamp range, DBC units
    hi: float
    inv_k: float      # DBC units per SI unit


def _encoder(params: Sequence[str], tx_fields: Sequence[_TxField], base_le: int, base_be: int) -> Callable:
    """``f(*values in params order) -> (le, be, clamped)``: the frame integers without counter
    and checksum; parameters without a field are ignored."""
    by_name = {tf.name: tf for tf in tx_fields}
    lines = [f"def encode_fields({', '.join(f'p{i}' for i in range(len(params)))}):",
             "    clamped = ()",
             f"    le = {base_le:#x}",
             f"    be = {base_be:#x}"]
    ns: dict = {"_clamp": _clamp}
    for i, pname in enumerate(params):
        tf = by_name.get(pname)
        if tf is None:
            continue
        f = tf.field
        x = f"p{i}" if tf.inv_k == 1 else f"p{i} * {tf.inv_k!r}"
        lines.append(f"    x = {x}  # {tf.name}")
        lines.append(f"    if not {tf.lo!r} <= x <= {tf.hi!r}:")
        lines.append(f"        clamped += ({tf.name!r},)")
        lines.append(f"        x = _clamp(x, {tf.lo!r}, {tf.hi!r})")
        if f.float_fmt is not None:
            ns[f"_F{i}"] = f
            raw = f"_to_raw(_F{i}, x)"
            ns["_to_raw"] = _to_raw
        else:
            num = "x" if f.offset == 0 else f"(x - {f.offset!r})"
            raw = f"(round({num} / {f.scale!r}) & {f.mask:#x})"
        src = "be" if f.big_endian else "le"
        lines.append(f"    {src} |= {raw} << {f.shift}" if f.shift else f"    {src} |= {raw}")
    lines.append("    return le, be, clamped")
    return _compile("encode_fields", "\n".join(lines), ns)


def _clamp(x: float, lo: float, hi: float) -> float:
    if math.isfinite(x):
        return lo if x < lo else hi
    return 0.0 if lo <= 0.0 <= hi else lo


def _to_raw(f: _Field, phys: float) -> int:
    """Raw bits (masked, two's complement) of a physical value within range."""
    if f.float_fmt is not None:
        return int.from_bytes(struct.pack(f.float_fmt, (phys - f.offset) / f.scale), "little")
    return round((phys - f.offset) / f.scale) & f.mask


class _Rx:
    """Receive state of one mapped message."""

    __slots__ = ("name", "frame_id", "extended", "fd", "dlc", "ck_byte", "ck", "cnt_byte", "cnt_shift",
                 "cnt_mask", "gap", "last_counter", "last_t", "last_data", "roles", "decode_roles", "accepted",
                 "rejected", "value_rejects", "consecutive_bad", "results", "clean", "reject", "reasons")

    def __init__(self, msg: Message, roles: tuple[_RxRole, ...], gap: float, multiplexer: str | None,
                 pages: frozenset[int]) -> None:
        self.name = msg.name
        self.frame_id = msg.frame_id
        self.extended = msg.is_extended_frame
        self.fd = msg.is_fd
        self.dlc = msg.length
        self.ck_byte = -1
        self.ck: Checksum | None = None
        self.cnt_byte = -1
        self.cnt_shift = 0
        self.cnt_mask = 0
        self.gap = gap
        self.roles = roles
        mux = _field(msg.get_signal_by_name(multiplexer), msg.length) if multiplexer else None
        self.decode_roles = _decoder(roles, mux, pages)
        self.reasons = FRAME_REASONS if mux else tuple(r for r in FRAME_REASONS if r != MULTIPLEXER)
        self.results: dict[str | None, DecodeResult] = {
            r: DecodeResult(r in VALUE_REASONS, r, msg.name) for r in FRAME_REASONS + VALUE_REASONS}
        self.clean = self.results[None] = DecodeResult(True, None, msg.name)
        self.reject = self._reject_value
        self.reset()

    def reset(self) -> None:
        self.last_counter = -1
        self.last_t = -math.inf
        self.last_data: bytes | bytearray = b""
        self.accepted = 0
        self.rejected = dict.fromkeys(self.reasons, 0)
        self.value_rejects: dict[str, int] = {}
        self.consecutive_bad = 0

    def _reject_value(self, j: int, v: float) -> str:
        reason = NONFINITE if math.isnan(v) or math.isinf(v) else RANGE
        key = f"{self.roles[j].name}:{reason}"
        self.value_rejects[key] = self.value_rejects.get(key, 0) + 1
        return reason


class _Tx:
    """Transmit plan of one message: generated field encoder, counter, checksum."""

    __slots__ = ("name", "frame_id", "extended", "fd", "dlc", "encode_fields", "params", "defaults",
                 "cnt", "counter", "ck_byte", "ck", "multiplexer", "pages")

    def __init__(self, msg: Message, counter: str | None, algorithm: str | None,
                 params: Sequence[str], fields: Sequence[_TxField], constants: Mapping[str, float],
                 defaults: dict[str, float]) -> None:
        n = msg.length
        self.name = msg.name
        self.frame_id = msg.frame_id
        self.extended = msg.is_extended_frame
        self.fd = msg.is_fd
        self.dlc = n
        base_le = base_be = 0
        for sname, value in constants.items():
            f = _field(msg.get_signal_by_name(sname), n)
            if f.big_endian:
                base_be |= _to_raw(f, value) << f.shift
            else:
                base_le |= _to_raw(f, value) << f.shift
        self.params = tuple(params)
        self.defaults = defaults
        self.encode_fields = _encoder(params, fields, base_le, base_be)
        self.cnt = _field(msg.get_signal_by_name(counter), n) if counter else None
        self.counter = 0
        self.ck_byte = -1
        self.ck: Checksum | None = None
        self.multiplexer: str | None = None   # raw plans of a multiplexed message: its multiplexer
        self.pages: dict[int, _Tx] = {}       # and a plan per page (this one: no page's signals)
        if algorithm is not None:             # the map names one with a checksum signal, never without
            alg = CHECKSUMS[algorithm]
            self.ck_byte = alg.byte_index(n)
            self.ck = alg.compute


def _frame_reason(rx: _Rx, msg: Received, t: float) -> str | None:
    """Why a frame of a known ID must be discarded (format, DLC, checksum, counter), or None.
    Tracks the counter: the first frame and the first after a gap resynchronise."""
    if msg.is_extended_id != rx.extended or msg.is_fd != rx.fd or msg.is_remote_frame:
        return FORMAT
    data = msg.data
    if msg.dlc != rx.dlc or len(data) != rx.dlc:
        return DLC
    if rx.ck is not None and data[rx.ck_byte] != rx.ck(rx.frame_id, data):
        return CHECKSUM
    if rx.cnt_byte >= 0:
        fresh = t - rx.last_t <= rx.gap
        if fresh and data == rx.last_data:
            return DUPLICATE
        mask = rx.cnt_mask
        c = (data[rx.cnt_byte] >> rx.cnt_shift) & mask
        last = rx.last_counter
        in_sequence = last < 0 or not fresh or c == ((last + 1) & mask)
        rx.last_counter = c
        rx.last_t = t
        rx.last_data = data
        if not in_sequence:
            return COUNTER
    return None


class Codec:
    """Decode mapped frames into a RoleStore; encode the map's outputs into frames.

    ``bad_limit``: consecutive bad frames of one message after which ``faulted()`` is True.
    """

    def __init__(self, db: Database, signal_map: SignalMap, bad_limit: int = 5) -> None:
        if bad_limit < 1:
            raise ValueError("codec.bad_limit must be >= 1")
        self.db = db
        self.map = signal_map
        self.bad_limit = bad_limit
        self.store = RoleStore({r.name: r.timeout for r in signal_map.roles.values()})
        self.error_frames = 0
        self.unmapped = 0
        self._rx: dict[int, _Rx] = {}
        self._rx_by_name: dict[str, _Rx] = {}
        self._raw_rx: dict[int, _Rx] = {}
        self._faulted = 0                # input messages with bad_limit or more bad frames in a row
        for mname in signal_map.input_messages:
            self._add_rx(db.get_message_by_name(mname))
        self._tx: dict[str, _Tx] = {}
        self._raw_tx: dict[str, _Tx] = {}
        self._torque_tx = self._output_tx(TORQUE_OUTPUTS)
        self._status_tx = self._output_tx(STATUS_OUTPUTS)
        self._safety_tx = self._output_tx(SAFETY_OUTPUTS)
        self.ids = frozenset(self._rx)
        self.can_filters = [
            {"can_id": rx.frame_id, "can_mask": 0x1FFFFFFF if rx.extended else 0x7FF, "extended": rx.extended}
            for rx in self._rx.values()
        ]

    @property
    def has_torque_output(self) -> bool:
        return self._torque_tx is not None

    @property
    def has_status_output(self) -> bool:
        return self._status_tx is not None

    @property
    def has_safety_output(self) -> bool:
        return self._safety_tx is not None

    # ---- construction

    def _add_rx(self, msg: Message) -> None:
        index = self.store.index
        roles = tuple(
            _RxRole(index[r.name], r.name, tuple(_field(msg.get_signal_by_name(s), msg.length) for s in r.signals),
                    r.range[0] - 1e-9 * (1.0 + abs(r.range[0])), r.range[1] + 1e-9 * (1.0 + abs(r.range[1])),
                    r.scale, r.values, r.default, r.multiplexer_ids)
            for r in self.map.roles.values() if r.message == msg.name)
        rx = self._new_rx(msg, roles)
        self._rx[msg.frame_id] = rx
        self._rx_by_name[msg.name] = rx

    def _new_rx(self, msg: Message, roles: tuple[_RxRole, ...]) -> _Rx:
        spec = self.map.messages[msg.name]
        timeouts = [self.map.roles[r.name].timeout for r in roles]
        gap = spec.timeout if spec.timeout is not None else min(timeouts, default=math.inf)
        rx = _Rx(msg, roles, gap, spec.multiplexer, spec.multiplexer_ids)
        if spec.checksum_algorithm is not None:
            alg = CHECKSUMS[spec.checksum_algorithm]
            rx.ck_byte = alg.byte_index(msg.length)
            rx.ck = alg.compute
        if spec.counter:
            c = msg.get_signal_by_name(spec.counter)
            if c.byte_order == "little_endian":
                rx.cnt_byte, rx.cnt_shift = divmod(c.start, 8)
            else:
                rx.cnt_byte, msb = divmod(c.start, 8)
                rx.cnt_shift = msb - c.length + 1
            rx.cnt_mask = (1 << c.length) - 1
        return rx

    def _output_tx(self, group: tuple[str, ...]) -> _Tx | None:
        outs = [self.map.outputs[name] for name in group if name in self.map.outputs]
        if not outs:
            return None
        name = outs[0].message
        msg = self.db.get_message_by_name(name)
        spec = self.map.messages[name]
        fields = [_TxField(o.name, _field(msg.get_signal_by_name(o.signal), msg.length), o.range[0], o.range[1],
                           1.0 / o.scale) for o in outs]
        tx = _Tx(msg, spec.counter, spec.checksum_algorithm, group, fields, spec.constants, {})
        self._tx[name] = tx
        return tx

    def _raw_plan(self, name: str) -> _Tx:
        """Every signal of ``name`` but counter and checksum; for a multiplexed message, the
        signals outside pages, with a plan per page in ``pages`` (sharing this one's counter)."""
        tx = self._raw_tx.get(name)
        if tx is None:
            spec = self.map.messages.get(name)
            if spec is None:
                raise KeyError(f"message {name!r} is not in the signal map {self.map.name!r}")
            msg = self.db.get_message_by_name(name)
            sigs = [s for s in msg.signals if s.name not in (spec.counter, spec.checksum)]
            tx = self._signals_tx(msg, spec, [s for s in sigs if s.multiplexer_ids is None])
            if spec.multiplexer is not None:
                tx.multiplexer = spec.multiplexer
                tx.defaults[spec.multiplexer] = spec.constants.get(spec.multiplexer, min(spec.multiplexer_ids))
                tx.pages = {page: self._signals_tx(msg, spec, [s for s in sigs if s.multiplexer_ids is None
                                                                or page in s.multiplexer_ids])
                            for page in spec.multiplexer_ids}
                for page, page_tx in tx.pages.items():
                    page_tx.defaults[spec.multiplexer] = page
            self._raw_tx[name] = tx
        return tx

    @staticmethod
    def _signals_tx(msg: Message, spec: MessageSpec, sigs: Sequence[Signal]) -> _Tx:
        fields = [_TxField(s.name, _field(s, msg.length), *raw_range(s), 1.0) for s in sigs]
        defaults = {s.name: spec.constants.get(s.name, 0.0) for s in sigs}
        return _Tx(msg, spec.counter, spec.checksum_algorithm, [s.name for s in sigs], fields,
                   {}, defaults)

    # ---- decode

    def decode(self, msg: Received, t: float) -> DecodeResult:
        """Check and decode one received frame into the store at time ``t`` (seconds)."""
        if msg.is_error_frame:
            self.error_frames += 1
            return _ERROR_RESULT
        rx = self._rx.get(msg.arbitration_id)
        if rx is None:
            self.unmapped += 1
            return _UNMAPPED_RESULT
        reason = _frame_reason(rx, msg, t)
        if reason is not None:
            if reason is DUPLICATE:
                rx.rejected[DUPLICATE] += 1
                return rx.results[DUPLICATE]
            return self._bad_frame(rx, reason)
        store = self.store
        bad = rx.decode_roles(msg.data, store.values, store.times, t, rx.reject)
        if bad is MULTIPLEXER:
            return self._bad_frame(rx, bad)
        rx.accepted += 1                 # (a value out of range: a well-formed frame; its role goes stale)
        if rx.consecutive_bad:
            if rx.consecutive_bad >= self.bad_limit:
                self._faulted -= 1
            rx.consecutive_bad = 0
        return rx.clean if bad is None else rx.results[bad]

    def _bad_frame(self, rx: _Rx, reason: str) -> DecodeResult:
        """A mapped message's bad frame: the ``bad_limit``-th in a row faults the message."""
        if rx.consecutive_bad + 1 == self.bad_limit:
            self._faulted += 1
        return self._reject(rx, reason)

    @staticmethod
    def _reject(rx: _Rx, reason: str) -> DecodeResult:
        rx.rejected[reason] += 1
        rx.consecutive_bad += 1
        return rx.results[reason]

    def decode_signals(self, msg: Received, t: float) -> tuple[DecodeResult, dict | None]:
        """Any message of the map (an output too: what an EPS or emulator receives) with the
        same frame checks, its own counter tracking, and cantools' decode to DBC units."""
        if msg.is_error_frame:
            return _ERROR_RESULT, None
        rx = self._raw_rx.get(msg.arbitration_id)
        if rx is None:
            name = next((m.name for m in self.map.messages.values() if m.frame_id == msg.arbitration_id), None)
            if name is None:
                return _UNMAPPED_RESULT, None
            rx = self._raw_rx[msg.arbitration_id] = self._new_rx(self.db.get_message_by_name(name), ())
        reason = _frame_reason(rx, msg, t)
        if reason is None:
            reason = rx.decode_roles(msg.data, (), (), t, None)  # no roles: the multiplexer check only
        if reason is not None:
            return self._reject(rx, reason), None
        rx.accepted += 1
        rx.consecutive_bad = 0
        values = self.db.get_message_by_name(rx.name).decode(bytes(msg.data), decode_choices=False, scaling=True,
                                                                allow_excess=False)
        return rx.results[None], cast(dict, values)     # a message without containers: a dict

    # ---- encode

    def encode_torque(self, torque_nm: float, active: bool, t: float | None = None) -> Encoded | None:
        """The torque request frame (pinion torque in N m, ISO sign: + to the left); None if
        the map has no torque output.  ``t``: the frame's timestamp."""
        tx = self._torque_tx
        if tx is None:
            return None
        le, be, clamped = tx.encode_fields(torque_nm, 1 if active else 0)
        return self._finish(tx, le, be, clamped, t)

    def encode_status(self, state: int, faults: int, bank_angle: float, side_slip: float,
                      curvature_est: float, t: float | None = None) -> Encoded | None:
        """The status frame (angles in rad, curvature in 1/m); None if the map has no status
        output.  Fields the map does not bind are left out."""
        tx = self._status_tx
        if tx is None:
            return None
        le, be, clamped = tx.encode_fields(state, faults, bank_angle, side_slip, curvature_est)
        return self._finish(tx, le, be, clamped, t)

    def encode_safety(self, limits: int, override: bool, rejected_frames: int, late_ticks: int,
                      t: float | None = None) -> Encoded | None:
        """The safety report frame; None if the map has none.  Fields the map does not bind are left out."""
        tx = self._safety_tx
        if tx is None:
            return None
        le, be, clamped = tx.encode_fields(limits, 1 if override else 0, rejected_frames, late_ticks)
        return self._finish(tx, le, be, clamped, t)

    def encode_signals(self, message: str, values: Mapping[str, float], t: float | None = None,
                       counter: int | None = None) -> Encoded:
        """Any message of the map from DBC-unit signal values (for emulators, fault injection
        and tests): missing signals take the map's constants or 0; the counter is the
        message's next (or ``counter``) and the checksum is computed.  Values are clamped to
        what the bits hold only, so an out-of-range value can be sent on purpose.  A
        multiplexed message sends the page its multiplexer value selects (default: the map's
        constant or the lowest page); a value that is no page of the DBC sends the signals
        outside pages only, as a fault to inject."""
        lead = tx = self._raw_plan(message)
        if lead.multiplexer is not None:
            page: Any = values.get(lead.multiplexer, lead.defaults[lead.multiplexer])   # a page number, as sent
            tx = lead.pages.get(page, lead)
            tx.counter = lead.counter
        for name in values:
            if name not in tx.defaults:
                raise KeyError(f"{message}.{name}: not a signal to set (counter and checksum are automatic"
                               f"{'; or not in this page' if lead.multiplexer else ''})")
        if counter is not None and tx.cnt is not None:
            tx.counter = counter & tx.cnt.mask
        le, be, clamped = tx.encode_fields(*[values.get(p, tx.defaults[p]) for p in tx.params])
        encoded = self._finish(tx, le, be, clamped, t)
        lead.counter = tx.counter
        return encoded

    def set_tx_counter(self, message: str, value: int) -> None:
        """The counter the next output frame of ``message`` carries."""
        tx = self._tx.get(message)
        if tx is None or tx.cnt is None:
            raise KeyError(f"{message!r} is not an output message with a counter")
        tx.counter = value & tx.cnt.mask

    @staticmethod
    def _finish(tx: _Tx, le: int, be: int, clamped: tuple[str, ...], t: float | None) -> Encoded:
        cnt = tx.cnt
        if cnt is not None:
            c = tx.counter
            tx.counter = (c + 1) & cnt.mask
            if cnt.big_endian:
                be |= c << cnt.shift
            else:
                le |= c << cnt.shift
        n = tx.dlc
        if be:
            le |= int.from_bytes(be.to_bytes(n, "big"), "little")
        data = bytearray(le.to_bytes(n, "little"))
        if tx.ck is not None:
            data[tx.ck_byte] = tx.ck(tx.frame_id, data)
        frame = can.Message(timestamp=0.0 if t is None else t, arbitration_id=tx.frame_id,
                            is_extended_id=tx.extended, is_fd=tx.fd, dlc=n, data=data, check=False)
        return Encoded(frame, clamped)

    # ---- supervision

    def stats(self, message: str) -> MessageStats:
        rx = self._rx_by_name[message]
        return MessageStats(rx.accepted, dict(rx.rejected), dict(rx.value_rejects), rx.consecutive_bad)

    def consecutive_bad(self, message: str) -> int:
        return self._rx_by_name[message].consecutive_bad

    def faulted(self, message: str) -> bool:
        """True while the last ``bad_limit`` or more frames of ``message`` were all bad."""
        return self._rx_by_name[message].consecutive_bad >= self.bad_limit

    def rejected_total(self) -> int:
        """Received frames of mapped messages discarded so far (duplicates not counted: they are no fault)."""
        return sum(n for rx in self._rx.values() for reason, n in rx.rejected.items() if reason is not DUPLICATE)

    def faulted_messages(self) -> tuple[str, ...]:
        if not self._faulted:            # every tick: the common answer without a look at each message
            return ()
        return tuple(rx.name for rx in self._rx.values() if rx.consecutive_bad >= self.bad_limit)

    def reset(self) -> None:
        """Forget received values, counters, statistics and transmit counters."""
        self.store.reset()
        self.error_frames = 0
        self.unmapped = 0
        self._faulted = 0
        for rx in (*self._rx.values(), *self._raw_rx.values()):
            rx.reset()
        for tx in (*self._tx.values(), *self._raw_tx.values()):
            tx.counter = 0


_ERROR_RESULT = DecodeResult(False, ERROR_FRAME, None)
_UNMAPPED_RESULT = DecodeResult(False, UNMAPPED, None)
