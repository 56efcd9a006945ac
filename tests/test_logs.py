"""Reading CAN logs (lateral_can.can.logs): the candump -L parser line by line, its errors with
file and line, the filters, and python-can's formats written and read back."""

from __future__ import annotations

import gzip
import re
from pathlib import Path
from unittest import mock

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lateral_can.can import logs
from lateral_can.can.logs import Frame, Log, LogError, formats

REPO = Path(__file__).resolve().parents[1]
FORD = REPO.parent / "shared" / "data" / "ford_fusion"


def write(tmp_path: Path, text: str, name: str = "x.log") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def frames(path: Path, **kw) -> list[Frame]:
    return list(Log(path, **kw))


@pytest.mark.parametrize("line,expected", [
    ("(1436227502.207219) can0 0B4#0000000061016684",
     Frame(1436227502.207219, 0x0B4, False, False, 8, bytes.fromhex("0000000061016684"), "can0")),
    ("(0.5) vcan1 18DAF110#0210C0",
     Frame(0.5, 0x18DAF110, True, False, 3, b"\x02\x10\xc0", "vcan1")),
    ("(1.000001) can0 123#", Frame(1.000001, 0x123, False, False, 0, b"", "can0")),
    ("(1.0) can0 123#de.ad.BE.ef", Frame(1.0, 0x123, False, False, 4, b"\xde\xad\xbe\xef", "can0")),
    ("(1.0) can0 123#R", Frame(1.0, 0x123, False, False, 0, b"", "can0", is_remote_frame=True)),
    ("(1.0) can0 00000123#R4", Frame(1.0, 0x123, True, False, 4, b"", "can0", is_remote_frame=True)),
    ("(1.0) can0 123#1122334455667788_C", Frame(1.0, 0x123, False, False, 8, bytes.fromhex("1122334455667788"),
                                                "can0")),
    ("(1.0) can1 123##1DEADBEEF", Frame(1.0, 0x123, False, True, 4, b"\xde\xad\xbe\xef", "can1",
                                        bitrate_switch=True)),
    ("(1.0) can1 1FFFFFFF##3" + "AA" * 64, Frame(1.0, 0x1FFFFFFF, True, True, 64, b"\xaa" * 64, "can1",
                                                 bitrate_switch=True, error_state_indicator=True)),
    ("(1.0) can1 7FF##0", Frame(1.0, 0x7FF, False, True, 0, b"", "can1")),
    ("(2.0) can0 20000040#0000000000000000",      # bus-off (linux/can/error.h CAN_ERR_BUSOFF)
     Frame(2.0, 0x40, True, False, 8, bytes(8), "can0", is_error_frame=True)),
    ("(1.0) can0 123#00 T", Frame(1.0, 0x123, False, False, 1, b"\x00", "can0")),
    ("  (1.0)   can0   123#0102  ", Frame(1.0, 0x123, False, False, 2, b"\x01\x02", "can0")),
])
def test_candump_lines_parse_exactly(tmp_path, line, expected):
    got = frames(write(tmp_path, line + "\n"))
    assert got == [expected]
    assert type(got[0].timestamp) is float and type(got[0].data) is bytes


