"""Codec: exact frames, frame checks, role store and staleness, the RAV4 map, cantools agreement."""

import math
import random
import subprocess
import sys
import tomllib
from pathlib import Path

import can
import cantools
import pytest

from lateral_can.can.checksums import lateral_can_checksum, toyota_checksum
from lateral_can.can.codec import Codec, RoleStore
from lateral_can.can.signal_map import load_interface, parse_signal_map

ROOT = Path(__file__).resolve().parents[1]
OUR_MAP = ROOT / "dbc" / "lateral_can.map.toml"
RAV4_MAP = ROOT / "dbc" / "toyota_rav4.map.toml"
CANTOOLS = Path(sys.executable).with_name("cantools")
DEG = math.pi / 180

# The torque request of 1.5 N m, active, counter 3: TORQUE_REQUEST 150 = 0x0096 (bytes 0-1,
# Intel), REQUEST_ACTIVE bit 16, COUNTER 3 in byte 6, CRC-8 J1850 of bytes 0..6 = 0x8C XOR 0xE0.
TORQUE_1P5_ACTIVE_C3 = bytes([0x96, 0x00, 0x01, 0x00, 0x00, 0x00, 0x03, 0x6C])


@pytest.fixture(scope="module")
def ours():
    return load_interface(OUR_MAP)


@pytest.fixture(scope="module")
def rav4():
    return load_interface(RAV4_MAP)


@pytest.fixture
def codec(ours):
    return Codec(*ours)


@pytest.fixture
def rav4_codec(rav4):
    return Codec(*rav4)


def frame(frame_id, data, **kw):
    return can.Message(arbitration_id=frame_id, data=bytes(data), is_extended_id=kw.pop("ext", False), **kw)


def dynamics(codec, yaw=10.0, lat=-2.5, lon=0.3, counter=None):
    return codec.encode_signals("VEHICLE_DYNAMICS", {"YAW_RATE": yaw, "LAT_ACCEL": lat, "LON_ACCEL": lon},
                                counter=counter).frame


# ---- the exact torque request frame

def test_torque_request_exact_bytes(codec):
    codec.set_tx_counter("STEER_TORQUE_REQUEST", 3)
    enc = codec.encode_torque(1.5, True, t=12.5)
    assert bytes(enc.frame.data) == TORQUE_1P5_ACTIVE_C3 and enc.clamped == ()
    assert (enc.frame.arbitration_id, enc.frame.dlc, enc.frame.is_extended_id, enc.frame.timestamp) == \
        (0x2E0, 8, False, 12.5)
    assert lateral_can_checksum(0x2E0, TORQUE_1P5_ACTIVE_C3) == 0x6C
    # the counter increments per frame and wraps at 16
    assert [codec.encode_torque(0.0, False).frame.data[6] for _ in range(14)] == list(range(4, 16)) + [0, 1]


def test_torque_request_decodes_back(ours, codec):
    eps = Codec(*ours)  # the receiving side: same DBC and map
    result, values = eps.decode_signals(frame(0x2E0, TORQUE_1P5_ACTIVE_C3), 0.0)
    assert result.accepted and values == {"TORQUE_REQUEST": 1.5, "REQUEST_ACTIVE": 1, "COUNTER": 3, "CHECKSUM": 0x6C}
    assert ours[0].decode_message(0x2E0, TORQUE_1P5_ACTIVE_C3)["TORQUE_REQUEST"] == 1.5
    flipped = bytearray(TORQUE_1P5_ACTIVE_C3)
    flipped[0] ^= 0x01
    assert eps.decode_signals(frame(0x2E0, flipped), 0.01) == ((False, "checksum", "STEER_TORQUE_REQUEST"), None)


def test_cantools_cli_decodes_our_torque_request(codec):
    codec.set_tx_counter("STEER_TORQUE_REQUEST", 3)
    data = bytes(codec.encode_torque(1.5, True).frame.data)
    candump = f"(1700000000.000000) vcan0 2E0#{data.hex().upper()}\n"
    out = subprocess.run([str(CANTOOLS), "decode", "--single-line", str(ROOT / "dbc" / "lateral_can.dbc")],
                         input=candump, capture_output=True, text=True, check=True).stdout
    assert "STEER_TORQUE_REQUEST(TORQUE_REQUEST: 1.5 N m, REQUEST_ACTIVE: 1, COUNTER: 3, CHECKSUM: 108)" in out


