import dataclasses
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


LEARNING = PathPredictorParams(yaw_bias_max=0.035)       # the offset learnt (the default bound, spelt out)


def _drive(b, seconds, v=20.0, kappa_of=lambda t: 0.003, heading_noise=0.0, heading_of=lambda t: -0.002,
           params=LEARNING, seed=0):
    """A car on the path's curve (yaw rate v*kappa, held 10 ms samples as a gyro gives them), the gyro
    reading b high, camera frames at 20 Hz with the heading `heading_of` (plus noise); b_hat per second."""
    import numpy as np
    rng = np.random.default_rng(seed)
    p, out = PathPredictor(params), []
    for k in range(int(round(seconds * 100))):
        t = k * 0.01
        t_frame = (k // 5) * 0.05
        if k % 5 == 0:
            frame = heading_of(t_frame) + heading_noise * rng.standard_normal(), kappa_of(t_frame)
        p.observe(0.01, 0.0, frame[0], frame[1], (k % 5) * 0.01, v, v * kappa_of(t) + b)
        if k % 100 == 99:
            out.append(p.yaw_bias)
    return p, out


def test_the_gyro_offset_is_learnt_from_the_camera_heading():
    """A gyro 0.5 deg/s high (the robustness sweep's bias-yaw), the camera's heading noise of
    hil/sensors.py (5e-4 rad): b_hat grows from 0 as the prior fades (75 % at 1 s) and is within 4 %
    of b from 4 s on (measured on noise seeds 0-2: 0.0058-0.0065 at 1 s, within 2.4 % from 4 s on;
    b = 0.00873).  With no offset it stays within 3.5e-4 in the first seconds, 1.1e-4 from 5 s on
    (the two frames' 7e-4 rad of noise over the seconds of frames)."""
    b = math.radians(0.5)
    _, per_second = _drive(b, 20.0, heading_noise=5e-4)
    assert 0.6 * b <= per_second[0] <= 0.85 * b
    assert all(abs(x - b) <= 0.04 * b for x in per_second[3:])
    _, none = _drive(0.0, 20.0, heading_noise=5e-4)
    assert all(abs(x) <= 4e-4 for x in none) and all(abs(x) <= 2e-4 for x in none[4:])


def test_a_changing_curve_is_not_taken_for_an_offset():
    """A ramp of the curvature (7.5e-4 1/(m s) at 30 m/s, ttc-ramp-0.003's): the frames hold kappa, so
    the raw prediction under-turns by v*dkappa*dt/2 a frame, 5.6e-4 rad/s in all; taken off, b_hat
    stays below 1.5e-4 (measured 1.1e-4: the ticks' own rectangle rule)."""
    _, per_second = _drive(0.0, 4.0, v=30.0, kappa_of=lambda t: 7.5e-4 * t)
    assert all(abs(x) <= 1.5e-4 for x in per_second)


def test_a_jump_of_the_camera_heading_teaches_nothing():
    """The camera's heading jumps by 0.01 rad at 10 s (a re-detection): beyond the gate the frame is
    not used (b_hat as without the jump); with the gate opened it reads as 0.01 rad / 11 s of offset."""
    b = math.radians(0.5)
    jump = lambda t: -0.002 + (0.01 if t >= 10.0 else 0.0)  # noqa: E731
    _, clean = _drive(b, 12.0)
    _, gated = _drive(b, 12.0, heading_of=jump)
    _, opened = _drive(b, 12.0, heading_of=jump, params=dataclasses.replace(LEARNING, yaw_bias_gate=1.0))
    assert abs(gated[-1] - clean[-1]) <= 1e-5
    assert opened[-1] - clean[-1] >= 0.5 * 0.01 / 11.0


def test_the_offset_learns_in_observe_and_bad_input_forgets_the_frame():
    """step() predicts and learns nothing; observe() learns; a NaN or a stale frame in observe()
    neither raises nor moves b_hat, and the frame after it starts a new interval."""
    b = math.radians(0.5)
    stepped, observed = PathPredictor(LEARNING), PathPredictor(LEARNING)
    for k in range(300):
        args = (0.01, 0.0, -0.002, 0.003, (k % 5) * 0.01, 20.0, 20.0 * 0.003 + b)
        stepped.step(*args)
        observed.observe(*args)
    assert stepped.yaw_bias == 0.0 and observed.yaw_bias > 0.5 * b
    learnt = observed.yaw_bias
    for bad in ((0.01, math.nan, -0.002, 0.003, 0.0, 20.0, 0.06), (0.01, 0.0, -0.002, 0.003, 1.0, 20.0, 0.06),
                (0.01, 0.0, -0.002, 0.003, 0.0, 20.0, math.inf), (0.0, 0.0, -0.002, 0.003, 0.0, 20.0, 0.06)):
        observed.observe(*bad)
        assert observed.yaw_bias == learnt
    observed.observe(0.01, 0.0, 0.05, 0.003, 0.0, 20.0, 20.0 * 0.003 + b)   # the first frame after: no interval
    assert observed.yaw_bias == learnt


def test_the_gyro_offset_is_learned_state():
    """Saved and loaded it is the same, weighs a full memory (1 s of frames agreeing with it moves it by
    under 2 %), is clipped to yaw_bias_max, and a bad value is refused; reset forgets it.  With
    yaw_bias_max = 0 nothing is learnt; the default learns."""
    b = math.radians(0.5)
    p, _ = _drive(b, 10.0)
    state = p.learned_state()
    q = PathPredictor(LEARNING)
    q.load_learned_state(state)
    assert q.yaw_bias == state["yaw_bias"] == p.yaw_bias
    for k in range(100):           # 1 s of frames agreeing with the loaded offset's correction
        q.observe(0.01, 0.0, -0.002, 0.003, (k % 5) * 0.01, 20.0, 20.0 * 0.003 + b)
    assert q.yaw_bias == pytest.approx(state["yaw_bias"], rel=0.02)
    q.load_learned_state({"yaw_bias": 1.0})
    assert q.yaw_bias == LEARNING.yaw_bias_max
    with pytest.raises(ValueError):
        q.load_learned_state({"yaw_bias": math.nan})
    q.reset()
    assert q.yaw_bias == 0.0
    off, default = PathPredictor(PathPredictorParams(yaw_bias_max=0.0)), PathPredictor()
    for k in range(500):
        for predictor in (off, default):
            predictor.observe(0.01, 0.0, -0.002, 0.003, (k % 5) * 0.01, 20.0, 20.0 * 0.003 + b)
    assert off.yaw_bias == 0.0
    assert default.yaw_bias == pytest.approx(b, rel=0.05)
