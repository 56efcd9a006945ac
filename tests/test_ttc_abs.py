"""ABS trajectory tracking controller: Lyapunov decrease with parameter terms, curvature
estimate convergence, full-model tracking, projection, dead zone, adapt=False, bad input, cost."""

from __future__ import annotations

import dataclasses
import math
import timeit

import pytest
from test_ttc_bs import CO, VP, inside, lateral_errors, never_increases, ramp, rk4, simulate_full, sine

from lateral_can import sim
from lateral_can.chain import Chain
from lateral_can.compare import build_cases, drive_results
from lateral_can.control.feedforward import SteadyStateGains
from lateral_can.control.interfaces import TTCInput
from lateral_can.control.ttc_abs import SEED_PARAMS, ABSParams, ABSTracker

_RAMP = "ttc-ramp-0.003"
OFF = math.inf                  # the slip-bias integral off: the design's laws alone (ttc.md section 12)
DESIGN = ABSParams(feedforward="none", slip_reference="none", dead_zone=0.0, factor_min=0.5, factor_max=2.0,
                   slip_integral_time=OFF, leakage=0.0)     # the derived laws (5.39-5.68), no robustness terms
# The Lyapunov property holds for any positive gains; these faster ones (the previous defaults)
# make z converge within the short test horizon.  The defaults are checked separately.
FAST = dataclasses.replace(DESIGN, c1=10.0, c2=10.0, c3=5.0, l1=50.0)


PROBE = 1.0 / 1024.0


def law(ctrl, inp, kh, vt, p):
    """The continuous-time law at given estimates: one step of PROBE seconds from them; the
    estimates' rates are (new - old)/PROBE (exact while no bound is crossed within PROBE)."""
    ctrl.reset(kh, vt, p)
    delta = ctrl.step(PROBE, inp).delta_des
    return delta, (ctrl.kappa_hat - kh) / PROBE, (ctrl.vartheta_hat - vt) / PROBE, (ctrl.p_hat - p) / PROBE


def simulate_design_abs(p, profile, v, duration, vt_true, b2_true, s0=(0.5, -0.02, 0.1), h=1e-3):
    """Design model with true vartheta = a22 and b2, plant and adaptive laws integrated together by
    RK4. Returns rows (t, V3 with parameter terms, (z1, z2, z3), kappa_hat)."""
    ctrl = ABSTracker(p, VP)
    k1, c12 = 1.0 + p.c1 * p.c2, p.c1 + p.c2
    s = [*s0, 0.0, ctrl.vartheta_nominal, ctrl.p_nominal]
    rows = []
    for k in range(int(round(duration / h)) + 1):
        t = k * h

        def f(s, tt, t=t):
            e_y, e_psi, r, kh, vt, ph = s
            kappa, kappa_rate = inside(profile, tt, t, h)
            delta, dk, dvt, dp = law(ctrl, TTCInput(e_y, e_psi, kappa, kappa_rate, v, r), kh, vt, ph)
            return [v * e_psi, v * kappa - r, vt_true / v * r + b2_true * delta, dk, dvt, dp]

        e_y, e_psi, r, kh, vt, ph = s
        x1, x2, x3 = e_y, v * e_psi, -v * r
        z2, z3 = x2 + p.c1 * x1, x3 + k1 * x1 + c12 * x2 + v * v * kh
        th1_err = v * v * (profile(t)[0] - kh)
        big_v = (0.5 * (x1 * x1 + z2 * z2 + z3 * z3) + 0.5 * p.l1 * th1_err ** 2
                 + 0.5 * p.l2 * (vt_true - vt) ** 2 + 0.5 * p.l3 * abs(b2_true) * (1.0 / b2_true - ph) ** 2)
        rows.append((t, big_v, (x1, z2, z3), kh))
        s = rk4(f, s, t, h)
    return rows


def settling_time(rows, target, tol=0.05, start=0.0):
    """Time after `start` from which |kappa_hat - target| <= tol*|target| holds to the end."""
    last_out = start
    for t, _, _, kh in rows:
        if t >= start and abs(kh - target) > tol * abs(target):
            last_out = t
    return last_out - start


