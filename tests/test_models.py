"""Vehicle, EPS and tire models: the algebra the controllers and observers rely on."""

import math

import numpy as np
import pytest

from lateral_can.models import eps, tire, vehicle
from lateral_can.models.vehicle import VehicleParams


@pytest.fixture
def car():
    return VehicleParams()


@pytest.mark.parametrize("v", [5.0, 15.0, 30.0, 45.0])
def test_steady_state_matches_understeer_gradient(car, v):
    kappa = 0.004
    ss = vehicle.steady_state(car.coefficients(), v, kappa)
    assert ss.delta == pytest.approx(car.wheelbase * kappa + car.understeer_gradient() * v * v * kappa, rel=1e-12)


@pytest.mark.parametrize("v", [8.0, 20.0, 35.0])
def test_steady_state_is_an_equilibrium_of_the_model(car, v):
    kappa = -0.006
    ss = vehicle.steady_state(car.coefficients(), v, kappa)
    beta_dot, yaw_acc = vehicle.derivatives(car, ss.beta, v * kappa, v, ss.delta)
    assert abs(beta_dot) < 1e-12 and abs(yaw_acc) < 1e-12


def test_derivatives_match_the_coefficient_form(car):
    """(2.9)-(2.10) with a21*beta (not a21*beta', erratum 7) and the bank term of (2.12)."""
    c = car.coefficients()
    beta, r, v, delta, fb = 0.01, 0.1, 17.0, 0.02, 900.0
    beta_dot, yaw_acc = vehicle.derivatives(car, beta, r, v, delta, bank_force=fb)
    assert beta_dot == pytest.approx(c.a11 / v * beta + (c.a12 / v**2 - 1) * r + c.b1 / v * delta + fb / (car.mass * v))
    assert yaw_acc == pytest.approx(c.a21 * beta + c.a22 / v * r + c.b2 * delta)


def test_varying_speed_term(car):
    b0, _ = vehicle.derivatives(car, 0.02, 0.0, 10.0, 0.0)
    b1, _ = vehicle.derivatives(car, 0.02, 0.0, 10.0, 0.0, v_dot=2.0)
    assert b1 - b0 == pytest.approx(-2.0 / 10.0 * 0.02)


def test_accelerometer_reads_tire_forces_not_bank(car):
    """On a bank in steady cornering the reading is v*psi' - g*sin(bank) (erratum 3)."""
    v, bank = 20.0, math.radians(13.0)
    fb = vehicle.bank_force(car, bank)
    c = car.coefficients()
    # steady cornering on the bank: solve the 2x2 equilibrium for (beta, delta) at yaw rate r
    r = 0.05
    a = np.array([[c.a11 / v, c.b1 / v], [c.a21, c.b2]])
    rhs = -np.array([(c.a12 / v**2 - 1) * r + fb / (car.mass * v), c.a22 / v * r])
    beta, delta = np.linalg.solve(a, rhs)
    ay = vehicle.measured_lateral_accel(car, beta, r, v, delta)
    assert ay == pytest.approx(v * r - vehicle.G * math.sin(bank), rel=1e-9)
    assert vehicle.bank_angle(car, fb) == pytest.approx(bank)


def test_path_error_signs():
    # path turning left while the car drives straight: the heading error grows positive
    de_y, de_psi = vehicle.path_error_derivatives(20.0, 0.0, 0.0, 0.0, 0.0, 0.01)
    assert de_psi == pytest.approx(0.2) and de_y == 0.0
    # heading error positive: the path pulls away to the left, e_y grows
    de_y, _ = vehicle.path_error_derivatives(20.0, 0.0, 0.0, 0.0, 0.01, 0.0)
    assert de_y == pytest.approx(20.0 * math.sin(0.01))


def test_parameters_are_validated():
    with pytest.raises(ValueError, match="vehicle.mass"):
        VehicleParams(mass=-1.0)
    for bad in (-1e-4, math.inf, math.nan):
        with pytest.raises(ValueError, match="vehicle.steer_compliance"):
            VehicleParams(steer_compliance=bad)
    rigid = VehicleParams(steer_compliance=0.0)
    assert rigid.steer_gradient() == rigid.understeer_gradient()
    for bad in (-1e-4, 0.051, math.inf, math.nan):
        with pytest.raises(ValueError, match="vehicle.roll_gradient"):
            VehicleParams(roll_gradient=bad)
    assert VehicleParams().lat_accel_gain == 1.0
    assert VehicleParams(roll_gradient=0.01).lat_accel_gain == pytest.approx(1.0980665)
    with pytest.raises(ValueError, match="eps.inertia"):
        eps.EpsParams(inertia=0.0)
    with pytest.raises(ValueError, match="eps.friction"):
        eps.EpsParams(friction=math.nan)


def test_eps_defaults_keep_the_seed_ratio():
    p = eps.EpsParams()
    assert p.b_over_j == pytest.approx(75.415)
    assert p.torque_limit == 42.0
    # free response: full torque settles at torque/b minus friction
    assert eps.acceleration(p, (42.0 - p.friction) / p.damping, 42.0, 0.0) == pytest.approx(0.0, abs=1e-9)


def test_pneumatic_trail_shape():
    p = tire.TireParams()
    assert tire.pneumatic_trail(p, 0.0) == pytest.approx(p.trail_d)
    alphas = np.linspace(0.0, 0.14, 50)
    trails = [tire.pneumatic_trail(p, a) for a in alphas]
    assert all(np.diff(trails) < 0.0)          # falls with slip
    assert tire.pneumatic_trail(p, -0.05) == pytest.approx(tire.pneumatic_trail(p, 0.05))  # even
    # crosses zero between 8 and 9.5 deg, as the docstring says
    assert tire.pneumatic_trail(p, math.radians(8.0)) > 0.0 > tire.pneumatic_trail(p, math.radians(9.5))
    # aligning moment at the pinion = kingpin moment / ratio, opposing a left force
    assert tire.pinion_aligning_moment(p, 0.0, 1000.0, 15.0) == pytest.approx((0.03 + 0.02) * 1000.0 / 15.0)
