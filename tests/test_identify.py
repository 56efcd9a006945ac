"""`lateral-can identify`: the EPS's J, b, F from an emulated hoist sweep and the curvature -> steer
gain from an emulated drive, against the emulator's own parameters; the hoist; the parameter file."""

from __future__ import annotations

import math
import re
import tomllib

import numpy as np
import pytest
from bus_session import record_car
from click.testing import CliRunner

from hil import Emulator, scenario
from hil.eps import SteeringParams
from hil.plant import EmulatorParams
from lateral_can.can.codec import Codec
from lateral_can.cli import main
from lateral_can.config import load_config
from lateral_can.identify import (CurvatureIdentification, identify_curvature_tf, identify_eps_log, identify_log,
                                  parameter_file, role_series)
from lateral_can.models.vehicle import VehicleParams
from lateral_can.replay import load
from lateral_can.service import DEFAULT_MAP

STEERING = SteeringParams()
CAR = VehicleParams()


def codec() -> Codec:
    return Codec(*load(DEFAULT_MAP))


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    path = tmp_path_factory.mktemp("id") / "sweep.log"
    record_car(path, "eps-sweep")
    return path


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """ttc-ramp-0.003 with the service steering: 14 s in a 333 m curve at 20 m/s."""
    path = tmp_path_factory.mktemp("id") / "drive.log"
    return path, record_car(path, "ttc-ramp-0.003", service=True)


# ---- the hoist

def test_on_a_hoist_the_car_stands_and_the_steering_has_no_aligning_moment():
    spec = scenario.load("eps-sweep")
    assert spec["hoist"] is True and spec["speed"] == 0.0
    emu = Emulator(spec)
    x = [emu.step(0.01 * k).truth for k in range(1, 301)]
    assert max(abs(s.theta) for s in x) > math.radians(30.0)        # the robot turns the wheel
    assert all(s.aligning == 0.0 and s.fyf == 0.0 and s.fyr == 0.0 for s in x)
    assert all(s.yaw_rate == 0.0 and s.beta == 0.0 and s.distance == 0.0 for s in x)


@pytest.mark.parametrize("text,match", [
    ("hoist = true\nspeed = 5.0\n", "hoist = true needs speed = 0"),
    ("hoist = true\n", "hoist = true needs speed = 0"),
    ("hoist = 1\nspeed = 0.0\n", "hoist must be true or false"),
])
def test_hoist_is_validated(tmp_path, text, match):
    p = tmp_path / "h.toml"
    p.write_text("duration = 2.0\n" + text)
    with pytest.raises(ValueError, match=match):
        scenario.load(p)


def test_lumped_equivalents_of_the_emulated_steering():
    """J_eq = J - b_r^2/k - b*h/2 (hil.eps.SteeringParams.lumped): 0.05 - 0.00095 - 0.00189."""
    j, b, f = STEERING.lumped(EmulatorParams().step)
    br = STEERING.damping * STEERING.rack_inertia_share
    assert j == pytest.approx(0.05 - br * br / 600.0 - 0.0005 * STEERING.damping, rel=1e-12)
    assert j == pytest.approx(0.047167, abs=1e-6) and (b, f) == (STEERING.damping, STEERING.friction)


# ---- EPS from the hoist sweep

def test_eps_sweep_recovers_the_emulators_lumped_j_b_f_within_5_percent(sweep):
    """Measured: J 0.047221 (+0.12 % of J_eq, -5.6 % of J_p + J_r = 0.05), b 3.7696 (-0.03 %),
    F 1.0043 (+0.43 %), 1368 samples, residual 0.11 %."""
    result = identify_log(sweep, codec())
    j, b, f = STEERING.lumped(EmulatorParams().step)
    assert abs(result.inertia / j - 1.0) < 0.05 and abs(result.inertia / j - 1.0) < 0.01
    assert abs(result.damping / b - 1.0) < 0.01
    assert abs(result.friction / f - 1.0) < 0.02
    assert result.samples_used > 1000 and result.residual < 0.01
    # the raw sum is not what the sampled motion shows: J_eq is 20x closer
    assert abs(result.inertia - STEERING.inertia) > 20.0 * abs(result.inertia - j)


def test_each_role_keeps_its_own_frame_times(sweep):
    """STEERING at phase 2 ms and EPS_STATUS at 4 ms of each 10 ms: 2 ms apart, which on
    the hold grid of one tick would shift J by b*2 ms = 15 %."""
    s = role_series(sweep, codec(), ("steer_angle", "eps_torque"))
    ta, tt = s["steer_angle"][0], s["eps_torque"][0]
    assert ta.size == tt.size == 2000 and ta[0] == 0.002             # 100 Hz over 20 s, phases 2 and 4 ms
    assert np.allclose(tt - ta, 0.002, atol=1e-9)


def test_a_drive_is_not_a_hoist_sweep(drive):
    path, _ = drive
    series = role_series(path, codec(), ("steer_angle", "eps_torque", "speed"))
    with pytest.raises(ValueError, match=r"the car moves \(speed up to 20\.\d m/s\): EPS identification needs a hoist"):
        identify_eps_log(series)


# ---- curvature -> steer from a drive

