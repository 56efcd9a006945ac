"""Curvature feedforward: names, the corrected 5.34 through SteadyStateGains, the dynamic
model protocol with its NaN fallback, and its use by both TTCs."""

from __future__ import annotations

import math

import pytest

from lateral_can.control.feedforward import FEEDFORWARDS, Feedforward, SteadyStateGains
from lateral_can.control.interfaces import TTCInput
from lateral_can.control.ttc_abs import ABSParams, ABSTracker
from lateral_can.control.ttc_bs import BSParams, BSTracker
from lateral_can.models.vehicle import VehicleParams, steady_state

VP = VehicleParams()
CO = VP.coefficients()
DESIGN_GAIN = -CO.a22 / CO.b2


class StubModel:
    """Stands in for the RLS transfer-function table: known only above 10 m/s."""

    def __init__(self) -> None:
        self.calls = []

    def steer_for(self, kappa: float, kappa_rate: float, v: float) -> float:
        self.calls.append((kappa, kappa_rate, v))
        return 5.0 * kappa + 0.1 * kappa_rate if v >= 10.0 else math.nan


@pytest.mark.parametrize("v", [1.0, 8.0, 15.0, 20.0, 35.0])
def test_steady_state_gains_match_vehicle_model(v):
    g, ss = SteadyStateGains(VP), steady_state(CO, v, 0.004)
    assert g.delta(0.004, v) == pytest.approx(ss.delta, rel=1e-12)
    assert g.beta(0.004, v) == pytest.approx(ss.beta, rel=1e-12, abs=1e-15)
    # classical form L*kappa + K_us*v^2*kappa
    assert g.delta(0.004, v) == pytest.approx((VP.wheelbase + VP.understeer_gradient() * v * v) * 0.004, rel=1e-12)


def test_named_feedforwards():
    kappa, v = 0.003, 20.0
    assert Feedforward("none", VP, DESIGN_GAIN).steer(kappa, 0.0, v) == pytest.approx(3.76 * kappa)
    assert Feedforward("kinematic", VP, DESIGN_GAIN).steer(kappa, 0.0, v) == math.atan(2.8 * kappa)
    assert Feedforward("steady_state", VP, DESIGN_GAIN).steer(kappa, 0.0, v) == pytest.approx(
        4.171428571 * kappa, rel=1e-9)
    stub = StubModel()
    dyn = Feedforward("dynamic", VP, DESIGN_GAIN, stub)
    assert dyn.steer(kappa, 0.01, v) == pytest.approx(5.0 * kappa + 0.001)
    assert stub.calls == [(kappa, 0.01, v)]
    assert dyn.steer(kappa, 0.01, 5.0) == pytest.approx(steady_state(CO, 5.0, kappa).delta)  # NaN -> fallback
    assert FEEDFORWARDS == ("none", "kinematic", "steady_state", "dynamic")


def test_bad_names_rejected():
    with pytest.raises(ValueError, match="feedforward must be one of"):
        Feedforward("geometric", VP, DESIGN_GAIN)
    with pytest.raises(ValueError, match="needs a steer model"):
        Feedforward("dynamic", VP, DESIGN_GAIN)


@pytest.mark.parametrize("ff", FEEDFORWARDS)
def test_bs_steady_output_is_the_feedforward(ff):
    """At z = 0 in steady cornering, delta_des = delta_ff = the named feedforward's angle."""
    v, kappa = 20.0, 0.003
    model = StubModel()
    ctrl = BSTracker(BSParams(feedforward=ff), VP, model)
    beta_ss = steady_state(CO, v, kappa).beta
    out = ctrl.step(0.01, TTCInput(0.0, beta_ss, kappa, 0.0, v, v * kappa))
    expected = {"none": DESIGN_GAIN * kappa, "kinematic": math.atan(2.8 * kappa),
                "steady_state": steady_state(CO, v, kappa).delta, "dynamic": 5.0 * kappa}[ff]
    assert out.delta_des == pytest.approx(expected, rel=1e-9)
    assert out.delta_ff == pytest.approx(expected, rel=1e-9)


def test_abs_uses_its_estimate_unless_told_otherwise():
    v, kappa_hat, kappa_meas = 20.0, 0.003, 0.006
    est, seed, meas = StubModel(), StubModel(), StubModel()
    a = ABSTracker(ABSParams(feedforward="dynamic"), VP, est)
    c = ABSTracker(ABSParams(feedforward="dynamic", follow_kappa_rate=False), VP, seed)
    b = ABSTracker(ABSParams(feedforward="dynamic", ff_curvature="measured"), VP, meas)
    for ctrl in (a, b, c):
        ctrl.reset(kappa_hat=kappa_hat)
        ctrl.step(0.01, TTCInput(0.0, 0.0, kappa_meas, 0.002, v, v * kappa_hat), adapt=False)
    assert est.calls == [pytest.approx((kappa_hat, 0.002, v))]   # frozen laws: it moves at the path's rate only
    assert seed.calls == [(kappa_hat, 0.0, v)]       # the seed's law: a frozen estimate does not move
    assert meas.calls == [(kappa_meas, 0.002, v)]
