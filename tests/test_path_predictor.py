import math

import pytest

from lateral_can.estimation.path_predictor import PathPredictor, PathPredictorParams


def test_fresh_frames_pass_through():
    p = PathPredictor()
    for k in range(5):
        est = p.step(0.01, 0.1 * k, 0.01, 0.0, 0.0, 20.0, 0.0)
        assert est.valid and est.e_y == pytest.approx(0.1 * k) and est.e_psi == 0.01


def test_prediction_between_20hz_frames_matches_the_kinematics():
    """Car driving straight at 20 m/s with a 0.01 rad heading error toward a straight path:
    e_y grows at v*e_psi = 0.2 m/s; frames every 50 ms, ticks every 10 ms."""
    p = PathPredictor()
    v, e_psi0 = 20.0, 0.01
    frame_ey = 0.0
    for k in range(20):
        t = k * 0.01
        if k % 5 == 0:
            frame_ey, frame_t = v * e_psi0 * t, t
        est = p.step(0.01, frame_ey, e_psi0, 0.0, t - frame_t, v, 0.0)
        assert est.e_y == pytest.approx(v * e_psi0 * t, abs=1e-12)   # held frames would lag by up to 8 mm


def test_frame_age_is_compensated_on_arrival():
    p = PathPredictor()
    est = p.step(0.01, 0.5, 0.0, 0.002, 0.04, 20.0, 0.0)   # frame 40 ms old; path curving left
    assert est.e_psi == pytest.approx(20.0 * 0.002 * 0.04)


@pytest.mark.parametrize("age", [math.inf, math.nan, -0.01, 0.31])
def test_stale_or_bad_frames_are_invalid(age):
    p = PathPredictor(PathPredictorParams(max_age=0.3))
    assert not p.step(0.01, 0.1, 0.0, 0.0, age, 20.0, 0.0).valid
    assert not p.step(0.01, math.nan, 0.0, 0.0, 0.0, 20.0, 0.0).valid


def _frames(kappa_of, rate_of, n=40):
    """n frames at 20 Hz (age 0 on arrival), five 10 ms ticks each: the rate passed on per tick."""
    p, out = PathPredictor(), []
    for k in range(5 * n):
        t_frame = (k // 5) * 0.05
        out.append(p.step(0.01, 0.0, 0.0, kappa_of(t_frame), (k % 5) * 0.01, 20.0, 0.0, 0.0, rate_of(t_frame)).kappa_rate)
    return out


def test_a_curvature_rate_that_agrees_with_the_curvature_is_passed_on():
    """A ramp (7.5e-4 1/(m s), ttc-ramp-0.003) and a sine: from the second frame on, the frame's rate."""
    ramp = _frames(lambda t: 7.5e-4 * t, lambda t: 7.5e-4)
    assert ramp[:5] == [0.0] * 5 and ramp[5:] == [7.5e-4] * (len(ramp) - 5)
    w = 2.0 * math.pi / 10.0
    sine = _frames(lambda t: 0.01 * math.sin(w * t), lambda t: 0.01 * w * math.cos(w * t))
    assert all(r == pytest.approx(0.01 * w * math.cos(w * math.floor(k / 5) * 0.05), abs=1e-15)
               for k, r in enumerate(sine) if k >= 5)


@pytest.mark.parametrize("kappa_of, rate_of", [
    (lambda t: 0.003, lambda t: 0.032 * math.sin(977.0 * t)),     # garbage over the DBC's range, a held curve
    (lambda t: 0.003, lambda t: 7.5e-4),                          # stuck at a ramp's rate on the held curve
    (lambda t: 7.5e-4 * t, lambda t: -7.5e-4),                    # the wrong sign on the ramp
], ids=["garbage", "stuck", "sign"])
def test_a_curvature_rate_the_curvature_does_not_show_moves_the_estimate_by_little(kappa_of, rate_of):
    """Followed for 10 s, the stuck and wrong-sign rates would shift the curvature estimate by 7.5e-3
    1/m (2.5 times the curve).  Passed on: no garbage frame; each frame misses the curvature's
    change by 3.75e-5 (stuck) or 7.5e-5 (sign), inside the tolerance, so the integrated check drops
    them: 11 and 6 frames of 200 passed, 4.1e-4 and 4.5e-4 in all (measured; bound 2.5 x tolerance)."""
    out = _frames(kappa_of, rate_of, n=200)
    true_rate = [(kappa_of((k // 5 + 1) * 0.05) - kappa_of(k // 5 * 0.05)) / 0.05 for k in range(len(out))]
    shift = sum((r - q) * 0.01 for r, q in zip(out, true_rate) if r != 0.0)
    assert abs(shift) <= 2.5 * PathPredictorParams().rate_tolerance
    assert all(abs(r - q) * 0.05 <= 2e-4 + 1e-12 for r, q in zip(out, true_rate) if r != 0.0)


def test_the_rate_is_dropped_after_a_gap_until_two_frames_agree():
    p = PathPredictor()
    assert p.step(0.01, 0.0, 0.0, 0.001, 0.0, 20.0, 0.0, 0.0, 7.5e-4).kappa_rate == 0.0      # the first frame
    assert p.step(0.01, 0.0, 0.0, 0.001 + 7.5e-6, 0.0, 20.0, 0.0, 0.0, 7.5e-4).kappa_rate == 7.5e-4
    assert not p.step(0.01, 0.0, 0.0, 0.001, math.inf, 20.0, 0.0, 0.0, 7.5e-4).valid           # a gap
    assert p.step(0.01, 0.0, 0.0, 0.001, 0.0, 20.0, 0.0, 0.0, 7.5e-4).kappa_rate == 0.0
