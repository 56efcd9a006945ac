"""ISO 11270 lateral limits on the commanded steering angle (lateral_can/safety/lateral_limits.py)."""

import math
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.plant import Emulator
from lateral_can.chain import Chain, Mode
from lateral_can.control.feedforward import SteadyStateGains
from lateral_can.inputs import InputReader
from lateral_can.models.vehicle import G, VehicleParams, bank_angle
from lateral_can.safety.flags import Limit
from lateral_can.safety.lateral_limits import LateralLimiter, LateralLimits, LimitedAngle
from lateral_can.scenarios import Scenario, load, names
from lateral_can.sim import Recorder, SimConfig, role_store, run
from timing import cost_in_loops

DEG = math.pi / 180.0
DT = 0.01
CAR = VehicleParams()
SS = SteadyStateGains(CAR)
RATIO = CAR.steering_ratio
L_MAX = LateralLimits()
ISO = int(Limit.LAT_ACCEL | Limit.LAT_JERK)
CASCADE = [n for n in names() if load(n)["mode"] == "cascade" and not load(n).get("hoist")]   # a hoist has no path
ANGLE = [n for n in names() if load(n)["mode"] == "angle"]


def theta_for(a_felt, v, bank=0.0):
    """Steering-wheel angle whose steady-state curvature gives felt lateral accel a_felt."""
    f = G * math.sin(bank)
    kappa = (a_felt + f) / (v * v)
    return RATIO * SS.delta(kappa, v, f)


def settle(lim, theta, v, bank=0.0, n=400):
    out = None
    for _ in range(n):
        out = lim.step(DT, theta, v, bank)
    return out


# ---- parameters ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("field, value", [("max_lat_accel", 0.0), ("max_lat_accel", math.nan), ("max_lat_jerk", -1.0),
                                          ("max_angle", math.inf), ("max_angle", 0.0), ("max_angle_rate", math.nan),
                                          ("min_speed", -0.1), ("min_speed", math.inf)])
def test_params_reject_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"lateral_limits.{field}"):
        LateralLimits(**{field: value})


def test_defaults_and_infinite_iso_limits_switch_them_off():
    assert (L_MAX.max_lat_accel, L_MAX.max_lat_jerk) == (3.0, 5.0)
    assert math.degrees(L_MAX.max_angle) == pytest.approx(500.0)
    assert math.degrees(L_MAX.max_angle_rate) == pytest.approx(720.0)
    off = LateralLimiter(LateralLimits(max_lat_accel=math.inf, max_lat_jerk=math.inf))
    off.reset(0.0)
    out = off.step(DT, 7.0 * DEG, 31.3, 0.0)      # a step ISO would cut to 0.27 deg at 31.3 m/s
    assert out.limits == 0 and out.theta == 7.0 * DEG
    assert off.step(DT, 30.0 * DEG, 31.3, 0.0).limits == Limit.ANGLE_RATE


def test_oversteering_vehicle_is_rejected():
    with pytest.raises(ValueError, match="oversteers"):
        LateralLimiter(vehicle=replace(CAR, cf=150_000.0, cr=80_000.0))


# ---- the limits one by one ------------------------------------------------------------------------------

def test_admissible_request_passes_bit_for_bit():
    lim = LateralLimiter()
    lim.reset(10.0 * DEG)
    out = lim.step(DT, 10.0 * DEG, 20.0, 0.0)
    assert out == LimitedAngle(10.0 * DEG, 0, 10.0 * DEG, out.lat_accel, out.kappa, True)
    # kappa = delta/(L + K_us v^2) = 0.011636/4.1714 1/m, a = v^2 kappa
    assert out.kappa == pytest.approx(10.0 * DEG / RATIO / (2.8 + CAR.understeer_gradient() * 400.0), rel=1e-12)
    assert out.lat_accel == pytest.approx(1.1158, abs=1e-4)


def test_lateral_acceleration_is_bounded_at_3_m_s2():
    lim = LateralLimiter()
    lim.reset(0.0)
    out = settle(lim, 60.0 * DEG, 20.0)             # asks 6.69 m/s^2
    assert out.limits == Limit.LAT_ACCEL
    assert out.lat_accel == pytest.approx(3.0, abs=1e-12)
    assert math.degrees(out.theta) == pytest.approx(26.888, abs=1e-3)   # 15*(L + K_us v^2)*3/v^2
    assert lim.step(DT, -60.0 * DEG, 20.0, 0.0).limits & Limit.LAT_JERK  # the way back is jerk-limited too
    assert settle(lim, -60.0 * DEG, 20.0).lat_accel == pytest.approx(-3.0, abs=1e-12)


