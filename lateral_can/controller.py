"""One tick of the product, shared by the service, sim and replay (pure).

    role store --InputReader--> TickInput --Supervisor.before--> mode, adapt
               --Chain.step--> ChainOutput --Supervisor.after--> the torque to send

The shell passes the tick's time, its lateness and the bus state; it encodes and sends
the result.  The chain's integrators and adaptive laws run only while ACTIVE.
"""

from __future__ import annotations

from typing import NamedTuple

from .can.codec import RoleStore
from .chain import Chain, ChainInput, ChainOutput, ChainParams
from .inputs import InputReader, TickInput
from .numeric import new_tuple
from .safety.supervisor import SafetyOutput, SafetyParams, Supervisor


class TickResult(NamedTuple):
    inp: TickInput
    out: ChainOutput
    safety: SafetyOutput


class Controller:
    def __init__(self, store: RoleStore, chain: ChainParams = ChainParams(),
                 safety: SafetyParams = SafetyParams()) -> None:
        self.chain = Chain(chain)
        self.supervisor = Supervisor(safety, chain.vehicle)
        self.reader = InputReader(store)
        self.sent = 0.0          # N m, the last torque sent (stands for the applied torque if the car reports none)

    def reset(self) -> None:
        self.chain.reset()
        self.supervisor.reset()
        self.sent = 0.0

    def step(self, t: float, dt: float, lateness: float = 0.0, bus_ok: bool = True,
             bad_frames: bool = False) -> TickResult:
        inp = self.reader.read(t, self.sent)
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