@pytest.mark.parametrize("vt_f, b2_f", [(1.3, 0.7), (0.7, 1.3), (1.3, 1.3)])
def test_lyapunov_with_parameter_errors(vt_f, b2_f):
    """Unknown constant kappa, true a22 and b2 30 % off the initial estimates: V3 never increases."""
    kappa = 0.003
    rows = simulate_design_abs(FAST, lambda t: (kappa, 0.0), 20.0, 6.0, vt_f * CO.a22, b2_f * CO.b2)
    assert never_increases(rows)
    assert znorm(rows[-1]) <= 2e-3 * znorm(rows[0])


@pytest.mark.parametrize("vt_f, b2_f, ratio", [(1.3, 0.7, 0.015), (0.7, 1.3, 0.02), (1.3, 1.3, 0.005)])
def test_lyapunov_with_parameter_errors_default_gains(vt_f, b2_f, ratio):
    """With the (slower) defaults V3 never increases either; z falls to about 1 % in 10 s and then
    creeps (the slow a22 and 1/b2 adaptation, docs/derivations/ttc.md section 6)."""
    rows = simulate_design_abs(DESIGN, lambda t: (0.003, 0.0), 20.0, 10.0, vt_f * CO.a22, b2_f * CO.b2)
    assert never_increases(rows)
    assert znorm(rows[-1]) <= ratio * znorm(rows[0])


@pytest.mark.parametrize("follow, z_tail, kappa_err", [(True, 0.005, 3e-4), (False, 0.05, 1e-3)],
                         ids=["following", "seed"])
def test_the_estimate_follows_a_changing_curvature_by_its_rate(follow, z_tail, kappa_err):
    """ttc.md section 15: with kappa_hat' = the law's + kappa' the Lyapunov function keeps
    V3' = -c1 z1^2 - c2 z2^2 - c3 z3^2 on a curvature that changes (the seed's sine, 0.005 1/m,
    10 s; a22 and b2 30 % off): V3 never rises (round-off, 1e-14 a step, measured), z falls to 0.22 %
    of its start from 4 s on and kappa_hat stays within 1.4e-4 of kappa.  The seed's law (kappa taken
    constant) lags: V3 rises on each swing, z stays at 7.4 % and kappa_hat 2.0e-3 off (40 %)."""
    p = dataclasses.replace(FAST, follow_kappa_rate=follow)
    rows = simulate_design_abs(p, sine, 20.0, 6.0, 1.3 * CO.a22, 0.7 * CO.b2)
    assert never_increases(rows, rel=1e-12) if follow else not never_increases(rows, rel=1e-12)
    late = [r for r in rows if r[0] >= 4.0]
    tail = max(znorm(r) for r in late) / znorm(rows[0])
    err = max(abs(r[3] - sine(r[0])[0]) for r in late)
    assert (tail <= z_tail and err <= kappa_err) if follow else (tail >= z_tail and err >= kappa_err)


def test_the_leak_trades_convergence_for_a_bounded_bias():
    """With the default leak (section 14) the estimates stay near nominal, so with a22 30 % high
    and b2 30 % low z does not go to zero: it settles at 2.1 % of its start in 10 s (measured),
    against below 1.5 % without the leak."""
    leaky = dataclasses.replace(DESIGN, leakage=ABSParams().leakage)
    rows = simulate_design_abs(leaky, lambda t: (0.003, 0.0), 20.0, 10.0, 1.3 * CO.a22, 0.7 * CO.b2)
    tail = [znorm(r) / znorm(rows[0]) for r in rows if r[0] >= 8.0]
    assert 0.015 < min(tail) and max(tail) <= 0.03


def znorm(row):
    return math.sqrt(sum(z * z for z in row[2]))


def test_lyapunov_seed_gains():
    seed = dataclasses.replace(SEED_PARAMS, feedforward="none", slip_reference="none", dead_zone=0.0,
                               slip_integral_time=OFF)
    rows = simulate_design_abs(seed, lambda t: (0.003, 0.0), 20.0, 4.0, 1.3 * CO.a22, 0.7 * CO.b2)
    assert never_increases(rows)
    assert znorm(rows[-1]) <= 2e-3 * znorm(rows[0])


