"""The vehicle-model mismatches that made the ABS cascade leave the road in issue #5's robustness
sweep (docs/compare.md), each run as `lateral-can compare` runs it (same case, same seed).

Lateral RMS before the fixes, m: at 30 m/s on ttc-ramp-0.003 the lateral limiter's model window cut
the curve (mass -30 %: 8.9, cornering stiffness +30 %: 5.8; docs/safety.md, the anchored window),
and the EKF's innovation test disengaged the car (model -30 %: 87); at 10 m/s the curvature loop
through the heading reference flipped its sign (yaw inertia -30 % 0.73, model -30 % on the sine
1.66; docs/derivations/ttc.md section 11).  The slip-bias integral (section 12) is part of the
figures below."""

import dataclasses
import math

import pytest

from lateral_can import perturb, scenarios, sim
from lateral_can.compare import build_cases, drive_results, run_case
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
    """Measured: 0.0084, 0.0054, 0.0113, 0.0027 and 0.0037 m against nominal 0.0045 (30 m/s), 0.0020
    and 0.0020 m (10 m/s): within 4x of nominal and 1.5 cm, engaged throughout.  (Before the curvature
    estimate followed the path's rate, ttc.md section 15: 0.044, 0.034, 0.049, 0.0030, 0.0088 m against
    0.018, 0.0024, 0.0068 m, before the stiffness factor.)"""
    r, n = row(scenario, speed, perturbation), nominal[(scenario, speed)]
    assert "disengaged_s" not in r["failed"]
    assert r["lat_err_rms_m"] <= min(4.0 * n["lat_err_rms_m"], 0.015), (r["lat_err_rms_m"], n["lat_err_rms_m"])


FROZEN = ["ttc.l2=inf", "ttc.l3=inf"]    # the plant-parameter laws off (ttc.md section 13)


def test_frozen_plant_laws_keep_a_60_ms_late_eps_on_the_path_drive_after_drive():
    """The car's EPS 60 ms later than the model's, ttc-ramp-0.003 at 10 m/s, three drives in a row on the
    case's noise seed and seeds 0 and 1: the default laws drift and cycle by the second drive (measured:
    median 0.81 m, 0.23-0.90 m); with vartheta and p frozen at nominal the median drive holds 0.064 m,
    but +60 ms is the edge of the cascade's margin and two of the nine drives cycle (0.32, 0.33 m; on
    seeds 0-5, 3 of 21 over 0.1 m, 4 with the seed's constant-curvature law; ttc.md sections 13, 15)."""
    (case,) = build_cases(["ttc-ramp-0.003"], ["abs"], ["vg_smc"], [10.0], ["delay+60"], drives=3)
    (frozen_case,) = build_cases(["ttc-ramp-0.003"], ["abs"], ["vg_smc"], [10.0], ["delay+60"], overrides=FROZEN,
                                 drives=3)

    def drives(c):
        return sorted(r.metrics["lat_err_rms_m"] for seed in (c.seed, 0, 1)
                      for r in drive_results(c, dataclasses.replace(c.sim_config(), seed=seed)))
    assert drives(frozen_case)[4] < 0.1 and drives(case)[4] > 0.5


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
    path; the leak of p_hat (section 14) and the curvature rate followed (section 15) held them within
    the scenario's 0.3 m.  With the heading reference on the low-passed curvature estimate (section
    17), the gyro's offset learnt and the model's C/Iz learnt from the yaw transient, seeds 0-5 peak at
    0.123, 0.088, 0.118, 0.109, 0.138, 0.145 m, lateral RMS 0.017-0.026 m (measured); on kappa_hat
    itself (estimate_time = 0) RMS 0.020-0.048 m, four of the six over 0.04, their sum 1.81x the
    default's (seed 5 alone, as this test once had it, went under 0.04 with the stiffness block's
    counting loosened: min_samples 50, max_std 0.1)."""
    spec = scenarios.load("bank-lanes")

    def run(seed, sets=()):
        c = scenarios.service_config(spec, None, list(sets), {})
        return sim.run(spec, sim.SimConfig(chain=c.chain, safety=c.safety, seed=seed))

    default, on_kappa_hat = [], []
    for seed in range(6):
        r = run(seed)
        assert failed_criteria(r) == [] and r.metrics["lat_err_max_m"] <= 0.16, seed
        assert r.metrics["lat_err_rms_m"] <= 0.03, seed
        default.append(r.metrics["lat_err_rms_m"])
        on_kappa_hat.append(run(seed, ["ttc.estimate_time=0"]).metrics["lat_err_rms_m"])
    assert max(on_kappa_hat) > 0.04 and sum(on_kappa_hat) >= 1.4 * sum(default)


def test_a_gyro_offset_learnt_from_the_camera_keeps_the_bank_estimate():
    """`bias-yaw` (the gyro 0.5 deg/s high) on bank-13-19: with the offset not learnt
    (`path.yaw_bias_max = 0`) the EKF takes it for a bank, 1.15 deg off at most (the issue's target:
    1 deg); learnt from the camera's heading (the default, docs/derivations/vehicle.md) 0.38 deg, and
    the learnt offset within 5 % of the emulator's 0.0005 + 0.0087 rad/s (measured: 0.00924)."""
    spec = scenarios.load("bank-13-19")

    def run(sets):
        c = scenarios.service_config(spec, None, sets, {})
        s2, cfg = perturb.apply("bias-yaw", spec, sim.SimConfig(chain=c.chain, safety=c.safety))
        return sim.run(s2, cfg)

    plain, learnt = run(["path.yaw_bias_max=0"]), run([])
    assert plain.metrics["bank_err_max_deg"] > 1.0 >= 0.5 >= learnt.metrics["bank_err_max_deg"]
    assert learnt.learned["blocks"]["path"]["values"]["yaw_bias"] == pytest.approx(0.0005 + math.radians(0.5), rel=0.05)
    assert plain.learned["blocks"]["path"]["values"]["yaw_bias"] == 0.0