# ---- frame checks

def test_decode_sensor_frame_into_si(codec):
    assert codec.decode(dynamics(codec), 1.0) == (True, None, "VEHICLE_DYNAMICS")
    s = codec.store
    assert s.value("yaw_rate") == pytest.approx(10.0 * DEG)
    assert s.value("lat_accel") == pytest.approx(-2.5) and s.value("lon_accel") == pytest.approx(0.3)
    assert s.time("yaw_rate") == 1.0
    codec.decode(codec.encode_signals("VEHICLE_SPEED", {"SPEED": 72.0}).frame, 1.0)
    assert s.value("speed") == pytest.approx(20.0)


def test_flipped_bit_fails_the_checksum(codec):
    good = dynamics(codec)
    for bit in range(56):
        bad = bytearray(good.data)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert codec.decode(frame(0x80, bad), 0.0) == (False, "checksum", "VEHICLE_DYNAMICS")
    assert codec.stats("VEHICLE_DYNAMICS").rejected["checksum"] == 56
    assert math.isnan(codec.store.value("yaw_rate"))  # nothing stored


def test_frame_copied_to_another_id_fails(codec):
    good = dynamics(codec)
    assert codec.decode(frame(0x81, good.data), 0.0) == (False, "checksum", "STEERING")


def test_skipped_counter_is_flagged_and_resynchronises(codec):
    results = [codec.decode(dynamics(codec, yaw=float(i), counter=c), 0.01 * i).reason
               for i, c in enumerate([5, 6, 8, 9, 9, 10])]
    # 8 skips 7 (discarded, new reference 8); 9 fine; a repeated 9 with new data is discarded; 10 fine
    assert results == [None, None, "counter", None, "counter", None]
    assert codec.stats("VEHICLE_DYNAMICS").rejected["counter"] == 2


def test_a_byte_for_byte_copy_is_a_duplicate_not_a_bad_frame(codec):
    frame = dynamics(codec, counter=3)
    assert codec.decode(frame, 0.00).reason is None
    for k in range(1, 20):                    # a flood of copies: discarded, counted, no bad run, no refresh
        assert codec.decode(frame, 0.001 * k).reason == "duplicate"
    assert codec.consecutive_bad("VEHICLE_DYNAMICS") == 0 and codec.store.time("yaw_rate") == 0.0
    assert codec.stats("VEHICLE_DYNAMICS").rejected["duplicate"] == 19
    assert codec.decode(dynamics(codec, counter=4), 0.01).reason is None      # the sequence goes on
    # a sender stuck on one frame: after the message timeout the copy resynchronises once, then is a duplicate
    late = codec.map.roles["yaw_rate"].timeout + 0.02
    assert codec.decode(dynamics(codec, counter=4), late).reason is None
    assert codec.decode(dynamics(codec, counter=4), late + 0.01).reason == "duplicate"


def test_counter_wraps_and_a_gap_resynchronises(codec):
    assert codec.decode(dynamics(codec, counter=15), 0.00).accepted
    assert codec.decode(dynamics(codec, counter=0), 0.01).accepted        # 15 -> 0
    assert not codec.decode(dynamics(codec, counter=7), 0.02).accepted    # within the timeout: a skip
    # silence longer than the message timeout (5 periods = 50 ms): any counter starts afresh
    assert codec.decode(dynamics(codec, counter=3), 0.02 + 0.051).accepted
    assert codec.decode(dynamics(codec, counter=4), 0.08).accepted


def test_wrong_dlc_is_refused(codec):
    good = bytes(dynamics(codec).data)
    assert codec.decode(frame(0x80, good[:7]), 0.0) == (False, "dlc", "VEHICLE_DYNAMICS")
    assert codec.decode(frame(0x80, good + b"\x00", is_fd=True), 0.0).reason == "format"
    long = can.Message(arbitration_id=0x80, data=good, is_extended_id=False, dlc=9, check=False)
    assert codec.decode(long, 0.0) == (False, "dlc", "VEHICLE_DYNAMICS")
    assert codec.stats("VEHICLE_DYNAMICS").rejected == {"format": 1, "dlc": 2, "checksum": 0, "duplicate": 0, "counter": 0}