def test_lateral_jerk_is_bounded_at_5_m_s3_per_tick():
    lim = LateralLimiter()
    lim.reset(0.0)
    target = 20.0 * DEG                             # 2.2315 m/s^2 at 20 m/s
    a = [lim.step(DT, target, 20.0, 0.0) for _ in range(60)]
    steps = np.diff([0.0] + [o.lat_accel for o in a])
    assert np.allclose(steps[:44], 0.05, atol=1e-12)          # 5 m/s^3 * 10 ms
    assert all(o.limits == Limit.LAT_JERK for o in a[:44])
    first_exact = next(i for i, o in enumerate(a) if o.theta == target)
    assert first_exact == 44 and a[first_exact].limits == 0     # 45 ticks: 2.2315/0.05 = 44.6
    assert a[-1].lat_accel == pytest.approx(2.2315, abs=1e-4)


def test_jerk_step_scales_with_speed_squared_and_time_step():
    for v, dt in ((10.0, 0.01), (25.0, 0.02)):
        lim = LateralLimiter()
        lim.reset(0.0)
        out = lim.step(dt, 90.0 * DEG, v, 0.0)
        assert out.kappa == pytest.approx(5.0 * dt / v ** 2, rel=1e-12)


def test_roll_allowance_sign_on_bank_lanes():
    """bank-lanes: 38 deg bank at 40 m/s on the 265 m curve (0.00377 1/m): v^2 kappa = 6.03 m/s^2, but
    g sin(38 deg) = 6.04 m/s^2 of it is carried by the bank (road lower on the left, + in ISO 8855)."""
    v, kappa, bank = 40.0, 0.00377, 38.0 * DEG
    theta = RATIO * SS.delta(kappa, v, G * math.sin(bank))   # the TTC's steady-state feedforward
    lim = LateralLimiter()
    lim.reset(theta)
    out = lim.step(DT, theta, v, bank)
    assert out.limits == 0 and out.theta == theta
    assert out.kappa == pytest.approx(kappa, rel=1e-12)
    assert out.lat_accel == pytest.approx(1600.0 * kappa - G * math.sin(bank), abs=1e-12)   # -0.0056
    # the same curve on a flat road, or on a bank of the other sign (felt 6.03 and 12.07 m/s^2), is cut
    for wrong in (0.0, -bank):
        theta_w = RATIO * SS.delta(kappa, v, G * math.sin(wrong))
        lim.reset(theta_w)
        out = settle(lim, theta_w, v, wrong)
        assert out.limits == Limit.LAT_ACCEL and out.lat_accel == pytest.approx(3.0, abs=1e-12)
    # the exact in-plane gravity g*sin(38 deg) = 6.04, openpilot's g*phi would allow 6.50 m/s^2
    assert G * math.sin(bank) == pytest.approx(6.0376, abs=1e-4) and G * bank == pytest.approx(6.5040, abs=1e-4)


def test_bank_estimate_jump_does_not_move_the_wheel():
    """The bank estimate dropping from 38 deg to 0 (an EKF reset) in the banked curve: the same angle now
    means 2.03 m/s^2 on a flat road in the model; nothing is cut and the wheel stays where it is."""
    v, kappa, bank = 40.0, 0.00377, 38.0 * DEG
    theta = RATIO * SS.delta(kappa, v, G * math.sin(bank))
    lim = LateralLimiter()
    lim.reset(theta)
    lim.step(DT, theta, v, bank)
    out = lim.step(DT, theta, v, 0.0)
    assert out.limits == 0 and out.theta == theta
    assert out.lat_accel == pytest.approx(2.035, abs=1e-3)


def test_speed_jump_walks_back_at_the_jerk_limit():
    """Jerk before acceleration: the speed input jumping from 20 to 40 m/s at 2.9 m/s^2 makes the same angle
    5.84 m/s^2; the output returns to 3.0 m/s^2 in steps of 0.05 m/s^2 (5 m/s^3), not in one tick."""
    theta = theta_for(2.9, 20.0)
    lim = LateralLimiter()
    lim.reset(theta)
    assert lim.step(DT, theta, 20.0, 0.0).limits == 0
    outs = [lim.step(DT, theta, 40.0, 0.0) for _ in range(80)]
    a0 = 1600.0 * kappa_of(theta, 40.0, 0.0)
    assert a0 == pytest.approx(5.84, abs=0.01)
    a = [a0] + [o.lat_accel for o in outs]
    assert np.allclose(np.diff(a)[:56], -0.05, atol=1e-9)
    n = next(i for i, o in enumerate(outs) if o.lat_accel <= 3.0 + 1e-9)
    assert n == math.ceil((a0 - 3.0) / 0.05) - 1 == 56
    assert all(o.limits == Limit.LAT_ACCEL | Limit.LAT_JERK for o in outs[:n])
    assert outs[-1].limits == Limit.LAT_ACCEL and outs[-1].lat_accel == pytest.approx(3.0, abs=1e-12)


