"""BS trajectory tracking controller: Lyapunov decrease on the design model, tracking on the
full linear bicycle model with an ideal (or 50 ms lag) actuator, bad input, cost."""

from __future__ import annotations

import math
import timeit

import pytest

from same import same
from lateral_can.control.interfaces import TTCInput
from lateral_can.control.ttc_bs import BSParams, BSTracker
from lateral_can.models.vehicle import VehicleParams, derivatives, path_error_derivatives

VP = VehicleParams()
CO = VP.coefficients()


def ramp(t: float, t0: float = 0.0, t1: float = 4.0, k: float = 0.003) -> tuple[float, float]:
    """Seed 5.3.2: curvature ramp to 0.003 1/m (0 -> 4 s), then constant."""
    if t <= t0:
        return 0.0, 0.0
    if t >= t1:
        return k, 0.0
    return k * (t - t0) / (t1 - t0), k / (t1 - t0)


def sine(t: float, a: float = 0.005, period: float = 10.0) -> tuple[float, float]:
    w = 2.0 * math.pi / period
    return a * math.sin(w * t), a * w * math.cos(w * t)


def rk4(f, x, t, h):
    k1 = f(x, t)
    k2 = f([a + 0.5 * h * b for a, b in zip(x, k1)], t + 0.5 * h)
    k3 = f([a + 0.5 * h * b for a, b in zip(x, k2)], t + 0.5 * h)
    k4 = f([a + h * b for a, b in zip(x, k3)], t + h)
    return [a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]


def simulate_full(ctrl, profile, v, duration=20.0, lag=0.0, plant=VP, f_ctrl=100, f_plant=1000):
    """Full linear bicycle model (with beta) + exact path errors, controller at f_ctrl with the
    output held, plant RK4 at f_plant; the actuator is ideal (lag = 0) or a first-order lag.
    Returns rows (t, e_y, e_psi, delta_des, kappa_est, kappa)."""
    h, n = 1.0 / f_plant, f_plant // f_ctrl
    x = [0.0, 0.0, 0.0, 0.0, 0.0]  # beta, yaw rate, e_y, e_psi, delta
    rows = []
    for k in range(int(round(duration * f_ctrl))):
        t = k / f_ctrl
        kappa, kappa_rate = profile(t)
        out = ctrl.step(1.0 / f_ctrl, TTCInput(x[2], x[3], kappa, kappa_rate, v, x[1], x[0], x[4]))
        assert out.valid
        cmd = out.delta_des
        rows.append((t, x[2], x[3], cmd, out.kappa_est, kappa))

        def f(s, tt, cmd=cmd):
            beta, r, e_y, e_psi, d = s
            d = d if lag > 0.0 else cmd
            b_dot, r_dot = derivatives(plant, beta, r, v, d)
            ey_dot, epsi_dot = path_error_derivatives(v, beta, r, e_y, e_psi, profile(tt)[0])
            return [b_dot, r_dot, ey_dot, epsi_dot, (cmd - d) / lag if lag > 0.0 else 0.0]

        for j in range(n):
            x = rk4(f, x, t + j * h, h)
            if lag == 0.0:
                x[4] = cmd
    return rows


def lateral_errors(rows, after=10.0):
    return max(abs(r[1]) for r in rows), max(abs(r[1]) for r in rows if r[0] >= after)


def z_of(p, v, e_y, e_psi, r, theta1):
    """z1..z3 of the design, computed here from the definitions (not from the controller)."""
    c1, c2 = p.c1, p.c2
    x1, x2, x3 = e_y, v * e_psi, -v * r
    z2 = x2 + c1 * x1
    z3 = x3 + (1.0 + c1 * c2) * x1 + (c1 + c2) * x2 + theta1
    return x1, z2, z3


