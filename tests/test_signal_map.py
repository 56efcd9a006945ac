"""Signal maps: the shipped maps load; a bad map fails at load with the key and the allowed values."""

import math
import re
import tomllib
from pathlib import Path

import cantools
import pytest

from lateral_can.can.signal_map import (INPUT_ROLES, OUTPUT_ROLES, SignalMapError, load_database, load_interface,
                                        parse_signal_map)

ROOT = Path(__file__).resolve().parents[1]
OUR_MAP = ROOT / "dbc" / "lateral_can.map.toml"
RAV4_MAP = ROOT / "dbc" / "toyota_rav4.map.toml"
TOYOTA_DBC = ROOT.parent / "shared" / "data" / "dbc" / "toyota_new_mc_pt_generated.dbc"


@pytest.fixture(scope="module")
def our_db():
    return load_database(ROOT / "dbc" / "lateral_can.dbc")


@pytest.fixture(scope="module")
def toyota_db():
    return load_database(TOYOTA_DBC, strict=False)


def parse(text, db):
    return parse_signal_map(tomllib.loads(text), db, "test.toml")


FRAMING = """
[messages.VEHICLE_DYNAMICS]
counter = "COUNTER"
checksum = "CHECKSUM"
checksum_algorithm = "lateral_can"
"""


def test_our_map_binds_every_role_and_output():
    db, smap = load_interface(OUR_MAP)
    assert set(smap.roles) == set(INPUT_ROLES)
    assert set(smap.outputs) == set(OUTPUT_ROLES)
    assert all(r.factor == 1.0 for r in smap.roles.values())
    yaw = smap.roles["yaw_rate"]
    assert (yaw.message, yaw.signals, yaw.scale) == ("VEHICLE_DYNAMICS", ("YAW_RATE",), math.pi / 180)
    assert yaw.timeout == pytest.approx(0.05)                       # 5 periods of 10 ms
    assert smap.roles["path_lat_error"].timeout == pytest.approx(0.25)  # 5 periods of 50 ms
    assert smap.roles["speed"].scale == pytest.approx(1 / 3.6)
    for name, m in smap.messages.items():
        assert m.counter == "COUNTER" and m.dlc == 8
        assert (m.checksum, m.checksum_algorithm) == ((None, None) if name in ("LATERAL_STATUS", "LATERAL_SAFETY")
                                                      else ("CHECKSUM", "lateral_can"))
    assert smap.outputs["torque_request"].range == (-50, 50)


def test_rav4_map_roles_signs_and_units():
    db, smap = load_interface(RAV4_MAP)
    assert smap.dbc.resolve() == TOYOTA_DBC.resolve() and not smap.dbc_strict
    assert not any(r.startswith(("path_", "command_")) for r in smap.roles)  # the car sends no path
    assert not smap.has_role("path_lat_error") and smap.has_role("yaw_rate")
    r = smap.roles
    assert r["steer_angle"].signals == ("STEER_ANGLE", "STEER_FRACTION")
    assert r["lat_accel"].factor == -1.0 and r["lat_accel"].scale == -1.0
    assert r["speed"].scale == pytest.approx(1 / 3.6)
    assert {m: db.get_message_by_name(m).frame_id for m in smap.input_messages} == {
        "KINEMATICS": 0x024, "STEER_ANGLE_SENSOR": 0x025, "SPEED": 0x0B4, "WHEEL_SPEEDS": 0x0AA,
        "STEER_TORQUE_SENSOR": 0x260, "EPS_STATUS": 0x262}
    lka = smap.messages["STEERING_LKA"]
    assert (lka.counter, lka.checksum, lka.checksum_algorithm, lka.dlc) == ("COUNTER", "CHECKSUM", "toyota", 5)
    assert dict(lka.constants) == {"SET_ME_1": 1.0, "LKA_STATE": 0.0}
    assert smap.outputs["torque_request"].range == (-1500.0, 1500.0)
    assert set(smap.outputs) == {"torque_request", "request_active"}
    assert r["eps_state"].values[5] == 2 and r["eps_state"].default == 3


