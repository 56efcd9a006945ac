"""Speed-scheduled RLS of rho/delta (5.69-5.70) on the linear bicycle model, and its feedforward."""

import json
import math

import numpy as np
import pytest

from same import same
from lateral_can.estimation.curvature_tf import CurvatureTfParams, CurvatureTransferEstimator, bin_model
from lateral_can.models.vehicle import VehicleParams, derivatives, steady_state

CAR = VehicleParams()
T = 0.01
FREQS = (0.1, 0.23, 0.41, 0.67, 1.1, 1.7, 2.5)  # Hz, multisine road-wheel angle


def true_gain(v):
    return 1.0 / (CAR.wheelbase + CAR.understeer_gradient() * v * v)


def simulate(v, duration=20.0, amp=0.015, seed=0, h=1e-3):
    """Bicycle model at constant v, RK4 at 1 kHz, delta held over each 10 ms sample; (yaw_rate, delta) at 100 Hz."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0.0, 2.0 * math.pi, len(FREQS))
    scale = amp / math.sqrt(len(FREQS) / 2.0) / 1.5
    beta = r = 0.0
    out = []
    for k in range(int(round(duration / T))):
        d = scale * float(sum(math.sin(2.0 * math.pi * f * k * T + p) for f, p in zip(FREQS, phase)))
        out.append((r, d))
        for _ in range(int(round(T / h))):
            b1, r1 = derivatives(CAR, beta, r, v, d)
            b2, r2 = derivatives(CAR, beta + 0.5 * h * b1, r + 0.5 * h * r1, v, d)
            b3, r3 = derivatives(CAR, beta + 0.5 * h * b2, r + 0.5 * h * r2, v, d)
            b4, r4 = derivatives(CAR, beta + h * b3, r + h * r3, v, d)
            beta += h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
            r += h / 6.0 * (r1 + 2 * r2 + 2 * r3 + r4)
    return np.array(out)


@pytest.fixture(scope="module")
def runs():
    return {v: simulate(v) for v in (10.0, 20.0, 25.0, 30.0)}


def feed(est, v, data, noise=0.0, seed=1):
    yaw = data[:, 0] + np.random.default_rng(seed).normal(scale=noise, size=len(data)) if noise else data[:, 0]
    for y, d in zip(yaw, data[:, 1]):
        est.step(T, v, float(y), float(d))


@pytest.fixture(scope="module")
def noisy(runs):
    est = CurvatureTransferEstimator()
    for v in (10.0, 20.0, 30.0):
        feed(est, v, runs[v], noise=0.002, seed=int(v))  # 0.11 deg/s yaw-rate noise
    return est


@pytest.mark.parametrize("v", [10.0, 20.0, 30.0])
def test_dc_gain_and_feedforward_match_the_bicycle_model_with_noise(noisy, v):
    k = noisy.bin_index(v)
    assert noisy.trusted(k)
    assert noisy.bin_speed(k) == pytest.approx(v)
    assert noisy.dc_gain(k) == pytest.approx(true_gain(v), rel=0.02)
    kappa = 0.003
    assert noisy.steer_for(kappa, 0.0, v) == pytest.approx(steady_state(CAR.coefficients(), v, kappa).delta, rel=0.02)


def test_no_trusted_bin_near_gives_nan(noisy):
    assert math.isnan(noisy.steer_for(0.003, 0.0, 15.0))       # trusted bins at 10 and 20: gap 10 m/s > 7.5
    assert math.isnan(noisy.steer_for(0.003, 0.0, 38.0))
    assert math.isnan(CurvatureTransferEstimator().steer_for(0.003, 0.0, 20.0))


def test_without_the_prefilter_the_seed_estimator_is_biased_by_noise(runs):
    """The plain equation-error RLS with lambda = 0.98 (the seed's) misses the 30 m/s gain by far more than 2 %."""
    est = CurvatureTransferEstimator(CurvatureTfParams(prefilter_hz=0.0))
    feed(est, 30.0, runs[30.0], noise=0.002, seed=30)
    assert abs(est.dc_gain(est.bin_index(30.0)) / true_gain(30.0) - 1.0) > 0.05


def test_noise_free_model_is_exact_and_lead_matches_the_continuous_model(runs):
    est = CurvatureTransferEstimator()
    v = 20.0
    feed(est, v, runs[v])
    m = est.model(est.bin_index(v))
    assert m.stable and m.dc_gain == pytest.approx(true_gain(v), rel=1e-6)
    # continuous rho/delta = C (sI - A)^-1 B / v: tau = -G'(0)/G(0) = -(C A^-2 B)/(C A^-1 B); ZOH adds T/2
    c = CAR.coefficients()
    a = np.array([[c.a11 / v, c.a12 / v**2 - 1.0], [c.a21, c.a22 / v]])
    b = np.array([c.b1 / v, c.b2])
    cc = np.array([0.0, 1.0 / v])
    ai = np.linalg.inv(a)
    tau_c = -(cc @ ai @ ai @ b) / (cc @ ai @ b)
    assert m.tau_ff == pytest.approx(tau_c + T / 2.0, abs=2e-4)
    kappa, rate = 0.002, 0.001
    assert est.steer_for(kappa, rate, v) == pytest.approx((kappa + m.tau_ff * rate) / m.dc_gain, rel=1e-6)


def test_interpolation_is_linear_in_v_squared(runs):
    est = CurvatureTransferEstimator()
    for v in (20.0, 25.0):
        feed(est, v, runs[v])
    for v in (21.0, 22.5, 24.0):
        assert est.steer_for(0.002, 0.0, v) == pytest.approx(steady_state(CAR.coefficients(), v, 0.002).delta, rel=1e-4)


def test_bad_samples_are_refused_and_do_not_touch_the_table(runs):
    est = CurvatureTransferEstimator()
    feed(est, 20.0, runs[20.0][:1000])
    before = est.to_dict()
    for bad in [(T, 20.0, math.nan, 0.01), (T, 20.0, 0.01, math.inf), (T, math.nan, 0.01, 0.01), (0.0, 20.0, 0.01, 0.01),
                (T, 0.0, 0.01, 0.01), (-T, 20.0, 0.01, 0.01), (3 * T, 20.0, 0.01, 0.01)]:
        res = est.step(*bad)
        assert not res.valid and res.bin == -1
    assert same(est.to_dict(), before)
    feed(est, 20.0, runs[20.0][1000:])
    assert est.dc_gain(est.bin_index(20.0)) == pytest.approx(true_gain(20.0), rel=1e-3)


def test_small_inputs_and_out_of_range_speeds_do_not_update(runs):
    est = CurvatureTransferEstimator()
    feed(est, 20.0, runs[20.0])
    for _ in range(100):                                          # let the prefilter forget the sweep
        est.step(T, 20.0, 0.0, 0.0005)
    before = est.to_dict()
    for _ in range(200):
        assert est.step(T, 20.0, 0.0, 0.0005).bin == -1          # straight driving: |delta| < min_input
    for _ in range(200):
        assert est.step(T, 45.0, 0.05, 0.01).bin == -1           # above the table
    assert same(est.to_dict()["bins"], before["bins"])


def test_table_export_import_round_trip(noisy):
    data = json.loads(json.dumps(noisy.to_dict()))
    other = CurvatureTransferEstimator()
    other.load_dict(data)
    for v in (10.0, 20.0, 30.0):
        assert other.steer_for(0.003, 0.0005, v) == noisy.steer_for(0.003, 0.0005, v)
    with pytest.raises(ValueError, match="speed bins"):
        CurvatureTransferEstimator(CurvatureTfParams(speed_edges=(5.0, 10.0, 20.0))).load_dict(data)
    with pytest.raises(ValueError, match="scales"):
        CurvatureTransferEstimator(CurvatureTfParams(bias=True)).load_dict(data)


def test_bias_option_uses_five_regressors_and_ignores_the_offset(runs):
    est = CurvatureTransferEstimator(CurvatureTfParams(bias=True))
    offset = 0.004  # rad/s yaw-rate sensor offset
    data = runs[20.0].copy()
    data[:, 0] += offset
    feed(est, 20.0, data)
    k = est.bin_index(20.0)
    m = est.model(k)
    assert len(est.to_dict()["bins"][k]["theta"]) == 5
    assert m.dc_gain == pytest.approx(true_gain(20.0), rel=1e-3)
    assert m.offset / (1.0 + m.a1 + m.a2) == pytest.approx(offset / 20.0, rel=1e-3)


def test_bin_model_stability_and_zero():
    m = bin_model((-1.5, 0.56, 1.0, 0.5), 0.01)                   # poles 0.7, 0.8; zero -0.5
    assert m.stable and m.dc_gain == pytest.approx(1.5 / 0.06)
    assert m.tau_ff == pytest.approx(0.01 * ((2.0 - 1.5) / 0.06 - 1.0 / 1.5))
    assert not bin_model((-2.1, 1.1, 1.0, 0.5), 0.01).stable     # pole outside
    assert math.isnan(bin_model((-1.5, 0.56, 0.5, 1.0), 0.01).tau_ff)   # zero -2 outside: no dynamic correction


@pytest.mark.parametrize(
    "kwargs, field",
    [(dict(speed_edges=(5.0,)), "speed_edges"), (dict(speed_edges=(10.0, 5.0)), "speed_edges"),
     (dict(forgetting=0.0), "forgetting"), (dict(sample_time=0.0), "sample_time"), (dict(min_samples=0), "min_samples"),
     (dict(prefilter_hz=60.0), "prefilter_hz"), (dict(min_input=-1.0), "min_input")],
)
def test_params_are_validated(kwargs, field):
    with pytest.raises(ValueError, match=f"curvature_tf.{field}"):
        CurvatureTfParams(**kwargs)