def test_angle_and_rate_bounds_below_min_speed():
    lim = LateralLimiter()
    lim.reset(0.0)
    outs = [lim.step(DT, 600.0 * DEG, 0.5, 0.0) for _ in range(80)]
    assert outs[0].theta == pytest.approx(7.2 * DEG) and outs[0].limits == Limit.ANGLE | Limit.ANGLE_RATE
    assert np.allclose(np.diff([o.theta for o in outs[:69]]), 7.2 * DEG)
    assert outs[-1].theta == L_MAX.max_angle and outs[-1].limits == Limit.ANGLE
    assert lim.step(DT, 300.0 * DEG, -2.0, 0.0).limits == Limit.ANGLE_RATE   # reversing: a low speed too


def test_rate_bound_binds_below_about_4_m_s_the_jerk_above():
    """At 3 m/s one jerk step is 13.5 deg of steering wheel (> 7.2 deg per tick), at 5 m/s 4.96 deg."""
    for v, step_deg, bit in ((3.0, 7.2, Limit.LAT_JERK | Limit.ANGLE_RATE), (5.0, 4.960, Limit.LAT_JERK)):
        lim = LateralLimiter()
        lim.reset(0.0)
        out = lim.step(DT, 100.0 * DEG, v, 0.0)
        assert out.limits == bit
        assert math.degrees(out.theta) == pytest.approx(step_deg, abs=1e-3)


@pytest.mark.parametrize("args", [(DT, math.nan, 20.0, 0.0), (DT, 0.1, math.inf, 0.0), (DT, 0.1, 20.0, math.nan),
                                  (0.0, 0.1, 20.0, 0.0), (-DT, 0.1, 20.0, 0.0), (math.nan, 0.1, 20.0, 0.0),
                                  (DT, 0.1, 1e200, 0.0)])
def test_bad_input_holds_the_last_output_and_state(args):
    lim = LateralLimiter()
    lim.reset(5.0 * DEG)
    good = lim.step(DT, 5.0 * DEG, 20.0, 0.0)
    bad = lim.step(*args)
    assert bad.valid is False and bad.limits == 0 and bad.theta == good.theta
    assert bad.lat_accel == good.lat_accel and bad.kappa == good.kappa
    assert bad.requested == args[1] or (math.isnan(bad.requested) and math.isnan(args[1]))
    nxt = lim.step(DT, 5.0 * DEG, 20.0, 0.0)
    assert nxt == good                              # the state did not move


def test_bad_input_before_the_first_step_holds_the_reset_angle():
    lim = LateralLimiter()
    lim.reset(0.2)
    out = lim.step(DT, math.nan, 20.0, 0.0)
    assert out.theta == 0.2 and not out.valid and math.isnan(out.lat_accel) and math.isnan(out.kappa)


def test_reset_starts_the_rate_limits_without_a_jump():
    lim = LateralLimiter()
    settle(lim, -20.0 * DEG, 20.0)
    lim.reset(25.0 * DEG)                            # engaged with the wheel at 25 deg
    out = lim.step(DT, 25.0 * DEG, 20.0, 0.0)
    assert out.limits == 0 and out.theta == 25.0 * DEG
    lim.reset(10.0)                                  # beyond the bound: clipped
    assert lim.step(DT, 10.0, 0.5, 0.0).theta == L_MAX.max_angle
    lim.reset(math.nan)
    assert lim.step(DT, 0.0, 0.5, 0.0).theta == 0.0


# ---- the window anchored to the accelerometer -----------------------------------------------------------

LIGHT = replace(CAR, mass=0.7 * CAR.mass)       # the controller's model 30 % light: it understeers less


def true_accel(theta, v):
    """The felt acceleration the real car (CAR) has in steady state at steering-wheel angle theta, flat road."""
    return v * v * kappa_of(theta, v, 0.0)


def test_model_error_moves_the_model_only_window_the_anchored_one_keeps_3_m_s2():
    """At 30 m/s the light model says 3.44 m/s^2 of the angle at which the car has 2.9: the model-only
    window stops the car at 2.53 m/s^2 (a 2.7 m/s^2 curve is cut, the car runs wide); observing the car
    at 2.9 m/s^2 for 10 s puts the window's edge at 3.00 of the car's own acceleration."""
    v = 30.0
    model_only = LateralLimiter(replace(L_MAX, anchor_time=math.inf), LIGHT)
    edge = settle(model_only, 90.0 * DEG, v).theta
    assert true_accel(edge, v) == pytest.approx(2.528, abs=0.001)

    lim = LateralLimiter(L_MAX, LIGHT)
    theta_car = theta_for(2.9, v)                   # the car holds 2.9 m/s^2 on a curve
    for _ in range(1000):
        lim.observe(DT, theta_car, 2.9, v, 0.0)
    light = SteadyStateGains(LIGHT)
    model_a = v * v * theta_car / RATIO / (light.d0 + light.d1 * v * v)
    assert lim.correction == pytest.approx(2.9 - model_a, rel=1e-4)    # -0.54 m/s^2
    lim.reset(theta_car)
    out = settle(lim, 90.0 * DEG, v)
    assert out.limits == Limit.LAT_ACCEL and out.lat_accel == pytest.approx(3.0, abs=1e-12)
    assert true_accel(out.theta, v) == pytest.approx(3.0, abs=0.03)


