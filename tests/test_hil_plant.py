"""The emulated plant: body against the bicycle model's steady state, steering gear friction
and backlash, the EPS unit's torque path and state machine, request timing, step cost."""

import math
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import Emulator, EmulatorParams, EpsControllerParams, EpsState, SteeringParams
from hil.eps import EpsController, SteeringGear
from hil.road import Road
from hil.vehicle import Body, CarParams
from lateral_can.models import tire as tire_model
from lateral_can.models.eps import EpsParams
from lateral_can.models.vehicle import VehicleParams, steady_state
from timing import cost_in_loops

H = 0.001
DEG = math.pi / 180.0


HB = EmulatorParams().body_step


def settle_body(car, v, delta, seconds=8.0):
    """The body at the emulator's body step (5 ms), straight flat road at speed v."""
    body, road = Body(car), (v, 0.0, 0.0, 0.0, 0.0, 0.0)
    f = body.forces(v, delta)
    for _ in range(int(round(seconds / HB))):
        f = body.step(HB, road, road, delta, f)
    return body


@pytest.mark.parametrize("v, kappa", [(10.0, 0.02), (20.0, 0.005), (31.3, 0.002)])
def test_steady_cornering_matches_the_bicycle_model(v, kappa):
    """With the steady-state road-wheel angle of models.vehicle.steady_state, the body settles
    at psi' = v*kappa and beta_ss: within 1e-4 relative without saturation (mu = 1000), and
    within 3 % with mu = 1 (tanh saturation at a_y = 2 m/s^2, where tanh loses about 1.3 %)."""
    vp = VehicleParams()
    ss = steady_state(vp.coefficients(), v, kappa)
    exact = settle_body(CarParams(friction_coefficient=1000.0), v, ss.delta)
    assert exact.yaw_rate == pytest.approx(v * kappa, rel=1e-4)
    assert exact.beta == pytest.approx(ss.beta, rel=1e-4, abs=1e-7)
    real = settle_body(CarParams(), v, ss.delta)
    assert real.yaw_rate == pytest.approx(v * kappa, rel=0.03)
    assert real.yaw_rate < exact.yaw_rate          # saturation only ever takes force away


def steering_input(t):
    """Road-wheel angle: a 0.5 s ramp to 2 deg, then a 1.5 Hz sine of 1.15 deg on top."""
    return min(t / 0.5, 1.0) * 0.035 + (0.02 * math.sin(3.0 * math.pi * (t - 1.0)) if t > 1.0 else 0.0)


@pytest.mark.parametrize("v", [5.0, 20.0, 40.0])
def test_multi_rate_body_tracks_a_1khz_integration(v):
    """The body at 200 Hz (Heun, the angle sampled at 1 kHz, used at both ends of each 5 ms
    step) against the same body at 1 kHz, on a 500 m curve: every state within 1e-3 of its
    peak over 4 s (measured: beta, yaw rate 1.1e-4 .. 2.9e-4, path errors <= 3.4e-5)."""
    road = (v, 0.0, 0.002, 0.0, 0.0, 0.0)
    fine, coarse = Body(), Body()
    ff, fc = fine.forces(v, 0.0), coarse.forces(v, 0.0)
    worst, peak = [0.0] * 4, [0.0] * 4
    for k in range(1, 4001):
        ff = fine.step(H, road, road, steering_input(k * H), ff)
        if k % 5 == 0:
            fc = coarse.step(HB, road, road, steering_input(k * H), fc)
            a = (fine.beta, fine.yaw_rate, fine.e_y, fine.e_psi)
            b = (coarse.beta, coarse.yaw_rate, coarse.e_y, coarse.e_psi)
            for i in range(4):
                worst[i] = max(worst[i], abs(a[i] - b[i]))
                peak[i] = max(peak[i], abs(a[i]))
    assert min(peak) > 0.0
    for i in range(4):
        assert worst[i] <= 1e-3 * peak[i], (i, worst[i] / peak[i])
    assert coarse.distance == pytest.approx(4.0 * v, rel=1e-12)


def test_forces_are_the_tire_models_with_their_slope():
    """The aligning moment is models.tire's at the pinion; its slope in the rack angle (what
    the gear's load is linearised with between body steps) matches a central difference."""
    car, ratio = CarParams(), VehicleParams().steering_ratio
    body = Body(car)
    body.reset(beta=0.004, yaw_rate=0.05)
    for delta in (-0.05, 0.0, 0.01, 0.04, 0.12):
        f = body.forces(20.0, delta)
        assert f.aligning == pytest.approx(
            tire_model.pinion_aligning_moment(car.tire, f.alpha_f, f.fyf, ratio), rel=1e-12, abs=1e-12)
        e = 1e-6
        numeric = (body.forces(20.0, delta + e / ratio).aligning - body.forces(20.0, delta - e / ratio).aligning) / (2 * e)
        assert f.aligning_slope == pytest.approx(numeric, rel=1e-5, abs=1e-9)


