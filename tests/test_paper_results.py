"""The seed's results and issue #5's targets on the emulated plant (lateral_can/evidence.py,
docs/paper_results.md).  One test per target; the docstring gives the value measured
(seed 0, in-process).  Targets the plant does not meet are strict xfails with the reason,
so that a fix shows up as an XPASS instead of going unnoticed."""

import dataclasses
import math

import numpy as np
import pytest

from lateral_can import evidence as ev
from lateral_can.control.ttc_abs import ABSParams
from lateral_can.scenarios import Scenario, load
from lateral_can.sim import SimResult, run


@pytest.fixture(scope="module")
def fg_vg():
    return ev.fg_vs_vg()


def test_step_figures_of_a_known_response():
    """A first-order-like response with a 5 % bump and a 0.3 deg offset: the figures come out as built."""
    spec = {"name": "x", "mode": "angle", "duration": 4.0,
            "angle_deg": {"kind": "square", "amplitude": 10.0, "period": 4.0, "start": 0.5}, "criteria": {}}
    sc = Scenario.from_spec(spec)
    t = np.arange(0.0, 4.0, 0.01)
    target = np.array([sc.angle(x)[0] for x in t])
    theta = np.zeros_like(t)
    up = (t >= 0.5) & (t < 2.5)
    theta[up] = math.radians(10.0) * (1.0 - np.exp(-(t[up] - 0.5) / 0.05))
    theta[(t >= 0.75) & (t < 0.8)] = math.radians(10.5)
    theta[t >= 2.5] = math.radians(-10.0 + 0.3)
    res = SimResult(sc, {"t": t, "theta": theta}, {})
    first, second = ev.step_figures(res)
    assert first.rise_s == pytest.approx(0.05 * math.log(9.0), abs=0.011)
    assert first.overshoot_pct == pytest.approx(5.0, abs=1e-9)
    assert first.steady_err_deg == pytest.approx(0.0, abs=1e-6)
    assert first.settle_s == pytest.approx(0.30, abs=0.011)
    assert second.steady_err_deg == pytest.approx(0.3, abs=1e-9)
    assert math.isnan(second.settle_s) and second.overshoot_pct == 0.0
    assert target[-1] == pytest.approx(math.radians(-10.0))


def test_square_wave_18_rise_overshoot_steady_error():
    """Target: rise <= 200 ms, overshoot <= 10 %, steady error <= 0.2 deg (18 deg square wave,
    17.9 m/s).  Measured: rise 0.09 s, overshoot 0.4 % (first step; 1.0 % worst of 4 steps),
    steady error 0.18 deg (last 0.5 s of each hold).  Before angle mode had its own 20 rad/s
    reference: overshoot 11.5 %."""
    m = ev.square_wave("sac-square-18")
    assert m["steps"] == 4
    assert m["rise_s"] <= 0.2 and m["rise_worst_s"] <= 0.2
    assert m["overshoot_pct"] <= 10.0 and m["overshoot_worst_pct"] <= 10.0
    assert m["steady_err_deg"] <= 0.2


def test_one_vg_gain_set_for_30_and_200_deg(fg_vg):
    """Target: one gain set for 30 and 200 deg.  Measured (VG k1 10, k2 0.001, lambda 50):
    30 deg rise 0.11 s, overshoot 4.9 %, final 0.05 deg; 200 deg rise 0.41 s, overshoot 2.3 %,
    final 0.07 deg.  The seed's "FG needs K = 100 for 200 deg" does not reproduce: FG K = 15
    (own layer) ends 0.05 deg off 200 deg, rise 0.39 s (the observer's load estimate leaves
    the switching term only the estimation error)."""
    for name in ("sac-step-30", "sac-step-200"):
        m = fg_vg[f"{name}/vg"]
        assert m["steer_err_final_deg"] <= 0.2 and m["overshoot_pct"] <= 10.0, name
    assert fg_vg["sac-step-30/vg"]["rise_time_s"] <= 0.2
    assert fg_vg["sac-step-200/vg"]["rise_time_s"] <= 0.5
    k15 = fg_vg["sac-step-200/fg15"]
    assert k15["steer_err_final_deg"] <= 0.2 and k15["rise_time_s"] <= 0.5


