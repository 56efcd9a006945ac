"""The service and the plant emulator as two OS processes on a real SocketCAN vcan0, with
can-utils as the outside client (issue #3): candump sees the torque requests, cantools
decode reads them with our DBC, cansend of a disengage command stops the torque, and
SIGTERM ends the service with an inactive zero-torque request.

Inside the user-mode-Linux guest (.ci/run-socketcan) system calls are ~100x slower and starting
`lateral-can` takes 3-9 s: the checks are counts and orderings, the time bounds generous.
"""

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from lateral_can.can.checksums import lateral_can_checksum
from lateral_can.can.codec import Codec
from lateral_can.can.signal_map import load_interface

pytestmark = pytest.mark.socketcan

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "dbc" / "lateral_can.dbc"
MAP = ROOT / "dbc" / "lateral_can.map.toml"
CANTOOLS = Path(sys.executable).with_name("cantools")
# `python -m lateral_can.cli` has no __main__ guard; call the entry point as the script does.
CLI = "from lateral_can.cli import main; main(prog_name='lateral-can')"
SCENARIO = "ttc-ramp-0.003"
REQUEST, COMMAND, EPS_STATUS = 0x2E0, 0x200, 0x090
EPS_AWAY = (0, 4)                # EPS_STATE off / temporarily unavailable: it takes no request
RATE_HZ = 100.0
COMMAND_PERIOD = 0.050           # LATERAL_COMMAND at 20 Hz
# The outside-client test's map gives LATERAL_COMMAND this timeout (the reference map's is five
# periods, 0.25 s): starting cansend in the guest after the switch stops can take longer than that.
COMMAND_TIMEOUT = 2.0
START_TIMEOUT = 60.0             # two python start-ups on the guest's one CPU
RUN_S = 12                       # `lateral-can run --duration` of the closed-loop test
# Ticks a command frame may take to act: python-can's Notifier reads one frame per loop
# iteration, so a guest short of CPU decodes the ~540 frames/s the car sends a few ms late
# (3 ticks seen with two CPU hogs on the host; 0 otherwise).
FEW_TICKS = 5


def new_codec() -> Codec:
    return Codec(*load_interface(MAP))