@pytest.mark.parametrize("line,why", [
    ("1.0 can0 123#00", "timestamp must be '(seconds)'"),
    ("(1.0x) can0 123#00", "timestamp is not a number"),
    ("(1.0) can0 123 00", "expected '(timestamp) interface ID#DATA'"),
    ("(1.0) can0", "expected '(timestamp) interface ID#DATA'"),
    ("(1.0) can0 12300", "no '#' between ID and data"),
    ("(1.0) can0 12#00", "the ID must be 3 (standard) or 8 (extended) hex digits"),
    ("(1.0) can0 12G#00", "the ID must be 3 (standard) or 8 (extended) hex digits"),
    ("(1.0) can0 800#00", "standard ID 0x800 above 0x7FF"),
    ("(1.0) can0 40000123#00", "flags other than the error flag"),
    ("(1.0) can0 123#0", "data must be pairs of hex digits"),
    ("(1.0) can0 123#0G", "data must be pairs of hex digits"),
    ("(1.0) can0 123#001122334455667788", "9 data bytes in a classic frame"),
    ("(1.0) can0 123#0011_9", "'_DLC' (9-F) only after 8 data bytes"),
    ("(1.0) can0 123#R9", "a remote frame takes one DLC digit 0-8"),
    ("(1.0) can0 123##G0011", "CAN FD needs a flags digit"),
    ("(1.0) can0 123##1" + "00" * 9, "9 bytes is no CAN FD length"),
    ("(1.0) can0 123#80:00:00#0011", "CAN XL frames are not supported"),
])
def test_malformed_lines_name_file_and_line(tmp_path, line, why):
    path = write(tmp_path, "(0.5) can0 123#00\n\n" + line + "\n(2.0) can0 123#00\n")
    with pytest.raises(LogError) as err:
        frames(path)
    assert str(err.value).startswith(f"{path}:3: {why}"), str(err.value)


def test_a_malformed_line_in_a_later_chunk_has_its_own_line_number(tmp_path):
    good = "(1.000000) can0 123#0011223344556677\n"
    n = (1 << 20) // len(good) + 10          # the bad line is in the second megabyte
    path = write(tmp_path, good * n + "(1.0) can0 123#0\n")
    with pytest.raises(LogError, match=rf":{n + 1}: data must be pairs of hex digits"):
        frames(path)


def test_id_filter_counts_every_frame_and_parses_only_the_kept(tmp_path):
    path = write(tmp_path, "(1.0) can0 100#01\n(1.5) can0 200#ZZ\n(2.0) can1 100#02\n(2.5) can0 20000004#00\n"
                           "(3.25) can1 300#03\n")
    log = Log(path, ids={0x100})
    got = list(log)
    # 200#ZZ is outside the filter: its data is not parsed; error frames always pass
    assert [(f.timestamp, f.arbitration_id, f.data, f.is_error_frame) for f in got] == [
        (1.0, 0x100, b"\x01", False), (2.0, 0x100, b"\x02", False), (2.5, 0x4, b"\x00", True)]
    assert log.frames == 5 and log.per_channel == {"can0": 3, "can1": 2}
    assert (log.first, log.last) == (1.0, 3.25)


def test_channels_select_and_an_absent_channel_is_named(tmp_path):
    path = write(tmp_path, "(1.0) can0 100#01\n(2.0) can1 100#02\n(3.0) can0 100#03\n")
    log = Log(path, channels=["can1"])
    assert [f.data for f in log] == [b"\x02"]
    log.check_channels()
    log = Log(path, channels=["can1", "can7"])
    list(log)
    with pytest.raises(LogError, match=r"channel can7 not in the log; it has can0, can1"):
        log.check_channels()


def test_gzip_and_progress_by_characters(tmp_path):
    text = "(1.0) can0 100#01\n(2.0) can0 100#02"        # no final newline
    path = tmp_path / "x.log.gz"
    with gzip.open(path, "wt") as f:
        f.write(text)
    seen = []
    assert [f.data for f in Log(path, progress=seen.append)] == [b"\x01", b"\x02"]
    assert sum(seen) == len(text)


def test_unknown_extension_and_missing_file(tmp_path):
    with pytest.raises(LogError, match=r"x\.txt: unknown log format '\.txt'; known: \.asc, \.blf, \.csv"):
        Log(write(tmp_path, "", "x.txt"))
    with pytest.raises(LogError, match=r"nothere\.log: no such file"):
        Log(tmp_path / "nothere.log")
    assert {".log", ".asc", ".blf", ".csv", ".trc"} <= set(formats())


def test_mf4_without_asammdf_says_what_to_install(tmp_path):
    pytest.importorskip("can.io.mf4")
    try:
        import asammdf  # noqa: F401
        pytest.skip("asammdf installed")
    except ImportError:
        pass
    with pytest.raises(LogError, match=r"\.mf4 needs asammdf"):
        Log(write(tmp_path, "", "x.mf4"))


