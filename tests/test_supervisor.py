"""The safety supervisor around the chain (controller.Controller): engagement, faults, the gate in place.

The car is a role store written directly (what the codec would store), at 100 Hz; every
test reads what would be sent.  The property tests drive arbitrary sequences of inputs,
commands, timings and bus states and check the sent torque against the limits.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lateral_can.chain import Mode
from lateral_can.config import load_config
from lateral_can.controller import Controller
from lateral_can.safety.engagement import State
from lateral_can.safety.flags import Fault, Limit
from lateral_can.safety.supervisor import SafetyParams, SupervisorParams
from lateral_can.safety.torque_gate import Tick, TorqueLimits, violations
from lateral_can.can.signal_map import load_interface
from lateral_can.service import DEFAULT_MAP
from lateral_can.sim import role_store

DT = 0.01
LIMITS = TorqueLimits()


class Car:
    """Role values as a straight, steady drive at 20 m/s (`values`; roles in `silent` are not refreshed);
    the EPS reports the torque sent at the previous tick unless `values["eps_torque"]` is set."""

    def __init__(self, safety: SafetyParams = SafetyParams()) -> None:
        self.store = role_store()
        _, smap = load_interface(DEFAULT_MAP)
        self.controller = Controller(self.store, safety=safety,
                                     signal_map=smap)
        self.values = dict(yaw_rate=0.0, lat_accel=0.0, speed=20.0, steer_angle=0.0, eps_torque=None,
                           driver_torque=0.0, eps_state=1, path_lat_error=0.3, path_heading_error=0.0,
                           path_curvature=0.0, path_curvature_rate=0.0, path_quality=3, command_mode=0,
                           command_angle=0.0)
        self.silent: set[str] = set()
        self.k = 0
        self.gate_ticks: list[Tick] = []
        gate = self.controller.supervisor.gate
        step = gate.step

        def spy(dt, request, measured, allowed, fault_ramp=False, hold=False):
            self.gate_ticks.append(Tick(dt, request, measured, allowed, fault_ramp, hold))
            return step(dt, request, measured, allowed, fault_ramp, hold)
        gate.step = spy

    def tick(self, lateness: float = 0.0, bus_ok: bool = True, faulted: tuple = (), dt: float = DT):
        t = self.k * DT
        for role, value in self.values.items():
            if role not in self.silent:
                self.store.set(role, self.controller.sent if value is None else float(value), t)
        self.k += 1
        return self.controller.step(t, dt, lateness, bus_ok, faulted)

    def run(self, n: int, **kw):
        return [self.tick(**kw) for _ in range(n)]

    def engage(self, mode: Mode = Mode.CASCADE):
        self.values["command_mode"] = 0
        self.run(2)
        self.values["command_mode"] = int(mode)
        return self.run(30)


def test_off_until_inputs_arrive_then_ready_and_no_latched_fault():
    car = Car()
    car.silent = set(car.values)
    r = car.run(5)[-1]
    assert (r.safety.state, r.safety.faults, r.safety.torque, r.safety.active) == (State.OFF, 0, 0.0, False)
    car.silent = set()
    r = car.run(3)[-1]
    assert (r.safety.state, r.safety.faults) == (State.READY, 0)


def test_a_command_already_on_does_not_engage_a_new_edge_does():
    car = Car()
    car.values["command_mode"] = 2
    assert car.run(50)[-1].safety.state == State.READY
    rs = car.engage()
    assert rs[-1].safety.state == State.ACTIVE and rs[-1].out.mode == Mode.CASCADE
    torques = [r.safety.torque for r in rs]
    assert any(abs(x) > 0.5 for x in torques)            # steering toward the path 0.3 m to the left
    assert all(r.safety.active for r in rs[1:])


def test_engagement_starts_from_zero_torque_and_respects_the_rate_limit():
    car = Car()
    car.values["path_lat_error"] = 3.0                     # a big error: the chain asks hard
    car.run(5)
    rs = car.engage()
    sent = [0.0] + [r.safety.torque for r in rs]
    assert max(abs(b - a) for a, b in zip(sent, sent[1:])) <= LIMITS.rate_up * DT + 1e-9
    assert violations(LIMITS, car.gate_ticks, [0.0] * (len(car.gate_ticks) - len(rs)) + sent[1:]) == []


def test_adaptation_frozen_while_not_active():
    car = Car()
    car.run(5)
    ttc = car.controller.chain.ttc                         # ABS: its adaptive laws and the slip-bias integral
    state = (ttc.kappa_hat, ttc.vartheta_hat, ttc.p_hat, ttc._bias)
    car.values["path_lat_error"] = 1.0
    car.run(50)                                            # READY: the TTC does not run, nothing adapts
    assert (ttc.kappa_hat, ttc.vartheta_hat, ttc.p_hat, ttc._bias) == state


def test_driver_override_ramps_down_at_the_down_rate_and_hands_over():
    car = Car()
    car.values["path_lat_error"] = 3.0
    car.run(5)
    car.engage()
    car.values["driver_torque"] = -3.0                     # above the 2 N m threshold
    rs = car.run(40)
    states = [r.safety.state for r in rs]
    onset = states.index(State.RAMP_DOWN)
    assert 5 <= onset <= 8                                 # 60 ms above the threshold
    ramp = [abs(r.safety.torque) for r in rs[onset - 1:]]
    assert all(b <= a for a, b in zip(ramp, ramp[1:]))
    assert all(a - b <= LIMITS.rate_down * DT + 1e-9 for a, b in zip(ramp, ramp[1:]))
    assert states[-1] == State.READY and rs[-1].safety.torque == 0.0 and not rs[-1].safety.active
    assert rs[onset].safety.reason == "driver override" and rs[onset].safety.override
    car.values["driver_torque"] = 0.0
    car.run(30)                                            # released; the command is still on: no re-engage
    assert car.tick().safety.state == State.READY


@pytest.mark.parametrize("fault, change", [
    (Fault.STALE, lambda car: car.silent.add("yaw_rate")),
    (Fault.STALE, lambda car: car.silent.add("path_lat_error")),
    (Fault.EPS, lambda car: car.values.update(eps_state=3)),
    (Fault.IMPLAUSIBLE, lambda car: car.values.update(yaw_rate=5.0)),
])
def test_a_fault_while_active_zeroes_the_torque_within_3_ticks_and_latches(fault, change):
    car = Car()
    car.values["path_lat_error"] = 3.0
    car.run(5)
    car.engage()
    assert abs(car.tick().safety.torque) > 5.0
    change(car)
    rs = car.run(40)
    first = next(i for i, r in enumerate(rs) if r.safety.faults)     # a jumping yaw rate: the EKF may see it first
    assert all(rs[i].safety.torque == 0.0 for i in range(first + 2, len(rs)))
    assert rs[first].safety.state == State.RAMP_DOWN and rs[first].safety.reason == "fault"
    assert rs[-1].safety.state == State.FAULT and rs[-1].safety.faults & fault and not rs[-1].safety.active


def test_eps_temporarily_unavailable_zeroes_the_torque_and_resumes_without_a_fault():
    car = Car()
    car.values["path_lat_error"] = 3.0
    car.run(5)
    car.engage()
    assert abs(car.tick().safety.torque) > 5.0
    car.values["eps_state"] = 4
    rs = car.run(10)
    assert all(r.safety.torque == 0.0 and not r.safety.active for r in rs[2:])
    assert all(r.safety.state == State.ACTIVE and r.safety.faults == 0 for r in rs)
    car.values["eps_state"] = 1
    rs = car.run(10)
    assert rs[0].safety.active and abs(rs[-1].safety.torque) > 5.0


def test_fault_latches_until_gone_and_a_new_engage():
    car = Car()
    car.run(5)
    car.engage()
    car.silent.add("yaw_rate")
    car.run(20)
    car.silent.clear()
    rs = car.run(20)                                       # the fault is gone, the command still on
    assert rs[-1].safety.state == State.FAULT and rs[-1].safety.torque == 0.0
    assert rs[-1].safety.faults == Fault.STALE              # the latched cause is still reported
    rs = car.engage()
    assert rs[-1].safety.state == State.ACTIVE and rs[-1].safety.faults == 0


def test_late_ticks_hold_the_torque_and_repeated_ones_fault():
    car = Car()
    car.values["path_lat_error"] = 3.0
    car.run(5)
    car.engage()
    before = car.tick().safety.torque
    r = car.tick(lateness=0.006)
    assert r.safety.limits & Limit.OVERRUN_HOLD and r.safety.torque == before and r.safety.faults == 0
    rs = car.run(9, lateness=0.006)
    assert not rs[-2].safety.faults and rs[-1].safety.faults & Fault.OVERRUN and rs[-1].safety.state == State.RAMP_DOWN


@pytest.mark.parametrize("fault, kw", [(Fault.BUS_ERROR, dict(bus_ok=False)), (Fault.BAD_FRAMES, dict(faulted=("VEHICLE_DYNAMICS",)))])
def test_bus_and_frame_faults(fault, kw):
    car = Car()
    car.run(5)
    car.engage()
    rs = car.run(5, **kw)
    assert rs[0].safety.faults & fault and rs[2].safety.torque == 0.0 and rs[-1].safety.state == State.FAULT


def test_bad_frames_of_a_message_the_mode_does_not_need_are_no_fault():
    car = Car()
    car.values["command_angle"] = 0.1
    car.run(5)
    car.engage(Mode.ANGLE)
    rs = car.run(5, faulted=("PATH_ERRORS",))
    assert rs[-1].safety.state == State.ACTIVE and rs[-1].safety.faults == 0
    rs = car.run(5, faulted=("STEERING",))
    assert rs[-1].safety.faults & Fault.BAD_FRAMES


def test_a_silent_bus_faults_only_after_the_first_frame():
    car = Car()
    car.silent = set(car.values)
    assert car.run(30)[-1].safety.faults == 0             # nothing ever received: not ready, no fault
    car.silent = set()
    car.run(3)
    car.silent = set(car.values)
    rs = car.run(15)
    assert rs[-1].safety.faults & Fault.BUS_SILENT and rs[-1].safety.state == State.FAULT


def test_estimator_divergence_resets_the_estimators_and_faults():
    car = Car()
    car.run(5)
    car.engage()
    car.values["lat_accel"] = 14.0                         # a_y far from v*r: the EKF's innovations explode
    rs = car.run(30)
    hit = [r for r in rs if r.safety.faults & Fault.ESTIMATOR]
    assert hit and any(r.safety.reset_estimators for r in hit)
    assert rs[-1].safety.state == State.FAULT and rs[-1].safety.torque == 0.0


def test_a_chain_rejecting_its_input_while_active_is_a_fault():
    car = Car()
    car.run(5)
    car.engage()
    car.values["speed"] = 0.05                             # below every controller's usable speed
    rs = car.run(10)
    assert any(r.safety.faults & Fault.CHAIN for r in rs) and rs[-1].safety.torque == 0.0


ROLES = ("yaw_rate", "lat_accel", "speed", "steer_angle", "eps_torque", "driver_torque", "path_lat_error")
VALUE = st.one_of(st.floats(-50, 50), st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e9]))
STEP = st.fixed_dictionaries(dict(
    values=st.dictionaries(st.sampled_from(ROLES), VALUE, max_size=2),
    silent=st.sets(st.sampled_from(ROLES + ("command_mode",)), max_size=2),
    command=st.sampled_from([0, 0, 1, 2, 2]), eps_state=st.sampled_from([1, 1, 1, 2, 3, 4]),
    lateness=st.sampled_from([0.0, 0.0, 0.0, 0.002, 0.006, 0.05]),
    dt=st.sampled_from([DT, DT, DT, DT, 0.02, 0.0, -0.01, math.nan]),
    bus_ok=st.sampled_from([True, True, True, False]),
    faulted=st.sampled_from([(), (), (), ("VEHICLE_DYNAMICS",), ("PATH_ERRORS",)]),
    repeat=st.integers(1, 12)))


def check_sequence(steps) -> None:
    car = Car()
    car.values["path_lat_error"] = 2.0
    sent, prev_state = [], State.OFF
    for s in steps:
        car.values.update(s["values"], command_mode=s["command"], eps_state=s["eps_state"])
        car.silent = s["silent"]
        for _ in range(s["repeat"]):
            r = car.tick(lateness=s["lateness"], bus_ok=s["bus_ok"], faulted=s["faulted"], dt=s["dt"])
            x = r.safety
            last = sent[-1] if sent else 0.0
            assert math.isfinite(x.torque) and abs(x.torque) <= LIMITS.max_torque
            assert abs(x.torque - last) <= max(LIMITS.rate_up, LIMITS.rate_down) * LIMITS.max_dt + 1e-9
            if x.state not in (State.ACTIVE, State.RAMP_DOWN):
                assert x.torque == 0.0 and not x.active
            if not x.active:
                assert x.torque == 0.0
            if x.state == State.RAMP_DOWN:
                assert abs(x.torque) <= abs(last) and x.torque * last >= 0.0
            if x.state == State.ACTIVE:
                assert prev_state in (State.ACTIVE, State.READY, State.FAULT) and x.faults == 0
            sent.append(x.torque)
            prev_state = x.state
    assert violations(LIMITS, car.gate_ticks, sent) == []


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(STEP, min_size=1, max_size=12))
def test_sent_torque_within_the_limits_over_arbitrary_sequences(steps):
    check_sequence(steps)


@pytest.mark.slow
@settings(max_examples=20000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(STEP, min_size=1, max_size=30))
def test_sent_torque_within_the_limits_long_run(steps):
    check_sequence(steps)


def test_fault_ramp_reaches_zero_in_3_ticks_from_full_torque():
    car = Car(SafetyParams(supervisor=SupervisorParams()))
    car.values["path_lat_error"] = 30.0                    # saturate: the chain asks for the maximum
    car.run(5)
    car.engage()
    car.run(30)
    assert abs(car.tick().safety.torque) > 20.0
    rs = car.run(4, bus_ok=False)
    assert [r.safety.torque == 0.0 for r in rs] == [False, False, True, True]


@pytest.mark.parametrize("key, value", [("overrun_bound", 0.0), ("bus_timeout", math.nan), ("overrun_limit", 0)])
def test_supervisor_params_name_the_bad_key(key, value):
    with pytest.raises(ValueError, match=f"supervisor.{key}"):
        SupervisorParams(**{key: value})


def test_a_fraction_for_the_overrun_count_is_refused_naming_the_key():
    """By the configuration; built directly, by mypyc's type check (compiled) or the ValueError (source)."""
    with pytest.raises(ValueError, match="supervisor.overrun_limit must be an integer"):
        load_config(overrides=["supervisor.overrun_limit=2.5"])
    with pytest.raises((TypeError, ValueError)):
        SupervisorParams(overrun_limit=2.5)


