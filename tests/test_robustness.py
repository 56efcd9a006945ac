"""The vehicle-model mismatches that made the ABS cascade leave the road in issue #5's robustness
sweep (docs/compare.md), each run as `lateral-can compare` runs it (same case, same seed).

Lateral RMS before the fixes, m: at 30 m/s on ttc-ramp-0.003 the lateral limiter's model window cut
the curve (mass -30 %: 8.9, cornering stiffness +30 %: 5.8; docs/safety.md, the anchored window),
and the EKF's innovation test disengaged the car (model -30 %: 87); at 10 m/s the curvature loop
through the heading reference flipped its sign (yaw inertia -30 % 0.73, model -30 % on the sine
1.66; docs/derivations/ttc.md section 11).  The slip-bias integral (section 12) is part of the
figures below."""

import dataclasses

import pytest

from lateral_can import scenarios, sim
from lateral_can.compare import build_cases, run_case
from lateral_can.sim import failed_criteria

CASES = [("ttc-ramp-0.003", 30.0, "mass-30"), ("ttc-ramp-0.003", 30.0, "cornering+30"),
         ("ttc-ramp-0.003", 30.0, "model-30"), ("ttc-ramp-0.003", 10.0, "yaw_inertia-30"),
         ("ttc-sine-0.005", 10.0, "model-30")]


def row(scenario, speed, perturbation):
    (case,) = build_cases([scenario], ["abs"], ["vg_smc"], [speed], [perturbation])
    return run_case(case)


@pytest.fixture(scope="module")
def nominal():
    return {(s, v): row(s, v, "nominal") for s, v in {(s, v) for s, v, _ in CASES}}


@pytest.mark.parametrize("scenario, speed, perturbation", CASES)
def test_model_mismatch_stays_on_the_path(nominal, scenario, speed, perturbation):
    """Measured: 0.044, 0.034, 0.049, 0.0030 and 0.0088 m against nominal 0.018 (30 m/s), 0.0024 and
    0.0068 m (10 m/s): within 3x of nominal and 6 cm, engaged throughout."""
    r, n = row(scenario, speed, perturbation), nominal[(scenario, speed)]
    assert "disengaged_s" not in r["failed"]
    assert r["lat_err_rms_m"] <= min(3.0 * n["lat_err_rms_m"], 0.06), (r["lat_err_rms_m"], n["lat_err_rms_m"])


FROZEN = ["ttc.l2=inf", "ttc.l3=inf"]    # the plant-parameter laws off (ttc.md section 13)


def test_frozen_plant_laws_keep_a_60_ms_late_eps_on_the_path_drive_after_drive():
    """The car's EPS 60 ms later than the model's, ttc-ramp-0.003 at 10 m/s: the default laws drift
    (the case's third drive 0.86 m; noise seeds 0-5, three drives each: 0.23-1.00 m, every seed
    cycling by the second drive); with vartheta and p frozen at nominal the third drive holds 0.068 m
    (seeds 0-5: median 0.066 m, but 0.26-0.45 m in four of the 18 drives, seeds 2, 4 and 5).  +60 ms
    is the edge of the cascade's margin: on ttc-sine-0.005 at 20 m/s neither holds on every seed
    (frozen laws without the stiffness factor cycle on 2 of 6 seeds, with it each seed in at least one
    of three drives; ttc.md section 13), so that case, which held on the sweep's seed, is no test."""
    def rms(sets, drives):
        (case,) = build_cases(["ttc-ramp-0.003"], ["abs"], ["vg_smc"], [10.0], ["delay+60"], overrides=sets,
                              drives=drives)
        return run_case(case)["lat_err_rms_m"]
    frozen = rms(FROZEN, drives=3)
    assert frozen < 0.1
    assert rms([], 3) > 2.0 * frozen


@pytest.mark.parametrize("scenario, speed, bound", [("ttc-sine-0.005", 20.0, 0.03), ("ttc-ramp-0.003", 10.0, 0.005)])
def test_the_bs_holds_a_60_ms_late_eps_on_every_seed(scenario, speed, bound):
    """What the docs advise for an EPS more than about 40 ms late: the BS TTC (no adaptation).  +60 ms
    on noise seeds 0-5 (measured): ttc-sine-0.005 at 20 m/s 0.022-0.024 m, ttc-ramp-0.003 at 10 m/s
    0.002 m, where the ABS with frozen laws cycles on some seeds (above)."""
    (case,) = build_cases([scenario], ["bs"], ["vg_smc"], [speed], ["delay+60"])
    for seed in (0, 1, 2):
        r = sim.run(case.spec, dataclasses.replace(case.sim_config(), seed=seed))
        assert r.metrics["lat_err_rms_m"] < bound, seed


def test_bank_lanes_meets_its_criteria_on_other_noise_seeds():
    """The 40 m/s lane's cycling (ttc.md section 9) once left seeds 3 and 4 0.31 / 0.95 m off the
    path; with the leak of p_hat (section 14) seeds 1-5 peak at 0.29, 0.19, 0.26, 0.27, 0.22 m,
    within the scenario's 0.3 m (measured), and seed 3 without the leak still cycles (0.42 m)."""
    spec = scenarios.load("bank-lanes")

    def run(seed, sets=()):
        c = scenarios.service_config(spec, None, list(sets), {})
        return sim.run(spec, sim.SimConfig(chain=c.chain, safety=c.safety, seed=seed))

    for seed in range(1, 6):
        assert failed_criteria(run(seed)) == [], seed
    assert run(3, ["ttc.leakage=0"]).metrics["lat_err_max_m"] > 0.38