SENT = [
    can.Message(timestamp=100.0, arbitration_id=0x080, is_extended_id=False, data=bytes.fromhex("F9FF010003000043"),
                channel=0),
    can.Message(timestamp=100.001, arbitration_id=0x18DAF110, is_extended_id=True, data=b"\x02\x10\xc0", channel=1),
    can.Message(timestamp=100.0105, arbitration_id=0x2E0, is_extended_id=False, data=b"", channel=0),
    can.Message(timestamp=100.25, arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=3,
                channel=0),
]


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".csv", ".log"])
def test_python_can_writers_round_trip(tmp_path, suffix):
    path = tmp_path / f"x{suffix}"
    with can.Logger(path) as writer:
        for msg in SENT:
            writer.on_message_received(msg)
    got = list(Log(path))
    assert len(got) == len(SENT)
    for f, m in zip(got, SENT):
        assert (f.arbitration_id, f.is_extended_id, f.is_fd, f.is_remote_frame, f.data) == \
               (m.arbitration_id, m.is_extended_id, m.is_fd, m.is_remote_frame, bytes(m.data))
        # python-can's candump writer leaves a remote frame's DLC out (123#R): it reads back 0
        assert f.dlc == (0 if suffix == ".log" and m.is_remote_frame else m.dlc)
    t0 = got[0].timestamp                    # ASC keeps time relative to its start
    assert [round(f.timestamp - t0, 6) for f in got] == [0.0, 0.001, 0.0105, 0.25]
    if suffix in (".asc", ".blf"):
        assert [f.channel for f in got] == ["0", "1", "0", "0"]
        assert [f.data for f in Log(path, channels=["1"])] == [b"\x02\x10\xc0"]


def test_a_corrupt_blf_is_an_error_naming_the_file(tmp_path):
    path = tmp_path / "x.blf"
    path.write_bytes(b"LOGG" + bytes(200))
    with pytest.raises(LogError, match=r"x\.blf: cannot"):
        list(Log(path))


@pytest.mark.skipif(not FORD.exists(), reason="no ../shared/data/ford_fusion")
def test_ford_logs_read_as_python_can_reads_them():
    for path in sorted(FORD.glob("*.log")):
        ours = list(Log(path))
        theirs = list(can.LogReader(path))
        assert len(ours) == len(theirs) > 0
        assert all((f.timestamp, f.arbitration_id, f.is_extended_id, f.dlc, f.data, f.channel) ==
                   (m.timestamp, m.arbitration_id, m.is_extended_id, m.dlc, bytes(m.data), m.channel)
                   for f, m in zip(ours, theirs)), path.name


# ---- the fast path (numpy over a block) against the line parser

_HEXDIGITS = "0123456789abcdefABCDEF"


@st.composite
def _line(draw) -> str:
    """Mostly candump -L's own lines; now and then every other form and every error."""
    hexstr = lambda n: "".join(draw(st.sampled_from(_HEXDIGITS)) for _ in range(n))  # noqa: E731
    seconds = draw(st.one_of(st.integers(0, 10 ** 11), st.sampled_from([1436227502, 9007199254, 9007199255, 12345678901])))
    ts = draw(st.sampled_from([f"{seconds}.{draw(st.integers(0, 999999)):06d}"] * 6 + [
        f"{seconds}", f"{seconds}.5", f"{seconds}e-3", "1.0x", "", f"0{seconds}.000001", f"-{seconds}.000000"]))
    chan = draw(st.sampled_from(["can0", "can0", "vcan1", "can", "can00", "c"]))
    value = draw(st.integers(0, 0x7FF)) if draw(st.booleans()) else draw(st.integers(0, 0x1FFFFFFF))
    ident = draw(st.sampled_from([f"{value % 0x800:03X}", f"{value:08X}", f"{value:08x}", f"{value % 0x800:03x}",
                                  f"2{value % 0x10000000:07X}", f"{value % 0x1000:03X}", f"4{value % 0x10000000:07X}",
                                  "12", "12G", f"{value % 0x10000:04X}"]))
    size = draw(st.integers(0, 8))
    data = draw(st.sampled_from([hexstr(2 * size)] * 6 + [hexstr(2 * size + 1), hexstr(18), "R", "R3",
                                 hexstr(16) + "_C", ".".join(hexstr(2) for _ in range(size)), "#1" + hexstr(24),
                                 "0G"]))
    line = f"({ts}) {chan} {ident}#{data}"
    return draw(st.sampled_from([line] * 20 + ["", f"{line} T", line.replace(" ", "\t", 1), f"{line}\r",
                                              f"  {line}", f"{line} X"]))


