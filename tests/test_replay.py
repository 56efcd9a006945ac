"""Replay: the service's tick over a recorded log (lateral_can.replay), its outputs and the
`replay` command; and the signal map's wheel_radius that gives the Ford Fusion a speed."""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path

import can
import cantools
import pytest

from same import same
from lateral_can.can.codec import Codec
from lateral_can.can.signal_map import SignalMapError, load_interface, parse_signal_map

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
FORD_MAP = REPO / "dbc" / "ford_fusion.map.toml"
FORD_LOGS = sorted((DATA / "ford_fusion").glob("*.log"))


# ---- the signal map: a speed from wheel angular speeds (wheel_radius)

WHEEL_DBC = """VERSION ""
BS_:
BU_: CAR
BO_ 535 WHEELS: 8 CAR
 SG_ RL : 7|16@0+ (0.01,0) [0|655.35] "rad/s" CAR
 SG_ RR : 23|16@0+ (0.01,0) [0|655.35] "rad/s" CAR
 SG_ FL_RPM : 39|16@0+ (0.1,0) [0|6553.5] "rpm" CAR
BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_ "GenMsgCycleTime" BO_ 535 10;
"""


def wheel_map(roles: str):
    db = cantools.database.load_string(WHEEL_DBC, "dbc")
    return db, parse_signal_map(tomllib.loads(roles), db, "test.toml")


def test_speed_from_two_wheels_in_rad_s_and_one_in_rpm():
    db, smap = wheel_map('[roles.speed]\nsignal = ["WHEELS.RL", "WHEELS.RR"]\nunit = "rad/s"\nfactor = 0.5\n'
                         'wheel_radius = 0.325\n'
                         '[roles.wheel_speed_fl]\nsignal = "WHEELS.FL_RPM"\nunit = "rpm"\nwheel_radius = 0.3\n')
    assert smap.roles["speed"].scale == 0.5 * 0.325 and smap.roles["speed"].wheel_radius == 0.325
    codec = Codec(db, smap)
    # RL 40.00 rad/s, RR 42.00 rad/s, FL 1000.0 rpm
    frame = db.get_message_by_name("WHEELS").encode({"RL": 40.0, "RR": 42.0, "FL_RPM": 1000.0})
    assert codec.decode(can.Message(arbitration_id=535, is_extended_id=False, data=frame), 1.0).accepted
    assert codec.store.value("speed") == pytest.approx(0.5 * (40.0 + 42.0) * 0.325, abs=1e-12)   # 13.325 m/s
    assert codec.store.value("wheel_speed_fl") == pytest.approx(1000.0 * math.pi / 30.0 * 0.3, abs=1e-12)


@pytest.mark.parametrize("roles,pattern", [
    ('[roles.speed]\nsignal = "WHEELS.RL"\nunit = "rad/s"\n',
     r"roles\.speed\.unit: 'rad/s' is a unit of angular rate; this role is a speed"),
    ('[roles.yaw_rate]\nsignal = "WHEELS.RL"\nunit = "rad/s"\nwheel_radius = 0.3\n',
     r"roles\.yaw_rate\.wheel_radius: only for speed roles"),
    ('[roles.speed]\nsignal = "WHEELS.RL"\nunit = "rad/s"\nwheel_radius = 0\n',
     r"roles\.speed\.wheel_radius: must be > 0"),
    ('[roles.speed]\nsignal = "WHEELS.RL"\nunit = "km/h"\nwheel_radius = 0.3\n',
     r"roles\.speed\.unit: 'km/h' is a unit of speed; this role is a angular rate"),
    ('[roles.speed]\nsignal = "WHEELS.FL_RPM"\nunit = "rad/s"\nwheel_radius = 0.3\n',
     r"'rad/s', but the DBC gives WHEELS\.FL_RPM in 'rpm'"),
])
def test_wheel_radius_errors_name_the_key(roles, pattern):
    with pytest.raises(SignalMapError) as err:
        wheel_map(roles)
    assert re.search(pattern, str(err.value)), str(err.value)