@pytest.mark.parametrize(
    "params, vt_f, b2_f, t_max",
    [
        (DESIGN, 1.0, 1.0, 1.5),
        (DESIGN, 1.3, 1.3, 1.5),   # a22 and b2 off together: the steady steer a22/b2 is still right
        (DESIGN, 0.7, 0.7, 1.5),
        (dataclasses.replace(SEED_PARAMS, feedforward="none", slip_reference="none", dead_zone=0.0,
                             slip_integral_time=OFF), 1.3, 0.7, 0.5),
    ],
    ids=["nominal", "both+30%", "both-30%", "seed-a22+30%-b2-30%"],
)
def test_curvature_estimate_converges_on_seed_ramp(params, vt_f, b2_f, t_max):
    """Seed 5.3.2: ramp to 0.003 1/m over 0-4 s at 20 m/s; within 5 % in <= 4 s after the ramp.
    (With the defaults and a22/b2 itself 30 % off, kappa_est stays about 23 % off for many
    seconds: see docs/derivations/ttc.md, section 6.)"""
    rows = simulate_design_abs(params, ramp, 20.0, 10.0, vt_f * CO.a22, b2_f * CO.b2, s0=(0.0, 0.0, 0.0), h=2e-3)
    t5 = settling_time(rows, 0.003, start=4.0)
    print(f"kappa_est within 5 % {t5:.2f} s after the ramp (a22 x{vt_f}, b2 x{b2_f})")
    assert t5 <= t_max <= 4.0


@pytest.mark.parametrize("lag", [0.0, 0.05])
def test_full_model_ramp_and_sine(lag):
    ctrl = ABSTracker(ABSParams(), VP)
    rows = simulate_full(ctrl, ramp, 20.0, lag=lag)
    peak, late = lateral_errors(rows)
    assert peak <= 0.05 and late <= 0.01
    assert abs(rows[-1][4] - 0.003) <= 0.05 * 0.003
    sine_rows = simulate_full(ABSTracker(ABSParams(), VP), sine, 15.0, lag=lag)
    assert lateral_errors(sine_rows)[0] <= 0.10


@pytest.mark.parametrize(
    "ff, curvature, peak_max, late_max",
    [
        ("none", "estimate", 0.05, 0.01),
        ("kinematic", "estimate", 0.05, 0.025),   # the slow adaptation has not removed atan(L kappa)'s error yet
        ("steady_state", "measured", 0.05, 0.01),
    ],
)
def test_other_feedforwards(ff, curvature, peak_max, late_max):
    ctrl = ABSTracker(ABSParams(feedforward=ff, ff_curvature=curvature), VP)
    peak, late = lateral_errors(simulate_full(ctrl, ramp, 20.0, duration=15.0))
    print(f"ABS ff={ff} ({curvature}): ramp peak {peak:.4f} m, after 10 s {late:.4f} m")
    assert peak <= peak_max and late <= late_max


def test_seed_gains_unstable_behind_lag():
    """Why the defaults differ from 5.3.2: the seed's gains diverge behind a 50 ms actuator lag."""
    peak, _ = lateral_errors(simulate_full(ABSTracker(SEED_PARAMS, VP), ramp, 20.0, duration=12.0, lag=0.05))
    assert peak > 0.3
    peak, _ = lateral_errors(simulate_full(ABSTracker(SEED_PARAMS, VP), ramp, 20.0, duration=12.0))
    assert peak <= 0.05


def test_projection_keeps_estimates_in_bounds():
    p = ABSParams(kappa_max=0.01, dead_zone=0.0)
    ctrl = ABSTracker(p, VP)
    inp = TTCInput(5.0, 0.5, 0.0, 0.0, 20.0, -1.0)  # huge errors drive every law hard
    for _ in range(2000):
        out = ctrl.step(0.01, inp)
        assert out.valid
    assert abs(ctrl.kappa_hat) <= p.kappa_max
    lo, hi = sorted((0.7 * ctrl.vartheta_nominal, 1.4 * ctrl.vartheta_nominal))
    assert lo <= ctrl.vartheta_hat <= hi
    assert 0.7 * ctrl.p_nominal <= ctrl.p_hat <= 1.4 * ctrl.p_nominal
    assert abs(ctrl.kappa_hat) == p.kappa_max  # the bound was actually reached


