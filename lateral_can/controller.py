"""One tick of the product, shared by the service, sim and replay (pure).

    role store --InputReader--> TickInput --Supervisor.before--> mode, adapt
               --Chain.step--> ChainOutput --Supervisor.after--> the torque to send

The shell passes the tick's time, its lateness, the bus state and the messages the codec
has seen `bad_limit` bad frames of in a row; it encodes and sends the result.  Only a
message that carries a role the requested mode needs faults the tick (a camera's path
error out of range does not matter in angle mode).  The chain's integrators and
adaptive laws run only while ACTIVE.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import NamedTuple

from .can.codec import RoleStore
from .can.signal_map import SignalMap
from .chain import Chain, ChainInput, ChainOutput, ChainParams, Mode
from .inputs import InputReader, TickInput
from .numeric import new_tuple
from .safety.supervisor import SafetyOutput, SafetyParams, Supervisor


class TickResult(NamedTuple):
    inp: TickInput
    out: ChainOutput
    safety: SafetyOutput


class Controller:
    def __init__(self, store: RoleStore, chain: ChainParams = ChainParams(), safety: SafetyParams = SafetyParams(),
                 signal_map: SignalMap | None = None) -> None:
        """`signal_map`: which message carries each role (for the bad-frame check; None: none checked)."""
        self.chain = Chain(chain)
        self.supervisor = Supervisor(safety, chain.vehicle)
        self.reader = InputReader(store)
        self.sent = 0.0          # N m, the last torque sent (stands for the applied torque if the car reports none)
        self._ready = False      # the estimation inputs were fresh at the last tick
        messages = {n: r.message for n, r in signal_map.roles.items()} if signal_map is not None else {}
        self._needed = {mode: frozenset(messages[r] for r in self.reader.needed(mode) if r in messages)
                        for mode in Mode}

    def reset(self) -> None:
        self.chain.reset()
        self.supervisor.reset()
        self.sent = 0.0
        self._ready = False

    def step(self, t: float, dt: float, lateness: float = 0.0, bus_ok: bool = True,
             faulted: Collection[str] = ()) -> TickResult:
        inp = self.reader.read(t, self.sent)
        if inp.estimation_ready and not self._ready:      # inputs back after a gap: the estimates are stale
            self.chain.ekf.reset()
            self.chain.smo.reset()
            self.supervisor.health.reset()
        self._ready = inp.estimation_ready
        bad_frames = bool(faulted) and not self._needed[inp.requested].isdisjoint(faulted)
        decision = self.supervisor.before(dt, inp, lateness, bus_ok, bad_frames)
        c = inp.chain
        if c.mode != decision.mode:
            c = new_tuple(ChainInput, (*c[:9], decision.mode, *c[10:]))
        out = self.chain.step(dt, c, decision.adapt)
        safety = self.supervisor.after(dt, out)
        if safety.reset_estimators:
            self.chain.ekf.reset()
            self.chain.smo.reset()
        self.sent = safety.torque
        return new_tuple(TickResult, (inp, out, safety))
