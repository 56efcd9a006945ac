"""The service's whole life cycle on a real SocketCAN vcan0, as systemd would run it (issue #7):
started with NOTIFY_SOCKET, WATCHDOG_USEC and STATE_DIRECTORY; READY=1 only once the emulated car's
frames flow; WATCHDOG=1 at half the interval; SIGTERM ends it with STOPPING=1, exit 0 and an inactive
zero-torque request as the last frame candump sees; a restart picks up the learned state it saved.

NOTIFY_SOCKET is an abstract unix socket ('@name'): the guest's root file system is the host's.
Time bounds are generous (system calls are 20-50x slower in the guest): counts and orderings.
"""

import os
import re
import signal
import socket
import statistics
import threading
import time

import pytest

from lateral_can.control.ttc_abs import ABSTracker
from lateral_can.persistence import STATE_FILE, decode
from test_service_vcan import CLI, REQUEST, START_TIMEOUT, check_requests, start_car, wait_for, wait_stderr

pytestmark = pytest.mark.socketcan

WATCHDOG_S = 1.0          # WATCHDOG_USEC: pings every 0.5 s
RUN_AFTER_READY = 8.0     # s of pings watched


class NotifySocket:
    """An abstract AF_UNIX datagram socket standing in for systemd; a thread timestamps each message."""

    def __init__(self) -> None:
        self.name = f"lateral-can-vcan-test-{os.getpid()}-{time.monotonic_ns()}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name)
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def wait(self, prefix: str, timeout: float, child) -> float:
        deadline = time.monotonic() + timeout
        while True:
            hit = next((t for t, m in list(self.messages) if m.startswith(prefix)), None)
            if hit is not None:
                return hit
            assert time.monotonic() < deadline and child.popen.poll() is None, (
                f"no {prefix!r} within {timeout} s; got {[m for _, m in self.messages][-5:]}; {child.stderr()[-1500:]}")
            time.sleep(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def start_service(spawn_python, vcan, notify: NotifySocket, state_dir):
    env = dict(os.environ, NOTIFY_SOCKET="@" + notify.name, WATCHDOG_USEC=str(int(WATCHDOG_S * 1e6)),
               STATE_DIRECTORY=str(state_dir))
    service = spawn_python("-c", CLI, "run", "--interface", "socketcan", "--channel", vcan, env=env)
    wait_stderr(service, "running:", START_TIMEOUT)
    return service


def test_start_ready_watchdog_sigterm_and_restart_with_the_learned_state(vcan, spawn_python, candump, tmp_path):
    state_dir = tmp_path / "state"
    notify = NotifySocket()
    try:
        with candump(f"{REQUEST:03X}:7FF") as dump:
            service = start_service(spawn_python, vcan, notify, state_dir)
            time.sleep(1.0)
            assert not any(m.startswith("READY=1") for _, m in notify.messages), "no READY while the car is silent"
            assert any(m.startswith("EXTEND_TIMEOUT_USEC=") for _, m in notify.messages), "start timeout extended"
            assert any(m.startswith("STATUS=waiting for inputs") for _, m in notify.messages)
            car = start_car(spawn_python, vcan, "--duration", "60")
            t_ready = notify.wait("READY=1", START_TIMEOUT, service)
            wait_for(dump, lambda fs: sum(bool(f.data[2] & 1) for f in fs) >= 100, 30.0, "100 active requests",
                     car, service)
            time.sleep(max(0.0, t_ready + RUN_AFTER_READY - time.monotonic()))
            t_term = time.monotonic()
            service.popen.send_signal(signal.SIGTERM)
            assert service.wait(30.0) == 0, service.stderr()
            time.sleep(0.3)
        msgs = list(notify.messages)
        first_log = service.stderr()
        requests = [f for f in dump.frames() if f.arbitration_id == REQUEST]
        values = check_requests(requests)
        print(f"\nservice: {first_log}")

        # READY once, after the car's frames; pings every 0.5 s only after it; STOPPING last
        kinds = [m.split("=")[0] for _, m in msgs]
        assert kinds.count("READY") == 1 and kinds[-1] == "STOPPING"
        ready = kinds.index("READY")
        assert "WATCHDOG" not in kinds[:ready] and "EXTEND_TIMEOUT_USEC" not in kinds[ready:]
        pings = [t for t, m in msgs if m == "WATCHDOG=1"]
        gaps = [b - a for a, b in zip(pings, pings[1:])]
        expected = (t_term - t_ready) / (WATCHDOG_S / 2)
        print(f"{len(pings)} pings in {t_term - t_ready:.1f} s after READY (expected {expected:.1f}); gaps median "
              f"{statistics.median(gaps):.3f} s, min {min(gaps):.3f} s, max {max(gaps):.3f} s")
        assert len(pings) >= 0.6 * expected and len(pings) <= expected + 2
        assert min(gaps) >= WATCHDOG_S / 2 - 0.05, "never more often than half the interval"
        assert WATCHDOG_S / 2 - 0.05 <= statistics.median(gaps) <= 0.75 * WATCHDOG_S
        statuses = [m for _, m in msgs if m.startswith("STATUS=ACTIVE cascade")]
        assert statuses and "bus up" in statuses[-1]

        # SIGTERM: the last frame candump saw is an inactive zero-torque request, after active ones
        assert values[-1] == (0.0, False) and any(active for _, active in values[:-1])
        assert "learned state saved to" in first_log and "total:" in first_log.splitlines()[-1]

        saved = decode((state_dir / STATE_FILE).read_bytes())
        learned = saved["blocks"]["ttc"]["values"]
        print(f"learned: {learned}")
        assert learned["p_hat"] != ABSTracker().p_nominal, "the drive adapted 1/b2"

        # restart (the car still driving): the learned state is loaded before the first tick
        restart = start_service(spawn_python, vcan, notify, state_dir)
        wait_stderr(restart, "learned state loaded from", 10.0)
        line = next(s for s in restart.stderr().splitlines() if "learned state loaded from" in s)
        assert all(f"{k}={v:.6g}" in line for k, v in learned.items()), line
        assert re.search(r"running: abs \+ vg_smc", restart.stderr())
        restart.popen.send_signal(signal.SIGTERM)
        assert restart.wait(30.0) == 0, restart.stderr()
        car.stop()
    finally:
        notify.close()