def test_dead_zone_and_adapt_false_freeze_estimates():
    small = TTCInput(1e-6, 0.0, 0.0, 0.0, 20.0, 0.0)
    ctrl = ABSTracker(ABSParams(dead_zone=1e-3), VP)
    ctrl.step(0.01, small)
    assert (ctrl.kappa_hat, ctrl.vartheta_hat, ctrl.p_hat) == (0.0, ctrl.vartheta_nominal, ctrl.p_nominal)
    big = TTCInput(0.2, 0.01, 0.0, 0.0, 20.0, 0.05)
    frozen = ctrl.step(0.01, big, adapt=False)
    assert (ctrl.kappa_hat, ctrl.vartheta_hat, ctrl.p_hat) == (0.0, ctrl.vartheta_nominal, ctrl.p_nominal)
    moved = ctrl.step(0.01, big)
    assert ctrl.kappa_hat != 0.0 and ctrl.p_hat != ctrl.p_nominal
    # frozen output = law with theta1_hat' = 0; adapting adds -theta1_hat' to ubar
    assert moved.delta_des != frozen.delta_des


def test_kappa_estimate_constant_when_speed_changes():
    """kappa_hat (not theta1_hat = v^2 kappa_hat) is the state: a speed change alone keeps it."""
    ctrl = ABSTracker(ABSParams(), VP)
    ctrl.reset(kappa_hat=0.004)
    for v in (10.0, 20.0, 30.0):
        ctrl.step(0.01, TTCInput(0.0, 0.0, 0.0, 0.0, v, v * 0.004), adapt=False)
        assert ctrl.kappa_hat == 0.004


def test_reported_estimate_passes_the_rate_and_low_passes_the_learning():
    """ttc.md section 16: kappa_est takes the followed kappa' at once and kappa_hat's learned part
    through a first-order lag of estimate_time (2 s); estimate_time = 0 reports kappa_hat."""
    ctrl = ABSTracker(ABSParams(), VP)
    on_the_curve = TTCInput(0.0, 0.0, 0.0, 1e-3, 20.0, 0.0)
    for _ in range(100):                       # frozen laws: kappa_hat moves by the rate alone
        out = ctrl.step(0.01, on_the_curve, adapt=False)
    assert ctrl.kappa_hat == pytest.approx(1e-3, rel=1e-12)
    assert out.kappa_est == pytest.approx(ctrl.kappa_hat, rel=1e-12)
    ctrl.kappa_hat = 0.003                     # a learned step of kappa_hat, then 2 s at rest
    still = TTCInput(0.0, 0.0, 0.0, 0.0, 20.0, 0.0)
    for _ in range(200):
        out = ctrl.step(0.01, still, adapt=False)
    a = 0.01 / 2.01
    assert out.kappa_est == pytest.approx(0.003 - (0.003 - 1e-3) * (1.0 - a) ** 200, rel=1e-9)
    assert 0.0022 < out.kappa_est < 0.0023    # about 1 - 1/e of the step
    raw = ABSTracker(ABSParams(estimate_time=0.0), VP)
    big = TTCInput(0.2, 0.01, 0.0, 0.0, 20.0, 0.05)
    for _ in range(50):
        assert raw.step(0.01, big).kappa_est == raw.kappa_hat


def test_the_heading_reference_reads_the_reported_estimate():
    """ttc.md section 17: beta_ss is B(v)*kappa_est, not B(v)*kappa_hat.  At 40 m/s (beta_ss's weight
    1), kappa_est moved by d with kappa_hat held gives the command of e_psi moved by B(v)*d
    (x2 = v*(e_psi - beta_ref)); moving kappa_hat instead does not."""
    v, d = 40.0, 1e-3
    slope = SteadyStateGains(VP).b0 + SteadyStateGains(VP).b1 * v * v

    def command(e_psi, est=0.003, hat=0.003):
        ctrl = ABSTracker(ABSParams(), VP)
        ctrl.kappa_hat, ctrl.kappa_est = hat, est
        return ctrl.step(0.01, TTCInput(0.05, e_psi, 0.003, 0.0, v, v * 0.003), adapt=False).delta_des

    assert ABSTracker(ABSParams(), VP).slip_weight(v) == 1.0
    assert command(0.01, est=0.003 + d) == pytest.approx(command(0.01 - slope * d), abs=1e-12)
    assert command(0.01, est=0.003 + d) != pytest.approx(command(0.01), abs=1e-6)
    assert command(0.01, hat=0.003 + d) != pytest.approx(command(0.01 - slope * d), abs=1e-6)


