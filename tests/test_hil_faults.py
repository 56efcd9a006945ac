"""Fault injection on the emulated car's bus side (hil/faults.py, BusCar): every kind gives
the exact frames it claims, judged by the service's own codec (lateral_can.can.codec)."""

import math
import os

import can
import numpy as np
import pytest
from scipy import stats

from hil import scenario
from hil.bus_car import DEFAULT_MAP, BusCar
from hil.faults import DEFAULTS, KINDS, Fault, FaultInjector, parse_faults
from lateral_can.can.codec import Codec
from lateral_can.can.signal_map import load_interface
from lateral_can.scenarios import Scenario

DB, SMAP = load_interface(DEFAULT_MAP)
ID = {m.name: m.frame_id for m in DB.messages}
DEG = math.pi / 180.0
# straight road; a driver's sine on the wheel so that the steering and the yaw rate move
SPEC = {"name": "faults", "mode": "cascade", "duration": 10.0, "speed": 20.0,
        "driver_torque": {"kind": "sine", "amplitude": 3.0, "period": 1.0}}


def car(faults=(), seed=0, **spec):
    return BusCar({**SPEC, **spec, "faults": list(faults)}, None, seed=seed)


def run(faults=(), t_end=1.0, step=0.001, seed=0, calls=None, **spec):
    """The frames the car emits up to t_end, advancing every `step`; `calls` collects
    (t of the advance call, frame)."""
    c = car(faults, seed, **spec)
    out = []
    for k in range(1, round(t_end / step) + 1):
        t = k * step
        frames = c.advance(t)
        out += frames
        if calls is not None:
            calls += [(t, f) for f in frames]
    return out


def key(f):
    return (f.timestamp, f.arbitration_id, f.is_extended_id, f.is_fd, f.is_remote_frame, f.is_error_frame, f.dlc,
            bytes(f.data))


def decoded(frames, role=None):
    """(frame, DecodeResult, SI value of `role` after it) through a fresh receiving codec."""
    codec = Codec(DB, SMAP)
    out = []
    for f in frames:
        r = codec.decode(f, f.timestamp)
        out.append((f, r, codec.store.value(role) if role else None))
    return out


def of(frames, message):
    return [f for f in frames if f.arbitration_id == ID[message] and not f.is_error_frame]


def in_window(f, start, end):
    return start <= f.timestamp < end - 1e-12


@pytest.fixture(scope="module")
def clean():
    """The frames of 1 s without faults (the reference every fault is compared with)."""
    return run()


# ---- no faults: the plain car, bit for bit

def test_no_faults_no_injector_and_inactive_faults_change_nothing(clean):
    assert car().faults is None and BusCar(SPEC, None).faults is None
    later = [Fault(kind, start=5.0, **({"message": "STEERING"} if "message" in KINDS[kind] else {}),
                   **({"role": "yaw_rate"} if kind in ("stuck", "garbage", "offset") else {}),
                   **({"delay": 0.01} if kind == "late" else {}))
             for kind in KINDS]
    assert len(later) == len(KINDS) == 15
    frames = run(later)
    assert len(frames) == len(clean) == 462
    assert [key(f) for f in frames] == [key(f) for f in clean]
    # and the injector hands the very frames through, in order
    inj = FaultInjector(later, DB, SMAP)
    assert all(a is b for a, b in zip(inj.apply(clean, 1.0), clean))


def test_clean_frames_all_pass_the_codec(clean):
    assert all(r.accepted and r.reason is None for _, r, _ in decoded(clean))


# ---- delivery: drop, silence, late

def test_drop_leaves_a_gap_of_the_window_plus_one_period(clean):
    frames = run([Fault("drop", start=0.2, duration=0.1, message="STEERING")])
    st = of(frames, "STEERING")
    assert not [f for f in st if in_window(f, 0.2, 0.3)]
    gaps = np.diff([f.timestamp for f in st])
    assert gaps.max() == pytest.approx(0.110, abs=1e-9) and np.sum(gaps > 0.011) == 1
    assert len(st) == len(of(clean, "STEERING")) - 10
    other = [key(f) for f in frames if f.arbitration_id != ID["STEERING"]]
    assert other == [key(f) for f in clean if f.arbitration_id != ID["STEERING"]]


