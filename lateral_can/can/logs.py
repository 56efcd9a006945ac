"""CAN logs as a stream of frames: candump -L text by our own parser, the rest through can.LogReader.

The format is chosen by the file's extension (a trailing ``.gz`` is looked through):
``.log`` is candump ``-L`` text (can-utils' log format), read here; ``.asc``, ``.blf``,
``.csv``, ``.db``, ``.trc`` and ``.mf4`` (with python-can's ``mf4`` extra) are read by
python-can's ``can.LogReader``.  Every frame comes out as a ``Frame``, whose field names
are ``can.Message``'s, so the codec decodes it as it decodes a frame from the bus.

candump ``-L`` lines (can-utils ``lib.c``)::

    (1436227502.207219) can0 0B4#0000000061016684     classic, 3-digit standard ID
    (1436227502.207219) can0 18DAF110#0210C0          classic, 8-digit extended ID
    (1436227502.207219) can0 123#DE.AD.BE.EF          '.' between bytes is allowed
    (1436227502.207219) can0 123#R  or  123#R4        remote frame, optional DLC
    (1436227502.207219) can0 123#1122334455667788_C   classic with a raw DLC 9..15 (read as 8 bytes)
    (1436227502.207219) can0 123##1DEADBEEF           CAN FD: a flags digit (1 BRS, 2 ESI), then data
    (1436227502.207219) can0 20000040#0000000000000000 error frame: CAN_ERR_FLAG in the ID

An optional trailing ``R`` / ``T`` (receive / transmit) is accepted.  Blank lines are
skipped; any other line that is not one of these (CAN XL, a bad ID, a length no CAN
frame has, odd hex) raises ``LogError`` naming the file and line.  With an ID filter
(``ids``) the frames outside it are counted but only their shape and ID are checked:
their timestamps and data are not parsed (that is what makes a full-bus log cheap).
Error frames always pass the filter.  python-can's own ``.log`` reader is not used: it
takes an error frame without the 0x80 flag for a data frame (ECOSYSTEM.md) and it is
several times slower.

Two paths, one result.  A block (about a megabyte of whole lines) of nothing but classic
data frames in candump -L's own spacing and time form goes through numpy: the positions of
every newline, space and '#' give each line's fields, every line's shape and ID are
checked at once, and only the kept lines become frames (2.6x faster than line by line on a
full-bus log filtered to a map's IDs).  Any other block (a blank line, FD, remote, '.'
between bytes, CR-LF, R/T, anything wrong) is read line by line, which names the line
that is wrong.  tests/test_logs.py checks on random logs, filtered or not, in blocks of any
size, that both give the same frames, counts and errors.

Channels: candump's interface name; for python-can's formats ``str(msg.channel)`` (a
BLF's or ASC's channel numbers as python-can reads them: ASC channel 1 is ``"0"``).
"""

from __future__ import annotations

import gzip
import io
from collections.abc import Callable, Collection, Iterator
from itertools import repeat
from pathlib import Path
from typing import NamedTuple

import can
import numpy as np
from can.io.player import MESSAGE_READERS

__all__ = ["CANDUMP", "Frame", "Log", "LogError", "formats"]

CANDUMP = ".log"
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
_CHUNK = 1 << 20           # bytes read at a time (progress is reported per chunk)
_HEX = frozenset("0123456789abcdefABCDEF")
_OTHER_SPACE = (b"\t", b"\r", b"\v", b"\f", b"\x1c", b"\x1d", b"\x1e", b"\x1f")  # str.split's, not ' ' '\n'
_HEXVAL = np.full(256, 16, np.uint8)     # a character's hex digit value, 16 for no digit
_HEXVAL[np.frombuffer(b"0123456789", np.uint8)] = np.arange(10)
_HEXVAL[np.frombuffer(b"abcdef", np.uint8)] = _HEXVAL[np.frombuffer(b"ABCDEF", np.uint8)] = np.arange(10, 16)
_BACK8 = np.arange(8, 0, -1)             # the 8 characters before a position
_AHEAD16 = np.arange(16)                 # a classic frame's 16 hex digits after one


class LogError(ValueError):
    """A log that cannot be read: the message names the file (and line)."""


class Frame(NamedTuple):
    """One logged frame; the field names are can.Message's (the codec reads either)."""

    timestamp: float
    arbitration_id: int
    is_extended_id: bool
    is_fd: bool
    dlc: int
    data: bytes
    channel: str
    is_remote_frame: bool = False
    is_error_frame: bool = False
    bitrate_switch: bool = False
    error_state_indicator: bool = False