def test_ford_map_speed_is_the_rear_wheels_mean_times_0_325():
    if not (DATA / "dbc" / "ford_fusion_2018_pt.dbc").exists():
        pytest.skip("no ../shared/data/dbc")
    db, smap = load_interface(FORD_MAP)
    codec = Codec(db, smap)
    # car_60km.log's first WheelSpeed_CG1 frame: 217#13201324131C1314
    data = bytes.fromhex("13201324131C1314")
    assert codec.decode(can.Message(arbitration_id=0x217, is_extended_id=False, data=data), 0.0).accepted
    w = db.get_message_by_name("WheelSpeed_CG1").decode(data)
    assert codec.store.value("speed") == pytest.approx(0.5 * (w["WhlRl_W_Meas"] + w["WhlRr_W_Meas"]) * 0.325,
                                                       abs=1e-12)
    assert codec.store.value("speed") == pytest.approx(15.886, abs=1e-9)   # 57.2 km/h: "car_60km"


# ---- a step-locked demo recorded from the bus, then replayed

import json

import numpy as np
from bus_session import record_demo
from click.testing import CliRunner

from lateral_can.can.logs import Log
from lateral_can.cli import main
from lateral_can.config import default_config
from lateral_can.controller import Controller
from lateral_can.replay import TIME_RESOLUTION, Replay, ReplayParams, load
from lateral_can.safety.plausibility import PlausibilityMonitor
from lateral_can.service import DEFAULT_MAP

DEMO_S = 3.0


@pytest.fixture(scope="module")
def demo_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "demo.log"
    return path, record_demo(path, duration=DEMO_S)


def replay_ticks(path: Path, params: ReplayParams, map_path: Path = DEFAULT_MAP):
    db, smap = load(map_path)
    rp = Replay(db, smap, params)
    ticks = []
    result = rp.run(Log(path, ids=rp.ids), on_tick=lambda t, r: ticks.append((t, r)))
    return rp, result, ticks


def test_shadow_with_the_logs_command_is_the_live_service_to_the_bit(demo_log):
    path, live = demo_log
    rp, result, ticks = replay_ticks(path, ReplayParams("shadow", "log"))
    assert len(ticks) == len(live) == int(DEMO_S * 100)
    assert [t for t, _ in ticks] == [t for t, _ in live]          # tick k at t0 + k*dt, as the scheduler
    assert all(same(a, b) for (_, a), (_, b) in zip(ticks, live))  # inputs, chain output, safety: every field
    torque = np.array([r.safety.torque for _, r in live])
    assert np.max(np.abs(torque)) > 3.0 and sum(r.safety.active for _, r in live) > 250   # it steered
    # the recorded command (the service's own 0x2E0 frames, 0.01 N m steps) beside ours
    tr = result.trace
    assert np.max(np.abs(tr["recorded_torque"] - tr["torque"])) <= 0.005 + 1e-12
    assert result.summary["shadow"]["recorded_frames"] == len(live)
    assert result.summary["shadow"]["torque_minus_recorded_rms"] < 0.004


def test_estimate_mode_reproduces_the_live_estimates_to_the_bit(demo_log):
    path, live = demo_log
    _, result, ticks = replay_ticks(path, ReplayParams("estimate"))
    assert all(same((a.out.ekf, a.out.obs, a.out.beta, a.out.bank_angle, a.out.disturbance),
                    (b.out.ekf, b.out.obs, b.out.beta, b.out.bank_angle, b.out.disturbance))
               for (_, a), (_, b) in zip(ticks, live))
    assert all(r.safety.torque == 0.0 and not r.safety.active for _, r in ticks)   # nothing engaged
    tr = result.trace
    assert np.array_equal(tr["beta"], [r.out.beta for _, r in live])
    assert np.array_equal(tr["t"], np.arange(len(live)) * 0.01)
    assert "torque" not in tr                                     # the shadow columns only in shadow mode
    # the ramp into the curve begins near 2.2 s: over the last 0.5 s the car turns into it, the driven
    # curvature r/v 0.00031 1/m (it swings 0.0002-0.0009 with the cascade's yaw jitter) against the
    # path's 0.00055; on the straight before, 0 within 5e-5
    driven, path_kappa = np.nanmean(tr["curvature"][-50:]), np.nanmean(tr["path_curvature"][-50:])
    assert 0.4 * path_kappa < driven < 1.5 * path_kappa
    assert abs(np.nanmean(tr["curvature"][:200])) < 5e-5


