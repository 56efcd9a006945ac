"""The online cornering-stiffness factor (estimation/stiffness.py) and the chain's retuning from it."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lateral_can.chain import Chain, ChainInput, ChainParams, Mode
from lateral_can.compare import build_cases, run_case
from lateral_can.control.feedforward import SteadyStateGains
from lateral_can.control.interfaces import TTCInput
from lateral_can.control.ttc_abs import ABSParams, ABSTracker
from lateral_can.estimation.ekf import LateralEkf
from lateral_can.estimation.stiffness import StiffnessEstimator, StiffnessParams, scaled
from lateral_can.models.vehicle import G, VehicleParams
from lateral_can.persistence import decode, encode, export_chain, import_chain
from lateral_can import sim

MODEL = VehicleParams()
DT = 0.01


def cornering(car, v=20.0, seconds=30.0, bank_deg=5.0, offset=0.001, seed=0):
    """(yaw_rate, lat_accel, delta, v) of `car` in steady cornering at v on a bank, the felt lateral
    acceleration swept between 0.6 and 2.6 m/s^2 (5.34 corrected: delta = L r/v + K_us a_y + offset),
    with the sensors' noise."""
    rng = np.random.default_rng(seed)
    k_us, f = SteadyStateGains(car).d1, G * math.sin(math.radians(bank_deg))
    for i in range(int(seconds / DT)):
        a_y = 1.6 + 1.0 * math.sin(2 * math.pi * i * DT / 10.0)
        r = (a_y + f) / v                      # v^2 kappa = a_y + f
        delta = car.wheelbase * r / v + k_us * a_y + offset
        yield r + rng.normal(0, 0.002), a_y + rng.normal(0, 0.05), delta, v


@pytest.mark.parametrize("x", [0.6, 1.0, 1.6])
def test_the_factor_of_a_car_whose_tyres_differ_from_the_model(x):
    """A car with both cornering stiffnesses x times the model's, on a 5 deg bank, a 0.06 deg
    steering offset: K_us_hat within 2 % of the car's after 30 s, the applied factor within 3 % of x."""
    car = scaled(MODEL, x)
    est = StiffnessEstimator(StiffnessParams(), MODEL)
    factors = [est.step(DT, *sample) for sample in cornering(car)]
    assert factors[50] == 1.0                                   # before min_samples: the model
    assert est.understeer == pytest.approx(SteadyStateGains(car).d1, rel=0.02)
    assert est.factor == pytest.approx(x, rel=0.03)


def bicycle(car, v=30.0, seconds=60.0, mean=1.8, swing=0.8, period=6.0):
    """(yaw_rate, lat_accel, delta, v) of the linear bicycle model (2.10) of `car` steered around a
    curve, delta = the steady-state gain times (mean + swing*sin(2 pi t/period)) in m/s^2 (the
    default: a_y 1.0-2.6 m/s^2, r' up to 0.03 rad/s^2), integrated at 1 ms, sampled every 10 ms (all
    four at the same instant), the first 5 s (the start from rest) left out; no noise."""
    c, sub = car.coefficients(), 10
    beta = r = 0.0
    gain = car.wheelbase / v / v + car.understeer_gradient()

    def d_beta(delta):
        return c.a11 / v * beta + (c.a12 / v / v - 1.0) * r + c.b1 / v * delta

    for k in range(int(seconds / DT) * sub):
        delta = gain * (mean + swing * math.sin(2 * math.pi * k * DT / sub / period))
        beta, r = beta + DT / sub * d_beta(delta), r + DT / sub * (c.a21 * beta + c.a22 / v * r + c.b2 * delta)
        t = (k + 1) * DT / sub
        if (k + 1) % sub == 0 and t > 5.0:
            delta = gain * (mean + swing * math.sin(2 * math.pi * t / period))
            yield r, v * (d_beta(delta) + r), delta, v