def truth_gain(car, t_from: float = 8.0) -> float:
    """The emulator's lumped steady-state gain: driven curvature r/v per steering-wheel angle over
    the ratio, from its truth while the car holds the curve (gear compliance and backlash in it)."""
    rows = np.array([(t, x.yaw_rate / x.v, x.theta) for t, x, *_ in car.log if t >= t_from])
    return float(np.mean(rows[:, 1]) / np.mean(rows[:, 2] / CAR.steering_ratio))


def test_the_models_steering_compliance_is_the_emulated_gears(drive):
    """VehicleParams.steer_compliance K_c = (t_p + t_m)*m*lr/(L*i_s^2*k) = 3.386e-4 rad/(m/s^2) against
    the emulator's truth from the ramp on (t >= 3 s, a_y 0.2-1.4 m/s^2): theta/i_s - delta = K*a_y + c
    gives K = 3.55e-4 (+5 %; the trail falls with the slip angle) and c = 0.23 deg at the steering wheel,
    the gear's backlash (half its 0.5 deg band: a constant, not a compliance)."""
    _, car = drive
    rows = np.array([(x.theta / CAR.steering_ratio - x.delta, x.lat_accel) for t, x, *_ in car.log if t >= 3.0])
    k, c = np.linalg.lstsq(np.column_stack([rows[:, 1], np.ones(len(rows))]), rows[:, 0], rcond=None)[0]
    assert CAR.steer_compliance == pytest.approx(3.386e-4, rel=1e-3)
    assert k == pytest.approx(CAR.steer_compliance, rel=0.15)
    assert math.degrees(c) * CAR.steering_ratio == pytest.approx(SteeringParams().backlash_deg / 2.0, abs=0.05)


def test_drive_recovers_the_emulators_steady_state_gain_within_5_percent(drive):
    """Measured: the 20 m/s bin G(1) = 0.22922 (1/m)/rad against the emulator's 0.22662 (+1.2 %;
    the bicycle with the model's steering compliance 0.2322, the tyres alone 0.2397); effective ratio
    15.20 against 15 * 0.2322/0.2267 = 15.37 (-1.1 %; 15.69 without the compliance in the model)."""
    path, car = drive
    result = identify_log(path, codec())
    assert isinstance(result, CurvatureIdentification)
    (b,) = result.bins
    assert (b.v_lo, b.v_hi) == (18.75, 21.25) and b.speed == pytest.approx(20.0, abs=0.02) and b.samples > 1500
    assert b.trusted and result.samples == 2001
    gain = truth_gain(car)
    assert abs(b.dc_gain / gain - 1.0) < 0.03
    bicycle = 1.0 / (CAR.wheelbase + CAR.steer_gradient() * b.speed ** 2)
    assert abs(result.steering_ratio / (CAR.steering_ratio * bicycle / gain) - 1.0) < 0.03
    assert result.free_fit is None                       # one speed: no free fit


def test_curvature_needs_the_roles():
    with pytest.raises(ValueError, match="curvature identification needs the role 'yaw_rate'"):
        identify_curvature_tf({"speed": (np.zeros(30), np.zeros(30))})


# ---- the parameter file and the command

def test_parameter_file_is_config_keys_only(sweep, drive, tmp_path):
    c = codec()
    eps = identify_log(sweep, c)
    tf = identify_log(drive[0], codec())
    text = parameter_file(eps, "sweep.log", tf, "drive.log")
    path = tmp_path / "p.toml"
    path.write_text(text)
    data = tomllib.loads(text)
    assert set(data) == {"eps", "vehicle"} and set(data["eps"]) == {"inertia", "damping", "friction"}
    cfg = load_config(path)
    assert cfg.chain.eps.inertia == data["eps"]["inertia"] == round(eps.inertia, 6)
    assert cfg.chain.vehicle.steering_ratio == round(tf.steering_ratio, 6)
    empty = parameter_file(curvature=tf._replace(bins=()), drive_log="d.log")
    assert "no bin had enough exciting updates" in empty and tomllib.loads(empty) == {}


def test_cli_identify_writes_a_file_sim_runs_with(sweep, drive, tmp_path):
    out = tmp_path / "identified.toml"
    r = CliRunner().invoke(main, ["identify", str(sweep), str(drive[0]), "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "sweep.log: hoist sweep, J = 0.047221 kg m^2" in r.output
    ratio = re.search(r"drive\.log: drive, 1 speed bin\(s\), effective steering ratio (\d+\.\d{3})\b", r.output)
    assert ratio and float(ratio[1]) == pytest.approx(15.20, abs=0.02), r.output     # the closed-loop drive's
    data = tomllib.loads(out.read_text())
    assert data["eps"]["damping"] == pytest.approx(3.77, rel=0.01)
    r = CliRunner().invoke(main, ["sim", "-s", "sac-step-30", "--config", str(out)])
    assert r.exit_code == 0 and "PASSED" in r.output, r.output


def test_cli_identify_errors_exit_2(tmp_path):
    empty = tmp_path / "empty.log"
    empty.write_text("(1.0) can0 7FF#00\n")
    r = CliRunner().invoke(main, ["identify", str(empty)])
    assert r.exit_code == 2 and "EPS identification: only 0 frames of steer_angle in the log" in r.output, r.output
    assert "Traceback" not in r.output