def test_each_tick_equals_a_controller_stepped_on_the_same_decoded_inputs(demo_log):
    """A reference loop, as plain as it gets: all frames in a list, a fresh codec and
    controller, every frame with timestamp <= the tick's time decoded before the tick."""
    path, _ = demo_log
    _, _, ticks = replay_ticks(path, ReplayParams("shadow", "log"))   # the codec's store itself
    db, smap = load(DEFAULT_MAP)
    codec = Codec(db, smap)
    ctl = Controller(codec.store, default_config().chain, default_config().safety, smap)
    frames = [f for f in Log(path) if f.arbitration_id in codec.ids]
    t0, i = frames[0].timestamp, 0
    for k, (t, r) in enumerate(ticks):
        assert t == t0 + k * 0.01
        while i < len(frames) and frames[i].timestamp <= t + TIME_RESOLUTION:
            codec.decode(frames[i], frames[i].timestamp)
            i += 1
        assert same(ctl.step(t, 0.01, 0.0, True, codec.faulted_messages()), r), k
    assert i == len(frames)


def test_shadow_angle_engages_on_its_own_switch_and_follows_the_steering(demo_log):
    path, live = demo_log
    rp, result, ticks = replay_ticks(path, ReplayParams("shadow", "angle"))
    tr, s = result.trace, result.summary
    assert tr["command"][0] == 0.0 and tr["command"][1] == 1.0    # the edge: off, then angle mode
    active = tr["active"] > 0.5
    assert s["shadow"]["active_ticks"] == int(active.sum()) > 250
    # the log's command is cascade, so the target is the measured steering angle (up to 3.7 deg here)
    on = [r for _, r in ticks if r.safety.active]
    assert all(r.inp.chain.angle_target == r.inp.chain.steer_angle for r in on)
    assert max(abs(r.inp.chain.steer_angle) for r in on) > math.radians(3.0)
    assert np.max(np.abs(tr["torque"])) > 2.0


def test_cascade_without_path_roles_and_log_without_command_are_refused():
    if not FORD_LOGS:
        pytest.skip("no ../shared/data/ford_fusion logs")
    db, smap = load(FORD_MAP)
    with pytest.raises(ValueError, match=r"engage 'cascade' needs the path roles; .* lacks path_lat_error"):
        Replay(db, smap, ReplayParams("shadow", "cascade"))
    with pytest.raises(ValueError, match=r"engage 'log' needs the command roles"):
        Replay(db, smap, ReplayParams("shadow", "log"))


def test_tick_times_gaps_and_out_of_order_frames(tmp_path):
    # VEHICLE_SPEED frames alone: the ticks follow the log's time
    db, smap = load(DEFAULT_MAP)
    codec = Codec(db, smap)
    # in file order (so the counters run on): 10.001 comes after 10.004
    frames = [codec.encode_signals("VEHICLE_SPEED", {"SPEED": 72.0}, t).frame for t in (10.0, 10.004, 10.001, 10.0205)]
    lines = [f"({m.timestamp:.6f}) can0 {m.arbitration_id:03X}#{m.data.hex()}\n" for m in frames]
    lines.append("(12.000000) can0 7FF#00\n")       # an unmapped frame after a 2 s gap: not replayed
    lines.append("(10.500000) can0 082#00\n")        # a mapped ID with a short frame: decoded, rejected (dlc)
    path = write_log(tmp_path, "".join(lines))
    rp = Replay(db, smap)
    result = rp.run(Log(path, ids=rp.ids))
    assert rp.t0 == 10.0 and rp.ticks == 51                        # 10.00 .. 10.50: the last replayed frame
    assert rp.out_of_order == 1 and rp.frames == 5
    s = result.summary
    assert s["messages"]["VEHICLE_SPEED"]["rejected"] == {"dlc": 1}
    assert s["roles"]["speed"]["frames"] == 4 and s["frames"]["decoded"] == 4
    sp = result.trace["speed"]
    assert sp[0] == sp[1] == pytest.approx(20.0) and sp[2] == pytest.approx(20.0)
    # 50 Hz message, timeout 5 periods = 0.1 s: stale from the tick after 10.0205 + 0.1
    assert np.isnan(sp[13]) and not np.isnan(sp[12])


