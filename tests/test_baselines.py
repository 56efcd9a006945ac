"""Stanley, pure pursuit and LQR baselines: closed loop on the linear bicycle model,
geometry of the reference points, LQR design, signs, bad input, cost."""

from __future__ import annotations

import copy
import math
import statistics
import timeit

import numpy as np
import pytest
import scipy.linalg

from same import same
from lateral_can.control.baselines import (
    LqrParams,
    LqrTracker,
    PurePursuitParams,
    PurePursuitTracker,
    StanleyParams,
    StanleyTracker,
    lateral_error_model,
)
from lateral_can.control.interfaces import TTCInput
from lateral_can.models.vehicle import VehicleParams, derivatives, path_error_derivatives, steady_state

VP = VehicleParams()
DT = 0.01
_LQR = LqrTracker()      # the gain table (49 DARE solves) is built once; fresh_lqr() copies it


def fresh_lqr() -> LqrTracker:
    c = copy.copy(_LQR)
    c.reset()
    return c


MAKERS = {
    "stanley": lambda: StanleyTracker(),
    "pure_pursuit": lambda: PurePursuitTracker(),
    "lqr": fresh_lqr,
}


def simulate(ctrl, v: float, e_y0: float = 0.0, kappa: float = 0.0, t_end: float = 8.0, lag: float = 0.05):
    """Controller at 100 Hz, delta held; bicycle (2.10) + exact path errors by RK4 at 1 kHz.

    The actuator is a first-order lag with time constant ``lag`` (0: ideal).
    Returns arrays t, e_y, delta_cmd sampled at the controller ticks.
    """
    h = DT / 10
    b = r = ep = da = 0.0
    ey = e_y0

    def f(b, r, ey, ep, da, dc):
        bd, rd = derivatives(VP, b, r, v, da)
        eyd, epd = path_error_derivatives(v, b, r, ey, ep, kappa)
        return bd, rd, eyd, epd, ((dc - da) / lag if lag > 0.0 else 0.0)

    n = int(round(t_end / DT))
    ts, eys, ds = [], [], []
    for j in range(n):
        out = ctrl.step(DT, TTCInput(ey, ep, kappa, 0.0, v, r, b, da))
        assert out.valid
        dc = out.delta_des
        if lag == 0.0:
            da = dc
        ts.append(j * DT)
        eys.append(ey)
        ds.append(dc)
        for _ in range(10):
            k1 = f(b, r, ey, ep, da, dc)
            k2 = f(b + 0.5 * h * k1[0], r + 0.5 * h * k1[1], ey + 0.5 * h * k1[2], ep + 0.5 * h * k1[3],
                   da + 0.5 * h * k1[4], dc)
            k3 = f(b + 0.5 * h * k2[0], r + 0.5 * h * k2[1], ey + 0.5 * h * k2[2], ep + 0.5 * h * k2[3],
                   da + 0.5 * h * k2[4], dc)
            k4 = f(b + h * k3[0], r + h * k3[1], ey + h * k3[2], ep + h * k3[3], da + h * k3[4], dc)
            b += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            r += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            ey += h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
            ep += h / 6 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])
            da += h / 6 * (k1[4] + 2 * k2[4] + 2 * k3[4] + k4[4])
    return np.array(ts), np.array(eys), np.array(ds)


def settling_time(t, e, tol):
    """First time after which |e| stays below tol."""
    outside = np.nonzero(np.abs(e) >= tol)[0]
    return 0.0 if outside.size == 0 else t[outside[-1]] + DT


def extrema(e, floor=1e-4):
    """|e| at the successive local extrema of e (above floor)."""
    i = np.nonzero((np.diff(np.sign(np.diff(e))) != 0))[0] + 1
    return [abs(e[k]) for k in i if abs(e[k]) > floor]