def test_reset_forgets_engagement_faults_and_the_last_torque():
    car = Car()
    car.values["path_lat_error"] = 3.0
    car.run(5)
    car.engage()
    car.silent.add("yaw_rate")
    car.run(5)
    car.controller.reset()
    assert (car.controller.sent, car.controller.supervisor.latched, car.controller.supervisor.engagement.state) == \
        (0.0, 0, State.OFF)


def test_a_role_back_from_stale_is_not_judged_on_its_stored_value():
    """The yaw rate stale for 2 s in a weave: its stored value stays the same to the bit while the
    steering model's yaw rate moves, which is what the stuck check looks for.  The monitor gets
    NaN for a stale role (nothing to judge, its hold restarts), so the fresh yaw rate after the
    gap is plausible; judged on the stored value it faulted IMPLAUSIBLE (stuck) on its return."""
    car = Car()
    mon = car.controller.supervisor.plausibility
    v = car.values["speed"]
    gain = v / (mon._ratio * (mon._wheelbase + mon._k_us * v * v))    # yaw rate per steering-wheel rad

    def weave(seconds):
        out = []
        for _ in range(int(seconds / DT)):
            steer = 0.5 * math.sin(2.0 * math.pi * 0.5 * car.k * DT)
            yaw = gain * steer           # the straight lane's heading, as the camera sees it, turns against the car
            car.values.update(steer_angle=steer, yaw_rate=yaw, lat_accel=v * yaw,
                              path_heading_error=car.values["path_heading_error"] - yaw * DT)
            out.append(car.tick())
        return out

    assert all(r.safety.state == State.READY and r.safety.faults == 0 for r in weave(3.0)[10:])
    car.silent = {"yaw_rate"}
    assert {r.safety.state for r in weave(2.0)[30:]} == {State.OFF}
    car.silent = set()
    back = weave(2.0)
    assert all(r.safety.faults == 0 for r in back) and back[-1].safety.state == State.READY