def write_log(tmp_path: Path, text: str, name: str = "x.log") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_the_verdict_read_from_the_supervisor_is_its_monitors(demo_log):
    """The trace's implausible mask is the supervisor's own monitor's verdict at each tick
    (read from it, not recomputed): a second monitor fed the same inputs agrees."""
    path, _ = demo_log
    _, result, ticks = replay_ticks(path, ReplayParams("estimate"))
    mon = PlausibilityMonitor(default_config().safety.plausibility, default_config().chain.vehicle)
    masks = [mon.step(0.01, r.inp.chain.yaw_rate, r.inp.chain.lat_accel, r.inp.chain.speed,
                      r.inp.chain.steer_angle).mask for _, r in ticks]
    assert masks == result.trace["implausible"].astype(int).tolist()
    assert masks[0] != 0 and not any(masks[20:])                  # NaN before the first frames, then clean


# ---- the real Ford Fusion logs, end to end

@pytest.fixture(scope="module")
def ford():
    if not FORD_LOGS or not FORD_MAP.exists():
        pytest.skip("no ../shared/data/ford_fusion logs")
    db, smap = load(FORD_MAP)
    out = {}
    for path in FORD_LOGS:
        rp = Replay(db, smap)
        log = Log(path, ids=rp.ids)
        out[path.name] = (log, rp.run(log))
    return out


def test_ford_yaw_rate_flagged_other_signals_usable(ford):
    moving_logs = 0
    for name, (_, res) in ford.items():
        tr = res.trace
        moving = tr["speed"] >= 1.0
        if not moving.any():
            continue
        moving_logs += 1
        mask = tr["implausible"].astype(int)[moving & ~np.isnan(tr["yaw_rate"])]
        assert np.mean(mask & 1 != 0) >= 0.70, name                # yaw rate: 0.71 in the 0.5 s log, 0.94+ else
        for bit, role in ((2, "lat_accel"), (4, "speed"), (8, "steer_angle")):
            judged = moving & ~np.isnan(tr[role])
            assert np.mean(tr["implausible"].astype(int)[judged] & bit == 0) >= 0.99, (name, role)
        assert res.summary["safety"]["fault_ticks"]["IMPLAUSIBLE"] > 0
    assert moving_logs == 6


def test_ford_summary_counts_and_speed(ford):
    log, res = ford["car_60km.log"]
    text = (FORD_LOGS[0].parent / "car_60km.log").read_text().splitlines()
    count = {i: sum(1 for line in text if line.split()[2].startswith(f"{i:03X}#")) for i in (0x091, 0x217, 0x076)}
    s = res.summary
    assert log.frames == len(text) == 18914
    assert s["roles"]["yaw_rate"]["frames"] == count[0x091]
    assert s["roles"]["speed"]["frames"] == count[0x217]
    assert s["roles"]["steer_angle"]["frames"] == count[0x076]
    assert s["roles"]["yaw_rate"]["rate_hz"] == pytest.approx(100.0, abs=0.5)
    assert s["roles"]["steer_angle"]["rate_hz"] == pytest.approx(50.0, abs=0.5)
    assert s["frames"]["rejected"] == {} and s["frames"]["error_frames"] == 0
    assert s["ticks"] == 959 and s["duration_s"] == pytest.approx(9.59)
    assert s["roles"]["yaw_rate"]["implausible_ticks"] / s["ticks"] > 0.95
    # the rear wheels' mean: 15.6-18.6 m/s (56-67 km/h), and the EKF's speed follows it
    assert 15.5 < np.nanmin(res.trace["speed"]) and np.nanmax(res.trace["speed"]) < 18.7