def simulate_design_bs(p, profile, v, duration, h=1e-3):
    """Design model (5.7): e_y' = v e_psi, e_psi' = v kappa - r, r' = a22/v r + b2 delta,
    with the BS law evaluated continuously (at every RK4 stage). Returns (t, V3, z) rows."""
    ctrl = BSTracker(p, VP)
    s, rows = [0.5, -0.02, 0.1], []
    for k in range(int(round(duration / h)) + 1):
        t = k * h

        def f(s, tt, t=t):
            e_y, e_psi, r = s
            kappa, kappa_rate = inside(profile, tt, t, h)
            delta = ctrl.step(h, TTCInput(e_y, e_psi, kappa, kappa_rate, v, r)).delta_des
            return [v * e_psi, v * kappa - r, CO.a22 / v * r + CO.b2 * delta]

        z = z_of(p, v, *s, v * v * profile(t)[0])
        rows.append((t, 0.5 * sum(zi * zi for zi in z), z))
        s = rk4(f, s, t, h)
    return rows


def inside(profile, tt, t, h):
    """The profile at an RK4 stage time, taken just inside [t, t + h]: at a kink of the ramp
    each step then sees its own one-sided curvature rate."""
    eps = 1e-9 * h
    return profile(min(max(tt, t + eps), t + h - eps))


DESIGN = BSParams(feedforward="none", slip_reference="none")


def never_increases(rows, rel=1e-9):
    """Largest V(k+1) - V(k) relative to V(k), with a round-off floor of 1e-15*V(0)."""
    floor = 1e-15 * rows[0][1]
    return max((b[1] - a[1]) / (a[1] + floor) for a, b in zip(rows, rows[1:])) <= rel


@pytest.mark.parametrize("profile", [lambda t: ramp(t, 0.2, 1.2, 0.01), sine], ids=["ramp", "sine"])
def test_lyapunov_decreases_on_design_model(profile):
    rows = simulate_design_bs(DESIGN, profile, 20.0, 6.0)
    assert never_increases(rows)
    v0 = rows[0][1]
    # V3' <= -min(c) * 2 V3 = -10 V3 (c3 = 5): V(t) <= V0 exp(-10 t)
    for t, vt, _ in rows[::500]:
        assert vt <= v0 * math.exp(-2.0 * DESIGN.c3 * t) * (1.0 + 1e-6)
    t, vt, z = rows[-1]
    assert vt < 1e-12 * v0


def test_law_matches_x_domain_form():
    """The z-domain law equals (5.31) rewritten with the corrected signs."""
    p, v = BSParams(c1=3.0, c2=4.0, c3=5.0, feedforward="none", slip_reference="none"), 17.0
    e_y, e_psi, kappa, kr, r = 0.3, -0.02, 0.004, 0.001, 0.05
    out = BSTracker(p, VP).step(0.01, TTCInput(e_y, e_psi, kappa, kr, v, r))
    c1, c2, c3 = p.c1, p.c2, p.c3
    x1, x2, x3, th1, th2 = e_y, v * e_psi, -v * r, v * v * kappa, CO.a22 / v
    u = (-(c1 + c3 + c1 * c2 * c3) * x1 - (c1 * c2 + c1 * c3 + c2 * c3 + 2.0) * x2
         - (c1 + c2 + c3 + th2) * x3 - (c1 + c2 + c3) * th1 - v * v * kr)
    assert out.delta_des == pytest.approx(-u / (v * CO.b2), rel=1e-12)


def test_steady_state_is_delta_ss_and_replaces_design_model():
    """z = 0 in steady cornering: delta_des equals the feedforward, and e_psi = beta_ss holds."""
    from lateral_can.models.vehicle import steady_state

    v, kappa = 20.0, 0.003
    ss = steady_state(CO, v, kappa)
    inp = TTCInput(0.0, ss.beta, kappa, 0.0, v, v * kappa)
    out = BSTracker(BSParams(), VP).step(0.01, inp)
    assert out.delta_des == pytest.approx(ss.delta, rel=1e-12)
    assert out.delta_ff == pytest.approx(ss.delta, rel=1e-12)
    none = BSTracker(BSParams(feedforward="none", slip_reference="none"), VP)
    out = none.step(0.01, TTCInput(0.0, 0.0, kappa, 0.0, v, v * kappa))
    assert out.delta_des == pytest.approx(-CO.a22 * kappa / CO.b2, rel=1e-12)
    assert ss.delta / (-CO.a22 * kappa / CO.b2) == pytest.approx(1.1094, abs=1e-4)