def test_the_yaw_term_makes_the_regression_hold_through_the_transient():
    """On the linear bicycle model swinging through a curve at 30 m/s the regression with K_r*r'
    finds K_us within 0.5 % and K_r = (Iz/L)*(1/Cf + 1/Cr) within 1 % (0.998 / 1.001, measured), the
    factor within 1 % of the car's 0.7; the steady-state relation alone, fitted to the same samples,
    reads the transient as 3.6 % less understeer (measured)."""
    car = scaled(MODEL, 0.7)
    samples = list(bicycle(car))
    est = StiffnessEstimator(StiffnessParams(), MODEL)
    for sample in samples:
        est.step(DT, *sample)
    k_us, k_r = car.understeer_gradient(), car.yaw_term()
    assert est.understeer == pytest.approx(k_us, rel=0.005)
    assert est.yaw_term == pytest.approx(k_r, rel=0.01)
    assert est.factor == pytest.approx(0.7, rel=0.01)
    r, a_y, delta, v = np.array(samples).T
    steady = np.linalg.lstsq(np.c_[a_y, np.ones_like(a_y)], delta - car.wheelbase * r / v, rcond=None)[0][0]
    assert steady < 0.98 * k_us


def slalom(car, seconds=60.0):
    """The linear bicycle model at 10 m/s swung through a 1 Hz slalom: |a_y| <= 0.3 m/s^2, below the
    cornering fit's gate, r' (prefiltered) up to 0.06 rad/s^2."""
    return bicycle(car, v=10.0, seconds=seconds, mean=0.0, swing=0.3, period=1.0)


@pytest.mark.parametrize("x, y", [(1.0, 0.6), (0.7, 0.7)])
def test_a_slalom_too_gentle_for_the_cornering_fit_teaches_both_factors_the_transient_fits(x, y):
    """A car with C/m x and C/Iz y times the model's: no sample reaches the cornering fit, the transient
    fit's K_r is within 2 % of the car's (0.995 and 1.010, measured), and while only it has settled both
    factors follow it; with the transient fit off (min_yaw_accel = inf) neither moves."""
    car = scaled(MODEL, x, y)
    est = StiffnessEstimator(StiffnessParams(), MODEL)
    for sample in slalom(car):
        est.step(DT, *sample)
    k_r = car.yaw_term()
    assert est.samples == 0 and est.transient_samples > 3000
    assert est.inertia_term == pytest.approx(k_r, rel=0.02)
    assert est.yaw_factor == pytest.approx(y, rel=0.02) and est.factor == est.yaw_factor
    off = StiffnessEstimator(StiffnessParams(min_yaw_accel=math.inf), MODEL)
    assert all(off.step(DT, *sample) == 1.0 for sample in slalom(car)) and off.transient_samples == 0


def test_with_both_fits_settled_each_factor_follows_its_own():
    """Curves at 30 m/s (a_y 1.0-2.6 m/s^2, r' up to 0.03 rad/s^2) of cars whose C/m and C/Iz are off
    apart: the cornering fit gives C/m, the transient fit C/Iz, each within 1 % (measured: 1.0045 /
    0.5995 and 0.7011 / 1.3974 against 1 / 0.6 and 0.7 / 1.4)."""
    for x, y in ((1.0, 0.6), (0.7, 1.4)):
        est = StiffnessEstimator(StiffnessParams(), MODEL)
        for sample in bicycle(scaled(MODEL, x, y)):
            est.step(DT, *sample)
        assert est.factor == pytest.approx(x, rel=0.01)
        assert est.yaw_factor == pytest.approx(y, rel=0.01)


def test_scaled_moves_c_over_m_and_c_over_iz_by_the_factors():
    car = scaled(MODEL, 0.8, 0.5)
    assert car.cf / car.mass == pytest.approx(0.8 * MODEL.cf / MODEL.mass)
    assert car.cr / car.yaw_inertia == pytest.approx(0.5 * MODEL.cr / MODEL.yaw_inertia)
    assert scaled(MODEL, 0.8) == scaled(MODEL, 0.8, 0.8) and scaled(MODEL, 0.8).yaw_inertia == MODEL.yaw_inertia


