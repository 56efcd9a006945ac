"""Signal plausibility: each check trips on its fault within a stated number of ticks, never
over nominal closed-loop runs of the emulator, and flags the real Ford Fusion's yaw rate."""

from __future__ import annotations

import glob
import math
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from hil import scenario as hil_scenario
from hil.plant import Emulator, EmulatorParams
from lateral_can.can.codec import Codec
from lateral_can.can.signal_map import load_interface
from lateral_can.chain import Chain, ChainParams, Mode
from lateral_can.inputs import InputReader
from lateral_can.models.vehicle import G, VehicleParams, steady_state
from lateral_can.safety.plausibility import (PAIR_LAT_STEER, PAIR_YAW_LAT, PAIR_YAW_STEER, REQUIRED, ROLES,
                                             Plausibility, PlausibilityMonitor, PlausibilityParams, Reason,
                                             role_reason)
from lateral_can.sim import role_store
from timing import cost_in_loops

DT = 0.01
CAR = EmulatorParams().car.vehicle
REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
FORD_MAP = REPO / "dbc" / "ford_fusion.map.toml"
# A Ford Fusion (wheelbase 2.85 m); cornering stiffness and ratio are the defaults' (not calibrated).
FUSION = VehicleParams(mass=1700.0, yaw_inertia=2900.0, lf=1.15, lr=1.70)
FUSION_WHEEL_RADIUS = 0.325  # m: rear wheels' rad/s * 0.325 = 0x415 Veh_V_ActlBrk to 0.1 % (see the map)


# ---- nominal closed-loop runs of the emulator: what the chain sees, per tick

DURATION = {"ttc-sine-0.01": 10.0}   # s: the first curve and the turn back are enough


def record(name: str) -> np.ndarray:
    """Closed loop as lateral_can.sim.run: per tick t and the decoded (held) sensor values."""
    spec = hil_scenario.load(name)
    spec["duration"] = DURATION.get(name, spec["duration"])
    emu = Emulator(spec, EmulatorParams(), seed=0)
    chain = Chain(ChainParams())
    store = role_store()
    reader = InputReader(store)
    index, values, times = store.index, store.values, store.times
    torque, active, sent_at = 0.0, False, -math.inf
    rows = []
    for k in range(int(round(spec["duration"] / DT))):
        t = k * DT
        for role, ts, value in emu.step(t, torque, active, sent_at).samples:
            i = index.get(role)
            if i is not None:
                values[i] = value
                times[i] = ts
        tick = reader.read(t, torque)
        out = chain.step(DT, tick.chain)
        active = out.mode != Mode.OFF and out.valid
        torque, sent_at = (out.torque if active else 0.0), t
        c = tick.chain
        rows.append((t, c.yaw_rate, c.lat_accel, c.speed, c.steer_angle, tick.eps_torque, tick.driver_torque))
    return np.array(rows)


_RUNS: dict[str, np.ndarray] = {}


def run_of(name: str) -> np.ndarray:
    if name not in _RUNS:
        _RUNS[name] = record(name)
    return _RUNS[name]


def monitor_over(rows: np.ndarray, params: PlausibilityParams = PlausibilityParams(),
                 vehicle: VehicleParams = CAR) -> list[Plausibility]:
    mon = PlausibilityMonitor(params, vehicle)
    return [mon.step(DT, *map(float, r[1:])) for r in rows]


def first_flag(results: list[Plausibility], role: str, start: int = 0) -> int | None:
    """Ticks from `start` to the first tick with `role` implausible (None: never)."""
    i = ROLES.index(role)
    return next((k - start for k in range(start, len(results)) if results[k].mask >> i & 1), None)


def tick_at(rows: np.ndarray, t: float) -> int:
    return int(np.searchsorted(rows[:, 0], t - 1e-9))