def error(text, db):
    with pytest.raises(SignalMapError) as e:
        parse(text, db)
    return str(e.value)


def test_unknown_unit_names_the_key_and_the_allowed_units(our_db):
    msg = error(FRAMING + '[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW_RATE"\nunit = "degs"\n', our_db)
    assert msg.startswith("test.toml: roles.yaw_rate.unit: 'degs' is not one of deg, rad, deg/s, rad/s, km/h")
    assert "1/(m*s)" in msg and "raw" in msg


@pytest.mark.parametrize("role,signal,unit,pattern", [
    ("yaw_rate", "VEHICLE_DYNAMICS.YAW_RATE", "deg", r"roles\.yaw_rate\.unit: 'deg' is a unit of angle; "
                                                     r"this role is a angular rate: one of deg/s, rad/s"),
    ("yaw_rate", "VEHICLE_DYNAMICS.YAW_RATE", "rad/s", r"roles\.yaw_rate\.unit: 'rad/s', but the DBC gives "
                                                       r"VEHICLE_DYNAMICS\.YAW_RATE in 'deg/s'"),
    ("yaw_rate", "VEHICLE_DYNAMICS.YAW_RATE", "raw", r"roles\.yaw_rate\.unit: 'raw', but the DBC gives .* use deg/s"),
    ("lat_accel", "VEHICLE_DYNAMICS.LAT_ACCEL", "g", r"'g', but the DBC gives VEHICLE_DYNAMICS\.LAT_ACCEL in 'm/s\^2'"),
])
def test_unit_checked_against_role_and_dbc(our_db, role, signal, unit, pattern):
    assert re.search(pattern, error(FRAMING + f'[roles.{role}]\nsignal = "{signal}"\nunit = "{unit}"\n', our_db))