def frame(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def check_requests(frames) -> list[tuple[float, bool]]:
    """Decode torque request frames as the EPS does (our codec: checksum, counter +1 per frame);
    each must also be exactly the frame our encoder makes of its values.  (N m, active) each."""
    eps, encoder = new_codec(), new_codec()
    out = []
    for i, f in enumerate(frames):
        assert f.data[7] == lateral_can_checksum(REQUEST, f.data), f"request {i}: bad checksum {f.data.hex()}"
        if i:
            assert f.data[6] & 0xF == (frames[i - 1].data[6] + 1) & 0xF, f"request {i}: counter not +1"
        result, values = eps.decode_signals(frame(REQUEST, f.data), f.timestamp)
        assert result.accepted and values is not None, f"request {i} {f.data.hex()} rejected: {result.reason}"
        torque, active = values["TORQUE_REQUEST"], bool(values["REQUEST_ACTIVE"])
        encoder.set_tx_counter("STEER_TORQUE_REQUEST", values["COUNTER"])
        assert bytes(encoder.encode_torque(torque, active).frame.data) == f.data
        out.append((torque, active))
    return out


def wait_stderr(child, text: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while text not in child.stderr():
        assert child.popen.poll() is None and time.monotonic() < deadline, (
            f"no {text!r} on stderr after {timeout} s: {child.stderr()!r}")
        time.sleep(0.05)


def wait_for(dump, done, timeout: float, what: str, *children):
    """Poll the dump's frames until ``done(frames)`` is true or not None; return its value.
    On timeout the message has the children's stderr (the service's tick statistics)."""
    deadline = time.monotonic() + timeout
    while True:
        frames = dump.frames()
        value = done(frames)
        if value is not None and value is not False:
            return value
        assert time.monotonic() < deadline, (f"{what}: not seen within {timeout} s ({len(frames)} frames); "
                                             + "; ".join(c.stderr()[-1500:] for c in children))
        time.sleep(0.05)


def is_active(f) -> bool:
    return f.arbitration_id == REQUEST and bool(f.data[2] & 1)


def start_service(spawn_python, vcan: str, *args: str):
    """`lateral-can run` on the vcan, returned once its loop is ticking."""
    service = spawn_python("-c", CLI, "run", "--interface", "socketcan", "--channel", vcan, *args)
    wait_stderr(service, "running:", START_TIMEOUT)
    return service


def start_car(spawn_python, vcan: str, *args: str):
    """`lateral-can emulate` of the scenario on the vcan, returned once it is about to send."""
    car = spawn_python("-c", CLI, "emulate", "-s", SCENARIO, "--interface", "socketcan", "--channel", vcan, *args)
    wait_stderr(car, "emulating", START_TIMEOUT)
    return car


def test_service_and_emulator_close_the_loop_and_cantools_decodes_the_requests(vcan, spawn_python, candump):
    # The service ticks before the car speaks (so the inactive -> active change is seen); it runs
    # 12 s rather than 6 because the car's start-up in the guest (4-9 s) comes out of that time.
    # The car outlasts the service (where it starts fast too) and is stopped by SIGTERM after it.
    with candump(f"{REQUEST:03X}:7FF", f"{COMMAND:03X}:7FF") as dump:
        t0 = time.monotonic()
        service = start_service(spawn_python, vcan, "--duration", str(RUN_S))
        t_service = time.monotonic() - t0
        car = start_car(spawn_python, vcan, "--duration", "30")
        t_car = time.monotonic() - t0 - t_service
        assert service.wait(START_TIMEOUT + RUN_S) == 0, service.stderr()
        time.sleep(0.2)
        assert car.stop() == 0, car.stderr()   # SIGTERM: the car stops early, cleanly
    dumped = dump.frames()
    frames = [f for f in dumped if f.arbitration_id == REQUEST]
    values = check_requests(frames)
    print(f"\nservice: {service.stderr()}car: {car.stderr()}")

    # about 100 Hz for RUN_S seconds: a request per tick and the final inactive one
    n, span = len(frames), frames[-1].timestamp - frames[0].timestamp
    rate = (n - 1) / span
    print(f"start-up: service {t_service:.1f} s, car {t_car:.1f} s; {n} requests in {span:.3f} s: {rate:.1f} Hz")
    assert 0.5 * RUN_S * RATE_HZ <= n <= RUN_S * RATE_HZ + 1
    assert 0.5 * RATE_HZ <= rate <= 1.05 * RATE_HZ, "absolute deadlines: late ticks are skipped, never bunched"

    # inactive zero torque until the car's sensors and cascade command arrive, then active to the end
    first = next(i for i, (_, active) in enumerate(values) if active)
    # the scenario's driver switches cascade on 0.1 s into the drive (an engage edge after "off")
    commands = [f for f in dumped if f.arbitration_id == COMMAND]
    first_command = next(f for f in commands if f.data[0] & 3 == 2)
    assert commands[0].data[0] & 3 == 0, "the switch is off first: the service engages on the edge"
    before = [f for f in frames if f.timestamp < first_command.timestamp]
    engaged = [active for _, active in values[first:-1]]
    print(f"{len(before)} requests before the first command frame; first active request #{first}, "
          f"{frames[first].timestamp - first_command.timestamp:.3f} s after it; "
          f"active after it: {sum(engaged)}/{len(engaged)}")
    assert len(before) >= 20 and first >= len(before)
    assert frames[first].timestamp - first_command.timestamp < 1.0
    assert all(v == (0.0, False) for v in values[:first])
    # engaged to the end, but for the EPS dropping out when the guest is too slow to send every
    # request within 30 ms (it does under host load: 10-30 % missed ticks): then the service
    # sends inactive zero torque until the EPS is back (docs/safety.md)
    assert sum(engaged) >= 0.75 * len(engaged) and len(engaged) >= RATE_HZ
    assert values[-1] == (0.0, False) and values[-2][1], "engaged to the end; the last request is off"
    torques = [t for t, active in values[first:-1] if active]
    print(f"torque requests: max |T| {max(map(abs, torques)):.2f} N m")
    assert max(map(abs, torques)) > 0.05, "the controller steers the curve ramp"
    assert "0 torque requests rejected" in car.stderr(), car.stderr()

    # the outside client: cantools decode with our DBC reads the same values from candump's lines
    lines = [s for s in dump.lines if f" {REQUEST:03X}#" in s]
    decoded = subprocess.run([str(CANTOOLS), "decode", "--single-line", str(DBC)], input="\n".join(lines) + "\n",
                             capture_output=True, text=True, check=True, timeout=120).stdout
    found = re.findall(r"STEER_TORQUE_REQUEST\(TORQUE_REQUEST: (\S+) N m, REQUEST_ACTIVE: (\d), COUNTER: (\d+), "
                       r"CHECKSUM: (\d+)\)", decoded)
    assert len(found) == n, decoded[-2000:]
    for (cli_torque, cli_active, cli_counter, cli_checksum), (torque, active), f in zip(found, values, frames):
        assert float(cli_torque) == pytest.approx(torque, abs=1e-9) and int(cli_active) == active
        assert int(cli_counter) == f.data[6] & 0xF and int(cli_checksum) == f.data[7]


class Switch:
    """The driver's switch as an outside client: LATERAL_COMMAND frames at 20 Hz from a thread
    (python-can), counter and checksum from our codec: MODE=0 for OFF_FRAMES frames, then MODE=2
    (the service engages on the switch going from off to on, never on a switch found on).  ``stop()`` returns right after
    the next frame, so a frame sent then follows the last one closely."""

    def __init__(self, bus: can.BusABC, codec: Codec) -> None:
        self.bus = bus
        self.codec = codec
        self.sent: list[bytes] = []
        self._last = threading.Event()
        self._thread = threading.Thread(target=self._run, name="engage", daemon=True)
        self._thread.start()

    OFF_FRAMES = 3

    def _run(self) -> None:
        t = time.monotonic()
        n = 0
        while True:
            mode = 0 if n < self.OFF_FRAMES else 2
            n += 1
            data = bytes(self.codec.encode_signals("LATERAL_COMMAND", {"MODE": mode}).frame.data)
            self.bus.send(frame(COMMAND, data))
            self.sent.append(data)
            if self._last.is_set():
                return
            t += COMMAND_PERIOD
            time.sleep(max(t - time.monotonic(), 0.0))

    def stop(self) -> None:
        self._last.set()
        self._thread.join(10.0)
        assert not self._thread.is_alive()


def long_command_timeout_map(directory: Path) -> Path:
    """The reference map with LATERAL_COMMAND's timeout at COMMAND_TIMEOUT, written to `directory`."""
    text = MAP.read_text()
    text = text.replace('dbc = "lateral_can.dbc"', f'dbc = "{DBC}"')
    text = text.replace("[messages.LATERAL_COMMAND]\n", f"[messages.LATERAL_COMMAND]\ntimeout = {COMMAND_TIMEOUT}\n")
    assert f"timeout = {COMMAND_TIMEOUT}" in text and str(DBC) in text
    path = directory / "long_command_timeout.map.toml"
    path.write_text(text)
    return path


def test_outside_client_engages_cansend_disengages_and_sigterm_ends_with_zero_torque(vcan, spawn_python, candump,
                                                                                     open_bus, can_tool, tmp_path):
    """One car (--no-commands) and one service for three checks: the switch engages, cansend's
    disengage frame stops the torque within a few ticks, and after re-engaging, SIGTERM ends the
    service with an inactive zero-torque request and exit status 0."""
    codec = new_codec()
    with candump(f"{REQUEST:03X}:7FF", f"{COMMAND:03X}:7FF", f"{EPS_STATUS:03X}:7FF") as dump:
        # a straight road (sac-sine-9's): between the engagements nobody steers, and on the curved
        # SCENARIO the car could leave the camera's range, so that a re-engage was refused (stale path)
        car = start_car(spawn_python, vcan, "--no-commands", "--duration", "60", "-s", "sac-sine-9")
        service = start_service(spawn_python, vcan, "--set", f"dbc.map={long_command_timeout_map(tmp_path)}")
        wait_for(dump, lambda fs: sum(f.arbitration_id == REQUEST for f in fs) >= 30, 30.0, "requests", car, service)
        switch = Switch(open_bus(), codec)
        try:
            wait_for(dump, lambda fs: sum(map(is_active, fs)) >= 50, 30.0, "50 active requests", car, service)
        finally:
            switch.stop()
        off = bytes(codec.encode_signals("LATERAL_COMMAND", {"MODE": 0}).frame.data)
        can_tool("cansend", vcan, f"{COMMAND:03X}#{off.hex().upper()}")
        at = wait_for(dump, lambda fs: next((i for i, f in enumerate(fs) if f.arbitration_id == COMMAND
                                             and f.data == off), None), 30.0, "the disengage frame", car, service)
        wait_for(dump, lambda fs: sum(f.arbitration_id == REQUEST and not is_active(f) for f in fs[at:]) >= 30,
                 30.0, "30 inactive requests after the disengage frame", car, service)
        # the driver waits a moment before switching on again: the EPS may still be recovering (0.5 s)
        # from a request it timed out, and an engage edge it refuses is used up (docs/safety.md)
        time.sleep(1.0)
        reengage = Switch(open_bus(), codec)
        try:
            wait_for(dump, lambda fs: sum(map(is_active, fs[at:])) >= 30, 30.0, "30 active requests again",
                     car, service)
            service.popen.send_signal(signal.SIGTERM)
            assert service.wait(30.0) == 0, service.stderr()
        finally:
            reengage.stop()
        time.sleep(0.3)
    dumped = dump.frames()
    assert car.popen.poll() is None, "the car ran throughout"
    requests = [f for f in dumped if f.arbitration_id == REQUEST]
    values = check_requests(requests)

    # engage: inactive zero torque until the first MODE=2 frame (after the switch's MODE=0 ones), then active
    # without a gap
    commands = [f for f in dumped if f.arbitration_id == COMMAND]
    assert [f.data for f in commands] == switch.sent + [off] + reengage.sent
    assert off[6] & 0xF == (switch.sent[-1][6] + 1) & 0xF and off[0] & 3 == 0, "MODE=0, the next counter"
    n_on = len(switch.sent)
    t_first = commands[Switch.OFF_FRAMES].timestamp
    t_last, t_off = commands[n_on - 1].timestamp, commands[n_on].timestamp
    before = [f for f in requests if f.timestamp < t_first]
    engaged = [f for f in requests if t_first <= f.timestamp < t_off]
    after = [f for f in requests if t_off < f.timestamp < commands[n_on + 1].timestamp]
    assert len(before) >= 20 and all(f.data[:3] == b"\0\0\0" for f in before), "inactive until engaged"
    to_active = next(i for i, f in enumerate(engaged) if is_active(f))
    engage_rate = (n_on - 1) / (t_last - commands[0].timestamp)
    print(f"\nengage frames: {n_on} at {engage_rate:.1f} Hz; {to_active} inactive request(s) after the first")
    # Engaged up to the disengage frame: every request active, except while the EPS said it takes none
    # (a guest short of CPU can send a request late enough for the EPS to time it out: then it is
    # unavailable for its recovery time, and the service, still engaged, sends inactive zero torque).
    eps = [(f.timestamp, f.data[4] & 7) for f in dumped if f.arbitration_id == EPS_STATUS]
    assert len(eps) >= 100, "candump saw the car's EPS_STATUS"

    def eps_away(t: float) -> bool:
        return any(t - 0.1 <= ts <= t and state in EPS_AWAY for ts, state in eps)

    inactive = [f for f in engaged[to_active:] if not is_active(f)]
    print(f"{len(inactive)} of {len(engaged) - to_active} requests inactive while engaged, the EPS away")
    assert to_active <= FEW_TICKS and all(eps_away(f.timestamp) for f in inactive), (
        f"engaged up to the disengage frame ({t_off - t_last:.3f} s after the last engage frame): {service.stderr()}")

    # disengage: the frame, not the command timeout, ends it (the last engage frame is still fresh)
    assert t_off - t_last < COMMAND_TIMEOUT, f"disengage {t_off - t_last:.3f} s after the last engage frame"
    ticks = next(i for i, f in enumerate(after) if not is_active(f))
    print(f"disengage frame {t_off - t_last:.3f} s after the last engage frame; {ticks} active request(s) "
          f"after it, inactive {after[ticks].timestamp - t_off:.3f} s after it; {len(after)} requests while off")
    assert ticks <= FEW_TICKS, "within a few ticks"
    assert after[ticks].timestamp < t_last + COMMAND_TIMEOUT, "before the command timeout would have ended it"
    assert len(after) - ticks >= 30 and all(f.data[:3] == b"\0\0\0" for f in after[ticks:]), (
        "then every request inactive with zero torque")

    # SIGTERM while engaged: one more tick, then the inactive zero-torque request is the last frame
    assert values[-1] == (0.0, False), "the last frame is an inactive zero-torque request"
    # The request before it is active, unless the EPS had just timed out a late one (as above) or the
    # service logged a fault after its last engagement (inputs a guest short of CPU delivered late).
    log = service.stderr()
    faulted = "state ACTIVE" in log and "fault" in log[log.rfind("state ACTIVE"):]
    assert values[-2][1] or eps_away(requests[-2].timestamp) or faulted, f"engaged when the signal came: {log}"
    assert "total:" in service.stderr()
    print(f"{len(requests)} requests; the last {requests[-1].timestamp - requests[-2].timestamp:.4f} s after "
          f"the one before")