# Banked test-track scenarios need the bank allowance of their bank (public roads: the default).
NOMINAL = {
    "ttc-sine-0.01": PlausibilityParams(),
    "sac-sine-40": PlausibilityParams(),
    "sac-square-18-fast": PlausibilityParams(),
    "sac-step-200": PlausibilityParams(),
    "bank-13-19": PlausibilityParams(bank_accel=G * math.sin(math.radians(21.0))),
}


@pytest.mark.parametrize("name", sorted(NOMINAL))
def test_nominal_runs_raise_no_flag(name):
    rows = run_of(name)
    results = monitor_over(rows, NOMINAL[name])
    start = tick_at(rows, 0.05)  # before the first speed frame (6 ms) the speed is NaN: NONFINITE
    assert results[0].speed is False and results[0].reason == Reason.NONFINITE
    flagged = [k for k in range(start, len(results)) if not results[k].ok]
    assert flagged == []
    assert all(r.valid for r in results)


# ---- synthetic faults on a nominal run (ttc-sine-0.01: 15 m/s, curvature sine from t = 2 s;
# the first curve peaks at t = 4.5 s with psi' = 0.15 rad/s and a_y = 2.25 m/s^2)

def faulted(name: str, col: int, fn, t0: float, t1: float = math.inf) -> tuple[np.ndarray, int]:
    rows = run_of(name).copy()
    k0, k1 = tick_at(rows, t0), tick_at(rows, t1)
    rows[k0:k1, col] = [fn(k, x) for k, x in zip(range(k1 - k0), rows[k0:k1, col])]
    return rows, k0


YAW, LAT, SPEED, STEER, EPS, DRIVER = 1, 2, 3, 4, 5, 6


def test_yaw_garbage_is_flagged_within_20_ticks():
    rng = np.random.default_rng(1)
    rows, k0 = faulted("ttc-sine-0.01", YAW, lambda k, x: rng.uniform(-6.5, 6.6), 3.0)
    results = monitor_over(rows)
    assert first_flag(results, "yaw_rate", k0) <= 20
    assert first_flag(results, "yaw_rate") >= k0
    flagged = np.mean([not r.yaw_rate for r in results[k0 + 20:]])
    assert flagged == 1.0
    assert {role_reason(r, "yaw_rate") for r in results[k0 + 20:]} <= {Reason.RANGE, Reason.RATE}
    others = [r.lat_accel and r.speed and r.steer_angle for r in results[tick_at(rows, 0.05):]]
    assert all(others)


def test_nan_is_implausible_at_once_and_only_while_it_lasts():
    rows, k0 = faulted("ttc-sine-0.01", LAT, lambda k, x: math.nan, 3.0, 3.5)
    results = monitor_over(rows)
    k1 = tick_at(rows, 3.5)
    assert first_flag(results, "lat_accel", k0) == 0
    assert all(role_reason(r, "lat_accel") == Reason.NONFINITE for r in results[k0:k1])
    assert all(r.lat_accel for r in results[k1:])
    assert all(r.role == "lat_accel" for r in results[k0:k1])


@pytest.mark.parametrize("col, role, value, reason", [
    (YAW, "yaw_rate", 2.5, Reason.RANGE),           # > 2 rad/s
    (LAT, "lat_accel", -16.0, Reason.RANGE),        # > 1.5 g
    (SPEED, "speed", 75.0, Reason.RANGE),           # 270 km/h
    (SPEED, "speed", -12.0, Reason.RANGE),          # reversing at 43 km/h
    (STEER, "steer_angle", 11.0, Reason.RANGE),     # 630 deg
    (EPS, "eps_torque", 120.0, Reason.RANGE),
    (DRIVER, "driver_torque", -60.0, Reason.RANGE),
])
def test_out_of_range_is_flagged_in_10_ticks(col, role, value, reason):
    rows, k0 = faulted("ttc-sine-0.01", col, lambda k, x: value, 3.0)
    results = monitor_over(rows)
    assert first_flag(results, role, k0) == 9   # t_on = 0.1 s: the 10th bad tick
    assert role_reason(results[k0 + 9], role) == reason
    assert first_flag(results, role, tick_at(rows, 0.05)) == k0 + 9 - tick_at(rows, 0.05)