def reference_run(spec, requests, seconds):
    """The emulator's multi-rate loop written with the blocks' own step(): EpsController,
    SteeringGear at 1 kHz, Body at 200 Hz with the held, linearised aligning load."""
    p = EmulatorParams()
    road, body, gear, ecu = Road(spec), Body(), SteeringGear(), EpsController()
    ratio = p.car.vehicle.steering_ratio
    r = road.at(0.0)
    f, xa = body.forces(r[0], 0.0), 0.0
    rows, cur, prev = [], (0.0, False, -math.inf), (0.0, False, -math.inf)
    for k in range(int(round(seconds / H))):
        t = k * H
        if k % 10 == 0 and requests(t) is not None:
            prev, cur = cur, requests(t)
        q, a, tq = cur if t >= cur[2] else prev
        torque = ecu.step(H, t, q, a, tq, gear.rate).torque
        gear.step(H, torque - road.driver(t)[0], f.aligning + f.aligning_slope * (gear.rack - xa))
        if (k + 1) % 5 == 0:
            r1 = road.at((k + 1) * H)
            f = body.step(p.body_step, r, r1, gear.rack * (1.0 / ratio), f)
            r, xa = r1, gear.rack
        if (k + 1) % 10 == 0:
            rows.append((gear.theta, gear.rate, gear.rack, ecu.torque, ecu.target, int(ecu.state),
                         body.beta, body.yaw_rate, body.e_y, body.e_psi))
    return rows


def test_the_inlined_loop_is_the_blocks_bit_for_bit():
    """Emulator.step inlines EpsController.step and SteeringGear.step: the same trajectory to
    the last bit through engagement, stiction, a request gap (temporarily unavailable),
    disengagement and a varying driver torque."""
    spec = {"name": "x", "mode": "cascade", "duration": 4.0, "speed": {"kind": "ramp", "start": 0.0, "end": 4.0,
                                                                        "from": 10.0, "to": 25.0},
            "curvature": {"kind": "sine", "amplitude": 0.004, "period": 3.0},
            "driver_torque": {"kind": "square", "amplitude": 0.6, "period": 1.3, "start": 0.2}}

    def requests(t):
        if 1.5 <= t < 1.6 or t >= 3.2:        # no frames: times out, then stale
            return None
        return (3.0 * math.sin(4.0 * t) + (0.9 if t < 1.0 else 0.0), not (2.4 <= t < 2.6), t + 0.0003)

    rows, sent = [], (0.0, False, -math.inf)
    emu = Emulator(spec)
    for k in range(1, 401):
        t = (k - 1) * 0.01
        sent = requests(t) or sent
        x = emu.step(k * 0.01, *sent).truth
        rows.append((x.theta, x.rate, emu.gear.rack, x.torque, x.target,
                     x.eps_state, x.beta, x.yaw_rate, x.e_y, x.e_psi))
    ref = reference_run(spec, requests, 4.0)
    assert {r[5] for r in ref} >= {1, 2, 4}
    assert rows == ref


def test_defaults_are_the_lumped_eps_model():
    """Rigid motion of the two sides is EpsParams: J, b (b/J = 75.415 1/s), F."""
    p, lumped = SteeringParams(), EpsParams()
    assert p.inertia == lumped.inertia and p.damping == lumped.damping and p.friction == lumped.friction
    assert p.damping / p.inertia == pytest.approx(75.415)
    assert SteeringParams.from_lumped(EpsParams(inertia=0.08, damping=6.0)).inertia == 0.08
    with pytest.raises(ValueError, match="steering.breakaway_ratio"):
        SteeringParams(breakaway_ratio=0.9)


def run_gear(gear, torque, seconds, load=0.0):
    for _ in range(int(round(seconds / H))):
        gear.step(H, torque, load)
    return gear


def test_stiction_holds_below_breakaway_and_slips_above():
    p = SteeringParams()
    fp = p.friction * (1.0 - p.rack_friction_share)          # pinion-side kinetic friction, 0.7 N m
    breakaway_p, breakaway = fp * p.breakaway_ratio, p.friction * p.breakaway_ratio
    still = run_gear(SteeringGear(p), 0.98 * breakaway_p, 1.0)
    assert still.theta == 0.0 and still.rate == 0.0          # not a micro-radian of creep
    # above the pinion's breakaway but below the gear's kinetic friction: the pinion crosses
    # the dead band, knocks the rack a little, and both stop
    assert breakaway_p < 0.95 < p.friction
    play = run_gear(SteeringGear(p), 0.95, 1.0)
    assert p.backlash < play.theta < p.backlash + 0.1 * DEG and play.rate == 0.0 and play.rack_rate == 0.0
    # above the breakaway of the whole gear: it keeps moving, and above kinetic friction only
    moving = run_gear(SteeringGear(p), 1.05 * breakaway, 1.0)
    assert moving.theta > 5.0 * DEG and moving.rack > 4.0 * DEG and moving.rate > 0.0
    # once moving, kinetic friction (below breakaway) lets a smaller torque keep it going
    coast = run_gear(moving, 1.1 * p.friction, 0.5)
    assert coast.rate > 0.0