def test_correction_time_constant_bound_and_bad_input():
    v, theta = 20.0, 10.0 * DEG
    lim = LateralLimiter()
    lim.reset(theta)
    a_model = lim.step(DT, theta, v, 0.0).lat_accel        # the model's own acceleration of the angle, 1.116
    for _ in range(100):                                    # 1 s = anchor_time: 1 - (1 - dt/T)^100
        lim.observe(DT, theta, a_model + 0.5, v, 0.0)
    assert lim.correction == pytest.approx(0.5 * (1.0 - 0.99 ** 100), rel=1e-9)   # 0.317 m/s^2
    e = lim.correction
    for bad in ((math.nan, 1.0, v), (theta, math.inf, v), (theta, 1.0, 0.5), (theta, 1.0, math.nan)):
        lim.observe(DT, bad[0], bad[1], bad[2], 0.0)        # non-finite, or below min_speed: unchanged
        assert lim.correction == e
    lim.observe(0.0, theta, 50.0, v, 0.0)
    assert lim.correction == e
    for _ in range(2000):                                   # an accelerometer 10 m/s^2 off moves it by 1 at most
        lim.observe(DT, theta, a_model + 10.0, v, 0.0)
    assert lim.correction == L_MAX.max_correction
    lim.reset(theta)                                        # an engagement keeps it, forget() clears it
    assert lim.correction == L_MAX.max_correction
    assert lim.step(DT, theta, v, 0.0).lat_accel == pytest.approx(a_model + 1.0, abs=1e-12)
    lim.forget()
    assert lim.correction == 0.0


def test_infinite_anchor_time_is_the_model_alone():
    lim = LateralLimiter(replace(L_MAX, anchor_time=math.inf))
    for _ in range(100):
        lim.observe(DT, 10.0 * DEG, 2.0, 20.0, 0.0)
    assert lim.correction == 0.0


@pytest.mark.parametrize("field, value", [("anchor_time", 0.0), ("anchor_time", math.nan),
                                          ("max_correction", -0.1), ("max_correction", math.inf)])
def test_anchor_params_reject_bad_values(field, value):
    with pytest.raises(ValueError, match=f"lateral_limits.{field}"):
        LateralLimits(**{field: value})


# ---- properties -----------------------------------------------------------------------------------------

finite_angle = st.floats(-20.0, 20.0)
sample = st.tuples(
    st.one_of(st.just(DT), st.floats(1e-4, 0.1), st.sampled_from([0.0, -DT, math.nan])),
    st.one_of(finite_angle, st.sampled_from([math.nan, math.inf, 1e300])),
    st.one_of(st.floats(-5.0, 60.0), st.sampled_from([0.0, 0.999, 1.0, math.nan, 1e200])),
    st.one_of(st.floats(-0.8, 0.8), st.sampled_from([math.nan, 38.0 * DEG])),
    st.one_of(st.none(), st.tuples(finite_angle, st.one_of(st.floats(-30.0, 30.0), st.just(math.nan)))),
)


def kappa_of(theta, v, f):
    return (theta / RATIO - SS.df * f) / (SS.d0 + SS.d1 * v * v)


def check_bounds(theta0, seq):
    lim = LateralLimiter()
    lim.reset(theta0)
    m, rate, eps = L_MAX.max_angle, L_MAX.max_angle_rate, 1e-9
    prev = max(-m, min(m, theta0))
    for dt, theta_des, v, bank, measured in seq:
        if measured is not None:                        # the car's angle and accelerometer, observed
            lim.observe(dt, *measured, v, bank)
        e = lim.correction
        assert abs(e) <= L_MAX.max_correction
        out = lim.step(dt, theta_des, v, bank)
        assert math.isfinite(out.theta) and abs(out.theta) <= m
        if not out.valid:
            assert out.theta == prev and out.limits == 0
            continue
        assert abs(out.theta - prev) <= rate * dt * (1 + eps)
        assert math.isfinite(out.lat_accel) and math.isfinite(out.kappa)
        if out.theta != theta_des:
            assert out.limits != 0                      # never cut silently
        if v >= L_MAX.min_speed:
            f = G * math.sin(bank)
            gain = RATIO * (SS.d0 + SS.d1 * v * v) / (v * v)       # d(theta)/d(v^2 kappa)
            base = RATIO * SS.df * f + gain * (f - e)
            jerk = gain * L_MAX.max_lat_jerk * dt
            assert abs(out.theta - prev) <= jerk * (1 + eps) + 1e-15
            lo = max(base - gain * L_MAX.max_lat_accel, prev - jerk, prev - rate * dt, -m)
            hi = min(base + gain * L_MAX.max_lat_accel, prev + jerk, prev + rate * dt, m)
            if lo <= hi:                                 # 3 m/s^2 reachable within the jerk and rate bounds
                assert abs(out.lat_accel) <= L_MAX.max_lat_accel * (1 + eps) + 1e-9
        prev = out.theta


