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