def test_backlash_reversing_the_pinion_leaves_the_road_wheel_still():
    """Turn left, let go, then reverse: the pinion crosses the 0.5 deg dead band (give or take
    the gear's deflection under the rack's friction, F_r/k each side) before the rack moves."""
    p = SteeringParams()
    gear = run_gear(run_gear(SteeringGear(p), 3.0, 0.5), 0.0, 0.5)
    assert gear.rate == 0.0 and gear.rack_rate == 0.0
    rack_before, theta_before = gear.rack, gear.theta
    travel = 0.0
    for _ in range(2000):
        gear.step(H, -3.0, 0.0)
        if gear.rack < rack_before - 1e-9:
            break
        travel = theta_before - gear.theta
    travel_deg = travel / DEG
    fr_static = p.friction * p.rack_friction_share * p.breakaway_ratio
    slack = 2.0 * fr_static / p.gear_stiffness / DEG                # 0.074 deg
    assert p.backlash_deg - slack <= travel_deg <= p.backlash_deg + slack


def test_hysteresis_loop_between_steering_wheel_and_road_wheel():
    """A slow steering-wheel cycle: the road wheel lags by the half dead band plus the rack
    friction's deflection each way (loop width 2*(backlash/2 + F_r/k) in theta_p - x_r)."""
    p = SteeringParams()
    gear = SteeringGear(p)
    diffs = []
    for i in range(4000):
        torque = 4.0 * math.sin(2.0 * math.pi * i * H / 2.0)
        gear.step(H, torque, 0.0)
        if i > 1000 and abs(gear.rack_rate) > 0.05:
            diffs.append(gear.theta - gear.rack)
    width = max(diffs) - min(diffs)
    fr = p.friction * p.rack_friction_share
    assert width == pytest.approx(2.0 * (p.backlash + fr / p.gear_stiffness), rel=0.25)


def active_ecu(params=EpsControllerParams()):
    ecu = EpsController(params)
    t = 0.0
    while ecu.state != EpsState.ACTIVE:
        ecu.step(H, t, 0.0, True, t, 0.0)
        t += H
    return ecu, t


def test_torque_step_appears_after_the_delay_with_the_lag():
    p = EpsControllerParams()
    ecu, t0 = active_ecu(p)
    rows = []
    for i in range(200):
        t = t0 + i * H
        rows.append((t - t0, ecu.step(H, t, 5.0, True, t, 0.0).torque))
    before = [q for dt, q in rows if dt < p.delay - 1e-9]
    assert max(abs(q) for q in before) == 0.0
    goal = 5.0 - p.dead_zone
    at_tau = next(q for dt, q in rows if dt >= p.delay + p.lag - 1e-9)
    assert at_tau == pytest.approx(goal * (1.0 - math.exp(-1.0)), rel=0.06)
    assert rows[-1][1] == pytest.approx(goal, rel=1e-3)


def test_dead_zone_swallows_small_requests():
    ecu, t0 = active_ecu()
    for i in range(300):
        out = ecu.step(H, t0 + i * H, 0.08, True, t0 + i * H, 0.0)
    assert out.torque == 0.0 and out.state == EpsState.ACTIVE


finite = st.floats(-1e4, 1e4, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.one_of(finite, st.sampled_from([1e9, -1e9, 42.0, -42.0])), st.booleans(),
                          st.floats(-50.0, 50.0)), min_size=1, max_size=300))
def test_saturation_and_gradient_limit_hold_for_any_request(rows):
    p = EpsControllerParams()
    ecu, t = active_ecu(p)
    last = ecu.torque
    for request, active, rate in rows:
        out = ecu.step(H, t, request, active, t, rate)
        assert abs(out.torque) <= p.torque_limit + 1e-9
        assert abs(out.torque - last) <= p.gradient_limit * H + 1e-9
        last = out.torque
        t += H


