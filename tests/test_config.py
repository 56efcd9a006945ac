"""Service configuration: precedence, validation that names the key, round trip of the defaults."""

import itertools
import math
import re
import tomllib

import pytest

from lateral_can.chain import SACS, TTCS, Chain, ChainInput, ChainParams
from lateral_can.config import (SECTIONS, ServiceConfig, default_config, load_config, parse_override,
                                parse_value, render_config)
from lateral_can.control.abs_sac import AbsSacParams
from lateral_can.control.smc import VgSmcParams
from lateral_can.control.ttc_abs import ABSParams


def test_set_sac_k1_builds_the_chosen_sacs_params():
    cfg = load_config(overrides=["sac.k1=12"])
    assert cfg.controller.sac == "vg_smc" and cfg.chain.sac == "vg_smc"
    assert cfg.chain.sac_params == VgSmcParams(k1=12.0)
    assert type(cfg.chain.sac_params.k1) is float                 # the TOML integer became the field's float
    assert load_config(overrides=["controller.sac=abs", "sac.c1=45"]).chain.sac_params == AbsSacParams(c1=45.0)


def test_override_literals():
    cfg = load_config(overrides=["vehicle.mass=1900", "ekf.q=[1e-7, 1e-6, 4e-4, 2500]",
                                 'ttc.feedforward="kinematic"', "ttc.slip_reference=none",
                                 "smo.q=[[2, 0], [0, 900.5]]", "bus.channel=vcan0", "bus.bitrate=500_000",
                                 "bus.receive_own_messages=true", "smo.boundary_layer=0.002"])
    chain = cfg.chain
    assert chain.vehicle.mass == 1900.0
    assert chain.ekf.q == (1e-7, 1e-6, 4e-4, 2500.0) and all(type(x) is float for x in chain.ekf.q)
    assert chain.ttc_params == ABSParams(feedforward="kinematic", slip_reference="none")
    assert chain.smo.q == ((2.0, 0.0), (0.0, 900.5)) and chain.smo.boundary_layer == 0.002
    assert (cfg.bus.channel, cfg.bus.bitrate, cfg.bus.receive_own_messages) == ("vcan0", 500000, True)
    assert parse_value("kinematic") == "kinematic" and parse_value('"a b"') == "a b" and parse_value("-inf") == -math.inf
    assert parse_override("sac.k1 = 12") == ("sac", "k1", 12)


def test_precedence_defaults_file_environment_set(tmp_path):
    f = tmp_path / "lateral-can.toml"
    f.write_text('[vehicle]\nmass = 1700\nlf = 1.1\n[sac]\nk1 = 11\n[eps]\nfriction = 0.5\n'
                 '[controller]\nrate_hz = 50\n')
    env = {"LATERAL_CAN_VEHICLE_MASS": "1800", "LATERAL_CAN_VEHICLE_LF": "1.3", "LATERAL_CAN_SAC_K1": "13",
           "LATERAL_CAN_REQUIRE_VCAN": "1", "PATH": "/usr/bin"}   # not configuration: ignored
    cfg = load_config(f, ["vehicle.mass=1900"], env)
    v = cfg.chain.vehicle
    assert (v.mass, v.lf, v.lr) == (1900.0, 1.3, 1.6)            # --set > env > file > default
    assert cfg.chain.sac_params.k1 == 13.0 and cfg.chain.eps.friction == 0.5
    assert cfg.controller.rate_hz == 50.0 and cfg.controller.period == 0.02
    assert load_config(f).chain.vehicle.mass == 1700.0
    assert load_config(environ={"LATERAL_CAN_CONFIG": str(f)}).chain.vehicle.mass == 1700.0
    assert load_config() == default_config()


def test_dbc_paths_in_a_file_are_relative_to_it(tmp_path):
    (tmp_path / "cfg").mkdir()
    f = tmp_path / "cfg" / "svc.toml"
    f.write_text('[dbc]\nmap = "../dbc/car.map.toml"\npath = "/abs/car.dbc"\n')
    cfg = load_config(f, ["bus.interface=virtual"])
    assert cfg.dbc.map == str(tmp_path / "cfg" / "../dbc/car.map.toml") and cfg.dbc.path == "/abs/car.dbc"
    assert load_config(overrides=["dbc.map=x.toml"]).dbc.map == "x.toml"      # --set: relative to the cwd


@pytest.mark.parametrize("ttc, sac", list(itertools.product(TTCS, SACS)))
def test_defaults_render_and_load_back_equal(tmp_path, ttc, sac):
    cfg = default_config(ttc, sac)
    text = render_config(cfg)
    f = tmp_path / "defaults.toml"
    f.write_text(text)
    assert load_config(f) == cfg
    data = tomllib.loads(text)
    assert list(data) == list(SECTIONS)
    assert all(line.startswith("#") or line == "" or line.startswith("[") or " = " in line
               for line in text.splitlines())


def test_a_changed_config_round_trips(tmp_path):
    cfg = load_config(overrides=["controller.ttc=lqr", "controller.sac=pid", "ttc.q_e_y=2.5", "sac.kp=250",
                                 "smo.boundary_layer=0.002", "bus.interface=socketcan", "bus.channel=can0",
                                 "bus.bitrate=500000", "dbc.map=/etc/lateral-can/car.map.toml", "eps.damping=3.5",
                                 "controller.timer=loop"])
    f = tmp_path / "changed.toml"
    f.write_text(render_config(cfg))
    assert load_config(f) == cfg
    assert "# controller.ttc" not in render_config(cfg) and 'ttc = "lqr"' in render_config(cfg)