def test_fg_chatters_only_on_a_layer_too_thin_for_its_gain(fg_vg):
    """The seed's chattering reproduces when FG K = 100 shares the VG's boundary layer (4.0 rad/s,
    per-tick gain 5): TV 413 / 381 N m/s and 5.7 / 6.3 deg final error (30 / 200 deg) against
    VG's 19.1 / 26.7 N m/s and 0.05 / 0.07 deg.  On its own layer (40 rad/s) FG K = 100 does not
    chatter: 26.3 / 36.9 N m/s."""
    layer = fg_vg["layer"]
    assert layer["vg"] == pytest.approx(4.006, abs=0.001) and layer["fg100"] == pytest.approx(40.0)
    for name in ("sac-step-30", "sac-step-200"):
        vg, shared, own = (fg_vg[f"{name}/{k}"] for k in ("vg", "fg100_shared", "fg100"))
        assert vg["torque_tv_nm_per_s"] <= shared["torque_tv_nm_per_s"] / 10.0, name
        assert shared["steer_err_final_deg"] >= 3.0 > 0.2 >= vg["steer_err_final_deg"], name
        assert own["torque_tv_nm_per_s"] <= 2.0 * vg["torque_tv_nm_per_s"], name


@pytest.mark.xfail(strict=True, reason="not met on this plant: against the seed's FG (K = 15 at 30 deg, K = 100 at "
                   "200 deg, the VG's layer) VG's TV ratio is 0.51 at 30 deg (RMS 1.66 vs 1.70 deg, better) and 0.07 "
                   "at 200 deg, but there the chattering FG K = 100 has the lower RMS error against the torque-limited "
                   "reference (21.8 vs 26.6 deg) while ending 6.3 deg off; docs/paper_results.md")
def test_vg_torque_variation_a_third_of_fg_at_equal_or_better_rms(fg_vg):
    """Target: VG torque TV <= 1/3 of FG's at equal or better RMS error, on 30 deg (FG K = 15)
    and 200 deg (FG K = 100), FG on the VG's boundary layer.  Measured: 30 deg TV 19.1 vs 37.2
    N m/s (0.51), RMS 1.66 vs 1.70 deg; 200 deg TV 26.7 vs 381 N m/s (0.07), RMS 26.6 vs 21.8 deg."""
    for name, fg in (("sac-step-30", "fg15_shared"), ("sac-step-200", "fg100_shared")):
        vg, f = fg_vg[f"{name}/vg"], fg_vg[f"{name}/{fg}"]
        assert vg["torque_tv_nm_per_s"] <= f["torque_tv_nm_per_s"] / 3.0, name
        assert vg["steer_err_rms_deg"] <= f["steer_err_rms_deg"], name


def test_observer_load_estimate_rms_error_within_10_percent_of_peak():
    """Target: the SMO's disturbance estimate RMS error <= 10 % of its peak.  Measured on
    sac-sine-40 (40 deg sine, 17.9 m/s; aligning moment, friction, stiction, gear compliance):
    0.39 N m RMS against a 10.2 N m peak, 3.9 %; sac-ramp-150: 1.1 %.  Against the aligning
    moment alone (the seed's fig. 4.2 truth, without the 0.92 N m RMS of friction the
    observer also carries) 6.7 %."""
    for name, bound in (("sac-sine-40", 10.0), ("sac-ramp-150", 10.0)):
        d = ev.disturbance_tracking(name)
        assert d["peak_nm"] >= 5.0, name
        assert d["rms_err_pct_of_peak"] <= bound, name
    assert d["friction_rms_nm"] >= 0.5        # the lumped truth is not the aligning moment alone