# Measured settling times (|e_y| < 0.05 m for good, from 0.5 m, 50 ms actuator lag) were
# stanley 1.02/0.77/0.78 s, pure pursuit 1.49/2.89/3.99 s, lqr 1.45/0.93/0.80 s at 10/20/30 m/s
# (ideal actuator: 1.08/0.85/0.83, 1.51/2.10/3.92, 1.49/0.98/0.84).  Bounds: about +20 %.
SETTLE_BOUND = {
    "stanley": {10.0: 1.25, 20.0: 1.0, 30.0: 1.0},
    "pure_pursuit": {10.0: 1.8, 20.0: 3.5, 30.0: 4.8},
    "lqr": {10.0: 1.8, 20.0: 1.15, 30.0: 1.0},
}


@pytest.mark.parametrize("lag", [pytest.param(0.0, id="ideal"), pytest.param(0.05, id="lag50ms")])
@pytest.mark.parametrize("v", [10.0, 20.0, 30.0])
@pytest.mark.parametrize("name", list(MAKERS))
def test_converges_from_half_metre_offset(name, v, lag):
    t, e, d = simulate(MAKERS[name](), v, e_y0=0.5, t_end=6.0, lag=lag)
    assert settling_time(t, e, 0.05) <= SETTLE_BOUND[name][v]
    peaks = extrema(e)
    assert all(b < a for a, b in zip(peaks, peaks[1:])), peaks     # no oscillation growth
    assert abs(e[-1]) < 0.01
    assert np.max(np.abs(d)) < 0.12                               # no saturation needed (30 deg)


def _stanley_steady_error(p: StanleyParams, v: float, kappa: float) -> float:
    """e_y at steady cornering: atan(k*e_fa/(v_soft + v)) = delta_ss - delta_ff - (beta_ss - psi_ss)."""
    ss = steady_state(VP.coefficients(), v, kappa)
    if p.feedforward == "none":
        ff, psi_ss = 0.0, 0.0
    elif p.feedforward == "kinematic":
        ff, psi_ss = math.atan(VP.wheelbase * kappa), math.atan(VP.lr * kappa)
    else:
        ff, psi_ss = ss.delta, ss.beta
    e_fa = (p.v_soft + v) / p.k * math.tan(ss.delta - ff - (ss.beta - psi_ss))
    return e_fa - VP.lf * math.sin(ss.beta) - 0.5 * kappa * VP.lf ** 2


def _pure_pursuit_steady_error(pp: PurePursuitTracker, v: float, kappa: float) -> float:
    """e_y at steady cornering: y_t = L_d^2*tan(delta_ss)/(2L) solved for e_y (e_psi = beta_ss)."""
    ss = steady_state(VP.coefficients(), v, kappa)
    ld, lr = pp.lookahead(v), VP.lr
    y_t = ld * ld * math.tan(ss.delta) / (2.0 * VP.wheelbase)
    return (y_t - ld * math.sin(ss.beta - kappa * lr) - 0.5 * kappa * ld * ld) + lr * math.sin(ss.beta) \
        - 0.5 * kappa * lr * lr


KAPPA, V_CURVE = 0.003, 20.0


def _curve_run(ctrl):
    t, e, _ = simulate(ctrl, V_CURVE, kappa=KAPPA, t_end=12.0)
    assert abs(e[-1] - e[-201]) < 1e-4        # settled over the last 2 s
    return e


def test_lqr_with_feedforward_has_no_steady_error_on_a_curve():
    e = _curve_run(fresh_lqr())
    assert abs(e[-1]) < 1e-9                   # measured 2e-14 m
    assert np.max(np.abs(e)) < 0.03            # transient of the curvature step: measured 0.024 m


@pytest.mark.parametrize("feedforward, measured", [("none", 0.1227), ("kinematic", 0.0924), ("steady_state", 0.00031)])
def test_stanley_steady_error_on_a_curve(feedforward, measured):
    p = StanleyParams(feedforward=feedforward)
    e = _curve_run(StanleyTracker(p))
    predicted = _stanley_steady_error(p, V_CURVE, KAPPA)
    assert e[-1] == pytest.approx(predicted, rel=0.01, abs=2e-5)
    assert e[-1] == pytest.approx(measured, rel=0.01, abs=2e-5)