def _outcome(path: Path, **kw) -> tuple:
    log = Log(path, **kw)
    try:
        got = [tuple(f) for f in log]
    except LogError as exc:
        return ("error", str(exc))
    assert all(type(f[0]) is float and type(f[5]) is bytes for f in got)
    return got, log.frames, log.per_channel, repr(log.first), repr(log.last)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lines=st.lists(st.one_of(_line(), st.just("(1.000000) can0 123#00")), min_size=1, max_size=40),
       plain=st.booleans(), chunk=st.sampled_from([1 << 20, 64, 7]), data=st.data())
def test_the_fast_path_reads_what_the_line_parser_reads(tmp_path_factory, lines, plain, chunk, data):
    """Any log, filtered or not, read in blocks of any size: the same frames, counts and
    first/last time (or the same error, naming the same line) as line by line."""
    if plain:                      # the form the fast path takes: keep only candump -L's own lines
        lines = [x for x in lines if re.fullmatch(r"\(\d+\.\d{6}\) \w+ [0-9A-Fa-f]{3,8}#([0-9A-Fa-f]{2})*", x)] or \
            ["(1.000000) can0 123#00"]
    idents = {int(m, 16) & 0x1FFFFFFF for x in lines for m in re.findall(r" ([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#", x)}
    ids = data.draw(st.one_of(st.none(), st.sets(st.sampled_from(sorted(idents | {0x999})))))
    channels = data.draw(st.one_of(st.none(), st.sets(st.sampled_from(["can0", "vcan1", "can", "c", "can1"]),
                                                     min_size=1)))
    path = tmp_path_factory.mktemp("fast") / "x.log"
    path.write_text("\n".join(lines) + data.draw(st.sampled_from(["\n", ""])))
    with mock.patch.object(logs, "_CHUNK", chunk):
        fast = _outcome(path, ids=ids, channels=channels)
        with mock.patch.object(Log, "_fast", lambda self, block, base: None):
            slow = _outcome(path, ids=ids, channels=channels)
    assert fast == slow


def test_the_fast_path_takes_candump_logs_and_leaves_the_rest(tmp_path):
    """A plain candump -L log (every ID, several channels) goes through the numpy path; a block
    with a blank line, FD or CR-LF goes line by line, with the same frames."""
    plain = "(1436227502.207219) can0 0B4#0000000061016684\n(1436227502.207300) vcan1 18DAF110#0210C0\n" \
            "(1436227502.207400) can0 20000040#0000000000000000\n(1436227502.208000) can0 7FF#\n"
    calls = []
    real = Log._fast

    def spy(self, block, base):
        out = real(self, block, base)
        calls.append(out is not None)
        return out
    with mock.patch.object(Log, "_fast", spy):
        for text, taken in [(plain, True), (plain + "\n", False), (plain.replace("\n", "\r\n"), False),
                            (plain + "(1.0) can1 123##1AA\n", False)]:
            calls.clear()
            got = frames(write(tmp_path, text), ids={0xB4, 0x18DAF110, 0x7FF})
            assert calls == [taken]
            assert [(f.arbitration_id, f.is_extended_id, f.is_error_frame, f.dlc, f.channel) for f in got][:4] == [
                (0xB4, False, False, 8, "can0"), (0x18DAF110, True, False, 3, "vcan1"),
                (0x40, True, True, 8, "can0"), (0x7FF, False, False, 0, "can0")]
            assert got[0].timestamp == 1436227502.207219 and got[0].data == bytes.fromhex("0000000061016684")
