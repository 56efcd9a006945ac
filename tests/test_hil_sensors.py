"""The emulated sensors: rates, quantisation, seeding, the accelerometer on a bank, wheel
speeds, the 20 Hz lane camera."""

import collections
import dataclasses
import math

import pytest

from hil import Channel, Emulator, EmulatorParams, SensorParams
from hil.sensors import ROLES
from lateral_can.models.vehicle import G

DEG = math.pi / 180.0
CRUISE = {"name": "s", "mode": "cascade", "duration": 30.0, "speed": 20.0,
          "curvature": {"kind": "sine", "amplitude": 0.004, "period": 6.0}}


def quiet_params():
    """Noise- and bias-free channels, resolutions kept."""
    s = SensorParams()
    fields = [f.name for f in dataclasses.fields(SensorParams) if f.name != "groups"]
    return EmulatorParams(sensors=dataclasses.replace(
        s, **{n: Channel(0.0, 0.0, getattr(s, n).resolution) for n in fields}))


def collect(spec, seconds, params=EmulatorParams(), seed=0, torque=0.0):
    emu = Emulator(spec, params, seed)
    samples = []
    for k in range(1, int(round(seconds / 0.01)) + 1):
        samples += emu.step(k * 0.01, torque, torque != 0.0, (k - 1) * 0.01).samples
    return emu, samples


def test_each_role_at_its_rate():
    _, samples = collect(CRUISE, 2.0)
    per_second = {role: n / 2.0 for role, n in collections.Counter(r for r, _, _ in samples).items()}
    expected = {"yaw_rate": 100, "lat_accel": 100, "lon_accel": 100, "steer_angle": 100, "steer_rate": 100,
                "eps_torque": 100, "driver_torque": 100, "eps_state": 100, "speed": 50,
                "wheel_speed_fl": 50, "wheel_speed_fr": 50, "wheel_speed_rl": 50, "wheel_speed_rr": 50,
                "path_lat_error": 20, "path_heading_error": 20, "path_quality": 20, "path_curvature": 20,
                "path_curvature_rate": 20, "command_mode": 20, "command_angle": 20}
    assert set(expected) == set(ROLES)
    for role, rate in expected.items():
        assert abs(per_second[role] - rate) <= 1.0, role          # +1 for the sample at t = 0
    times = [t for r, t, _ in samples if r == "path_lat_error"]
    gaps = {round(b - a, 9) for a, b in zip(times, times[1:])}
    assert gaps == {0.05}
    assert times == sorted(times)


def test_values_are_quantised_to_the_dbc_resolution():
    _, samples = collect(CRUISE, 1.0, torque=2.0)
    p = SensorParams()
    for role, _, value in samples:
        c = p.channel(role)
        if c is None:
            assert isinstance(value, int)
            continue
        steps = value / c.resolution
        assert abs(steps - round(steps)) < 1e-6, (role, value)


def test_same_seed_same_frames_other_seed_other_noise():
    _, a = collect(CRUISE, 1.0, seed=7)
    _, b = collect(CRUISE, 1.0, seed=7)
    _, c = collect(CRUISE, 1.0, seed=8)
    assert a == b
    assert [s for s in a if s[0] == "yaw_rate"] != [s for s in c if s[0] == "yaw_rate"]


def test_noise_has_the_configured_spread():
    """Straight road, no steering: the yaw-rate reading is bias + N(0, sigma), quantised."""
    straight = {"name": "s", "mode": "cascade", "duration": 30.0, "speed": 20.0}
    _, samples = collect(straight, 10.0)
    y = [v for r, _, v in samples if r == "yaw_rate"]
    mean = sum(y) / len(y)
    sd = math.sqrt(sum((v - mean) ** 2 for v in y) / (len(y) - 1))
    ch = SensorParams().yaw_rate
    assert mean == pytest.approx(ch.bias, abs=3 * ch.noise / math.sqrt(len(y)) + ch.resolution)
    assert sd == pytest.approx(ch.noise, rel=0.1)