def test_state_machine():
    p = EpsControllerParams()
    ecu = EpsController(p)
    assert ecu.step(H, 0.0, 1.0, True, 0.0, 0.0).state == EpsState.OFF
    t = 0.0
    while t < p.startup_time + 2 * H:
        out = ecu.step(H, t, 1.0, False, t, 0.0)
        t += H
    assert out.state == EpsState.READY and out.torque == 0.0     # no flag: nothing applied
    out = ecu.step(H, t, 10.0, True, t, 0.0)
    assert out.state == EpsState.ACTIVE and out.target == 10.0
    t += H
    out = ecu.step(H, t, 10.0, False, t, 0.0)                    # flag cleared: ramp out
    assert out.state == EpsState.READY and out.target == pytest.approx(10.0 - p.ramp_out_rate * H)
    for _ in range(int(10.0 / p.ramp_out_rate / H) + 2):
        t += H
        out = ecu.step(H, t, 10.0, False, t, 0.0)
    assert out.target == 0.0
    # engaged again, then the requests stop arriving: temporarily unavailable after 3 periods
    t += H
    assert ecu.step(H, t, 5.0, True, t, 0.0).state == EpsState.ACTIVE
    t_last = t
    states = []
    while t < t_last + 0.05:
        t += H
        states.append((t - t_last, ecu.step(H, t, 5.0, True, t_last, 0.0).state))
    first_temp = next(dt for dt, s in states if s == EpsState.TEMPORARILY_UNAVAILABLE)
    assert first_temp == pytest.approx(p.timeout, abs=1.5 * H)
    # fresh requests with the flag still set keep it unavailable; released after recovery: ready
    t_temp = t
    while t < t_temp + p.recovery_time + 0.01:
        t += H
        assert ecu.step(H, t, 5.0, True, t, 0.0).state == EpsState.TEMPORARILY_UNAVAILABLE
    t += H
    assert ecu.step(H, t, 0.0, False, t, 0.0).state == EpsState.READY
    t += H
    assert ecu.step(H, t, math.nan, True, t, 0.0).state == EpsState.FAULT
    t += H
    assert ecu.step(H, t, 1.0, True, t, 0.0).state == EpsState.FAULT      # latched
    ecu.reset()
    assert ecu.state == EpsState.OFF


def test_ramp_out_when_the_request_times_out():
    p = EpsControllerParams()
    ecu, t = active_ecu(p)
    for _ in range(300):
        ecu.step(H, t, 8.0, True, t, 0.0)
        t += H
    t_last = t
    torques = []
    for _ in range(400):
        t += H
        torques.append(ecu.step(H, t, 8.0, True, t_last, 0.0).torque)
    assert abs(torques[-1]) < 1e-3
    steps = [a - b for a, b in zip(torques, torques[1:])]
    assert max(steps) <= p.ramp_out_rate * H * 1.01            # a ramp, not a drop


SPEC = {"name": "t", "mode": "angle", "duration": 5.0, "speed": 15.0,
        "angle_deg": {"kind": "constant", "value": 0.0}}


def test_request_applies_from_its_receive_time():
    """The EPS sees a request from the first plant step at or after its receive time."""
    a, b = Emulator(SPEC, seed=1), Emulator(SPEC, seed=1)
    for emu in (a, b):
        emu.step(0.2, 3.0, True, 0.1)
    a.step(0.3, 6.0, True, 0.25)                 # new request received at 0.25, one call
    b.step(0.25, 3.0, True, 0.1)                 # the same in two calls split at 0.25
    b.step(0.3, 6.0, True, 0.25)
    assert a.truth() == b.truth()


def test_the_emulator_steers_the_car():
    """A held torque above breakaway turns the wheel left; the car yaws left; the EPS reports
    the torque it applies."""
    emu = Emulator(SPEC)
    for k in range(1, 101):
        res = emu.step(k * 0.01, 4.0, True, (k - 1) * 0.01)
    x = res.truth
    assert x.eps_state == EpsState.ACTIVE and x.torque > 3.0
    assert x.theta > 0.0 and x.delta > 0.0 and x.yaw_rate > 0.0 and x.aligning > 0.0


def test_plant_step_cost():
    """Cost of one 1 ms plant step with every sensor role, in a 100 Hz call pattern, against a
    plain 100-iteration Python loop timed in alternation (the machine is shared: both grow
    alike under load).  Measured 1.5-1.6 loops (6.8 us against 4.4 us with the machine
    loaded; 6.9 us on a quiet one); the single-rate plant cost 22 us, over 5 loops: the
    bound, 3.5 loops, catches such gross regressions."""
    if sys.gettrace() is not None:
        pytest.skip("timing under a tracer (coverage) means nothing")
    emu = Emulator({"name": "c", "mode": "cascade", "duration": 60.0, "speed": 20.0,
                    "curvature": {"kind": "sine", "amplitude": 0.003, "period": 8.0}}, EmulatorParams())
    clock = [0.0]

    def ten_steps():
        clock[0] += 0.01
        emu.step(clock[0], 1.5, True, clock[0] - 0.01)

    ratio = cost_in_loops(ten_steps, number=50, rounds=9, per_call=10, loop_number=500)
    assert ratio <= 3.5, f"{ratio:.2f} loops a step"