def test_default_config_is_the_chains_defaults():
    cfg = default_config()
    assert isinstance(cfg, ServiceConfig)
    inp = ChainInput(yaw_rate=0.05, lat_accel=1.0, speed=20.0, steer_angle=0.15, torque_applied=2.0,
                     e_y=0.1, e_psi=0.01, kappa=0.002)
    a, b = Chain(cfg.chain), Chain(ChainParams())
    for _ in range(5):
        ra, rb = a.step(0.01, inp), b.step(0.01, inp)
    assert ra.torque == rb.torque and ra.delta_des == rb.delta_des


# (overrides, substrings the message must contain); the first substring is always the key
ERRORS = [
    (["vehicle.mas=1"], ["vehicle.mas", "--set", "unknown key", "mass, yaw_inertia"]),
    (["vehicle.mass=-1"], ["vehicle.mass", "positive"]),
    (['vehicle.mass="heavy"'], ["vehicle.mass", "must be a number", "'heavy' (string)"]),
    (["vehicle.mass=true"], ["vehicle.mass", "must be a number", "True (boolean)"]),
    (["eps.friction=nan"], ["eps.friction", ">= 0"]),
    (["ekf.q=[1, 2, 3]"], ["ekf.q", "an array of 4 numbers"]),
    (['ekf.q=[1, 2, 3, "x"]'], ["ekf.q[3]", "must be a number"]),
    (["ekf.q=[1, 2, 3, -4]"], ["ekf.q[3]", "> 0"]),
    (["smo.rho=100"], ["smo.rho", "must exceed h_bar"]),
    (["reference.bandwidth=0"], ["reference.bandwidth", "positive"]),
    (["sac.k1=0"], ["sac.k1", "> 0"]),
    (["controller.sac=abs", "sac.c1=-1"], ["sac.c1", "> 0"]),
    (["controller.ttc=bs", "ttc.l1=3"], ["ttc.l1", "for controller.ttc = 'bs'", "c1, c2, c3"]),
    (["ttc.c2=-5"], ["ttc.c2", "> 0"]),
    (["ttc.feedforward=magic"], ["ttc.feedforward", "steady_state", "'magic'"]),
    (["controller.ttc=mpc"], ["controller.ttc", "bs, abs, stanley, pure_pursuit, lqr", "'mpc'"]),
    (["controller.sac=lqr"], ["controller.sac", "vg_smc, fg_smc, abs, pid"]),
    (["controller.rate_hz=0"], ["controller.rate_hz", "[1, 1000]"]),
    (["controller.rate_hz=5000"], ["controller.rate_hz", "[1, 1000]"]),
    (["controller.timer=epoll"], ["controller.timer", "auto, timerfd, loop"]),
    (["bus.bitrate=5e5"], ["bus.bitrate", "an integer", "500000.0 (number)"]),
    (["bus.fd=1"], ["bus.fd", "true or false"]),
    (["vehicle.mass"], ["vehicle.mass", "section.key=value"]),
    (["mass=1900"], ["mass=1900", "section.key=value"]),
    (["foo.bar=1"], ["foo", "unknown section", "bus, link, dbc, controller, vehicle", "torque_gate"]),
]


@pytest.mark.parametrize("overrides, parts", ERRORS, ids=[" ".join(o) for o, _ in ERRORS])
def test_every_error_names_the_key_and_what_is_allowed(overrides, parts):
    with pytest.raises(ValueError) as info:
        load_config(overrides=overrides)
    message = str(info.value)
    assert re.search(rf"(?<![\w.]){re.escape(parts[0])}(?!\w)", message), message    # the key itself, not abs_sac.c1
    for part in parts[1:]:
        assert part in message, message


def test_file_and_environment_errors_name_their_origin(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle\nmass = 1")
    with pytest.raises(ValueError, match="bad.toml: not valid TOML"):
        load_config(bad)
    top = tmp_path / "top.toml"
    top.write_text("mass = 1900\n")
    with pytest.raises(ValueError, match="'mass' at the top level"):
        load_config(top)
    typo = tmp_path / "typo.toml"
    typo.write_text("[sac]\nk3 = 1\n")
    with pytest.raises(ValueError, match=r"typo.toml: unknown key sac.k3 for controller.sac = 'vg_smc'; \[sac\] keys: lam"):
        load_config(typo)
    with pytest.raises(ValueError, match="missing.toml: cannot read"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="LATERAL_CAN_VEHICLE_MASS: vehicle.mass must be a number, got 'abc'"):
        load_config(environ={"LATERAL_CAN_VEHICLE_MASS": "abc"})
    with pytest.raises(ValueError, match="LATERAL_CAN_EKF_QQ: unknown key ekf.qq"):
        load_config(environ={"LATERAL_CAN_EKF_QQ": "1"})


def test_a_scenarios_settings_sit_under_the_file_the_environment_and_set(tmp_path):
    settings = {"plausibility": {"bank_accel": 6.3}, "vehicle": {"mass": 1700.0}}
    config = load_config(settings=settings, check=False)
    assert config.safety.plausibility.bank_accel == 6.3 and config.chain.vehicle.mass == 1700.0
    path = tmp_path / "c.toml"
    path.write_text("[vehicle]\nmass = 1800\n")
    config = load_config(path, ["plausibility.bank_accel=2.0"], check=False, settings=settings)
    assert config.safety.plausibility.bank_accel == 2.0 and config.chain.vehicle.mass == 1800.0
    with pytest.raises(ValueError, match="scenario x settings.*bank_acel"):
        load_config(settings={"plausibility": {"bank_acel": 6.3}}, settings_origin="scenario x settings", check=False)
