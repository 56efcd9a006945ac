"""EKF lateral-state and road-bank observer (seed 2.2.1): simulated drives with noisy sensors."""

import copy
import math
import timeit
from dataclasses import replace

import numpy as np
import pytest

from lateral_can.config import load_config
from lateral_can.estimation.ekf import EkfOutput, EkfParams, LateralEkf
from lateral_can.models import vehicle as veh
from lateral_can.models.vehicle import VehicleParams

CAR = VehicleParams()
C = CAR.coefficients()
DEG = math.pi / 180.0
SIM_DT = 0.001   # truth integration step (RK4)
EKF_DT = 0.01    # observer rate
DECIM = 10


def blend(t, t0, t1, a, b):
    """Smooth (cosine) transition from a to b over [t0, t1]."""
    if t <= t0:
        return a
    if t >= t1:
        return b
    return a + (b - a) * 0.5 * (1.0 - math.cos(math.pi * (t - t0) / (t1 - t0)))


def blend_rate(t, t0, t1, a, b):
    if t <= t0 or t >= t1:
        return 0.0
    return (b - a) * 0.5 * math.pi / (t1 - t0) * math.sin(math.pi * (t - t0) / (t1 - t0))


def steer_for(v, kappa, fb):
    """Road-wheel angle that holds yaw rate v*kappa in steady state with bank force fb (2.12, 2.10)."""
    r = v * kappa
    # [a11/v  b1/v] [beta ]   [-(a12/v^2 - 1) r - fb/(m v)]
    # [a21    b2  ] [delta] = [-a22/v r                   ]
    m11, m12, m21, m22 = C.a11 / v, C.b1 / v, C.a21, C.b2
    y1 = -(C.a12 / v**2 - 1.0) * r - fb / (CAR.mass * v)
    y2 = -C.a22 / v * r
    det = m11 * m22 - m12 * m21
    return (m11 * y2 - m21 * y1) / det


class Profile:
    """Piecewise road: list of (t_start, bank_rad, kappa, speed) targets, blended over `ramp` s."""

    def __init__(self, sections, ramp=1.0):
        self.sections = sections
        self.ramp = ramp

    def _seg(self, t, k):
        idx = 0
        for i, s in enumerate(self.sections):
            if t >= s[0]:
                idx = i
        t0 = self.sections[idx][0]
        prev = self.sections[idx - 1][k] if idx > 0 else self.sections[0][k]
        return t0, prev, self.sections[idx][k]

    def at(self, t):
        out = []
        for k in (1, 2, 3):
            t0, a, b = self._seg(t, k)
            out.append(blend(t, t0, t0 + self.ramp, a, b))
        t0, a, b = self._seg(t, 3)
        out.append(blend_rate(t, t0, t0 + self.ramp, a, b))
        return out  # bank, kappa, v, v_dot