def test_extended_fd_and_remote_frames_with_a_mapped_id_are_refused(codec):
    good = bytes(dynamics(codec).data)
    assert codec.decode(frame(0x80, good, ext=True), 0.0) == (False, "format", "VEHICLE_DYNAMICS")
    assert codec.decode(frame(0x80, good, is_fd=True), 0.0).reason == "format"
    assert codec.decode(can.Message(arbitration_id=0x80, is_remote_frame=True, dlc=8, is_extended_id=False),
                        0.0).reason == "format"
    assert codec.decode(frame(0x80, good), 0.0).accepted


def test_error_frames_and_unmapped_ids_are_counted_never_decoded(codec):
    bus_off = can.Message(arbitration_id=0x040, is_error_frame=True, dlc=8, data=bytes(8), is_extended_id=False)
    assert codec.decode(bus_off, 0.0) == (False, "error_frame", None)
    assert codec.decode(frame(0x123, bytes(8)), 0.0) == (False, "unmapped", None)
    assert codec.decode(frame(0x80, bytes(8), is_error_frame=True), 0.0).reason == "error_frame"
    assert (codec.error_frames, codec.unmapped) == (2, 1)
    assert codec.stats("VEHICLE_DYNAMICS").accepted == 0


def test_consecutive_bad_frames_fault_after_five_and_clear(codec):
    bad = bytearray(dynamics(codec).data)
    bad[7] ^= 0xFF
    for i in range(4):
        codec.decode(frame(0x80, bad), 0.01 * i)
    assert codec.consecutive_bad("VEHICLE_DYNAMICS") == 4 and not codec.faulted("VEHICLE_DYNAMICS")
    codec.decode(frame(0x80, bad), 0.04)
    assert codec.faulted("VEHICLE_DYNAMICS") and codec.faulted_messages() == ("VEHICLE_DYNAMICS",)
    assert codec.decode(dynamics(codec), 0.05).accepted
    assert codec.consecutive_bad("VEHICLE_DYNAMICS") == 0 and codec.faulted_messages() == ()


def test_out_of_range_value_is_counted_and_its_role_not_updated(codec):
    codec.decode(dynamics(codec, yaw=5.0), 0.0)
    # YAW_RATE 320 deg/s fits the 16 bits but not the DBC range [-300, 300]
    result = codec.decode(dynamics(codec, yaw=320.0, lat=1.0), 0.01)
    assert result == (True, "range", "VEHICLE_DYNAMICS")
    assert codec.store.value("yaw_rate") == pytest.approx(5.0 * DEG) and codec.store.time("yaw_rate") == 0.0
    assert codec.store.value("lat_accel") == pytest.approx(1.0) and codec.store.time("lat_accel") == 0.01
    stats = codec.stats("VEHICLE_DYNAMICS")
    assert stats.value_rejects == {"yaw_rate:range": 1} and stats.accepted == 2
    assert stats.consecutive_bad == 0                    # the frame is intact: no bad-frame run (the role goes stale)
    for k in range(2, 12):
        codec.decode(dynamics(codec, yaw=320.0), 0.01 * k)
    assert not codec.faulted("VEHICLE_DYNAMICS") and codec.store.time("yaw_rate") == 0.0


FLOAT_DBC = """VERSION ""
NS_ :
BS_:
BU_: CAR
BO_ 256 IMU: 8 CAR
 SG_ YAW : 0|32@1- (1,0) [-10|10] "rad/s" Vector__XXX
 SG_ AY : 32|32@1- (1,0) [-100|100] "m/s^2" Vector__XXX
SIG_VALTYPE_ 256 YAW : 1;
SIG_VALTYPE_ 256 AY : 1;
"""
FLOAT_MAP = """
[messages.IMU]
period = 0.01
[roles.yaw_rate]
signal = "IMU.YAW"
unit = "rad/s"
[roles.lat_accel]
signal = "IMU.AY"
unit = "m/s^2"
"""


def test_non_finite_float_signal_is_counted():
    db = cantools.database.load_string(FLOAT_DBC)
    codec = Codec(db, parse_signal_map(tomllib.loads(FLOAT_MAP), db))
    imu = db.get_message_by_name("IMU")
    assert codec.decode(frame(256, imu.encode({"YAW": 0.25, "AY": -3.5})), 0.0).reason is None
    assert (codec.store.value("yaw_rate"), codec.store.value("lat_accel")) == (0.25, -3.5)
    assert codec.decode(frame(256, imu.encode({"YAW": math.nan, "AY": math.inf}, strict=False)), 0.01).reason == "nonfinite"
    assert codec.stats("IMU").value_rejects == {"yaw_rate:nonfinite": 1, "lat_accel:nonfinite": 1}
    assert codec.store.value("yaw_rate") == 0.25