def test_load_trace_is_the_sim_run():
    """Stepping the plant at 1 kHz to average the applied torque changes nothing of the run."""
    spec = load("sac-sine-9")
    tr = ev.load_trace(spec, ev.config_for(spec))
    r = ev.simulate("sac-sine-9")
    assert np.array_equal(tr.estimate, r.trace["dist_est"][1:])


def test_bank_error_within_1_deg_on_13_19_and_38():
    """Target: bank error <= 1 deg on 13, 19 and 38 deg.  Measured (max from 3 s into each
    stretch): 13 deg 0.29, 19 deg 0.31, 38 deg 0.40 deg; the other lanes (29.5-0 deg) 0.30-0.35."""
    segments = ev.bank_segments("bank-13-19") + ev.bank_segments("bank-lanes")
    by_bank = {round(s["bank_deg"], 1): s for s in segments}
    assert {13.0, 19.0, 38.0} <= set(by_bank)
    for bank in (13.0, 19.0, 38.0):
        assert by_bank[bank]["err_max_deg"] <= 1.0, bank
    assert max(s["err_max_deg"] for s in segments) <= 1.0


def test_a_rolling_body_needs_its_roll_gradient_in_the_model():
    """The emulated car's body rolling 0.5 deg per m/s^2 (its accelerometer reads the tilt, 1 + g*k
    of the tyres' acceleration): with a model that does not know it the 19 deg bank of bank-13-19
    reads 1.01 deg off at worst (0.38 on a body that does not roll); with the model's
    vehicle.roll_gradient the car's, the chain takes the tilt out of the reading: 0.34 deg."""
    k = math.radians(0.5)
    spec = load("bank-13-19")

    def worst_on_19(model_k: float) -> float:
        config = ev.config_for(spec)
        config = dataclasses.replace(config, chain=dataclasses.replace(
            config.chain, vehicle=dataclasses.replace(config.chain.vehicle, roll_gradient=model_k)))
        car = config.emulator.car
        car = dataclasses.replace(car, vehicle=dataclasses.replace(car.vehicle, roll_gradient=k))
        tr = run(spec, dataclasses.replace(config, emulator=dataclasses.replace(config.emulator, car=car))).trace
        (seg,) = [s for s in ev.bank_errors(tr) if round(s["bank_deg"]) == 19]
        return seg["err_max_deg"]

    assert worst_on_19(0.0) >= 0.9
    assert worst_on_19(k) <= 0.5


def test_abs_curvature_estimate_within_5_percent_in_4_s():
    """Target: the ABS curvature estimate within 5 % in <= 4 s.  Measured on the seed's ramp to
    0.003 1/m at 20 m/s: the reported estimate (kappa_hat's learned part low-passed over 2 s, the
    path's rate passed through; ttc.md sections 16, 17) is in the band from the ramp's end on, from
    4 s on 3.2 % mean, 4.3 % max (seeds 0-5: max 2.7-4.4 %).  kappa_hat itself, the adaptive
    law's parameter (``estimate_time = 0``), carries the cascade's jitter: not in the band for good
    before the drive ends, 12.9 % max."""
    (seg,) = ev.curvature_segments("ttc-ramp-0.003")
    assert seg["converged_s"] <= 4.0 and seg["err_after_4s_max_pct"] <= 4.5
    (raw,) = ev.curvature_segments("ttc-ramp-0.003", ttc_params=ABSParams(estimate_time=0.0))
    assert not raw["converged_s"] <= 8.0 and raw["err_after_4s_max_pct"] > 8.0     # NaN: never