def test_steady_state_output_and_kappa_est():
    """Steady cornering at z = 0 with the estimate at the true curvature: delta_des = delta_ss."""
    from lateral_can.models.vehicle import steady_state

    v, kappa = 20.0, 0.003
    ss = steady_state(CO, v, kappa)
    ctrl = ABSTracker(ABSParams(), VP)
    ctrl.reset(kappa_hat=kappa)
    out = ctrl.step(0.01, TTCInput(0.0, ss.beta, 0.0, 0.0, v, v * kappa))
    assert out.delta_des == pytest.approx(ss.delta, rel=1e-9)
    assert out.delta_ff == pytest.approx(ss.delta, rel=1e-9)
    assert out.kappa_est == kappa


@pytest.mark.parametrize(
    "dt, inp",
    [
        (0.01, TTCInput(math.nan, 0.0, 0.0, 0.0, 20.0, 0.0)),
        (0.01, TTCInput(0.0, 0.0, 0.0, math.inf, 20.0, 0.0)),
        (0.0, TTCInput(0.1, 0.0, 0.0, 0.0, 20.0, 0.0)),
        (-1.0, TTCInput(0.1, 0.0, 0.0, 0.0, 20.0, 0.0)),
        (math.inf, TTCInput(0.1, 0.0, 0.0, 0.0, 20.0, 0.0)),
        (0.01, TTCInput(0.1, 0.0, 0.0, 0.0, 0.9, 0.0)),
    ],
)
def test_bad_input_holds_output_and_state(dt, inp):
    ctrl = ABSTracker(ABSParams(), VP)
    good_inp = TTCInput(0.1, 0.01, 0.002, 0.0, 20.0, 0.03)
    good = ctrl.step(0.01, good_inp)
    state = (ctrl.kappa_hat, ctrl.vartheta_hat, ctrl.p_hat)
    bad = ctrl.step(dt, inp)
    assert not bad.valid and bad.delta_des == good.delta_des and bad.kappa_est == good.kappa_est
    assert (ctrl.kappa_hat, ctrl.vartheta_hat, ctrl.p_hat) == state
    twin = ABSTracker(ABSParams(), VP)
    twin.step(0.01, good_inp)
    assert ctrl.step(0.01, good_inp) == twin.step(0.01, good_inp)


def test_scheduled_slip_reference_blends_measured_below_10_m_s():
    """x = (c1 + c2)*B(v)/v: 0.5 at 12.92 m/s, 1.0 at 10.13 m/s for the nominal car (B = 1.6 m - 0.0057 s^2/m*v^2).
    Above the blend the output is steady_state's bit for bit, below it measured's."""
    ctrl = ABSTracker(ABSParams(), VP)
    b = SteadyStateGains(VP)
    assert (b.b0, b.b1) == pytest.approx((1.6, -0.005714), abs=1e-6)
    assert ctrl.slip_weight(12.93) == 1.0 and ctrl.slip_weight(12.91) < 1.0
    assert ctrl.slip_weight(10.14) > 0.0 and ctrl.slip_weight(10.12) == 0.0
    weights = [ctrl.slip_weight(v / 100) for v in range(900, 1400)]
    assert all(a <= b for a, b in zip(weights, weights[1:])) and ctrl.slip_weight(11.6) == pytest.approx(0.567, abs=0.001)
    inp = lambda v: TTCInput(0.05, 0.01, 0.003, 0.0, v, 0.003 * v, 0.004, 0.0, 0.01)    # beta = 0.004 rad
    for v, same_as in ((20.0, "steady_state"), (30.0, "steady_state"), (8.0, "measured"), (5.0, "measured")):
        out = ABSTracker(ABSParams(), VP).step(0.01, inp(v))
        assert out == ABSTracker(ABSParams(slip_reference=same_as), VP).step(0.01, inp(v)), v
    between = ABSTracker(ABSParams(), VP).step(0.01, inp(11.6)).delta_des
    ends = sorted(ABSTracker(ABSParams(slip_reference=r), VP).step(0.01, inp(11.6)).delta_des
                  for r in ("steady_state", "measured"))
    assert ends[0] < between < ends[1]
    with pytest.raises(ValueError, match="abs.schedule_from"):
        ABSParams(schedule_from=1.0, schedule_to=0.5)
    with pytest.raises(ValueError, match="abs.slip_reference"):
        ABSParams(slip_reference="sometimes")


