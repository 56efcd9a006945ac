"""The torque gate: exact limit arithmetic, ports of panda's torque-steering tests, and
property tests over arbitrary tick sequences judged by the independent checker."""

from __future__ import annotations

import math
import os

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from lateral_can.safety.flags import Limit
from lateral_can.safety.torque_gate import (
    CheckState, GateOutput, Tick, TorqueGate, TorqueLimits, check_tick, violations)

NAN, INF = math.nan, math.inf
DT = 0.01
MAX, UP, DOWN, RT, MEAS = Limit.TORQUE_MAX, Limit.TORQUE_RATE_UP, Limit.TORQUE_RATE_DOWN, Limit.TORQUE_RT, Limit.TORQUE_MEASURED
HOLD, RAMP = Limit.OVERRUN_HOLD, Limit.RAMP_DOWN

# Under mutmut every mutant reruns this file: fewer, derandomized examples and no shrinking there.
_MUTMUT = "MUTANT_UNDER_TEST" in os.environ
PROPS = settings(max_examples=150 if _MUTMUT else 600, deadline=None, derandomize=_MUTMUT,
                 database=None if _MUTMUT else settings.default.database,
                 phases=[Phase.explicit, Phase.generate] if _MUTMUT else tuple(Phase),
                 suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=200_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# panda's Toyota limits (opendbc/safety/modes/toyota.h) in EPS counts, frames at 100 Hz
TOYOTA = TorqueLimits(max_torque=1500, rate_up=15 / DT, rate_down=25 / DT, max_rt_delta=450,
                      rt_window=0.25, max_torque_error=350)


def run(gate, ticks):
    return [gate.step(*t) for t in ticks]


def torques(outs):
    return [round(o.torque, 9) for o in outs]


def prime(gate, torque):
    """panda's _set_prev_torque for a motor-torque car: desired_torque_last, rt_torque_last
    and the measured samples all at ``torque``."""
    gate._last = gate._anchor = float(torque)
    gate._ring = [float(torque)] * len(gate._ring)


# ---------------------------------------------------------------- parameters

def test_defaults():
    lim = TorqueLimits()
    assert (lim.max_torque, lim.rate_up, lim.rate_down, lim.max_rt_delta, lim.rt_window,
            lim.max_torque_error, lim.meas_samples, lim.max_dt, lim.fault_ramp_ticks) == (
        42.0, 1000.0, 2000.0, 312.5, 0.25, 10.0, 6, 0.02, 3)
    assert lim.max_rt_delta == 1.25 * lim.rate_up * lim.rt_window


@pytest.mark.parametrize("name", ["max_torque", "rate_up", "rate_down", "max_rt_delta", "rt_window",
                                  "max_torque_error", "max_dt"])
@pytest.mark.parametrize("value", [0.0, -1.0, NAN, INF, "1"])
def test_float_params_validated(name, value):
    with pytest.raises(ValueError, match=f"safety.{name} must be > 0"):
        TorqueLimits(**{name: value})


@pytest.mark.parametrize("name", ["meas_samples", "fault_ramp_ticks"])
@pytest.mark.parametrize("value", [0, -1, 2.0, True])
def test_int_params_validated(name, value):
    with pytest.raises(ValueError, match=f"safety.{name} must be an integer >= 1"):
        TorqueLimits(**{name: value})


def test_smallest_params_accepted():
    lim = TorqueLimits(max_torque=1e-3, rate_up=1, rate_down=1, max_rt_delta=1e-3, rt_window=1e-3,
                       max_torque_error=1e-3, meas_samples=1, max_dt=1e-3, fault_ramp_ticks=1)
    assert TorqueGate(lim).step(DT, 1.0, 0.0, True).torque == pytest.approx(1e-3)


# ---------------------------------------------------------------- the limits, exact numbers

def test_rate_up_following_measured():
    g = TorqueGate()
    outs, meas = [], 0.0
    for _ in range(6):
        o = g.step(DT, 42.0, meas, True)
        outs.append(o)
        meas = o.torque
    assert torques(outs) == [10.0, 20.0, 30.0, 40.0, 42.0, 42.0]
    assert [o.limits for o in outs] == [UP, UP, UP, UP, 0, 0]
    assert all(o.valid and o.request == 42.0 for o in outs)
    assert isinstance(outs[0], GateOutput)


def test_rate_up_negative_and_dt_scaling():
    g = TorqueGate()
    assert g.step(0.005, -42.0, 0.0, True).torque == pytest.approx(-5.0)
    g.reset()
    assert g.step(0.05, -42.0, 0.0, True).torque == pytest.approx(-10.0)      # measured bound first
    g = TorqueGate(TorqueLimits(max_torque_error=100.0))
    assert g.step(0.05, -42.0, 0.0, True).torque == pytest.approx(-20.0)     # dt capped at max_dt


def test_rate_down_and_request_within_limits():
    g = TorqueGate()
    prime(g, 42.0)
    outs = run(g, [(DT, 0.0, 42.0, True)] * 4)
    assert torques(outs) == [22.0, 2.0, 0.0, 0.0]
    assert [o.limits for o in outs] == [DOWN, DOWN, 0, 0]
    prime(g, -42.0)
    outs = run(g, [(DT, -30.0, -42.0, True), (DT, -25.0, -42.0, True), (DT, 0.0, -42.0, True)])
    assert torques(outs) == [-30.0, -25.0, -5.0]
    assert [o.limits for o in outs] == [0, 0, DOWN]


@pytest.mark.parametrize("start, expected, bit", [(5.0, -7.5, UP), (15.0, -2.5, UP), (19.0, -0.5, UP),
                                                   (20.0, 0.0, DOWN), (30.0, 10.0, DOWN)])
def test_crossing_zero(start, expected, bit):
    for sign in (1.0, -1.0):
        g = TorqueGate()
        prime(g, sign * start)
        o = g.step(DT, -sign * 42.0, sign * start, True)
        assert o.torque == pytest.approx(sign * expected, abs=1e-12)
        assert o.limits == bit


def test_crossing_zero_from_zero_is_the_up_rate():
    g = TorqueGate(TorqueLimits(rate_up=3000.0, max_torque_error=100.0))
    assert g.step(DT, -42.0, 0.0, True).torque == -30.0


def test_max_torque():
    g = TorqueGate()
    prime(g, 40.0)
    o = g.step(DT, 50.0, 40.0, True)
    assert (o.torque, o.limits, o.request) == (42.0, MAX, 50.0)
    prime(g, -40.0)
    o = g.step(DT, -1e9, -40.0, True)
    assert (o.torque, o.limits) == (-42.0, MAX)
    g.reset()
    o = g.step(DT, 1e9, 0.0, True)
    assert (o.torque, o.limits) == (10.0, UP)                # the tightest bound is the one reported


def test_distance_to_measured():
    g = TorqueGate()
    outs = run(g, [(DT, 42.0, 0.0, True)] * 3)              # the EPS delivers nothing
    assert torques(outs) == [10.0, 10.0, 10.0]
    assert [o.limits for o in outs] == [UP, MEAS, MEAS]
    prime(g, 30.0)
    g._ring = [15.0] * 6
    o = g.step(DT, 30.0, 15.0, True)
    assert (o.torque, o.limits) == (25.0, MEAS)
    prime(g, 42.0)
    g._ring = [0.0] * 6                                       # far beyond: back by rate_down a tick
    outs = run(g, [(DT, 42.0, 0.0, True)] * 3)
    assert torques(outs) == [22.0, 10.0, 10.0]
    prime(g, -42.0)
    g._ring = [0.0] * 6
    assert torques(run(g, [(DT, -42.0, 0.0, True)] * 2)) == [-22.0, -10.0]


def test_measured_window_is_the_last_six_samples():
    g = TorqueGate(TorqueLimits(max_torque_error=1.0))
    outs = run(g, [(DT, 0.0, 5.0, True), (DT, 0.0, -5.0, True)] + [(DT, 0.0, 0.0, True)] * 3
               + [(DT, 100.0, 0.0, True), (DT, -100.0, 0.0, True), (DT, -100.0, 0.0, True)])
    assert torques(outs) == [0.0] * 5 + [6.0, -6.0, -1.0]
    assert [o.limits for o in outs][5:] == [MEAS, MEAS, MEAS]


def test_nonfinite_measured_counts_as_zero():
    g = TorqueGate()
    prime(g, 30.0)
    o = g.step(DT, 30.0, NAN, True)
    assert (o.torque, o.limits, o.valid) == (30.0, 0, False)      # earlier samples still at 30
    outs = run(g, [(DT, 30.0, INF, True)] * 5 + [(DT, 30.0, -INF, True)] * 2)
    assert torques(outs) == [30.0] * 4 + [10.0, 10.0, 10.0]
    assert not any(o.valid for o in outs)


def test_nonfinite_measured_while_not_allowed_counts_as_zero():
    g = TorqueGate(TorqueLimits(rate_up=3000.0, meas_samples=2))
    g.step(DT, 0.0, NAN, False)
    assert g.step(DT, 42.0, 5.0, True)[:2] == (15.0, MEAS)  # the samples are 0 and 5: bound 5 + 10


def test_realtime_window():
    g = TorqueGate(TorqueLimits(max_rt_delta=25.0, max_torque_error=100.0))
    outs = run(g, [(DT, 42.0, 0.0, True)] * 27)
    assert torques(outs)[:4] == [10.0, 20.0, 25.0, 25.0]
    assert [o.limits for o in outs][:4] == [UP, UP, RT, RT]
    assert torques(outs)[24:] == [25.0, 35.0, 42.0]       # the window restarts at the 25th tick, at 25
    assert outs[23].limits == RT and outs[24].limits == RT and outs[25].limits == UP
    g = TorqueGate(TorqueLimits(max_rt_delta=25.0, max_torque_error=100.0))
    prime(g, -30.0)
    assert g.step(DT, 42.0, 0.0, True).torque == pytest.approx(-10.0)   # toward zero: not the RT limit
    g = TorqueGate(TorqueLimits(max_rt_delta=5.0, max_torque_error=100.0))
    o = g.step(DT, -42.0, 0.0, True)
    assert (o.torque, o.limits) == (-5.0, RT)


def test_realtime_window_restarts_every_window():
    g = TorqueGate(TorqueLimits(max_rt_delta=10.0, max_torque_error=100.0))
    outs = torques(run(g, [(DT, 42.0, 0.0, True)] * 51))
    assert outs[:2] == [10.0, 10.0] and outs[24:27] == [10.0, 20.0, 20.0] and outs[49:] == [20.0, 30.0]
    g = TorqueGate(TorqueLimits(max_rt_delta=25.0, max_torque_error=100.0, max_dt=1.0))
    assert torques(run(g, [(0.25 - 1e-9, 42.0, 0.0, True), (DT, 42.0, 0.0, True)])) == [25.0, 35.0]


def test_realtime_window_restarts_during_a_ramp():
    g = TorqueGate(TorqueLimits(rate_down=100.0, max_rt_delta=25.0, max_torque_error=100.0))
    outs = run(g, [(DT, 42.0, 0.0, True)] * 24 + [(DT, 0.0, 0.0, False)] + [(DT, 42.0, 0.0, True)] * 2)
    assert torques(outs)[23:] == [25.0, 24.0, 34.0, 42.0]   # restarted at 24 on the ramp tick


def test_checker_window_of_exactly_rt_window():
    lim = TorqueLimits(max_rt_delta=25.0, max_torque_error=100.0, max_dt=1.0)
    ticks = [Tick(0.25 - 1e-9, 42.0, 0.0, True), Tick(DT, 42.0, 0.0, True)]
    assert violations(lim, ticks, [25.0, 35.0]) == []


def test_realtime_window_counts_time_not_ticks():
    g = TorqueGate(TorqueLimits(max_rt_delta=25.0, max_torque_error=100.0))
    outs = run(g, [(0.005, 42.0, 0.0, True)] * 52)
    assert torques(outs)[49:] == [25.0, 30.0, 35.0]       # restart at 50 * 5 ms


def test_bounds_beside_zero():
    lim = TorqueLimits(max_rt_delta=25.0, max_torque_error=100.0)
    g = TorqueGate(lim)
    prime(g, -20.0)                                        # the window started at -20: the bound is +25
    assert torques(run(g, [(DT, 42.0, 0.0, True)] * 4)) == [0.0, 10.0, 20.0, 25.0]
    g = TorqueGate(lim)
    prime(g, 0.5)                                          # a small positive start counts in full
    outs = run(g, [(DT, 42.0, 0.5, True)] * 3)
    assert torques(outs) == [10.5, 20.5, 25.5] and outs[2].limits == RT
    g = TorqueGate(TorqueLimits(meas_samples=1))
    outs = run(g, [(DT, -42.0, 0.5, True)] * 2)             # a positive measured torque: bound at -E
    assert torques(outs) == [-10.0, -10.0] and [o.limits for o in outs] == [UP, MEAS]
    g = TorqueGate(lim)
    prime(g, 20.0)                                         # the window started at +20: the bound is -25
    assert torques(run(g, [(DT, -42.0, 0.0, True)] * 4)) == [0.0, -10.0, -20.0, -25.0]
    g = TorqueGate(lim)
    prime(g, 0.5)
    assert torques(run(g, [(DT, -42.0, 0.0, True)] * 3)) == [-9.75, -19.75, -25.0]


def test_ties_name_the_rate_limit_first():
    g = TorqueGate()
    o = g.step(DT, -42.0, 0.0, True)                       # rate and measured both at -10
    assert (o.torque, o.limits) == (-10.0, UP)
    prime(g, 32.0)
    assert g.step(DT, 50.0, 32.0, True)[:2] == (42.0, UP)   # rate and maximum both at 42
    prime(g, -32.0)
    assert g.step(DT, -50.0, -32.0, True)[:2] == (-42.0, UP)
    for sign in (1.0, -1.0):                               # rate, measured and real time all at 10
        assert TorqueGate(TorqueLimits(max_rt_delta=10.0)).step(DT, sign * 42.0, 0.0, True)[:2] == (sign * 10.0, UP)


def test_gate_keeps_its_limits():
    lim = TorqueLimits(max_torque=10.0)
    assert TorqueGate(lim).limits is lim


# ---------------------------------------------------------------- not allowed, faults, holds, bad input

def test_not_allowed_ramps_at_rate_down_then_resets_windows():
    lim = TorqueLimits(max_rt_delta=15.0, max_torque_error=100.0)
    g = TorqueGate(lim)
    run(g, [(DT, 42.0, 0.0, True)] * 25)                  # anchor restarts at 15 at the 25th tick
    o = g.step(DT, 42.0, 0.0, False)
    assert (o.torque, o.limits, o.valid) == (0.0, RAMP, True)
    assert torques(run(g, [(DT, 42.0, 0.0, True)] * 3)) == [10.0, 15.0, 15.0]   # anchor back at 0
    g = TorqueGate()
    prime(g, 42.0)
    outs = run(g, [(DT, 42.0, 42.0, False)] * 3 + [(DT, 0.0, 42.0, False), (DT, 5.0, 42.0, False)])
    assert torques(outs) == [22.0, 2.0, 0.0, 0.0, 0.0]
    assert [o.limits for o in outs] == [RAMP, RAMP, RAMP, 0, RAMP]


def test_not_allowed_with_bad_dt_holds():
    g = TorqueGate()
    prime(g, -42.0)
    for dt in (0.0, -DT, NAN, INF):
        o = g.step(dt, 0.0, 0.0, False)
        assert (o.torque, o.limits, o.valid) == (-42.0, RAMP | HOLD, False)
    assert g.step(DT, 0.0, 0.0, False).torque == -22.0


@pytest.mark.parametrize("rate_down, expected", [(2000.0, [22.0, 2.0, 0.0]), (500.0, [28.0, 14.0, 0.0]),
                                                 (100.0, [28.0, 14.0, 0.0])])
def test_fault_ramp_zero_within_three_ticks(rate_down, expected):
    for sign in (1.0, -1.0):
        g = TorqueGate(TorqueLimits(rate_down=rate_down))
        prime(g, sign * 42.0)
        outs = run(g, [(DT, sign * 42.0, sign * 42.0, False, True)] * 4)
        assert torques(outs) == [sign * t for t in expected] + [0.0]
        assert [o.limits for o in outs] == [RAMP] * 4


def test_fault_ramp_latches_and_ignores_dt():
    g = TorqueGate(TorqueLimits(rate_down=100.0))
    prime(g, 42.0)
    outs = run(g, [(NAN, 0.0, 0.0, False, True), (DT, 0.0, 0.0, False, False), (-1.0, 0.0, 0.0, False)])
    assert torques(outs) == [28.0, 14.0, 0.0]
    assert [o.valid for o in outs] == [False, True, False]
    assert outs[0].limits == RAMP
    prime(g, 30.0)                                         # a new fault after the gate was re-allowed
    g.step(DT, 30.0, 30.0, False, True)
    g.step(DT, 30.0, 30.0, True)
    assert torques(run(g, [(DT, 0.0, 30.0, False, True)] * 3)) == [20.0, 10.0, 0.0]


def test_fault_ramp_is_exactly_zero_at_the_third_tick():
    g = TorqueGate(TorqueLimits(rate_down=100.0))
    prime(g, 35.592)                           # 35.592 - 3 * (35.592 / 3) leaves 3.6e-15 in floats
    outs = run(g, [(DT, 0.0, 0.0, False, True)] * 3)
    assert outs[2].torque == 0.0 and outs[1].torque == pytest.approx(35.592 / 3)
    g = TorqueGate()
    prime(g, 42.0)                             # a dt of inf: the fault step alone, not max_dt's 40 N m
    assert torques(run(g, [(INF, 0.0, 0.0, False, True)] * 3)) == [28.0, 14.0, 0.0]


def test_fault_ramp_escalates_a_normal_ramp_and_one_tick_ramp():
    g = TorqueGate(TorqueLimits(rate_down=100.0))
    prime(g, 42.0)
    outs = run(g, [(DT, 0.0, 0.0, False)] * 2 + [(DT, 0.0, 0.0, False, True)] * 3)
    assert torques(outs) == [41.0, 40.0, 26.666666667, 13.333333333, 0.0]
    g = TorqueGate(TorqueLimits(fault_ramp_ticks=1))
    prime(g, -42.0)
    assert g.step(DT, 0.0, 0.0, False, True).torque == 0.0


def test_hold_keeps_previous_torque():
    g = TorqueGate()
    prime(g, 20.0)
    o = g.step(DT, 42.0, 20.0, True, hold=True)
    assert (o.torque, o.limits, o.request, o.valid) == (20.0, HOLD, 42.0, True)
    prime(g, 30.0)
    g._ring = [0.0] * 6
    o = g.step(DT, 30.0, 0.0, True, hold=True)            # the measured limit still applies
    assert (o.torque, o.limits) == (10.0, HOLD | MEAS)
    prime(g, 30.0)
    o = g.step(DT, 30.0, 30.0, False, hold=True)          # not allowed: the hold yields to the ramp
    assert (o.torque, o.limits) == (10.0, RAMP)
    prime(g, 20.0)
    o = g.step(DT, NAN, 20.0, True, hold=True)
    assert (o.torque, o.limits, o.valid) == (20.0, RAMP | HOLD, False)


@pytest.mark.parametrize("request_", [NAN, INF, -INF])
def test_nonfinite_request_ramps_down(request_):
    g = TorqueGate()
    prime(g, 42.0)
    o = g.step(DT, request_, 42.0, True)
    assert (o.torque, o.limits, o.valid) == (22.0, RAMP | DOWN, False)
    assert o.request is request_ or math.isnan(o.request)
    assert g.step(DT, request_, 42.0, True).limits == RAMP | DOWN
    o = g.step(DT, request_, 42.0, True)
    assert (o.torque, o.limits) == (0.0, RAMP)
    assert g.step(DT, request_, 0.0, False).limits == RAMP


@pytest.mark.parametrize("dt", [0.0, -DT, NAN, INF, -INF])
def test_bad_dt_holds_and_changes_nothing(dt):
    ticks = [(DT, 42.0, 0.0, True)] * 3 + [(DT, -42.0, 3.0, True)] * 30
    ref = torques(run(TorqueGate(TorqueLimits(max_rt_delta=12.0)), ticks))
    g = TorqueGate(TorqueLimits(max_rt_delta=12.0))
    outs = []
    for i, t in enumerate(ticks):
        if i % 4 == 2:
            o = g.step(dt, 99.0, 99.0, True)
            assert (o.torque, o.limits, o.valid) == (outs[-1], HOLD, False)
        outs.append(round(g.step(*t).torque, 9))
    assert outs == ref


def test_reset_gives_a_fresh_gate():
    ticks = [(DT, 42.0 * (-1) ** (i // 7), 5.0 * i - 40.0, i % 11 != 5, i % 13 == 0) for i in range(60)]
    g = TorqueGate(TOYOTA)
    run(g, ticks)
    g.reset()
    assert g._ring == [0.0] * 6                              # test_reset_torque_measurements
    assert torques(run(g, ticks)) == torques(run(TorqueGate(TOYOTA), ticks))



# ---------------------------------------------------------------- ports of opendbc/safety/tests/common.py

def test_panda_steer_safety_check():
    """TorqueSteeringSafetyTestBase.test_steer_safety_check: in range passes unchanged; out of
    range is cut to the maximum; not allowed ramps (panda rejects both)."""
    for t in range(-2250, 2250, 7):
        g = TorqueGate(TOYOTA)
        prime(g, max(-1500, min(1500, t)))
        o = g.step(DT, t, t, True)
        if abs(t) > 1500:
            assert (o.torque, o.limits) == (math.copysign(1500, t), MAX)
        else:
            assert (o.torque, o.limits) == (t, 0)
        g = TorqueGate(TOYOTA)
        prime(g, max(-1500, min(1500, t)))
        o = g.step(DT, t, t, False)
        assert o.torque == pytest.approx(math.copysign(max(0, min(1500, abs(t)) - 25), t), abs=1e-9)
        assert o.limits == (RAMP if t else 0)


def test_panda_non_realtime_limit_up():
    for sign in (1, -1):
        g = TorqueGate(TOYOTA)
        assert g.step(DT, sign * 15, 0.0, True) == (sign * 15, 0, sign * 15, True)
        g = TorqueGate(TOYOTA)
        assert g.step(DT, sign * 16, 0.0, True)[:2] == (sign * 15, UP)


def test_panda_non_realtime_limit_down():
    g = TorqueGate(TOYOTA)
    prime(g, 1500)
    g._ring = [1500 - 350 - 50.0] * 6
    assert g.step(DT, 1500 - 25, 1100, True)[:2] == (1475, 0)
    prime(g, 1500)
    g._ring = [1100.0] * 6
    assert g.step(DT, 1500 - 25 + 1, 1100, True)[:2] == (1475, MEAS)


def test_panda_torque_absolute_limits():
    for torque in range(-1500, 1501, 15):
        g = TorqueGate(TOYOTA)
        prime(g, torque - 15 if torque > -1500 else torque)
        g._anchor = torque
        g._ring = [float(torque)] * 6
        assert g.step(DT, torque, torque, True)[:2] == (torque, 0)


def test_panda_exceed_torque_sensor():
    for sign in (1, -1):
        g = TorqueGate(TOYOTA)
        for t in range(0, 352, 2):
            assert g.step(DT, sign * t, 0.0, True)[:2] == (sign * t, 0)
        assert g.step(DT, sign * 352, 0.0, True)[:2] == (sign * 350, MEAS)


def test_panda_realtime_limit_up():
    """MotorTorqueSteeringSafetyTest.test_realtime_limit_up, with panda's frozen timer as
    frames 0.5 ms apart (so 451 of them fit in one 250 ms window) at 15 counts a frame."""
    lim = TorqueLimits(max_torque=1500, rate_up=15 / 5e-4, rate_down=25 / 5e-4, max_rt_delta=450,
                       max_torque_error=350, max_dt=1.0)
    for sign in (1, -1):
        g = TorqueGate(lim)
        for t in range(0, 451):
            assert g.step(5e-4, sign * t, sign * t, True)[:2] == (sign * t, 0)
        assert g.step(5e-4, sign * 451, sign * 450, True)[:2] == (sign * 450, RT)
        while g._elapsed:                                    # let the window run out (timer past RT_INTERVAL)
            g.step(5e-4, sign * 450, sign * 450, True)
        assert g.step(5e-4, sign * 451, sign * 450, True)[:2] == (sign * 451, 0)


def test_panda_torque_measurements():
    """MotorTorqueSteeringSafetyTest.test_torque_measurements: min/max over the last six."""
    g = TorqueGate(TorqueLimits(max_torque=1500, rate_up=1e5, rate_down=1e5, max_rt_delta=1e4,
                                max_torque_error=1.0))
    for t in (50, -50, 0, 0, 0):
        g.step(DT, 0.0, t, True)
    assert g.step(DT, 1e4, 0.0, True).torque == 51.0
    g._last = 0.0
    assert g.step(DT, 1e4, 0.0, True).torque == 1.0
    g._last = 0.0
    assert g.step(DT, -1e4, 0.0, True).torque == -1.0


# ---------------------------------------------------------------- the checker catches what it must

def _fails(limits, ticks, sent):
    return {name for _, name in violations(limits, [Tick(*t) for t in ticks], sent)}


@pytest.mark.parametrize("ticks, sent, name", [
    ([(DT, 0.0, 0.0, True)], [NAN], "finite"),
    ([(DT, 50.0, 50.0, True)] * 5, [10.0, 20.0, 30.0, 40.0, 43.0], "max"),
    ([(DT, 50.0, 50.0, True)], [10.5], "rate_up"),
    ([(DT, 42.0, 42.0, True)] * 2, [10.0, -5.1], "cross_zero"),
    ([(DT, 20.0, 20.0, True)] * 4, [10.0, 20.0, 30.0, 9.9], "rate_down"),
    ([(DT, 20.0, 0.0, True)] * 2, [10.0, 10.1], "measured"),
    ([(DT, -20.0, 0.0, True)] * 2, [-10.0, -10.1], "measured"),
    ([(DT, 20.0, 20.0, True)] * 2, [10.0, 20.0], "rt"),
    ([(DT, -20.0, -20.0, True)] * 2, [-10.0, -20.0], "rt"),
    ([(DT, 20.0, 20.0, True), (NAN, 0.0, 0.0, True)], [10.0, 9.0], "bad_dt"),
    ([(DT, 20.0, 20.0, True), (DT, 20.0, 20.0, True, False, True)], [10.0, 12.0], "hold"),
    ([(DT, 20.0, 20.0, True), (DT, 20.0, 20.0, True, False, True)], [10.0, -1.0], "hold"),
    ([(DT, 20.0, 20.0, True), (DT, 0.0, 0.0, False)], [10.0, 10.5], "not_allowed"),
    ([(DT, 20.0, 20.0, True), (DT, 0.0, 0.0, False)], [10.0, -0.5], "not_allowed"),
    ([(DT, 20.0, 20.0, True)] * 4 + [(DT, 0.0, 0.0, False)], [10.0, 20.0, 30.0, 40.0, 21.0], "ramp_down"),
    ([(DT, 20.0, 20.0, True)] * 4 + [(NAN, 0.0, 0.0, False)], [10.0, 20.0, 30.0, 40.0, 39.0], "ramp_down"),
    ([(DT, 20.0, 20.0, True)] * 4 + [(DT, 0.0, 0.0, False, True)] * 3, [10.0, 20.0, 30.0, 40.0, 20.0, 1.0, 0.5],
     "fault_ramp"),
    ([(DT, 20.0, 20.0, True)] * 4 + [(NAN, 0.0, 0.0, False, True)] * 2, [10.0, 20.0, 30.0, 40.0, 26.0, 12.0],
     "fault_ramp"),
])
def test_checker_finds_the_violation(ticks, sent, name):
    lim = TorqueLimits(max_rt_delta=15.0) if name == "rt" else TorqueLimits(max_torque_error=100.0)
    if name == "measured":
        lim = TorqueLimits()
    assert name in _fails(lim, ticks, sent)


def test_checker_fault_ramp_counts_ticks_not_torque():
    ticks = [Tick(DT, 20.0, 20.0, True)] * 4 + [Tick(DT, 0.0, 0.0, False, True)] * 3
    lim = TorqueLimits(rate_down=100.0, max_torque_error=100.0)
    late = [10.0, 20.0, 30.0, 40.0, 39.0, 38.0, 38.0 - 40.0 / 3]      # a step each tick, but not zero at the third
    assert violations(lim, ticks, late) == [(4, "fault_ramp"), (5, "fault_ramp"), (6, "fault_ramp")]
    assert violations(lim, ticks, [10.0, 20.0, 30.0, 40.0, 26.0 + 2 / 3, 13.0 + 1 / 3, 0.0]) == []


def test_checker_rounding_slack():
    lim = TorqueLimits(max_torque_error=100.0)
    tol = 1e-9 * (1.0 + 42.0)
    ticks = [Tick(DT, 50.0, 50.0, True)] * 5
    assert violations(lim, ticks, [10.0, 20.0, 30.0, 40.0, 42.0 + tol]) == []
    assert violations(lim, ticks, [10.0, 20.0, 30.0, 40.0, 42.0 + 1.01 * tol]) == [(4, "max")]


def test_checker_accepts_the_exact_limits_and_its_window_and_reset():
    lim = TorqueLimits(max_rt_delta=25.0, max_torque_error=100.0)
    ticks = [Tick(DT, 42.0, 0.0, True)] * 27 + [Tick(DT, 0.0, 0.0, False, True)] * 3 + [Tick(DT, 42.0, 0.0, True)] * 3
    sent = [10.0, 20.0] + [25.0] * 23 + [35.0, 42.0] + [22.0, 2.0, 0.0] + [10.0, 20.0, 25.0]
    assert violations(lim, ticks, sent) == []
    assert violations(lim, ticks[:26], sent[:23] + [35.0] * 3) == [(23, "rt"), (24, "rt")]
    assert violations(lim, ticks, sent[:-1] + [26.0]) == [(32, "rt")]
    failed, state = check_tick(lim, CheckState(), Tick(DT, 1.0, NAN, True), 1.0)
    assert failed == [] and state.measured == (0.0,) * 5 + (0.0,) and state.last == 1.0
    with pytest.raises(ValueError):
        violations(lim, ticks, sent[:-1])


# ---------------------------------------------------------------- properties

torque_values = st.one_of(st.floats(-60.0, 60.0), st.sampled_from([0.0, 42.0, -42.0, 1e9, -1e9, NAN, INF, -INF]))
dts = st.one_of(st.just(DT), st.floats(1e-4, 0.05), st.sampled_from([0.0, -DT, NAN, INF, 1.0]))
ticks_st = st.builds(Tick, dts, torque_values, torque_values, st.sampled_from([True] * 3 + [False]),
                     st.sampled_from([False] * 3 + [True]), st.sampled_from([False] * 5 + [True]))
sequences = st.lists(ticks_st, min_size=1, max_size=50)
limits_st = st.builds(TorqueLimits, max_torque=st.floats(1.0, 100.0), rate_up=st.floats(10.0, 5000.0),
                      rate_down=st.floats(10.0, 5000.0), max_rt_delta=st.floats(1.0, 400.0),
                      rt_window=st.floats(0.02, 0.5), max_torque_error=st.floats(0.5, 50.0),
                      meas_samples=st.integers(1, 8), max_dt=st.floats(0.005, 0.05),
                      fault_ramp_ticks=st.integers(1, 5))


def _check_sequence(limits, seq):
    g = TorqueGate(limits)
    sent = []
    fault_start = None
    for i, tick in enumerate(seq):
        before = g._last
        out = g.step(*tick)
        t = out.torque
        assert math.isfinite(t) and abs(t) <= limits.max_torque
        assert out.valid == (0.0 < tick.dt < INF and math.isfinite(tick.request) and math.isfinite(tick.measured))
        if not tick.allowed:
            assert t * before >= 0.0 and abs(t) <= abs(before)
            assert out.limits & RAMP or (before == 0.0 and tick.request == 0.0)
            if fault_start is None and tick.fault_ramp:
                fault_start = i
            if fault_start is not None and i - fault_start >= limits.fault_ramp_ticks - 1:
                assert t == 0.0
        else:
            fault_start = None
        if t == 0.0 and not tick.allowed:
            fault_start = None
        if out.limits == 0 and tick.allowed and out.valid and not tick.hold:
            assert t == tick.request
        sent.append(t)
    assert violations(limits, seq, sent) == []


@PROPS
@given(sequences)
def test_property_default_limits(seq):
    _check_sequence(TorqueLimits(), seq)


@PROPS
@given(limits_st, sequences)
def test_property_any_limits(limits, seq):
    _check_sequence(limits, seq)


@pytest.mark.slow
@SLOW
@given(limits_st, sequences)
def test_property_any_limits_long(limits, seq):
    _check_sequence(limits, seq)


@settings(PROPS, max_examples=50 if _MUTMUT else 150)
@given(limits_st, sequences, torque_values)
def test_property_output_is_the_nearest_acceptable_torque(limits, seq, request):
    """Brute force: no torque on a fine grid that the checker accepts is nearer the request."""
    g = TorqueGate(limits)
    state = CheckState()
    for tick in seq:
        _, state = check_tick(limits, state, tick, g.step(*tick).torque)
    tick = Tick(DT, request, seq[-1].measured, True)
    out = g.step(*tick)
    target = request if math.isfinite(request) else 0.0
    m = limits.max_torque
    step = (limits.rate_up + limits.rate_down) * DT / 100.0
    grid = ([m * k / 200.0 for k in range(-200, 201)] + [max(-m, min(m, target))]
            + [state.last + step * k for k in range(-100, 101)])
    accepted = [c for c in grid if not check_tick(limits, state, tick, c)[0]]
    assert not check_tick(limits, state, tick, out.torque)[0]
    assert abs(out.torque - target) <= min([abs(c - target) for c in accepted] + [INF]) + 1e-9 * (1.0 + m)


@settings(PROPS, max_examples=100 if _MUTMUT else 300)
@given(st.lists(st.tuples(st.integers(-1500, 1500), st.integers(-1500, 1500)), min_size=1, max_size=120))
def test_property_panda_accepts_every_frame(frames):
    """Replays panda's steer_torque_cmd_checks (lateral.h, motor-torque car, Toyota numbers,
    frames every 10 ms): it never rejects a frame the gate sends.  panda restarts its window
    when more than 250 ms have passed, i.e. at the 26th frame: the gate's window is 255 ms."""
    lim = TorqueLimits(max_torque=1500, rate_up=1500, rate_down=2500, max_rt_delta=450, rt_window=0.255,
                       max_torque_error=350)
    g = TorqueGate(lim)
    desired_last = rt_last = 0
    ts_last = 0
    samples = [0] * 6
    for i, (request, measured) in enumerate(frames):
        ts = (i + 1) * 10_000
        samples = samples[1:] + [measured]
        sent = g.step(DT, request, measured, True).torque
        hi_rl = max(desired_last, 0) + 15
        lo_rl = min(desired_last, 0) - 15
        hi = min(hi_rl, max(desired_last - 25, max(max(samples), 0) + 350))
        lo = max(lo_rl, min(desired_last + 25, min(min(samples), 0) - 350))
        assert -1500 <= sent <= 1500
        assert lo - 1e-6 <= sent <= hi + 1e-6
        assert min(rt_last, 0) - 450 - 1e-6 <= sent <= max(rt_last, 0) + 450 + 1e-6
        desired_last = sent
        if ts - ts_last > 250_000:
            rt_last, ts_last = sent, ts