def test_drop_by_role_targets_the_roles_message():
    frames = run([Fault("drop", start=0.2, duration=0.1, role="path_lat_error")], t_end=0.5)
    assert not [f for f in of(frames, "PATH_ERRORS") if in_window(f, 0.2, 0.3)]
    assert [f for f in of(frames, "PATH_CURVATURE") if in_window(f, 0.2, 0.3)]


def test_silence_sends_nothing_in_its_window(clean):
    frames = run([Fault("silence", start=0.2, duration=0.5)])
    assert not [f for f in frames if in_window(f, 0.2, 0.7)]
    assert [key(f) for f in frames] == [key(f) for f in clean if not in_window(f, 0.2, 0.7)]
    vd = np.diff([f.timestamp for f in of(frames, "VEHICLE_DYNAMICS")])
    assert vd.max() == pytest.approx(0.51, abs=1e-9)


def test_late_frames_come_after_the_delay(clean):
    calls = []
    frames = run([Fault("late", start=0.2, duration=0.05, message="STEERING", delay=0.025)], calls=calls)
    late = [(t, f) for t, f in calls if f.arbitration_id == ID["STEERING"] and f.timestamp >= 0.2 + 0.025 - 1e-9
            and f.timestamp < 0.25 + 0.025]
    orig = [f for f in of(clean, "STEERING") if in_window(f, 0.2, 0.25)]
    assert len(orig) == 5
    by_time = {round(f.timestamp, 6): f for _, f in late}
    for f in orig:
        g = by_time[round(f.timestamp + 0.025, 6)]
        assert bytes(g.data) == bytes(f.data)                     # the same frame, 25 ms late
    for t, f in late:                                             # released by the first call at its due time
        assert t == pytest.approx(f.timestamp, abs=1.5e-3) and t >= f.timestamp - 1e-9
    assert len(of(frames, "STEERING")) == len(of(clean, "STEERING"))
    # late frames interleave with newer ones: the receiver sees the counter jump back
    reasons = [r.reason for f, r, _ in decoded(frames) if f.arbitration_id == ID["STEERING"]]
    assert "counter" in reasons


def test_late_burst_releases_the_window_at_its_end(clean):
    calls = []
    run([Fault("late", start=0.2, duration=0.1, message="STEERING", burst=True)], calls=calls)
    st = [(t, f) for t, f in calls if f.arbitration_id == ID["STEERING"]]
    burst = [(t, f) for t, f in st if f.timestamp == pytest.approx(0.3)]
    orig = [f for f in of(clean, "STEERING") if in_window(f, 0.2, 0.3)]
    assert len(burst) == len(orig) == 10 and all(t == pytest.approx(0.3) for t, _ in burst)   # one call
    assert [bytes(f.data) for _, f in burst] == [bytes(f.data) for f in orig]
    assert not [f for _, f in st if 0.2 <= f.timestamp < 0.3 - 1e-9]


# ---- framing: counter, checksum, dlc, format

@pytest.mark.parametrize("mode", ["repeat", "skip"])
def test_counter_faults_fail_with_counter_and_nothing_else(mode):
    frames = run([Fault("counter", start=0.2, duration=0.1, message="VEHICLE_DYNAMICS", mode=mode)], t_end=0.5)
    res = [(f, r) for f, r, _ in decoded(frames) if f.arbitration_id == ID["VEHICLE_DYNAMICS"]]
    inside = [r.reason for f, r in res if in_window(f, 0.2, 0.3)]
    assert inside == ["counter"] * 10
    before = [r.reason for f, r in res if f.timestamp < 0.2]
    assert before == [None] * 20
    counters = [f.data[6] & 0xF for f, _ in res if in_window(f, 0.2, 0.3)]
    if mode == "repeat":
        assert counters == [(res[19][0].data[6] & 0xF)] * 10            # frozen at the last good counter
    else:
        assert all((b - a) & 0xF == 2 for a, b in zip(counters, counters[1:]))


