"""Recording the bus as candump -L (lateral_can.record), `lateral-can record`, `run --record` and
`emulate --log`; a recorded step-locked demo replays through the CLI to the live ticks."""

from __future__ import annotations

import asyncio
import csv
import itertools
import os
import threading
import time

import can
import pytest
from bus_session import record_demo
from click.testing import CliRunner

from lateral_can.can.logs import Log
from lateral_can.cli import main
from lateral_can.record import BusRecorder, CandumpWriter, candump_line

_names = itertools.count()


def channel() -> str:
    return f"test-record-{os.getpid()}-{next(_names)}"


FRAMES = [
    (can.Message(arbitration_id=0x0B4, data=bytes.fromhex("0000000061016684"), is_extended_id=False),
     "(1436227502.207219) can0 0B4#0000000061016684\n"),
    (can.Message(arbitration_id=0x18DAF110, data=b"\x02\x10\xc0", is_extended_id=True),
     "(1436227502.207219) can0 18DAF110#0210C0\n"),
    (can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=4),
     "(1436227502.207219) can0 123#R4\n"),
    (can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=0),
     "(1436227502.207219) can0 123#R\n"),
    (can.Message(arbitration_id=0x123, data=bytes(range(12)), is_extended_id=False, is_fd=True, bitrate_switch=True),
     "(1436227502.207219) can0 123##1000102030405060708090A0B\n"),
    (can.Message(arbitration_id=0x040, data=bytes(8), is_error_frame=True),      # bus-off keeps its class
     "(1436227502.207219) can0 20000040#0000000000000000\n"),
]


@pytest.mark.parametrize("msg,line", FRAMES)
def test_candump_lines_are_can_utils_and_read_back_exactly(tmp_path, msg, line):
    assert candump_line(msg, 1436227502.207219, "can0") == line
    path = tmp_path / "one.log"
    path.write_text(line)
    (f,) = list(Log(path))
    assert (f.arbitration_id, f.is_extended_id, f.is_fd, f.is_remote_frame, f.is_error_frame, f.dlc, f.data) == \
        (msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.is_remote_frame, msg.is_error_frame, msg.dlc,
         bytes(msg.data) if not msg.is_remote_frame else b"")
    assert f.timestamp == 1436227502.207219 and f.channel == "can0"


def test_exact_times_keep_every_digit_and_python_can_reads_them(tmp_path):
    t = 0.07 + 1e-12                      # a step-locked tick time: not a whole microsecond
    path = tmp_path / "x.log"
    with CandumpWriter(path, channel="vcan0", exact=True) as w:
        w.write(FRAMES[0][0], t)
        w.write(FRAMES[0][0], 2.5)
    assert [f.timestamp for f in Log(path)] == [t, 2.5]
    assert [m.timestamp for m in can.LogReader(path)] == [t, 2.5]
    with CandumpWriter(path) as w:        # default: microseconds, as candump writes them
        w.write(FRAMES[0][0], t)
    assert path.read_text() == "(0.070000) can0 0B4#0000000061016684\n"


def test_writer_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match=r"nodir/x\.log: cannot write the log"):
        CandumpWriter(tmp_path / "nodir" / "x.log")
    w = CandumpWriter(tmp_path / "x.log")
    w.close()
    with pytest.raises(ValueError, match="the log is closed"):
        w.write(FRAMES[0][0], 1.0)


def _send_later(ch: str, n: int, delay: float = 0.1) -> threading.Thread:
    def go():
        bus = can.Bus(ch, interface="virtual")
        time.sleep(delay)
        for i in range(n):
            bus.send(can.Message(arbitration_id=0x100 + i, data=bytes([i] * 8), is_extended_id=False))
            time.sleep(0.002)
        bus.shutdown()

    thread = threading.Thread(target=go)
    thread.start()
    return thread


def test_bus_recorder_live_writes_every_frame_with_its_receive_time(tmp_path):
    ch = channel()
    bus = can.Bus(ch, interface="virtual")
    path = tmp_path / "live.log"
    t0 = time.time()
    with CandumpWriter(path, channel="vcan0") as w:
        thread = _send_later(ch, 20)
        asyncio.run(BusRecorder(bus, w).run(duration=0.4))
        thread.join()
    bus.shutdown()
    frames = list(Log(path))
    assert [f.arbitration_id for f in frames] == [0x100 + i for i in range(20)]
    assert all(f.data == bytes([i] * 8) for i, f in enumerate(frames))
    stamps = [f.timestamp for f in frames]
    assert stamps == sorted(stamps) and t0 + 0.09 <= stamps[0] <= stamps[-1] <= t0 + 0.4