def test_no_sample_below_the_gates_and_bad_input_changes_nothing():
    car = scaled(MODEL, 1.6)
    for params, samples in ((StiffnessParams(min_lat_accel=3.0), cornering(car)),   # a_y <= 2.6
                            (StiffnessParams(), cornering(car, v=4.0))):            # below min_speed
        est = StiffnessEstimator(params, MODEL)
        assert all(est.step(DT, *s) == 1.0 for s in samples) and est.samples == 0
        assert math.isnan(est.understeer)
    est = StiffnessEstimator(StiffnessParams(), MODEL)
    for s in cornering(car, seconds=5.0):
        est.step(DT, *s)
    state = (est.samples, est.factor, est.understeer)
    for bad in ((math.nan, 1.0, 0.01, 20.0), (0.1, math.inf, 0.01, 20.0), (0.1, 1.0, 0.01, math.nan)):
        assert est.step(DT, *bad) == state[1]
    assert est.step(0.0, 0.1, 1.0, 0.01, 20.0) == state[1] and est.step(-DT, 0.1, 1.0, 0.01, 20.0) == state[1]
    assert (est.samples, est.factor, est.understeer) == state
    est.reset()
    assert est.samples == 0 and est.factor == 1.0


def test_yaw_acceleration_gate_keeps_transients_out():
    """A slalom at 0.8 Hz (yaw rate +-0.2 rad/s): samples only near the peaks, where the prefiltered
    yaw rate stands still (3.9 % of the ticks); without the gate 77.6 %."""
    counts = []
    for gate in (0.02, 1e9):
        est = StiffnessEstimator(StiffnessParams(max_yaw_accel=gate), MODEL)
        for i in range(3000):
            r = 0.2 * math.sin(2 * math.pi * 0.8 * i * DT)
            est.step(DT, r, 20.0 * r, 0.05 * r, 20.0)
        counts.append(est.samples / 3000)
    assert counts[0] < 0.05 and counts[1] > 0.7


value = st.one_of(st.floats(-1e3, 1e3, allow_nan=False), st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e308]))


@settings(max_examples=60, deadline=None)
@given(st.floats(0.1, 10.0), st.floats(0.1, 10.0),
       st.lists(st.tuples(st.sampled_from([DT, 0.0, -DT, 1e-9, math.nan]), value, value, value, value), max_size=200))
def test_any_input_leaves_both_factors_finite_and_within_their_bounds(x, y, rows):
    """A slalom of a car whose C/m and C/Iz are anything from 0.1 to 10 times the model's (the fits'
    targets far outside [factor_min, factor_max]), then any inputs (bad dt, NaN, inf, huge or tiny
    values): step never raises and both factors stay finite within the bounds."""
    params = StiffnessParams(min_samples=20)
    est = StiffnessEstimator(params, MODEL)
    samples = [(DT, *sample) for sample in slalom(scaled(MODEL, x, y), seconds=20.0)]
    for row in samples + rows:
        f = est.step(*row)
        for g in (f, est.factor, est.yaw_factor):
            assert math.isfinite(g) and params.factor_min <= g <= params.factor_max


def test_the_applied_factor_follows_in_steps_with_its_time_constant():
    """Once the estimate stands, the factor closes 63 % of its way in apply_time (3 s), in steps of
    at least `resolution` (0.2 %)."""
    car = scaled(MODEL, 1.6)
    est = StiffnessEstimator(StiffnessParams(), MODEL)
    factors = np.array([est.step(DT, *s) for s in cornering(car, seconds=60.0)])
    changes = np.flatnonzero(np.diff(factors))
    steps = factors[changes + 1] / factors[changes] - 1.0
    assert len(changes) > 20 and np.all(np.abs(steps) >= 0.002)
    start = changes[0] + 1                                       # it has learnt: the factor starts to move
    k = start + int(3.0 / DT)
    assert (factors[k] - 1.0) / (1.6 - 1.0) == pytest.approx(1.0 - math.exp(-1.0), abs=0.1)