def simulate(profile, t_end, seed=1, beta0=None):
    """Truth at 1 kHz (RK4) and 100 Hz noisy sensors. Returns dict of arrays at the EKF rate."""
    rng = np.random.default_rng(seed)
    bank, kappa, v, _ = profile.at(0.0)
    fb = veh.bank_force(CAR, bank)
    delta = steer_for(v, kappa, fb)
    # start in the steady state of the first section
    a = np.array([[C.a11 / v, C.b1 / v], [C.a21, C.b2]])
    rhs = np.array([-(C.a12 / v**2 - 1.0) * v * kappa - fb / (CAR.mass * v), -C.a22 / v * v * kappa])
    beta = float(np.linalg.solve(a, rhs)[0])
    r = v * kappa

    def deriv(t, beta, r):
        bank, kappa, v, vd = profile.at(t)
        fb = veh.bank_force(CAR, bank)
        d = steer_for(v, kappa, fb)
        return veh.derivatives(CAR, beta, r, v, d, bank_force=fb, v_dot=vd)

    n = int(round(t_end / EKF_DT))
    rec = {k: np.empty(n) for k in ("t", "beta", "r", "v", "bank", "fb", "delta", "ay",
                                     "m_r", "m_ay", "m_v", "m_delta")}
    t = 0.0
    for i in range(n):
        bank, kappa, v, _ = profile.at(t)
        fb = veh.bank_force(CAR, bank)
        delta = steer_for(v, kappa, fb)
        ay = veh.measured_lateral_accel(CAR, beta, r, v, delta)
        sw = delta * CAR.steering_ratio
        sw_q = round(sw / (0.1 * DEG)) * (0.1 * DEG)
        rec["t"][i], rec["beta"][i], rec["r"][i], rec["v"][i] = t, beta, r, v
        rec["bank"][i], rec["fb"][i], rec["delta"][i], rec["ay"][i] = bank, fb, delta, ay
        rec["m_r"][i] = r + 0.005 * rng.standard_normal()
        rec["m_ay"][i] = ay + 0.05 * rng.standard_normal()
        rec["m_v"][i] = v + 0.05 * rng.standard_normal()
        rec["m_delta"][i] = sw_q / CAR.steering_ratio
        for _ in range(DECIM):
            k1 = deriv(t, beta, r)
            k2 = deriv(t + SIM_DT / 2, beta + SIM_DT / 2 * k1[0], r + SIM_DT / 2 * k1[1])
            k3 = deriv(t + SIM_DT / 2, beta + SIM_DT / 2 * k2[0], r + SIM_DT / 2 * k2[1])
            k4 = deriv(t + SIM_DT, beta + SIM_DT * k3[0], r + SIM_DT * k3[1])
            beta += SIM_DT / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            r += SIM_DT / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            t += SIM_DT
    return rec


def run_ekf(ekf, rec, every=1):
    """Feed the recorded sensors (every `every`-th sample, dt = every*EKF_DT)."""
    dt = every * EKF_DT
    cols = [rec[k][::every].tolist() for k in ("m_r", "m_ay", "m_v", "m_delta")]
    return [ekf.step(dt, r, ay, v, d) for r, ay, v, d in zip(*cols)]


def bank_error_deg(out, rec, t_from, t_to, every=1):
    """Max |theta_hat - theta| over [t_from, t_to), in degrees."""
    t = rec["t"][::every]
    th = np.array([o.bank_angle for o in out])
    m = (t >= t_from) & (t < t_to)
    assert m.any()
    return float(np.max(np.abs(th[m] - rec["bank"][::every][m]))) / DEG


# ---------------------------------------------------------------- scenarios

DRIVE = Profile([(0.0, 0.0, 0.0, 22.0),                 # flat approach
                 (1.0, 13 * DEG, 1 / 150, 22.0),        # section 1: left curve on a 13 deg bank
                 (11.0, 1 * DEG, 0.0, 25.0),            # short straight, little bank, speeding up
                 (17.0, 19 * DEG, 1 / 100, 20.0)])      # section 3: tighter curve on a 19 deg bank
DRIVE_SECTIONS = [(1.0, 11.0, 13), (11.0, 17.0, 1), (17.0, 27.0, 19)]
LANES = {
    "lane6_38deg_40mps": Profile([(0.0, 38 * DEG, 0.0044, 40.0)]),   # seed's test-track lane 6 (90 mph)
    "flat_lane_9mps": Profile([(0.0, 0.0, 1 / 30, 9.0)]),            # lane 1 at 20 mph, tight curve
}


@pytest.fixture(scope="module")
def drive():
    return simulate(DRIVE, 27.0, seed=1)


@pytest.fixture(scope="module")
def drive_out(drive):
    return run_ekf(LateralEkf(vehicle=CAR), drive)


@pytest.fixture(scope="module", params=sorted(LANES))
def lane(request):
    return request.param, simulate(LANES[request.param], 8.0, seed=2)


# ---------------------------------------------------------------- acceptance


@pytest.mark.parametrize("t0,t1,bank_deg", DRIVE_SECTIONS)
def test_banked_curve_drive_bank_within_1deg_after_3s(drive, drive_out, t0, t1, bank_deg):
    assert abs(drive["bank"][(drive["t"] >= t0 + 3)][0] / DEG - bank_deg) < 1e-9
    err = bank_error_deg(drive_out, drive, t0 + 3.0, t1)
    assert err <= 1.0, f"section {bank_deg} deg: bank error {err:.3f} deg"


