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

Channels: candump's interface name; for python-can's formats ``str(msg.channel)`` (a
BLF's or ASC's channel numbers as python-can reads them: ASC channel 1 is ``"0"``).
"""

from __future__ import annotations

import gzip
import io
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import NamedTuple

import can
from can.io.player import MESSAGE_READERS

__all__ = ["CANDUMP", "Frame", "Log", "LogError", "formats"]

CANDUMP = ".log"
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
_CHUNK = 1 << 20           # characters read at a time (progress is reported per chunk)
_HEX = frozenset("0123456789abcdefABCDEF")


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
    and ID).  ``progress(n)``: called with the characters read since its last call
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

    def _text(self) -> io.TextIOBase:
        if self.path.suffix.lower() == ".gz":
            return gzip.open(self.path, "rt", encoding="ascii", errors="replace", newline="")
        return open(self.path, encoding="ascii", errors="replace", newline="")

    def _lines(self, f: io.TextIOBase) -> Iterator[list[str]]:
        """Lines in chunks: the progress callback is called once a chunk."""
        progress = self.progress
        rest = ""
        while chunk := f.read(_CHUNK):
            lines = (rest + chunk).split("\n")
            rest = lines.pop()
            yield lines
            if progress is not None:
                progress(len(chunk))
        if rest:
            yield [rest]

    def _candump(self) -> Iterator[Frame]:
        channels, ids = self.channels, self.ids
        fromhex, new = bytes.fromhex, tuple.__new__
        idents: dict[str, tuple[int, bool, bool]] = {}  # ID text -> (arbitration_id, extended, error)
        counts = self.per_channel
        chan_now, chan_n = None, 0      # frames of the current channel not yet added to counts
        first_tok = last_tok = None     # timestamp text of the first and last frame
        first_no = last_no = base = 0   # their line numbers; lines before the current chunk
        try:
            with self._text() as f:
                for lines in self._lines(f):
                    for lineno, line in enumerate(lines, base + 1):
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
                        last_tok, last_no = ts_tok, lineno
                        if first_tok is None:
                            first_tok, first_no = ts_tok, lineno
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
                    base += len(lines)
        finally:
            if chan_now is not None:
                counts[chan_now] = counts.get(chan_now, 0) + chan_n
            self.frames = sum(counts.values())
        if first_tok is not None:
            self.first = self._timestamp(first_tok, first_no, first_tok)
            self.last = self._timestamp(last_tok, last_no, last_tok)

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