@settings(max_examples=1000, deadline=None)
@given(st.floats(-10.0, 10.0), st.lists(sample, min_size=1, max_size=40))
def test_property_bounds_hold_for_any_input_sequence(theta0, seq):
    check_bounds(theta0, seq)


@pytest.mark.slow
@settings(max_examples=30000, deadline=None)
@given(st.floats(-10.0, 10.0), st.lists(sample, min_size=1, max_size=120))
def test_property_bounds_hold_for_any_input_sequence_long(theta0, seq):
    check_bounds(theta0, seq)


@settings(max_examples=1000, deadline=None)
@given(st.floats(1.0, 50.0), st.floats(-0.5, 0.5), st.floats(-2.9, 2.9))
def test_property_an_admissible_request_is_never_touched(v, bank, a_felt):
    theta = theta_for(a_felt, v, bank)
    if abs(theta) > L_MAX.max_angle:
        return
    lim = LateralLimiter()
    lim.reset(theta)
    out = lim.step(DT, theta, v, bank)
    assert out.limits == 0 and out.theta == theta
    assert out.lat_accel == pytest.approx(a_felt, abs=1e-9)


# ---- the shipped scenarios ------------------------------------------------------------------------------

def limit_sequence(thetas, speeds, banks, params=L_MAX):
    lim = LateralLimiter(params)
    lim.reset(thetas[0])
    return [lim.step(DT, th, v, b) for th, v, b in zip(thetas, speeds, banks)]


def nominal_feedforward(name):
    """The cascade's noise-free command: the steady-state steer of the scenario's curvature on its bank."""
    sc = Scenario.from_spec(load(name))
    t = np.arange(int(round(sc.duration / DT))) * DT
    v = np.array([sc.speed(x)[0] for x in t])
    bank = np.array([sc.bank(x)[0] for x in t])
    theta = np.array([RATIO * SS.delta(sc.curvature(x)[0], s, G * math.sin(b)) for x, s, b in zip(t, v, bank)])
    return theta, v, bank


@pytest.mark.parametrize("name", CASCADE)
def test_nominal_feedforward_of_every_cascade_scenario_is_never_cut(name):
    theta, v, bank = nominal_feedforward(name)
    outs = limit_sequence(theta, v, bank)
    assert all(o.limits == 0 for o in outs)
    a = np.array([o.lat_accel for o in outs])
    jerk = np.abs(np.diff(v * v * np.array([o.kappa for o in outs]))) / DT
    # peaks: ttc-sine-0.01 2.25 m/s^2 and 1.41 m/s^3, bank-13-19 1.49 m/s^2 and 1.60 m/s^3, bank-lanes 0.30 m/s^2
    # felt (6.03 of path acceleration) and 1.51 m/s^3
    assert np.abs(a).max() <= 2.3 and jerk.max() <= 1.65


UNLIMITED = LateralLimits(max_lat_accel=math.inf, max_lat_jerk=math.inf, max_angle=1e6, max_angle_rate=1e6)


def closed_loop(name, limiter_at=None, seed=0, **chain_params):
    """lateral_can.sim.run's loop (emulator + chain, no bus), recording the TTC's raw command.

    limiter_at: None, "before" (on the TTC's angle, before the reference filter) or "after" (on the
    shaped reference) puts a LateralLimiter into the chain, to see what it does in the loop.
    seed: the emulator's noise seed.  chain_params: ChainParams fields replaced."""
    spec = load(name)
    sc, cfg = Scenario.from_spec(spec), SimConfig()
    # the chain's own limiter off: these runs measure the commands the limits would see
    chain = Chain(replace(cfg.chain, lateral_limits=UNLIMITED, **chain_params))
    emu = Emulator(spec, cfg.emulator, seed=seed)
    store = role_store(cfg.signal_map)
    reader = InputReader(store)
    speed = [0.0]
    if limiter_at is not None:
        chain.reference = LimitedReference(chain, speed, limiter_at == "after")
    rec, rows = Recorder(), []
    torque, active, sent = 0.0, False, -math.inf
    for k in range(int(round(sc.duration / DT))):
        t = k * DT
        res = emu.step(t, torque, active, sent)
        for role, ts, value in res.samples:
            i = store.index.get(role)
            if i is not None:
                store.values[i], store.times[i] = value, ts
        inp = reader.read(t, torque).chain
        speed[0] = inp.speed
        out = chain.step(DT, inp)
        active = out.mode != Mode.OFF and out.valid
        torque, sent = (out.torque if active else 0.0), t
        rows.append((inp.speed, out.delta_des * RATIO, out.theta_des, out.bank_angle))
        rec.add(t, res.truth, out, 0.0)
    return np.array(rows).T, rec.result(sc, DT)