@pytest.mark.parametrize("text,pattern", [
    ('[roles.yaw_rte]\nsignal = "X.Y"\n', r"roles\.yaw_rte: unknown role; allowed: yaw_rate, lat_accel"),
    ('[roles.yaw_rate]\nsignal = "NOPE.YAW_RATE"\nunit = "deg/s"\n', r"roles\.yaw_rate\.signal: message 'NOPE' is not"),
    ('[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW"\nunit = "deg/s"\n',
     r"signal 'YAW' is not in message VEHICLE_DYNAMICS; it has YAW_RATE, LAT_ACCEL"),
    ('[roles.yaw_rate]\nsignal = "YAW_RATE"\nunit = "deg/s"\n', r"must be 'MESSAGE\.SIGNAL'"),
    ('[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW_RATE"\nunit = "deg/s"\n',
     r"messages\.VEHICLE_DYNAMICS\.counter: VEHICLE_DYNAMICS has a COUNTER signal: name it, or set counter = false"),
    (FRAMING.replace("lateral_can", "crc16") + '[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW_RATE"\nunit = "deg/s"\n',
     r"checksum_algorithm: 'crc16' is not one of lateral_can, toyota"),
    (FRAMING + 'dlc = 7\n[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW_RATE"\nunit = "deg/s"\n',
     r"messages\.VEHICLE_DYNAMICS\.dlc: 7 differs from the DBC length 8"),
    (FRAMING.replace('checksum = "CHECKSUM"', 'checksum = "LON_ACCEL"')
     + '[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW_RATE"\nunit = "deg/s"\n',
     r"VEHICLE_DYNAMICS\.LON_ACCEL must be the whole byte 7 for lateral_can"),
    (FRAMING.replace('counter = "COUNTER"', 'counter = "YAW_RATE"')
     + '[roles.lat_accel]\nsignal = "VEHICLE_DYNAMICS.LAT_ACCEL"\nunit = "m/s^2"\n',
     r"YAW_RATE must be an unsigned raw integer within one byte"),
    (FRAMING + '[roles.yaw_rate]\nsignal = ["VEHICLE_DYNAMICS.YAW_RATE", "STEERING.STEER_RATE"]\nunit = "deg/s"\n',
     r"the summed signals must be in one message"),
    (FRAMING + '[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW_RATE"\nunit = "deg/s"\nfactor = 0\n',
     r"roles\.yaw_rate\.factor: must not be 0"),
    (FRAMING + '[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW_RATE"\nunit = "deg/s"\ntimeout = -1\n',
     r"roles\.yaw_rate\.timeout: must be > 0"),
    (FRAMING + '[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW_RATE"\nunit = "deg/s"\nsign = -1\n',
     r"roles\.yaw_rate\.sign: unknown key; allowed: signal, unit, factor, timeout, range, values, default"),
    (FRAMING + '[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW_RATE"\nunit = "deg/s"\nvalues = { "1" = 2 }\n',
     r"roles\.yaw_rate\.values: only for integer-code roles \(eps_state, path_quality, command_mode\)"),
    (FRAMING + '[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW_RATE"\nunit = "deg/s"\nrange = [5, 1]\n',
     r"roles\.yaw_rate\.range: low must be < high"),
    ('[outputs.torque_request]\nsignal = "STEER_TORQUE_REQUEST.TORQUE_REQUEST"\nunit = "N*m"\n'
     '[messages.STEER_TORQUE_REQUEST]\ncounter = "COUNTER"\nchecksum = false\n',
     r"outputs: torque_request and request_active go together"),
    ('[outputs.torque_request]\nsignal = "STEER_TORQUE_REQUEST.TORQUE_REQUEST"\nunit = "N*m"\n'
     '[outputs.request_active]\nsignal = "LATERAL_COMMAND.MODE"\n',
     r"outputs\.request_active\.signal: the torque outputs must share one message"),
    ('[outputs.warp]\nsignal = "STEER_TORQUE_REQUEST.TORQUE_REQUEST"\n', r"outputs\.warp: unknown output; allowed: "
                                                                         r"torque_request, request_active, status_state"),
    ('[messages.STEERING]\ncounter = false\nchecksum = false\n', r"messages\.STEERING: no role or output uses this"),
    ('[mapp]\nname = "x"\n', r"mapp: unknown key; allowed: map, messages, roles, outputs"),
])
def test_errors_name_the_key(our_db, text, pattern):
    assert re.search(pattern, error(text, our_db))


def test_rav4_raw_ranges_must_be_replaced(toyota_db):
    # KINEMATICS.YAW_RATE has DBC range [0|65535], the raw range: a map must say what is plausible.
    msg = error('[roles.yaw_rate]\nsignal = "KINEMATICS.YAW_RATE"\nunit = "deg/s"\ntimeout = 0.1\n', toyota_db)
    assert re.search(r"roles\.yaw_rate\.range: required: the DBC range \[0, 65535\] of KINEMATICS\.YAW_RATE does not "
                     r"fit what its 10 bits hold \[-125, 124\.612\]", msg)
    # STEER_TORQUE_CMD is signed 16 bit with DBC range [0|65535]: the output clamp needs a range.
    msg = error('[outputs.torque_request]\nsignal = "STEERING_LKA.STEER_TORQUE_CMD"\nunit = "raw"\nfactor = 0.028\n'
                '[outputs.request_active]\nsignal = "STEERING_LKA.STEER_REQUEST"\n'
                '[messages.STEERING_LKA]\ncounter = "COUNTER"\nchecksum = "CHECKSUM"\nchecksum_algorithm = "toyota"\n',
                toyota_db)
    assert re.search(r"outputs\.torque_request\.range: required: the DBC range \[0, 65535\] of "
                     r"STEERING_LKA\.STEER_TORQUE_CMD does not fit what its 16 bits hold \[-32768, 32767\]", msg)