def _seconds(a: np.ndarray, first: np.ndarray, close: np.ndarray) -> list[float]:
    """Timestamps ``(I.FFFFFF)`` (candump -L's form; text from ``first`` to the ``)`` at ``close``)
    as N / 1e6 with N = IFFFFFF exact in int64 (below 2**53): the correctly rounded quotient
    of two exact doubles, so the float float() gives.  NaN for any other form (float() reads those)."""
    point = close - 7
    width = point - first
    ok = (a[point] == 46) & (width >= 1) & (width <= 10)
    n = np.zeros(len(close), np.int64)
    for k in range(1, 17):            # the digit k places left of ')', skipping the point
        digit = a[np.maximum(close - k - (k > 6), 0)].astype(np.int64) - 48
        if k > 6:                     # an integer digit, if the number has k - 6 of them
            digit = np.where(width >= k - 6, digit, 0)
        ok &= (digit >= 0) & (digit <= 9)
        n += digit * 10 ** (k - 1)
    return np.where(ok & (n < 2 ** 53), n / 1e6, np.nan).tolist()


def formats() -> tuple[str, ...]:
    """The extensions read: candump -L and every reader python-can has (with its plugins)."""
    return tuple(sorted({CANDUMP, *MESSAGE_READERS}))


def _suffix(path: Path) -> str:
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes.pop()
    return suffixes[-1] if suffixes else ""