def test_ford_power_up_reads_out_of_range(ford):
    _, res = ford["turning_on_car.log"]
    s = res.summary
    assert s["roles"]["lat_accel"]["implausible_ticks"] > 0            # 41.9 m/s^2 (all bits) at power-up
    assert s["roles"]["yaw_rate"]["implausible_ticks"] / s["ticks"] > 0.95


# ---- the command

def test_cli_replays_a_ford_log_and_writes_its_outputs(tmp_path):
    if not FORD_LOGS:
        pytest.skip("no ../shared/data/ford_fusion logs")
    log = FORD_LOGS[0].parent / "lane_keep_assist_in_yellow.log"
    csv, js = tmp_path / "t.csv", tmp_path / "s.json"
    r = CliRunner().invoke(main, ["replay", str(log), "--map", str(FORD_MAP), "--csv", str(csv), "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert "yaw_rate" in r.output and "implausible ticks" in r.output
    s = json.loads(js.read_text())
    rows = csv.read_text().splitlines()
    header = rows[0].split(",")
    assert header[:6] == ["t", "yaw_rate", "lat_accel", "steer_angle", "driver_torque", "speed"]
    assert len(rows) - 1 == s["ticks"] == 51
    assert s["log"]["frames"] == 1000 and s["log"]["channels"] == {"can0": 1000}
    assert s["roles"]["yaw_rate"]["implausible_ticks"] > 0


@pytest.mark.parametrize("args,code,text", [
    (["nothere.log"], 2, "'nothere.log' does not exist"),
    (["x.foo"], 2, "unknown log format '.foo'"),
    (["x.log", "--channel", "can7"], 2, "channel can7 not in the log; it has can0"),
    (["bad.log"], 2, "bad.log:2: data must be pairs of hex digits"),
    (["x.log", "--map", "nomap.toml"], 2, "nomap.toml"),
    (["x.log", "--mode", "shadow", "--engage", "cascade", "--map", str(FORD_MAP)], 2, "needs the path roles"),
])
def test_cli_errors_are_clear_exit_2_no_traceback(tmp_path, monkeypatch, args, code, text):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "x.foo").write_text("")
    (tmp_path / "x.log").write_text("(1.0) can0 080#0000000000000000\n")
    (tmp_path / "bad.log").write_text("(1.0) can0 080#00\n(1.1) can0 080#0\n")
    if "--map" in args and args[args.index("--map") + 1] == str(FORD_MAP) and not FORD_MAP.exists():
        pytest.skip("no Ford map")
    r = CliRunner().invoke(main, ["replay", *args])
    assert r.exit_code == code, r.output
    assert text in r.output
    assert "Traceback" not in r.output and isinstance(r.exception, SystemExit)


def test_parquet_where_pyarrow_is_installed(tmp_path, demo_log):
    pq = pytest.importorskip("pyarrow.parquet")
    path, live = demo_log
    out = tmp_path / "t.parquet"
    r = CliRunner().invoke(main, ["replay", str(path), "--no-csv", "--parquet", str(out)])
    assert r.exit_code == 0, r.output
    table = pq.read_table(out)
    assert table.num_rows == len(live) and table.column_names[0] == "t"


def test_plot_is_written(tmp_path, demo_log):
    pytest.importorskip("matplotlib")
    path, _ = demo_log
    png = tmp_path / "r.png"
    r = CliRunner().invoke(main, ["replay", str(path), "--no-csv", "--mode", "shadow", "--plot", str(png)])
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


# ---- closed loop against the emulator from a logged state

from bus_session import record_car

from lateral_can.replay_closed import closed_loop_spec
from lateral_can.sim import SimConfig, run as sim_run


@pytest.fixture(scope="module")
def car_log(tmp_path_factory):
    """ttc-ramp-0.003 for 3 s with the service, logged by the car (its truth every 10 ms beside)."""
    path = tmp_path_factory.mktemp("closed") / "drive.log"
    car = record_car(path, "ttc-ramp-0.003", duration=3.0, service=True)
    db, smap = load(DEFAULT_MAP)
    rp = Replay(db, smap)
    return path, car, rp.run(Log(path, ids=rp.ids)).trace


def test_closed_loop_starts_where_the_log_was(car_log):
    _, car, tr = car_log
    k = 250                                               # 2.5 s: in the ramp into the curve
    spec = closed_loop_spec(tr, 2.5, 2.0, "drive.log")
    assert spec["mode"] == "cascade" and spec["name"] == "drive.log@2.5s"
    assert spec["speed"] == tr["speed"][k] and spec["curvature"] == tr["path_curvature"][k]
    sim = sim_run(spec, SimConfig())
    x = sim.trace
    # the emulator's first tick is the log's state, exactly
    for col, role in (("v", "speed"), ("yaw_rate", "yaw_rate"), ("theta", "steer_angle"), ("e_y", "path_lat_error"),
                      ("e_psi", "path_heading_error"), ("kappa", "path_curvature")):
        assert x[col][0] == tr[role][k], col
    # and the log's state is the car's at 2.5 s, within what the sensors add (noise, bias,
    # resolution; the path camera's 20 Hz hold)
    truth = next(s for t, s, *_ in car.log if abs(t - 2.5) < 1e-9)
    assert abs(x["v"][0] - truth.v) < 0.08
    assert abs(x["yaw_rate"][0] - truth.yaw_rate) < 0.008
    assert abs(x["theta"][0] - truth.theta) < math.radians(0.15)
    assert abs(x["e_y"][0] - truth.e_y) < 0.02 and abs(x["kappa"][0] - truth.kappa) < 1e-4
    # from there the controller engages and holds the curve
    assert sim.metrics["disengaged_s"] == 0.0 and sim.metrics["lat_err_max_m"] < 0.05


def test_closed_loop_from_a_map_without_path_roles_holds_the_logged_angle():
    """The Ford Fusion: no path roles, so angle mode at the logged steering-wheel angle; its yaw
    rate is flagged implausible, so the start's yaw rate is lat_accel/v, and beta 0 (the EKF faulted)."""
    if not FORD_LOGS:
        pytest.skip("no ../shared/data/ford_fusion logs")
    db, smap = load(FORD_MAP)
    rp = Replay(db, smap)
    tr = rp.run(Log(FORD_LOGS[0].parent / "car_60km.log", ids=rp.ids)).trace
    spec = closed_loop_spec(tr, 5.0, 2.0, "car_60km.log")
    k = 500
    assert spec["mode"] == "angle" and spec["angle_deg"] == pytest.approx(math.degrees(tr["steer_angle"][k]))
    assert int(tr["implausible"][k]) & 1
    assert spec["initial"]["yaw_rate"] == tr["lat_accel"][k] / tr["speed"][k] and spec["initial"]["beta"] == 0.0
    sim = sim_run(spec, SimConfig())
    assert sim.metrics["disengaged_s"] == 0.0 and sim.metrics["steer_err_final_deg"] < 0.2


def test_cli_closed_loop_and_its_errors(tmp_path, car_log):
    path, _, _ = car_log
    js = tmp_path / "c.json"
    r = CliRunner().invoke(main, ["replay", str(path), "--mode", "closed-loop", "--at", "2.5", "--for", "2",
                                  "--csv", str(tmp_path / "c.csv"), "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert "closed loop from drive.log at 2.5 s (cascade): 19.99 m/s, curvature 0.00039 1/m" in r.output
    assert "PASSED" in r.output
    s = json.loads(js.read_text())
    assert s["at_s"] == 2.5 and s["ticks"] == 200 and s["disengaged_s"] == 0.0
    assert len((tmp_path / "c.csv").read_text().splitlines()) == 201
    for args, text in ((["--at", "99"], "--at 99 s is outside the log (0 to 3 s)"),
                       (["--at", "0"], "at 0 s the log has no fresh"),
                       (["--at", "1", "--for", "0"], "closed-loop duration must be in (0, 3600) s")):
        r = CliRunner().invoke(main, ["replay", str(path), "--mode", "closed-loop", "--no-csv", *args])
        assert r.exit_code == 2 and text in r.output and "Traceback" not in r.output, r.output