@pytest.mark.parametrize("col, role, step", [
    (YAW, "yaw_rate", 0.3),       # rad/s in one tick: 30 rad/s^2
    (LAT, "lat_accel", 6.0),      # m/s^2 in one tick: 600 m/s^3
    (SPEED, "speed", 1.5),        # m/s in one tick: 15 g
    (STEER, "steer_angle", 0.5),  # rad in one tick: 50 rad/s
])
def test_jumps(col, role, step):
    # One jump and back (a glitch): two bad ticks, no flag.
    rows, k0 = faulted("ttc-sine-0.01", col, lambda k, x: x + step, 3.0, 3.01)
    assert first_flag(monitor_over(rows), role, tick_at(rows, 0.05)) is None
    # A signal jumping up and down every tick: RATE within 10 ticks.
    rows, k0 = faulted("ttc-sine-0.01", col, lambda k, x: x + step * (k % 2), 3.0)
    results = monitor_over(rows)
    assert first_flag(results, role, k0) <= 10
    assert role_reason(results[k0 + 10], role) == Reason.RATE


def test_three_tick_glitch_is_not_a_fault():
    rows, k0 = faulted("ttc-sine-0.01", YAW, lambda k, x: 5.0, 3.0, 3.03)
    results = monitor_over(rows)
    assert first_flag(results, "yaw_rate", tick_at(rows, 0.05)) is None


def test_bad_half_the_time_latches_and_clears_after_t_off():
    # 2 bad ticks in 3: net evidence 1/3 tick per tick -> 0.1 s after 30 ticks.
    rows, k0 = faulted("ttc-sine-0.01", YAW, lambda k, x: 3.0 if k % 3 else x, 3.0, 4.0)
    results = monitor_over(rows)
    n = first_flag(results, "yaw_rate", k0)
    assert 25 <= n <= 32
    k1 = tick_at(rows, 4.0)
    assert all(not r.yaw_rate for r in results[k0 + n:k1])
    # good again from 4.0 s: released after t_off = 1 s (100 ticks), not before
    back = next(k for k in range(k1, len(results)) if results[k].yaw_rate)
    assert 97 <= back - k1 <= 100


@pytest.mark.parametrize("col, role", [(YAW, "yaw_rate"), (LAT, "lat_accel")])
def test_stuck_while_steering_moves(col, role):
    # Frozen at t = 3 s while the curve builds up: unchanged 1 s with the steering moving.
    rows = run_of("ttc-sine-0.01")
    k0 = tick_at(rows, 3.0)
    frozen = float(rows[k0, col])
    rows, k0 = faulted("ttc-sine-0.01", col, lambda k, x: frozen, 3.0)
    results = monitor_over(rows)
    n = first_flag(results, role, k0)
    assert 100 + 9 <= n <= 100 + 9 + 5     # stuck_time, then t_on
    assert role_reason(results[k0 + n], role) == Reason.STUCK


def test_constant_quantised_sensors_are_not_stuck_at_standstill_or_straight_ahead():
    mon = PlausibilityMonitor(vehicle=CAR)
    # 10 s at standstill, every value constant to the bit, the wheel turned slowly: no flag
    for k in range(1000):
        r = mon.step(DT, 0.0, 0.0, 0.0, 0.5 * math.sin(0.5 * k * DT))
        assert r.ok
    # 10 s straight ahead at 25 m/s, yaw rate and a_y constant, the wheel still: no flag
    for k in range(1000):
        assert mon.step(DT, 0.0005, 0.02, 25.0, 0.0).ok