# ---- role store and staleness

def test_snapshot_ages_and_staleness(codec):
    snap = codec.store.snapshot(0.0)
    assert set(snap) == set(codec.map.roles) and all(rv.stale for rv in snap.values())
    assert math.isnan(snap["yaw_rate"].value) and snap["yaw_rate"].age == math.inf
    codec.decode(dynamics(codec), 1.000)
    codec.decode(codec.encode_signals("PATH_ERRORS", {"LAT_ERROR": 0.25, "HEADING_ERROR": -0.01,
                                                      "QUALITY": 3}).frame, 1.000)
    snap = codec.store.snapshot(1.040)
    assert snap["yaw_rate"].age == pytest.approx(0.040) and not snap["yaw_rate"].stale   # timeout 50 ms
    assert snap.fresh("path_lat_error") and snap["path_quality"].value == 3
    assert snap["path_lat_error"].value == pytest.approx(0.25)
    later = codec.store.snapshot(1.060)
    assert later["yaw_rate"].stale and not later["path_lat_error"].stale                  # path: 250 ms
    assert codec.store.stale("yaw_rate", 1.060) and not codec.store.stale("yaw_rate", 1.049)
    codec.decode(dynamics(codec, yaw=-4.0), 1.070)
    assert snap["yaw_rate"].age == pytest.approx(0.040)  # a snapshot does not change afterwards
    assert snap.value("yaw_rate") == pytest.approx(10.0 * DEG)
    assert codec.store.snapshot(1.070).value("yaw_rate") == pytest.approx(-4.0 * DEG)
    with pytest.raises(TypeError):
        snap["yaw_rate"] = None
    assert not snap.fresh("no_such_role")


def test_role_store_reset():
    store = RoleStore({"a": 0.1, "b": 0.2})
    store.values[0], store.times[0] = 1.5, 3.0
    assert store.age("a", 3.05) == pytest.approx(0.05) and not store.stale("a", 3.05)
    store.reset()
    assert math.isnan(store.value("a")) and store.stale("a", 3.05)


def test_ids_and_can_filters_select_only_mapped_frames(codec):
    assert codec.ids == {0x080, 0x081, 0x082, 0x083, 0x090, 0x1A0, 0x1A1, 0x200}
    assert {"can_id": 0x080, "can_mask": 0x7FF, "extended": False} in codec.can_filters
    with can.Bus(interface="virtual", channel="codec-filters", can_filters=codec.can_filters) as rx, \
            can.Bus(interface="virtual", channel="codec-filters") as tx:
        for m in (frame(0x123, bytes(8)), dynamics(codec), frame(0x80, bytes(8), ext=True), frame(0x2E0, bytes(8))):
            tx.send(m)
        got = [rx.recv(0.5) for _ in range(2)]
        assert [(m.arbitration_id, m.is_extended_id) for m in got if m] == [(0x80, False)]


# ---- encode: clamps, status

def test_encode_clamps_and_reports(codec):
    db = codec.db
    enc = codec.encode_torque(99.0, True)
    assert enc.clamped == ("torque_request",)
    assert db.decode_message(0x2E0, enc.frame.data)["TORQUE_REQUEST"] == 50.0
    enc = codec.encode_torque(math.nan, True)
    assert enc.clamped == ("torque_request",) and db.decode_message(0x2E0, enc.frame.data)["TORQUE_REQUEST"] == 0
    assert db.decode_message(0x2E0, codec.encode_torque(-math.inf, False).frame.data)["TORQUE_REQUEST"] == 0
    assert db.decode_message(0x2E0, codec.encode_torque(-1e300, False).frame.data)["TORQUE_REQUEST"] == -50.0


def test_encode_status_in_dbc_units(codec):
    enc = codec.encode_status(3, 0x0A5, 13.0 * DEG, -1.5 * DEG, 0.003, t=2.0)
    assert enc.clamped == () and enc.frame.arbitration_id == 0x2F0
    v = codec.db.decode_message(0x2F0, enc.frame.data, decode_choices=False)
    assert (v["STATE"], v["FAULTS"], v["COUNTER"]) == (3, 0x0A5, 0)
    assert v["BANK_ANGLE"] == pytest.approx(13.0) and v["SIDE_SLIP"] == pytest.approx(-1.5)
    assert v["CURVATURE_EST"] == pytest.approx(0.003, abs=2e-6)
    assert codec.encode_status(9, 5000, 2.0, 1.0, 0.2).clamped == (
        "status_state", "status_faults", "status_bank_angle", "status_side_slip", "status_curvature_est")