def test_checksum_fault_fails_with_checksum():
    frames = run([Fault("checksum", start=0.2, duration=0.1, message="VEHICLE_DYNAMICS")], t_end=0.5)
    res = [(f, r) for f, r, _ in decoded(frames) if f.arbitration_id == ID["VEHICLE_DYNAMICS"]]
    assert [r.reason for f, r in res if in_window(f, 0.2, 0.3)] == ["checksum"] * 10
    assert all(r.reason is None for f, r in res if f.timestamp < 0.2)


@pytest.mark.parametrize("dlc", [None, 3, 0])
def test_dlc_fault_fails_with_dlc(dlc):
    frames = run([Fault("dlc", start=0.2, duration=0.1, message="STEERING", dlc=dlc)], t_end=0.4)
    bad = [(f, r) for f, r, _ in decoded(frames) if f.arbitration_id == ID["STEERING"] and in_window(f, 0.2, 0.3)]
    n = 7 if dlc is None else dlc
    assert len(bad) == 10 and all(f.dlc == n == len(f.data) and r.reason == "dlc" for f, r in bad)


@pytest.mark.parametrize("kind, flag", [("extended", "is_extended_id"), ("fd", "is_fd"),
                                        ("remote", "is_remote_frame")])
def test_format_faults_over_the_virtual_bus(kind, flag):
    """Through python-can's virtual bus to a receiver: the flag survives, the codec says format."""
    channel = f"faults-{os.getpid()}-{kind}"
    tx, rx = can.Bus(channel, interface="virtual"), can.Bus(channel, interface="virtual")
    try:
        c = BusCar({**SPEC, "faults": [{"kind": kind, "message": "EPS_STATUS", "start": 0.2, "duration": 0.1}]}, tx)
        codec = Codec(DB, SMAP)
        got = []
        for k in range(1, 401):
            c._send(c.advance(k * 0.001), k * 0.001)
            while (msg := rx.recv(timeout=0.0)) is not None:
                if msg.arbitration_id == ID["EPS_STATUS"]:
                    got.append((k * 0.001, msg, codec.decode(msg, k * 0.001)))
    finally:
        tx.shutdown()
        rx.shutdown()
    assert len(got) == 40 and c.send_errors == 0
    bad = [(msg, r) for t, msg, r in got if 0.2 <= t < 0.3]
    assert len(bad) == 10 and all(getattr(msg, flag) and r.reason == "format" for msg, r in bad)
    assert all(not getattr(msg, flag) and r.reason is None for t, msg, r in got if t < 0.2)
    if kind == "remote":
        assert all(msg.dlc == 8 and len(msg.data) == 0 for msg, _ in bad)


def test_error_frames_at_their_rate_besides_the_traffic(clean):
    frames = run([Fault("error_frames", start=0.25, duration=0.5, rate=200.0, error_class=0x040)])
    err = [f for f in frames if f.is_error_frame]
    restart = err.pop()                                              # bus-off ends with the controller's restart
    assert (restart.arbitration_id, restart.timestamp) == (0x100, 0.75)
    assert len(err) == 100 and all(f.arbitration_id == 0x040 for f in err)
    assert np.allclose(np.diff([f.timestamp for f in err]), 0.005) and err[0].timestamp == 0.25
    assert {r.reason for f, r, _ in decoded(err)} == {"error_frame"}
    assert [key(f) for f in frames if not f.is_error_frame] == [key(f) for f in clean]
    protocol = run([Fault("error_frames", start=0.25, duration=0.5, rate=200.0)])
    assert {f.arbitration_id for f in protocol if f.is_error_frame} == {0x008}     # no restart: not a bus-off
    assert Fault("error_frames").frame_rate == DEFAULTS["error_frames.rate"] == 100.0


# ---- values: stuck, garbage, offset (frames valid)