def test_stuck_needs_stuck_speed():
    # A frozen yaw rate while the wheel moves: not stuck at 7 m/s below stuck_speed = 10 m/s
    # (the voting, from check_speed = 5 m/s, still runs).  Above it, the value has been held
    # for 3 s already: flagged once the steering model has moved 0.02 rad/s, then t_on.
    params = PlausibilityParams(stuck_speed=10.0, bank_accel=100.0, tol_rel=10.0)
    mon = PlausibilityMonitor(params, CAR)
    wheel = [0.3 * math.sin(2.0 * k * DT) for k in range(800)]
    assert all(mon.step(DT, 0.05, 0.3, 7.0, wheel[k]).ok for k in range(300))
    results = [mon.step(DT, 0.05, 0.3, 12.0, wheel[k]) for k in range(300, 800)]
    n = first_flag(results, "yaw_rate")
    assert 9 < n <= 50
    assert role_reason(results[n], "yaw_rate") == Reason.STUCK


def test_offset_yaw_rate_is_voted_out():
    # +0.3 rad/s on the yaw rate at 15 m/s (curve from t = 2 s): both pairs with the yaw
    # rate disagree, a_y/v and the steering model agree -> the yaw rate, not the others.
    rows, k0 = faulted("ttc-sine-0.01", YAW, lambda k, x: x + 0.3, 3.0)
    results = monitor_over(rows)
    n = first_flag(results, "yaw_rate", k0)
    assert n <= 110        # filter (0.3 s) to cross the tolerance, then t_on_inconsistent 0.5 s
    assert role_reason(results[k0 + n], "yaw_rate") == Reason.INCONSISTENT
    assert results[k0 + n].pairs == PAIR_YAW_LAT | PAIR_YAW_STEER
    assert all(r.lat_accel and r.steer_angle and r.speed for r in results[tick_at(rows, 0.05):])


def test_stuck_steering_angle_is_voted_out_in_a_curve():
    # The steering sensor freezes at t = 1.5 s, before a +-40 deg sine at 17.9 m/s:
    # yaw rate and a_y agree with each other, not with the steering model.
    rows = run_of("sac-sine-40")
    k0 = tick_at(rows, 1.5)
    frozen = float(rows[k0, STEER])
    rows, k0 = faulted("sac-sine-40", STEER, lambda k, x: frozen, 1.5)
    results = monitor_over(rows)
    n = first_flag(results, "steer_angle", k0)
    assert n <= 300        # the car must first turn away from the frozen angle (sine peak at 2 s)
    assert role_reason(results[k0 + n], "steer_angle") == Reason.INCONSISTENT
    assert all(r.yaw_rate and r.lat_accel for r in results[tick_at(rows, 0.05):])


def test_sign_error_of_lat_accel_is_voted_out():
    # a_y with the wrong sign (a map without its factor -1) in the +-40 deg sine at 17.9 m/s
    rows, k0 = faulted("sac-sine-40", LAT, lambda k, x: -x, 0.0)
    results = monitor_over(rows)
    n = first_flag(results, "lat_accel")
    assert n <= tick_at(rows, 3.0)   # the first half wave peaks at t = 2 s
    assert role_reason(results[n], "lat_accel") == Reason.INCONSISTENT
    assert all(r.yaw_rate and r.steer_angle for r in results[tick_at(rows, 0.05):])


def test_all_three_disagreeing_blames_no_one():
    mon = PlausibilityMonitor(vehicle=CAR)
    for _ in range(300):  # yaw rate, a_y/v and the steering model: 0.5, 0 and -0.5 rad/s at 20 m/s
        r = mon.step(DT, 0.5, 0.0, 20.0, -0.5 * 15.0 * (CAR.wheelbase + CAR.understeer_gradient() * 400.0) / 20.0)
    assert r.pairs == PAIR_YAW_LAT | PAIR_YAW_STEER | PAIR_LAT_STEER
    assert r.ok


