"""Issue #2's acceptance: each TTC in cascade with the VG SMC on the core's full model
(bicycle with side slip, EPS with friction, aligning moment and torque lag), in-process at
100 Hz with noisy sensors (tests/core_loop.py).  The emulator's scenarios are test_scenarios.py."""

import dataclasses
import math

import numpy as np
import pytest

from core_loop import SensorParams, SimConfig, run
from core_plant import PlantParams

from lateral_can.chain import TTCS, ChainParams
from lateral_can.estimation.stiffness import StiffnessParams
from lateral_can.models.vehicle import VehicleParams
from lateral_can.scenarios import load
from lateral_can.sim import failed_criteria

RAMP, SINE = load("ttc-ramp-0.003"), load("ttc-sine-0.005")


def sim(scenario, ttc, sac="vg_smc", **config):
    return run(scenario, SimConfig(chain=ChainParams(ttc=ttc, sac=sac), **config))


@pytest.mark.parametrize("ttc", ["bs", "abs"])
def test_seed_scenarios_meet_the_issue_criteria(ttc):
    """Ramp to 0.003 1/m at 20 m/s: <= 0.05 m peak, <= 0.01 m in the last second (10 s after the
    ramp); sine 0.005 1/m at 15 m/s: <= 0.10 m."""
    ramp, sine = sim(RAMP, ttc), sim(SINE, ttc)
    assert not failed_criteria(ramp) and not failed_criteria(sine)
    after_10s = ramp.trace["t"] >= 16.0
    assert np.abs(ramp.trace["e_y"][after_10s]).max() <= 0.01
    # and with margin: the project's controllers are far inside the seed's limits
    assert ramp.metrics["lat_err_max_m"] <= 0.025 and sine.metrics["lat_err_max_m"] <= 0.04
    assert ramp.trace["valid"].all() and sine.trace["valid"].all()


def test_abs_estimates_the_curvature():
    r = sim(RAMP, "abs")
    assert r.metrics["curvature_est_err_pct"] <= 8.0


QUIET = SensorParams(0.0, 0.0, 0.0, 1e-9, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("ttc, friction, ptp_max", [
    ("bs", 1.0, 0.5), ("abs", 1.0, 1.5), ("abs", 0.0, 0.05)])
def test_steering_settles_without_noise(ttc, friction, ptp_max):
    """Noise-free, no limit cycle between TTC, SAC and the EPS lag (the earlier c = (10, 10, 5)
    defaults cycled at about 2.5 Hz, +-3 deg at the wheel).  What remains with the ABS is
    friction hunting: the curvature adaptation integrates the stick-slip of the 1 N m Coulomb
    friction into a 1.5 Hz cycle of about +-0.6 deg at the steering wheel (e_y about 2 mm);
    without friction it is gone.  The cascade's own cycle, so without the stiffness factor: each of
    its 0.2 % steps retunes the model and kicks the wheel by about 0.03 deg (measured)."""
    plant = PlantParams(eps=dataclasses.replace(PlantParams().eps, friction=friction))
    chain = ChainParams(ttc=ttc, sac="vg_smc", stiffness=StiffnessParams(enabled=False))
    r = run(RAMP, SimConfig(chain=chain, sensors=QUIET, plant=plant))
    late = r.trace["t"] >= 12.0
    assert np.ptp(r.trace["theta"][late]) * 180.0 / math.pi <= ptp_max
    assert r.metrics["torque_tv_nm_per_s"] <= 15.0


@pytest.mark.parametrize("plant", [
    PlantParams(torque_lag=0.03),
    PlantParams(vehicle=VehicleParams(cf=0.7e5, cr=0.84e5)),
    PlantParams(vehicle=VehicleParams(mass=2080.0, yaw_inertia=3250.0)),
], ids=["eps-lag-30ms", "tires-30%-softer", "mass-inertia+30%"])
def test_abs_cascade_is_robust_to_the_car(plant):
    """The controller keeps its nominal model; the car differs.  ABS adapts: <= 0.03 m peak, and
    in the last second <= 0.015 m."""
    r = sim(RAMP, "abs", plant=plant)
    assert r.metrics["lat_err_max_m"] <= 0.03 and r.metrics["lat_err_final_m"] <= 0.015


@pytest.mark.parametrize("ttc", ["stanley", "pure_pursuit", "lqr"])
def test_baselines_cascade_stay_bounded(ttc):
    """The baselines cascade with the same SAC and keep the car near the path (their steady
    errors on a curve are their own: Stanley and pure pursuit have no slip model)."""
    r = sim(RAMP, ttc)
    assert r.metrics["lat_err_max_m"] <= 0.2
    assert r.trace["valid"].all()


def test_every_ttc_cascades_with_every_sac():
    short = {**RAMP, "duration": 4.0}
    for ttc in TTCS:
        for sac in ("vg_smc", "fg_smc", "abs", "pid"):
            r = sim(short, ttc, sac)
            assert r.trace["valid"].all() and r.metrics["lat_err_max_m"] < 0.1, (ttc, sac)