@pytest.mark.parametrize("key, value", [("filter_time", 0.0), ("min_lat_accel", math.nan), ("apply_time", -1.0),
                                        ("forgetting", 0.5), ("min_samples", 0), ("factor_min", 1.5),
                                        ("factor_max", 0.9), ("resolution", 0.0), ("max_std", 0.0),
                                        ("min_yaw_accel", 0.0), ("min_yaw_accel", math.nan)])
def test_params_are_checked(key, value):
    with pytest.raises(ValueError, match=f"stiffness.{key}"):
        StiffnessParams(**{key: value})


def test_retuned_blocks_equal_blocks_built_on_the_new_model():
    """ABSTracker.retune and LateralEkf.retune leave nothing of the old model behind: from reset,
    every output is the one of the block built on the scaled model, to the bit."""
    new = scaled(MODEL, 1.7)
    abs_old, abs_new = ABSTracker(ABSParams(), MODEL), ABSTracker(ABSParams(), new)
    abs_old.retune(new)
    inp = TTCInput(0.05, 0.01, 0.003, 0.0, 20.0, 0.06, 0.004, 0.02, 0.1)
    for _ in range(50):
        assert abs_old.step(DT, inp) == abs_new.step(DT, inp)
    ekf_old, ekf_new = LateralEkf(vehicle=MODEL), LateralEkf(vehicle=new)
    ekf_old.step(DT, 0.06, 1.2, 20.0, 0.02)
    ekf_old.reset()
    ekf_old.retune(new)
    for _ in range(50):
        assert ekf_old.step(DT, 0.06, 1.2, 20.0, 0.02) == ekf_new.step(DT, 0.06, 1.2, 20.0, 0.02)


def test_retune_keeps_what_the_abs_learnt_beyond_the_model():
    tracker = ABSTracker(ABSParams(), MODEL)
    tracker.reset(vartheta_hat=1.1 * tracker.vartheta_nominal, p_hat=0.9 * tracker.p_nominal)
    tracker.retune(scaled(MODEL, 1.5))
    c = scaled(MODEL, 1.5).coefficients()
    assert tracker.p_nominal == pytest.approx(1.0 / c.b2) and tracker.vartheta_nominal == pytest.approx(c.a22)
    assert tracker.p_hat / tracker.p_nominal == pytest.approx(0.9) and tracker.vartheta_hat / tracker.vartheta_nominal == pytest.approx(1.1)


