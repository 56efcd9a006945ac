"""The whole service against bus faults on a real SocketCAN vcan (issue #4, "Bus errors"):
`lateral-can run` (default configuration) and the emulated car (hil.bus_car.BusCar without
the driver's switch, as `lateral-can emulate --no-commands` runs it) as two OS processes on a
private vcan interface; this process plays the driver's switch (LATERAL_COMMAND at 20 Hz from
python-can, counter and checksum from our codec, the engage edge MODE 0 -> 2), writes error
frames with cansend and observes with a raw socket (requests, status, commands, EPS, errors).

- The interface goes down for ~1 s while the service steers: the service stays alive,
  logs the link going down (ENETDOWN, no traceback), sends nothing, reconnects within the
  backoff bound after `ip link set up`, then reports LATERAL_STATUS STATE 5 (FAULT) with
  Fault.BUS_ERROR in FAULTS (the link was not up) and BUS_SILENT (no frame came in for
  longer than supervisor.bus_timeout; both latched: FAULTS carries the faults that put the
  machine into FAULT) with inactive zero-torque requests, stays there while MODE 2 frames
  keep coming (a command that went stale is no engage edge), and is ACTIVE (STATE 3) with
  non-zero torque after a new MODE 0 -> 2 edge.
- Error frames written by cansend reach the service's socket (vcan delivers them to every
  socket; python-can sets CAN_RAW_ERR_FILTER to all classes): bus-off (class 0x040) -> FAULT
  with BUS_ERROR and inactive zero torque within a few ticks while the link keeps sending;
  the controller-restarted frame (0x100) -> the link is up again, the FAULT stays latched,
  and a new engage edge brings the torque back.

The guest (.ci/run-socketcan) is one slow CPU on a shared host; two settings of the car
keep it from faulting the loop for reasons of its own (see CAR), and an engage that does
not reach STEER_REQUESTS active requests is tried again (at most ENGAGE_TRIES, each try
printed).  The engage edge is not sent by cansend: a cansend took 40-300 ms in the loaded
guest, and a MODE 0 frame older than the command timeout (0.25 s) at the MODE 2 frame is
no edge.  Time bounds are generous; the checks are orderings, counts and status bits.
"""

from __future__ import annotations

import collections
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import NamedTuple

import can
import cantools
import pytest

from lateral_can.can.checksums import lateral_can_checksum
from lateral_can.can.codec import Codec
from lateral_can.can.link import LinkParams
from lateral_can.can.signal_map import load_interface
from lateral_can.safety.flags import Fault

pytestmark = pytest.mark.socketcan