def test_pure_pursuit_runs_wide_on_a_curve():
    pp = PurePursuitTracker()
    e = _curve_run(pp)
    predicted = _pure_pursuit_steady_error(pp, V_CURVE, KAPPA)
    assert e[-1] > 0.0                         # path on the left of the CG: the car is outside the left curve
    assert e[-1] == pytest.approx(predicted, rel=0.01)
    assert e[-1] == pytest.approx(0.1348, rel=0.01)


def _lqr_direct(v: float, p: LqrParams) -> np.ndarray:
    c = VP.coefficients()
    a = np.array([[0, v, -v, 0], [0, 0, 0, -1], [0, 0, c.a11 / v, c.a12 / v ** 2 - 1], [0, 0, c.a21, c.a22 / v]])
    b = np.array([[0], [0], [c.b1 / v], [c.b2]])
    m = scipy.linalg.expm(np.block([[a, b], [np.zeros((1, 5))]]) * p.dt)
    ad, bd = m[:4, :4], m[:4, 4:]
    q, r = np.diag([p.q_e_y, p.q_e_psi, p.q_beta, p.q_yaw_rate]), np.array([[p.r_delta]])
    x = scipy.linalg.solve_discrete_are(ad, bd, q, r)
    return ad, bd, np.linalg.inv(r + bd.T @ x @ bd) @ bd.T @ x @ ad


def test_lqr_gain_equals_direct_dare_and_interpolates():
    lqr = fresh_lqr()
    _, _, k20 = _lqr_direct(20.0, lqr.params)
    _, _, k21 = _lqr_direct(21.0, lqr.params)
    np.testing.assert_allclose(lqr.gain(20.0), k20[0], rtol=1e-9)
    np.testing.assert_allclose(lqr.gain(20.25), 0.75 * k20[0] + 0.25 * k21[0], rtol=1e-9)
    assert lqr.gain(1.5) == lqr.gain(2.0) and lqr.gain(80.0) == lqr.gain(50.0)
    assert lqr.gain(20.0)[0] < 0.0             # delta = -K x: positive e_y asks for a left steer


def test_lqr_closed_loop_stable_over_the_speed_grid_and_between_points():
    lqr = fresh_lqr()
    grid = lqr.params.speeds()
    radii = []
    for v in np.concatenate([grid, grid[:-1] + 0.5]):
        a, b, _ = lateral_error_model(VP, float(v))
        ad, bd, _ = _lqr_direct(float(v), lqr.params)
        np.testing.assert_allclose(ad, scipy.linalg.expm(a * lqr.params.dt), rtol=1e-12)
        k = np.array([lqr.gain(float(v))])
        radii.append(max(abs(np.linalg.eigvals(ad - bd @ k))))
    assert len(grid) == 49
    assert max(radii) < 0.998                  # measured 0.9972 (slowest at 2 m/s)


@pytest.mark.parametrize("v", [3.0, 20.0, 45.0])
def test_lqr_steady_cornering_state_returns_delta_ss(v):
    """At x = x_ss = [0, beta_ss, beta_ss, v*kappa] the output is delta_ss (5.34)."""
    lqr = fresh_lqr()
    ss = steady_state(VP.coefficients(), v, KAPPA)
    out = lqr.step(DT, TTCInput(0.0, ss.beta, KAPPA, 0.0, v, v * KAPPA, ss.beta))
    assert out.delta_des == pytest.approx(ss.delta, rel=1e-12)
    k = lqr.gain(v)
    assert out.delta_ff == pytest.approx(ss.delta + (k[1] + k[2]) * ss.beta + k[3] * v * KAPPA, rel=1e-12)