@pytest.mark.parametrize("lag", [0.0, 0.05])
def test_full_model_ramp_and_sine(lag):
    ramp_rows = simulate_full(BSTracker(BSParams(), VP), ramp, 20.0, lag=lag)
    peak, late = lateral_errors(ramp_rows)
    assert peak <= 0.05 and late <= 0.01
    assert late <= 1e-4  # steady_state feedforward + beta_ss heading reference: e_y -> 0
    sine_rows = simulate_full(BSTracker(BSParams(), VP), sine, 15.0, lag=lag)
    assert lateral_errors(sine_rows)[0] <= 0.10


@pytest.mark.parametrize(
    "ff, slip, late_min, late_max",
    [
        ("none", "steady_state", 0.010, 0.020),        # design-model steady state only
        ("kinematic", "steady_state", 0.035, 0.060),   # L*kappa understeers at 20 m/s
        ("steady_state", "none", 0.010, 0.04),         # no heading reference: e_psi -> 0, e_y biased
        ("steady_state", "measured", 0.0, 1e-4),       # the true beta as reference
    ],
)
def test_other_feedforwards_steady_error(ff, slip, late_min, late_max):
    rows = simulate_full(BSTracker(BSParams(feedforward=ff, slip_reference=slip), VP), ramp, 20.0, duration=15.0)
    assert late_min <= lateral_errors(rows)[1] <= late_max


@pytest.mark.parametrize(
    "dt, inp",
    [
        (0.01, TTCInput(math.nan, 0.0, 0.0, 0.0, 20.0, 0.0)),
        (0.01, TTCInput(0.0, 0.0, math.inf, 0.0, 20.0, 0.0)),
        (0.01, TTCInput(0.0, 0.0, 0.0, 0.0, 20.0, 0.0, -math.inf)),
        (0.0, TTCInput(0.1, 0.0, 0.0, 0.0, 20.0, 0.0)),
        (-0.01, TTCInput(0.1, 0.0, 0.0, 0.0, 20.0, 0.0)),
        (math.nan, TTCInput(0.1, 0.0, 0.0, 0.0, 20.0, 0.0)),
        (0.01, TTCInput(0.1, 0.0, 0.0, 0.0, 0.5, 0.0)),
        (0.01, TTCInput(0.1, 0.0, 0.0, 0.0, -20.0, 0.0)),
    ],
)
def test_bad_input_holds_last_output(dt, inp):
    ctrl = BSTracker(BSParams(), VP)
    assert same(ctrl.step(dt, inp), (0.0, False, *ctrl.step(dt, inp)[2:]))
    good = ctrl.step(0.01, TTCInput(0.1, 0.01, 0.002, 0.0, 20.0, 0.03))
    assert good.valid and good.delta_des != 0.0
    bad = ctrl.step(dt, inp)
    assert not bad.valid and bad.delta_des == good.delta_des
    assert same(ctrl.step(0.01, TTCInput(0.1, 0.01, 0.002, 0.0, 20.0, 0.03)), good)


def test_params_validated():
    with pytest.raises(ValueError, match="bs.c2"):
        BSParams(c2=0.0)
    with pytest.raises(ValueError, match="bs.feedforward"):
        BSParams(feedforward="magic")
    with pytest.raises(ValueError, match="bs.slip_reference"):
        BSParams(slip_reference="x")
    with pytest.raises(ValueError, match="dynamic"):
        BSTracker(BSParams(feedforward="dynamic"), VP)


def test_step_cost():
    ctrl = BSTracker(BSParams(), VP)
    inp = TTCInput(0.1, 0.01, 0.002, 0.0, 20.0, 0.03, 0.001)
    runs = timeit.repeat(lambda: ctrl.step(0.01, inp), number=2000, repeat=7)
    median_us = sorted(runs)[3] / 2000 * 1e6
    print(f"BSTracker.step median {median_us:.2f} us")
    assert median_us < 20.0  # target 5 us on the reference machine; loose bound against CI noise