def test_the_steering_model_is_the_steady_state_of_models_vehicle():
    # Exact steady cornering (vehicle.steady_state, with the steering's compliance) on a flat road
    # agrees to 1e-9 rad/s.
    tight = PlausibilityParams(tol_abs=1e-9, tol_rel=1e-12, bank_accel=1e-12)
    c = CAR.coefficients()
    for v, kappa in ((8.0, 0.02), (20.0, -0.004), (35.0, 0.002)):
        mon = PlausibilityMonitor(tight, CAR)
        theta = CAR.steering_ratio * (steady_state(c, v, kappa).delta + CAR.steer_compliance * v * v * kappa)
        for _ in range(5):
            r = mon.step(DT, v * kappa, v * v * kappa, v, theta)
        assert r.pairs == 0 and r.ok
        r = mon.step(DT, v * kappa * (1 + 1e-6), v * v * kappa, v, theta)
        assert r.pairs & PAIR_YAW_STEER


def test_the_accelerometer_on_a_rolling_body_is_read_through_its_tilt():
    # A body rolling k per m/s^2: the sensor reads a_y*(1 + g*k).  A monitor whose vehicle has the
    # car's roll gradient agrees to the tight tolerance; one that does not know it sees r_a 5.1 % high.
    tight = PlausibilityParams(tol_abs=1e-9, tol_rel=1e-12, bank_accel=1e-12)
    rolling = VehicleParams(roll_gradient=math.radians(0.3))
    v, kappa = 20.0, 0.004
    delta = steady_state(CAR.coefficients(), v, kappa).delta
    theta = CAR.steering_ratio * (delta + CAR.steer_compliance * v * v * kappa)
    reading = v * v * kappa * rolling.lat_accel_gain
    for model, pairs in ((rolling, 0), (CAR, PAIR_YAW_LAT | PAIR_LAT_STEER)):
        mon = PlausibilityMonitor(tight, model)
        for _ in range(5):
            r = mon.step(DT, v * kappa, reading, v, theta)
        assert r.pairs == pairs


def test_bank_allowance_by_pair():
    # Steady cornering on a bank: a_y reads v*r - g*sin(bank), the steering follows the tire
    # force.  9 deg (the default's 1.5 m/s^2 is 8.8 deg) passes; 15 deg is seen.
    v, kappa = 25.0, 0.004
    k_us, L = CAR.steer_gradient(), CAR.wheelbase
    for bank_deg, expect in ((8.0, 0), (15.0, PAIR_YAW_LAT)):
        a = v * v * kappa - G * math.sin(math.radians(bank_deg))
        theta = CAR.steering_ratio * (L * kappa + k_us * a)
        mon = PlausibilityMonitor(PlausibilityParams(tol_rel=1e-9, tol_abs=0.001), CAR)
        for _ in range(200):
            r = mon.step(DT, v * kappa, a, v, theta)
        assert r.pairs & PAIR_YAW_LAT == expect


def test_low_speed_skips_the_voting_and_stuck_checks():
    mon = PlausibilityMonitor(vehicle=CAR)
    for k in range(500):
        r = mon.step(DT, 0.3, -1.0, 4.9, 0.2 * math.sin(k * DT))
        assert r.ok and r.pairs == 0


def test_implausible_speed_stops_the_voting():
    mon = PlausibilityMonitor(vehicle=CAR)
    for _ in range(200):
        r = mon.step(DT, 0.5, 0.0, 90.0, 0.0)
    assert r.mask == 1 << ROLES.index("speed") and r.pairs == 0 and r.role == "speed"


def test_absent_torques_are_not_faults_and_keep_their_verdict():
    mon = PlausibilityMonitor(vehicle=CAR)
    for _ in range(20):
        r = mon.step(DT, 0.0, 0.0, 10.0, 0.0, math.nan, 80.0)
    assert not r.driver_torque and r.eps_torque
    r = mon.step(DT, 0.0, 0.0, 10.0, 0.0, math.nan, math.nan)
    assert not r.driver_torque and role_reason(r, "driver_torque") == Reason.RANGE