@pytest.mark.parametrize("plant_change", [dict(cf=0.7, cr=0.7), dict(mass=1.3, yaw_inertia=1.3, cf=0.7, cr=0.7)])
def test_slip_bias_integral_removes_the_steady_offset_of_a_wrong_model(plant_change):
    """Full linear model, 50 ms actuator lag, 20 m/s, the car's tyres (and mass) off the controller's model:
    beta_ss(kappa_hat) is wrong, and without the integral e_y settles 0.86 / 1.7 cm off (section 12's steady
    state x1 = -v (beta - beta_ref)/c1); with it 2.6e-5 / 2.9e-5 m after 30 s, b_hat -0.11 / -0.21 deg."""
    plant = dataclasses.replace(VP, **{k: getattr(VP, k) * f for k, f in plant_change.items()})
    late = {}
    for time_constant in (OFF, 5.0):
        ctrl = ABSTracker(ABSParams(slip_integral_time=time_constant), VP)
        rows = simulate_full(ctrl, ramp, 20.0, duration=40.0, plant=plant, lag=0.05)
        late[time_constant] = max(abs(r[1]) for r in rows if r[0] >= 30.0)
        assert (ctrl.slip_bias == 0.0) == (time_constant == OFF)
    assert late[OFF] >= 0.008 and late[5.0] <= 1e-4, late
    assert -0.3 < math.degrees(ctrl.slip_bias) < -0.05


def test_slip_bias_bound_freeze_and_speed_scaling():
    p = ABSParams(dead_zone=0.0)
    off_path = TTCInput(0.5, 0.0, 0.0, 0.0, 20.0, 0.0)         # 0.5 m off, held: b_hat runs to its bound
    ctrl = ABSTracker(p, VP)
    ctrl.step(0.01, off_path)
    # one step: b_hat' = -(c1/(T v)) x1 = -(5/(5*20))*0.5 = -0.025 rad/s
    assert ctrl.slip_bias == pytest.approx(-0.025 * 0.01, rel=1e-12)
    for _ in range(5000):
        ctrl.step(0.01, off_path)
    assert ctrl.slip_bias == -p.slip_bias_max
    back = TTCInput(-0.5, 0.0, 0.0, 0.0, 20.0, 0.0)
    ctrl.step(0.01, back, adapt=False)                          # integrate as adapt: frozen with the other laws
    assert ctrl.slip_bias == -p.slip_bias_max
    laws = (ctrl.kappa_hat, ctrl.vartheta_hat, ctrl.p_hat)
    ctrl.step(0.01, back, adapt=False, integrate=True)          # the laws hold, b_hat runs (a jerk clip)
    assert (ctrl.kappa_hat, ctrl.vartheta_hat, ctrl.p_hat) == laws
    assert ctrl.slip_bias == pytest.approx(-p.slip_bias_max + 0.025 * 0.01, rel=1e-12)
    held = ABSTracker(p, VP)
    held.step(0.01, off_path, integrate=False)                  # b_hat holds, the laws run
    assert held.slip_bias == 0.0 and held.kappa_hat != 0.0
    fast = ABSTracker(p, VP)
    fast.step(0.01, TTCInput(0.5, 0.0, 0.0, 0.0, 25.0, 0.0))   # up to 25 m/s it integrates, above it holds
    assert fast.slip_bias == pytest.approx(-5.0 / (5.0 * 25.0) * 0.5 * 0.01, rel=1e-12)
    held = fast.slip_bias
    fast.step(0.01, TTCInput(0.5, 0.0, 0.0, 0.0, 25.01, 0.0))
    assert fast.slip_bias == held
    ctrl.reset()
    assert ctrl.slip_bias == 0.0
    for kwargs, field in (({"slip_integral_time": 0.0}, "abs.slip_integral_time"),
                          ({"slip_integral_speed": math.nan}, "abs.slip_integral_speed"),
                          ({"slip_bias_max": -1.0}, "abs.slip_bias_max")):
        with pytest.raises(ValueError, match=field):
            ABSParams(**kwargs)