@pytest.mark.parametrize("e_y, e_psi, kappa", [(0.3, 0.03, 0.003), (-0.5, 0.05, 0.01), (0.2, -0.1, -0.005)])
def test_front_axle_error_and_target_point_match_exact_geometry(e_y, e_psi, kappa):
    """Vehicle in the path frame at the CG's foot point: CG (0, -e_y), heading -e_psi, circle
    centre (0, 1/kappa).  e_fa is the signed distance of the circle from the front axle;
    y_t the lateral coordinate, in the vehicle frame, of the circle point L_d from the rear axle."""
    v, rad = 20.0, 1.0 / kappa
    u = np.array([math.cos(-e_psi), math.sin(-e_psi)])
    cg, centre = np.array([0.0, -e_y]), np.array([0.0, rad])
    front, rear = cg + VP.lf * u, cg - VP.lr * u
    e_fa = math.copysign(1.0, kappa) * (np.linalg.norm(front - centre) - abs(rad))
    pp = PurePursuitTracker()
    ld = pp.lookahead(v)
    d = np.linalg.norm(centre - rear)
    along = (ld * ld - rad * rad + d * d) / (2.0 * d)
    ex = (centre - rear) / d
    candidates = [rear + along * ex + s * math.sqrt(ld * ld - along * along) * np.array([-ex[1], ex[0]])
                  for s in (1.0, -1.0)]
    target = next(c for c in candidates if (c - rear) @ u > 0.0)
    y_t = -(target - rear)[0] * u[1] + (target - rear)[1] * u[0]

    st = StanleyParams(feedforward="none", k=1.0)
    out = StanleyTracker(st).step(DT, TTCInput(e_y, e_psi, kappa, 0.0, v, 0.0))
    # neglected: kappa*lf^2*sin(e_psi)^2/2 and smaller, 3.6e-5 m in the worst case here
    assert math.tan(out.delta_des - e_psi) * (st.v_soft + v) / st.k == pytest.approx(e_fa, abs=5e-5)
    out = pp.step(DT, TTCInput(e_y, e_psi, kappa, 0.0, v, 0.0))
    y_t_law = math.tan(out.delta_des) * ld * ld / (2.0 * VP.wheelbase)
    assert y_t_law == pytest.approx(y_t, abs=1e-3)
    assert abs(0.5 * kappa * ld * ld) > 0.1    # the curvature term is far above that tolerance


ALL = {
    **MAKERS,
    "stanley_ss_yaw": lambda: StanleyTracker(StanleyParams(feedforward="steady_state", k_yaw=0.1)),
    "stanley_none": lambda: StanleyTracker(StanleyParams(feedforward="none")),
}


@pytest.mark.parametrize("v", [2.0, 15.0, 40.0])
@pytest.mark.parametrize("name", list(ALL))
def test_signs(name, v):
    c = ALL[name]()
    left = c.step(DT, TTCInput(0.2, 0.0, 0.0, 0.0, v, 0.0))
    right = c.step(DT, TTCInput(-0.2, 0.0, 0.0, 0.0, v, 0.0))
    heading = c.step(DT, TTCInput(0.0, 0.02, 0.0, 0.0, v, 0.0))
    assert left.valid and left.delta_des > 0.0 and right.delta_des < 0.0 and heading.delta_des > 0.0
    assert right.delta_des == pytest.approx(-left.delta_des, rel=1e-12)
    curve = c.step(DT, TTCInput(0.0, 0.0, 0.003, 0.0, v, 0.0))
    assert curve.delta_des > 0.0
    assert curve.delta_ff == 0.0 if name == "stanley_none" else curve.delta_ff > 0.0


def test_yaw_damping_opposes_excess_yaw_rate():
    c = StanleyTracker(StanleyParams(k_yaw=0.1))
    out = c.step(DT, TTCInput(0.0, 0.0, 0.0, 0.0, 20.0, 0.05))
    assert out.delta_des == pytest.approx(-0.005, rel=1e-12)


@pytest.mark.parametrize("name", list(ALL))
def test_saturates_at_max_delta(name):
    c = ALL[name]()
    assert c.step(DT, TTCInput(50.0, 0.0, 0.0, 0.0, 10.0, 0.0)).delta_des == pytest.approx(math.radians(30.0))
    assert c.step(DT, TTCInput(-50.0, 0.0, 0.0, 0.0, 10.0, 0.0)).delta_des == pytest.approx(-math.radians(30.0))