def test_accelerometer_on_a_bank_reads_tire_forces_not_gravity():
    """Straight 10 deg bank, wheel free: the car settles into a steady drift; the accelerometer
    reads (F_yf + F_yr)/m = v*psi' - g*sin(bank), which differs from v*psi' by g*sin(bank)."""
    bank = 10.0
    spec = {"name": "b", "mode": "cascade", "duration": 30.0, "speed": 20.0, "bank_deg": bank}
    emu, samples = collect(spec, 12.0, quiet_params())
    x = emu.truth()
    late = [v for r, t, v in samples if r == "lat_accel" and t > 11.0]
    expected = x.v * x.yaw_rate - G * math.sin(bank * DEG)
    assert sum(late) / len(late) == pytest.approx(expected, abs=0.02)
    assert abs(expected - x.v * x.yaw_rate) > 1.5


def test_accelerometer_on_a_rolling_body_reads_the_tilt():
    """A body rolling k per m/s^2 (vehicle.roll_gradient) tilts the sensor: on the same drive (a
    held 4 N m from the EPS) the reading is the tyres' (F_yf + F_yr)/m times 1 + g*k, the truth's
    lat_accel unchanged."""
    k = 0.5 * DEG
    quiet = quiet_params()
    rolling = dataclasses.replace(quiet, car=dataclasses.replace(
        quiet.car, vehicle=dataclasses.replace(quiet.car.vehicle, roll_gradient=k)))
    (flat_emu, flat), (roll_emu, tilted) = (collect(CRUISE, 8.0, p, torque=4.0) for p in (quiet, rolling))
    assert roll_emu.truth().lat_accel == flat_emu.truth().lat_accel > 0.5     # the EPS's 4 N m turns the car
    pairs = [(a, b) for (ra, ta, a), (rb, tb, b) in zip(flat, tilted) if ra == rb == "lat_accel" and abs(a) > 0.5]
    assert len(pairs) > 100
    for a, b in pairs:
        assert b == pytest.approx(a * (1.0 + G * k), abs=0.011)       # the DBC's 0.01 m/s^2 steps


def test_wheel_speeds_follow_speed_and_yaw_rate():
    emu, samples = collect(CRUISE, 2.3, quiet_params())
    last = {}
    for role, t, v in samples:
        last[role] = (t, v)
    t_w = last["wheel_speed_rr"][0]
    assert t_w == last["wheel_speed_rl"][0]
    x = emu.truth()
    track = EmulatorParams().car.track_width
    rear_diff = last["wheel_speed_rr"][1] - last["wheel_speed_rl"][1]
    # the yaw rate moves little within the last few ms; the resolution is 0.05 km/h per wheel
    assert rear_diff == pytest.approx(x.yaw_rate * track, abs=2 * 0.05 / 3.6 + 0.01)
    assert 0.5 * (last["wheel_speed_rr"][1] + last["wheel_speed_rl"][1]) == pytest.approx(20.0, abs=0.02)


def test_lane_camera_reports_path_errors_and_curvature_sample_and_hold():
    spec = {"name": "c", "mode": "cascade", "duration": 30.0, "speed": 15.0, "initial": {"e_y": 0.5, "e_psi": 0.01},
            "curvature": {"kind": "ramp", "start": 0.0, "end": 2.0, "from": 0.0, "to": 0.004}}
    emu = Emulator(spec, quiet_params())
    for k in range(1, 150):
        res = emu.step(k * 0.01)
        got = {r: (t, v) for r, t, v in res.samples if r.startswith("path_")}
        if "path_lat_error" not in got:
            continue
        path = got
        t = path["path_lat_error"][0]
        assert t == pytest.approx(emu.t, abs=0.0095)           # sampled within this 10 ms call
    # the last sample against the truth at its own time
    emu2 = Emulator(spec, quiet_params())
    res = emu2.step(t)
    assert res.truth.t == pytest.approx(t)
    assert path["path_lat_error"][1] == pytest.approx(res.truth.e_y, abs=0.0006)
    assert path["path_heading_error"][1] == pytest.approx(res.truth.e_psi, abs=0.00006)
    assert path["path_curvature"][1] == pytest.approx(res.truth.kappa, abs=2.1e-6)
    assert path["path_curvature_rate"][1] == pytest.approx(0.002, abs=6e-7)
    assert path["path_quality"][1] == 3