def test_timeout_required_without_cycle_time(toyota_db):
    msg = error('[roles.yaw_rate]\nsignal = "KINEMATICS.YAW_RATE"\nunit = "deg/s"\nrange = [-125, 124]\n', toyota_db)
    assert "roles.yaw_rate.timeout: required: KINEMATICS has no cycle time in the DBC" in msg


def test_enum_values_and_default(toyota_db):
    smap = parse('[roles.eps_state]\nsignal = "EPS_STATUS.LKA_STATE"\nvalues = { "5" = 2, "0x19" = 4 }\ndefault = 3\n'
                 '[messages.EPS_STATUS]\nchecksum = "CHECKSUM"\nchecksum_algorithm = "toyota"\nperiod = 0.04\n',
                 toyota_db)
    assert dict(smap.roles["eps_state"].values) == {5: 2, 25: 4} and smap.roles["eps_state"].timeout == 0.2
    msg = error('[roles.eps_state]\nsignal = "EPS_STATUS.LKA_STATE"\nunit = "deg"\n'
                '[messages.EPS_STATUS]\nchecksum = false\nperiod = 0.04\n', toyota_db)
    assert "roles.eps_state.unit: 'deg': this role is an integer code; use raw or none" in msg


def test_map_file_errors_carry_the_path(tmp_path):
    p = tmp_path / "bad.map.toml"
    p.write_text('[map]\ndbc = "%s"\n[roles.speed]\nsignal = "VEHICLE_SPEED.SPEED"\nunit = "kmh"\n'
                 '[messages.VEHICLE_SPEED]\ncounter = false\nchecksum = false\n' % (ROOT / "dbc" / "lateral_can.dbc"))
    with pytest.raises(SignalMapError, match=r"bad\.map\.toml: roles\.speed\.unit: 'kmh' is not one of"):
        load_interface(p)
    p.write_text("[map\n")
    with pytest.raises(SignalMapError, match=r"bad\.map\.toml: "):
        load_interface(p)


# ---- multiplexed messages

from test_codec import MUX_DBC, MUX_MAP  # noqa: E402  (the DBC and map the codec tests use)


@pytest.fixture(scope="module")
def mux_db():
    return cantools.database.load_string(MUX_DBC)


def test_multiplexed_roles_resolve_their_pages(mux_db):
    smap = parse(MUX_MAP, mux_db)
    chassis = smap.messages["CHASSIS"]
    assert (chassis.multiplexer, chassis.multiplexer_ids) == ("PAGE", frozenset({1, 2, 3, 5}))  # 5: value table
    assert smap.messages["EPS_MUX"].multiplexer_ids == frozenset({16, 17})
    r = smap.roles
    assert (r["yaw_rate"].multiplexer_ids, r["speed"].multiplexer_ids, r["lon_accel"].multiplexer_ids) == \
        ((1,), (2,), (2,))
    default = parse(MUX_MAP.replace("multiplexer_ids = 2\n", ""), mux_db)
    assert default.roles["lon_accel"].multiplexer_ids == (1, 2)       # every page of the signal
    assert load_interface(OUR_MAP)[1].roles["yaw_rate"].multiplexer_ids is None
    assert load_interface(OUR_MAP)[1].messages["STEERING"].multiplexer is None


CHASSIS = '[messages.CHASSIS]\ncounter = "COUNTER"\nchecksum = "CHECKSUM"\nchecksum_algorithm = "lateral_can"\n'