class Log:
    """A log file, read lazily: ``for frame in log`` streams its frames in file order.

    ``channels``: keep frames of these channels only (None: all); ``ids``: keep frames of
    these arbitration IDs only (None: all; error frames always).  After iterating:
    ``frames`` (every frame in the file), ``per_channel`` (frames per channel),
    ``first`` / ``last`` (timestamps of the first and last frame in the file, any channel
    and ID).  ``progress(n)``: called with the bytes read (of the text, a .gz decompressed) since its last call
    (candump only; python-can's readers do not tell).
    """

    def __init__(self, path: str | Path, channels: Collection[str] | None = None,
                 ids: Collection[int] | None = None, progress: Callable[[int], None] | None = None) -> None:
        self.path = Path(path)
        self.format = _suffix(self.path)
        if self.format not in formats():
            raise LogError(f"{self.path}: unknown log format {self.format or '(no extension)'!r}; "
                           f"known: {', '.join(formats())} (optionally .gz)")
        if not self.path.is_file():
            raise LogError(f"{self.path}: no such file")
        if self.format == ".mf4":
            try:
                import asammdf  # noqa: F401
            except ImportError:
                raise LogError(f"{self.path}: .mf4 needs asammdf: pip install 'python-can[mf4]'") from None
        self.channels = frozenset(channels) if channels else None
        self.ids = frozenset(ids) if ids is not None else None
        self._id_array = np.array(sorted(self.ids or ()), np.int64)
        self.progress = progress
        self.frames = 0
        self.per_channel: dict[str, int] = {}
        self.first = self.last = float("nan")

    @property
    def size(self) -> int:
        return self.path.stat().st_size

    def __iter__(self) -> Iterator[Frame]:
        self.frames = 0
        self.per_channel = {}
        return self._candump() if self.format == CANDUMP else self._python_can()

    def check_channels(self) -> None:
        """After iterating: every requested channel was in the log, else LogError listing those it has."""
        if self.channels is None:
            return
        missing = sorted(self.channels - set(self.per_channel))
        if missing:
            have = ", ".join(sorted(self.per_channel)) or "no frames"
            raise LogError(f"{self.path}: channel {', '.join(missing)} not in the log; it has {have}")

    # ---- candump -L

    def _binary(self) -> io.BufferedIOBase:
        return gzip.open(self.path, "rb") if self.path.suffix.lower() == ".gz" else open(self.path, "rb")

    def _blocks(self, f: io.BufferedIOBase) -> Iterator[bytes]:
        """Whole lines, about _CHUNK bytes at a time (the last block may lack its newline); the
        progress callback is called once a chunk."""
        progress = self.progress
        rest = b""
        while chunk := f.read(_CHUNK):
            cut = chunk.rfind(b"\n") + 1
            if cut:
                yield rest + chunk[:cut]
                rest = chunk[cut:]
            else:
                rest += chunk
            if progress is not None:
                progress(len(chunk))
        if rest:
            yield rest

    def _candump(self) -> Iterator[Frame]:
        self._idents: dict[str, tuple[int, bool, bool]] = {}  # ID text -> (arbitration_id, extended, error)
        self._names: list[bytes] = []   # the channels seen, in order (the fast path's channel numbers)
        self._keys = np.zeros(0, np.uint64)            # the fast path's IDs met: key -> (id, extended, error)
        self._key_ids = [np.zeros(0, np.int64), np.zeros(0, bool), np.zeros(0, bool)]
        self._first = self._last = None  # (timestamp text, line number) of the first and last frame
        base = 0                         # lines before the current block
        try:
            with self._binary() as f:
                for block in self._blocks(f):
                    fast = self._fast(block, base)
                    yield from self._slow(block, base) if fast is None else fast
                    base += block.count(b"\n") + (not block.endswith(b"\n"))
        finally:
            self.frames = sum(self.per_channel.values())
        if self._first is not None:
            self.first = self._timestamp(*self._first, self._first[0])
            self.last = self._timestamp(*self._last, self._last[0])

    def _fast(self, block: bytes, base: int) -> Iterator[Frame] | None:
        """A block of classic data frames in candump -L's own form, ``(I.FFFFFF) chan ID#HEX``,
        checked and filtered with numpy (the shape of every line, every ID; the kept lines'
        time and data in full): the frames the line parser gives for it.  None for anything
        else (a blank line, FD, remote, '.' between bytes, CR-LF, R/T, an error): the line
        parser then reads the block (and names the line that is wrong)."""
        if not block.endswith(b"\n") or any(c in block for c in _OTHER_SPACE):
            return None
        a = np.frombuffer(block, np.uint8)
        nl = np.flatnonzero(a == 10)
        hs = np.flatnonzero(a == 35)
        sp = np.flatnonzero(a == 32)
        n = len(nl)
        if len(hs) != n or len(sp) != 2 * n:
            return None
        start = np.concatenate(([0], nl[:-1] + 1))
        s1, s2 = sp[0::2], sp[1::2]
        # sorted positions: line i holds the i-th '(' ... ')' ' ' ... ' ' ID '#' ... '\n' iff these hold
        idl = hs - s2 - 1
        if not (np.all(a[start] == 40) and np.all(a[s1 - 1] == 41) and np.all(s1 - start >= 3)
                and np.all(s2 > s1 + 1) and np.all((idl == 3) | (idl == 8)) and np.all(hs < nl)):
            return None
        ids = self._ids_before(np.ascontiguousarray(a[hs[:, None] - _BACK8]).view("<u8")[:, 0])
        if ids is None:
            return None
        ident, extended, error = ids
        chan = self._channel_numbers(block, a, s1, s2)
        names = [c.decode("ascii", "replace") for c in self._names]
        keep = np.ones(n, bool) if self.ids is None else np.isin(ident, self._id_array) | error
        if self.channels is not None:
            keep &= np.array([c in self.channels for c in names])[chan]
        kept = np.flatnonzero(keep)
        data_at, data_end = hs[kept] + 1, nl[kept]
        size = data_end - data_at
        nibbles = _HEXVAL[a[np.minimum(data_at[:, None] + _AHEAD16, len(a) - 1)]]
        if not (np.all((size % 2 == 0) & (size <= 16)) and np.all((nibbles < 16) | (_AHEAD16 >= size[:, None]))):
            return None
        payload = (nibbles[:, 0::2] << 4 | nibbles[:, 1::2]).tobytes()     # 8 bytes a kept line
        times = _seconds(a, start[kept] + 1, s1[kept] - 1)
        for j in np.flatnonzero(np.isnan(times)).tolist():     # another form of number: float() reads it
            i = int(kept[j])
            try:
                times[j] = float(block[start[i] + 1:s1[i] - 1])
            except ValueError:
                return None
        counts = self.per_channel
        for j, k in enumerate(np.bincount(chan, minlength=len(names)).tolist()):
            if k:
                counts[names[j]] = counts.get(names[j], 0) + k
        if self._first is None:
            self._first = (block[:s1[0]].decode("ascii", "replace"), base + 1)
        self._last = (block[start[-1]:s1[-1]].decode("ascii", "replace"), base + n)
        dlc = size // 2
        row = np.arange(0, 8 * len(kept), 8)
        data = map(payload.__getitem__, map(slice, row.tolist(), (row + dlc).tolist()))
        no = repeat(False)
        return map(tuple.__new__, repeat(Frame), zip(
            times, ident[kept].tolist(), extended[kept].tolist(), no, dlc.tolist(), data,
            np.array(names, object)[chan[kept]].tolist(), no, error[kept].tolist(), no, no))

    def _ids_before(self, key: np.ndarray) -> tuple[np.ndarray, ...] | None:
        """Each line's (arbitration_id, extended, error) from the 8 characters before its '#'
        (``key``, as one number: the channel's tail, a space and a standard ID, or an extended
        ID), looked up in the IDs met so far; a new one is checked by the line parser's rules.
        None where one breaks them."""
        at = np.minimum(np.searchsorted(self._keys, key), len(self._keys) - 1)
        new = np.flatnonzero(self._keys[at] != key) if len(self._keys) else np.arange(len(key))
        if new.size:
            fresh = np.unique(key[new])
            rows = []
            for k in fresh.tolist():
                text = k.to_bytes(8, "little").decode("ascii", "replace")
                try:                # the line parser names the line when it reads the block again
                    rows.append(self._ident(text[5:] if text[4] == " " else text, 0, ""))
                except LogError:
                    return None
            keys = np.concatenate((self._keys, fresh))
            order = np.argsort(keys)
            self._keys = keys[order]
            self._key_ids = [np.concatenate((old, np.array(column, old.dtype)))[order]
                             for old, column in zip(self._key_ids, zip(*rows))]
            at = np.searchsorted(self._keys, key)
        return tuple(column[at] for column in self._key_ids)

    def _channel_numbers(self, block: bytes, a: np.ndarray, s1: np.ndarray, s2: np.ndarray) -> np.ndarray:
        """Each line's channel as its index in self._names (new channels appended)."""
        number = np.full(len(s1), -1)
        length = s2 - s1 - 1
        j = 0
        while True:
            while j < len(self._names):
                name = self._names[j]
                match = length == len(name)
                for k, c in enumerate(name):
                    match &= a[np.minimum(s1 + 1 + k, len(a) - 1)] == c
                number[match] = j
                j += 1
            unknown = np.flatnonzero(number < 0)
            if not unknown.size:
                return number
            i = int(unknown[0])
            self._names.append(block[s1[i] + 1:s2[i]])

    def _slow(self, block: bytes, base: int) -> Iterator[Frame]:
        """The block line by line: every form candump -L writes, and an error naming the line."""
        channels, ids, idents = self.channels, self.ids, self._idents
        fromhex, new = bytes.fromhex, tuple.__new__
        counts = self.per_channel
        chan_now, chan_n = None, 0      # frames of the current channel not yet added to counts
        try:
            for lineno, line in enumerate(block.decode("ascii", "replace").split("\n"), base + 1):
                parts = line.split()
                if len(parts) != 3:
                    if not parts:
                        continue
                    if len(parts) != 4 or parts[3] not in ("R", "T"):
                        raise self._error(lineno, line, "expected '(timestamp) interface ID#DATA'")
                    parts = parts[:3]
                ts_tok, chan, frame = parts
                if chan != chan_now:
                    if chan_now is not None:
                        counts[chan_now] = counts.get(chan_now, 0) + chan_n
                    chan_now, chan_n = chan, 0
                chan_n += 1
                self._last = (ts_tok, lineno)
                if self._first is None:
                    self._first = self._last
                ident, sep, payload = frame.partition("#")
                if not sep:
                    raise self._error(lineno, line, "no '#' between ID and data")
                known = idents.get(ident)
                if known is None:
                    known = idents[ident] = self._ident(ident, lineno, line)
                if channels is not None and chan not in channels:
                    continue
                if ids is not None and known[0] not in ids and not known[2]:
                    continue
                try:                            # the common case: a classic data frame
                    data = fromhex(payload)
                    t = float(ts_tok[1:-1])
                except ValueError:
                    data = None
                if data is not None and len(data) <= 8 and ts_tok[0] == "(" and ts_tok[-1] == ")":
                    yield new(Frame, (t, known[0], known[1], False, len(data), data, chan, False, known[2],
                                      False, False))
                else:
                    yield self._frame(ts_tok, known, payload, chan, lineno, line)
        finally:
            if chan_now is not None:
                counts[chan_now] = counts.get(chan_now, 0) + chan_n

    def _error(self, lineno: int, line: str, text: str) -> LogError:
        return LogError(f"{self.path}:{lineno}: {text}: {line.strip()[:80]!r}")

    def _timestamp(self, tok: str, lineno: int, line: str) -> float:
        if len(tok) < 3 or tok[0] != "(" or tok[-1] != ")":
            raise self._error(lineno, line, "timestamp must be '(seconds)'")
        try:
            return float(tok[1:-1])
        except ValueError:
            raise self._error(lineno, line, "timestamp is not a number") from None

    def _ident(self, ident: str, lineno: int, line: str) -> tuple[int, bool, bool]:
        if len(ident) not in (3, 8) or not _HEX.issuperset(ident):
            raise self._error(lineno, line, "the ID must be 3 (standard) or 8 (extended) hex digits")
        value = int(ident, 16)
        if len(ident) == 3:
            if value > 0x7FF:
                raise self._error(lineno, line, f"standard ID 0x{value:X} above 0x7FF")
            return value, False, False
        if value & ~(CAN_EFF_MASK | CAN_ERR_FLAG):
            raise self._error(lineno, line, "flags other than the error flag 0x20000000 in an extended ID")
        return value & CAN_EFF_MASK, True, bool(value & CAN_ERR_FLAG)

    def _frame(self, ts_tok: str, known: tuple[int, bool, bool], payload: str, chan: str, lineno: int,
               line: str) -> Frame:
        """Every other line: CAN FD, remote, '.'-separated, a raw DLC, or an error to name."""
        t = self._timestamp(ts_tok, lineno, line)
        arbitration_id, extended, error = known
        if payload[:1] == "#":                                    # CAN FD
            flags = payload[1:2]
            if not flags or flags not in _HEX:
                raise self._error(lineno, line, "CAN FD needs a flags digit 0-F after '##'")
            data = self._hex(payload[2:], lineno, line)
            if len(data) not in FD_LENGTHS:
                raise self._error(lineno, line, f"{len(data)} bytes is no CAN FD length")
            bits = int(flags, 16)
            return Frame(t, arbitration_id, extended, True, len(data), data, chan, False, error,
                         bool(bits & 1), bool(bits & 2))
        if payload[:1] in ("R", "r"):                             # remote frame, optional DLC digit
            rest = payload[1:]
            if rest and (len(rest) != 1 or rest not in "012345678"):
                raise self._error(lineno, line, "a remote frame takes one DLC digit 0-8 after 'R'")
            return Frame(t, arbitration_id, extended, False, int(rest or 0), b"", chan, True, error)
        body, underscore, raw_dlc = payload.partition("_")
        data = self._hex(body, lineno, line)
        if len(data) > 8:
            raise self._error(lineno, line, f"{len(data)} data bytes in a classic frame (use '##' for CAN FD)")
        if underscore and not (len(data) == 8 and len(raw_dlc) == 1 and raw_dlc in "9ABCDEFabcdef"):
            raise self._error(lineno, line, "'_DLC' (9-F) only after 8 data bytes")
        return Frame(t, arbitration_id, extended, False, len(data), data, chan, False, error)

    def _hex(self, text: str, lineno: int, line: str) -> bytes:
        if ":" in text:
            raise self._error(lineno, line, "CAN XL frames are not supported")
        text = text.replace(".", "")
        if len(text) % 2 or not _HEX.issuperset(text):
            raise self._error(lineno, line, "data must be pairs of hex digits")
        return bytes.fromhex(text)

    # ---- python-can's readers

    def _python_can(self) -> Iterator[Frame]:
        channels, ids = self.channels, self.ids
        counts = self.per_channel
        first = last = float("nan")
        try:
            reader = can.LogReader(self.path)
        except Exception as exc:  # the reader's own parse of the header: name the file, no traceback
            raise LogError(f"{self.path}: cannot open as {self.format}: {exc}") from None
        try:
            with reader:
                it = iter(reader)
                while True:
                    try:
                        msg = next(it)
                    except StopIteration:
                        break
                    except Exception as exc:  # a corrupt record: python-can gives no line number
                        raise LogError(f"{self.path}: cannot read frame {self.frames + 1} as {self.format}: "
                                       f"{exc}") from None
                    self.frames += 1
                    chan = "" if msg.channel is None else str(msg.channel)
                    counts[chan] = counts.get(chan, 0) + 1
                    last = msg.timestamp
                    if first != first:
                        first = last
                    if channels is not None and chan not in channels:
                        continue
                    if ids is not None and msg.arbitration_id not in ids and not msg.is_error_frame:
                        continue
                    yield Frame(msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.dlc,
                                bytes(msg.data), chan, msg.is_remote_frame, msg.is_error_frame,
                                msg.bitrate_switch, msg.error_state_indicator)
        finally:
            self.first, self.last = first, last