class LimitedReference:
    """The chain's reference filter with a LateralLimiter in front of it or behind it (experiment only)."""

    def __init__(self, chain, speed, after):
        self.ref, self.ekf, self.speed, self.after = chain.reference, chain.ekf, speed, after
        self.lim = LateralLimiter()
        self.cut = 0

    def reset(self, angle=0.0):
        self.ref.reset(angle)
        self.lim.reset(angle)

    def step(self, dt, target):
        bank = bank_angle(self.ekf.vehicle, self.ekf.bank_force)
        if self.after:
            r = self.ref.step(dt, target)
            out = self.lim.step(dt, r.angle, self.speed[0], bank)
            self.cut += out.limits != 0
            return r._replace(angle=out.theta)
        out = self.lim.step(dt, target, self.speed[0], bank)
        self.cut += out.limits != 0
        return self.ref.step(dt, out.theta)


@pytest.fixture(scope="module")
def cascade_runs():
    """(speed, raw TTC angle, shaped reference, EKF bank) per tick, from the first tick with a command."""
    runs = {}
    for name in CASCADE:
        rows = closed_loop(name)[0]
        runs[name] = rows[:, np.argmax(np.isfinite(rows[1])):]
    return runs


# peak |a| of the TTC's raw command (the EKF's bank), measured: ttc-ramp-0.001 1.16, ttc-ramp-0.003 1.68,
# ttc-sine-0.005 1.48, ttc-sine-0.01 2.62, bank-13-19 2.31, bank-lanes 1.73 m/s^2 (1.56 before the curvature
# estimate followed the path's rate: its 40 m/s lane swings more on this seed, less on others; ttc.md s. 15)
PEAK_A = {"ttc-ramp-0.001": 1.3, "ttc-ramp-0.003": 1.9, "ttc-sine-0.005": 1.6, "ttc-sine-0.01": 2.8,
          "bank-13-19": 2.8, "bank-lanes": 1.9}


@pytest.mark.parametrize("name", CASCADE)
def test_cascade_closed_loop_command_within_acceleration_angle_and_rate(cascade_runs, name):
    v, raw, shaped, bank = cascade_runs[name]
    assert np.isfinite(raw).all() and np.isfinite(shaped).all()
    for cmd in (raw, shaped):
        outs = limit_sequence(cmd, v, bank)
        bits = 0
        for o in outs:
            bits |= o.limits
        assert not bits & (Limit.LAT_ACCEL | Limit.ANGLE | Limit.ANGLE_RATE)
    f = G * np.sin(bank)
    a = v ** 2 * kappa_of(raw, v, f) - f
    assert np.abs(a).max() <= PEAK_A[name]


def test_bank_lanes_needs_the_roll_allowance(cascade_runs):
    """Path acceleration v^2 kappa up to 7.6 m/s^2 (above 3 on 50 % of the run), felt at most 1.73:
    openpilot's bound without the roll term would cut the banked curve."""
    v, raw, _, bank = cascade_runs["bank-lanes"]
    f = G * np.sin(bank)
    v2k = v ** 2 * kappa_of(raw, v, f)
    assert np.abs(v2k).max() > 7.0 and np.mean(np.abs(v2k) > 3.0) > 0.45     # 49 % of the 76 s
    assert np.abs(v2k - f).max() < 1.9


def test_raw_ttc_command_is_cut_by_the_per_tick_jerk_limit(cascade_runs):
    """Decision for the lead: the TTC's output carries sensor and camera noise; per tick its jerk exceeds
    5 m/s^3 on 25-59 % of the ticks (the shaped reference: at most 11 %).  Over 0.5 s it stays below 4.6
    (bank-lanes' 40 m/s lane; the others 1.5-3.1)."""
    for name in CASCADE:
        v, raw, shaped, bank = cascade_runs[name]
        raw_cut = np.mean([o.limits & Limit.LAT_JERK != 0 for o in limit_sequence(raw, v, bank)])
        shaped_cut = np.mean([o.limits & Limit.LAT_JERK != 0 for o in limit_sequence(shaped, v, bank)])
        assert raw_cut >= 0.2 and shaped_cut <= 0.15, name
        f = G * np.sin(bank)
        v2k = v ** 2 * kappa_of(raw, v, f)
        assert np.abs(v2k[50:] - v2k[:-50]).max() / 0.5 < 5.0, name