def test_bad_dt_repeats_the_verdict_and_leaves_the_state():
    mon = PlausibilityMonitor(vehicle=CAR)
    r0 = mon.step(0.0, 0.0, 0.0, 10.0, 0.0)
    assert r0.valid is False and r0.mask == 0b1111 and not r0.ok
    assert [role_reason(r0, role) for role in REQUIRED] == [Reason.NONFINITE] * 4
    r1 = mon.step(DT, 0.0, 0.0, 10.0, 0.0)
    assert r1.valid and r1.ok
    for dt in (-DT, math.nan, math.inf):
        r = mon.step(dt, 9.0, 0.0, 10.0, 0.0)
        assert r == r1._replace(valid=False)
    assert mon.step(DT, 0.0, 0.0, 10.0, 0.0) == r1
    mon.step(DT / 2, 0.0, 0.0, 10.0, 0.0)   # another dt: the filter constant follows
    mon.reset()
    assert mon.step(-1.0, 0.0, 0.0, 10.0, 0.0) == r0


def test_first_role_and_reasons_follow_the_role_order():
    mon = PlausibilityMonitor(vehicle=CAR)
    for _ in range(10):
        r = mon.step(DT, 0.0, 20.0, 10.0, 0.0, 0.0, 99.0)
    assert r.role == "lat_accel" and r.reason == Reason.RANGE
    assert r.mask == (1 << 1) | (1 << 5)
    assert [role_reason(r, role) for role in ROLES] == [Reason.NONE, Reason.RANGE, Reason.NONE, Reason.NONE,
                                                        Reason.NONE, Reason.RANGE]
    assert (r.yaw_rate, r.lat_accel, r.speed, r.steer_angle, r.eps_torque, r.driver_torque) == (
        True, False, True, True, True, False)


@pytest.mark.parametrize("name, value", [
    ("yaw_rate_max", 0.0), ("t_on", -1.0), ("filter_tau", math.nan), ("bank_accel", math.inf)])
def test_params_are_validated(name, value):
    with pytest.raises(ValueError, match=f"plausibility.{name} must be > 0"):
        PlausibilityParams(**{name: value})


def test_speed_bounds_are_validated():
    with pytest.raises(ValueError, match="plausibility.speed_min must be finite"):
        PlausibilityParams(speed_min=-math.inf)
    with pytest.raises(ValueError, match="plausibility.speed_min must be < speed_max"):
        PlausibilityParams(speed_min=80.0)
    assert PlausibilityParams(speed_min=0.0).speed_min == 0.0


def test_step_cost():
    if sys.gettrace() is not None:
        pytest.skip("timing under a tracer (coverage) means nothing")
    mon = PlausibilityMonitor(vehicle=CAR)
    rows = run_of("ttc-sine-0.01")[100:1000]
    args = [tuple(map(float, r[1:])) for r in rows]
    it = iter(args * 400)
    step = mon.step
    # The step costs 2.5-5 plain 100-iteration loops.
    assert cost_in_loops(lambda: step(DT, *next(it)), number=1000, rounds=15) < 8.0


# ---- the real Ford Fusion logs (candump -L), decoded with dbc/ford_fusion.map.toml

def _frames(path: str):
    for line in open(path):
        parts = line.split()
        if len(parts) < 3:
            continue
        ident, data = parts[2].split("#")
        t = float(parts[0][1:-1])
        yield t, can.Message(timestamp=t, arbitration_id=int(ident, 16), is_extended_id=len(ident) > 3,
                             data=bytes.fromhex(data))