@pytest.mark.parametrize("text,pattern", [
    (CHASSIS + '[roles.lon_accel]\nsignal = "CHASSIS.LON_ACCEL"\nunit = "m/s^2"\ntimeout = 0.05\nmultiplexer_ids = [2, 3]\n',
     r"roles\.lon_accel\.multiplexer_ids: 3: not a page of the signal\(s\) in the DBC; they are under 1, 2"),
    (CHASSIS + '[roles.lon_accel]\nsignal = "CHASSIS.LON_ACCEL"\nunit = "m/s^2"\ntimeout = 0.05\nmultiplexer_ids = "2"\n',
     r"roles\.lon_accel\.multiplexer_ids: must be a page number or a list of them, got '2'"),
    (CHASSIS + '[roles.yaw_rate]\nsignal = "CHASSIS.YAW_RATE"\nunit = "deg/s"\n',
     r"roles\.yaw_rate\.timeout: required for a multiplexed signal: how often page\(s\) 1 of CHASSIS arrive"),
    (CHASSIS + '[roles.path_quality]\nsignal = "CHASSIS.PAGE"\ntimeout = 0.05\n',
     r"roles\.path_quality\.signal: CHASSIS\.PAGE is the multiplexer; bind the signals under it"),
    (CHASSIS + '[roles.yaw_rate]\nsignal = ["CHASSIS.YAW_RATE", "CHASSIS.SPEED"]\nunit = "raw"\ntimeout = 0.05\n',
     r"roles\.yaw_rate\.signal: the summed signals share no multiplexer page"),
    ('[outputs.torque_request]\nsignal = "EPS_MUX.EPS_TORQUE"\nunit = "N*m"\n'
     '[outputs.request_active]\nsignal = "EPS_MUX.SEL"\n',
     r"outputs\.torque_request\.signal: EPS_MUX is multiplexed; outputs cannot be"),
])
def test_multiplexed_map_errors_name_the_key(mux_db, text, pattern):
    assert re.search(pattern, error(text, mux_db))


def test_multiplexer_ids_only_under_a_multiplexer(our_db):
    msg = error(FRAMING + '[roles.yaw_rate]\nsignal = "VEHICLE_DYNAMICS.YAW_RATE"\nunit = "deg/s"\n'
                          'multiplexer_ids = 1\n', our_db)
    assert "roles.yaw_rate.multiplexer_ids: only for signals under a multiplexer; VEHICLE_DYNAMICS has none" in msg


@pytest.mark.parametrize("edits,pattern", [
    ([(" SG_ COUNTER : 4|4", " SG_ COUNTER m1 : 4|4")],
     r"messages\.CHASSIS\.counter: CHASSIS\.COUNTER must be in every frame, not the multiplexer or under it"),
    ([(" SG_ PAGE M : 0|4@1+ (1,0)", " SG_ PAGE M : 0|4@1+ (2,0)")],
     r"messages\.CHASSIS: CHASSIS\.PAGE: the multiplexer must be an unsigned raw integer"),
    ([(' SG_ TEMP m3 : 8|8@1+ (1,-40) [-40|215] "" Vector__XXX',       # TEMP: a multiplexer on page 3
       ' SG_ TEMP m3M : 8|8@1+ (1,0) [0|255] "" Vector__XXX\n SG_ SUB m1 : 16|8@1+ (1,0) [0|255] "" Vector__XXX'),
      ("SG_MUL_VAL_ 768 LON_ACCEL PAGE 1-2;",
       "SG_MUL_VAL_ 768 LON_ACCEL PAGE 1-2;\nSG_MUL_VAL_ 768 SUB TEMP 1-1;\nSG_MUL_VAL_ 768 TEMP PAGE 3-3;")],
     r"messages\.CHASSIS: CHASSIS: only one multiplexer level is supported; it has PAGE, TEMP"),
])
def test_unsupported_multiplexing_is_refused(edits, pattern):
    text = MUX_DBC
    for old, new in edits:
        assert text.count(old) == 1
        text = text.replace(old, new)
    db = cantools.database.load_string(text, strict=False)
    assert re.search(pattern, error(CHASSIS + '[roles.lon_accel]\nsignal = "CHASSIS.LON_ACCEL"\nunit = "m/s^2"\n'
                                              'timeout = 0.05\n', db))