def test_the_chain_retunes_the_ekf_and_the_ttc_and_a_reset_restores_the_model():
    """On by default with the ABS TTC; with a TTC that keeps its model (the BS) or switched off the chain
    has no stiffness block.  Steady cornering of a car 1.6x as stiff as the model moves the EKF's and the
    ABS's model to it; Chain.reset() goes back to the model; curves of a car whose yaw inertia alone is
    off move the models' yaw inertia alone."""
    assert "stiffness" in Chain().blocks() and "stiffness" not in Chain(ChainParams(ttc="bs")).blocks()
    assert "stiffness" not in Chain(ChainParams(stiffness=StiffnessParams(enabled=False))).blocks()
    chain = Chain()
    p0 = chain.ttc.p_nominal
    for r, a_y, delta, v in cornering(scaled(MODEL, 1.6), seconds=30.0, bank_deg=0.0):
        theta = (delta + MODEL.steer_compliance * a_y) * MODEL.steering_ratio      # the model's compliant gear
        chain.step(DT, ChainInput(r, a_y, v, theta, 0.0, kappa=r / v, mode=Mode.OFF))   # on its path
    x = chain.stiffness.factor
    assert x == pytest.approx(1.6, rel=0.03)
    assert chain.ekf.vehicle.cf == pytest.approx(MODEL.cf * x) and chain.ekf.vehicle.mass == MODEL.mass
    assert chain.ttc.p_nominal == pytest.approx(p0 / x)
    chain.reset()
    assert chain.stiffness.factor == 1.0 and chain.ekf.vehicle == MODEL and chain.ttc.p_nominal == p0
    for r, a_y, delta, v in bicycle(scaled(MODEL, 1.0, 0.6)):        # the yaw inertia alone off
        theta = (delta + MODEL.steer_compliance * a_y) * MODEL.steering_ratio
        chain.step(DT, ChainInput(r, a_y, v, theta, 0.0, kappa=r / v, mode=Mode.OFF))   # on its path
    x, y = chain.stiffness.factor, chain.stiffness.yaw_factor
    assert x == pytest.approx(1.0, abs=0.01) and y == pytest.approx(0.6, rel=0.01)
    assert chain.ekf.vehicle == scaled(MODEL, x, y) and chain.ekf.vehicle.yaw_inertia == pytest.approx(MODEL.yaw_inertia * x / y)
    assert chain.ttc.p_nominal == pytest.approx(1.0 / scaled(MODEL, x, y).coefficients().b2)


def test_the_factors_are_learned_state_and_hold_until_the_regression_has_its_own_samples():
    est = StiffnessEstimator()
    est.load_learned_state({"factor": 1.3, "yaw_factor": 0.8})
    assert est.learned_state() == {"factor": 1.3, "yaw_factor": 0.8} and est.samples == 0
    for r, a_y, delta, v in cornering(MODEL, seconds=0.9):       # < min_samples gated samples
        assert est.step(DT, r, a_y, delta, v) == 1.3
    assert est.yaw_factor == 0.8
    for r, a_y, delta, v in cornering(MODEL, seconds=40.0):
        est.step(DT, r, a_y, delta, v)
    assert est.factor == pytest.approx(1.0, abs=0.03), "then the car's own factor"
    assert est.yaw_factor == pytest.approx(1.0, abs=0.03), "and, with no transient, the same for C/Iz"
    est.load_learned_state({"factor": 9.0, "yaw_factor": 0.1})
    assert (est.factor, est.yaw_factor, est.samples) == (2.0, 0.5, 0)
    for bad in (math.nan, math.inf, 0.0, -1.0):
        for state in ({"factor": bad, "yaw_factor": 1.0}, {"factor": 1.0, "yaw_factor": bad}):
            with pytest.raises(ValueError, match="stiffness learned state must be finite factors > 0"):
                est.load_learned_state(state)
    assert (est.factor, est.yaw_factor) == (2.0, 0.5)


def stiff_chain() -> Chain:
    return Chain(ChainParams(stiffness=StiffnessParams(enabled=True)))


def test_a_saved_factor_retunes_the_chain_before_the_ttc_loads_its_state():
    """The ABS's saved p_hat and vartheta_hat are on the retuned model: a restart gets them back
    exactly, not clipped or rescaled by the nominal model's bounds."""
    chain = stiff_chain()
    chain.load_block_state("stiffness", {"factor": 0.55, "yaw_factor": 0.7})
    retuned = scaled(MODEL, 0.55, 0.7)
    assert chain.ekf.vehicle == retuned and chain.ttc.p_nominal == pytest.approx(1.0 / retuned.coefficients().b2)
    chain.ttc.reset(vartheta_hat=1.2 * chain.ttc.vartheta_nominal, p_hat=1.9 * chain.ttc.p_nominal)
    saved = export_chain(chain)
    assert list(saved["blocks"]) == ["stiffness", "ttc", "path"]
    fresh = stiff_chain()
    loaded, notes = import_chain(fresh, decode(encode(saved)))
    assert notes == [] and loaded == {"stiffness": {"factor": 0.55, "yaw_factor": 0.7}, "ttc": chain.ttc.learned_state(),
                                      "path": {"yaw_bias": 0.0}}
    assert (fresh.ttc.vartheta_hat, fresh.ttc.p_hat) == (chain.ttc.vartheta_hat, chain.ttc.p_hat)
    assert fresh.ekf.vehicle == chain.ekf.vehicle and fresh.ttc.p_nominal == chain.ttc.p_nominal
    off = Chain(ChainParams(stiffness=StiffnessParams(enabled=False)))   # off: the factor is not loaded, the TTC clips
    loaded, notes = import_chain(off, decode(encode(saved)))
    assert set(loaded) == {"ttc", "path"} and off.ttc.p_hat == off.ttc._p_hi < chain.ttc.p_hat