def test_a_saved_gyro_offset_removes_the_bias_from_the_next_drive():
    """ttc-ramp-0.003 at 20 m/s, `bias-yaw`, the second of two drives (the service restarted with its
    state file): lateral RMS 5.8 mm against the nominal's 3.4 without the offset learnt, 3.33 against
    3.26 mm with it (measured)."""
    def second(perturbation, sets):
        (case,) = build_cases(["ttc-ramp-0.003"], ["abs"], ["vg_smc"], [20.0], [perturbation], overrides=sets, drives=2)
        return run_case(case)["lat_err_rms_m"]

    off = ["path.yaw_bias_max=0"]
    assert second("bias-yaw", off) > 1.5 * second("nominal", off)
    assert second("bias-yaw", []) <= 1.1 * second("nominal", [])


MODEL_ERRORS = ["mass+30", "mass-30", "yaw_inertia+30", "yaw_inertia-30", "cornering+30", "cornering-30",
                "model+30", "model-30"]


def _second_drive_ratios(speeds=(10.0, 20.0, 30.0), sets=()):
    """Issue #5's target cases: ABS + VG SMC on ttc-ramp-0.003 and ttc-sine-0.005 at 10, 20, 30 m/s
    (the sine at 30 m/s is beyond the lateral limits), each model error's lateral RMS on the second
    drive (from the first one's learned state) over the nominal's second drive."""
    cases = [c for c in build_cases(["ttc-ramp-0.003", "ttc-sine-0.005"], ["abs"], ["vg_smc"], list(speeds),
                                    ["nominal", *MODEL_ERRORS], overrides=list(sets), drives=2)
             if not (c.scenario == "ttc-sine-0.005" and c.speed == 30.0)]
    rms = {(c.scenario, c.speed, c.perturbation): run_case(c)["lat_err_rms_m"] for c in cases}
    return [x / rms[(s, v, "nominal")] for (s, v, p), x in rms.items() if p != "nominal"]


def test_the_issues_mismatch_target_from_the_learned_state():
    """The target, ABS lateral RMS within 1.5x of nominal under +-30 % model mismatch, on the drive
    after the first (as a restart of the service from its state file): 1 of the 40 over (ttc-sine-0.005
    at 10 m/s, yaw_inertia-30, 1.82x), none over 2x (measured); the first drive, from the configured
    model, has 11 over (docs/compare.md).  Without the stiffness block's transient fit 7 are over,
    all at 10 m/s, up to 3.3x (docs/derivations/stiffness.md): the counterfactual runs those 16."""
    ratios = _second_drive_ratios()
    assert len(ratios) == 40
    assert sum(q > 1.5 for q in ratios) <= 2 and max(ratios) <= 2.0
    assert sum(q > 1.5 for q in _second_drive_ratios([10.0], ["stiffness.min_yaw_accel=inf"])) >= 5
