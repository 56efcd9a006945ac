"""The engagement state machine: when torque may be sent (pure).

    OFF --ready--> READY --engage edge, mode inputs fresh, no override--> ACTIVE
    ACTIVE --disengage | override--> RAMP_DOWN --torque at zero--> READY
    any --fault--> FAULT (from ACTIVE / RAMP_DOWN through a fast RAMP_DOWN)
    FAULT --faults gone and a new engage edge--> ACTIVE (or READY if the mode's inputs are not fresh)
    READY --not ready--> OFF

An *engage edge* is the command's mode going from off to angle or cascade, both seen
fresh: a command that was already on when the service became ready, that stayed on
through an override or a fault, or that comes back on after the command message was
lost (None: stale; it disengages like off), never engages by itself.  Torque may be non-zero only in ACTIVE
and RAMP_DOWN; the torque gate does the ramp (``fast`` for a fault: zero within 3 ticks).
"""

from __future__ import annotations

import enum
from typing import NamedTuple

from ..chain import Mode
from ..numeric import new_tuple


class State(enum.IntEnum):
    OFF = 0          # inputs missing or invalid: nothing to control with
    READY = 1        # inputs fresh and valid, waiting for an engage command
    ACTIVE = 2       # torque requests sent
    RAMP_DOWN = 3    # leaving ACTIVE: torque ramping to zero, then READY or FAULT
    FAULT = 4        # latched until the faults are gone and a new engage arrives


# The members as module constants: a member looked up on its Enum class costs about 0.3 us
# in CPython 3.11, a module global 0.02 us (the state machine runs every tick).
OFF, READY, ACTIVE, RAMP_DOWN, FAULT = State
_MODE_OFF = Mode.OFF


class Transition(NamedTuple):
    state: State
    mode: Mode          # the mode the chain runs in (OFF unless ACTIVE)
    fast: bool          # RAMP_DOWN toward FAULT: the 3-tick ramp
    reason: str | None  # why the state changed at this tick (None: it did not)


class Engagement:
    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.state = OFF
        self.mode = _MODE_OFF
        self._after_ramp = READY
        self._last_requested: Mode | None = None

    def step(self, ready: bool, requested: Mode | None, mode_ready: bool, faults: int, override: bool,
             torque_zero: bool) -> Transition:
        """One tick.  `ready`: the estimation inputs are fresh and valid; `requested`: the command's
        mode (None while the command is stale); `mode_ready`: the requested mode's inputs are fresh;
        `faults`: Fault bits present now; `torque_zero`: the gate's last output was zero."""
        edge = requested is not None and requested != _MODE_OFF and self._last_requested == _MODE_OFF
        self._last_requested = requested
        if requested is None:
            requested = _MODE_OFF
        state, reason = self.state, None
        if state == ACTIVE:
            if faults:
                state, reason, self._after_ramp = RAMP_DOWN, "fault", FAULT
            elif override:
                state, reason, self._after_ramp = RAMP_DOWN, "driver override", READY
            elif requested == _MODE_OFF:
                state, reason, self._after_ramp = RAMP_DOWN, "disengage", READY
            else:
                self.mode = requested
        elif state == RAMP_DOWN:
            if faults and self._after_ramp != FAULT:
                reason, self._after_ramp = "fault", FAULT
            if torque_zero:
                state, reason = self._after_ramp, reason or "torque at zero"
        elif faults:
            if state != FAULT:
                state, reason = FAULT, "fault"
        elif state == FAULT:
            if edge:
                state, reason = self._engage(ready, requested, mode_ready, override, fallback=READY)
        elif not ready:
            if state != OFF:
                state, reason = OFF, "inputs not ready"
        elif state == OFF:
            state, reason = READY, "inputs ready"
        elif edge:
            state, reason = self._engage(ready, requested, mode_ready, override, fallback=READY)
        if state != ACTIVE:
            self.mode = _MODE_OFF
        self.state = state
        return new_tuple(Transition, (state, self.mode, state == RAMP_DOWN and self._after_ramp == FAULT,
                                      reason))

    def fault(self) -> Transition:
        """A fault found after the chain ran (estimators, the chain's own output): the same
        transition as a fault at the start of the tick."""
        state = self.state
        if state in (ACTIVE, RAMP_DOWN):
            state = RAMP_DOWN
            self._after_ramp = FAULT
        else:
            state = FAULT
        changed = state != self.state
        self.state, self.mode = state, _MODE_OFF
        return new_tuple(Transition, (state, _MODE_OFF, state == RAMP_DOWN, "fault" if changed else None))

    def _engage(self, ready: bool, requested: Mode, mode_ready: bool, override: bool,
                fallback: State) -> tuple[State, str]:
        if not ready or not mode_ready:
            return (fallback if ready else OFF), "engage refused: inputs not fresh"
        if override:
            return fallback, "engage refused: driver override"
        self.mode = requested
        return ACTIVE, "engage"