GOOD = TTCInput(0.1, 0.01, 0.002, 0.0, 20.0, 0.04, 0.001, 0.01)
BAD = [
    (DT, GOOD._replace(e_y=math.nan)), (DT, GOOD._replace(e_psi=math.inf)), (DT, GOOD._replace(kappa=-math.inf)),
    (DT, GOOD._replace(v=math.nan)), (DT, GOOD._replace(v=0.0)), (DT, GOOD._replace(v=0.5)),
    (DT, GOOD._replace(v=-10.0)), (0.0, GOOD), (-0.01, GOOD), (math.nan, GOOD), (math.inf, GOOD),
]


@pytest.mark.parametrize("name", list(ALL))
def test_bad_input_is_invalid_and_holds_the_last_good_output(name):
    c = ALL[name]()
    for dt, inp in BAD:
        out = c.step(dt, inp)
        assert not out.valid and out.delta_des == 0.0 and out.delta_ff == 0.0
    good = c.step(DT, GOOD)
    assert good.valid and good.delta_des != 0.0
    for dt, inp in BAD:
        out = c.step(dt, inp)
        assert not out.valid and out.delta_des == good.delta_des and out.delta_ff == good.delta_ff
    assert same(ALL[name]().step(DT, GOOD), c.step(DT, GOOD))   # state untouched by bad steps
    c.reset()
    assert c.step(DT, GOOD._replace(v=0.0)).delta_des == 0.0


@pytest.mark.parametrize("name", list(ALL))
def test_overflowing_input_gives_a_finite_bounded_output(name):
    for inp in (GOOD._replace(kappa=1e308, e_y=-1e308), GOOD._replace(e_psi=1e308, v=1e308, yaw_rate=-1e308)):
        out = ALL[name]().step(DT, inp)
        assert math.isfinite(out.delta_des) and abs(out.delta_des) <= math.radians(30.0)
        assert math.isfinite(out.delta_ff)


def test_yaw_and_beta_inputs_checked_where_used():
    for c in (StanleyTracker(), fresh_lqr()):
        assert not c.step(DT, GOOD._replace(yaw_rate=math.nan)).valid
    assert not fresh_lqr().step(DT, GOOD._replace(beta=math.nan)).valid
    assert PurePursuitTracker().step(DT, GOOD._replace(yaw_rate=math.nan, beta=math.nan)).valid   # unused


@pytest.mark.parametrize("name", list(ALL))
def test_adapt_flag_changes_nothing(name):
    assert same(ALL[name]().step(DT, GOOD, adapt=False), ALL[name]().step(DT, GOOD, adapt=True))


@pytest.mark.parametrize("factory, field", [
    (lambda: StanleyParams(k=0.0), "stanley.k"),
    (lambda: StanleyParams(v_soft=-1.0), "stanley.v_soft"),
    (lambda: StanleyParams(k_yaw=math.nan), "stanley.k_yaw"),
    (lambda: StanleyParams(feedforward="dynamic"), "stanley.feedforward"),
    (lambda: PurePursuitParams(k_ld=0.0), "pure_pursuit.k_ld"),
    (lambda: PurePursuitParams(min_lookahead=10.0, max_lookahead=5.0), "pure_pursuit.max_lookahead"),
    (lambda: LqrParams(r_delta=0.0), "lqr.r_delta"),
    (lambda: LqrParams(q_e_psi=-1.0), "lqr.q_e_psi"),
    (lambda: LqrParams(v_grid_max=1.0), "lqr.v_grid_max"),
    (lambda: LqrParams(dt=math.inf), "lqr.dt"),
])
def test_parameter_validation_names_the_field(factory, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        factory()


@pytest.mark.parametrize("name", list(ALL))
def test_step_cost(name):
    """Measured medians on the dev machine: stanley 2.8 us, pure pursuit 3.0 us, lqr 3.6 us
    (target 5 us); the assertion is loose so that a loaded CI machine does not flake."""
    c = ALL[name]()
    step = c.step
    cost = statistics.median(timeit.repeat(lambda: step(DT, GOOD), number=2000, repeat=7)) / 2000
    assert cost < 20e-6
