"""Building blocks for tests on a real SocketCAN bus (``vcan`` from tests/conftest.py).

- ``open_bus(**kwargs)``: a python-can socketcan Bus on the vcan, shut down after the test.
- ``spawn(*argv)`` / ``spawn_python(*args)``: a child process (the latter with this
  interpreter, i.e. the venv's python) whose stdout lines are collected as they come;
  killed after the test if still running.
- ``candump(*filters)``: a context manager running ``candump -L`` that returns only once
  candump is receiving (it waits for its own probe frame, see ``PROBE_ID``).
- ``can_tool(*argv)``: run a can-utils command (``cansend vcan0 123#DEADBEEF``) to completion.
- ``iface``: a private vcan interface (not vcan0, which others share), up, deleted after the
  test: for tests that take their interface down (needs CAP_NET_ADMIN: root in the guest).

Frames on vcan0 are shared by every socket on it; on a native vcan other test runs may
be sending too, so filter on IDs and match on data rather than counting everything.
Time bounds are generous: system calls are 20-50x slower inside the guest.
"""

import os
import re
import secrets
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from typing import NamedTuple

import can
import pytest

PROBE_ID = 0x1FFFFFF0
"""Extended ID of the frames ``candump`` sends to itself to learn that it is receiving."""

_CANDUMP_L = re.compile(r"^\((\d+\.\d+)\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F]*)$")


class DumpedFrame(NamedTuple):
    timestamp: float
    iface: str
    arbitration_id: int
    is_extended_id: bool
    data: bytes


def parse_candump_line(line: str) -> DumpedFrame:
    """One ``candump -L`` line (classic data frame) as its fields."""
    m = _CANDUMP_L.match(line)
    if m is None:
        raise ValueError(f"not a candump -L data frame: {line!r}")
    ts, iface, ident, data = m.groups()
    return DumpedFrame(float(ts), iface, int(ident, 16), len(ident) == 8, bytes.fromhex(data))


