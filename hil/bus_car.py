"""The emulated car on a CAN bus: sensor samples go out as frames, torque requests come in.

It speaks the vehicle interface (a DBC and its signal map) exactly as a car would:
every message with its counter and checksum at its own rate; the torque request is
taken only from frames that pass the same counter/checksum checks an EPS makes.  It
uses the interface's codec (lateral_can.can), never the controller.

`advance(t)` is pure stepping (used by tests and by a step-locked demo); `run()` is
the task that does it on a timer every `step` seconds.

A scenario's `faults` (hil.faults) act on the frames advance() returns; during an
`eps_fault` the EPS ignores torque requests (receive() does not pass them to the plant,
which keeps the last one from before the fault and times it out).  Without faults the
frames are exactly those of the plain car.

`tap(msg, t)` (optional) sees every frame the car puts on the bus and every frame it
receives, with the car's time (plant time: s since run() started): what a recorder
beside the car would log (`lateral-can emulate --log`).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Mapping
from pathlib import Path

import can

from lateral_can.can.codec import Codec
from lateral_can.can.signal_map import REFERENCE_MAP as DEFAULT_MAP
from lateral_can.can.signal_map import load_interface

from .faults import FaultInjector, parse_faults
from .plant import Emulator, EmulatorParams



class BusCar:
    def __init__(self, spec: Mapping, bus: can.BusABC, params: EmulatorParams = EmulatorParams(), seed: int = 0,
                 signal_map: Path = DEFAULT_MAP, commands: bool = True,
                 tap: Callable[[can.Message, float], None] | None = None) -> None:
        """`commands=False`: the car does not play the driver's switch (LATERAL_COMMAND): another
        client on the bus engages and disengages."""
        db, smap = load_interface(signal_map)
        self.codec = Codec(db, smap)
        self.emu = Emulator(spec, params, seed)
        self.bus = bus
        self.tap = tap
        # role -> (message, signal, DBC units per SI unit) for every single-signal role the map binds
        self._tx = {name: (r.message, r.signals[0], 1.0 / r.scale) for name, r in smap.roles.items()
                    if len(r.signals) == 1 and (commands or not name.startswith("command_"))}
        out = smap.outputs
        self._req_msg = out["torque_request"].message if "torque_request" in out else None
        self._req_sig = out["torque_request"].signal if self._req_msg else None
        self._req_scale = out["torque_request"].scale if self._req_msg else 1.0
        self._act_sig = out["request_active"].signal if "request_active" in out else None
        self.request = (0.0, False, -math.inf)   # value N m, active flag, receive time
        self.status: dict[str, float] = {}       # the controller's last status frame (DBC units), if any
        self._status_msg = out["status_state"].message if "status_state" in out else None
        self.log: list[tuple] | None = None      # (t, truth, request, status) per log_every, when enabled
        self.sent = 0
        self.rejected_requests = 0
        self.ignored_requests = 0                # valid requests the EPS ignored (eps_fault)
        self.send_errors = 0
        faults = parse_faults(spec["faults"]) if spec.get("faults") else ()
        self.faults = FaultInjector(faults, db, smap, seed) if faults else None

    def receive(self, msg: can.Message, t: float) -> None:
        """A frame from the bus at time t: keep it if it is a valid torque request."""
        if self.tap is not None:
            self.tap(msg, t)
        result, values = self.codec.decode_signals(msg, t)
        if values is None:
            if result.message == self._req_msg:
                self.rejected_requests += 1
            return
        if result.message == self._req_msg:
            if self.faults is not None and self.faults.ignores_requests(t):
                self.ignored_requests += 1
                return
            active = bool(values.get(self._act_sig, 0)) if self._act_sig else True
            self.request = (values[self._req_sig] * self._req_scale, active, t)
        elif result.message == self._status_msg:
            self.status = values

    def advance(self, t: float) -> list[can.Message]:
        """Step the plant to t; return the frames due in the interval (sent by run())."""
        res = self.emu.step(t, *self.request)
        frames: dict[tuple[str, float], dict[str, float]] = {}
        tx = self._tx
        for role, ts, value in res.samples:
            spec = tx.get(role)
            if spec is not None:
                frames.setdefault((spec[0], ts), {})[spec[1]] = value * spec[2]
        out = [self.codec.encode_signals(message, values, ts).frame for (message, ts), values in frames.items()]
        return out if self.faults is None else self.faults.apply(out, t)

    def _send(self, frames: list[can.Message], t: float) -> None:
        tap = self.tap
        for frame in frames:
            try:
                self.bus.send(frame, timeout=0.0)
                self.sent += 1
                if tap is not None:
                    tap(frame, t)
            except (can.CanError, OSError):
                self.send_errors += 1

    async def run(self, timer, duration: float, step: float = 0.001, poll: bool = False,
                  log_every: int = 0) -> None:
        """Advance every `step` seconds on `timer` for `duration`; receive by Notifier or by polling.
        `log_every` > 0 appends (t, truth, request, status) to `self.log` every that many steps."""
        if log_every > 0:
            self.log = []
        t0 = timer.time()       # plant time 0; frames and requests carry times relative to it
        notifier = None
        if not poll:
            notifier = can.Notifier(self.bus, [lambda msg: self.receive(msg, timer.time() - t0)],
                                    loop=asyncio.get_running_loop())
        k = 0
        try:
            while (t := k * step) <= duration + 1e-9:
                await timer.wait_until(t0 + t)
                now = timer.time() - t0
                if poll:
                    while (msg := self.bus.recv(timeout=0.0)) is not None:
                        self.receive(msg, now)
                self._send(self.advance(now), now)
                if log_every > 0 and k % log_every == 0:
                    self.log.append((now, self.emu.truth(), self.request, dict(self.status)))
                k += 1
        finally:
            if notifier is not None:
                notifier.stop()
