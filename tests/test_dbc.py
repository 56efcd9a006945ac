"""dbc/lateral_can.dbc: loads strictly in cantools and its CLI, and matches the interface spec."""

import subprocess
import sys
from pathlib import Path

import cantools
import pytest

DBC = Path(__file__).resolve().parents[1] / "dbc" / "lateral_can.dbc"
CANTOOLS = Path(sys.executable).with_name("cantools")

# name: (ID, period ms, sender, {signal: (scale, is_signed, length, unit)})
SPEC = {
    "VEHICLE_DYNAMICS": (0x080, 10, "CAR", {"YAW_RATE": (0.01, True, 16, "deg/s"),
                                             "LAT_ACCEL": (0.01, True, 16, "m/s^2"),
                                             "LON_ACCEL": (0.01, True, 16, "m/s^2")}),
    "STEERING": (0x081, 10, "CAR", {"STEER_ANGLE": (0.1, True, 16, "deg"), "STEER_RATE": (0.5, True, 16, "deg/s")}),
    "VEHICLE_SPEED": (0x082, 20, "CAR", {"SPEED": (0.01, False, 16, "km/h")}),
    "WHEEL_SPEEDS": (0x083, 20, "CAR", {f"WHEEL_{w}": (0.05, False, 13, "km/h") for w in ("FL", "FR", "RL", "RR")}),
    "EPS_STATUS": (0x090, 10, "CAR", {"EPS_TORQUE": (0.01, True, 16, "N m"), "DRIVER_TORQUE": (0.01, True, 16, "N m"),
                                      "EPS_STATE": (1, False, 3, None)}),
    "PATH_ERRORS": (0x1A0, 50, "CAMERA", {"LAT_ERROR": (0.001, True, 16, "m"),
                                          "HEADING_ERROR": (0.0001, True, 16, "rad"),
                                          "QUALITY": (1, False, 2, None)}),
    "PATH_CURVATURE": (0x1A1, 50, "CAMERA", {"CURVATURE": (4e-6, True, 16, "1/m"),
                                             "CURVATURE_RATE": (1e-6, True, 16, "1/(m s)")}),
    "LATERAL_COMMAND": (0x200, 50, "DRIVER", {"MODE": (1, False, 2, None), "ANGLE_REQUEST": (0.1, True, 16, "deg")}),
    "STEER_TORQUE_REQUEST": (0x2E0, 10, "LATERAL_CAN", {"TORQUE_REQUEST": (0.01, True, 16, "N m"),
                                                        "REQUEST_ACTIVE": (1, False, 1, None)}),
    "LATERAL_STATUS": (0x2F0, 50, "LATERAL_CAN", {"STATE": (1, False, 3, None), "FAULTS": (1, False, 12, None),
                                                   "BANK_ANGLE": (0.05, True, 12, "deg"),
                                                   "SIDE_SLIP": (0.01, True, 12, "deg"),
                                                   "CURVATURE_EST": (4e-6, True, 16, "1/m")}),
    "LATERAL_SAFETY": (0x2F1, 50, "LATERAL_CAN", {"LIMITS": (1, False, 12, None), "OVERRIDE": (1, False, 1, None),
                                                   "REJECTED_FRAMES": (1, False, 8, None),
                                                   "LATE_TICKS": (1, False, 8, None)}),
}


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC), strict=True)


def test_messages_ids_rates_senders(db):
    assert sorted(m.name for m in db.messages) == sorted(SPEC)
    assert {n.name for n in db.nodes} == {"CAR", "CAMERA", "DRIVER", "LATERAL_CAN"}
    for name, (frame_id, period, sender, _) in SPEC.items():
        m = db.get_message_by_name(name)
        assert (m.frame_id, m.cycle_time, m.senders) == (frame_id, period, [sender]), name
        assert m.length == 8 and not m.is_extended_frame and not m.is_fd, name


def test_signals_scale_sign_length_unit_and_intel_order(db):
    for name, (_, _, _, signals) in SPEC.items():
        m = db.get_message_by_name(name)
        for sname, (scale, signed, length, unit) in signals.items():
            s = m.get_signal_by_name(sname)
            assert (s.scale, s.is_signed, s.length, s.unit) == (scale, signed, length, unit), (name, sname)
            assert s.byte_order == "little_endian" and s.offset == 0, (name, sname)
            assert s.comment, f"{name}.{sname} has no comment"


def test_counter_low_nibble_of_byte_6_and_checksum_byte_7(db):
    for m in db.messages:
        c = m.get_signal_by_name("COUNTER")
        # WHEEL_SPEEDS: four 13-bit speeds fill bits 0..51, so its counter is the high nibble.
        assert (c.start, c.length, c.is_signed) == ((52 if m.name == "WHEEL_SPEEDS" else 48), 4, False), m.name
        names = {s.name for s in m.signals}
        if m.name in ("LATERAL_STATUS", "LATERAL_SAFETY"):      # informational: no checksum
            assert "CHECKSUM" not in names
        else:
            k = m.get_signal_by_name("CHECKSUM")
            assert (k.start, k.length) == (56, 8), m.name


def test_value_tables(db):
    choices = {(m.name, s.name): {k: str(v) for k, v in s.choices.items()}
               for m in db.messages for s in m.signals if s.choices}
    assert choices == {
        ("EPS_STATUS", "EPS_STATE"): {0: "OFF", 1: "READY", 2: "ACTIVE", 3: "FAULT", 4: "TEMPORARILY_UNAVAILABLE"},
        ("PATH_ERRORS", "QUALITY"): {0: "NONE", 1: "LOW", 2: "MEDIUM", 3: "HIGH"},
        ("LATERAL_COMMAND", "MODE"): {0: "OFF", 1: "ANGLE", 2: "CASCADE"},
        ("LATERAL_STATUS", "STATE"): {0: "OFF", 1: "READY", 2: "ACTIVE_ANGLE", 3: "ACTIVE_CASCADE", 4: "RAMP_DOWN",
                                      5: "FAULT"},
    }


def test_ranges_fit_the_raw_bits(db):
    for m in db.messages:
        for s in m.signals:
            raw_lo = -(1 << (s.length - 1)) if s.is_signed else 0
            raw_hi = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
            assert raw_lo * s.scale <= s.minimum < s.maximum <= raw_hi * s.scale, (m.name, s.name)


def test_cantools_dump_cli():
    out = subprocess.run([str(CANTOOLS), "dump", str(DBC)], capture_output=True, text=True, check=True).stdout
    for name, (frame_id, period, _, _) in SPEC.items():
        assert f"Name:           {name}" in out
        assert f"Id:             {frame_id:#x}" in out
    assert out.count("Cycle time:") == len(SPEC)