def test_banked_curve_drive_side_slip_rms_below_0p2deg(drive, drive_out):
    beta = np.array([o.beta for o in drive_out])
    rms = float(np.sqrt(np.mean((beta - drive["beta"]) ** 2))) / DEG
    assert rms <= 0.2
    assert np.ptp(drive["beta"]) / DEG > 0.5  # the side slip actually moves in this drive
    assert all(o.valid and not o.diverged for o in drive_out)


def test_test_track_lanes_bank_within_1deg_after_3s(lane):
    name, rec = lane
    out = run_ekf(LateralEkf(vehicle=CAR), rec)
    assert bank_error_deg(out, rec, 3.0, 8.0) <= 1.0, name


@pytest.mark.parametrize("bank_deg", [8.0, -8.0])
def test_bank_sign_iso(bank_deg):
    """F_b > 0 (road lower on the left) must give a positive estimate, on a straight road."""
    rec = simulate(Profile([(0.0, bank_deg * DEG, 0.0, 20.0)]), 4.0, seed=3)
    assert math.copysign(1.0, rec["delta"][0]) == -math.copysign(1.0, bank_deg)  # steering against the slope
    out = run_ekf(LateralEkf(vehicle=CAR), rec)
    assert math.copysign(1.0, out[-1].bank_force) == math.copysign(1.0, bank_deg)
    assert bank_error_deg(out, rec, 3.0, 4.0) <= 1.0


def test_seed_tuning_is_kept_but_misses_the_bank():
    """EkfParams.seed() holds the seed's numbers; its Q_beta = 0.01 rad^2 per step swamps the bank's
    signature F_b/(m v)*dt in beta (about 1e-3 rad per step), so the bank is not recovered."""
    s = EkfParams.seed()
    assert s.q == (0.01, 0.001, 0.001, 1e5) and (s.r_yaw_rate, s.r_lat_accel) == (1.0, 100.0)
    assert s.p0 == (1.0, 1.0, 1.0, 1.0)
    rec = simulate(LANES["lane6_38deg_40mps"], 8.0, seed=2)
    assert bank_error_deg(run_ekf(LateralEkf(s, CAR), rec), rec, 3.0, 8.0) > 20.0


# ---------------------------------------------------------------- filter properties


def test_covariance_stays_symmetric_positive_and_settles(drive):
    ekf = LateralEkf(vehicle=CAR)
    var_fb = []
    for r, ay, v, d in zip(drive["m_r"], drive["m_ay"], drive["m_v"], drive["m_delta"]):
        o = ekf.step(EKF_DT, float(r), float(ay), float(v), float(d))
        p = np.array(ekf.covariance)
        assert np.array_equal(p, p.T)
        assert np.linalg.eigvalsh(p / np.sqrt(np.outer(np.diag(p), np.diag(p)))).min() > 0.0
        var_fb.append(o.bank_force_var)
    std = np.sqrt(np.array(var_fb))
    std_deg = std / (CAR.mass * veh.G) / DEG
    assert std_deg[0] > 5.0 and std_deg[-1] < 1.5       # from p0 = (2000 N)^2 down to about a degree
    assert np.ptp(std_deg[-500:]) < 0.05                 # stationary
    # R is larger than the simulated sensor noise, so on a settled bank P is conservative: the error
    # stays inside 3 sigma.  (During a bank transition the random-walk model lags; not checked.)
    err = np.abs(np.array([o.bank_force for o in run_ekf(LateralEkf(vehicle=CAR), drive)]) - drive["fb"])
    settled = np.zeros(len(err), bool)
    for t0, t1, _ in DRIVE_SECTIONS:
        settled |= (drive["t"] >= t0 + 3.0) & (drive["t"] < t1)
    assert np.all(err[settled] < 3.0 * std[settled])