def test_a_reloaded_ttc_is_built_on_the_retuned_model_with_the_old_estimates():
    chain = stiff_chain()
    chain.load_block_state("stiffness", {"factor": 1.4, "yaw_factor": 1.2})
    chain.ttc.reset(vartheta_hat=0.8 * chain.ttc.vartheta_nominal, p_hat=1.1 * chain.ttc.p_nominal)
    old = chain.ttc
    new = ABSTracker(ABSParams(c1=old.params.c1 * 0.9), MODEL)
    chain.replace_block("ttc", new)
    assert chain.ttc is new and new.p_nominal == old.p_nominal and new.vartheta_nominal == old.vartheta_nominal
    assert (new.p_hat, new.vartheta_hat) == (old.p_hat, old.vartheta_hat)
    inp = TTCInput(0.05, 0.01, 0.003, 0.0, 20.0, 0.06, 0.004, 0.02, 0.1)
    twin = ABSTracker(ABSParams(c1=old.params.c1 * 0.9), scaled(MODEL, 1.4, 1.2))
    twin.load_learned_state(old.learned_state())
    assert new.step(DT, inp) == twin.step(DT, inp)


@pytest.mark.parametrize("scenario, perturbation, bound", [("ttc-ramp-0.003", "model+30", 0.85),
                                                           ("ttc-sine-0.005", "model-30", 0.55)])
def test_the_factor_takes_much_of_a_model_mismatch_at_20_m_s(scenario, perturbation, bound):
    """`lateral-can compare` at 20 m/s, ABS + VG SMC: lateral RMS with the factor against without it,
    0.0039 / 0.0097 m and 0.0081 / 0.0296 m (0.40 / 0.27; nominal 0.0032 and 0.0057 m; measured)."""
    off = ["stiffness.enabled=false"]
    assert _rms(scenario, 20.0, perturbation) <= bound * _rms(scenario, 20.0, perturbation, off)


def test_a_curves_entry_teaches_the_factor_at_30_m_s():
    """ttc-ramp-0.003 at 30 m/s, ABS + VG SMC, the model 30 % off (`model+30`): the 4 s ramp into the
    curve has r' = 0.0225 rad/s^2, which the yaw term lets into the cornering fit and the transient fit
    takes, so the factors move on the ramp: lateral RMS 0.018 m (0.046 m with the transient fit off).
    Kept to quasi-steady samples (max_yaw_accel 0.02 rad/s^2, the gate before the yaw term; no transient
    fit) it learns only in the curve: 0.074 m; without the factor 0.086 m (nominal 0.0045; measured).
    The case the curvature estimate's rate (ttc.md section 15) does worst: the model's loop gain is
    1.86x its design and the limiter's jerk bound clips most ticks."""
    default = _rms("ttc-ramp-0.003", 30.0, "model+30")
    assert default <= 0.5 * _rms("ttc-ramp-0.003", 30.0, "model+30", ["stiffness.min_yaw_accel=inf"])
    assert default <= 0.3 * _rms("ttc-ramp-0.003", 30.0, "model+30", ["stiffness.max_yaw_accel=0.02"])