def test_driver_torque_sensor_has_the_iso_sign():
    spec = {"name": "d", "mode": "angle", "duration": 5.0, "speed": 10.0, "angle_deg": 0.0, "driver_torque": 2.0}
    _, samples = collect(spec, 0.5, quiet_params())
    assert {v for r, _, v in samples if r == "driver_torque"} == {-2.0}


def test_command_roles_carry_the_scenario_request():
    spec = {"name": "a", "mode": "angle", "duration": 5.0, "speed": 10.0,
            "angle_deg": {"kind": "ramp", "start": 0.5, "end": 0.5001, "from": 0.0, "to": 30.0}}
    _, samples = collect(spec, 1.0)
    cmd = [(t, v) for r, t, v in samples if r == "command_angle"]
    mode = [(t, v) for r, t, v in samples if r == "command_mode"]
    assert {v for t, v in mode if t < 0.1} == {0} and {v for t, v in mode if t >= 0.1} == {1}   # switched on at 0.1 s
    assert cmd[0] == (0.0, 0.0)
    assert cmd[-1][1] == pytest.approx(30.0 * DEG, abs=0.05 * DEG)


def test_bad_timing_is_rejected():
    from hil.sensors import Group
    with pytest.raises(ValueError, match="whole plant steps"):
        Emulator(CRUISE, EmulatorParams(sensors=SensorParams(groups=(Group(0.0105, 0.0, ("speed",)),))))
    with pytest.raises(ValueError, match="unknown role"):
        SensorParams(groups=(Group(0.01, 0.0, ("no_such_role",)),))


@pytest.mark.parametrize("roles", [("yaw_rate", "steer_angle", "eps_state", "path_curvature", "command_angle"),
                                   ("wheel_speed_rr",), ("command_mode", "path_quality"), ()])
def test_a_subset_of_roles_is_the_full_set_filtered(roles):
    """Producing fewer roles leaves out the others' samples and nothing else: each sample is
    the full set's, the same value to the bit (the unproduced roles' noise is still drawn),
    across a refill of the noise batch (5 s: about 11 000 draws) and a varying request."""
    spec = {**CRUISE, "driver_torque": {"kind": "sine", "amplitude": 0.4, "period": 1.7}}
    full, part = Emulator(spec, seed=4), Emulator(spec, seed=4, roles=roles)
    got, want = [], []
    for k in range(1, 501):
        request = (2.0 * math.sin(0.05 * k), k % 60 > 3, (k - 1) * 0.01)
        want += [s for s in full.step(k * 0.01, *request).samples if s[0] in roles]
        got += part.step(k * 0.01, *request).samples
        assert part.truth() == full.truth()
    assert got == want
    assert {r for r, _, _ in got} == set(roles)


def test_unknown_roles_are_rejected():
    with pytest.raises(ValueError, match="unknown role"):
        Emulator(CRUISE, roles=("yaw_rate", "yaw"))


class _Store:
    """A role store as lateral_can.can.codec.RoleStore has it: index, values, times."""

    def __init__(self, roles):
        self.index = {r: i for i, r in enumerate(roles)}
        self.values = [math.nan] * len(roles)
        self.times = [-math.inf] * len(roles)


def test_samples_into_a_store_are_the_latest_of_the_list():
    """With a store the samples are written there (only the roles it has; StepResult.samples
    empty): after each call, each role's value and time are its latest sample of the list."""
    roles = ("yaw_rate", "speed", "eps_state", "path_curvature", "command_mode", "no_such_role")
    store = _Store(roles)
    listed, stored = Emulator(CRUISE, seed=9), Emulator(CRUISE, seed=9, store=store)
    latest = {}
    for k in range(1, 201):
        request = (1.5 * math.sin(0.1 * k), True, (k - 1) * 0.01)
        for role, t, value in listed.step(k * 0.01, *request).samples:
            latest[role] = (t, value)
        assert stored.step(k * 0.01, *request).samples == []
        for role in roles[:-1]:
            i = store.index[role]
            assert (store.times[i], store.values[i]) == latest[role], role
    assert math.isnan(store.values[-1]) and store.times[-1] == -math.inf