def test_stuck_freezes_the_value_at_the_fault_start(clean):
    frames = run([Fault("stuck", start=0.3, duration=0.5, role="steer_angle")])
    res = [(f, r, v) for f, r, v in decoded(frames, "steer_angle") if f.arbitration_id == ID["STEERING"]]
    ref = [v for f, r, v in decoded(clean, "steer_angle") if f.arbitration_id == ID["STEERING"]]
    inside = [v for f, r, v in res if in_window(f, 0.3, 0.8)]
    assert all(r.reason is None for _, r, _ in res)                # valid frames: counter, checksum fresh
    assert len(inside) == 50 and len(set(inside)) == 1
    first = next(i for i, (f, _, _) in enumerate(res) if f.timestamp >= 0.3)
    assert inside[0] == ref[first]
    assert np.ptp(ref[first:first + 50]) > 5 * DEG                # it would have moved
    assert [v for f, r, v in res if f.timestamp >= 0.8] == ref[first + 50:]
    # the other signal of the message (steer_rate) is untouched
    rate = [v for f, r, v in decoded(frames, "steer_rate") if f.arbitration_id == ID["STEERING"]]
    assert rate == [v for f, r, v in decoded(clean, "steer_rate") if f.arbitration_id == ID["STEERING"]]


def test_garbage_spans_the_dbc_range_in_valid_frames():
    frames = run([Fault("garbage", start=0.0, duration=2.0, role="yaw_rate")], t_end=2.0)
    res = [(r, v) for f, r, v in decoded(frames, "yaw_rate")
           if f.arbitration_id == ID["VEHICLE_DYNAMICS"] and in_window(f, 0.0, 2.0)]
    assert len(res) == 200 and all(r.reason is None for r, _ in res)
    deg = np.array([v for _, v in res]) / DEG
    assert deg.min() < -270 and deg.max() > 270 and np.all(np.abs(deg) <= 300 + 1e-9)
    assert stats.kstest(deg, stats.uniform(loc=-300, scale=600).cdf).pvalue > 1e-3


def test_offset_adds_the_bias(clean):
    bias = 10.0 * DEG
    frames = run([Fault("offset", start=0.2, duration=0.5, role="yaw_rate", bias=bias)])
    a = [(f, r, v) for f, r, v in decoded(frames, "yaw_rate") if f.arbitration_id == ID["VEHICLE_DYNAMICS"]]
    b = [v for f, r, v in decoded(clean, "yaw_rate") if f.arbitration_id == ID["VEHICLE_DYNAMICS"]]
    diff = np.array([x[2] - y for x, y in zip(a, b)])
    inside = np.array([in_window(f, 0.2, 0.7) for f, _, _ in a])
    assert all(r.reason is None for _, r, _ in a) and inside.sum() == 50
    assert np.allclose(diff[inside], bias, atol=1e-9) and np.all(diff[~inside] == 0.0)
    assert np.ptp(np.array(b)[inside]) > 0.02                     # on a moving signal


# ---- the EPS

def _requests(c, torque, t_end, fault=None, step=0.001):
    """Drive the car with a torque request every 10 ms (valid frames), return truth torque per call."""
    sender = Codec(DB, SMAP)
    out = []
    for k in range(1, round(t_end / step) + 1):
        t = k * step
        if k % 10 == 0:
            c.receive(sender.encode_torque(torque, True, t).frame, t)
        c.advance(t)
        out.append((t, c.emu.truth().torque))
    return out


@pytest.mark.parametrize("state", [3, 4])
def test_eps_fault_reports_its_state_and_ignores_requests(state):
    fault = Fault("eps_fault", start=0.5, duration=0.5, state=state)
    c, ref = car([fault]), car()
    got, want = _requests(c, 5.0, 1.5), _requests(ref, 5.0, 1.5)
    assert got[:500] == want[:500] and want[499][1] == pytest.approx(5.0, abs=0.3)     # engaged before
    # ignored: timed out after 30 ms, ramped out at 50 N m/s; what is left is the EPS's
    # active damping of the driver's motion (0.2 N m s/rad)
    during = [abs(tau) for t, tau in got if 0.75 <= t < 1.0]
    assert max(during) < 0.2 and min(tau for t, tau in want if 0.75 <= t < 1.0) > 4.0
    assert c.ignored_requests == 50 and ref.ignored_requests == 0 and c.rejected_requests == 0
    # EPS_STATE on the bus: the fault's state in the window, the plant's outside
    frames = run([fault], t_end=1.2)
    res = [(f, v) for f, r, v in decoded(frames, "eps_state") if f.arbitration_id == ID["EPS_STATUS"]]
    assert all(r.reason is None for f, r, _ in decoded(frames) if f.arbitration_id == ID["EPS_STATUS"])
    assert [v for f, v in res if in_window(f, 0.5, 1.0)] == [state] * 50
    assert {v for f, v in res if f.timestamp >= 0.1 and not in_window(f, 0.5, 1.0)} == {1}   # READY