@pytest.mark.parametrize("scenario", ["ttc-ramp-0.003", "ttc-sine-0.005"])
def test_at_10_m_s_the_transient_fit_takes_the_loop_gain_the_curves_cannot(scenario):
    """At 10 m/s the curves' 0.3-0.5 m/s^2 give the cornering fit no sample, and with the model 30 %
    off (`model+30`: the loop gain 1.86x the design's) the cascade cycles at 1.8 Hz, 9 deg of steering
    wheel RMS, held by the limiter's jerk bound (unbounded it diverges).  The transient fit reads the
    car's C/Iz from that motion: lateral RMS 0.0020 / 0.0022 m against 0.0051 / 0.0069 m with it off,
    nominal 0.0020 m (measured)."""
    nominal = _rms(scenario, 10.0, "nominal")
    assert _rms(scenario, 10.0, "model+30") <= 1.5 * nominal
    assert _rms(scenario, 10.0, "model+30", ["stiffness.min_yaw_accel=inf"]) >= 2.0 * nominal


def test_a_long_held_curve_leaves_the_factor_of_the_nominal_car_at_one():
    """Two minutes in ttc-ramp-0.003's curve at 30 m/s on the nominal car: one a_y, which does not
    tell K_us from the offsets.  Without the yaw term the estimate wandered along that line with a
    short memory (forgetting 0.998, about 5 s: the factor ended 0.956; with a_y and an offset only,
    0.75 after 80 s); with it the factor ends 0.980 with the default's 100 s and with 0.998 alike
    (measured)."""
    assert StiffnessParams().forgetting == 0.9999
    assert _factor("ttc-ramp-0.003", 30.0, 120.0) == pytest.approx(1.0, abs=0.025)
    assert _factor("ttc-ramp-0.003", 30.0, 120.0, ["stiffness.forgetting=0.998"]) == pytest.approx(1.0, abs=0.025)


def test_alternating_curves_too_gentle_to_tell_the_gears_offset_from_understeer_leave_the_factor():
    """A minute of ttc-sine-0.005 at 10 m/s on the nominal car: its 0.5 m/s^2 peaks only just pass the
    gate, so the samples sit at one |a_y| each side and the gear's load-side offset (backlash and
    friction, changing sign with a_y) cannot be told from understeer.  K_us_hat's standard error stays
    above 5 % of it and the cornering fit leaves the factor at 1 (the transient fit off); without the
    gate it reads 1.60 (measured).  The transient fit has settled there and moves it to 1.04 (the CAN
    samples' skew, docs/derivations/stiffness.md).  At 20 m/s the sine's a_y spreads to 2 m/s^2 and the
    factor is the car's within 3 %."""
    cornering_only = ["stiffness.min_yaw_accel=inf"]
    assert _factor("ttc-sine-0.005", 10.0, 60.0, cornering_only) == 1.0
    assert abs(_factor("ttc-sine-0.005", 10.0, 60.0, cornering_only + ["stiffness.max_std=1e6"]) - 1.0) > 0.3
    assert _factor("ttc-sine-0.005", 10.0, 60.0) == pytest.approx(1.0, abs=0.06)
    assert _factor("ttc-sine-0.005", 20.0, 60.0) == pytest.approx(1.0, abs=0.03)


def _case(scenario, speed, perturbation, sets):
    """`lateral-can compare`'s ABS + VG SMC case."""
    (case,) = build_cases([scenario], ["abs"], ["vg_smc"], [speed], [perturbation], overrides=list(sets))
    return case


def _rms(scenario, speed, perturbation, sets=()):
    return run_case(_case(scenario, speed, perturbation, sets))["lat_err_rms_m"]


def _factor(scenario, speed, seconds, sets=()):
    case = _case(scenario, speed, "nominal", sets)
    result = sim.run(dict(case.spec, duration=seconds), case.sim_config())
    return result.learned["blocks"]["stiffness"]["values"]["factor"]
