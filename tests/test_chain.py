"""The chain: wiring, modes, determinism and bad input."""

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lateral_can.chain import SACS, TTCS, Chain, ChainInput, ChainParams, Mode
from lateral_can.control.smc import VgSmcParams
from lateral_can.control.ttc_bs import BSParams
from lateral_can.models.vehicle import VehicleParams
from lateral_can.safety.lateral_limits import LateralLimits
from lateral_can.scenarios import load
from lateral_can.sim import SimConfig, run

LIMIT = ChainParams().eps.torque_limit


def drive(n=300, **kw):
    base = dict(yaw_rate=0.06, lat_accel=1.2, speed=20.0, steer_angle=0.19, torque_applied=3.0,
                e_y=0.02, e_psi=0.001, kappa=0.003, kappa_rate=0.0, mode=Mode.CASCADE)
    base.update(kw)
    return [ChainInput(**base) for _ in range(n)]


def test_params_name_the_controller():
    with pytest.raises(ValueError, match="ttc must be one of"):
        ChainParams(ttc="mpc")
    with pytest.raises(ValueError, match="sac_params for 'vg_smc' must be VgSmcParams"):
        ChainParams(sac="vg_smc", sac_params=BSParams())
    chain = Chain(ChainParams(ttc="bs", sac="vg_smc", ttc_params=BSParams(c1=4.0), sac_params=VgSmcParams(k1=12.0)))
    assert chain.ttc.params.c1 == 4.0 and chain.sac.params.k1 == 12.0


def test_off_mode_estimates_and_sends_no_torque():
    chain = Chain()
    for x in drive(mode=Mode.OFF):
        out = chain.step(0.01, x)
        assert out.torque == 0.0 and out.ttc is None and out.sac is None
    assert out.ekf.valid and math.isfinite(out.beta) and math.isfinite(out.disturbance)


@pytest.mark.parametrize("mode", [Mode.OFF, Mode.ANGLE])
def test_the_gyro_offset_is_learnt_while_the_chain_does_not_steer_the_path(mode):
    """The driver on a straight road (or angle mode), the gyro 0.5 deg/s high, camera frames at 20 Hz:
    the path predictor learns the offset engaged or not (the estimates a replay sees are the live
    run's), within 5 % after 10 s; with path.yaw_bias_max = 0 nothing is learnt."""
    b = math.radians(0.5)
    chains = Chain(), Chain(ChainParams(path=dataclasses.replace(ChainParams().path, yaw_bias_max=0.0)))
    for k in range(1000):
        x = ChainInput(b, 0.0, 20.0, 0.0, 0.0, 0.1, 0.001, 0.0, 0.0, mode, 0.0, (k % 5) * 0.01)
        for chain in chains:
            chain.step(0.01, x)
    assert chains[0].path.yaw_bias == pytest.approx(b, rel=0.05)
    assert chains[1].path.yaw_bias == 0.0


def test_angle_mode_uses_the_request_not_the_path():
    chain = Chain()
    outs = [chain.step(0.01, x) for x in drive(mode=Mode.ANGLE, angle_target=0.5)]
    assert outs[-1].ttc is None and math.isnan(outs[-1].delta_des)
    assert outs[-1].theta_des == pytest.approx(0.5, abs=1e-3)   # the reference has reached the request
    assert outs[-1].torque > 0.0                                  # pushing toward the larger angle


def test_mode_switch_starts_the_reference_at_the_measured_angle():
    """Engaging must not step the reference from zero (a torque jump)."""
    chain = Chain()
    for x in drive(50, mode=Mode.OFF, steer_angle=0.4):
        chain.step(0.01, x)
    out = chain.step(0.01, drive(1, mode=Mode.ANGLE, steer_angle=0.4, angle_target=0.4)[0])
    assert out.theta_des == pytest.approx(0.4, abs=0.02)
    assert abs(out.torque) < 10.0