def test_params_validated():
    for kwargs, field in (({"l2": 0.0}, "abs.l2"), ({"kappa_max": -1.0}, "abs.kappa_max"),
                          ({"factor_max": 0.9}, "abs.factor_max"), ({"dead_zone": -1.0}, "abs.dead_zone"),
                          ({"ff_curvature": "camera"}, "abs.ff_curvature"), ({"c3": math.nan}, "abs.c3")):
        with pytest.raises(ValueError, match=field):
            ABSParams(**kwargs)


def test_step_cost():
    ctrl = ABSTracker(ABSParams(), VP)
    inp = TTCInput(0.1, 0.01, 0.002, 0.0, 20.0, 0.03, 0.001)
    runs = timeit.repeat(lambda: ctrl.step(0.01, inp), number=2000, repeat=7)
    median_us = sorted(runs)[3] / 2000 * 1e6
    print(f"ABSTracker.step median {median_us:.2f} us")
    assert median_us < 20.0  # target 5 us on the reference machine; loose bound against CI noise


@pytest.mark.parametrize("scenario", ["ttc-ramp-0.003", "ttc-sine-0.005"])
def test_a_long_drive_on_a_wrong_model_does_not_drift_into_a_limit_cycle(scenario):
    """Two minutes at 10 m/s, the controller's model 30 % off (compare's `model+30`), ABS + VG SMC on
    the emulated car: without the leakage p_hat creeps up on the EPS lag (1.06x nominal after 30 s)
    until the cascade cycles, 5.9 / 12.1 m off the path; with it the error stays within 1.5 / 2.0 cm
    (measured; ttc.md section 14).  Without the stiffness factor (on by default), so that the laws
    alone are tested."""
    def worst(leakage: float) -> float:
        (case,) = build_cases([scenario], ["abs"], ["vg_smc"], [10.0], ["model+30"],
                              overrides=[f"ttc.leakage={leakage}", "stiffness.enabled=false"])
        return sim.run(dict(case.spec, duration=120.0), case.sim_config()).metrics["lat_err_max_m"]
    assert worst(0.0) > 1.0
    assert worst(ABSParams().leakage) < 0.03


def test_drive_after_drive_on_a_wrong_model_p_hat_stays_near_nominal():
    """Each curve entry pushes p_hat up (30 m/s, `model+30`, without the stiffness factor); saved and
    loaded at every restart, with the seed's constant-curvature law and a leak of 0.05 1/s it ratchets
    to 1.19x nominal over six 20 s drives (the sixth 0.074 m RMS, 0.21 m peak).  The curvature
    estimate following the path's rate (ttc.md section 15) takes most of the push: 1.06x with the
    slow leak; the default's leak holds 1.013x (measured; the sixth drive 0.065 m RMS, against 0.038 m
    with the seed's law and the default leak, the case of test_stiffness' curve-entry test)."""
    def sixth(sets: list[str]) -> float:
        """p_hat over nominal after the sixth drive."""
        (case,) = build_cases([_RAMP], ["abs"], ["vg_smc"], [30.0], ["model+30"],
                              overrides=[*sets, "stiffness.enabled=false"], drives=6)
        *_, sixth_drive = drive_results(case)
        return sixth_drive.learned["blocks"]["ttc"]["values"]["p_hat"] / Chain(case.chain).ttc.p_nominal
    assert sixth(["ttc.leakage=0.05", "ttc.follow_kappa_rate=false"]) > 1.15
    assert sixth(["ttc.leakage=0.05"]) < 1.1
    assert sixth([]) < 1.03