def test_nis_is_consistent_and_flags_a_sensor_fault(drive, drive_out):
    nis_r = np.array([o.nis_yaw_rate for o in drive_out[100:]])
    nis_a = np.array([o.nis_lat_accel for o in drive_out[100:]])
    # R is larger than the simulated noise (robustness margin), so E[NIS] < 1 but clearly > 0.
    assert 0.1 < nis_r.mean() < 1.0 and 0.02 < nis_a.mean() < 1.0
    ekf = LateralEkf(vehicle=CAR)
    cols = [drive[k][:600].tolist() for k in ("m_r", "m_ay", "m_v", "m_delta")]
    for r, ay, v, d in zip(*cols):
        ekf.step(EKF_DT, r, ay, v, d)
    o = ekf.step(EKF_DT, cols[0][-1] + 0.2, cols[1][-1], cols[2][-1], cols[3][-1])  # 0.2 rad/s yaw glitch
    assert o.valid and o.nis_yaw_rate > 100.0


def test_determinism_bit_identical(drive):
    a = run_ekf(LateralEkf(vehicle=CAR), drive)
    b = run_ekf(LateralEkf(vehicle=CAR), drive)
    assert a == b and all(type(o) is EkfOutput for o in a[:3])
    e = LateralEkf(vehicle=CAR)
    run_ekf(e, drive)
    e.reset()
    assert run_ekf(e, drive) == a


def _finite(o):
    return all(math.isfinite(x) for x in (o.beta, o.yaw_rate, o.v, o.bank_force, o.bank_angle,
                                          o.nis_yaw_rate, o.nis_lat_accel, o.bank_force_var, o.beta_var))


BAD = [(nan_dt, None) for nan_dt in (math.nan, math.inf, 0.0, -0.01)] + [
    (EKF_DT, (i, x)) for i in range(4) for x in (math.nan, math.inf, -math.inf)]


@pytest.mark.parametrize("dt,bad", BAD)
def test_bad_input_is_invalid_holds_state_and_recovers(drive, dt, bad):
    ekf = LateralEkf(vehicle=CAR)
    n = 800  # 8 s: inside section 1
    cols = [drive[k].tolist() for k in ("m_r", "m_ay", "m_v", "m_delta")]
    for i in range(n):
        ekf.step(EKF_DT, cols[0][i], cols[1][i], cols[2][i], cols[3][i])
    before = (ekf.beta, ekf.yaw_rate, ekf.v, ekf.bank_force, ekf.covariance)
    for i in range(n, n + 100):  # one second of bad data
        args = [cols[0][i], cols[1][i], cols[2][i], cols[3][i]]
        if bad is not None:
            args[bad[0]] = bad[1]
        o = ekf.step(dt, *args)
        assert not o.valid and not o.diverged and _finite(o)
    assert (ekf.beta, ekf.yaw_rate, ekf.v, ekf.bank_force, ekf.covariance) == before
    out = [ekf.step(EKF_DT, cols[0][i], cols[1][i], cols[2][i], cols[3][i]) for i in range(n + 100, 1700)]
    assert all(o.valid for o in out)
    assert bank_error_deg(out, {"t": drive["t"][n + 100:1700], "bank": drive["bank"][n + 100:1700]}, 10.0, 11.0) <= 1.0
    # ... and into section 3 as in the clean run
    out = run_ekf(ekf, {k: v[1700:] for k, v in drive.items()})
    assert bank_error_deg(out, {k: v[1700:] for k, v in drive.items()}, 20.0, 27.0) <= 1.0


def test_zero_and_low_speed_hold_beta_and_bank_then_resume():
    """Slow down on a 10 deg bank from 12 m/s to a crawl and back: below min_speed the filter holds.

    The wheel-speed signal reads 0 while crawling below 2 m/s (as real wheel-speed sensors do)."""
    prof = Profile([(0.0, 10 * DEG, 0.0, 12.0), (4.0, 10 * DEG, 0.0, 1.5), (7.0, 10 * DEG, 0.0, 12.0)], ramp=2.0)
    rec = simulate(prof, 14.0, seed=4)
    rec["m_v"][rec["v"] < 2.0] = 0.0
    out = run_ekf(LateralEkf(vehicle=CAR), rec)
    low = rec["m_v"] < 3.0
    assert low.any() and (rec["m_v"] == 0.0).any()
    assert all(not o.valid and _finite(o) for o, lo in zip(out, low) if lo)
    assert all(o.valid for o, lo in zip(out, low) if not lo)
    first = int(np.argmax(low))
    held = [o for o, lo in zip(out, low) if lo]
    assert len({(o.beta, o.bank_force) for o in held}) == 1  # beta and F_b held ...
    assert held[0].bank_force == out[first - 1].bank_force
    assert all(o.v == v for o, v, lo in zip(out, rec["m_v"], low) if lo)  # ... v follows the sensor
    assert bank_error_deg(out, rec, 12.0, 14.0) <= 1.0