@pytest.mark.parametrize("ttc", sorted(TTCS))
@pytest.mark.parametrize("sac", sorted(SACS))
def test_bad_input_gives_zero_torque_and_recovers(ttc, sac):
    chain = Chain(ChainParams(ttc=ttc, sac=sac))
    good = drive(100)
    for x in good:
        chain.step(0.01, x)
    for bad in (good[0]._replace(steer_angle=math.nan), good[0]._replace(e_y=math.inf),
                good[0]._replace(speed=0.0), good[0]._replace(torque_applied=-math.inf)):
        out = chain.step(0.01, bad)
        assert math.isfinite(out.torque) and abs(out.torque) <= LIMIT
    out = chain.step(-0.01, good[0])
    assert out.torque == 0.0 and not out.valid
    for x in good:
        out = chain.step(0.01, x)
    assert out.valid and math.isfinite(out.torque)


finite = st.floats(-1e6, 1e6, allow_nan=False)
anything = st.one_of(finite, st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e308]))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(anything, anything, anything, anything, anything, anything, anything, anything,
                          st.sampled_from(list(Mode)), anything, st.sampled_from([0.01, 0.0, -1.0, 1e-6, 0.5, math.nan])),
                min_size=1, max_size=40),
       st.sampled_from(sorted(TTCS)), st.sampled_from(sorted(SACS)))
def test_torque_is_always_finite_and_within_the_limit(rows, ttc, sac):
    chain = Chain(ChainParams(ttc=ttc, sac=sac))
    for (yr, ay, v, th, tq, ey, ep, k, mode, tgt, dt) in rows:
        out = chain.step(dt, ChainInput(yr, ay, v, th, tq, ey, ep, k, 0.0, mode, tgt, abs(k) % 0.4))
        assert math.isfinite(out.torque) and abs(out.torque) <= LIMIT


def test_runs_are_bit_identical():
    cfg = SimConfig(seed=3)
    a = run(load("sac-square-18"), cfg)
    b = run(load("sac-square-18"), cfg)
    for key in ("torque", "theta", "beta_est", "bank_est", "dist_est"):
        assert a.trace[key].tobytes() == b.trace[key].tobytes()
    c = run(load("sac-square-18"), SimConfig(seed=4))
    assert c.trace["beta_est"].tobytes() != a.trace["beta_est"].tobytes()   # the noise seed does matter


def test_the_steering_compliance_lies_between_the_wheel_and_the_blocks():
    """A car whose gear gives up K_c*a_y of the angle (models/vehicle.py): the chain that models it sees
    the road-wheel angle the rigid chain sees on the rigid car (EKF, TTC to 1e-12), and steers the wheel
    N*K_c*a_y further (1.2 m/s^2: 0.35 deg).  The ISO acceleration and jerk bounds are off: the lateral
    limiter works on the wheel's angle, anchored to the accelerometer, and reaches the same window only
    after its anchor time."""
    limits = LateralLimits(max_lat_accel=math.inf, max_lat_jerk=math.inf)
    rigid = Chain(ChainParams(vehicle=dataclasses.replace(VehicleParams(), steer_compliance=0.0),
                              lateral_limits=limits))
    compliant = Chain(ChainParams(lateral_limits=limits))
    give = VehicleParams().steer_compliance * 1.2 * VehicleParams().steering_ratio
    for x in drive():
        a = rigid.step(0.01, x)
        b = compliant.step(0.01, x._replace(steer_angle=x.steer_angle + give))
        assert b.beta == pytest.approx(a.beta, rel=1e-12, abs=1e-15)
        assert b.delta_des == pytest.approx(a.delta_des, rel=1e-12, abs=1e-15)
        assert b.kappa_est == pytest.approx(a.kappa_est, rel=1e-12, abs=1e-15)
        assert b.theta_ref - a.theta_ref == pytest.approx(give, rel=1e-9)
    assert math.degrees(give) == pytest.approx(0.349, abs=0.001)
