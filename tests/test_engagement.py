"""The engagement state machine: every transition, and properties over arbitrary sequences."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from lateral_can.chain import Mode
from lateral_can.safety.engagement import Engagement, State
from lateral_can.safety.flags import Fault

OK = dict(ready=True, requested=Mode.OFF, mode_ready=True, faults=0, override=False, torque_zero=True)


def run(machine: Engagement, **changes):
    return machine.step(**{**OK, **changes})


def active(mode: Mode = Mode.CASCADE) -> Engagement:
    m = Engagement()
    run(m)                                   # OFF -> READY
    assert run(m, requested=mode).state == State.ACTIVE
    return m


def test_off_until_ready_then_ready_until_engaged():
    m = Engagement()
    assert run(m, ready=False).state == State.OFF
    t = run(m)
    assert (t.state, t.reason, t.mode) == (State.READY, "inputs ready", Mode.OFF)
    assert run(m).reason is None
    t = run(m, requested=Mode.ANGLE)
    assert (t.state, t.mode, t.reason) == (State.ACTIVE, Mode.ANGLE, "engage")


def test_ready_falls_back_to_off_when_inputs_go():
    m = Engagement()
    run(m)
    t = run(m, ready=False)
    assert (t.state, t.reason) == (State.OFF, "inputs not ready")
    assert run(m, ready=False).reason is None


def test_command_already_on_never_engages_by_itself():
    m = Engagement()
    assert run(m, ready=False, requested=Mode.CASCADE).state == State.OFF
    for _ in range(5):
        assert run(m, requested=Mode.CASCADE).state == State.READY
    run(m, requested=Mode.OFF)
    assert run(m, requested=Mode.CASCADE).state == State.ACTIVE


def test_engage_refused_without_mode_inputs_or_under_override():
    m = Engagement()
    run(m)
    t = run(m, requested=Mode.CASCADE, mode_ready=False)
    assert (t.state, t.reason) == (State.READY, "engage refused: inputs not fresh")
    assert run(m, requested=Mode.CASCADE).state == State.READY      # the edge was used up
    run(m)
    t = run(m, requested=Mode.CASCADE, override=True)
    assert (t.state, t.reason) == (State.READY, "engage refused: driver override")


def test_mode_may_change_while_active():
    m = active(Mode.ANGLE)
    t = run(m, requested=Mode.CASCADE)
    assert (t.state, t.mode, t.reason) == (State.ACTIVE, Mode.CASCADE, None)


def test_disengage_and_override_ramp_down_to_ready():
    for changes, reason in ((dict(requested=Mode.OFF), "disengage"),
                            (dict(requested=Mode.CASCADE, override=True), "driver override")):
        m = active()
        t = run(m, torque_zero=False, **changes)
        assert (t.state, t.mode, t.fast, t.reason) == (State.RAMP_DOWN, Mode.OFF, False, reason)
        assert run(m, torque_zero=False, **changes).state == State.RAMP_DOWN
        t = run(m, **changes)
        assert (t.state, t.reason) == (State.READY, "torque at zero")


def test_fault_ramps_fast_and_latches():
    m = active()
    t = run(m, requested=Mode.CASCADE, faults=Fault.STALE, torque_zero=False)
    assert (t.state, t.fast, t.reason) == (State.RAMP_DOWN, True, "fault")
    t = run(m, requested=Mode.CASCADE, faults=0)
    assert (t.state, t.reason) == (State.FAULT, "torque at zero")
    for _ in range(3):                      # the fault is gone, the command still on: latched
        assert run(m, requested=Mode.CASCADE).state == State.FAULT
    run(m, requested=Mode.OFF)
    t = run(m, requested=Mode.CASCADE)
    assert (t.state, t.mode, t.reason) == (State.ACTIVE, Mode.CASCADE, "engage")


def test_fault_during_a_disengage_ramp_turns_it_fast():
    m = active()
    assert not run(m, torque_zero=False).fast
    t = run(m, faults=Fault.EPS, torque_zero=False)
    assert (t.state, t.fast, t.reason) == (State.RAMP_DOWN, True, "fault")
    assert run(m, faults=Fault.EPS, torque_zero=False).reason is None
    assert run(m, faults=Fault.EPS).state == State.FAULT


def test_fault_while_not_active_goes_straight_to_fault():
    for start in (State.OFF, State.READY):
        m = Engagement()
        if start == State.READY:
            run(m)
        t = run(m, ready=start == State.READY, faults=Fault.BAD_FRAMES)
        assert (t.state, t.reason) == (State.FAULT, "fault")
        assert run(m, faults=Fault.BAD_FRAMES).reason is None


def test_leaving_fault_needs_the_fault_gone_and_an_engage_edge():
    m = Engagement()
    run(m, faults=Fault.IMPLAUSIBLE)
    assert run(m, requested=Mode.ANGLE, faults=Fault.IMPLAUSIBLE).state == State.FAULT
    run(m, faults=Fault.IMPLAUSIBLE)
    run(m)
    t = run(m, requested=Mode.ANGLE, mode_ready=False)
    assert (t.state, t.reason) == (State.READY, "engage refused: inputs not fresh")
    m = Engagement()
    run(m, faults=Fault.IMPLAUSIBLE)
    t = run(m, ready=False, requested=Mode.ANGLE)
    assert (t.state, t.reason) == (State.OFF, "engage refused: inputs not fresh")


def test_reset_returns_to_off():
    m = active()
    m.reset()
    assert (m.state, m.mode) == (State.OFF, Mode.OFF)
    assert run(m, requested=Mode.CASCADE).state == State.READY    # the old command is no edge after a reset


STEPS = st.lists(st.fixed_dictionaries(dict(
    ready=st.booleans(), requested=st.sampled_from(list(Mode)), mode_ready=st.booleans(),
    faults=st.sampled_from([0, 0, 0, int(Fault.STALE), int(Fault.BUS_ERROR)]), override=st.booleans(),
    torque_zero=st.booleans())), min_size=1, max_size=60)


@settings(max_examples=1500, deadline=None)
@given(STEPS)
def test_properties_over_arbitrary_sequences(steps):
    m = Engagement()
    prev_state, prev_requested, faulted = State.OFF, Mode.OFF, False
    for s in steps:
        t = m.step(**s)
        edge = s["requested"] != Mode.OFF and prev_requested == Mode.OFF
        # ACTIVE only from an engage edge with everything in order, or by staying ACTIVE
        if t.state == State.ACTIVE:
            assert s["ready"] or prev_state == State.ACTIVE
            assert s["faults"] == 0 and not s["override"] and s["requested"] != Mode.OFF
            assert prev_state == State.ACTIVE or (edge and s["mode_ready"] and s["ready"])
            assert t.mode == s["requested"]
        else:
            assert t.mode == Mode.OFF
        # a fault never lets the state stay ACTIVE; a fault latches until an edge
        if s["faults"]:
            assert t.state in (State.FAULT, State.RAMP_DOWN)
            faulted = True
        if faulted and t.state not in (State.FAULT, State.RAMP_DOWN):
            assert edge
            faulted = False
        # leaving ACTIVE always passes through RAMP_DOWN
        if prev_state == State.ACTIVE:
            assert t.state in (State.ACTIVE, State.RAMP_DOWN)
        if prev_state == State.RAMP_DOWN and s["torque_zero"]:      # the ramp ends when the torque is zero
            assert t.state in (State.READY, State.FAULT)
        assert t.fast == (t.state == State.RAMP_DOWN and m._after_ramp == State.FAULT)
        prev_state, prev_requested = t.state, s["requested"]