def test_covariance_blow_up_resets_and_recovers(drive):
    ekf = LateralEkf(vehicle=CAR)
    cols = [drive[k].tolist() for k in ("m_r", "m_ay", "m_v", "m_delta")]
    for i in range(500):
        ekf.step(EKF_DT, cols[0][i], cols[1][i], cols[2][i], cols[3][i])
    o = ekf.step(1e6, cols[0][500], cols[1][500], cols[2][500], cols[3][500])  # Q*dt/q_step explodes P
    assert o.diverged and not o.valid and _finite(o)
    assert (o.beta, o.bank_force) == (0.0, 0.0) and ekf.covariance == LateralEkf(vehicle=CAR).covariance
    out = [ekf.step(EKF_DT, cols[0][i], cols[1][i], cols[2][i], cols[3][i]) for i in range(501, 1100)]
    assert all(o.valid and not o.diverged for o in out)
    assert bank_error_deg(out, {"t": drive["t"][501:1100], "bank": drive["bank"][501:1100]}, 9.0, 11.0) <= 1.0


@pytest.mark.parametrize("field,value", [("q", (1.0, -1.0, 1.0, 1.0)),
                                         ("p0", (1.0, 0.0, 1.0, 1.0)), ("r_lat_accel", 0.0),
                                         ("r_speed", math.nan), ("min_speed", -1.0), ("q_step", 0.0),
                                         ("max_std", (1.0, 1.0, math.inf, 1.0))])
def test_params_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"ekf.{field}"):
        replace(EkfParams(), **{field: value})


def test_a_q_of_the_wrong_length_is_refused_naming_the_key():
    """The configuration checks the shape (a compiled EkfParams itself raises TypeError for it)."""
    with pytest.raises(ValueError, match="ekf.q"):
        load_config(overrides=["ekf.q=[1, 1, 1]"])


# ---------------------------------------------------------------- model, Jacobian, discretisation


def _state(e):
    return np.array([e.beta, e.yaw_rate, e.v, e.bank_force])


def _one_step(ekf, x, dt, delta):
    e = copy.deepcopy(ekf)
    e.beta, e.yaw_rate, e.v, e.bank_force = (float(xi) for xi in x)
    e.step(dt, float(x[1]), 0.0, float(x[2]), delta)
    return e


@pytest.mark.parametrize("dt", [1e-5, 0.01, 0.05])
def test_jacobian_matches_finite_differences_and_corrected_a13(dt):
    """With R huge and Q = 0 a step is a pure prediction: P+ = F P F' with F = d x+ / d x."""
    huge = 1e30
    params = EkfParams(q=(0.0, 0.0, 0.0, 0.0), r_yaw_rate=huge, r_lat_accel=huge, r_speed=huge,
                       max_std=(1e3, 1e3, 1e3, 1e8))
    ekf = LateralEkf(params, CAR)
    delta = 0.03
    ekf.step(0.01, 0.3, 0.0, 7.0, delta)
    x0 = np.array([0.02, 0.3, 7.0, 1500.0])
    p0 = np.array(ekf.covariance)
    steps = np.array([1e-6, 1e-6, 1e-5, 1e-2])
    fnum = np.empty((4, 4))
    for j in range(4):
        xp, xm = x0.copy(), x0.copy()
        xp[j] += steps[j]
        xm[j] -= steps[j]
        fnum[:, j] = (_state(_one_step(ekf, xp, dt, delta)) - _state(_one_step(ekf, xm, dt, delta))) / (2 * steps[j])
    assert np.allclose(fnum[2:], np.eye(4)[2:], atol=1e-9)
    p1 = np.array(_one_step(ekf, x0, dt, delta).covariance)
    scale = np.sqrt(np.outer(np.diag(p1), np.diag(p1)))
    assert np.allclose(p1 / scale, fnum @ p0 @ fnum.T / scale, atol=1e-6)
    if dt == 1e-5:  # F ~ I + dt*J: the speed column is a13, a23 of (2.14), corrected
        beta, r, v, fb = x0
        a13 = -(C.a11 * beta + C.b1 * delta + fb / CAR.mass) / v**2 - 2.0 * C.a12 * r / v**3
        a13_seed = -C.a11 / v**2 * beta - C.a12 / v**3 * r - fb / (CAR.mass * v**2)
        assert fnum[0, 2] / dt == pytest.approx(a13, rel=1e-3)
        assert abs(fnum[0, 2] / dt - a13_seed) > 0.1 * abs(a13)
        assert fnum[1, 2] / dt == pytest.approx(-C.a22 * r / v**2, rel=1e-3)