ROOT = Path(__file__).resolve().parents[2]
DB = cantools.database.load_file(ROOT / "dbc" / "lateral_can.dbc")
MAP = ROOT / "dbc" / "lateral_can.map.toml"
CLI = "from lateral_can.cli import main; main(prog_name='lateral-can')"
# The car as `lateral-can emulate --no-commands` runs it, with two settings the CLI does not offer:
# - CAR_STEP: a wake-up every 5 ms instead of every 1 ms (the plant still steps at 1 kHz inside
#   and stamps each frame with its sampling time).  The CLI's 1 kHz loop takes about half of the
#   guest's CPU (car 7-11 s, service 6-9 s of CPU in 20 s, measured), and a saturated guest drops
#   frames: a third of the frames failed the counter check (BAD_FRAMES) in one such run.
# - EPS_TIMEOUT_PERIODS: the emulated EPS drops out (TEMPORARILY_UNAVAILABLE -> Fault.EPS) when no
#   request came for 3 periods (30 ms); the service in the guest misses ticks (2-10 %), and every
#   engage ended in an EPS fault within 0.2-1.6 s with it.  (Tested on the virtual bus.)
CAR_STEP = 0.005
EPS_TIMEOUT_PERIODS = 20.0
CAR = """
import asyncio, signal, sys
import can
from hil.bus_car import BusCar
from hil.eps import EpsControllerParams
from hil.plant import EmulatorParams
from lateral_can.scenarios import load
from lateral_can.scheduler import make_timer
scenario, channel, step, eps_timeout = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
bus = can.Bus(channel=channel, interface="socketcan")
spec = load(scenario)
car = BusCar(spec, bus, EmulatorParams(ecu=EpsControllerParams(timeout_periods=eps_timeout)), commands=False)
async def go():
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    task = asyncio.ensure_future(car.run(make_timer("auto"), float(spec["duration"]), step=step))
    print(f"emulating {spec['name']} on socketcan:{channel}, wake-up every {step:g} s", file=sys.stderr)
    await asyncio.wait({task, asyncio.ensure_future(stop.wait())}, return_when=asyncio.FIRST_COMPLETED)
    task.cancel()
try:
    asyncio.run(go())
finally:
    bus.shutdown()
print(f"sent {car.sent} frames, {car.send_errors} send errors, {car.rejected_requests} torque requests rejected",
      file=sys.stderr)
"""
REQUEST, STATUS, COMMAND, EPS = 0x2E0, 0x2F0, 0x200, 0x090
READY_CODE, CASCADE_CODE, FAULT_CODE = 1, 3, 5    # LATERAL_STATUS.STATE
EPS_READY = 1                                                  # EPS_STATUS.EPS_STATE
COMMAND_PERIOD = 0.05
START_TIMEOUT = 60.0          # two python start-ups on the guest's one CPU
ENGAGE_TRIES = 6
STEER_REQUESTS = 20           # active requests that count as "it steers"
DOWN_S = 1.0
SLACK = 1.5                   # s, guest scheduling on top of a time bound
LINK = LinkParams()
SO_RCVBUFFORCE = 33           # asm-generic/socket.h (the socket module does not name it)
RAMP_DOWN_BUS = r"t=([\d.]+) state RAMP_DOWN \(fault\), faults \S*BUS_ERROR"   # left ACTIVE for the bus fault

SCENARIO = """\
name = "bus-faults-straight"
description = "straight road at 20 m/s, on the path: unsteered between faults the car stays near it"
mode = "cascade"
duration = 900.0
speed = 20.0
"""


def ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", "link", *args], capture_output=True, text=True, timeout=30)


class LogLine(NamedTuple):
    t: float                  # time.time() when the line arrived
    text: str