@pytest.mark.slow
def test_jerk_limit_on_the_raw_ttc_command_destabilises_the_loop_on_the_shaped_reference_it_does_not(request):
    """bank-13-19 on noise seeds 0-31: the limiter before the reference filter (inside the TTC's loop,
    which does not know its command was cut) drives a growing oscillation on some seeds, 14-35 m off
    the path; behind the filter it costs nothing on any (the largest error 0.019-0.097 m, at most
    3.6 mm over the same seed's without the limiter).  Measured: 6 of 32 diverge (seeds 2, 11, 14,
    16, 28, 29), as many with the stiffness block's transient fit off (other seeds); the rest end
    within 0.1 m either way.  Seed 0 alone, as this test once was, flipped on a change in the last
    bit of the ABS's arithmetic (the 32 seeds then: 5 diverge, behind the filter the same).
    The experiment swaps the chain's reference filter, a block the compiled Chain types, so with the
    compiled build it runs itself from the source (LATERAL_CAN_PURE=1) in a subprocess."""
    if not os.environ.get("LATERAL_CAN_PURE"):
        done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "slow",
                               f"{__file__}::{request.node.name}"],
                              env={**os.environ, "LATERAL_CAN_PURE": "1"}, capture_output=True, text=True)
        assert done.returncode == 0, done.stdout[-3000:]
        return
    diverged = 0
    for seed in range(32):
        _, before = closed_loop("bank-13-19", "before", seed)
        _, after = closed_loop("bank-13-19", "after", seed)
        _, without = closed_loop("bank-13-19", None, seed)
        diverged += before.metrics["lat_err_max_m"] > 1.0
        assert after.metrics["lat_err_max_m"] <= without.metrics["lat_err_max_m"] + 0.01, seed
    assert diverged >= 2


# the analytic angle-mode requests at the scenario's speed on a flat road: (cap, ticks until the
# output first equals the request after its first step).  cap: 15*(L + K_us v^2)*3/v^2, None below the request
ANGLE_CUTS = {
    "sac-step-30": (None, 23),          # 10 m/s: 1.35 deg per tick
    "sac-step-200": (None, 41),         # 5 m/s: 4.96 deg per tick (0.41 s)
    "sac-square-18": (None, 35),        # 17.9 m/s: 0.523 deg per tick
    "sac-square-18-fast": (16.21, None),  # 31.3 m/s: 3.33 m/s^2 asked
    "sac-sine-40": (31.37, None),       # 17.9 m/s: 3.82 m/s^2 asked
    "sac-ramp-150": (97.96, None),      # 9 m/s: 4.59 m/s^2 asked
    "sac-sine-9": (None, None),         # 31.3 m/s: 1.67 m/s^2, 2.6 m/s^3: never cut
}


@pytest.mark.parametrize("name", ANGLE)
def test_angle_mode_requests_under_the_iso_limits(name):
    """Decision for the lead: ISO 11270 in angle mode too (it bounds what the car does, whatever the mode).
    Then every step request is jerk-limited and three scenarios ask more than 3 m/s^2."""
    sc = Scenario.from_spec(load(name))
    t = np.arange(int(round(sc.duration / DT))) * DT
    req = np.array([sc.angle(x)[0] for x in t])
    v = np.array([sc.speed(x)[0] for x in t])
    outs = limit_sequence(req, v, np.zeros_like(v))
    theta = np.array([o.theta for o in outs])
    cap, ticks = ANGLE_CUTS[name]
    peak = math.degrees(np.abs(theta).max())
    if cap is None:
        assert peak == pytest.approx(math.degrees(np.abs(req).max()), abs=1e-9)
        assert not any(o.limits & Limit.LAT_ACCEL for o in outs)
    else:
        assert peak == pytest.approx(cap, abs=0.01) and any(o.limits == Limit.LAT_ACCEL for o in outs)
    jumps = np.flatnonzero(np.abs(np.diff(req)) > 1.0 * DEG)
    if ticks is not None:
        k0 = jumps[0] + 1
        reached = next(k for k in range(k0, len(req)) if theta[k] == req[k])
        assert reached - k0 + 1 == ticks
    assert not any(o.limits & (Limit.ANGLE | Limit.ANGLE_RATE) for o in outs)
    assert all(o.valid for o in outs)