def replay_ford(path: str) -> list[tuple[float, float, bool, Plausibility]]:
    """100 Hz ticks on the log's time: (t, speed, yaw fresh, verdict).  Roles stale -> NaN.
    Speed: mean rear wheel speed of WheelSpeed_CG1 times the rolling radius (not mappable yet)."""
    db, smap = load_interface(FORD_MAP)
    codec = Codec(db, smap)
    wheels = db.get_message_by_name("WheelSpeed_CG1")
    mon = PlausibilityMonitor(PlausibilityParams(), FUSION)
    snap_roles = ("yaw_rate", "lat_accel", "steer_angle", "driver_torque")
    frames = list(_frames(path))
    t = frames[0][0]
    k, speed, speed_t = 0, math.nan, -math.inf
    out = []
    while k < len(frames):
        t += DT
        while k < len(frames) and frames[k][0] <= t:
            ts, msg = frames[k]
            k += 1
            if msg.arbitration_id == wheels.frame_id:
                w = wheels.decode(msg.data)
                speed, speed_t = 0.5 * (w["WhlRl_W_Meas"] + w["WhlRr_W_Meas"]) * FUSION_WHEEL_RADIUS, ts
            else:
                codec.decode(msg, ts)
        snap = codec.store.snapshot(t)
        yaw, lat, steer, driver = (snap[r].value if not snap[r].stale else math.nan for r in snap_roles)
        v = speed if t - speed_t <= 0.05 else math.nan
        out.append((t, v, yaw == yaw, mon.step(DT, yaw, lat, v, steer, math.nan, driver)))
    return out


FORD_LOGS = sorted(glob.glob(str(DATA / "ford_fusion" / "*.log")))


@pytest.fixture(scope="module")
def ford():
    if not FORD_LOGS or not FORD_MAP.exists():
        pytest.skip("no ../shared/data/ford_fusion logs")
    return {Path(p).name: replay_ford(p) for p in FORD_LOGS}


def test_ford_yaw_rate_is_flagged_in_every_moving_log(ford):
    moving_logs = 0
    for name, rows in ford.items():
        moving = [r for r in rows if r[1] >= 1.0]
        if not moving:
            continue
        moving_logs += 1
        fresh = [r for r in moving if r[2]]
        flagged = np.mean([not r[3].yaw_rate for r in fresh])
        first = next(i for i, r in enumerate(fresh) if not r[3].yaw_rate)
        assert first <= 35, name                       # 0.35 s
        assert flagged >= 0.70, name                  # 0.71 in the 0.5 s log, 0.94-0.99 in the others
        assert all(not r[3].yaw_rate for r in fresh[first:]), name   # never released
        assert {role_reason(r[3], "yaw_rate") for r in fresh[first:]} <= {Reason.RANGE, Reason.RATE}
    assert moving_logs == 6


def test_ford_other_signals_are_plausible(ford):
    for name, rows in ford.items():
        moving = [r for r in rows if r[1] >= 1.0]
        for role in ("lat_accel", "speed", "steer_angle", "driver_torque"):
            # ticks before a role's first frame (NaN: NONFINITE) are not verdicts on the signal
            judged = [r for r in moving if role_reason(r[3], role) != Reason.NONFINITE]
            if judged:
                assert np.mean([getattr(r[3], role) for r in judged]) >= 0.99, (name, role)


def test_ford_power_up_values_are_out_of_range(ford):
    # turning_on_car: the car stands; at power-up Accel_Data reads 41.9 m/s^2 (all bits set)
    rows = ford.get("turning_on_car.log")
    if rows is None:
        pytest.skip("turning_on_car.log absent")
    assert all(not (r[1] >= 1.0) for r in rows)
    assert any(role_reason(r[3], "lat_accel") == Reason.RANGE for r in rows)
    assert np.mean([not r[3].yaw_rate for r in rows]) > 0.95


def test_the_verdict_is_the_last_steps_result_and_a_bad_dt_does_not_replace_it():
    mon = PlausibilityMonitor(vehicle=CAR)
    first = mon.step(DT, 0.1, 2.0, 20.0, 0.5)
    assert mon.verdict is first and first.valid
    held = mon.step(math.nan, 0.1, 2.0, 20.0, 0.5)
    assert not held.valid and mon.verdict is first