def test_abs_curvature_estimate_meets_the_target_where_the_curve_changes():
    """bank-13-19's two curves (0.0066 and 0.0087 1/m, reached through ramps and held with the bank
    changing): with kappa_hat following the path's rate (ttc.md section 15) kappa_hat itself is
    within 5 % for good 0.49 and 0 s after each begins, 1.0 / 0.9 % mean error from 4 s on, and
    the reported estimate (section 16) from the start, 0.15 / 0.87 % (measured); with the seed's
    constant-curvature law kappa_hat needs 10.4 and 11.4 s (4.7 / 7.1 %), the reported estimate,
    which then has no rate to pass through, 9.9 s and more than the 8 s stretch."""
    segs = ev.curvature_segments("bank-13-19")
    assert [round(s["kappa"], 4) for s in segs] == [0.0066, 0.0087]
    assert all(s["converged_s"] <= 4.0 and s["err_after_4s_mean_pct"] <= 1.5 for s in segs)
    raw = ev.curvature_segments("bank-13-19", ttc_params=ABSParams(estimate_time=0.0))
    assert all(s["converged_s"] <= 4.0 and s["err_after_4s_mean_pct"] <= 3.0 for s in raw)
    seed_law = ev.curvature_segments("bank-13-19", ttc_params=ABSParams(follow_kappa_rate=False))
    assert all(not s["converged_s"] <= 8.0 for s in seed_law)


def test_abs_curvature_estimate_on_average_and_where_it_fails():
    """The reported estimate's mean error (ttc.md section 16), and bank-lanes: from 4 s into the
    seed's ramp 3.0 % (last second 3.3 %: kappa_hat's bias from the heading offset b_hat leaves); in
    the 40 and 35.8 m/s lanes 2.6 and 1.1 %, the 40 m/s lane within 5 % for good after 1.9 s (4.3 %
    max; it swung to 5.8 % before the heading reference of section 17, kappa_hat itself 9.4 %); at
    8.9 m/s, where the cascade no longer hunts (the scheduled heading reference, section 11), 2.8 %
    (70 % before the leakage, 97 % swinging before section 11; docs/paper_results.md)."""
    (seg,) = ev.curvature_segments("ttc-ramp-0.003")
    assert seg["err_after_4s_mean_pct"] <= 3.5 and seg["err_last_s_mean_pct"] <= 4.0
    lanes = ev.curvature_segments("bank-lanes")
    assert [round(s["speed"], 1) for s in lanes][:2] == [40.0, 35.8]
    assert all(s["err_after_4s_mean_pct"] <= 4.0 for s in lanes[:2])
    assert lanes[0]["converged_s"] <= 4.0 and lanes[0]["err_after_4s_max_pct"] <= 5.0
    assert lanes[-1]["speed"] == pytest.approx(8.9) and lanes[-1]["err_after_4s_mean_pct"] <= 3.5


def test_curvature_tracking_converges_and_the_yaw_rate_jitters_above_v_kappa():
    """The seed (5.2.2, 5.3.2): the errors converge at constant curvature and the yaw rate does
    not exceed v*kappa.  Measured: ramp 0.003 lateral error 0.010 m max, 0.006 m in the last
    second; ramp 0.001 0.016 / 0.008 m.  The yaw rate does exceed v*kappa, by the cascade's
    steering jitter: peaks 0.075 / 0.060, 0.038 / 0.025 rad/s (true yaw rate; sine 0.005:
    0.092 / 0.075)."""
    for name, final in (("ttc-ramp-0.003", 0.01), ("ttc-ramp-0.001", 0.015)):
        c = ev.curvature_tracking(name)
        assert c["lat_err_final_m"] <= final and c["lat_err_max_m"] <= 0.05, name
        assert 0.005 <= c["yaw_rate_peak"] - c["v_kappa_peak"] <= 0.02, name


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_targets_met_on_other_noise_seeds(seed):
    """The met targets on three more seeds.  Measured worst: steady error 0.185 deg, overshoot
    1.07 % (worst step), load estimate 3.86 %, bank 0.63 deg (any stretch; bank-lanes, seed 3)."""
    m = ev.square_wave("sac-square-18", seed)
    assert m["rise_worst_s"] <= 0.2 and m["overshoot_worst_pct"] <= 10.0 and m["steady_err_deg"] <= 0.2
    assert ev.disturbance_tracking("sac-sine-40", seed)["rms_err_pct_of_peak"] <= 10.0
    for name in ("bank-13-19", "bank-lanes"):
        assert max(s["err_max_deg"] for s in ev.bank_segments(name, seed)) <= 1.0