def test_step_cost():
    """About 1.7 us (pass-through) to 2.2 us (ISO clips) against 3.9 us for the plain 100-iteration loop
    (docs/performance.md): bound 0.9 loops.  Timed in alternation with the loop, both grow alike under load."""
    if sys.gettrace() is not None:
        pytest.skip("timing under a tracer (coverage)")
    lim = LateralLimiter()
    lim.reset(0.0)
    step = lim.step
    assert cost_in_loops(lambda: (step(DT, 2.0, 20.0, 0.05), step(DT, -2.0, 20.0, 0.05)), number=1000, rounds=15,
                         per_call=2) < 0.9


def test_the_limiter_in_the_loop_does_not_wind_up_the_ttc():
    """Engaging 0.1 m off a straight path at 20 m/s: the ISO jerk bound cuts the TTC's first
    commands.  With the TTC's adaptation running on through the cuts the loop went into a
    growing oscillation (18.6 m off the path in 6 s); frozen while the limiter cuts, and with the
    engagement errors handed in along the merge path, it converges without overshooting the start."""
    spec = {"name": "engage-offset", "mode": "cascade", "duration": 6.0, "speed": 20.0, "initial": {"e_y": 0.1}}
    result = run(spec, SimConfig())
    assert result.metrics["lat_err_max_m"] <= 0.11 and result.metrics["lat_err_final_m"] <= 0.02


@pytest.mark.parametrize("bound", ["jerk", "accel"])
def test_a_cut_holds_the_ttc_laws_and_only_a_saturation_holds_its_slip_bias(bound):
    """The ABS cascade on a 0.003 1/m curve at 20 m/s with one ISO bound so tight that it cuts most
    ticks.  After a tick the limiter cut, the curvature, vartheta and p laws hold whichever bound
    cut; the slip-bias integral runs on through a jerk clip (command jitter) and holds after an
    acceleration cut (a saturation it would wind up on; ttc.md section 12).  Without the stiffness
    factor, whose retune rescales vartheta_hat and p_hat with the model, and without kappa_hat
    following the reference's curvature rate (the merge path's here, ttc.md section 15), which is
    not a law and goes on through a cut."""
    from lateral_can.chain import ChainInput, ChainParams
    from lateral_can.control.ttc_abs import ABSParams
    from lateral_can.estimation.stiffness import StiffnessParams
    tight = {"jerk": LateralLimits(max_lat_jerk=1e-6, max_lat_accel=math.inf),
             "accel": LateralLimits(max_lat_accel=0.1, max_lat_jerk=math.inf)}[bound]     # 276 of 300 cut
    bit = {"jerk": Limit.LAT_JERK, "accel": Limit.LAT_ACCEL}[bound]
    chain = Chain(ChainParams(lateral_limits=tight, stiffness=StiffnessParams(enabled=False),
                              ttc_params=ABSParams(follow_kappa_rate=False)))
    ttc = chain.ttc
    inp = ChainInput(0.06, 1.2, 20.0, 0.19, 3.0, 0.05, 0.001, 0.003, 0.0, Mode.CASCADE)
    state = lambda: (ttc.kappa_hat, ttc.vartheta_hat, ttc.p_hat, ttc.slip_bias)
    cut = 0
    limits, before = chain.step(DT, inp).limits, state()
    for _ in range(300):
        after_limits, after = chain.step(DT, inp).limits, state()
        if limits:
            cut += 1
            assert limits & bit and after[:3] == before[:3]
            assert (after[3] != before[3]) if bound == "jerk" else (after[3] == before[3])
        limits, before = after_limits, after
    assert cut >= 100 and ttc.slip_bias != 0.0


def test_the_chain_anchors_the_window_every_tick_engaged_or_not():
    """The chain hands the limiter the measured angle and accelerometer at every tick, also while
    off.  A car that reads 0.4 m/s^2 more than the model says of its 10 deg at 20 m/s: after 3 s
    off the window's felt acceleration of that angle is the car's, 1.512 against 1.516 m/s^2 (the
    EKF's bank estimate, -2.65 deg, explains most of the 0.4, the correction e = 0.092 the rest); an
    engagement keeps e, a chain reset clears it."""
    from lateral_can.chain import ChainInput
    chain = Chain()
    lim = chain.limiter
    theta, v = 10.0 * DEG, 20.0
    lim.reset(theta)
    a_model = lim.step(DT, theta, v, 0.0).lat_accel        # 1.116 m/s^2 on a flat road
    inp = ChainInput(a_model / v, a_model + 0.4, v, theta, 0.0, mode=Mode.OFF, path_age=math.inf)   # no camera
    for _ in range(300):
        out = chain.step(DT, inp)
    e = lim.correction
    lim.reset(theta)
    felt = lim.step(DT, theta, v, out.bank_angle).lat_accel
    assert 0.05 < e < 0.4 and felt == pytest.approx(a_model + 0.4, abs=0.03)
    chain.step(DT, inp._replace(mode=Mode.CASCADE))
    assert abs(lim.correction - e) < 0.01
    chain.reset()
    assert lim.correction == 0.0