# ---- load: flood

def test_flood_rate_and_mix(clean):
    frames = run([Fault("flood", start=0.0, duration=1.0, payload="random")], t_end=1.0)
    clean_keys = {key(f) for f in clean}
    extra = [f for f in frames if key(f) not in clean_keys]
    assert abs(len(extra) - 10_000) <= 500                         # within 5 % over 1 s
    assert len(frames) == len(clean) + len(extra)
    car_ids = {m.frame_id for m in DB.messages if m.name in SMAP.input_messages}
    dup = [f for f in extra if f.arbitration_id in car_ids]
    other = [f for f in extra if f.arbitration_id not in car_ids]
    assert len(dup) / len(extra) == pytest.approx(0.5, abs=0.03)
    assert not {f.arbitration_id for f in other} & {m.frame_id for m in DB.messages}
    assert all(f.dlc == 8 == len(f.data) for f in dup) and {f.dlc for f in other} == set(range(9))
    res = decoded(sorted(frames, key=lambda f: f.timestamp))
    reasons = [r.reason for f, r, _ in res if f.arbitration_id in car_ids]
    assert reasons.count("checksum") >= 0.98 * len(dup)
    assert [r.reason for f, r, _ in res if f.arbitration_id not in car_ids] == ["unmapped"] * len(other)


def test_flood_copies_repeat_the_cars_last_frame_and_are_duplicates():
    frames = sorted(run([Fault("flood", start=0.0, duration=1.0)], t_end=1.0), key=lambda f: f.timestamp)
    car_ids = {m.frame_id for m in DB.messages if m.name in SMAP.input_messages}
    last, copies = {}, 0
    for f in frames:
        if f.arbitration_id in car_ids and f.arbitration_id in last and bytes(f.data) == last[f.arbitration_id]:
            copies += 1
        last[f.arbitration_id] = bytes(f.data)
    assert copies >= 4500                                            # half of 10,000, less the first of each ID
    res = [(f, r.reason) for f, r, _ in decoded(frames) if f.arbitration_id in car_ids]
    reasons = [reason for _, reason in res]
    assert reasons.count("duplicate") == copies and reasons.count("counter") == 0
    # random bytes only before the car's first frame of an ID (the slowest message is at 20 Hz)
    assert max(f.timestamp for f, reason in res if reason == "checksum") < 0.05


@pytest.mark.parametrize("payload", ["copy", "random"])
def test_flood_does_not_depend_on_the_call_pattern(payload):
    faults = [Fault("flood", start=0.1, duration=0.3, rate=5000.0, payload=payload)]
    a, b = run(faults, t_end=0.5), run(faults, t_end=0.5, step=0.01)
    assert sorted(map(key, a)) == sorted(map(key, b))


# ---- determinism

MIX = [Fault("garbage", start=0.1, duration=0.5, role="yaw_rate"), Fault("checksum", start=0.2, message="STEERING"),
       Fault("flood", start=0.3, duration=0.2, rate=2000.0)]


def test_same_seed_same_frames_other_seed_other_frames():
    a, b, c = run(MIX, seed=7), run(MIX, seed=7), run(MIX, seed=8)
    assert [key(f) for f in a] == [key(f) for f in b]
    assert [key(f) for f in a] != [key(f) for f in c]
    inj = car(MIX, seed=7).faults
    x = [key(f) for f in inj.apply(a[:50], 0.05)]
    inj.reset()
    assert [key(f) for f in inj.apply(a[:50], 0.05)] == x


# ---- specs and scenarios