def test_step_locked_poll_writes_at_the_given_time(tmp_path):
    ch = channel()
    rec, other = can.Bus(ch, interface="virtual"), can.Bus(ch, interface="virtual")
    with CandumpWriter(tmp_path / "p.log", exact=True) as w:
        r = BusRecorder(rec, w)
        for k in range(3):
            other.send(can.Message(arbitration_id=0x200 + k, data=b"\x01", is_extended_id=False))
        assert r.poll(0.03) == 3 and r.poll(0.04) == 0
    rec.shutdown()
    other.shutdown()
    assert [(f.timestamp, f.arbitration_id) for f in Log(tmp_path / "p.log")] == [(0.03, 0x200), (0.03, 0x201),
                                                                                  (0.03, 0x202)]


def test_cli_record_for_a_duration(tmp_path):
    ch = channel()
    path = tmp_path / "r.log"
    thread = _send_later(ch, 15, delay=0.3)
    r = CliRunner().invoke(main, ["record", str(path), "--interface", "virtual", "--channel", ch, "--duration", "0.8"])
    thread.join()
    assert r.exit_code == 0, r.output
    lines = path.read_text().splitlines()
    assert len(lines) == 15 and all(f" {ch} " in line for line in lines)
    assert "recorded 15 frames" in r.output


@pytest.mark.parametrize("args,text", [
    (["record", "nodir/x.log", "--interface", "virtual", "--channel", "c"], "cannot write the log"),
    (["record", "x.log", "--duration", "0"], "is not in the range x>0"),
])
def test_cli_record_errors_exit_2(tmp_path, monkeypatch, args, text):
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2 and text in r.output and "Traceback" not in r.output, r.output


def test_cli_run_record_has_the_services_own_frames(tmp_path):
    """`run --record`: a second bus of the service's interface logs everything, the service's
    torque requests (0x2E0, one a tick) and its status frames among them, to the final one."""
    ch = channel()
    path = tmp_path / "session.log"
    r = CliRunner().invoke(main, ["run", "--set", "bus.interface=virtual", "--set", f"bus.channel={ch}",
                                  "--duration", "0.5", "--record", str(path)])
    assert r.exit_code == 0, r.output
    frames = list(Log(path))
    requests = [f for f in frames if f.arbitration_id == 0x2E0]
    assert 45 <= len(requests) <= 52                       # 50 ticks and the final inactive request
    assert {f.arbitration_id for f in frames} == {0x2E0, 0x2F0, 0x2F1}   # request, status, safety
    assert all(f.data[:3] == bytes(3) for f in requests)   # no car on the bus: inactive zero torque throughout
    assert all(f.channel == ch for f in frames)


def test_cli_emulate_log_is_what_the_car_puts_on_the_bus(tmp_path):
    ch = channel()
    path = tmp_path / "car.log"
    r = CliRunner().invoke(main, ["emulate", "-s", "sac-step-30", "--interface", "virtual", "--channel", ch,
                                  "--duration", "0.2", "--log", str(path)])
    assert r.exit_code == 0, r.output
    frames = list(Log(path))
    sent = int(r.output.split("sent ")[1].split()[0])
    assert len(frames) == sent > 50
    assert {f.arbitration_id for f in frames} >= {0x080, 0x081, 0x082}    # dynamics, steering, EPS status
    assert 0.0 <= frames[0].timestamp < frames[-1].timestamp <= 0.25      # the car's time from its start


def test_a_recorded_demo_replays_through_the_cli_to_the_live_ticks(tmp_path):
    """The step-locked demo recorded by lateral_can.record (tests/bus_session.py) and replayed by
    `lateral-can replay --mode shadow --engage log`: the torque, the request and every estimate
    of every tick are the live service's (to the CSV's 9 digits; test_replay checks the bits)."""
    path = tmp_path / "demo.log"
    live = record_demo(path, duration=2.0)
    out = tmp_path / "t.csv"
    r = CliRunner().invoke(main, ["replay", str(path), "--mode", "shadow", "--engage", "log", "--csv", str(out)])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == len(live) == 200
    fields = {"torque": lambda r: r.safety.torque, "request": lambda r: r.safety.request,
              "beta": lambda r: r.out.beta, "bank_angle": lambda r: r.out.bank_angle,
              "disturbance": lambda r: r.out.disturbance, "yaw_rate_est": lambda r: r.out.ekf.yaw_rate,
              "theta_des": lambda r: r.out.theta_des}
    for row, (_, res) in zip(rows, live):
        for name, get in fields.items():
            assert row[name] == "%.9g" % get(res), name
    assert sum(res.safety.active for _, res in live) > 150
