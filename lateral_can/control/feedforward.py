"""Curvature feedforward for the trajectory tracking controllers (seed 5.2.1, 5.3.1).

A feedforward maps path curvature to the road-wheel angle that holds the car on
it in steady cornering.  The BS/ABS laws already contain one: their own steady
state (z = 0) is the design model's delta = -a22*kappa/b2, which ignores the
side-slip coupling a21*beta.  A TTC therefore adds ``steer(...) - design``
so that the named feedforward *replaces* the design model's steady state
(docs/derivations/ttc.md, section 4).  The seed instead adds delta_ss (5.34) on
top of the law, counting the curvature twice.

Names (``FEEDFORWARDS``):

    "none"          keep the law's own design-model steady state
    "kinematic"     delta = atan(L*kappa)                         (5.3.1, low speed only)
    "steady_state"  delta_ss of the full linear bicycle model     (5.34 corrected)
    "dynamic"       an identified curvature->steer model (RLS transfer function per
                    speed, 5.3.1); where it has no estimate (NaN) it falls back to
                    "steady_state"

``SteadyStateGains`` also gives beta_ss (5.35), the heading reference of 5.36-5.38.
"""

from __future__ import annotations

import math
from typing import Protocol

from ..models.vehicle import VehicleParams, steady_state

FEEDFORWARDS = ("none", "kinematic", "steady_state", "dynamic")


class SteerModel(Protocol):
    """An identified curvature->steer model, e.g. the RLS transfer-function table of 5.3.1."""

    def steer_for(self, kappa: float, kappa_rate: float, v: float) -> float:
        """Road-wheel angle (rad) for curvature kappa (1/m) and its rate at speed v; NaN if unknown."""
        ...


class SteadyStateGains:
    """delta_ss and beta_ss of the linear bicycle model on a curve and a bank.

    From models.vehicle.steady_state (5.34 corrected, 5.35): with q = v^2,
    delta_ss = (d0 + d1*q)*kappa and beta_ss = (b0 + b1*q)*kappa, so the hot path needs
    no call and no division.  A bank adds f = F_b/m to the side-slip balance (2.12):

        a11*beta + (a12 - v^2)*kappa + b1*delta + f = 0,   a21*beta + a22*kappa + b2*delta = 0

    so delta gains df*f and beta gains bf*f, df = a21/D, bf = -b2/D, D = a11*b2 - b1*a21
    (both independent of v).  On a 38 deg bank df*f is about -1.2 deg at the road wheels:
    the bank does part of the turning.
    """

    def __init__(self, vehicle: VehicleParams) -> None:
        c = vehicle.coefficients()
        at0, at1 = steady_state(c, 0.0, 1.0), steady_state(c, 1.0, 1.0)
        self.d0, self.d1 = at0.delta, at1.delta - at0.delta
        self.b0, self.b1 = at0.beta, at1.beta - at0.beta
        det = c.a11 * c.b2 - c.b1 * c.a21
        self.df, self.bf = c.a21 / det, -c.b2 / det

    def delta(self, kappa: float, v: float, bank_accel: float = 0.0) -> float:
        return (self.d0 + self.d1 * v * v) * kappa + self.df * bank_accel

    def beta(self, kappa: float, v: float, bank_accel: float = 0.0) -> float:
        return (self.b0 + self.b1 * v * v) * kappa + self.bf * bank_accel


class Feedforward:
    """The steady-cornering road-wheel angle of one named feedforward.

    ``steer(kappa, kappa_rate, v)`` returns the angle (rad); for "none" it returns
    ``design_gain*kappa``, the law's own steady state, so that a TTC's correction
    ``steer - design_gain*kappa`` is zero.
    """

    def __init__(
        self,
        mode: str,
        vehicle: VehicleParams,
        design_gain: float,
        model: SteerModel | None = None,
    ) -> None:
        if mode not in FEEDFORWARDS:
            raise ValueError(f"feedforward must be one of {FEEDFORWARDS}, got {mode!r}")
        if mode == "dynamic" and model is None:
            raise ValueError("feedforward 'dynamic' needs a steer model (an object with steer_for)")
        if not math.isfinite(design_gain):
            raise ValueError("feedforward.design_gain must be finite")
        self.mode = mode
        self.design_gain = design_gain
        self._wheelbase = vehicle.wheelbase
        self._ss = SteadyStateGains(vehicle)
        self._model = model
        self.steer = {
            "none": self._none,
            "kinematic": self._kinematic,
            "steady_state": self._steady_state,
            "dynamic": self._dynamic,
        }[mode]

    def _none(self, kappa: float, kappa_rate: float, v: float, bank_accel: float = 0.0) -> float:
        return self.design_gain * kappa

    def _kinematic(self, kappa: float, kappa_rate: float, v: float, bank_accel: float = 0.0) -> float:
        return math.atan(self._wheelbase * kappa)

    def _steady_state(self, kappa: float, kappa_rate: float, v: float, bank_accel: float = 0.0) -> float:
        ss = self._ss
        return (ss.d0 + ss.d1 * v * v) * kappa + ss.df * bank_accel

    def _dynamic(self, kappa: float, kappa_rate: float, v: float, bank_accel: float = 0.0) -> float:
        """The identified model has no bank input: the bank's share comes from the vehicle model."""
        ss, model = self._ss, self._model
        assert model is not None    # __init__ refuses "dynamic" without one
        delta = model.steer_for(kappa, kappa_rate, v)
        if not math.isfinite(delta):
            delta = (ss.d0 + ss.d1 * v * v) * kappa
        return delta + ss.df * bank_accel