# ---- agreement with cantools

@pytest.mark.parametrize("map_path", [OUR_MAP, RAV4_MAP])
def test_encode_and_decode_agree_with_cantools(map_path):
    db, smap = load_interface(map_path)
    codec = Codec(db, smap)
    rng = random.Random(3)
    t = 0.0
    for name in list(smap.input_messages) + list(smap.output_messages):
        msg = db.get_message_by_name(name)
        spec = smap.messages[name]
        for _ in range(200):
            values = {}
            for s in msg.signals:
                raw = rng.randrange(-(1 << (s.length - 1)), 1 << (s.length - 1)) if s.is_signed \
                    else rng.randrange(1 << s.length)
                values[s.name] = raw * s.scale + s.offset
            framing = {k: values.pop(k) for k in (spec.counter, spec.checksum) if k}
            ours = bytes(codec.encode_signals(name, values, counter=framing.get(spec.counter)).frame.data)
            if spec.checksum:
                framing[spec.checksum] = ours[msg.get_signal_by_name(spec.checksum).start // 8]
            theirs = msg.encode({**values, **framing}, strict=False)
            assert ours == theirs, name
            decoded = msg.decode(theirs, decode_choices=False, allow_excess=False)
            t += 1.0  # more than a timeout apart: the counter check accepts any counter
            _, ours_decoded = codec.decode_signals(frame(msg.frame_id, theirs), t)
            assert ours_decoded == decoded
            # and the role path, with the map's conversion
            for role in (r for r in smap.roles.values() if r.message == name):
                total = sum(decoded[s] for s in role.signals)
                codec.decode(frame(msg.frame_id, theirs), t)
                if role.range[0] <= total <= role.range[1] and role.values is None:
                    assert codec.store.value(role.name) == pytest.approx(total * role.scale, rel=1e-12, abs=1e-15)


# ---- the Toyota RAV4 map on frames built from the real DBC

def test_rav4_decodes_real_dbc_frames_with_si_and_iso_signs(rav4, rav4_codec):
    db, c = rav4[0], rav4_codec
    kin = db.get_message_by_name("KINEMATICS").encode({"YAW_RATE": 10.0, "ACCEL_Y": 3.0, "ACCEL_X": 0.5},
                                                         strict=False)
    sas = db.get_message_by_name("STEER_ANGLE_SENSOR").encode(
        {"STEER_ANGLE": -12.0, "STEER_FRACTION": -0.3, "STEER_RATE": 40}, strict=False)
    whl = db.get_message_by_name("WHEEL_SPEEDS").encode(
        {"WHEEL_SPEED_FL": 36.0, "WHEEL_SPEED_FR": 36.5, "WHEEL_SPEED_RL": 35.5, "WHEEL_SPEED_RR": 36.2},
        strict=False)
    for frame_id, data in ((0x24, kin), (0x25, sas), (0xAA, whl)):
        assert c.decode(frame(frame_id, data), 0.0) == (True, None, db.get_message_by_frame_id(frame_id).name)
    s = c.store
    assert s.value("yaw_rate") == pytest.approx(9.932 * DEG)       # 10 deg/s quantised to 0.244
    assert s.value("lat_accel") == pytest.approx(-3.01544)          # ACCEL_Y flipped: -(3.0 quantised)
    assert s.value("lon_accel") == pytest.approx(0.50314)
    assert s.value("steer_angle") == pytest.approx(-12.3 * DEG)     # STEER_ANGLE + STEER_FRACTION
    assert s.value("steer_rate") == pytest.approx(40 * DEG)
    assert s.value("wheel_speed_fl") == pytest.approx(10.0) and s.value("wheel_speed_rr") == pytest.approx(36.2 / 3.6)


def test_rav4_checksummed_messages_verify(rav4, rav4_codec):
    db, c = rav4[0], rav4_codec
    real_speed = bytes.fromhex("0000000061016684")  # a real SPEED frame, checksum 0x84
    assert c.decode(frame(0xB4, real_speed), 0.0) == (True, None, "SPEED")
    assert c.store.value("speed") == pytest.approx(3.58 / 3.6)
    bad = bytearray(real_speed)
    bad[5] ^= 0x04
    assert c.decode(frame(0xB4, bad), 0.01) == (False, "checksum", "SPEED")
    torque = c.encode_signals("STEER_TORQUE_SENSOR", {"STEER_TORQUE_EPS": -500, "STEER_TORQUE_DRIVER": 120}).frame
    assert torque.data[7] == toyota_checksum(0x260, torque.data)
    assert db.decode_message(0x260, torque.data)["STEER_TORQUE_EPS"] == -500
    assert c.decode(torque, 0.0).accepted
    assert c.store.value("eps_torque") == pytest.approx(-500 * 0.02044)
    assert c.store.value("driver_torque") == pytest.approx(1.2)
    for lka_state, ours in ((5, 2), (1, 1), (25, 4), (3, 3), (77, 3)):
        eps = c.encode_signals("EPS_STATUS", {"LKA_STATE": lka_state}).frame
        assert eps.dlc == 5 and c.decode(eps, 0.0).accepted and c.store.value("eps_state") == ours


def test_rav4_torque_command(rav4, rav4_codec):
    db, c = rav4[0], rav4_codec
    enc = c.encode_torque(4.2, True, t=1.0)
    assert bytes(enc.frame.data) == bytes([0x81, 0x00, 0x96, 0x00, 0x02])  # counter 0, 150 units, checksum 2
    v = db.decode_message(0x2E4, enc.frame.data)
    assert (v["STEER_TORQUE_CMD"], v["STEER_REQUEST"], v["SET_ME_1"], v["LKA_STATE"], v["COUNTER"]) == (150, 1, 1, 0, 0)
    assert toyota_checksum(0x2E4, enc.frame.data) == enc.frame.data[4]
    enc = c.encode_torque(-100.0, False)
    assert enc.clamped == ("torque_request",) and db.decode_message(0x2E4, enc.frame.data)["STEER_TORQUE_CMD"] == -1500
    c.set_tx_counter("STEERING_LKA", 63)
    assert [db.decode_message(0x2E4, c.encode_torque(0, True).frame.data)["COUNTER"] for _ in range(2)] == [63, 0]
    assert not c.has_status_output and c.encode_status(0, 0, 0.0, 0.0, 0.0) is None


def test_reset_forgets_everything(codec):
    codec.decode(dynamics(codec), 0.0)
    codec.decode(frame(0x123, bytes(8)), 0.0)
    codec.encode_torque(1.0, True)
    codec.reset()
    assert math.isnan(codec.store.value("yaw_rate")) and codec.unmapped == 0
    assert codec.stats("VEHICLE_DYNAMICS").accepted == 0
    assert codec.encode_torque(1.0, True).frame.data[6] == 0


# ---- multiplexed messages (one multiplexer level)

# CHASSIS: an Intel page selector in bits 0-3 with a value table (page 5 has no signals but is
# defined, as cantools decodes it), a counter and a CRC outside the pages, LON_ACCEL on pages 1
# and 2 (SG_MUL_VAL_); page 3 carries nothing the map uses.  EPS_MUX: a Motorola selector byte.
MUX_DBC = '''VERSION ""
NS_ :
BS_:
BU_: CAR
BO_ 768 CHASSIS: 8 CAR
 SG_ PAGE M : 0|4@1+ (1,0) [0|15] "" Vector__XXX
 SG_ COUNTER : 4|4@1+ (1,0) [0|15] "" Vector__XXX
 SG_ YAW_RATE m1 : 8|16@1- (0.01,0) [-300|300] "deg/s" Vector__XXX
 SG_ LAT_ACCEL m1 : 24|16@1- (0.01,0) [-50|50] "m/s^2" Vector__XXX
 SG_ SPEED m2 : 8|16@1+ (0.01,0) [0|300] "km/h" Vector__XXX
 SG_ STEER_ANGLE m2 : 24|16@1- (0.1,0) [-800|800] "deg" Vector__XXX
 SG_ LON_ACCEL m1 : 40|16@1- (0.01,0) [-50|50] "m/s^2" Vector__XXX
 SG_ TEMP m3 : 8|8@1+ (1,-40) [-40|215] "" Vector__XXX
 SG_ CHECKSUM : 56|8@1+ (1,0) [0|255] "" Vector__XXX
BO_ 769 EPS_MUX: 8 CAR
 SG_ SEL M : 7|8@0+ (1,0) [0|255] "" Vector__XXX
 SG_ EPS_TORQUE m16 : 15|16@0- (0.01,0) [-100|100] "N*m" Vector__XXX
 SG_ DRIVER_TORQUE m16 : 31|16@0- (0.01,0) [-100|100] "N*m" Vector__XXX
 SG_ EPS_ANGLE m17 : 15|16@0- (0.1,0) [-800|800] "deg" Vector__XXX
BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_ "GenMsgCycleTime" BO_ 768 10;
BA_ "GenMsgCycleTime" BO_ 769 10;
VAL_ 768 PAGE 1 "DYNAMICS" 2 "MOTION" 5 "EMPTY";
SG_MUL_VAL_ 768 LON_ACCEL PAGE 1-2;
'''
MUX_MAP = '''
[messages.CHASSIS]
counter = "COUNTER"
checksum = "CHECKSUM"
checksum_algorithm = "lateral_can"
[messages.EPS_MUX]
counter = false
checksum = false
[roles.yaw_rate]
signal = "CHASSIS.YAW_RATE"
unit = "deg/s"
timeout = 0.05
[roles.lat_accel]
signal = "CHASSIS.LAT_ACCEL"
unit = "m/s^2"
timeout = 0.05
[roles.lon_accel]            # on pages 1 and 2 in the DBC; read from page 2 only
signal = "CHASSIS.LON_ACCEL"
unit = "m/s^2"
timeout = 0.05
multiplexer_ids = 2
[roles.speed]
signal = "CHASSIS.SPEED"
unit = "km/h"
timeout = 0.05
[roles.steer_angle]
signal = "CHASSIS.STEER_ANGLE"
unit = "deg"
timeout = 0.05
[roles.eps_torque]
signal = "EPS_MUX.EPS_TORQUE"
unit = "N*m"
timeout = 0.05
[roles.driver_torque]
signal = "EPS_MUX.DRIVER_TORQUE"
unit = "N*m"
timeout = 0.05
'''


@pytest.fixture(scope="module")
def mux_interface():
    db = cantools.database.load_string(MUX_DBC)
    return db, parse_signal_map(tomllib.loads(MUX_MAP), db)


@pytest.fixture
def mux_codec(mux_interface):
    return Codec(*mux_interface)


def chassis(codec, **values):
    return codec.encode_signals("CHASSIS", values).frame


def test_multiplexed_roles_come_from_their_pages_only(mux_codec):
    c, s = mux_codec, mux_codec.store
    assert c.decode(chassis(c, PAGE=1, YAW_RATE=12.5, LAT_ACCEL=2.0, LON_ACCEL=3.0), 0.00) == (True, None, "CHASSIS")
    assert s.value("yaw_rate") == pytest.approx(12.5 * DEG) and s.value("lat_accel") == pytest.approx(2.0)
    assert math.isnan(s.value("lon_accel")) and math.isnan(s.value("speed"))     # page 1: not theirs
    assert c.decode(chassis(c, PAGE=2, SPEED=54.0, STEER_ANGLE=-20.0, LON_ACCEL=1.5), 0.01).accepted
    assert s.value("speed") == pytest.approx(15.0) and s.value("steer_angle") == pytest.approx(-20.0 * DEG)
    assert s.value("lon_accel") == pytest.approx(1.5) and s.time("lon_accel") == 0.01
    assert s.time("yaw_rate") == 0.00 and s.value("yaw_rate") == pytest.approx(12.5 * DEG)  # untouched
    # pages 3 (a signal nobody maps) and 5 (defined by the value table only): clean, nothing stored
    before = list(s.values), list(s.times)
    assert c.decode(chassis(c, PAGE=3, TEMP=80.0), 0.02) == (True, None, "CHASSIS")
    assert c.decode(chassis(c, PAGE=5), 0.03) == (True, None, "CHASSIS")
    assert (list(s.values), list(s.times)) == before
    assert c.stats("CHASSIS") == (4, {"format": 0, "dlc": 0, "checksum": 0, "duplicate": 0, "counter": 0, "multiplexer": 0}, {}, 0)


def test_unknown_multiplexer_value_is_discarded_counted_and_faults(mux_interface, mux_codec):
    db, c, s = mux_interface[0], mux_codec, mux_codec.store
    c.decode(chassis(c, PAGE=1, YAW_RATE=1.0), 0.0)
    before = list(s.values), list(s.times)
    for i, page in enumerate((0, 4, 6, 7, 15)):
        unknown = chassis(c, PAGE=page)    # counter and checksum right: only the page is wrong
        with pytest.raises(cantools.database.DecodeError):
            db.get_message_by_name("CHASSIS").decode(unknown.data)
        assert c.decode(unknown, 0.01 * (i + 1)) == (False, "multiplexer", "CHASSIS")
    assert (list(s.values), list(s.times)) == before
    st = c.stats("CHASSIS")
    assert st.rejected["multiplexer"] == 5 and st.accepted == 1 and c.faulted("CHASSIS")
    # the counter ran on through the discarded frames: the next page-1 frame is in sequence
    assert c.decode(chassis(c, PAGE=1, YAW_RATE=2.0), 0.06) == (True, None, "CHASSIS")
    assert not c.faulted("CHASSIS") and s.value("yaw_rate") == pytest.approx(2.0 * DEG)
    # the raw path (emulators) refuses it the same way instead of letting cantools raise
    assert c.decode_signals(chassis(c, PAGE=9), 0.07) == ((False, "multiplexer", "CHASSIS"), None)
    assert c.decode_signals(chassis(c, PAGE=2, SPEED=10.0), 0.08)[1]["SPEED"] == 10.0
    with pytest.raises(KeyError, match="not in this page"):
        c.encode_signals("CHASSIS", {"PAGE": 2, "YAW_RATE": 1.0})


def test_motorola_multiplexer(mux_interface, mux_codec):
    db, c, s = mux_interface[0], mux_codec, mux_codec.store
    eps = db.get_message_by_name("EPS_MUX")
    assert c.decode(frame(769, eps.encode({"SEL": 16, "EPS_TORQUE": 1.25, "DRIVER_TORQUE": -0.5})), 0.0).accepted
    assert (s.value("eps_torque"), s.value("driver_torque")) == (pytest.approx(1.25), pytest.approx(-0.5))
    assert c.decode(frame(769, eps.encode({"SEL": 17, "EPS_ANGLE": 90.0})), 0.01) == (True, None, "EPS_MUX")
    assert s.value("eps_torque") == pytest.approx(1.25) and s.time("eps_torque") == 0.0   # page 17: untouched
    assert c.decode(frame(769, bytes([18]) + bytes(7)), 0.02) == (False, "multiplexer", "EPS_MUX")


def test_multiplexed_encode_and_decode_agree_with_cantools(mux_interface):
    db, smap = mux_interface
    codec = Codec(db, smap)
    rng = random.Random(5)
    t = 0.0
    for name in smap.input_messages:
        msg = db.get_message_by_name(name)
        spec = smap.messages[name]
        for _ in range(400):
            page = rng.choice(sorted(spec.multiplexer_ids))
            values = {spec.multiplexer: page}
            for s in msg.signals:
                if s.multiplexer_ids is not None and page in s.multiplexer_ids:
                    raw = rng.randrange(-(1 << (s.length - 1)), 1 << (s.length - 1)) if s.is_signed \
                        else rng.randrange(1 << s.length)
                    values[s.name] = raw * s.scale + s.offset
            counter = rng.randrange(16)
            ours = bytes(codec.encode_signals(name, values, counter=counter).frame.data)
            framing = {}
            if spec.counter:
                framing = {spec.counter: counter, spec.checksum: ours[7]}
            assert ours == msg.encode({**values, **framing}, strict=False), (name, values)
            decoded = msg.decode(ours, decode_choices=False, allow_excess=False)
            t += 1.0
            before = list(codec.store.times)
            assert codec.decode(frame(msg.frame_id, ours), t).accepted
            for role in (r for r in smap.roles.values() if r.message == name):
                i = codec.store.index[role.name]
                on_page = role.multiplexer_ids is None or page in role.multiplexer_ids
                total = sum(decoded[s] for s in role.signals) if on_page else None
                if on_page and role.range[0] <= total <= role.range[1]:
                    assert codec.store.times[i] == t
                    assert codec.store.values[i] == pytest.approx(total * role.scale, rel=1e-12, abs=1e-15)
                else:
                    assert codec.store.times[i] == before[i]
