"""Generic RLS (3.3-3.7): convergence, forgetting, covariance bound, refusal of bad samples."""

import math

import numpy as np
import pytest

from lateral_can.estimation.rls import RecursiveLeastSquares, RlsParams


def _data(n, count, seed=0):
    rng = np.random.default_rng(seed)
    alpha = rng.normal(size=n)
    phis = rng.normal(size=(count, n))
    return alpha, phis, phis @ alpha


def test_noise_free_data_is_recovered_exactly():
    alpha, phis, ys = _data(3, 200)
    r = RecursiveLeastSquares(RlsParams(3, initial_covariance=1e6))
    for phi, y in zip(phis, ys):
        assert r.step(tuple(phi), float(y)).valid
    assert np.max(np.abs(np.array(r.theta) - alpha)) < 1e-8
    assert r.count == 200
    assert [r.variance(i) for i in range(3)] == [r.covariance[i][i] for i in range(3)]
    assert [r.estimate(i) for i in range(3)] == list(r.theta)


def test_matches_batch_least_squares_with_noise():
    alpha, phis, ys = _data(4, 500, seed=1)
    ys = ys + np.random.default_rng(2).normal(scale=0.1, size=ys.size)
    p0 = 1e8
    r = RecursiveLeastSquares(RlsParams(4, initial_covariance=p0))
    for phi, y in zip(phis, ys):
        r.step(tuple(phi), float(y))
    batch = np.linalg.solve(phis.T @ phis + np.eye(4) / p0, phis.T @ ys)
    assert np.max(np.abs(np.array(r.theta) - batch)) < 1e-7


def test_a_priori_error_uses_the_current_regressor():
    r = RecursiveLeastSquares(RlsParams(2, initial=(1.0, 2.0)))
    res = r.step((3.0, -1.0), 5.0)
    assert res.error == pytest.approx(5.0 - (1.0 * 3.0 - 2.0 * 1.0))


def test_forgetting_tracks_a_parameter_jump_and_no_forgetting_lags():
    rng = np.random.default_rng(3)
    fast = RecursiveLeastSquares(RlsParams(2, forgetting=0.95))
    slow = RecursiveLeastSquares(RlsParams(2, forgetting=1.0))
    for k in range(600):
        alpha = (1.0, -1.0) if k < 300 else (2.0, 0.5)
        phi = tuple(rng.normal(size=2))
        y = alpha[0] * phi[0] + alpha[1] * phi[1]
        fast.step(phi, y)
        slow.step(phi, y)
    assert max(abs(a - b) for a, b in zip(fast.theta, (2.0, 0.5))) < 1e-6
    assert max(abs(a - b) for a, b in zip(slow.theta, (2.0, 0.5))) > 0.2


def test_covariance_is_bounded_without_excitation_and_estimate_is_kept():
    r = RecursiveLeastSquares(RlsParams(3, forgetting=0.9, initial_covariance=10.0, max_trace_factor=5.0))
    alpha, phis, ys = _data(3, 100, seed=4)
    for phi, y in zip(phis, ys):
        r.step(tuple(phi), float(y))
    theta = r.theta
    bounded = []
    for _ in range(500):
        res = r.step((0.0, 0.0, 0.0), 0.0)
        bounded.append(res.bounded)
        assert res.trace <= 5.0 * 3 * 10.0 * (1 + 1e-12)
    assert any(bounded)
    assert r.theta == theta
    p = np.array(r.covariance)
    assert np.array_equal(p, p.T)
    assert np.all(np.linalg.eigvalsh(p) > 0.0)
    # and it still learns afterwards
    for phi, y in zip(phis, ys):
        r.step(tuple(phi), float(y))
    assert np.max(np.abs(np.array(r.theta) - alpha)) < 1e-6


def test_covariance_stays_exactly_symmetric():
    r = RecursiveLeastSquares(RlsParams(5, forgetting=0.97))
    _, phis, ys = _data(5, 300, seed=5)
    for phi, y in zip(phis, ys):
        r.step(tuple(phi), float(y))
    p = np.array(r.covariance)
    assert np.array_equal(p, p.T)


@pytest.mark.parametrize(
    "phi, y",
    [((math.nan, 1.0), 1.0), ((1.0, math.inf), 1.0), ((1.0, 2.0), math.nan), ((1.0, 2.0), -math.inf), ((1.0,), 1.0),
     ((1e200, 1e200), 1.0)],
)
def test_bad_samples_are_refused_and_state_untouched(phi, y):
    r = RecursiveLeastSquares(RlsParams(2, forgetting=0.98))
    r.step((1.0, 0.5), 2.0)
    before = (r.theta, r.covariance, r.count)
    res = r.step(phi, y)
    assert not res.valid and math.isnan(res.error)
    assert (r.theta, r.covariance, r.count) == before


def test_load_round_trip_and_validation():
    r = RecursiveLeastSquares(RlsParams(2))
    r.step((1.0, 2.0), 3.0)
    s = RecursiveLeastSquares(RlsParams(2))
    s.load(r.theta, r.covariance, r.count)
    assert (s.theta, s.covariance, s.count) == (r.theta, r.covariance, r.count)
    with pytest.raises(ValueError):
        s.load((1.0,), r.covariance)
    with pytest.raises(ValueError):
        s.load(r.theta, ((-1.0, 0.0), (0.0, 1.0)))


@pytest.mark.parametrize(
    "kwargs, field",
    [(dict(n=0), "rls.n"), (dict(n=2, forgetting=0.0), "rls.forgetting"), (dict(n=2, forgetting=1.01), "rls.forgetting"),
     (dict(n=2, initial_covariance=-1.0), "rls.initial_covariance"), (dict(n=2, max_trace_factor=0.5), "rls.max_trace_factor"),
     (dict(n=2, initial=(1.0,)), "rls.initial")],
)
def test_params_are_validated(kwargs, field):
    with pytest.raises(ValueError, match=field):
        RlsParams(**kwargs)