def test_low_speed_at_20hz_where_euler_would_be_unstable():
    """At 3.5 m/s and dt = 50 ms the Euler step of (2.14) is unstable (|1 + lambda dt| > 1); the
    trapezoidal step maps every stable lambda inside the unit circle and the filter still converges."""
    v, dt = 3.5, 0.05
    a = np.array([[C.a11 / v, C.a12 / v**2 - 1.0], [C.a21, C.a22 / v]])
    lam = np.linalg.eigvals(a)
    assert np.max(np.abs(1.0 + lam * dt)) > 1.0
    assert np.max(np.abs((1.0 + lam * dt / 2) / (1.0 - lam * dt / 2))) < 1.0
    rec = simulate(Profile([(0.0, 6 * DEG, 1 / 15, v)]), 8.0, seed=5)
    out = run_ekf(LateralEkf(vehicle=CAR), rec, every=5)
    assert all(o.valid for o in out)
    assert bank_error_deg(out, rec, 3.0, 8.0, every=5) <= 1.0


@pytest.mark.benchmark
def test_step_cost():
    """step() cost, the best of 9 runs of 2000 calls (the least disturbed by the shared machine's
    other jobs; target 8 us, measured about 9 us on a quiet machine; the bound leaves room)."""
    ekf = LateralEkf(vehicle=CAR)
    for _ in range(100):
        ekf.step(0.01, 0.15, 1.0, 22.0, 0.02)
    t = timeit.repeat(lambda: ekf.step(0.01, 0.15, 1.0, 22.0, 0.02), number=2000, repeat=9)
    best_us = min(t) / 2000 * 1e6
    print(f"LateralEkf.step best {best_us:.2f} us")
    assert best_us < 16.0


def test_lateral_accel_update_uses_the_corrected_measurement_row():
    """Only the a_y update active (other R huge, Q = 0, dt -> 0): P+ = P - P h h' P / (h P h + R) with
    h = [a11, a12/v, -a12*psi'/v^2, 0] (erratum 3), not the seed's (2.18) [.., +a12*psi'/v^2, 1/m]."""
    huge = 1e30
    p0 = (1e-2, 1e-2, 100.0, 1e6)
    params = EkfParams(q=(0.0, 0.0, 0.0, 0.0), r_yaw_rate=huge, r_speed=huge, r_lat_accel=0.5, p0=p0,
                       max_std=(1e3, 1e3, 1e3, 1e8))
    ekf = LateralEkf(params, CAR)
    r, v, delta, ay = 0.5, 5.0, 0.01, 1.0
    o = ekf.step(1e-9, r, ay, v, delta)
    p = np.diag(p0)

    def posterior(h):
        ph = p @ h
        return p - np.outer(ph, ph) / (h @ ph + 0.5)

    ours = np.array([C.a11, C.a12 / v, -C.a12 * r / v**2, 0.0])
    seed = np.array([C.a11, C.a12 / v, C.a12 * r / v**2, 1.0 / CAR.mass])
    got = np.array(ekf.covariance)
    scale = np.sqrt(np.outer(np.diag(got), np.diag(got)))
    assert np.max(np.abs(got - posterior(ours)) / scale) < 1e-5
    assert np.max(np.abs(got - posterior(seed)) / scale) > 0.1
    innovation = ay - (C.a11 * 0.0 + C.a12 / v * r + C.b1 * delta)
    assert o.nis_lat_accel == pytest.approx(innovation**2 / (ours @ p @ ours + 0.5), rel=1e-6)