class Child:
    """A running process; a thread collects its stdout lines, stderr goes to a file."""

    def __init__(self, argv: list[str], env: dict[str, str] | None = None) -> None:
        self.argv = argv
        self._err = tempfile.TemporaryFile(mode="w+")
        self.popen = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=self._err,
            text=True, env=env)
        self.lines: list[str] = []
        self._eof = False
        self._cv = threading.Condition()
        self._reader = threading.Thread(target=self._read, name=f"stdout:{argv[0]}", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self._eof = True
            self._cv.notify_all()

    def wait_until(self, done: Callable[[list[str]], bool], timeout: float = 10.0,
                   what: str = "output") -> list[str]:
        """Block until ``done(lines)``; AssertionError (with the output so far) on timeout/exit."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while not done(self.lines):
                left = deadline - time.monotonic()
                if self._eof or left <= 0:
                    raise AssertionError(
                        f"{self.argv[0]}: no {what} after {timeout} s "
                        f"({'exited' if self._eof else 'running'}); stdout={self.lines!r} "
                        f"stderr={self.stderr()!r}")
                self._cv.wait(left)
            return list(self.lines)

    def expect(self, text: str, timeout: float = 10.0) -> str:
        """The first stdout line containing ``text``, waiting for it if need be."""
        lines = self.wait_until(lambda ls: any(text in s for s in ls), timeout, repr(text))
        return next(s for s in lines if text in s)

    def stderr(self) -> str:
        self._err.seek(0)
        return self._err.read()

    def wait(self, timeout: float = 30.0) -> int:
        """Wait for the process to exit by itself; its return code."""
        rc = self.popen.wait(timeout)
        self._reader.join(timeout)
        return rc

    def stop(self, timeout: float = 10.0) -> int:
        """Terminate (then kill) if still running; the return code."""
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
        rc = self.popen.wait()
        self._reader.join(timeout)
        return rc


@pytest.fixture
def open_bus(vcan: str) -> Iterator[Callable[..., can.BusABC]]:
    """Factory of socketcan Bus objects on the vcan (config files ignored), shut down after."""
    buses: list[can.BusABC] = []

    def _open(**kwargs) -> can.BusABC:
        bus = can.Bus(channel=vcan, interface="socketcan", ignore_config=True, **kwargs)
        buses.append(bus)
        return bus

    yield _open
    for bus in buses:
        bus.shutdown()


@pytest.fixture
def spawn() -> Iterator[Callable[..., Child]]:
    """Factory of child processes ``spawn(*argv, env=None)``; stopped after the test."""
    children: list[Child] = []

    def _spawn(*argv: str, env: dict[str, str] | None = None) -> Child:
        child = Child(list(argv), env)
        children.append(child)
        return child

    yield _spawn
    for child in children:
        child.stop()


@pytest.fixture
def spawn_python(spawn) -> Callable[..., Child]:
    """``spawn_python("-c", code, ...)``: a child running this interpreter (the venv's),
    unbuffered, with the repository on PYTHONPATH."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

    def _spawn_python(*args: str, env: dict[str, str] | None = None) -> Child:
        full = dict(os.environ if env is None else env, PYTHONUNBUFFERED="1")
        full["PYTHONPATH"] = os.pathsep.join(filter(None, [root, full.get("PYTHONPATH")]))
        return spawn(sys.executable, *args, env=full)

    return _spawn_python


def _need_tool(name: str) -> str:
    """The path of a can-utils binary; skip (fail under LATERAL_CAN_REQUIRE_VCAN=1) if absent."""
    path = shutil.which(name)
    if path is None:
        reason = f"{name} not found: apt-get install can-utils"
        if os.environ.get("LATERAL_CAN_REQUIRE_VCAN") == "1":
            pytest.fail(reason, pytrace=False)
        pytest.skip(reason)
    return path


@pytest.fixture
def can_tool() -> Callable[..., subprocess.CompletedProcess]:
    """``can_tool("cansend", "vcan0", "123#DEADBEEF")``: run a can-utils command, check rc 0."""

    def _run(tool: str, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
        return subprocess.run([_need_tool(tool), *args], capture_output=True, text=True,
                              timeout=timeout, check=True)

    return _run


class Candump:
    """Lines of a running ``candump -L``, its own probe frames left out."""

    def __init__(self, child: Child) -> None:
        self.child = child

    @staticmethod
    def _ours(line: str) -> bool:
        return not line.split(" ")[-1].startswith(f"{PROBE_ID:08X}#")

    @property
    def lines(self) -> list[str]:
        return [s for s in self.child.lines if self._ours(s)]

    def frames(self) -> list[DumpedFrame]:
        return [parse_candump_line(s) for s in self.lines]

    def wait(self, count: int, timeout: float = 10.0) -> list[str]:
        """At least ``count`` lines (all of them at that moment)."""
        self.child.wait_until(lambda ls: sum(map(self._ours, ls)) >= count, timeout,
                              f"{count} frame line(s)")
        return self.lines


@pytest.fixture
def candump(vcan: str, spawn, open_bus) -> Callable[..., AbstractContextManager[Candump]]:
    """``with candump() as dump`` / ``candump("2E0:7FF")``: ``candump -L vcan0[,filters]``,
    entered once candump has received a probe frame (extended ID ``PROBE_ID``, random data).
    ``dump.lines`` feed ``cantools decode dbc/lateral_can.dbc`` (stdin) as they are."""

    @contextmanager
    def _candump(*filters: str, timeout: float = 10.0) -> Iterator[Candump]:
        spec = ",".join([vcan, *filters, f"{PROBE_ID:08X}:1FFFFFFF"]) if filters else vcan
        child = spawn(_need_tool("candump"), "-L", spec)
        token = secrets.token_bytes(8)
        probe = can.Message(arbitration_id=PROBE_ID, is_extended_id=True, data=token)
        mark = f"{PROBE_ID:08X}#{token.hex().upper()}"
        tx = open_bus()
        deadline = time.monotonic() + timeout
        while True:
            tx.send(probe)
            try:
                child.wait_until(lambda ls: any(s.endswith(mark) for s in ls), 0.1, "probe")
                break
            except AssertionError:
                if child.popen.poll() is not None or time.monotonic() > deadline:
                    raise
        try:
            yield Candump(child)
        finally:
            child.stop()

    return _candump


def _ip_link(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", "link", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture
def iface(vcan: str) -> Iterator[str]:
    name = f"lcv{os.getpid() % 100000}"
    _ip_link("del", name)
    made = _ip_link("add", "dev", name, "type", "vcan")
    if made.returncode != 0 or _ip_link("set", "up", name).returncode != 0:
        reason = f"cannot create a vcan interface to take down (needs CAP_NET_ADMIN): {made.stderr.strip()}"
        if os.environ.get("LATERAL_CAN_REQUIRE_VCAN") == "1":
            pytest.fail(reason, pytrace=False)
        pytest.skip(reason)
    yield name
    _ip_link("del", name)