class Proc:
    """A child whose stderr lines (the log) are collected with their arrival times."""

    def __init__(self, argv: list[str]) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
        self.argv = argv
        self.popen = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE, text=True, env=env)
        self.lines: list[LogLine] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stderr:
            self.lines.append(LogLine(time.time(), line.rstrip("\n")))

    @property
    def log(self) -> str:
        return "\n".join(s.text for s in self.lines)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def first(self, pattern: str, after: float = -1.0) -> tuple[LogLine, re.Match] | None:
        rx = re.compile(pattern)
        for line in list(self.lines):
            m = rx.search(line.text)
            if line.t > after and m:
                return line, m
        return None

    def wait_for(self, pattern: str, timeout: float, after: float = -1.0) -> tuple[LogLine, re.Match]:
        deadline = time.monotonic() + timeout
        while (found := self.first(pattern, after)) is None:
            assert self.alive() and time.monotonic() < deadline, (
                f"{self.argv[-1]}: no {pattern!r} in the log after {timeout} s "
                f"({'running' if self.alive() else 'exited'}):\n{self.log[-3000:]}")
            time.sleep(0.02)
        return found

    def stop(self, timeout: float = 30.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
        rc = self.popen.wait()
        self._reader.join(5.0)
        return rc


@pytest.fixture
def procs():
    started: list[Proc] = []

    def _start(code: str, *args: str) -> Proc:
        p = Proc([sys.executable, "-c", code, *args])
        started.append(p)
        return p

    yield _start
    for p in started:
        p.stop()


class Notes(list):
    """What happened, printed as it happens (pytest shows it when a test fails)."""

    def append(self, note: str) -> None:
        print(note, flush=True)
        super().append(note)


class Seen(NamedTuple):
    t: float                  # the kernel's reception timestamp (time.time()'s clock)
    msg: can.Message


class Observer:
    """A raw socket on the interface read by a thread: requests, status, commands, EPS status
    and every error frame, with reception times; its own ENETDOWN while the link is down."""

    def __init__(self, name: str) -> None:
        ids = (REQUEST, STATUS, COMMAND, EPS)
        self.bus = can.Bus(channel=name, interface="socketcan", ignore_config=True,
                           can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])
        try:        # room for seconds of frames should this thread be starved (root: beyond rmem_max)
            self.bus.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 1 << 22)
        except OSError:
            self.bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.seen: list[Seen] = []
        self.errors: list[tuple[float, int | None]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except can.CanOperationError as exc:
                self.errors.append((time.time(), exc.error_code))
                time.sleep(0.01)
                continue
            if msg is not None:
                self.seen.append(Seen(msg.timestamp, msg))

    def of(self, arbitration_id: int, after: float = -1.0, before: float = float("inf")) -> list[Seen]:
        return [s for s in list(self.seen) if s.msg.arbitration_id == arbitration_id and not s.msg.is_error_frame
                and after < s.t < before]

    def error_frames(self, after: float = -1.0) -> list[Seen]:
        return [s for s in list(self.seen) if s.msg.is_error_frame and s.t > after]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()


def request(msg: can.Message) -> tuple[float, bool]:
    """(N m, active) of a torque request; its checksum must verify."""
    assert msg.data[7] == lateral_can_checksum(REQUEST, msg.data), f"bad checksum {msg.data.hex()}"
    v = DB.decode_message(REQUEST, msg.data, decode_choices=False)
    return float(v["TORQUE_REQUEST"]), bool(v["REQUEST_ACTIVE"])


def status(msg: can.Message) -> tuple[int, int]:
    """(STATE, FAULTS) of a LATERAL_STATUS frame."""
    v = DB.decode_message(STATUS, msg.data, decode_choices=False)
    return int(v["STATE"]), int(v["FAULTS"])


def fault_names(bits: int) -> str:
    return "|".join(f.name for f in Fault if f and bits & f) or "-"


def wait_until(done, timeout: float, what: str, *children: Proc):
    """Poll ``done()`` until it is truthy; its value.  On timeout the children's logs."""
    deadline = time.monotonic() + timeout
    while not (value := done()):
        for c in children:
            assert c.alive(), f"{c.argv[-1]} exited:\n{c.log[-3000:]}"
        assert time.monotonic() < deadline, (f"{what}: not within {timeout} s\n"
                                             + "\n----\n".join(c.log[-2500:] for c in children))
        time.sleep(0.02)
    return value


class Switch:
    """The driver's switch: LATERAL_COMMAND at 20 Hz from a thread (python-can), in ``mode``,
    counters in sequence and checksums from our codec.  Sends that fail (the interface is
    down) are counted, not raised."""

    def __init__(self, name: str) -> None:
        self.codec = Codec(*load_interface(MAP))
        self.bus = can.Bus(channel=name, interface="socketcan", ignore_config=True)
        self.mode = 0
        self.failed = 0
        self.sent: list[tuple[float, int, bytes]] = []     # (time.time() before the send, mode, data)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t = time.monotonic()
        while not self._stop.is_set():
            mode = self.mode
            data = bytes(self.codec.encode_signals("LATERAL_COMMAND", {"MODE": mode}).frame.data)
            t_send = time.time()
            try:
                self.bus.send(can.Message(arbitration_id=COMMAND, is_extended_id=False, data=data))
                self.sent.append((t_send, mode, data))
            except can.CanError:
                self.failed += 1
            t = max(t + COMMAND_PERIOD, time.monotonic())       # late: the next one a period later, no burst
            time.sleep(max(t - time.monotonic(), 0.0))

    def edge(self, timeout: float = 10.0) -> tuple[float, bytes]:
        """Three MODE 0 frames, then MODE 2: (time.time() before its send, the MODE 2 frame's data)."""
        self.mode = 0
        n = len(self.sent)
        wait_until(lambda: sum(m == 0 for _, m, _ in self.sent[n:]) >= 3, timeout, "three MODE 0 frames sent")
        n = len(self.sent)
        self.mode = 2
        return wait_until(lambda: next(((t, d) for t, m, d in self.sent[n:] if m == 2), None), timeout,
                          "a MODE 2 frame sent")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()


class Engaged(NamedTuple):
    t_edge: float             # the MODE 2 edge frame at the observer
    t_active: float           # the first active request after it
    t_status: float           # the first STATE 3 status frame after it
    tries: int
    torques: list[float]      # the first STEER_REQUESTS active requests' torques


def latest(obs: Observer, arbitration_id: int) -> Seen | None:
    frames = obs.of(arbitration_id)
    return frames[-1] if frames else None


def engage(obs: Observer, switch: Switch, service: Proc, car: Proc, log: list[str]) -> Engaged:
    """Engage by a new edge until the service steers: STATE 3 and STEER_REQUESTS active requests
    in a row.  Before each try: MODE 0 for a while and the EPS READY (after a request timeout
    it needs 0.5 s of inactive requests)."""
    for tries in range(1, ENGAGE_TRIES + 1):
        switch.mode = 0
        wait_until(lambda: (e := latest(obs, EPS)) is not None and e.msg.data[4] & 7 == EPS_READY
                   and e.t > time.time() - 0.5, 20.0, "the EPS READY", service, car)
        t_sent, data = switch.edge()
        t_edge = wait_until(lambda: next((s.t for s in obs.of(COMMAND, after=t_sent - 0.01) if s.msg.data == data),
                                         None), 10.0, "the MODE 2 edge frame", service, car)

        def outcome():
            reqs = [request(s.msg) + (s.t,) for s in obs.of(REQUEST, after=t_edge)]
            first = next((i for i, (_, active, _) in enumerate(reqs) if active), None)
            if first is not None:
                run = reqs[first:first + STEER_REQUESTS]
                if not all(active for _, active, _ in run):
                    return "ended"
                st = [s for s in obs.of(STATUS, after=t_edge) if status(s.msg)[0] == CASCADE_CODE]
                if len(run) == STEER_REQUESTS and st:
                    return Engaged(t_edge, reqs[first][2], st[0].t, tries, [t for t, _, _ in run])
            if time.time() > t_edge + 5.0:
                return "timeout"
            return None

        result = wait_until(outcome, 30.0, "an outcome of the engage", service, car)
        if isinstance(result, Engaged):
            log.append(f"engaged at try {tries}: first active request {1e3 * (result.t_active - t_edge):.0f} ms "
                       f"after the edge frame")
            return result
        states = [status(s.msg) for s in obs.of(STATUS, after=t_edge)]
        log.append(f"engage try {tries}: {result}; states after the edge {sorted(set(states))}; log: "
                   + " / ".join(s.text for s in service.lines if s.t > t_edge - 0.2 and "lateral_can.safety" in s.text
                                and "limit" not in s.text))
    raise AssertionError("no engagement in %d tries:\n%s\n%s" % (ENGAGE_TRIES, "\n".join(log), service.log[-3000:]))


def steer_now(obs: Observer, switch: Switch, service: Proc, car: Proc, log: list[str]) -> Engaged:
    """Engaged, and the latest request (at most 0.1 s old) active: the moment to inject a fault."""
    engaged = engage(obs, switch, service, car, log)
    for _ in range(ENGAGE_TRIES):
        last = obs.of(REQUEST)[-1]
        if request(last.msg)[1] and last.t > time.time() - 0.1:
            return engaged
        log.append("not steering any more (the EPS faulted?): engage again")
        engaged = engage(obs, switch, service, car, log)
    raise AssertionError("\n".join(log))


def not_steering(service: Proc, since: float) -> str:
    """The safety log lines since ``since``: why the service stopped steering."""
    return " / ".join(s.text.split(": ", 1)[1] for s in service.lines
                      if s.t > since and "lateral_can.safety" in s.text and "limit" not in s.text)


def engage_steer_and_stop(obs: Observer, switch: Switch, service: Proc, car: Proc, log: list[str]) -> Engaged:
    """The driver's new engage edge, steering seen for STEER_REQUESTS + 10 requests, then SIGTERM (exit 0)."""
    again = engage(obs, switch, service, car, log)
    while len(obs.of(REQUEST, after=again.t_active)) < STEER_REQUESTS + 10:
        time.sleep(0.05)
    assert service.alive() and car.alive()
    assert service.stop() == 0, service.log[-3000:]
    return again


def start(procs, name: str, scenario: Path) -> tuple[Proc, Proc]:
    car = procs(CAR, str(scenario), name, str(CAR_STEP), str(EPS_TIMEOUT_PERIODS))
    service = procs(CLI, "run", "--interface", "socketcan", "--channel", name)
    car.wait_for("emulating", START_TIMEOUT)
    service.wait_for("running:", START_TIMEOUT)
    return car, service


def no_trace(p: Proc) -> None:
    assert "Traceback" not in p.log and "Exception" not in p.log, p.log[-3000:]


@pytest.fixture
def scenario(tmp_path) -> Path:
    path = tmp_path / "bus-faults-straight.toml"
    path.write_text(SCENARIO)
    return path


def test_interface_down_and_up_while_steering(iface, procs, scenario):
    notes = Notes()
    car, service = start(procs, iface, scenario)
    obs, switch = Observer(iface), Switch(iface)
    try:
        wait_until(lambda: any(status(s.msg)[0] == READY_CODE for s in obs.of(STATUS)), 30.0, "READY", service, car)
        for inject in range(1, ENGAGE_TRIES + 1):
            first = steer_now(obs, switch, service, car, notes)
            t_down0 = time.time()
            assert ip("set", "down", iface).returncode == 0
            t_down = time.time()
            time.sleep(DOWN_S)
            alive_down = service.alive()
            assert ip("set", "up", iface).returncode == 0
            t_up = time.time()
            up_line, up_m = service.wait_for(
                r"bus link down -> up: reconnected \(attempt (\d+), after ([\d.e-]+) s\)",
                LINK.backoff_max + SLACK + 10.0, after=t_down0)
            if service.first(RAMP_DOWN_BUS, after=t_down0) is not None:
                break
            notes.append(f"try {inject}: the service was not steering when the interface went down "
                         f"({not_steering(service, first.t_edge)}): again")
            time.sleep(LINK.backoff_reset_after + 0.5)   # up that long: the next down's backoff starts at 0.1 s
        else:
            raise AssertionError("\n".join(notes))
        t_first_back = wait_until(lambda: next((s.t for s in obs.of(REQUEST, after=t_up)), None), 10.0,
                                  "a request after up", service, car)
        time.sleep(1.0)                        # MODE 2 frames keep coming: no engage without a new edge
        t_hold = time.time()
        again = engage_steer_and_stop(obs, switch, service, car, notes)
    finally:
        switch.close()
        obs.close()

    # (a) alive throughout, no exception in its log
    assert alive_down
    no_trace(service)

    # before the down: steering (active, non-zero torque at some tick)
    before = [request(s.msg) for s in obs.of(REQUEST, after=first.t_edge, before=t_down0)]
    assert before[-1][1] and max(abs(t) for t, _ in before) > 0.0, before[-10:]

    # (b) nothing from the service while down; the log says the link went down, and why
    down_line, down_m = service.wait_for(r"bus link up -> down: (.*)", 0.0, after=t_down0 - 0.5)
    assert "Network is down" in down_m.group(1), down_line
    detect = down_line.t - t_down
    assert down_line.t < t_down + SLACK, "down detected within a few ticks of `ip link set down`"
    during = [s for s in obs.seen if t_down + 0.05 < s.t < t_up and s.msg.arbitration_id in (REQUEST, STATUS)]
    assert during == []
    fault_line, _ = service.wait_for(RAMP_DOWN_BUS, 0.0, after=t_down0)
    attempts_down = [s for s in service.lines if t_down0 < s.t < t_up and "reconnect attempt" in s.text]

    # (c) back within the backoff bound; FAULT with BUS_ERROR, inactive zero torque, until a new edge
    attempt, delay = int(up_m.group(1)), float(up_m.group(2))
    back = up_line.t - t_up
    assert any(abs(delay - LINK.backoff(k)) < 1e-6 for k in range(attempt)), (attempt, delay)
    assert delay <= (t_up - down_line.t) + LINK.backoff_initial + SLACK, "the attempt pending at `up` was due"
    assert 0.0 < back <= delay + SLACK, (back, delay)
    # until the first engage try began (a failed try may have been ACTIVE for a while)
    after_up = [status(s.msg) for s in obs.of(STATUS, after=t_up, before=t_hold)]
    held = [status(s.msg) for s in obs.of(STATUS, after=t_hold - 0.5, before=t_hold)]
    requests_after_up = [request(s.msg) for s in obs.of(REQUEST, after=t_up, before=t_hold)]
    # counts low enough for a guest that misses half of its ticks, high enough that the checks bite
    seen_after_up = sorted(collections.Counter(hex(x.msg.arbitration_id) for x in obs.seen if x.t > t_up).items())
    assert len(after_up) >= 3 and len(held) >= 1 and len(requests_after_up) >= 10, (
        len(after_up), len(held), len(requests_after_up), t_up, t_first_back, t_hold, again, seen_after_up,
        service.log[-3000:])
    assert all(state == FAULT_CODE and faults & Fault.BUS_ERROR for state, faults in after_up), after_up
    assert all(r == (0.0, False) for r in requests_after_up), "inactive zero torque while FAULT"
    mode2_after_up = [s for s in obs.of(COMMAND, after=t_first_back, before=t_hold)
                      if s.msg.data[0] & 3 == 2]
    assert len(mode2_after_up) >= 5, "MODE 2 frames kept coming after up, and did not engage"

    # (d) a new edge: ACTIVE (cascade) with non-zero torque
    assert again.t_status > again.t_edge and max(map(abs, again.torques)) > 0.0, again.torques
    reengage = again.t_active - again.t_edge
    fault_bits = {faults for _, faults in after_up}
    print(f"\n"
          f"down: link down {1e3 * detect:+.0f} ms after `ip link set down` returned ({down_m.group(1)}); "
          f"{fault_line.text.split(': ', 1)[1]}; {len(attempts_down)} failed reconnect attempt line(s) logged\n"
          f"up: reconnected {1e3 * back:.0f} ms after `ip link set up` (attempt {attempt}, waited {delay:g} s); "
          f"first request {1e3 * (t_first_back - t_up):.0f} ms after up; status after up: STATE 5, FAULTS "
          f"{', '.join(sorted(fault_names(b) for b in fault_bits))}; {len(requests_after_up)} inactive zero requests, "
          f"{len(mode2_after_up)} MODE 2 frames without engaging; {len(after_up)} status frames after up\n"
          f"re-engage: first active request {1e3 * reengage:.0f} ms after the edge frame (try {again.tries}), "
          f"max |T| {max(map(abs, again.torques)):.2f} N m; switch sends refused while down: {switch.failed}")
    assert reengage < 1.0 + SLACK


def test_bus_off_error_frame_faults_and_restart_recovers_after_a_new_engage(iface, procs, scenario):
    notes = Notes()
    car, service = start(procs, iface, scenario)
    obs, switch = Observer(iface), Switch(iface)
    zero = "0000000000000000"
    try:
        wait_until(lambda: any(status(s.msg)[0] == READY_CODE for s in obs.of(STATUS)), 30.0, "READY", service, car)
        for inject in range(1, ENGAGE_TRIES + 1):
            first = steer_now(obs, switch, service, car, notes)
            t_off0 = time.time()
            steering = request(obs.of(REQUEST)[-1].msg)
            subprocess.run(["cansend", iface, f"20000040#{zero}"], check=True, timeout=30)     # CAN_ERR_BUSOFF
            t_busoff = wait_until(lambda: next((s.t for s in obs.error_frames(after=t_off0)
                                                if s.msg.arbitration_id == 0x040), None),
                                  10.0, "the bus-off error frame", service, car)
            wait_until(lambda: sum(status(s.msg)[0] == FAULT_CODE for s in obs.of(STATUS, after=t_busoff)) >= 10,
                       20.0, "10 FAULT status frames after bus-off", service, car)
            t_restart0 = time.time()
            subprocess.run(["cansend", iface, f"20000100#{zero}"], check=True, timeout=30)     # CAN_ERR_RESTARTED
            t_restart = wait_until(lambda: next((s.t for s in obs.error_frames(after=t_restart0)
                                                 if s.msg.arbitration_id == 0x100), None),
                                   10.0, "the restarted error frame", service, car)
            service.wait_for(r"bus link error -> up: controller restarted", 10.0, after=t_restart0)
            if service.first(RAMP_DOWN_BUS, after=t_off0) is not None:
                break
            notes.append(f"try {inject}: the service was not steering when the bus-off frame came "
                         f"({not_steering(service, first.t_edge)}): again")
        else:
            raise AssertionError("\n".join(notes))
        time.sleep(1.0)                        # MODE 2 still on: the FAULT stays latched
        t_hold = time.time()
        again = engage_steer_and_stop(obs, switch, service, car, notes)
    finally:
        switch.close()
        obs.close()
    no_trace(service)
    assert steering[1], "steering when the bus-off frame was sent"
    off_line, _ = service.wait_for(r"bus link up -> error: bus-off \(error frame class 0x040\)", 0.0, after=t_off0)
    assert not [s for s in service.lines if t_off0 < s.t < t_restart0 and "-> up" in s.text], "bus-off is latched"
    _, fault_m = service.wait_for(RAMP_DOWN_BUS, 0.0, after=t_off0)

    # bus-off: the link reads it (a guest stall may delay that), requests keep coming (the link
    # still sends) and are inactive zero within the gate's 3-tick fault ramp from the tick that saw
    # the fault: the log's t= is that tick's wake-up on CLOCK_MONOTONIC, in 10 ms steps (so the
    # tick before may be counted too); the frames' timestamps are CLOCK_REALTIME
    assert off_line.t - t_busoff < SLACK
    t_fault = float(fault_m.group(1)) + (time.time() - time.monotonic()) - 0.0065
    reqs = [request(s.msg) for s in obs.of(REQUEST, after=t_busoff, before=t_restart)]
    n_active = next(i for i, (_, active) in enumerate(reqs) if not active)
    ramp = [request(s.msg) for s in obs.of(REQUEST, after=t_fault, before=t_restart)]
    n_ramp = next(i for i, (_, active) in enumerate(ramp) if not active)
    assert n_ramp <= 3 + 1 and all(abs(t) <= abs(t0) for (t, _), (t0, _) in zip(ramp[1:n_ramp], ramp)), ramp[:5]
    assert len(reqs) - n_active >= 10 and all(r == (0.0, False) for r in reqs[n_active:])
    sts = [status(s.msg) for s in obs.of(STATUS, after=t_busoff, before=t_restart)]
    n_st = next(i for i, (state, _) in enumerate(sts) if state == FAULT_CODE)
    assert n_st <= 3 and all(state == FAULT_CODE and faults & Fault.BUS_ERROR for state, faults in sts[n_st:]), sts
    assert all(faults & Fault.BUS_ERROR for _, faults in sts[n_st:])

    # restart: the link is up, the FAULT latched (BUS_ERROR kept in FAULTS) until the new edge
    latched = [status(s.msg) for s in obs.of(STATUS, after=t_restart + 0.2, before=t_hold)]
    held = [request(s.msg) for s in obs.of(REQUEST, after=t_restart, before=t_hold)]
    assert len(latched) >= 3 and all(state == FAULT_CODE and faults & Fault.BUS_ERROR for state, faults in latched)
    assert len(held) >= 10 and all(r == (0.0, False) for r in held)
    assert max(map(abs, again.torques)) > 0.0 and again.t_status > again.t_edge
    print(f"\n"
          f"bus-off: {n_active} active request(s) after the error frame ({n_ramp} from the tick that saw it: "
          f"{[round(t, 2) for t, _ in ramp[:n_ramp + 1]]} N m), then {len(reqs) - n_active} inactive "
          f"zero ones; status FAULT after {n_st} frame(s), FAULTS {sorted({fault_names(f) for _, f in sts[n_st:]})}; "
          f"link log {1e3 * (off_line.t - t_busoff):+.0f} ms from the frame\n"
          f"restart: FAULT latched for {len(latched)} status frames (FAULTS {sorted({fault_names(f) for _, f in latched})}); "
          f"re-engage: first active request {1e3 * (again.t_active - again.t_edge):.0f} ms after the edge frame "
          f"(try {again.tries}), max |T| {max(map(abs, again.torques)):.2f} N m; first engage try {first.tries}")