def test_fault_spec_errors_name_the_key():
    for kwargs, match in (({"kind": "melt"}, "fault.kind"),
                          ({"kind": "drop"}, "fault.message"),
                          ({"kind": "drop", "message": "A", "role": "b"}, "fault.message"),
                          ({"kind": "stuck"}, "fault.role"),
                          ({"kind": "late", "message": "A"}, "fault.delay"),
                          ({"kind": "late", "message": "A", "burst": True, "delay": 0.1}, "fault.delay"),
                          ({"kind": "late", "message": "A", "burst": True}, "fault.duration"),
                          ({"kind": "drop", "message": "A", "delay": 0.1}, "fault.delay does not apply"),
                          ({"kind": "drop", "message": "A", "start": -1.0}, "fault.start"),
                          ({"kind": "drop", "message": "A", "duration": 0.0}, "fault.duration"),
                          ({"kind": "counter", "message": "A", "mode": "jump"}, "fault.mode"),
                          ({"kind": "dlc", "message": "A", "dlc": 9}, "fault.dlc"),
                          ({"kind": "flood", "rate": 0.0}, "fault.rate"),
                          ({"kind": "flood", "duplicates": 1.5}, "fault.duplicates"),
                          ({"kind": "offset", "role": "yaw_rate", "bias": math.inf}, "fault.bias"),
                          ({"kind": "eps_fault", "state": 2}, "fault.state"),
                          ({"kind": "error_frames", "error_class": 0}, "fault.error_class")):
        with pytest.raises(ValueError, match=match):
            Fault(**kwargs)


def test_parse_faults_and_injector_errors():
    assert parse_faults([{"kind": "silence", "start": 1.0, "duration": 2.0}]) == (Fault("silence", 1.0, 2.0),)
    for tables, match in (({"kind": "silence"}, "array of tables"),
                          ([{"kind": "nope"}], r"faults\[0\]\.kind"),
                          ([{"kind": "silence"}, {"kind": "drop", "message": "X", "bias": 1.0}],
                           r"faults\[1\] \(drop\): key\(s\) \['bias'\]"),
                          ([{"kind": "late", "message": "X", "delay": -1.0}],
                           r"faults\[0\] \(late\): faults\[0\]\.delay")):
        with pytest.raises(ValueError, match=match):
            parse_faults(tables)
    for fault, match in ((Fault("drop", message="NOPE"), r"faults\[0\] \(drop\): message 'NOPE'"),
                         (Fault("drop", message="LATERAL_STATUS"), "not one the car sends"),
                         (Fault("stuck", role="nope"), "role 'nope'"),
                         (Fault("dlc", message="STEERING", dlc=8), "must differ"),
                         (Fault("checksum", role="yaw_rate"), None)):
        if match is None:
            FaultInjector([fault], DB, SMAP)
        else:
            with pytest.raises(ValueError, match=match):
                FaultInjector([fault], DB, SMAP)


def test_scenario_faults_validated():
    base = {"name": "x", "duration": 5.0}
    scenario.validate({**base, "faults": [{"kind": "drop", "message": "STEERING", "start": 1.0}]})
    for faults, match in (("drop", "array of tables"),
                          ([{"kind": "drop", "message": "STEERING", "start": 5.0}], r"faults\[0\]\.start must be <"),
                          ([{"kind": "garbage", "role": "yawrate"}], "not a role of the car"),
                          ([{"kind": "late", "message": "STEERING"}], r"scenario x: faults\[0\] \(late\)")):
        with pytest.raises(ValueError, match=match):
            scenario.validate({**base, "faults": faults})


def test_shipped_fault_scenarios(tmp_path):
    names = scenario.names(faults=True)
    assert {"fault-yaw-garbage", "fault-path-dropout", "fault-checksum", "fault-bus-silent", "fault-flood",
            "fault-eps", "fault-yaw-offset", "fault-flood-unrelated"} <= set(names)
    assert not set(names) & set(scenario.names())                 # the nominal list is unchanged
    for name in names:
        spec = scenario.load(name)
        assert spec["name"] == name and spec["description"] and spec["faults"]
        assert Scenario.from_spec(spec).criteria
        c = BusCar(spec, None)                                    # targets exist in the vehicle interface
        assert c.faults is not None and len(c.faults.faults) == len(spec["faults"])
        c.advance(0.05)
    p = tmp_path / "mine.toml"
    p.write_text('duration = 2.0\n[[faults]]\nkind = "late"\nmessage = "STEERING"\nburst = true\n'
                 'start = 0.5\nduration = 0.2\n[criteria]\nlat_err_max_m = 1.0\n')
    assert parse_faults(scenario.load(p)["faults"]) == (Fault("late", 0.5, 0.2, message="STEERING", burst=True),)
